#!/usr/bin/env python3
"""Paired A/B of rlattack binaries: is a change faster, on a machine whose speed drifts?

    python3 bench/ab.py --rounds 8 --batch 1,64,1024 --attack dapgd base=BIN_BEFORE new=target/release/rlattack

Each round runs every binary once per batch size, back to back on one pinned core (`--core`,
default 1), in alternating order, and takes each binary's ratio to the first one within the
round: a slow spell of the machine then slows both sides of a ratio alike. Printed per binary
and batch: the median ratio, its quartiles, and the best rate seen (obs-iterations/s, millions).
`label=BIN:ENV=V,ENV2=W` runs a binary with extra environment variables. Standard library only.
"""
import argparse, json, os, statistics, subprocess


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--batch", default="1,64,1024")
    ap.add_argument("--attack", default="dapgd")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--policy", default="policies/paper-shape-untrained.safetensors")
    ap.add_argument("--min-seconds", type=float, default=0.25)
    ap.add_argument("--core", type=int, default=1)
    ap.add_argument("binaries", nargs="+", help="label=BIN[:ENV=V,...]; the first is the baseline")
    args = ap.parse_args()
    sides = []
    for spec in args.binaries:
        label, rest = spec.split("=", 1)
        binary, _, envs = rest.partition(":")
        env = dict(os.environ, RAYON_NUM_THREADS="1")
        env.update(kv.split("=", 1) for kv in envs.split(",") if kv)
        sides.append((label, binary, env))
    batches = args.batch.split(",")

    def rate(binary, env, batch):
        cmd = ["taskset", "-c", str(args.core), binary, "bench", "--policy", args.policy, "--attack", args.attack,
               "--iterations", str(args.iterations), "--batch", batch, "--threads", "1",
               "--min-seconds", str(args.min_seconds), "--json"]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
        return json.loads(out)["results"][0]["obs_iters_per_s"] / 1e6

    rates = {(s[0], b): [] for s in sides for b in batches}
    ratios = {(s[0], b): [] for s in sides for b in batches}
    for i in range(args.rounds):
        for b in batches:
            got = {label: rate(binary, env, b) for label, binary, env in (sides if i % 2 == 0 else sides[::-1])}
            for label, _, _ in sides:
                rates[(label, b)].append(got[label])
                ratios[(label, b)].append(got[label] / got[sides[0][0]])
    for label, _, _ in sides:
        cells = []
        for b in batches:
            r = ratios[(label, b)]
            q = statistics.quantiles(r, n=4) if len(r) > 1 else [r[0]] * 3
            cells.append(f"{b:>5}: x{statistics.median(r):.3f} [{q[0]:.3f}-{q[2]:.3f}] best {max(rates[(label, b)]):.3f} M")
        print(label.ljust(8), " | ".join(cells))


if __name__ == "__main__":
    main()
