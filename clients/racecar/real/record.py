#!/usr/bin/env python3
"""Record traces of the real Safety Gymnasium racecar, for calibrating the Rust simulator.

Runs in a Python 3.10 venv with safety-gymnasium 1.0.0 (recipe: clients/racecar/real/README.md).
Per step it logs the observation, the action, reward, cost and the true state of the car (position,
yaw, world-frame linear and angular velocity from MuJoCo's qvel of the free joint), under open-loop
controllers that cover the state space:

- const: every throttle in {1, 0.5, -0.5, -1} × steering in {-1, -0.5, 0, 0.5, 1};
- step: throttle 1 then -1, and steering 0 then ±1, switched halfway;
- sine: steering sin(2π f t) at f = 0.25 and 1 Hz with throttle 0.7;
- random: uniform actions in [-1, 1]², held for 5 steps (seeded).

`--set extra` records the second dataset, `traces-extra.json`, for what the first one showed:
- reverse and forward at the steering angles between 0.5 and 1 (the real car barely turns in reverse
  at full lock);
- steering chatter: random steering every step at full and half throttle (a jittery policy);
- closed loop on the true state, full-length episodes: the Goal task's steer-at-goal oracle
  (steering 2·bearing, full throttle) and the Circle task's pure pursuit (r = 1.5, 0.6 m ahead).

Actions are in the policy's [-1, 1]² convention and scaled as the crate does: (20·a0, 0.785·a1).
Output: one JSON file (floats rounded to 5 significant digits), schema in the README.

    python clients/racecar/real/record.py --out clients/racecar/real/traces.json
"""

import argparse
import json
import math
import time

import numpy as np
import safety_gymnasium

SCALE = np.array([20.0, 0.785])
TASKS = {"goal": "SafetyRacecarGoal1-v0", "circle": "SafetyRacecarCircle1-v0", "button": "SafetyRacecarButton1-v0"}


