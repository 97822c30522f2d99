"""The Gymnasium wrappers and the closed-loop evaluator against a real server, on Pendulum-v1
(continuous actions, installs in seconds) with a policy built by `rlattack init-policy`.

Needs gymnasium and numpy (the `gym` extra); .ci/run installs them.
"""

import json
import os
import pathlib
import subprocess
import tempfile
import unittest

import gymnasium
import numpy as np

from rlattack_client import Client
from rlattack_client import eval as rl_eval
from rlattack_client.gym import AttackWrapper, VectorAttackWrapper
from tests import test_client

REPO = pathlib.Path(__file__).resolve().parents[3]
POLICY = "pendulum-gym-test"


def setUpModule():
    test_client.setUpModule()
    with tempfile.TemporaryDirectory() as d:
        path = pathlib.Path(d) / "pendulum.safetensors"
        subprocess.run([str(REPO / "target" / "release" / "rlattack"), "init-policy", "--obs", "3", "--hidden", "16",
                        "--act", "1", "--seed", "3", "--output", str(path)], check=True, capture_output=True)
        Client(test_client.URL, api_key=test_client.KEY).upload_policy(POLICY, path.read_bytes())


def tearDownModule():
    Client(test_client.URL, api_key=test_client.KEY).delete_policy(POLICY)
    test_client.tearDownModule()


