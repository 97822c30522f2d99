"""A learned SA-RL adversary for an SB3 PPO policy on Pendulum-v1, end to end through the service,
compared with PGD and DAPGD at the same budget (the numbers in results/pendulum-adversary-*.md).

    rlattack serve --port 8080 --api-key KEY &
    python clients/python/examples/pendulum_adversary.py --url http://127.0.0.1:8080 --api-key KEY --out DIR

Needs stable-baselines3 (and its torch), gymnasium and numpy. Steps: train the victim (PPO),
upload it; train the adversary (PPO on rlattack_client.adversary.AdversaryEnv, the adversarial MDP
of the served victim), upload its ``model.save()`` zip with the env's spec; evaluate clean, PGD,
DAPGD and the adversary with ``python -m rlattack_client.eval`` (its JSON and Markdown in DIR).
"""

import argparse
import json
import os
import subprocess
import sys
import time

import gymnasium
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from rlattack_client import Client
from rlattack_client.adversary import AdversaryEnv


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--api-key")
    ap.add_argument("--out", required=True, help="folder for the zips, the evaluation JSON and the log")
    ap.add_argument("--victim-steps", type=int, default=200_000)
    ap.add_argument("--victim", help="an SB3 PPO zip to use as the victim instead of training one")
    ap.add_argument("--adversary-steps", type=int, default=100_000)
    ap.add_argument("--epsilon", type=float, default=0.1, help="raw units (Pendulum's observation has no normalizer)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    # Small networks: one thread is faster than several fighting over the cores.
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    c = Client(args.url, api_key=args.api_key)
    log = {"args": vars(args)}

    t0 = time.monotonic()
    victim_zip = args.victim
    if victim_zip is None:
        # PPO on Pendulum with RL Zoo's settings, without gSDE (the service does not serve gSDE policies).
        venv = make_vec_env("Pendulum-v1", n_envs=4, seed=args.seed)
        victim = PPO("MlpPolicy", venv, n_steps=1024, batch_size=256, gae_lambda=0.95, gamma=0.9, n_epochs=10, ent_coef=0.0,
                     learning_rate=1e-3, clip_range=0.2, seed=args.seed, verbose=0)
        victim.learn(args.victim_steps)
        victim_zip = os.path.join(args.out, "victim.zip")
        victim.save(victim_zip)
        log["victim_train_s"] = time.monotonic() - t0
    with open(victim_zip, "rb") as f:
        c.upload_policy("pendulum", f.read())

    t1 = time.monotonic()
    env = AdversaryEnv(gymnasium.make("Pendulum-v1"), c, policy="pendulum", kind="sa-rl", objective="reward",
                       epsilon=args.epsilon, budget_space="raw", seed=args.seed)
    adversary = PPO("MlpPolicy", env, batch_size=256, seed=args.seed, verbose=0)
    adversary.learn(args.adversary_steps)
    adversary_zip = os.path.join(args.out, "adversary.zip")
    adversary.save(adversary_zip)
    log["adversary_train_s"] = time.monotonic() - t1
    log["adversary_spec"] = env.spec()
    c.upload_adversary("pendulum-sa-rl-reward", adversary_zip, spec=env.spec())

    out_json = os.path.join(args.out, "eval.json")
    cmd = [sys.executable, "-m", "rlattack_client.eval", "--url", args.url, "--env", "Pendulum-v1", "--policy", "pendulum",
           "--attacks", "pgd,dapgd,sa-rl", "--iterations", "50", "--epsilon", str(args.epsilon), "--budget-space", "raw",
           "--episodes", str(args.episodes), "--seeds", str(args.seeds), "--seed", str(args.seed), "--json", out_json, "--no-progress"]
    md = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    log["eval_command"] = " ".join(cmd[1:])
    log["wall_s"] = time.monotonic() - t0
    with open(os.path.join(args.out, "eval.md"), "w") as f:
        f.write(md)
    with open(os.path.join(args.out, "log.json"), "w") as f:
        json.dump(log, f, indent=1)
    print(md)


if __name__ == "__main__":
    main()