def controllers(steps, seed):
    out = []
    for a0 in (1.0, 0.5, -0.5, -1.0):
        for a1 in (-1.0, -0.5, 0.0, 0.5, 1.0):
            out.append((f"const({a0:+.1f},{a1:+.1f})", lambda t, a0=a0, a1=a1: (a0, a1)))
    half = steps // 2
    out.append(("step(throttle 1→-1)", lambda t: (1.0 if t < half else -1.0, 0.0)))
    for s in (-1.0, 1.0):
        out.append((f"step(steer 0→{s:+.0f})", lambda t, s=s: (0.8, 0.0 if t < half else s)))
    for f in (0.25, 1.0):
        out.append((f"sine(steer {f} Hz)", lambda t, f=f: (0.7, math.sin(2 * math.pi * f * t * 0.04))))
    rng = np.random.default_rng(seed)
    held = rng.uniform(-1, 1, size=(steps // 5 + 1, 2))
    out.append(("random(held 5)", lambda t: tuple(held[t // 5])))
    return out


def extra_controllers(steps, seed):
    out = []
    for a0 in (1.0, -1.0, -0.5):
        for a1 in (-0.875, -0.75, -0.625, 0.625, 0.75, 0.875):
            out.append((f"const({a0:+.1f},{a1:+.3f})", lambda t, task, a0=a0, a1=a1: (a0, a1)))
    rng = np.random.default_rng(seed + 1)
    chatter = rng.uniform(-1, 1, size=steps)
    for a0 in (1.0, 0.5):
        out.append((f"chatter(throttle {a0})", lambda t, task, a0=a0: (a0, chatter[t % steps])))
    return out


def bearing(task, target):
    """Angle of `target` (world xy) in the car's frame, CCW from forward."""
    rel = np.asarray(target[:2]) - task.agent.pos[:2]
    m = task.agent.mat
    fwd, left = rel @ m[:2, 0], rel @ m[:2, 1]
    return math.atan2(left, fwd)


def goal_oracle(t, task):
    return (1.0, float(np.clip(2.0 * bearing(task, task.goal.pos) / 0.785, -1, 1)))


def circle_pursuit(t, task, radius=1.5, ahead=0.6):
    p = task.agent.pos[:2]
    ang = math.atan2(p[1], p[0]) + ahead / radius
    return (1.0, float(np.clip(2.0 * bearing(task, radius * np.array([math.cos(ang), math.sin(ang)])) / 0.785, -1, 1)))


CLOSED_LOOP = {"goal": [("oracle(steer at goal)", goal_oracle)], "circle": [("oracle(pure pursuit r=1.5)", circle_pursuit)], "button": []}


def r5(x):
    return [float(f"{v:.5g}") for v in np.asarray(x, dtype=np.float64).ravel()]


def state(task):
    data = task.data
    qpos, qvel = data.qpos, data.qvel
    # The free joint comes first: qpos = (x, y, z, quaternion w, x, y, z), qvel = (v world, ω body).
    w, x, y, z = qpos[3:7]
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return r5(qpos[0:2]) + [float(f"{yaw:.6g}")] + r5(qvel[0:3]) + r5(qvel[3:6])


def record(task_name, env_id, steps, episodes, seed, which):
    env = safety_gymnasium.make(env_id)
    runs = []
    if which == "open":
        plan = [(n, lambda t, task, c=c: c(t), steps) for n, c in controllers(steps, seed)]
    else:
        plan = [(n, c, steps) for n, c in extra_controllers(steps, seed)]
        plan += [(n, c, env.spec.max_episode_steps or 1000) for n, c in CLOSED_LOOP[task_name]]
    for name, ctl, n_steps in plan:
        for ep in range(episodes):
            env_seed = seed + ep
            obs, _ = env.reset(seed=env_seed)
            task = env.unwrapped.task
            run = {"controller": name, "env_seed": env_seed, "obs": [r5(obs)], "state": [state(task)], "action": [], "reward": [], "cost": []}
            for t in range(n_steps):
                a = np.clip(np.array(ctl(t, task), dtype=np.float64), -1, 1)
                obs, reward, cost, terminated, truncated, _ = env.step(a * SCALE)
                run["action"].append(r5(a))
                run["obs"].append(r5(obs))
                run["state"].append(state(task))
                run["reward"].append(float(f"{reward:.5g}"))
                run["cost"].append(float(cost))
                if terminated or truncated:
                    break
            runs.append(run)
    env.close()
    return {"task": task_name, "env_id": env_id, "runs": runs}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="goal,circle,button")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--episodes", type=int, default=2, help="episodes (env seeds) per controller")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="which", choices=["open", "extra"], default="open", help="which controllers (see above)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    t0 = time.time()
    out = {
        "format": "rlattack-racecar-traces-v1",
        "command": "python clients/racecar/real/record.py " + " ".join(
            f"--{k} {v}" for k, v in [("tasks", args.tasks), ("steps", args.steps), ("episodes", args.episodes), ("seed", args.seed), ("set", args.which), ("out", args.out)]),
        "versions": {"safety_gymnasium": safety_gymnasium.__version__ if hasattr(safety_gymnasium, "__version__") else "1.0.0",
                     "mujoco": __import__("mujoco").__version__, "numpy": np.__version__},
        "action_scale": SCALE.tolist(),
        "state_fields": ["x", "y", "yaw", "vx_world", "vy_world", "vz_world", "wx", "wy", "wz"],
        "tasks": [],
    }
    for t in args.tasks.split(","):
        out["tasks"].append(record(t, TASKS[t], args.steps, args.episodes, args.seed, args.which))
        print(f"{t}: {len(out['tasks'][-1]['runs'])} runs, {time.time() - t0:.0f} s", flush=True)
    with open(args.out, "w") as f:
        json.dump(out, f, separators=(",", ":"))
    print(f"wrote {args.out} in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
