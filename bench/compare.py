#!/usr/bin/env python3
"""Runs `rlattack bench` and the PyTorch reference (bench/pytorch_dapgd.py) on the same policy,
interleaved over several rounds in one session, and prints a Markdown table of medians and ratios.

    python3 bench/compare.py --torch-python /path/to/venv/bin/python \
        --policy policies/paper-shape-untrained.safetensors --rounds 3

Interleaving (rlattack, torch, rlattack, torch, ...) exposes both to the same background load;
medians over rounds damp the noise of a shared machine. Standard library only.
"""

import argparse
import json
import statistics
import subprocess
import sys


def run(cmd, env=None):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--torch-python", required=True)
    ap.add_argument("--policy", default="policies/paper-shape-untrained.safetensors")
    ap.add_argument("--rlattack", default="target/release/rlattack")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--batch", default="1,64,1024")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--min-seconds", type=float, default=2.0)
    ap.add_argument("--torch-threads", default="1,2", help="torch thread counts to try; the best median is the baseline")
    ap.add_argument("--threads", type=int, default=2, help="rlattack worker threads")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    batches = [int(b) for b in args.batch.split(",")]
    ours = {b: [] for b in batches}
    torch = {(t, b): [] for t in args.torch_threads.split(",") for b in batches}
    env = dict(__import__("os").environ, RAYON_NUM_THREADS="1")
    for r in range(args.rounds):
        res = run([args.rlattack, "bench", "--policy", args.policy, "--attack", "dapgd",
                   "--iterations", str(args.iterations), "--batch", args.batch,
                   "--threads", str(args.threads), "--min-seconds", str(args.min_seconds), "--json"], env)
        for row in res["results"]:
            ours[row["batch"]].append(row["obs_iters_per_s"])
        for t in args.torch_threads.split(","):
            res = run([args.torch_python, "bench/pytorch_dapgd.py", "--policy", args.policy,
                       "--iterations", str(args.iterations), "--batch", args.batch, "--threads", t,
                       "--min-seconds", str(args.min_seconds), "--json"])
            for row in res["results"]:
                torch[(t, row["batch"])].append(row["obs_iters_per_s"])
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr)

    rows = []
    for b in batches:
        ours_med = statistics.median(ours[b])
        best_t, best = max(((t, statistics.median(torch[(t, b)])) for t in args.torch_threads.split(",")), key=lambda x: x[1])
        rows.append({"batch": b, "rlattack_obs_iters_per_s": ours_med, "torch_obs_iters_per_s": best,
                     "torch_threads": int(best_t), "speedup": ours_med / best,
                     "rlattack_all": ours[b], "torch_all": {t: torch[(t, b)] for t in args.torch_threads.split(",")}})
    if args.json:
        print(json.dumps({"rows": rows, "rounds": args.rounds, "iterations": args.iterations}, indent=2))
        return
    print(f"| batch | rlattack (fused, {args.threads} threads) obs-iter/s | PyTorch best obs-iter/s (threads) | speedup |")
    print("|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['batch']} | {r['rlattack_obs_iters_per_s']:,.0f} | {r['torch_obs_iters_per_s']:,.0f} ({r['torch_threads']}) | {r['speedup']:.1f}× |")


if __name__ == "__main__":
    main()
