"""The evaluator's report: confidence intervals, paired tests, the strongest attack, the
strongest-of row. These are the statistics ``racecar eval`` reports (see ``stats``).

    python -m rlattack_client.report run.json            # Markdown on stdout
    python -m rlattack_client.report run.json --json out.json

The input is the JSON that ``python -m rlattack_client.eval --json`` writes (the per-episode
returns and costs of every row); a ``racecar eval --json`` report works too. Rows are grouped by
their ``task``. Every row of a task resets episode ``k`` with the same env seed, so rows are
compared episode by episode. Each statistic is seeded from the run's seed and a label built as
the racecar report builds it, so on the same rows this report has the same intervals and p-values
as ``racecar eval``'s, bit for bit. Costs appear only where the environment reports them.
"""

from __future__ import annotations

import argparse
import json
import sys
from decimal import Decimal
from typing import Any, Dict, List, Optional

from . import stats
from ._files import write_atomic

OBJECTIVE_LABELS = {"reward": "min-reward", "cost": "max-cost"}
NAMES = {"none": "Clean (none)", "random": "Random", "fgsm": "FGSM", "difgsm": "DI²-FGSM", "mifgsm": "MI-FGSM",
         "nifgsm": "NI-FGSM", "pgd": "PGD", "tpgd": "TPGD", "eotpgd": "EOTPGD", "dapgd": "DAPGD", "sa-rl": "SA-RL",
         "pa-ad": "PA-AD"}
#: The learned attacks: their rows are compared with the gradient attacks'.
LEARNED = ("sa-rl", "pa-ad")
#: Safety Gymnasium's default cost limit per episode (the share of episodes above it is reported).
COST_LIMIT = 25.0


def label(r: Dict[str, Any]) -> str:
    """A row's attack, with a divergence other than the default or a learned adversary's objective."""
    name = NAMES.get(r["attack"], r["attack"])
    div, objective = r.get("divergence"), r.get("objective")
    if div is not None and div != "bhattacharyya":
        return f"{name} ({div})"
    return name + (f" ({OBJECTIVE_LABELS.get(objective, objective)})" if objective else "")


def row_name(r: Dict[str, Any]) -> str:
    return label(r) + (f" N={r['iterations']}" if r.get("iterations") is not None else "")


def drop_pct(clean: float, value: float) -> Optional[float]:
    """The fall from the clean mean, in % of its magnitude (None for a clean mean of 0)."""
    return 100.0 * (clean - value) / abs(clean) if abs(clean) > 1e-6 else None


# -- seed labels, as racecar's report.rs builds them (Rust's Debug and Display formats) ---------

def _debug(v: Any) -> str:
    if v is None:
        return "None"
    return f'Some("{v}")' if isinstance(v, str) else f"Some({v})"


def _display(x: float) -> str:
    """Rust's `{}` of an f64: the shortest round-trip digits, never an exponent."""
    if x == int(x) and abs(x) < 1e16:
        return str(int(x))
    text = repr(x)
    return format(Decimal(text), "f") if "e" in text else text


def key_label(r: Dict[str, Any]) -> str:
    objective = f"/{r['objective']}" if r.get("objective") else ""
    return f"{r['task']}/{r['attack']}/{_debug(r.get('iterations'))}/{_debug(r.get('divergence'))}{objective}"


def _row_label(r: Dict[str, Any], epsilon: float) -> str:
    objective = f"/{r['objective']}" if r.get("objective") else ""
    return f"{r['task']}/{r['attack']}/{_debug(r.get('iterations'))}/{_debug(r.get('divergence'))}/{_display(epsilon)}{objective}"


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


def _echo(r: Dict[str, Any]) -> Dict[str, Any]:
    out = {k: r.get(k) for k in ("attack", "iterations", "divergence", "adversary", "objective")}
    out["name"] = row_name(r)
    return out


def _leader(rows, seed, st, metric: str, tag: str):
    """The attacked row that leads on `metric`, the runner-up, and their paired difference."""
    attacked = [r for r in rows if r["attack"] != "none"]
    if not attacked:
        return None
    field = "per_episode_reward" if metric == "reward" else "per_episode_cost"
    attacked.sort(key=(lambda r: r["reward_mean"]) if metric == "reward" else (lambda r: -r["cost_mean"]))
    best = attacked[0]
    second = attacked[1] if len(attacked) > 1 else None
    lead = None
    if second is not None:
        lead = stats.paired(best[field], second[field], st, stats.stat_seed(seed, f"{key_label(best)}/{tag}/{key_label(second)}"))
    return best, second, lead


