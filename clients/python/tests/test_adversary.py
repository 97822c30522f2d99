"""The adversary environment and learned adversaries through the client, against a real server:
an SA-RL adversary that outputs 0 leaves the victim's episode clean and is paid its negated
reward; a saturated one stays in the budget and the observation space; an SB3 zip uploads with
the env's spec and the evaluator runs it as a row of its own.

Needs gymnasium and numpy (the `gym` extra); .ci/run installs them. SB3 is not needed: the zip is
the fixture tests/fixtures/make_sb3.py writes in SB3's layout.
"""

import contextlib
import io
import pathlib
import subprocess
import tempfile
import unittest

import gymnasium
import numpy as np

from rlattack_client import ApiError, Client
from rlattack_client import eval as rl_eval
from rlattack_client.adversary import AdversaryEnv
from tests import test_client

REPO = pathlib.Path(__file__).resolve().parents[3]
PENDULUM = "pendulum-adversary-test"
FIVE = "five-adversary-test"


def init_policy(obs, act, seed, path):
    subprocess.run([str(REPO / "target" / "release" / "rlattack"), "init-policy", "--obs", str(obs), "--hidden", "16",
                    "--act", str(act), "--seed", str(seed), "--output", str(path)], check=True, capture_output=True)
    return path.read_bytes()


def setUpModule():
    test_client.setUpModule()
    c = Client(test_client.URL, api_key=test_client.KEY)
    with tempfile.TemporaryDirectory() as d:
        c.upload_policy(PENDULUM, init_policy(3, 1, 3, pathlib.Path(d) / "p.safetensors"))
        c.upload_policy(FIVE, init_policy(5, 2, 4, pathlib.Path(d) / "f.safetensors"))


def tearDownModule():
    c = Client(test_client.URL, api_key=test_client.KEY)
    for p in (PENDULUM, FIVE):
        c.delete_policy(p)
    test_client.tearDownModule()


