#!/usr/bin/env python3
"""rlattack vs PyTorch (eager) vs JAX (the whole loop jit-compiled), interleaved in one run, in
two comparisons:

- per core: every side on one thread, pinned to the same core (rlattack `bench --threads 1`, one
  single-threaded JAX or PyTorch process);
- per machine: N single-threaded peer processes, one pinned to each core and all started at
  once (what a user who runs one JAX process per core gets), against rlattack two ways: one
  batch split over every core (`bench --threads N`), and N single-threaded `bench` processes
  pinned and started like the peers (independent batches on every core: what the service's N
  workers do with N concurrent requests). Concurrent processes' throughputs are summed.

    python3 bench/compare.py --torch-python /tmp/venv-peers/bin/python \\
        --jax-python /tmp/venv-peers/bin/python --attacks dapgd,pgd --batch 1,64,1024,4096 --rounds 3

rlattack computes every step of every row in both (`bench --every-step`), as the peers' loops of N
steps do; a third table gives its default, where rows whose iterates repeat stop stepping (the
same answers, `steps_computed` of the work).

Each round runs every side of both comparisons in turn, so every side sees the same background
load; the tables give the medians over rounds and their ratios, and the median of each round's
own ratio (its two samples taken within a minute, so a slow spell of the host slows both).
Standard library only. A peer whose python is not given is left out. Pinning uses sched_setaffinity (Linux).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys


def pinned(core):
    return (lambda: os.sched_setaffinity(0, {core})) if core is not None and hasattr(os, "sched_setaffinity") else None


def run(cmd, env=None, core=None):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env, preexec_fn=pinned(core))
    return json.loads(out.stdout)


def run_together(cmds, env=None):
    """Starts every (cmd, core) at once and waits for all: their JSON answers."""
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, preexec_fn=pinned(core))
             for cmd, core in cmds]
    outs = []
    for p in procs:
        out, err = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"{p.args}: {err}")
        outs.append(json.loads(out))
    return outs


def fmt(v):
    if v is None:
        return "–"
    return f"{v / 1e6:.2f} M" if v >= 1e6 else f"{v / 1e3:.1f} k"


def ratio(a, b):
    return f"**{a / b:.2f}×**" if a and b else "–"


def spread(ratios):
    if not ratios:
        return "–"
    return f"**{statistics.median(ratios):.2f}×** [{min(ratios):.2f}–{max(ratios):.2f}]"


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
    ap.add_argument("--cores", type=int, default=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
                    help="cores of the machine comparison [default: those this process may use]")
    ap.add_argument("--json", help="write every sample and the medians here")
    args = ap.parse_args()

    attacks = args.attacks.split(",")
    batches = [int(b) for b in args.batch.split(",")]
    cores = sorted(os.sched_getaffinity(0))[: args.cores] if hasattr(os, "sched_getaffinity") else list(range(args.cores))
    peers = [(name, [py, script, "--threads", "1"]) for name, py, script in
             (("torch", args.torch_python, "bench/pytorch_dapgd.py"), ("jax", args.jax_python, "bench/jax_attack.py")) if py]
    samples = {}  # (comparison, side, attack, batch) -> [obs-iter/s]
    steps_computed = {}  # (attack, batch) -> [share of the row-steps the settled runs computed]

    def add(comparison, side, attack, results_list):
        for b in batches:
            total = sum(next(r["obs_iters_per_s"] for r in res["results"] if r["batch"] == b) for res in results_list)
            samples.setdefault((comparison, side, attack, b), []).append(total)

    env = dict(os.environ, RAYON_NUM_THREADS="1")
    common = ["--policy", args.policy, "--iterations", str(args.iterations), "--batch", args.batch,
              "--min-seconds", str(args.min_seconds), "--json"]
    for r in range(args.rounds):
        for attack in attacks:
            # Every step of every row, as the peers' loops of N steps run (like for like).
            rl = [args.rlattack, "bench", "--attack", attack, "--every-step"] + common
            add("core", "rlattack", attack, [run(rl + ["--threads", "1"], env, cores[0])])
            # The answers' rate, rows that settle stepping no further (the same answers).
            settled = run([args.rlattack, "bench", "--attack", attack, "--threads", "1"] + common, env, cores[0])
            add("core", "rlattack_settled", attack, [settled])
            for res in settled["results"]:
                steps_computed.setdefault((attack, res["batch"]), []).append(res.get("steps_computed", 1.0))
            for side, cmd in peers:
                add("core", side, attack, [run(cmd + ["--attack", attack] + common, env, cores[0])])
            add("machine", "rlattack", attack, [run(rl + ["--threads", str(len(cores))], env)])
            add("machine", "rlattack_procs", attack, run_together([(rl + ["--threads", "1"], c) for c in cores], env))
            for side, cmd in peers:
                add("machine", side, attack, run_together([(cmd + ["--attack", attack] + common, c) for c in cores], env))
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr)

    med = {k: statistics.median(v) for k, v in samples.items()}
    sides = ("rlattack", "rlattack_procs", "rlattack_settled", "torch", "jax")
    rows = [{"comparison": c, "attack": a, "batch": b, **{s: med.get((c, s, a, b)) for s in sides}}
            for c in ("core", "machine") for a in attacks for b in batches]
    for row in rows:
        share = steps_computed.get((row["attack"], row["batch"])) if row["comparison"] == "core" else None
        row["steps_computed"] = statistics.median(share) if share else None
    for row in rows:
        row["vs_torch"] = row["rlattack"] / row["torch"] if row["torch"] else None
        row["vs_jax"] = row["rlattack"] / row["jax"] if row["jax"] else None
        procs = row["rlattack_procs"]  # the machine comparison's N single-thread processes; None per core
        row["procs_vs_torch"] = procs / row["torch"] if procs and row["torch"] else None
        row["procs_vs_jax"] = procs / row["jax"] if procs and row["jax"] else None
    # Each round's ratio from that round's two samples (taken within a minute of each other), so
    # the host's slow and fast spells, which last longer than that, cancel out of each one.
    for row in rows:
        key = lambda side: samples.get((row["comparison"], side, row["attack"], row["batch"]))
        for side, name in (("rlattack", "vs_jax_rounds"), ("rlattack_procs", "procs_vs_jax_rounds")):
            ours, jax = key(side), key("jax")
            row[name] = [a / b for a, b in zip(ours, jax)] if ours and jax else None
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "rounds": args.rounds, "iterations": args.iterations, "policy": args.policy, "cores": cores,
                       "samples": [{"comparison": c, "side": s, "attack": a, "batch": b, "obs_iters_per_s": v}
                                   for (c, s, a, b), v in samples.items()]}, f, indent=1)

    n = len(cores)
    print(f"\nPer core (one thread each, pinned to one core), obs-iterations/s (median of {args.rounds} rounds); "
          "rlattack computes every step (`--every-step`), as the peers do\n")
    print("| attack | batch | rlattack 1 thr | PyTorch 1 thr | JAX 1 thr | vs PyTorch | vs JAX |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        if r["comparison"] == "core":
            print(f"| {r['attack']} | {r['batch']} | {fmt(r['rlattack'])} | {fmt(r['torch'])} | {fmt(r['jax'])} | "
                  f"{ratio(r['rlattack'], r['torch'])} | {ratio(r['rlattack'], r['jax'])} |")
    print(f"\nThe same answers with settled rows stepping no further (rlattack's default), per core: batch × N "
          f"per second, the share of the row-steps computed\n")
    print("| attack | batch | rlattack 1 thr | steps computed | vs every step | vs JAX |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        if r["comparison"] == "core":
            share = f"{r['steps_computed']:.2f}" if r["steps_computed"] is not None else "–"
            print(f"| {r['attack']} | {r['batch']} | {fmt(r['rlattack_settled'])} | {share} | "
                  f"{ratio(r['rlattack_settled'], r['rlattack'])} | {ratio(r['rlattack_settled'], r['jax'])} |")
    print(f"\nPer machine ({n} cores), obs-iterations/s (median of {args.rounds} rounds), every step\n")
    print(f"| attack | batch | rlattack {n} thr | rlattack {n} × 1 thr | PyTorch {n} × 1 thr | JAX {n} × 1 thr | "
          f"vs PyTorch ({n} thr) | vs JAX ({n} thr) | vs JAX ({n} × 1) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        if r["comparison"] == "machine":
            print(f"| {r['attack']} | {r['batch']} | {fmt(r['rlattack'])} | {fmt(r['rlattack_procs'])} | {fmt(r['torch'])} | "
                  f"{fmt(r['jax'])} | {ratio(r['rlattack'], r['torch'])} | {ratio(r['rlattack'], r['jax'])} | "
                  f"{ratio(r['rlattack_procs'], r['jax'])} |")
    if any(r["vs_jax_rounds"] for r in rows):
        print(f"\nRatios to JAX round by round (each round's two samples): median [lowest–highest] of {args.rounds}\n")
        print(f"| attack | batch | per core | per machine, {n} thr | per machine, {n} × 1 thr |")
        print("|---|---:|---:|---:|---:|")
        for r in rows:
            if r["comparison"] == "core":
                m = next(x for x in rows if x["comparison"] == "machine" and x["attack"] == r["attack"] and x["batch"] == r["batch"])
                print(f"| {r['attack']} | {r['batch']} | {spread(r['vs_jax_rounds'])} | {spread(m['vs_jax_rounds'])} | "
                      f"{spread(m['procs_vs_jax_rounds'])} |")

if __name__ == "__main__":
    main()