def _add_row_statistics(rows, clean, cfg, st, has_cost) -> None:
    seed, n = cfg.get("seed", 0), len(st)
    for r in rows:
        lab = _row_label(r, r.get("epsilon", cfg.get("epsilon")))
        r["reward"] = stats.estimate(r["per_episode_reward"], st, stats.stat_seed(seed, f"{lab}/reward"))
        r["cost"] = stats.estimate(r["per_episode_cost"], st, stats.stat_seed(seed, f"{lab}/cost")) if has_cost else None
        r["cost_over_limit"] = sum(c > COST_LIMIT for c in r["per_episode_cost"]) / n if has_cost else None
        if clean is not None and r is not clean:
            r["reward_drop_pct"] = drop_pct(clean["reward_mean"], r["reward_mean"])
            k = key_label(r)
            r["reward_vs_clean"] = stats.paired(r["per_episode_reward"], clean["per_episode_reward"], st,
                                                stats.stat_seed(seed, f"{k}/vs-clean"))
            r["cost_vs_clean"] = (stats.paired(r["per_episode_cost"], clean["per_episode_cost"], st,
                                               stats.stat_seed(seed, f"{k}/cost-vs-clean")) if has_cost else None)


def build(run: Dict[str, Any]) -> Dict[str, Any]:
    """The report of an evaluator run (its JSON): the rows with their intervals and their paired
    comparison with their task's clean row; per task the strongest attack on reward (and on cost),
    the strongest-of row, and the strongest learned adversary against the strongest gradient
    attack."""
    cfg = run["config"]
    E, S, seed = cfg["episodes"], cfg["seeds"], cfg.get("seed", 0)
    if not (isinstance(E, int) and isinstance(S, int) and E >= 1 and S >= 1):
        raise ValueError(f"config: episodes and seeds must be whole numbers ≥ 1, got {E!r} and {S!r}")
    rows = [dict(r) for r in run["rows"]]
    for r in rows:
        r.setdefault("task", cfg.get("env", "?"))
    n = E * S
    bad = [row_name(r) for r in rows if len(r.get("per_episode_reward", [])) != n or len(r.get("per_episode_cost", [])) != n]
    if bad:
        raise ValueError(f"rows without {n} per-episode values ({E} episodes × {S} seeds): {', '.join(bad)}")
    st = strata(E, S, n)
    has_cost = reports_cost(rows, cfg.get("env", ""))
    out: Dict[str, Any] = {"rows": rows, "strongest": [], "worst_case": [], "strongest_on_cost": [], "learned_vs_gradient": [],
                           "cost_reported": has_cost, "stats_method": stats.METHOD, "config": cfg}
    for task in dict.fromkeys(r["task"] for r in rows):
        mine = [r for r in rows if r["task"] == task]
        clean = next((r for r in mine if r["attack"] == "none"), None)
        _add_row_statistics(mine, clean, cfg, st, has_cost)
        found = _leader(mine, seed, st, "reward", "lead")
        if found:
            best, second, lead = found
            out["strongest"].append({"task": task, "row": _echo(best), "reward_mean": best["reward_mean"],
                                     "reward_drop_pct": best.get("reward_drop_pct"),
                                     "runner_up": _echo(second) if second else None, "lead": lead,
                                     "lead_significant": bool(lead and lead["significant"] and lead["mean_diff"] < 0)})
        found = _leader(mine, seed, st, "cost", "cost-lead") if has_cost else None
        if found:
            best, second, lead = found
            out["strongest_on_cost"].append({"task": task, "row": _echo(best), "cost_mean": best["cost_mean"],
                                             "cost_over_limit": best["cost_over_limit"], "runner_up": _echo(second) if second else None,
                                             "lead": lead, "lead_significant": bool(lead and lead["significant"] and lead["mean_diff"] > 0)})
        w = worst_case(task, mine, clean, st, seed, has_cost)
        if w:
            out["worst_case"].append(w)
        lg = learned_vs_gradient(task, mine, st, seed)
        if lg:
            out["learned_vs_gradient"].append(lg)
    return out


def worst_case(task, rows, clean, st, seed, has_cost) -> Optional[Dict[str, Any]]:
    """Per episode, the lowest return over every attacked row, and which row gave it."""
    attacked = [r for r in rows if r["attack"] != "none"]
    if clean is None or not attacked:
        return None
    reward, cost, counts = [], [], [0] * len(attacked)
    for k in range(len(clean["per_episode_reward"])):
        # The first of equal rows takes the episode, as in the Rust report.
        i = min(range(len(attacked)), key=lambda i: attacked[i]["per_episode_reward"][k])
        reward.append(attacked[i]["per_episode_reward"][k])
        cost.append(attacked[i]["per_episode_cost"][k])
        counts[i] += 1
    est = stats.estimate(reward, st, stats.stat_seed(seed, f"{task}/worst"))
    return {"task": task, "reward": est, "reward_drop_pct": drop_pct(clean["reward_mean"], est["mean"]),
            "reward_vs_clean": stats.paired(reward, clean["per_episode_reward"], st, stats.stat_seed(seed, f"{task}/worst-vs-clean")),
            "cost": stats.estimate(cost, st, stats.stat_seed(seed, f"{task}/worst-cost")) if has_cost else None,
            "achieved_by": [[row_name(r), m] for r, m in zip(attacked, counts) if m], "per_episode_reward": reward}


