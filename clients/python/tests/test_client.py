"""Tests of the Python client against a real rlattack server.

The server is the one at $RLATTACK_URL (what .ci/run starts, with $RLATTACK_CLIENT_API_KEY as its
--api-key); without it, these tests start ../../target/release/rlattack themselves on a free port.
Run from clients/python: python3 -m unittest
"""

import json
import os
import pathlib
import subprocess
import unittest

from rlattack_client import ApiError, Client

REPO = pathlib.Path(__file__).resolve().parents[3]
BUNDLED = REPO / "policies" / "paper-shape-untrained.safetensors"
POLICY = "paper-shape-untrained"
_proc = None


def setUpModule():
    global _proc, URL, KEY
    URL = os.environ.get("RLATTACK_URL")
    KEY = os.environ.get("RLATTACK_CLIENT_API_KEY")
    if not URL:
        KEY = "unittest-key"
        binary = REPO / "target" / "release" / "rlattack"
        _proc = subprocess.Popen(
            [str(binary), "serve", "--port", "0", "--policy-dir", str(REPO / "policies"), "--api-key", KEY],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = _proc.stdout.readline()
        URL = line.strip().rsplit(" ", 1)[-1]
    Client(URL).wait_ready(30)


def tearDownModule():
    if _proc is not None:
        _proc.terminate()
        _proc.wait(10)


def obs(rows, dim=60, scale=0.3):
    return [[scale * (((r * 31 + i * 17) % 13) / 6.0 - 1.0) for i in range(dim)] for r in range(rows)]


class ClientTest(unittest.TestCase):
    def setUp(self):
        self.c = Client(URL, api_key=KEY)

    def test_service_endpoints(self):
        self.assertEqual(self.c.health()["status"], "ok")
        self.assertIn(POLICY, self.c.ready()["checked"])
        info = self.c.info()
        self.assertIn(POLICY, info["policies"])
        self.assertGreater(info["limits"]["max_rows"], 0)
        self.assertIn("dapgd", [a["name"] for a in self.c.attacks()["attacks"]])
        self.assertIn("rlattack_http_requests_total", self.c.metrics())
        self.assertTrue(self.c.openapi()["openapi"].startswith("3.1"))
        p = self.c.policy(POLICY)
        self.assertEqual((p["obs_dim"], p["act_dim"]), (60, 2))

    def test_attack_keeps_the_budget_and_returns_actions(self):
        x = obs(4)
        out = self.c.attack(x, attack="dapgd", policy=POLICY, epsilon=0.05, iterations=20, include_actions=True)
        adv = out["adversarial_observations"]
        self.assertEqual(len(adv), 4)
        for r in range(4):
            self.assertLessEqual(max(abs(a - b) for a, b in zip(adv[r], x[r])), 0.05 + 1e-6)
        self.assertGreater(out["diagnostics"]["mean"]["bhattacharyya"], 0.0)
        self.assertEqual(out["parameters"]["iterations"], 20)
        self.assertEqual(len(out["actions"]["adversarial"]), 4)

    def test_numpy_in_numpy_out_whichever_wire(self):
        import numpy as np

        from rlattack_client import client as client_module

        x32 = np.asarray(obs(3), dtype=np.float32)
        params = dict(attack="pgd", policy=POLICY, epsilon=np.float32(0.05), iterations=np.int64(5), seed=np.uint8(2),
                      include_actions=True, obs_low=np.full(60, -10.0, dtype=np.float32))
        as_lists = self.c.attack(x32.astype(np.float64).tolist(), **params)
        out = self.c.attack(x32, **params)
        adv = out["adversarial_observations"]
        self.assertIsInstance(adv, np.ndarray)
        np.testing.assert_array_equal(adv, np.asarray(as_lists["adversarial_observations"], dtype=np.float32))
        self.assertIsInstance(out["diagnostics"]["per_observation"]["kl"], np.ndarray)
        self.assertEqual(out["actions"]["adversarial"]["action"].shape, (3, 2))
        # One observation, 1-D: one row, and 1-D back.
        one = self.c.attack(x32[1], **params)
        self.assertEqual(one["adversarial_observations"].shape, (60,))
        np.testing.assert_array_equal(one["adversarial_observations"], adv[1])
        self.assertEqual(len(self.c.attack(x32[1].tolist(), **params)["adversarial_observations"]), 1)
        act = self.c.act(x32[0].astype(np.float16), policy=POLICY)["actions"]
        self.assertEqual((act.shape, act.dtype), ((2,), np.float32))
        # A large batch goes binary, with the same answer.
        calls = []
        real = self.c.attack_array
        self.c.attack_array = lambda *a, **k: calls.append(1) or real(*a, **k)
        try:
            old, client_module.BINARY_MIN_VALUES = client_module.BINARY_MIN_VALUES, 100
            big = self.c.attack(x32, **params)
        finally:
            client_module.BINARY_MIN_VALUES = old
            del self.c.attack_array
        self.assertEqual(calls, [1])
        np.testing.assert_array_equal(big["adversarial_observations"], adv)
        np.testing.assert_array_equal(big["actions"]["adversarial"]["action"], out["actions"]["adversarial"]["action"])
        for name, v in out["diagnostics"]["per_observation"].items():
            np.testing.assert_array_equal(big["diagnostics"]["per_observation"][name], v, err_msg=name)

    def test_parameters_an_attack_does_not_take_are_named(self):
        kept, dropped = self.c.applicable("none", {"epsilon": 0.1, "iterations": 50, "alpha": 0.01, "iteratons": 5})
        self.assertEqual(kept, {"epsilon": 0.1, "iteratons": 5}, "a misspelt name goes on, to be refused by the server")
        self.assertEqual(dropped, {"iterations": 50, "alpha": 0.01})
        self.assertEqual(self.c.applicable("pgd", {"iterations": 5})[1], {})

    def test_binary_attack_matches_json(self):
        import numpy as np

        from rlattack_client import binary

        x = np.asarray(obs(5), dtype=np.float32)
        params = dict(attack="dapgd", policy=POLICY, epsilon=0.05, iterations=15, include_actions=True, seed=3)
        via_json = self.c.attack(x.astype(np.float64).tolist(), **params)
        via_bin = self.c.attack_array(x, **params)
        adv = via_bin["adversarial_observations"]
        self.assertEqual(adv.shape, (5, 60))
        self.assertEqual(adv.dtype, np.float32)
        np.testing.assert_array_equal(adv, np.asarray(via_json["adversarial_observations"], dtype=np.float32))
        self.assertLessEqual(float(np.max(np.abs(adv - x))), 0.05 + 1e-6)
        per = via_bin["diagnostics"]["per_observation"]
        for name in ("bhattacharyya", "kl", "linf", "action_shift"):
            np.testing.assert_array_equal(per[name], [row[name] for row in via_json["diagnostics"]["per_observation"]])
        self.assertEqual(via_bin["diagnostics"]["mean"], via_json["diagnostics"]["mean"])
        np.testing.assert_array_equal(via_bin["actions"]["adversarial"]["action"],
                                      np.asarray([a["action"] for a in via_json["actions"]["adversarial"]], dtype=np.float32))
        # The file format round-trips, and a file with another tensor is a named 400.
        tensors, meta = binary.decode(binary.encode({"a": np.arange(6, dtype=np.float64).reshape(2, 3)}, {"k": "v"}))
        np.testing.assert_array_equal(tensors["a"], [[0, 1, 2], [3, 4, 5]])
        self.assertEqual(meta, {"k": "v"})
        bad = binary.encode({"observations": x, "extra": x}, {"request": '{"attack": "fgsm"}'})
        with self.assertRaises(ApiError) as e:
            self.c._request("POST", "/v1/attack", bad, binary.MEDIA_TYPE)
        self.assertEqual((e.exception.status, e.exception.error_type, e.exception.field), (400, "invalid_body", "extra"))

    def test_act_and_divergence(self):
        x = obs(3)
        det = self.c.act(x, policy=POLICY)
        self.assertEqual(det["mode"], "deterministic")
        s1 = self.c.act(x, policy=POLICY, mode="sample", seed=5)
        s2 = self.c.act(x, policy=POLICY, mode="sample", seed=5)
        self.assertEqual(s1["actions"], s2["actions"])
        self.assertNotEqual(s1["actions"], det["actions"])
        same = self.c.divergence(x, x, policy=POLICY, js_samples=0)
        self.assertAlmostEqual(same["mean"]["bhattacharyya"], 0.0, places=12)
        moved = self.c.divergence(x, obs(3, scale=0.5), policy=POLICY)
        self.assertGreater(moved["mean"]["kl"], 0.0)

    def test_errors_carry_the_field(self):
        with self.assertRaises(ApiError) as e:
            self.c.attack(obs(1), attack="nope", policy=POLICY)
        self.assertEqual((e.exception.status, e.exception.error_type, e.exception.field), (422, "unknown_name", "attack"))
        self.assertIn("dapgd", e.exception.message)
        with self.assertRaises(ApiError) as e:
            self.c.attack(obs(1, dim=3), policy=POLICY)
        self.assertEqual((e.exception.status, e.exception.field), (422, "observations[0]"))
        with self.assertRaises(ApiError) as e:
            self.c.attack(obs(1), policy=POLICY, alpha=0)
        self.assertEqual(e.exception.field, "alpha")
        with self.assertRaises(ApiError) as e:
            self.c.policy("does-not-exist")
        self.assertEqual((e.exception.status, e.exception.error_type), (404, "policy_not_found"))

    def test_upload_and_delete(self):
        data = BUNDLED.read_bytes()
        if KEY:
            with self.assertRaises(ApiError) as e:
                Client(URL).upload_policy("py-upload", data)
            self.assertEqual(e.exception.status, 401)
        with self.assertRaises(ApiError) as e:
            self.c.upload_policy("py-upload", b"not a policy")
        self.assertEqual((e.exception.status, e.exception.error_type), (422, "policy_format"))
        self.assertNotIn("py-upload", [p["id"] for p in self.c.policies()])
        info = self.c.upload_policy("py-upload", data)
        self.assertEqual(info["file_size"], len(data))
        self.assertEqual(self.c.policy("py-upload")["sha256"], self.c.policy(POLICY)["sha256"])
        out = self.c.attack(obs(1), policy="py-upload", attack="fgsm")
        self.assertEqual(out["policy"], "py-upload")
        self.c.delete_policy("py-upload")
        self.assertNotIn("py-upload", [p["id"] for p in self.c.policies()])

    def test_put_normalizer_attaches_vecnormalize_statistics(self):
        fixtures = REPO / "tests" / "fixtures" / "sb3"
        self.c.upload_policy("py-ppo", (fixtures / "ppo_tanh.zip").read_bytes())
        try:
            self.assertIsNone(self.c.policy("py-ppo")["normalizer"])
            # A normalized budget on a policy without a normalizer is refused, naming the field.
            with self.assertRaises(ApiError) as e:
                self.c.attack([[0.1] * 5], policy="py-ppo", attack="fgsm", budget_space="normalized")
            self.assertEqual((e.exception.status, e.exception.field), (422, "budget_space"))
            info = self.c.put_normalizer("py-ppo", fixtures / "vecnormalize.pkl")
            want = json.loads((fixtures / "expected.json").read_text())["vecnormalize"]
            self.assertEqual(info["normalizer"]["clip"], want["clip"])
            for got, exp in zip(info["normalizer"]["std"], want["std"]):
                self.assertAlmostEqual(got, exp, places=5)
            out = self.c.attack([[0.1] * 5], policy="py-ppo", attack="fgsm", budget_space="normalized", epsilon=0.1)
            self.assertEqual(out["parameters"]["budget_space"], "normalized")
            # A second normalizer is refused: the policy keeps the one it has.
            with self.assertRaises(ApiError) as e:
                self.c.put_normalizer("py-ppo", (fixtures / "vecnormalize.pkl").read_bytes())
            self.assertEqual(e.exception.status, 422)
        finally:
            self.c.delete_policy("py-ppo")

    def test_over_limit_bodies_answer_413_not_a_broken_pipe(self):
        # urllib writes the whole body before it reads: the server must drain it and answer.
        limit = self.c.info()["limits"]["max_body_bytes"]
        rows = limit // (60 * 5) + 100  # ~5 bytes per value: safely past the limit
        with self.assertRaises(ApiError) as e:
            self.c.act([[0.5] * 60] * rows, policy=POLICY)
        self.assertEqual((e.exception.status, e.exception.error_type, e.exception.field), (413, "body_too_large", "body"))
        self.assertEqual(self.c.health()["status"], "ok")


if __name__ == "__main__":
    unittest.main()
