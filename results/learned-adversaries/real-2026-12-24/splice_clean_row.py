"""A real-environment run's report with its clean row replaced by a rerun of that row (the evaluator
that resets every env once when it is made, so the clean row's episodes are those it gets in any
position), every attack row kept; the report is rebuilt from the per-episode values.

    PYTHONPATH=clients/python python3 splice_clean_row.py RUN.json CLEAN.json OUT.json > OUT.md

CLEAN.json is a run of the same command with `--attacks none` (or one that also reruns attack
rows, which are then checked against RUN.json's, episode for episode).
"""
import json
import sys

from rlattack_client import report
from rlattack_client.eval import add_drops

SAME = ("env", "policy", "epsilon", "alpha", "norm", "budget_space", "obs_bounds", "episodes", "seeds", "seed",
        "action_scale", "max_steps", "defended", "iterations")


def main(run_path, clean_path, out_path):
    with open(run_path) as f:
        run = json.load(f)
    with open(clean_path) as f:
        clean = json.load(f)
    differs = [k for k in SAME if run["config"].get(k) != clean["config"].get(k)]
    if differs:
        sys.exit(f"{clean_path} was run with other settings: {', '.join(differs)}")
    if run.get("kernels") != clean.get("kernels"):
        sys.exit(f"{clean_path} ran on {clean.get('kernels')} kernels, {run_path} on {run.get('kernels')}")
    if run["rows"][0]["attack"] != "none" or clean["rows"][0]["attack"] != "none":
        sys.exit("both runs must start with the clean row")
    key = lambda r: (r["attack"], r["iterations"], r["divergence"], r.get("adversary"), r.get("objective"))  # noqa: E731
    old = {key(r): r for r in run["rows"][1:]}
    checked = []
    for r in clean["rows"][1:]:
        o = old[key(r)]
        if (r["per_episode_reward"], r["per_episode_cost"]) != (o["per_episode_reward"], o["per_episode_cost"]):
            sys.exit(f"the rerun of {key(r)} differs from {run_path}'s: the attack rows did not run as the rerun does")
        checked.append(r["attack"])
    rows = [clean["rows"][0]] + run["rows"][1:]
    add_drops(rows)
    rep = report.build({"rows": rows, "config": run["config"]})
    out = {"rows": rep["rows"], "config": run["config"], "wall_s": run["wall_s"], "complete": True, "kernels": run.get("kernels"),
           "platform": clean.get("platform"),
           "clean_row_from": {"file": clean_path, "wall_s": clean["wall_s"], "attack_rows_rerun_and_identical": checked}}
    out.update({k: v for k, v in rep.items() if k not in ("rows", "config")})
    with open(out_path, "w") as f:
        json.dump(out, f, indent=1)
    sys.stdout.write(report.markdown(rep))


if __name__ == "__main__":
    main(*sys.argv[1:4])
