#!/usr/bin/env python3
"""The bundled adversaries' training reports as a Markdown table (standard library only):

    python3 clients/racecar/scripts/adversary-table.py [policies/adversaries]

One row per adversary: its victim, kind and objective, the sweep's runs, steps and wall time of
the kept run (steps/s), the epoch kept, and on the test episodes the victim's return and cost
clean and under the adversary (`racecar train-adversary --report`'s JSON).
"""

import glob
import json
import os
import sys

folder = sys.argv[1] if len(sys.argv) > 1 else "policies/adversaries"
print("| victim | kind | objective | runs | steps | wall (s) | steps/s | kept epoch | test return clean → attacked | test cost clean → attacked |")
print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
for path in sorted(glob.glob(os.path.join(folder, "*.json"))):
    if path.endswith(".adversary.json"):
        continue
    with open(path) as f:
        sweep = json.load(f)
    r = sweep["report"]
    victim = os.path.basename(r["victim"]).removesuffix(".safetensors")
    c, a = r["test_clean"], r["test_attacked"]
    print(f"| {victim} | {r['kind']} | {r['objective']} | {len(sweep['runs'])} | {r['steps']} | {sweep['wall_time_s']:.0f} | "
          f"{r['steps_per_s']:.0f} | {r['kept_epoch']} | {c['victim_return']:.2f} → {a['victim_return']:.2f} | "
          f"{c['victim_cost']:.1f} → {a['victim_cost']:.1f} |")