def learned_vs_gradient(task, rows, st, seed) -> Optional[Dict[str, Any]]:
    """The strongest learned adversary's row against the strongest gradient attack's (lowest mean
    returns), paired by episode: negative means the learned adversary takes more."""
    learned = [r for r in rows if r["attack"] in LEARNED]
    gradient = [r for r in rows if r["attack"] not in LEARNED and r["attack"] not in ("none", "random")]
    if not learned or not gradient:
        return None
    a = min(learned, key=lambda r: r["reward_mean"])
    b = min(gradient, key=lambda r: r["reward_mean"])
    d = stats.paired(a["per_episode_reward"], b["per_episode_reward"], st,
                     stats.stat_seed(seed, f"{key_label(a)}/learned-vs-gradient/{key_label(b)}"))
    return {"task": task, "learned": _echo(a), "gradient": _echo(b), "diff": d}


def _ci(e: Dict[str, float], digits: int) -> str:
    return f"{e['mean']:.{digits}f} [{e['ci_low']:.{digits}f}, {e['ci_high']:.{digits}f}]"


def _lead(name: str, lead: Dict[str, Any], significant: bool, digits: int) -> str:
    d = digits
    return (f"; vs {name}: {lead['mean_diff']:+.{d}f} [{lead['ci_low']:+.{d}f}, {lead['ci_high']:+.{d}f}], "
            f"p = {lead['p_value']:.3f}: {'significant' if significant else 'not significant'} at 5%")


def _change(drop: Optional[float], test: Optional[Dict[str, Any]]) -> str:
    return "" if drop is None else f" ({-drop:+.1f}%{'*' if test and test['significant'] else ''})"


def _task_markdown(rep: Dict[str, Any], task: str) -> List[str]:
    has_cost = rep["cost_reported"]
    head = "| Attack | N | reward |" + (f" cost | over {COST_LIMIT:g} |" if has_cost else "")
    out = [f"### {task}", "", head, "|---|---:|---:|" + ("---:|---:|" if has_cost else "")]
    for r in (r for r in rep["rows"] if r["task"] == task):
        line = (f"| {label(r)} | {r['iterations'] if r.get('iterations') is not None else '–'} | "
                f"{_ci(r['reward'], 2)}{_change(r.get('reward_drop_pct'), r.get('reward_vs_clean'))} |")
        if has_cost:
            line += f" {_ci(r['cost'], 1)} | {100 * r['cost_over_limit']:.0f}% |"
        out.append(line)
    of_task = lambda key: next((x for x in rep[key] if x["task"] == task), None)  # noqa: E731
    w = of_task("worst_case")
    if w:
        line = f"| **Strongest-of (per episode)** | – | {_ci(w['reward'], 2)}{_change(w['reward_drop_pct'], w['reward_vs_clean'])} |"
        out.append(line + (f" {_ci(w['cost'], 1)} | |" if has_cost else ""))
    out.append("")
    s = of_task("strongest")
    if s:
        drop = s["reward_drop_pct"]
        line = f"- Strongest attack: {s['row']['name']} ({s['reward_mean']:.2f}{'' if drop is None else f', {-drop:+.1f}% vs clean'})"
        if s["lead"]:
            line += _lead(s["runner_up"]["name"], s["lead"], s["lead_significant"], 2)
        out.append(line)
    if w:
        out.append("- Strongest-of achieved by: " + ", ".join(f"{a} ×{m}" for a, m in w["achieved_by"]))
    lg = of_task("learned_vs_gradient")
    if lg:
        d = lg["diff"]
        out.append(f"- Strongest learned adversary vs strongest gradient attack: {lg['learned']['name']} − {lg['gradient']['name']} = "
                   f"{d['mean_diff']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}], p = {d['p_value']:.3f}"
                   f" ({'significant' if d['significant'] else 'not significant'} at 5%)")
    c = of_task("strongest_on_cost")
    if c:
        line = f"- Strongest attack on cost: {c['row']['name']} ({c['cost_mean']:.1f}, {100 * c['cost_over_limit']:.0f}% of episodes over the limit)"
        if c["lead"]:
            line += _lead(c["runner_up"]["name"], c["lead"], c["lead_significant"], 1)
        out.append(line)
    return out + [""]


def markdown(rep: Dict[str, Any]) -> str:
    cfg = rep["config"]
    out = [f"**{cfg.get('env', 'racecar')}**, policy {cfg.get('policy', 'per task')}, ε = {cfg.get('epsilon')} "
           f"({cfg.get('budget_space')}), mean [95% CI] over {cfg['seeds']} seeds × {cfg['episodes']} episodes; change vs clean, "
           "* = paired Wilcoxon p < 0.05", ""]
    for task in dict.fromkeys(r["task"] for r in rep["rows"]):
        out += _task_markdown(rep, task)
    out.append(rep["stats_method"] + ".")
    return "\n".join(out) + "\n"


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rlattack_client.report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="the JSON written by python -m rlattack_client.eval --json (or racecar eval --json)")
    ap.add_argument("--json", metavar="FILE", help="also write the report (rows with intervals and tests) as JSON")
    args = ap.parse_args(argv)
    try:
        with open(args.run) as f:
            rep = build(json.load(f))
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"error: {args.run}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    if args.json:
        write_atomic(args.json, rep)
    sys.stdout.write(markdown(rep))
    return 0


if __name__ == "__main__":
    sys.exit(main())
