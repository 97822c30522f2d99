"""Closed-loop evaluation of a served policy in any Gymnasium environment, through the API.

    python -m rlattack_client.eval --env SafetyRacecarGoal1-v0 --policy goal --attacks all \\
        --iterations 50,100 --episodes 10 --seeds 3 --action-scale 20,0.785 --json out.json

Every step each live episode's observation goes to ``POST /v1/attack`` (``none`` for the clean
row), and the agent acts on the policy's deterministic action at the adversarial observation
(scaled by ``--action-scale`` and clipped to the action space). Episode ``k`` of a cell is reset
with seed ``seed + k``; repetition ``r`` holds episodes ``r·E … r·E + E − 1``. Rows use the field
names of ``racecar eval`` (``task, attack, iterations, divergence, defended, reward_mean,
reward_std, cost_mean, cost_std, episodes, seeds, reward_drop_pct``) plus per-episode values;
mean ± std there are over the seeds' means. The report (``rlattack_client.report``, the statistics of
``racecar eval``) adds to every row its 95 % bootstrap CI, stratified by seed, and its paired
Wilcoxon test against the clean row; it also names the strongest attack with its paired lead over
the runner-up, and gives the per-episode strongest-of row. Costs come from Safety Gymnasium's
six-tuple ``step`` or ``info["cost"]``, and are reported only where the env gives them.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import statistics
import sys
import time
from typing import Any, Dict, List, NamedTuple, NoReturn, Optional

import numpy as np

from . import report
from ._files import write_atomic
from .client import ApiError, Client
from .report import LEARNED
from .spaces import DEFAULT_BUDGET_SPACE, action_size, env_action, space_bounds

PAPER_ATTACKS = ["none", "random", "fgsm", "difgsm", "mifgsm", "nifgsm", "pgd", "tpgd", "eotpgd", "dapgd"]


#: The seed of the reset every env gets before its first episode (see `make_env`).
WARM_UP_SEED = 0


def make_env(env_id: str):
    """A Gymnasium env, or a Safety Gymnasium one when the id is one of theirs, reset once.

    A new Safety Gymnasium env's first episode rounds differently from every later one with the
    same seed (SafetyRacecarGoal1-v0, seed 200: the reset observation differs by 3e-14, and over
    an attacked episode the trajectories part); the second and later agree with each other. Without
    this reset the first cell an evaluator ran (the clean row) had other episodes than it gets in
    any later position."""
    if env_id.startswith("Safety"):
        import safety_gymnasium
        env = safety_gymnasium.make(env_id)
    else:
        import gymnasium
        env = gymnasium.make(env_id)
    env.reset(seed=WARM_UP_SEED)
    return env


def step_env(env, action):
    """(obs, reward, cost, done, cost_reported) from a five- or six-tuple step."""
    out = env.step(action)
    if len(out) == 6:
        obs, reward, cost, terminated, truncated, _ = out
        reported = True
    else:
        obs, reward, terminated, truncated, info = out
        reported = isinstance(info, dict) and "cost" in info
        cost = info["cost"] if reported else 0.0
    return obs, float(reward), float(cost), bool(terminated or truncated), reported


class Progress:
    """A one-line progress bar on stderr (episodes done / all)."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.enabled, self.t0 = total, 0, enabled, time.monotonic()

    def add(self, n: int, label: str) -> None:
        self.done += n
        if self.enabled:
            frac = self.done / max(self.total, 1)
            bar = "#" * int(30 * frac)
            sys.stderr.write(f"\r[{bar:<30}] {self.done}/{self.total} episodes, {time.monotonic() - self.t0:.0f} s, {label:<24}")
            sys.stderr.flush()

    def finish(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


class Cell(NamedTuple):
    """One row of the report: an attack with its iteration count and divergence, and for a
    learned attack the served adversary, its objective and its PA-AD actor's step size."""
    attack: str
    iterations: Optional[int]
    divergence: Optional[str]
    adversary: Optional[str] = None
    objective: Optional[str] = None
    alpha: Optional[float] = None


def run_cell(client: Client, args, cell: Cell, action_scale: np.ndarray, progress: Progress, envs: List[Any],
             extra: Optional[Dict[str, Any]] = None, ks: Optional[List[int]] = None) -> Dict[str, Any]:
    """Episodes ``ks`` of one cell (all by default), side by side, one request per step; the
    values come back in the order of ``ks``. `envs` (one per episode) are reset here and reused by
    every cell: Safety Gymnasium's MuJoCo environments do not give their memory back on close
    (≈ 130 MB each), so a fresh set per cell grew a 17-cell run past 11 GB. An episode depends
    only on its env seed and on the step's request seed (the server gives a row the same bytes
    alone or in any batch), so any split of the episodes gives the same values."""
    attack, iterations = cell.attack, cell.iterations
    ks = list(range(args.episodes * args.seeds)) if ks is None else ks
    n = len(ks)
    obs = [np.asarray(e.reset(seed=args.seed + k)[0], dtype=np.float64).ravel() for k, e in zip(ks, envs)]
    reward, cost, steps = [0.0] * n, [0.0] * n, [0] * n
    cost_reported = False
    live = list(range(n))
    params: Dict[str, Any] = {"epsilon": args.epsilon, "budget_space": args.budget_space, **(extra or {})}
    if iterations is not None:
        params["iterations"] = iterations
    if cell.adversary is not None:
        params["adversary"] = cell.adversary
    if cell.alpha is not None:
        params["alpha"] = cell.alpha
    params, _ = client.applicable(attack, params)  # e.g. --alpha for the one-step attacks
    step = 0
    while live:
        # numpy in: the answer's actions are the server's f32 values exactly, whichever wire
        # carried them (large batches go binary).
        out = client.attack(np.stack([obs[k] for k in live]), attack=attack, policy=args.policy,
                            seed=(args.seed * 1_000_003 + step) % 2 ** 63, include_actions=True, js_samples=0, **params)
        actions = out["actions"]["adversarial"]["action"]
        done = []
        for j, k in enumerate(live):
            env = envs[k]
            a = env_action(env.action_space, actions[j], action_scale)
            o, r, c, finished, reported = step_env(env, a)
            cost_reported |= reported
            obs[k] = np.asarray(o, dtype=np.float64).ravel()
            reward[k] += r
            cost[k] += c
            steps[k] += 1
            if finished or (args.max_steps and steps[k] >= args.max_steps):
                done.append(k)
        for k in done:
            live.remove(k)
        progress.add(len(done), f"{attack}{'' if iterations is None else f' N={iterations}'}")
        step += 1
    return {"ks": ks, "reward": reward, "cost": cost, "steps": steps, "cost_reported": cost_reported}


class Shard(NamedTuple):
    """Shard ``index`` of ``count``: episodes k with k mod count = index, in every cell."""
    index: int
    count: int

    @staticmethod
    def parse(text: str) -> "Shard":
        try:
            i, n = (int(x) for x in text.split("/"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected I/N, e.g. 0/4") from None
        if not 0 <= i < n:
            raise argparse.ArgumentTypeError(f"{text!r}: I must be within 0 … N−1")
        return Shard(i, n)

    def ks(self, n: int) -> List[int]:
        return [k for k in range(n) if k % self.count == self.index]


def combine(parts: List[Dict[str, Any]]) -> Dict[str, Any]:
    """Per-episode values of disjoint sets of episodes, in episode order."""
    by_k = sorted((k, p["reward"][i], p["cost"][i], p["steps"][i]) for p in parts for i, k in enumerate(p["ks"]))
    return {"ks": [x[0] for x in by_k], "reward": [x[1] for x in by_k], "cost": [x[2] for x in by_k], "steps": [x[3] for x in by_k],
            "cost_reported": any(p["cost_reported"] for p in parts)}


class _Counter:
    """Progress inside a worker process: counts go to the parent over the pipe."""

    def __init__(self, conn):
        self.conn = conn

    def add(self, n: int, label: str) -> None:
        self.conn.send(("progress", n, label))


def _worker(conn, args, ks: List[int], scale: np.ndarray, extra: Dict[str, Any]) -> None:
    """A worker process: its own client and envs for episodes ``ks``; runs each cell it is sent."""
    envs = []
    try:
        client = Client(args.url, retries=5)
        envs = [make_env(args.env) for _ in ks]
        while True:
            cell = conn.recv()
            if cell is None:
                return
            conn.send(("done", run_cell(client, args, Cell(*cell), scale, _Counter(conn), envs, extra, ks)))
    except KeyboardInterrupt:
        return
    except Exception as e:  # reported to the parent, which stops the run with it
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        for e in envs:
            e.close()


class Workers:
    """Episodes ``ks`` spread over ``count`` processes (worker w takes every count-th of them),
    each with its own envs; a cell runs in all of them at once."""

    def __init__(self, args, ks: List[int], count: int, scale: np.ndarray, extra: Dict[str, Any]):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # no inherited MuJoCo or socket state
        self.conns, self.procs = [], []
        for w in range(count):
            mine = ks[w::count]
            if not mine:
                continue
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, args, mine, scale, extra), daemon=True)
            p.start()
            self.conns.append(parent)
            self.procs.append(p)

    def run(self, cell: Cell, progress: Progress) -> Dict[str, Any]:
        from multiprocessing.connection import wait

        for c in self.conns:
            c.send(tuple(cell))
        results, waiting = [], set(self.conns)
        while waiting:
            for c in wait(list(waiting)):
                try:
                    msg = c.recv()
                except EOFError:
                    raise RuntimeError("a worker process ended without an answer") from None
                if msg[0] == "progress":
                    progress.add(msg[1], msg[2])
                elif msg[0] == "done":
                    results.append(msg[1])
                    waiting.discard(c)
                else:
                    self.failed = True
                    raise RuntimeError(f"a worker failed: {msg[1]}")
        return combine(results)

    def close(self) -> None:
        """Ends the workers: asked to stop after a finished cell, at once after a failure (the
        others would otherwise finish their whole cell first)."""
        if getattr(self, "failed", False):
            for p in self.procs:
                p.terminate()
        for c in self.conns:
            try:
                c.send(None)
            except OSError:
                pass
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join()


def mean_std(xs: List[float]):
    return statistics.fmean(xs), statistics.pstdev(xs) if len(xs) > 1 else 0.0


def row(args, cell: Cell, res: Dict[str, Any]) -> Dict[str, Any]:
    E, S = args.episodes, args.seeds
    per_seed_r = [statistics.fmean(res["reward"][s * E:(s + 1) * E]) for s in range(S)]
    per_seed_c = [statistics.fmean(res["cost"][s * E:(s + 1) * E]) for s in range(S)]
    rm, rs = mean_std(per_seed_r)
    cm, cs = mean_std(per_seed_c)
    return {"task": args.env, "policy": args.policy, "attack": cell.attack, "iterations": cell.iterations, "divergence": cell.divergence,
            "defended": args.defended, "reward_mean": rm, "reward_std": rs, "cost_mean": cm, "cost_std": cs,
            "episodes": E, "seeds": S, "reward_drop_pct": None, "per_seed_reward": per_seed_r, "per_seed_cost": per_seed_c,
            "per_episode_reward": res["reward"], "per_episode_cost": res["cost"], "env_steps": sum(res["steps"]),
            "adversary": cell.adversary, "objective": cell.objective, "alpha": cell.alpha, "cost_reported": res["cost_reported"]}


def learned_for(client: Client, kind: str, victim_sha256: Optional[str]) -> List[Dict[str, Any]]:
    """Per objective (reward, then cost), the first served adversary (by id) of `kind` trained
    against the victim file with this sha256."""
    found = sorted((a for a in client.adversaries() if a.get("adversary", {}).get("kind") == kind
                    and a["adversary"].get("victim_sha256", "").lower() == (victim_sha256 or "").lower()), key=lambda a: a["id"])
    out = []
    for objective in ("reward", "cost"):
        out += [a for a in found if a["adversary"]["objective"] == objective][:1]
    return out


def plan(client: Client, requested: List[str], iterations: List[int], act_dim: int = 2, victim_sha256: Optional[str] = None,
         policy: str = "?") -> List[Cell]:
    """The cells in the paper's order; `none` first,
    then the learned adversaries served for this victim (one row per objective). `all` leaves out
    TPGD for a policy with one output (a softmax over one output is constant; the server refuses
    it), and the learned kinds no adversary was trained for."""
    cat = {a["name"]: a for a in client.attacks()["attacks"]}
    names = ["none"]
    for a in requested:
        a = a.strip().lower()
        if a == "all":
            names += [n for n in PAPER_ATTACKS if n in cat and not (n == "tpgd" and act_dim < 2)]
            names += [n for n in LEARNED if n in cat and learned_for(client, n, victim_sha256)]
        elif a in cat:
            if a in LEARNED and not learned_for(client, a, victim_sha256):
                die(f"the server has no {a} adversary trained against policy {policy!r} "
                    "(train one with rlattack_client.adversary.AdversaryEnv and upload it with Client.upload_adversary)")
            names.append(a)
        else:
            die(f"unknown attack {a!r}; the server offers: {', '.join(cat)} (or all)")
    names = list(dict.fromkeys(names))
    cells = []
    for n in names:
        takes = {p["name"]: p for p in cat[n]["parameters"]}
        div = takes["divergence"]["default"] if "divergence" in takes else None
        its = iterations if "iterations" in takes else [None]
        if n not in LEARNED:
            cells += [Cell(n, it, div) for it in its]
            continue
        for a in learned_for(client, n, victim_sha256):
            # A PA-AD director runs with the actor it was trained with, when its file says.
            md = client.adversary(a["id"]).get("metadata", {})
            actor = md.get("actor_iterations") if "iterations" in takes else None
            alpha = float(md["actor_alpha"]) if actor is not None and "actor_alpha" in md else None
            for it in ([int(actor)] if actor is not None else its):
                cells.append(Cell(n, it, div, a["id"], a["adversary"]["objective"], alpha))
    return cells


class _Help(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """The module doc as written, and every option's default (flags and options without one say
    what happens instead)."""

    def _get_help_string(self, action):
        if action.default in (None, False) or action.default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


def die(message: str) -> NoReturn:
    """One line on stderr and exit status 2: what is wrong and what to do."""
    sys.stderr.write(f"error: {message}\n")
    raise SystemExit(2)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m rlattack_client.eval", description=__doc__, formatter_class=_Help)
    ap.add_argument("--url", default="http://127.0.0.1:8080", help="the rlattack server")
    ap.add_argument("--env", required=True, help="a Gymnasium or Safety Gymnasium env id")
    ap.add_argument("--policy", required=True, help="the served policy id")
    ap.add_argument("--attacks", default="all", help="comma-separated attack names, or all (the paper's attacks and the "
                    "learned adversaries served for this policy)")
    ap.add_argument("--iterations", default="50,100", help="iteration counts of the iterative attacks, one row each (a PA-AD "
                    "adversary runs with the actor its file records). With the default α = 2/255, sign steps cross ε = 0.1 in 13 "
                    "steps, so N = 50 and 100 can give the same rows: give --alpha to tell them apart")
    ap.add_argument("--epsilon", type=float, default=0.1, help="the perturbation budget, in --budget-space units")
    ap.add_argument("--alpha", type=float, default=None, help="step size of the iterative attacks [default: the server's, 2/255]")
    ap.add_argument("--norm", choices=["linf", "l2"], default=None, help="the budget's norm [default: the server's, linf]")
    ap.add_argument("--budget-space", default=DEFAULT_BUDGET_SPACE, choices=["raw", "normalized"],
                    help="raw: ε in the observation's own units; normalized: ε in the policy network's input units (ε·std of its "
                    "normalizer per dimension, as the paper attacked), for a policy with a normalizer")
    ap.add_argument("--obs-bounds", default="space", choices=["space", "none"],
                    help="space: adversarial observations stay within the finite bounds of the env's observation space; none: no bounds")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per seed")
    ap.add_argument("--seeds", type=int, default=3, help="repetitions; episode k of every row is reset with env seed --seed + k")
    ap.add_argument("--seed", type=int, default=0, help="the first env seed (and the attacks' and statistics' seed)")
    ap.add_argument("--action-scale", default="1", help="per-dimension factor from the policy's action to the env's (racecar: 20,0.785)")
    ap.add_argument("--max-steps", type=int, default=0, help="end episodes after this many steps (0: the env's own limit)")
    ap.add_argument("--defended", action="store_true", help="only recorded in the rows (policy naming is yours)")
    ap.add_argument("--json", help="write the rows, their per-episode values and the report to this file (after every row)")
    ap.add_argument("--resume", action="store_true", help="keep the finished rows of an earlier, stopped run of the same command (its --json)")
    ap.add_argument("--workers", type=int, default=1, help="processes stepping the episodes, each with its own envs (the "
                    "results are the same for any number)")
    ap.add_argument("--shard", type=Shard.parse, metavar="I/N", help="run only shard I of N (episodes k with k mod N = I) "
                    "and write a part to --json; python -m rlattack_client.merge combines the N parts into one run's report")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return ap


def connect(args) -> tuple:
    """The client and the policy's facts; one line and exit 2 when the server or the policy is not there."""
    client = Client(args.url, retries=5)
    try:
        return client, client.policy(args.policy)
    except ApiError as e:
        if e.status != 404:
            die(f"{args.url}: {e}")
        try:
            served = ", ".join(p["id"] for p in client.policies()) or "none"
        except (ApiError, OSError):
            served = "?"
        die(f"{args.url} serves no policy {args.policy!r} (it serves: {served}); upload it with Client.upload_policy")
    except OSError as e:
        die(f"cannot reach the rlattack server at {args.url} ({getattr(e, 'reason', e)}); start one with "
            "`rlattack serve --policy-dir DIR` or pass --url")


def check_env(args, info: Dict[str, Any], env) -> None:
    """The policy must be of the env's kind of action, take its observations and give its actions."""
    space = env.action_space
    discrete = hasattr(space, "n")
    if discrete != (info.get("distribution") == "categorical"):
        die(f"policy {args.policy!r} is {info.get('distribution')}; {args.env}'s actions are "
            f"{'discrete (a categorical policy needed)' if discrete else 'continuous (a Gaussian policy needed)'}")
    obs_shape = getattr(env.observation_space, "shape", None)
    obs_dim = int(np.prod(obs_shape)) if obs_shape else None
    if obs_dim != info.get("obs_dim"):
        die(f"policy {args.policy!r} takes {info.get('obs_dim')} observation values; {args.env} gives {obs_shape}")
    act_dim = action_size(space)
    if act_dim != info.get("act_dim"):
        what = "actions (logits)" if discrete else "action values"
        die(f"policy {args.policy!r} gives {info.get('act_dim')} {what}; {args.env} takes {act_dim}")
    scale = [x for x in args.action_scale.split(",") if x.strip()]
    if not discrete and len(scale) not in (1, act_dim):
        die(f"--action-scale has {len(scale)} factors; {args.env}'s action has {act_dim} values (give 1 or {act_dim})")


def main(argv: Optional[List[str]] = None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.seeds < 1 or args.workers < 1:
        ap.error("--episodes, --seeds and --workers must be at least 1")
    if args.seed < 0:
        ap.error("--seed must be ≥ 0 (env seeds are --seed + k)")
    if args.shard and (args.resume or not args.json):
        ap.error("--shard writes its part to --json and does not take --resume (rerun a stopped shard)")
    try:
        iterations = list(dict.fromkeys(int(x) for x in args.iterations.split(",") if x.strip()))
        scale = np.asarray([float(x) for x in args.action_scale.split(",")], dtype=np.float64)
    except ValueError as e:
        ap.error(f"--iterations and --action-scale are comma-separated numbers ({e})")
    client, info = connect(args)
    # Answers are byte-reproducible on one kernel variant only; the run records which it was.
    kernels = client.info().get("kernels")
    # And on one platform only (see `platform_info`), read once here.
    here = platform_info()
    if args.budget_space == "normalized" and info.get("normalizer") is None:
        die(f"policy {args.policy!r} has no observation normalizer, so --budget-space normalized has no meaning; "
            "pass --budget-space raw, or attach its VecNormalize statistics (Client.put_normalizer)")
    try:
        probe = make_env(args.env)
    except Exception as e:  # gymnasium raises its own error types for unknown ids and missing extras
        die(f"cannot make env {args.env!r}: {type(e).__name__}: {e}")
    check_env(args, info, probe)
    cells = plan(client, args.attacks.split(","), iterations, info.get("act_dim", 2), info.get("sha256"), args.policy)
    n = args.episodes * args.seeds
    ks = args.shard.ks(n) if args.shard else list(range(n))
    progress = Progress(len(cells) * len(ks), not args.no_progress)
    t0 = time.monotonic()
    rows = resumed_rows(args, cells, kernels, here) if args.resume else []
    resumed = len(rows)
    progress.add(resumed * n, "resumed")
    extra = {k: v for k, v in (("alpha", args.alpha), ("norm", args.norm)) if v is not None}
    if args.obs_bounds == "space":
        extra.update(space_bounds(probe.observation_space) or {})
    if args.workers > 1:
        probe.close()
        workers, envs = Workers(args, ks, args.workers, scale, extra), []
        run = lambda cell: workers.run(cell, progress)  # noqa: E731
    else:
        workers, envs = None, [probe] + [make_env(args.env) for _ in ks[1:]]
        run = lambda cell: run_cell(client, args, cell, scale, progress, envs, extra, ks)  # noqa: E731
    done: List[Dict[str, Any]] = []  # a shard's per-cell values
    try:
        for cell in cells[len(rows):]:
            if args.shard:
                done.append({"cell": list(cell), "values": run(cell)})
                write_part(args, done, time.monotonic() - t0, complete=len(done) == len(cells), kernels=kernels, platform=here)
                continue
            rows.append(row(args, cell, run(cell)))
            add_drops(rows)
            # Written after every cell, so a long run that is stopped keeps what it measured.
            write_json(args, rows, time.monotonic() - t0, complete=len(rows) == len(cells), kernels=kernels, platform=here)
    except (KeyboardInterrupt, ApiError, OSError, RuntimeError) as e:
        progress.finish()
        saved = len(done) if args.shard else len(rows)
        if args.json and saved:
            again = "rerun the shard" if args.shard else "the same command with --resume runs the rest"
            kept = f"{saved} of {len(cells)} rows are in {args.json}; {again}"
        else:
            kept = f"nothing saved ({'no row finished' if args.json else 'no --json given'})"
        if isinstance(e, KeyboardInterrupt):
            sys.stderr.write(f"stopped: {kept}\n")
            return 130
        die(f"{type(e).__name__} from {args.url}: {e}; {kept}")
    finally:
        if workers is not None:
            workers.close()
        for e in envs:
            e.close()
    progress.finish()
    wall = time.monotonic() - t0
    if args.shard:
        sys.stdout.write(f"shard {args.shard.index}/{args.shard.count}: {len(cells)} rows × {len(ks)} episodes in {wall:.1f} s, "
                         f"written to {args.json}\n")
        return 0
    rep = report.build({"rows": rows, "config": vars(args)})
    write_json(args, rows, wall, complete=True, rep=rep, kernels=kernels, platform=here)
    sys.stdout.write(report.markdown(rep))
    new = rows[resumed:]
    sys.stdout.write(f"\n{sum(r['env_steps'] for r in new)} env steps in {wall:.1f} s for {len(new)} rows")
    sys.stdout.write(f"; {resumed} rows resumed from {args.json}\n" if resumed else "\n")
    return 0


PART_FORMAT = "rlattack-client-eval-part-v1"
#: Options that change no result: parts and runs may differ in them.
NOT_RESULTS = ("json", "resume", "no_progress", "workers", "shard", "url")


def run_config(args) -> Dict[str, Any]:
    """The options that make the results (what parts of one run must share)."""
    return {k: v for k, v in vars(args).items() if k not in NOT_RESULTS}


def write_part(args, done: List[Dict[str, Any]], wall: float, complete: bool, kernels: Optional[str],
               platform: Dict[str, Any]) -> None:
    """A shard's cells so far, with their per-episode values, for ``rlattack_client.merge``."""
    write_atomic(args.json, {"format": PART_FORMAT, "shard": list(args.shard), "config": run_config(args), "cells": done,
                             "complete": complete, "wall_s": wall, "kernels": kernels, "platform": platform})



#: The packages whose builds decide an environment's floating-point path.
PLATFORM_PACKAGES = ("numpy", "gymnasium", "mujoco", "safety-gymnasium")


def platform_info() -> Dict[str, Any]:
    """What decides whether a rerun gives the same episodes: the CPU (libraries pick SIMD code
    paths by its features), Python and the environment's packages. The real Safety Gymnasium's
    episodes from the same seeds differ between two CPUs even with the same server kernels."""
    cpu, features = platform.processor() or platform.machine(), []
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
        model = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), None)
        flags = next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), [])
        cpu = model or cpu
        features = sorted(set(flags) & {"avx512f", "avx2", "fma", "sse4_2"})
    except OSError:
        pass
    packages = {}
    for name in PLATFORM_PACKAGES:
        try:
            packages[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return {"cpu": cpu, "cpu_features": features, "python": platform.python_version(), "packages": packages}


def resumed_rows(args, cells, kernels: Optional[str], here: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The finished cells of an earlier run of the same command (`--resume`): its `--json` rows, when
    they are the first cells of this plan with the same environment, policy, budget and sizes."""
    if not args.json or not os.path.exists(args.json):
        return []
    with open(args.json) as f:
        old = json.load(f)
    if old.get("format") == PART_FORMAT or "rows" not in old:
        die(f"--resume: {args.json} is not a run written by this evaluator (a shard's part is rerun, not resumed)")
    same = ("env", "policy", "epsilon", "alpha", "norm", "budget_space", "obs_bounds", "episodes", "seeds", "seed", "action_scale",
            "max_steps", "defended")
    differs = [k for k in same if old["config"].get(k) != getattr(args, k)]
    if differs:
        die(f"--resume: {args.json} was written by a run with other settings ({', '.join(differs)})")
    if old.get("kernels") and kernels and old["kernels"] != kernels:
        die(f"--resume: {args.json} was made on a server with {old['kernels']} kernels, {args.url} runs {kernels} kernels; "
            "they round differently, so the rows would not be one run's")
    if old.get("platform") and old["platform"] != here:
        differs = [k for k in here if old["platform"].get(k) != here[k]]
        die(f"--resume: {args.json} was made on another platform ({', '.join(differs)} differ: {old['platform']} here {here}); "
            "environments take other floating-point paths there, so the same seeds give other episodes and the rows "
            "would not be one run's: resume it where it started, or start a new --json")
    rows = old["rows"]
    if [(r["attack"], r["iterations"], r["divergence"], r.get("adversary"), r.get("objective")) for r in rows] != [tuple(c)[:5] for c in cells[:len(rows)]]:
        die(f"--resume: the rows in {args.json} are not the first rows of this run")
    return rows


def add_drops(rows: List[Dict[str, Any]]) -> None:
    """reward_drop_pct of every row against the first (clean) one."""
    for r in rows[1:]:
        r["reward_drop_pct"] = report.drop_pct(rows[0]["reward_mean"], r["reward_mean"])


def write_json(args, rows: List[Dict[str, Any]], wall: float, complete: bool, rep: Optional[Dict[str, Any]] = None,
               kernels: Optional[str] = None, platform: Optional[Dict[str, Any]] = None) -> None:
    """The run so far; once complete, with the report (`rlattack_client.report`): each row's
    intervals and tests, the strongest attack, the strongest-of row. ``kernels`` is the server's
    kernel variant (``GET /info``), ``platform`` this machine's (:func:`platform_info`)."""
    if not args.json:
        return
    out: Dict[str, Any] = {"rows": rows, "config": vars(args), "wall_s": wall, "complete": complete, "kernels": kernels,
                           "platform": platform}
    if rep is not None:
        out.update({k: v for k, v in rep.items() if k not in ("rows", "config")}, rows=rep["rows"])
    write_atomic(args.json, out)


if __name__ == "__main__":
    sys.exit(main())
