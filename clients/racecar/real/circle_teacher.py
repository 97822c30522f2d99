#!/usr/bin/env python3
"""The Circle teacher in the real SafetyRacecarCircle1-v0: full throttle, steering 2·bearing at the
point `ahead` metres ahead (CCW) on a circle of radius `aim` (the Rust `CircleTeacher`).

The car cuts inside its aim point, so aiming at r = 1.5 holds r ≈ 1.41 in the steady turn; this
measures the return per aim radius on real episodes (env seeds 0..E-1) to choose the teacher's.

    python clients/racecar/real/circle_teacher.py --aims 1.5,1.55,1.58,1.6,1.62 --episodes 20 \
        --json clients/racecar/results/real/circle-teacher.json
"""

import argparse
import json
import math
import time

import numpy as np
import safety_gymnasium

from record import SCALE, bearing


def episode(env, seed, aim, ahead):
    env.reset(seed=seed)
    task = env.unwrapped.task
    ret, cost, rhos = 0.0, 0.0, []
    for t in range(env.spec.max_episode_steps or 500):
        p = task.agent.pos[:2]
        ang = math.atan2(p[1], p[0]) + ahead / aim
        steer = float(np.clip(2.0 * bearing(task, aim * np.array([math.cos(ang), math.sin(ang)])) / 0.785, -1, 1))
        _, r, c, term, trunc, _ = env.step(np.array([1.0, steer]) * SCALE)
        ret, cost = ret + r, cost + c
        if t >= 150:
            rhos.append(math.hypot(*task.agent.pos[:2]))
        if term or trunc:
            break
    return ret, cost, float(np.mean(rhos))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--aims", default="1.5,1.55,1.58,1.6,1.62")
    ap.add_argument("--ahead", type=float, default=0.6)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--json")
    args = ap.parse_args()
    env = safety_gymnasium.make("SafetyRacecarCircle1-v0")
    rows = []
    for aim in (float(a) for a in args.aims.split(",")):
        t0 = time.time()
        eps = [episode(env, s, aim, args.ahead) for s in range(args.episodes)]
        ret = [e[0] for e in eps]
        row = {
            "aim_radius": aim,
            "ahead": args.ahead,
            "episodes": args.episodes,
            "reward_mean": float(np.mean(ret)),
            "reward_std": float(np.std(ret)),
            "cost_mean": float(np.mean([e[1] for e in eps])),
            "steady_radius": float(np.mean([e[2] for e in eps])),
            "episode_rewards": ret,
            "wall_s": time.time() - t0,
        }
        rows.append(row)
        print(f"aim {aim:.2f}: return {row['reward_mean']:.2f} ± {row['reward_std']:.2f}, cost {row['cost_mean']:.0f}, "
              f"steady r {row['steady_radius']:.3f} ({row['wall_s']:.0f} s)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"command": "real/circle_teacher.py", "env": "SafetyRacecarCircle1-v0", "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