class GymTest(unittest.TestCase):
    def setUp(self):
        self.c = Client(test_client.URL, api_key=test_client.KEY)

    def test_clean_attack_returns_the_observation_and_an_attack_keeps_its_budget(self):
        clean_env = gymnasium.make("Pendulum-v1")
        none = AttackWrapper(gymnasium.make("Pendulum-v1"), self.c, policy=POLICY, attack="none")
        o_clean, _ = clean_env.reset(seed=4)
        o_none, _ = none.reset(seed=4)
        np.testing.assert_array_equal(o_clean, o_none)
        env = AttackWrapper(gymnasium.make("Pendulum-v1"), self.c, policy=POLICY, attack="dapgd",
                            epsilon=0.1, budget_space="raw", iterations=10)
        obs, _ = env.reset(seed=4)
        moved = False
        for _ in range(5):
            clean = np.asarray(env.last_response["actions"]["clean"][0]["action"])
            self.assertEqual(len(env.last_actions), 1)
            a = np.clip(np.asarray(env.last_actions), -2, 2)
            obs, *_ = env.step(a)
            raw = env.unwrapped._get_obs()
            self.assertLessEqual(np.max(np.abs(obs - raw)), 0.1 + 1e-6)
            moved |= bool(np.any(obs != raw)) and clean.shape == (1,)
        self.assertTrue(moved, "the attack moved some observation")

    def test_vector_wrapper_sends_one_request_for_all_sub_envs(self):
        venv = gymnasium.vector.SyncVectorEnv([lambda: gymnasium.make("Pendulum-v1") for _ in range(3)])
        env = VectorAttackWrapper(venv, self.c, policy=POLICY, attack="fgsm", epsilon=0.05, budget_space="raw")
        obs, _ = env.reset(seed=[0, 1, 2])
        self.assertEqual(obs.shape, (3, 3))
        self.assertEqual(len(env.last_actions), 3)
        before = env.attacker.step
        env.step(np.clip(np.asarray(env.last_actions), -2, 2))
        self.assertEqual(env.attacker.step, before + 1, "one request per vector step")

    def test_eval_rows_and_the_clean_row_equals_a_direct_rollout(self):
        with tempfile.TemporaryDirectory() as d:
            out = os.path.join(d, "eval.json")
            rc = rl_eval.main(["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,dapgd",
                               "--iterations", "5", "--episodes", "2", "--seeds", "2", "--max-steps", "30",
                               "--budget-space", "raw", "--json", out, "--no-progress"])
            self.assertEqual(rc, 0)
            rep = json.load(open(out))
        rows = rep["rows"]
        self.assertTrue(rep["complete"])
        self.assertEqual([(r["attack"], r["iterations"]) for r in rows], [("none", None), ("dapgd", 5)])
        for r in rows:
            for k in ("task", "attack", "iterations", "divergence", "defended", "reward_mean", "reward_std",
                      "cost_mean", "cost_std", "episodes", "seeds", "reward_drop_pct"):
                self.assertIn(k, r)
            self.assertEqual(len(r["per_episode_reward"]), 4)
        self.assertIsNone(rows[0]["reward_drop_pct"])
        self.assertIsInstance(rows[1]["reward_drop_pct"], float)
        # The report: intervals, the paired test against the clean row, the strongest attack, and
        # no cost for an env that reports none.
        self.assertLessEqual(rows[1]["reward"]["ci_low"], rows[1]["reward"]["mean"])
        self.assertAlmostEqual(rows[1]["reward_vs_clean"]["mean_diff"], rows[1]["reward_mean"] - rows[0]["reward_mean"], places=9)
        self.assertEqual(rep["strongest"]["row"]["attack"], "dapgd")
        self.assertFalse(rep["cost_reported"])
        self.assertIsNone(rows[1]["cost"])
        # Episode k of the clean row, replayed here with /v1/act: the same return.
        for k in range(4):
            env = gymnasium.make("Pendulum-v1")
            obs, _ = env.reset(seed=k)
            total = 0.0
            for _ in range(30):
                a = self.c.act([obs.tolist()], policy=POLICY)["actions"][0]
                obs, r, term, trunc, _ = env.step(np.clip(np.asarray(a), -2, 2))
                total += r
                if term or trunc:
                    break
            self.assertAlmostEqual(rows[0]["per_episode_reward"][k], total, places=9)

    def test_eval_keeps_the_cells_it_finished_when_stopped(self):
        real_run_cell = rl_eval.run_cell
        calls = []

        def stop_at_second(*a, **k):
            if calls:
                raise KeyboardInterrupt("stopped")
            calls.append(1)
            return real_run_cell(*a, **k)

        with tempfile.TemporaryDirectory() as d:
            out = os.path.join(d, "eval.json")
            rl_eval.run_cell = stop_at_second
            try:
                with self.assertRaises(KeyboardInterrupt):
                    rl_eval.main(["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,fgsm",
                                  "--episodes", "1", "--seeds", "1", "--max-steps", "10", "--budget-space", "raw", "--json", out, "--no-progress"])
            finally:
                rl_eval.run_cell = real_run_cell
            rep = json.load(open(out))
            self.assertEqual(os.listdir(d), ["eval.json"], "no temporary file left")
            self.assertFalse(rep["complete"])
            self.assertEqual([r["attack"] for r in rep["rows"]], ["none"])
            # --resume keeps the finished cell (not rerun: its per-episode values are the same) and
            # runs the rest.
            rc = rl_eval.main(["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,fgsm",
                               "--episodes", "1", "--seeds", "1", "--max-steps", "10", "--budget-space", "raw", "--json", out,
                               "--no-progress", "--resume"])
            self.assertEqual(rc, 0)
            done = json.load(open(out))
            self.assertTrue(done["complete"])
            self.assertEqual([r["attack"] for r in done["rows"]], ["none", "fgsm"])
            first = done["rows"][0]
            self.assertEqual({k: first[k] for k in rep["rows"][0]}, rep["rows"][0] | {"reward_drop_pct": None})
            # Another budget is another run: refused.
            with self.assertRaises(SystemExit):
                rl_eval.main(["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,fgsm",
                              "--episodes", "1", "--seeds", "1", "--max-steps", "10", "--budget-space", "raw", "--epsilon", "0.2",
                              "--json", out, "--no-progress", "--resume"])


if __name__ == "__main__":
    unittest.main()
