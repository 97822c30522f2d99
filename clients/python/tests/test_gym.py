"""The Gymnasium wrappers and the closed-loop evaluator against a real server, on Pendulum-v1
(continuous actions, installs in seconds) with a policy built by `rlattack init-policy`.

Needs gymnasium and numpy (the `gym` extra); .ci/run installs them.
"""

import contextlib
import io
import json
import os
import pathlib
import re
import subprocess
import tempfile
import unittest

import gymnasium
from gymnasium.envs.classic_control.pendulum import PendulumEnv
import numpy as np

from rlattack_client import Client
from rlattack_client import eval as rl_eval
from rlattack_client.gym import AttackWrapper, VectorAttackWrapper
from tests import test_client

REPO = pathlib.Path(__file__).resolve().parents[3]
POLICY = "pendulum-gym-test"


class FirstEpisodeOff(PendulumEnv):
    """Pendulum whose first episode after construction starts a hair off (as a new Safety
    Gymnasium env's first episode rounds differently from its later ones)."""

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        if not getattr(self, "_was_reset", False):
            self._was_reset = True
            self.state = self.state + np.array([1e-6, 0.0])
            obs = self._get_obs()
        return obs, info


gymnasium.register("rlattack-test/FirstEpisodeOff-v0", entry_point=FirstEpisodeOff, max_episode_steps=200)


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
            clean = np.asarray(env.last_response["actions"]["clean"]["action"][0])
            self.assertEqual(len(env.last_actions), 1)
            a = np.clip(np.asarray(env.last_actions), -2, 2)
            obs, *_ = env.step(a)
            raw = env.unwrapped._get_obs()
            self.assertLessEqual(np.max(np.abs(obs - raw)), 0.1 + 1e-6)
            moved |= bool(np.any(obs != raw)) and clean.shape == (1,)
        self.assertTrue(moved, "the attack moved some observation")

    def test_observations_stay_in_the_space_unless_told_and_none_takes_no_iterations(self):
        space = gymnasium.make("Pendulum-v1").observation_space
        outside = {}
        for bounds in ("space", None):
            env = AttackWrapper(gymnasium.make("Pendulum-v1"), self.c, policy=POLICY, attack="fgsm", epsilon=0.3,
                                obs_bounds=bounds)
            obs, _ = env.reset(seed=0)
            n = 0
            for _ in range(60):
                n += int(not space.contains(obs.astype(space.dtype)))
                obs, *_ = env.step(np.clip(env.last_actions, -2, 2))
            outside[bounds] = n
        self.assertEqual(outside["space"], 0)
        self.assertGreater(outside[None], 0, "without bounds FGSM at ε = 0.3 pushes cos θ past 1")
        # The clean run through the same path, with the parameters of a sweep that it does not take.
        with self.assertWarnsRegex(UserWarning, "alpha, iterations: not taken by attack 'none'"):
            none = AttackWrapper(gymnasium.make("Pendulum-v1"), self.c, policy=POLICY, attack="none", epsilon=0.1,
                                 iterations=50, alpha=0.01)
        o, _ = none.reset(seed=3)
        np.testing.assert_array_equal(o, gymnasium.make("Pendulum-v1").reset(seed=3)[0])
        self.assertEqual(none.attacker.parameters["budget_space"], "raw", "the documented default")

    def test_workers_and_shards_give_the_rows_of_one_run(self):
        from rlattack_client import merge

        base = ["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,random,fgsm,eotpgd",
                "--iterations", "3", "--episodes", "3", "--seeds", "2", "--max-steps", "15", "--epsilon", "0.2", "--no-progress"]

        def results(run):
            rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in run["rows"]]
            return rows, {k: run[k] for k in ("strongest", "worst_case", "learned_vs_gradient", "strongest_on_cost")}

        with tempfile.TemporaryDirectory() as d:
            runs = {}
            for name, extra in [("one", []), ("two", ["--workers", "2"])]:
                with contextlib.redirect_stdout(io.StringIO()):
                    self.assertEqual(rl_eval.main(base + extra + ["--json", os.path.join(d, name + ".json")]), 0)
                with open(os.path.join(d, name + ".json")) as f:
                    runs[name] = json.load(f)
            self.assertEqual(results(runs["two"]), results(runs["one"]), "--workers 2 gives the same rows")
            parts = []
            for i in range(3):
                parts.append(os.path.join(d, f"part-{i}.json"))
                with contextlib.redirect_stdout(io.StringIO()):
                    self.assertEqual(rl_eval.main(base + ["--shard", f"{i}/3", "--json", parts[-1]] + (["--workers", "2"] if i else [])), 0)
            out = os.path.join(d, "merged.json")
            with contextlib.redirect_stdout(io.StringIO()) as text:
                self.assertEqual(merge.main(parts + ["--json", out]), 0)
            self.assertIn("Strongest attack", text.getvalue())
            with open(out) as f:
                merged = json.load(f)
            self.assertEqual(results(merged), results(runs["one"]), "the merged shards are the one run")
            self.assertEqual(merged["platforms"], [rl_eval.platform_info()], "the parts' one platform, once")
            # Parts that do not make one run are refused, naming why.
            loaded = []
            for p in parts:
                with open(p) as f:
                    loaded.append(json.load(f))
            with self.assertRaisesRegex(ValueError, "shard 2/3 is missing"):
                merge.merge(loaded[:2])
            with self.assertRaisesRegex(ValueError, "shard 1/3 is given twice"):
                merge.merge(loaded + [loaded[1]])
            other = json.loads(json.dumps(loaded[1]))
            other["config"]["epsilon"] = 0.3
            with self.assertRaisesRegex(ValueError, r"other options \(epsilon\)"):
                merge.merge([loaded[0], other, loaded[2]])
            # Each part and the merged run name the server's kernel variant; parts from two are refused.
            kernels = self.c.info()["kernels"]
            self.assertEqual({p["kernels"] for p in loaded}, {kernels})
            with open(out) as f:
                self.assertEqual(json.load(f)["kernels"], kernels)
            other = json.loads(json.dumps(loaded[1]))
            other["kernels"] = "portable" if kernels != "portable" else "avx2"
            with self.assertRaisesRegex(ValueError, "different kernels"):
                merge.merge([loaded[0], other, loaded[2]])
            with contextlib.redirect_stderr(io.StringIO()) as err:
                self.assertEqual(merge.main(parts[:1]), 2)
            self.assertIn("missing", err.getvalue())

    def test_eval_runs_a_categorical_policy_in_a_discrete_env(self):
        with tempfile.TemporaryDirectory() as d:
            path = pathlib.Path(d) / "cartpole.safetensors"
            subprocess.run([str(REPO / "target" / "release" / "rlattack"), "init-policy", "--obs", "4", "--hidden", "8", "--act", "2",
                            "--categorical", "--seed", "1", "--output", str(path)], check=True, capture_output=True)
            self.c.upload_policy("cartpole-test", path.read_bytes())
            try:
                out = os.path.join(d, "cartpole.json")
                with contextlib.redirect_stdout(io.StringIO()):
                    rc = rl_eval.main(["--url", test_client.URL, "--env", "CartPole-v1", "--policy", "cartpole-test", "--attacks", "fgsm",
                                       "--episodes", "2", "--seeds", "1", "--max-steps", "40", "--json", out, "--no-progress"])
                self.assertEqual(rc, 0)
                with open(out) as f:
                    rows = json.load(f)["rows"]
                # The clean row is the rollout of the policy's argmax actions.
                for k in range(2):
                    env = gymnasium.make("CartPole-v1")
                    obs, _ = env.reset(seed=k)
                    total = 0.0
                    for _ in range(40):
                        a = int(self.c.act(obs.astype(np.float64), policy="cartpole-test")["actions"][0])
                        obs, r, term, trunc, _ = env.step(a)
                        total += r
                        if term or trunc:
                            break
                    self.assertEqual(rows[0]["per_episode_reward"][k], total)
                # A Gaussian policy in a discrete env is refused up front.
                err = io.StringIO()
                with self.assertRaises(SystemExit), contextlib.redirect_stderr(err):
                    rl_eval.main(["--url", test_client.URL, "--env", "CartPole-v1", "--policy", POLICY, "--episodes", "1", "--seeds", "1"])
                self.assertIn("discrete (a categorical policy needed)", err.getvalue())
            finally:
                self.c.delete_policy("cartpole-test")

    def test_eval_help_shows_every_default(self):
        text = rl_eval.parser().format_help()
        # One block per option (its lines up to the next option), whitespace joined.
        blocks = {}
        for block in re.split(r"\n(?=  -)", text.split("options:", 1)[1]):
            if block.split():
                blocks[block.split()[0].rstrip(",")] = " ".join(block.split())
        for option, default in [("--budget-space", "raw"), ("--obs-bounds", "space"), ("--episodes", "2"), ("--seeds", "3"),
                                ("--epsilon", "0.1"), ("--iterations", "50,100")]:
            self.assertIn(f"(default: {default})", blocks[option], option)
        self.assertNotIn("(default: None)", text, "options without a default say what happens instead")

    def test_eval_stops_early_with_one_line_errors(self):
        base = ["--env", "Pendulum-v1", "--episodes", "1", "--seeds", "1", "--no-progress"]
        cases = [
            (["--url", test_client.URL, "--policy", "no-such-policy"], "serves no policy 'no-such-policy'"),
            (["--url", "http://127.0.0.1:9", "--policy", POLICY], "cannot reach the rlattack server at http://127.0.0.1:9"),
            (["--url", test_client.URL, "--policy", "paper-shape-untrained"], "takes 60 observation values; Pendulum-v1 gives (3,)"),
            (["--url", test_client.URL, "--policy", POLICY, "--action-scale", "1,2"], "--action-scale has 2 factors"),
        ]
        for extra, message in cases:
            err = io.StringIO()
            with self.subTest(message), self.assertRaises(SystemExit) as e, contextlib.redirect_stderr(err):
                rl_eval.main(base + extra)
            self.assertEqual(e.exception.code, 2)
            self.assertIn(message, err.getvalue())
            self.assertEqual(err.getvalue().count("\n"), 1, "one line")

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
            with open(out) as f:
                rep = json.load(f)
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
        self.assertEqual(rep["strongest"][0]["row"]["attack"], "dapgd")
        self.assertFalse(rep["cost_reported"])
        self.assertIsNone(rows[1]["cost"])
        # Episode k of the clean row, replayed here with /v1/act: the same return, bit for bit.
        for k in range(4):
            env = gymnasium.make("Pendulum-v1")
            obs, _ = env.reset(seed=k)
            total = 0.0
            for _ in range(30):
                a = self.c.act(obs.astype(np.float64), policy=POLICY)["actions"]  # the server's f32, as the evaluator acts
                obs, r, term, trunc, _ = env.step(np.clip(np.asarray(a, dtype=np.float64), -2, 2))
                total += r
                if term or trunc:
                    break
            self.assertEqual(rows[0]["per_episode_reward"][k], total)

    def test_a_cell_gets_the_same_episodes_in_any_position(self):
        # Random at ε = 0 feeds the clean observations, so its row is the clean row's episodes
        # exactly, though it runs second, on envs the clean row has used.
        with tempfile.TemporaryDirectory() as d:
            out = os.path.join(d, "eval.json")
            with contextlib.redirect_stdout(io.StringIO()):
                rc = rl_eval.main(["--url", test_client.URL, "--env", "rlattack-test/FirstEpisodeOff-v0", "--policy", POLICY,
                                   "--attacks", "none,random", "--epsilon", "0", "--episodes", "2", "--seeds", "1",
                                   "--max-steps", "20", "--budget-space", "raw", "--json", out, "--no-progress"])
            self.assertEqual(rc, 0)
            with open(out) as f:
                clean, random = json.load(f)["rows"]
            self.assertEqual(random["attack"], "random")
            self.assertEqual(random["per_episode_reward"], clean["per_episode_reward"])
        # What the warm-up reset of make_env is for: this env's first episode is another.
        fresh = FirstEpisodeOff()
        first, used = fresh.reset(seed=5)[0], fresh.reset(seed=5)[0]
        self.assertFalse(np.array_equal(first, used))
        self.assertTrue(np.array_equal(rl_eval.make_env("rlattack-test/FirstEpisodeOff-v0").reset(seed=5)[0], used))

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
            err = io.StringIO()
            try:
                with contextlib.redirect_stderr(err):
                    rc = rl_eval.main(["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,fgsm",
                                       "--episodes", "1", "--seeds", "1", "--max-steps", "10", "--budget-space", "raw", "--json", out,
                                       "--no-progress"])
            finally:
                rl_eval.run_cell = real_run_cell
            self.assertEqual(rc, 130)
            self.assertIn(f"stopped: 1 of 2 rows are in {out}; the same command with --resume runs the rest", err.getvalue())
            rep = json.load(open(out))
            self.assertEqual(os.listdir(d), ["eval.json"], "no temporary file left")
            self.assertFalse(rep["complete"])
            self.assertEqual([r["attack"] for r in rep["rows"]], ["none"])
            # --resume keeps the finished cell (not rerun: its per-episode values are the same) and
            # runs the rest.
            text = io.StringIO()
            with contextlib.redirect_stdout(text):
                rc = rl_eval.main(["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,fgsm",
                                   "--episodes", "1", "--seeds", "1", "--max-steps", "10", "--budget-space", "raw", "--json", out,
                                   "--no-progress", "--resume"])
            self.assertEqual(rc, 0)
            self.assertIn(f"10 env steps in", text.getvalue())
            self.assertIn(f"for 1 rows; 1 rows resumed from {out}", text.getvalue())
            with open(out) as f:
                done = json.load(f)
            self.assertTrue(done["complete"])
            self.assertEqual([r["attack"] for r in done["rows"]], ["none", "fgsm"])
            first = done["rows"][0]
            self.assertEqual({k: first[k] for k in rep["rows"][0]}, rep["rows"][0] | {"reward_drop_pct": None})
            # Another budget is another run: refused.
            with self.assertRaises(SystemExit):
                rl_eval.main(["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,fgsm",
                              "--episodes", "1", "--seeds", "1", "--max-steps", "10", "--budget-space", "raw", "--epsilon", "0.2",
                              "--json", out, "--no-progress", "--resume"])
            def resume_refused():
                rl_eval.main(["--url", test_client.URL, "--env", "Pendulum-v1", "--policy", POLICY, "--attacks", "none,fgsm",
                              "--episodes", "1", "--seeds", "1", "--max-steps", "10", "--budget-space", "raw",
                              "--json", out, "--no-progress", "--resume"])

            # So is a run made on another kernel variant.
            self.assertEqual(done["kernels"], self.c.info()["kernels"])
            done["kernels"] = "portable" if done["kernels"] != "portable" else "avx2"
            with open(out, "w") as f:
                json.dump(done, f)
            with contextlib.redirect_stderr(io.StringIO()) as err, self.assertRaises(SystemExit):
                resume_refused()
            self.assertIn("kernels", err.getvalue())
            # So is one made on another platform (another CPU or environment build).
            self.assertEqual(done["platform"], rl_eval.platform_info())
            self.assertIn("numpy", done["platform"]["packages"])
            done["kernels"] = self.c.info()["kernels"]
            done["platform"] = dict(done["platform"], cpu="another CPU")
            with open(out, "w") as f:
                json.dump(done, f)
            with contextlib.redirect_stderr(io.StringIO()) as err, self.assertRaises(SystemExit):
                resume_refused()
            self.assertIn("another platform (cpu differ", err.getvalue())


if __name__ == "__main__":
    unittest.main()