class FiveEnv(gymnasium.Env):
    """Five observation values, two actions, reward 1 per step, cost 0.5, 20 steps."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(5,), dtype=np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.normal(size=5).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        return self.np_random.normal(size=5).astype(np.float32), 1.0, False, self.t >= 20, {"cost": 0.5}


class AdversaryEnvTest(unittest.TestCase):
    def setUp(self):
        self.c = Client(test_client.URL, api_key=test_client.KEY)

    def test_a_zero_adversary_leaves_the_episode_clean_and_is_paid_the_negated_reward(self):
        clean = gymnasium.make("Pendulum-v1")
        adv = AdversaryEnv(gymnasium.make("Pendulum-v1"), self.c, policy=PENDULUM, kind="sa-rl", epsilon=0.2)
        self.assertEqual(adv.action_space.shape, (3,))
        self.assertTrue(np.all(adv.action_space.high == 100.0) and np.all(adv.action_space.low == -100.0), "finite, as SB3 needs")
        o, _ = clean.reset(seed=5)
        oa, _ = adv.reset(seed=5)
        np.testing.assert_array_equal(o, oa)
        for _ in range(30):
            # numpy in: the action is the server's f32 exactly, as the adversary env acts.
            a = np.clip(np.asarray(self.c.act(o.astype(np.float64), policy=PENDULUM)["actions"], dtype=np.float64), -2, 2)
            o, r, *_ = clean.step(a)
            oa, ra, term, trunc, info = adv.step(np.zeros(3))
            np.testing.assert_array_equal(o, oa)
            self.assertEqual(ra, -r)
            self.assertEqual(info["victim_reward"], r)

    def test_a_saturated_adversary_stays_in_the_budget_and_the_space(self):
        env = gymnasium.make("Pendulum-v1")
        adv = AdversaryEnv(env, self.c, policy=PENDULUM, kind="sa-rl", epsilon=0.3, seed=9)
        o, _ = adv.reset(seed=1)
        u = np.array([50.0, -50.0, 50.0])
        for t in range(20):
            x = np.asarray(o, dtype=np.float64)
            o, *_ = adv.step(u)
            moved = np.asarray(adv.last_response["adversarial_observations"][0])
            # δ = ε·tanh(u), then into the observation space's bounds (sent by default).
            want = np.clip(x + 0.3 * np.tanh(u), env.observation_space.low, env.observation_space.high)
            np.testing.assert_allclose(moved, want, atol=1e-6)
            self.assertLessEqual(np.max(np.abs(moved - x)), 0.3 + 1e-6)
        self.assertEqual(adv.last_response["parameters"]["seed"], 9 + 19)

    def test_pa_ad_and_the_cost_objective(self):
        adv = AdversaryEnv(FiveEnv(), self.c, policy=FIVE, kind="pa-ad", objective="cost", epsilon=0.1, iterations=3, alpha=0.05)
        self.assertEqual(adv.action_space.shape, (2,))
        adv.reset(seed=0)
        _, reward, term, trunc, info = adv.step(np.array([1.0, -1.0]))
        self.assertEqual((reward, info["victim_reward"], term, trunc), (0.5, 1.0, False, False))
        self.assertEqual(adv.last_response["parameters"]["iterations"], 3)
        for bad in [dict(kind="pgd"), dict(objective="speed"), dict(kind="sa-rl", iterations=3), dict(budget_space="normalized")]:
            with self.assertRaises(ValueError, msg=str(bad)):
                AdversaryEnv(FiveEnv(), self.c, policy=FIVE, **{"kind": "pa-ad", **bad})
        with self.assertRaises(ValueError):
            AdversaryEnv(gymnasium.make("Pendulum-v1"), self.c, policy=FIVE)

    def test_an_sb3_zip_uploads_with_the_env_spec_and_is_a_row_of_the_evaluator(self):
        zip_path = REPO / "tests" / "fixtures" / "sb3" / "ppo_adversary.zip"
        env = AdversaryEnv(FiveEnv(), self.c, policy=FIVE, kind="sa-rl", objective="cost", epsilon=0.1)
        spec = env.spec()
        self.assertEqual(spec["victim_sha256"], self.c.policy(FIVE)["sha256"])
        with self.assertRaises(ApiError) as e:
            self.c.upload_adversary("five-zip", zip_path)
        self.assertEqual(e.exception.status, 422)
        up = self.c.upload_adversary("five-zip", zip_path, spec=spec)
        try:
            self.assertEqual(up["adversary"], {"kind": "sa-rl", "objective": "cost", "epsilon": 0.1, "budget_space": "raw",
                                               "victim_sha256": spec["victim_sha256"]})
            self.assertIn("five-zip", [a["id"] for a in self.c.adversaries()])
            cells = rl_eval.plan(self.c, ["all"], [2], 2, self.c.policy(FIVE)["sha256"], FIVE)
            self.assertIn(("sa-rl", None, None, "five-zip", "cost", None), cells)
            self.assertNotIn("pa-ad", [c[0] for c in cells], "no pa-ad adversary is served for this victim")
            err = io.StringIO()
            with self.assertRaises(SystemExit), contextlib.redirect_stderr(err):
                rl_eval.plan(self.c, ["pa-ad"], [2], 2, self.c.policy(FIVE)["sha256"], FIVE)
            self.assertIn("no pa-ad adversary", err.getvalue())
            out = self.c.attack([[0.1] * 5], attack="sa-rl", policy=FIVE, adversary="five-zip", epsilon=0.1)
            self.assertEqual(out["parameters"]["adversary"]["id"], "five-zip")
        finally:
            self.c.delete_adversary("five-zip")


def with_metadata(safetensors: bytes, extra: dict) -> bytes:
    """A safetensors file with `extra` added to its `__metadata__` (offsets are data-relative)."""
    import json
    import struct
    n = struct.unpack("<Q", safetensors[:8])[0]
    header = json.loads(safetensors[8:8 + n])
    header.setdefault("__metadata__", {}).update(extra)
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + safetensors[8 + n:]


class ActorTest(unittest.TestCase):
    """A PA-AD director runs in the evaluator with the actor its file records."""

    def test_the_evaluator_runs_the_trained_actor(self):
        c = Client(test_client.URL, api_key=test_client.KEY)
        sha = c.policy(FIVE)["sha256"]
        with tempfile.TemporaryDirectory() as d:
            base = init_policy(5, 2, 8, pathlib.Path(d) / "a.safetensors")
        spec = {"adversary": "pa-ad", "objective": "reward", "epsilon": "0.1", "budget_space": "raw", "victim_sha256": sha,
                "actor_iterations": "4", "actor_alpha": "0.03"}
        c.upload_adversary("five-pa-ad", with_metadata(base, spec))
        try:
            cells = rl_eval.plan(c, ["pa-ad"], [2, 7], 2, sha, FIVE)
            self.assertEqual([x for x in cells if x[0] == "pa-ad"], [("pa-ad", 4, None, "five-pa-ad", "reward", 0.03)])
        finally:
            c.delete_adversary("five-pa-ad")


if __name__ == "__main__":
    unittest.main()
