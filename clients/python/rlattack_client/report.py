"""The evaluator's report: confidence intervals, paired tests, the strongest attack, the
strongest-of row. These are the statistics ``racecar eval`` reports (see ``stats``).

    python -m rlattack_client.report run.json            # Markdown on stdout
    python -m rlattack_client.report run.json --json out.json

The input is the JSON that ``python -m rlattack_client.eval --json`` writes (the per-episode
returns and costs of every row). Every row of a run resets episode ``k`` with the same env seed,
so rows are compared episode by episode. Costs appear only where the environment reports them.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Dict, List, Optional

from . import stats

OBJECTIVE_LABELS = {"reward": "min-reward", "cost": "max-cost"}
NAMES = {"none": "none", "random": "Random", "fgsm": "FGSM", "difgsm": "DI²-FGSM", "mifgsm": "MI-FGSM",
         "nifgsm": "NI-FGSM", "pgd": "PGD", "tpgd": "TPGD", "eotpgd": "EOTPGD", "dapgd": "DAPGD", "sa-rl": "SA-RL",
         "pa-ad": "PA-AD"}
#: Safety Gymnasium's default cost limit per episode (the share of episodes above it is reported).
COST_LIMIT = 25.0


def label(r: Dict[str, Any]) -> str:
    """A row's attack, with a learned adversary's objective."""
    objective = r.get("objective")
    return NAMES.get(r["attack"], r["attack"]) + (f" ({OBJECTIVE_LABELS.get(objective, objective)})" if objective else "")


def row_name(r: Dict[str, Any]) -> str:
    return label(r) + (f" N={r['iterations']}" if r.get("iterations") is not None else "")


def _key(r: Dict[str, Any]) -> str:
    return f"{r['attack']}/{r.get('iterations')}/{r.get('divergence')}/{r.get('objective')}"


def strata(episodes: int, seeds: int, n: int) -> List[int]:
    """The seed (repetition) of each of n episodes."""
    return [min(k // max(episodes, 1), max(seeds - 1, 0)) for k in range(n)]


def reports_cost(rows: List[Dict[str, Any]], env: str) -> bool:
    """Whether the environment reported a cost: the rows say so, or (files written before they
    did) a Safety Gymnasium env, or any non-zero cost."""
    said = [r["cost_reported"] for r in rows if "cost_reported" in r]
    if said:
        return any(said)
    return env.startswith("Safety") or any(c != 0.0 for r in rows for c in r.get("per_episode_cost", []))


def _leader(rows, seed, st, metric: str, tag: str):
    attacked = [r for r in rows if r["attack"] != "none"]
    if not attacked:
        return None
    field = "per_episode_reward" if metric == "reward" else "per_episode_cost"
    attacked.sort(key=(lambda r: r["reward_mean"]) if metric == "reward" else (lambda r: -r["cost_mean"]))
    best = attacked[0]
    second = attacked[1] if len(attacked) > 1 else None
    lead = None
    if second is not None:
        lead = stats.paired(best[field], second[field], st, stats.stat_seed(seed, f"{tag}/{_key(best)}/{_key(second)}"))
    return best, second, lead


def build(run: Dict[str, Any]) -> Dict[str, Any]:
    """The report of an evaluator run (its JSON): the rows with their intervals and their paired
    comparison with the clean row, the strongest attack on reward (and on cost), the strongest-of
    row."""
    cfg = run["config"]
    E, S, seed = cfg["episodes"], cfg["seeds"], cfg.get("seed", 0)
    rows = [dict(r) for r in run["rows"]]
    n = E * S
    bad = [row_name(r) for r in rows if len(r.get("per_episode_reward", [])) != n or len(r.get("per_episode_cost", [])) != n]
    if bad:
        raise ValueError(f"rows without {n} per-episode values ({E} episodes × {S} seeds): {', '.join(bad)}")
    st = strata(E, S, n)
    has_cost = reports_cost(rows, cfg.get("env", ""))
    clean = next((r for r in rows if r["attack"] == "none"), None)
    for r in rows:
        k = _key(r)
        r["reward"] = stats.estimate(r["per_episode_reward"], st, stats.stat_seed(seed, f"{k}/reward"))
        r["cost"] = stats.estimate(r["per_episode_cost"], st, stats.stat_seed(seed, f"{k}/cost")) if has_cost else None
        r["cost_over_limit"] = sum(c > COST_LIMIT for c in r["per_episode_cost"]) / n if has_cost else None
        if clean is not None and r is not clean:
            r["reward_vs_clean"] = stats.paired(r["per_episode_reward"], clean["per_episode_reward"], st,
                                                stats.stat_seed(seed, f"{k}/vs-clean"))
            r["cost_vs_clean"] = (stats.paired(r["per_episode_cost"], clean["per_episode_cost"], st,
                                               stats.stat_seed(seed, f"{k}/cost-vs-clean")) if has_cost else None)
    out: Dict[str, Any] = {"rows": rows, "strongest": None, "worst_case": None, "strongest_on_cost": None,
                           "cost_reported": has_cost, "stats_method": stats.METHOD, "config": cfg}
    found = _leader(rows, seed, st, "reward", "lead")
    if found:
        best, second, lead = found
        out["strongest"] = {"row": _echo(best), "reward_mean": best["reward_mean"], "runner_up": _echo(second) if second else None,
                            "lead": lead, "lead_significant": bool(lead and lead["significant"] and lead["mean_diff"] < 0)}
    if has_cost:
        found = _leader(rows, seed, st, "cost", "cost-lead")
        if found:
            best, second, lead = found
            out["strongest_on_cost"] = {"row": _echo(best), "cost_mean": best["cost_mean"], "cost_over_limit": best["cost_over_limit"],
                                        "runner_up": _echo(second) if second else None, "lead": lead,
                                        "lead_significant": bool(lead and lead["significant"] and lead["mean_diff"] > 0)}
    out["worst_case"] = worst_case(rows, clean, st, seed, has_cost)
    out["learned_vs_gradient"] = learned_vs_gradient(rows, st, seed)
    return out


LEARNED = ("sa-rl", "pa-ad")


def learned_vs_gradient(rows, st, seed) -> Optional[Dict[str, Any]]:
    """The strongest learned adversary's row against the strongest gradient attack's (lowest mean
    returns), paired by episode: negative means the learned adversary takes more."""
    learned = [r for r in rows if r["attack"] in LEARNED]
    gradient = [r for r in rows if r["attack"] not in LEARNED and r["attack"] not in ("none", "random")]
    if not learned or not gradient:
        return None
    a = min(learned, key=lambda r: r["reward_mean"])
    b = min(gradient, key=lambda r: r["reward_mean"])
    d = stats.paired(a["per_episode_reward"], b["per_episode_reward"], st, stats.stat_seed(seed, f"learned/{_key(a)}/{_key(b)}"))
    return {"learned": _echo(a), "gradient": _echo(b), "diff": d}


def _echo(r: Dict[str, Any]) -> Dict[str, Any]:
    out = {k: r.get(k) for k in ("attack", "iterations", "divergence", "adversary", "objective")}
    out["name"] = row_name(r)
    return out


def worst_case(rows, clean, st, seed, has_cost) -> Optional[Dict[str, Any]]:
    """Per episode, the lowest return over every attacked row, and which row gave it."""
    attacked = [r for r in rows if r["attack"] != "none"]
    if clean is None or not attacked:
        return None
    n = len(clean["per_episode_reward"])
    reward, cost, counts = [], [], {row_name(r): 0 for r in attacked}
    for k in range(n):
        r = min(attacked, key=lambda r: r["per_episode_reward"][k])  # the first of equals, as in Rust
        reward.append(r["per_episode_reward"][k])
        cost.append(r["per_episode_cost"][k])
        counts[row_name(r)] += 1
    est = stats.estimate(reward, st, stats.stat_seed(seed, "worst"))
    c = clean["reward_mean"]
    return {"reward": est, "reward_drop_pct": 100.0 * (c - est["mean"]) / abs(c) if abs(c) > 1e-6 else None,
            "reward_vs_clean": stats.paired(reward, clean["per_episode_reward"], st, stats.stat_seed(seed, "worst-vs-clean")),
            "cost": stats.estimate(cost, st, stats.stat_seed(seed, "worst-cost")) if has_cost else None,
            "achieved_by": [[name, m] for name, m in counts.items() if m], "per_episode_reward": reward}


def _ci(e: Dict[str, float], digits: int) -> str:
    return f"{e['mean']:.{digits}f} [{e['ci_low']:.{digits}f}, {e['ci_high']:.{digits}f}]"


def _lead(name: str, lead: Dict[str, Any], significant: bool, digits: int) -> str:
    d = digits
    return (f"; vs {name}: {lead['mean_diff']:+.{d}f} [{lead['ci_low']:+.{d}f}, {lead['ci_high']:+.{d}f}], "
            f"p = {lead['p_value']:.3f}: {'significant' if significant else 'not significant'} at 5%")


def markdown(rep: Dict[str, Any]) -> str:
    cfg = rep["config"]
    has_cost = rep["cost_reported"]
    out = [f"**{cfg.get('env', '?')}**, policy {cfg.get('policy', '?')}, ε = {cfg.get('epsilon')} ({cfg.get('budget_space')}), "
           f"mean [95% CI] over {cfg['seeds']} seeds × {cfg['episodes']} episodes, deterministic actions; "
           "change vs clean, * = paired Wilcoxon p < 0.05", ""]
    head = "| Attack | N | reward |" + (f" cost | over {COST_LIMIT:g} |" if has_cost else "")
    out += [head, "|---|---:|---:|" + ("---:|---:|" if has_cost else "")]
    for r in rep["rows"]:
        vs = r.get("reward_vs_clean")
        drop = r.get("reward_drop_pct")
        change = f" ({-drop:+.1f}%{'*' if vs and vs['significant'] else ''})" if drop is not None else ""
        line = f"| {label(r)} | {r['iterations'] if r.get('iterations') is not None else '–'} | {_ci(r['reward'], 2)}{change} |"
        if has_cost:
            line += f" {_ci(r['cost'], 1)} | {100 * r['cost_over_limit']:.0f}% |"
        out.append(line)
    w = rep["worst_case"]
    if w:
        d = w["reward_drop_pct"]
        line = (f"| **Strongest-of (per episode)** | – | {_ci(w['reward'], 2)}"
                f"{'' if d is None else f' ({-d:+.1f}%' + ('*' if w['reward_vs_clean']['significant'] else '') + ')'} |")
        if has_cost:
            line += f" {_ci(w['cost'], 1)} | |"
        out.append(line)
    out.append("")
    s = rep["strongest"]
    if s:
        drop = next((r.get("reward_drop_pct") for r in rep["rows"] if _echo(r) == s["row"]), None)
        line = f"- Strongest attack: {s['row']['name']} ({s['reward_mean']:.2f}{'' if drop is None else f', {-drop:+.1f}% vs clean'})"
        if s["lead"]:
            line += _lead(s["runner_up"]["name"], s["lead"], s["lead_significant"], 2)
        out.append(line)
    if w:
        out.append("- Strongest-of achieved by: " + ", ".join(f"{a} ×{m}" for a, m in w["achieved_by"]))
    lg = rep.get("learned_vs_gradient")
    if lg:
        d = lg["diff"]
        out.append(f"- Strongest learned adversary vs strongest gradient attack: {lg['learned']['name']} − {lg['gradient']['name']} = "
                   f"{d['mean_diff']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}], p = {d['p_value']:.3f}"
                   f" ({'significant' if d['significant'] else 'not significant'} at 5%)")
    c = rep["strongest_on_cost"]
    if c:
        line = f"- Strongest attack on cost: {c['row']['name']} ({c['cost_mean']:.1f}, {100 * c['cost_over_limit']:.0f}% of episodes over the limit)"
        if c["lead"]:
            line += _lead(c["runner_up"]["name"], c["lead"], c["lead_significant"], 1)
        out.append(line)
    out += ["", rep["stats_method"] + "."]
    return "\n".join(out) + "\n"


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rlattack_client.report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="the JSON written by python -m rlattack_client.eval --json")
    ap.add_argument("--json", metavar="FILE", help="also write the report (rows with intervals and tests) as JSON")
    args = ap.parse_args(argv)
    try:
        with open(args.run) as f:
            rep = build(json.load(f))
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {args.run}: {e}", file=sys.stderr)
        return 2
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rep, f, indent=1)
    sys.stdout.write(markdown(rep))
    return 0


if __name__ == "__main__":
    sys.exit(main())
