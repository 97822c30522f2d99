#!/usr/bin/env python3
"""rlattack vs PyTorch (eager) vs JAX (the whole loop jit-compiled), interleaved in one run.

For each round and each attack it runs `rlattack bench`, bench/pytorch_dapgd.py (at each of
--torch-threads) and bench/jax_attack.py (at each of --jax-threads) on the same policy file and
batch sizes, and prints a Markdown table of the medians over rounds with the ratios; each peer's
best thread count is its baseline.

    python3 bench/compare.py --torch-python /tmp/venv-peers/bin/python \
        --jax-python /tmp/venv-peers/bin/python --attacks dapgd,pgd --batch 1,64,1024,4096 --rounds 3

Interleaving (rlattack, torch, jax, rlattack, ...) exposes every side to the same background load;
medians over rounds damp the noise of a shared machine. Standard library only. A peer whose
python is not given is left out.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys


def run(cmd, env=None):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--torch-python")
    ap.add_argument("--jax-python")
    ap.add_argument("--policy", default="policies/paper-shape-untrained.safetensors")
    ap.add_argument("--rlattack", default="target/release/rlattack")
    ap.add_argument("--attacks", default="dapgd,pgd")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--batch", default="1,64,1024,4096")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--min-seconds", type=float, default=2.0)
    ap.add_argument("--torch-threads", default="1,2")
    ap.add_argument("--jax-threads", default="1,2")
    ap.add_argument("--threads", type=int, default=2, help="rlattack worker threads")
    ap.add_argument("--json", help="write every sample and the medians here")
    args = ap.parse_args()

    attacks = args.attacks.split(",")
    batches = [int(b) for b in args.batch.split(",")]
    peers = []
    if args.torch_python:
        peers += [("torch", t, [args.torch_python, "bench/pytorch_dapgd.py", "--threads", t]) for t in args.torch_threads.split(",")]
    if args.jax_python:
        peers += [("jax", t, [args.jax_python, "bench/jax_attack.py", "--threads", t]) for t in args.jax_threads.split(",")]
    samples = {}  # (side, threads, attack, batch) -> [obs-iter/s]
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    common = ["--policy", args.policy, "--iterations", str(args.iterations), "--batch", args.batch, "--min-seconds", str(args.min_seconds), "--json"]
    for r in range(args.rounds):
        for attack in attacks:
            res = run([args.rlattack, "bench", "--attack", attack, "--threads", str(args.threads)] + common, env)
            for row in res["results"]:
                samples.setdefault(("rlattack", str(args.threads), attack, row["batch"]), []).append(row["obs_iters_per_s"])
            for side, t, cmd in peers:
                res = run(cmd + ["--attack", attack] + common)
                for row in res["results"]:
                    samples.setdefault((side, t, attack, row["batch"]), []).append(row["obs_iters_per_s"])
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr)

    def best(side, attack, b):
        meds = [(t, statistics.median(v)) for (s, t, a, bb), v in samples.items() if s == side and a == attack and bb == b]
        return max(meds, key=lambda x: x[1]) if meds else (None, None)

    rows = []
    for attack in attacks:
        for b in batches:
            row = {"attack": attack, "batch": b}
            for side in ("rlattack", "torch", "jax"):
                t, med = best(side, attack, b)
                row[side] = med
                row[f"{side}_threads"] = int(t) if t else None
            row["vs_torch"] = row["rlattack"] / row["torch"] if row["torch"] else None
            row["vs_jax"] = row["rlattack"] / row["jax"] if row["jax"] else None
            rows.append(row)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "rounds": args.rounds, "iterations": args.iterations, "policy": args.policy,
                       "samples": [{"side": s, "threads": int(t), "attack": a, "batch": b, "obs_iters_per_s": v} for (s, t, a, b), v in samples.items()]},
                      f, indent=1)

    def fmt(v, t=None):
        if v is None:
            return "–"
        s = f"{v / 1e6:.2f} M" if v >= 1e6 else f"{v / 1e3:.1f} k"
        return s + (f" ({t} thr)" if t else "")

    print(f"| attack | batch | rlattack ({args.threads} thr) | PyTorch eager | JAX jit | vs PyTorch | vs JAX |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        ratio = lambda x: f"**{x:.1f}×**" if x else "–"  # noqa: E731
        print(f"| {r['attack']} | {r['batch']} | {fmt(r['rlattack'])} | {fmt(r['torch'], r['torch_threads'])} | "
              f"{fmt(r['jax'], r['jax_threads'])} | {ratio(r['vs_torch'])} | {ratio(r['vs_jax'])} |")


if __name__ == "__main__":
    main()
