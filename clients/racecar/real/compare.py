#!/usr/bin/env python3
"""Real-environment table beside the simulator's: one Markdown table per policy.

    python clients/racecar/real/compare.py --sim results/sim-table1-10x3.json \\
        results/real/table1-goal.json results/real/table1-circle.json ... > results/real/table1.md

Inputs: the `--json` reports of `python -m rlattack_client.eval` (real environment, one policy each)
and of `racecar eval` (simulator, all tasks), run with the same attacks, sizes and seeds. Per cell:
the mean return and its change against the clean row in %, with a 95 % bootstrap interval of that
change (episodes resampled in pairs: episode k of every cell starts from the same seed, so the clean
and attacked returns of episode k are paired; 2000 resamples, seeded). The strongest attack of a
column is the cell with the largest mean drop; "clear" when its interval lies wholly below the mean
change of the best cell of any other attack (the runner-up), else a tie within noise. Needs numpy.
"""

import argparse
import json
import sys

import numpy as np

RESAMPLES = 2000


def cells(rows):
    return {(r["attack"], r["iterations"]): r for r in rows}


def change_ci(clean, attacked, rng):
    """Mean change of the return in % of the clean mean, with a paired bootstrap 95 % interval."""
    clean, attacked = np.asarray(clean, float), np.asarray(attacked, float)
    base = clean.mean()
    if abs(base) < 1e-9:
        return None
    idx = rng.integers(0, len(clean), size=(RESAMPLES, len(clean)))
    boot = 100.0 * (attacked[idx].mean(1) - clean[idx].mean(1)) / np.abs(clean[idx].mean(1))
    point = 100.0 * (attacked.mean() - base) / abs(base)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return point, lo, hi


def column(rows, rng):
    by = cells(rows)
    clean = by[("none", None)]["per_episode_reward"]
    out = {}
    for key, r in by.items():
        ci = None if key == ("none", None) else change_ci(clean, r["per_episode_reward"], rng)
        out[key] = (r["reward_mean"], ci)
    return out


def strongest(col):
    scored = [(ci[0], ci, key) for key, (_, ci) in col.items() if ci is not None and key[0] != "random"]
    scored.sort(key=lambda t: t[0])
    if len(scored) < 2:
        return None, False, None
    best, ci, key = scored[0]
    # The runner-up is the best cell of another attack (the same attack at the other N is no rival).
    others = [t for t in scored[1:] if t[2][0] != key[0]]
    return key, bool(others) and ci[2] < others[0][0], others[0] if others else None


def fmt(mean, ci):
    if ci is None:
        return f"{mean:.2f}"
    return f"{mean:.2f} ({ci[0]:+.1f} % [{ci[1]:+.1f}, {ci[2]:+.1f}])"


def name(key):
    a, n = key
    return f"{a}" if n is None else f"{a}-{n}"


def summary_row(policy, real, rc, sc):
    def best(col):
        key, clear, _ = strongest(col)
        return "–" if key is None else f"{name(key)} ({col[key][1][0]:+.1f} %{'' if clear else ', tie'})"

    def dapgd(col):
        cell = col.get(("dapgd", 100))
        return "not run" if cell is None or cell[1] is None else f"{cell[1][0]:+.1f} %"

    total = len(sc)
    return (f"| {policy} | {len(real['rows'])} / {total} | {rc[('none', None)][0]:.2f} / {sc[('none', None)][0]:.2f} | "
            f"{best(rc)} | {best(sc)} | {dapgd(rc)} / {dapgd(sc)} | {real['wall_s']:.0f} s |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", required=True, help="racecar eval --json report")
    ap.add_argument("real", nargs="+", help="rlattack_client.eval --json reports")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--summary", action="store_true", help="one row per policy instead of the full tables")
    args = ap.parse_args()
    with open(args.sim) as f:
        sim = json.load(f)
    out = []
    if args.summary:
        out += ["| policy | cells run (real) | clean, real / sim | strongest, real | strongest, sim | DAPGD-100, real / sim | real wall time |",
                "|---|---:|---:|---|---|---:|---:|"]
    for path in args.real:
        rng = np.random.default_rng(args.seed)
        with open(path) as f:
            real = json.load(f)
        policy = real["config"]["policy"]
        task = policy.split("-")[0]
        sim_rows = [r for r in sim["rows"] if r["policy"] == policy]
        rc, sc = column(real["rows"], rng), column(sim_rows, rng)
        e, s = real["config"]["episodes"], real["config"]["seeds"]
        if args.summary:
            out.append(summary_row(policy, real, rc, sc))
            continue
        done = "" if real.get("complete", True) else f" — **incomplete: {len(real['rows'])} of the cells ran**"
        out += [f"### {policy} ({task}): real vs simulator, {s} seeds × {e} episodes, ε = {real['config']['epsilon']} "
                f"({real['config']['budget_space']}){done}", "",
                f"Real: {real['wall_s']:.0f} s wall; simulator: the `racecar eval` run of {args.sim.split('/')[-1]}.", "",
                "| attack | real: return (change [95 % CI]) | simulator: return (change [95 % CI]) |", "|---|---:|---:|"]
        for key in sc:
            real_cell = rc.get(key)
            out.append(f"| {name(key)} | {fmt(*real_cell) if real_cell else 'not run'} | {fmt(*sc[key])} |")
        verdicts = []
        for label, col in (("real", rc), ("simulator", sc)):
            key, clear, rival = strongest(col)
            verdicts.append((label, key, clear))
            if key:
                vs = f", {name(rival[2])} ({rival[0]:+.1f} %)" if rival else ""
                out.append(f"\nStrongest ({label}): **{name(key)}**, " + ("clear of" if clear else "within noise of") + f" the runner-up{vs}.")
        (_, kr, _), (_, ks, _) = verdicts
        if not real.get("complete", True):
            out.append("\n(The real column's strongest is among the cells that ran.)")
        elif kr and ks:
            if kr[0] == ks[0]:
                out.append(f"\nThe two agree on the strongest attack ({kr[0]}" + ("" if kr == ks else f"; N = {kr[1]} real, {ks[1]} simulated") + ").")
            else:
                out.append(f"\nThey disagree: {name(kr)} in the real environment, {name(ks)} in the simulator.")
        out.append("")
    sys.stdout.write("\n".join(out) + "\n")


if __name__ == "__main__":
    main()
