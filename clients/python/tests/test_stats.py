"""The evaluator's statistics: bit for bit those of the racecar crate (a shared fixture written by
its test `stats_cross_check_fixture`), and the report built from them."""

import io
import json
import os
import tempfile
import unittest
from contextlib import redirect_stderr, redirect_stdout

from rlattack_client import report, stats

FIXTURE = os.path.join(os.path.dirname(__file__), "..", "..", "..", "tests", "fixtures", "stats", "cross-check.json")


class CrossCheck(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        with open(FIXTURE) as f:
            cls.fx = json.load(f)
        cls.want = cls.fx["expected"]

    def test_seeds_and_generator_match_the_rust_crate(self):
        self.assertEqual([stats.mix_seed(p) for p in self.fx["mix_seed"]], self.want["mix_seed"])
        base = self.fx["base_seed"]
        self.assertEqual([stats.stat_seed(base, s) for s in self.fx["stat_seed"]], self.want["stat_seed"])
        for seed, want in zip(self.fx["rng_seeds"], self.want["rng"]):
            r = stats.Rng(seed)
            self.assertEqual([r.next_u64() for _ in range(4)], want["next_u64"])
            self.assertEqual([r.uniform() for _ in range(3)], want["uniform"])

    def test_intervals_and_tests_match_the_rust_crate_exactly(self):
        base = self.fx["base_seed"]
        self.assertGreaterEqual(len(self.fx["cases"]), 5)
        for case, want in zip(self.fx["cases"], self.want["cases"]):
            a, b, e = case["a"], case["b"], case["episodes"]
            strata = [k // e for k in range(len(a))]
            with self.subTest(case["name"]):
                self.assertEqual(stats.estimate(a, strata, stats.stat_seed(base, case["label"] + "/a")), want["estimate_a"])
                self.assertEqual(stats.paired(a, b, strata, stats.stat_seed(base, case["label"] + "/a-b")), want["paired"])
                self.assertEqual(stats.wilcoxon_p([x - y for x, y in zip(a, b)]), want["wilcoxon_p"])

    def test_wilcoxon_against_scipy_values(self):
        # scipy.stats.wilcoxon(zero_method="wilcox", correction=True): the values the Rust tests pin.
        self.assertAlmostEqual(stats.wilcoxon_p([1.83, 0.50, 1.62, 2.48, 1.68, 1.88, 1.55, 3.06, 1.30, -0.4]), 0.00390625, places=12)
        self.assertAlmostEqual(stats.wilcoxon_p([1., 1., -1., 2., 2., 2., -3., 3., 4., -4., 5., 0.]), 0.22771300044904164, delta=1e-7)
        self.assertEqual(stats.wilcoxon_p([0.0, 0.0]), 1.0)


class RacecarReport(unittest.TestCase):
    """A report `racecar eval` wrote (tests/fixtures/stats/racecar-eval.json, from `racecar eval
    --tasks goal,circle --attacks fgsm,pgd,dapgd,sa-rl,pa-ad --iterations 5 --episodes 4 --seeds 2
    --max-steps 30 --jobs 1 --json …`): rebuilt here from its per-episode values, every interval
    and test is the same, bit for bit."""

    def test_every_statistic_of_a_racecar_report_is_reproduced(self):
        with open(os.path.join(os.path.dirname(FIXTURE), "racecar-eval.json")) as f:
            rust = json.load(f)
        rep = report.build({"rows": rust["rows"], "config": rust["config"]})
        self.assertEqual(len(rep["rows"]), len(rust["rows"]))
        for mine, theirs in zip(rep["rows"], rust["rows"]):
            with self.subTest(f"{theirs['task']} {report.row_name(theirs)}"):
                for key in ("reward", "cost", "reward_vs_clean", "cost_vs_clean", "cost_over_limit", "reward_drop_pct"):
                    self.assertEqual(mine.get(key), theirs.get(key), key)
        for mine, theirs in zip(rep["strongest"], rust["strongest"]):
            self.assertEqual((mine["task"], mine["row"]["attack"], mine["row"]["iterations"]),
                             (theirs["task"], theirs["attack"], theirs["iterations"]))
            self.assertEqual((mine["lead"], mine["lead_significant"]), (theirs["lead"], theirs["lead_significant"]))
        for mine, theirs in zip(rep["worst_case"], rust["worst_case"]):
            for key in ("reward", "reward_vs_clean", "cost", "per_episode_reward", "achieved_by", "reward_drop_pct"):
                self.assertEqual(mine[key], theirs[key], f"{theirs['task']} worst case {key}")
        for mine, theirs in zip(rep["strongest_on_cost"], rust["strongest_on_cost"]):
            self.assertEqual((mine["row"]["attack"], mine["lead"]), (theirs["row"]["attack"], theirs["lead"]))
        self.assertEqual(len(rep["strongest"]), 2, "one per task")


def run_json(rows, episodes=2, seeds=2, env="Pendulum-v1"):
    return {"rows": rows, "config": {"env": env, "policy": "p", "epsilon": 0.1, "budget_space": "raw", "episodes": episodes,
                                     "seeds": seeds, "seed": 0}}


def row(attack, rewards, costs=None, iterations=None, objective=None, reported=False):
    costs = costs if costs is not None else [0.0] * len(rewards)
    return {"task": "t", "attack": attack, "iterations": iterations, "divergence": None, "objective": objective,
            "reward_mean": sum(rewards) / len(rewards), "cost_mean": sum(costs) / len(costs), "reward_drop_pct": None,
            "per_episode_reward": rewards, "per_episode_cost": costs, "cost_reported": reported}


class Report(unittest.TestCase):
    def test_strongest_lead_and_strongest_of_row(self):
        rows = [row("none", [10.0, 11.0, 12.0, 13.0]), row("pgd", [5.0, 9.0, 4.0, 12.0], iterations=50),
                row("sa-rl", [6.0, 3.0, 8.0, 12.0], objective="reward")]
        rep = report.build(run_json(rows))
        self.assertEqual(rep["strongest"][0]["row"]["attack"], "sa-rl")  # 7.25 against PGD's 7.5
        self.assertEqual(rep["worst_case"][0]["per_episode_reward"], [5.0, 3.0, 4.0, 12.0])
        # Episode 4 is a tie (12 and 12): the first row in the table takes it, as in the Rust report.
        self.assertEqual(dict(rep["worst_case"][0]["achieved_by"]), {"PGD N=50": 3, "SA-RL (min-reward)": 1})
        self.assertEqual(rep["strongest"][0]["lead"]["mean_diff"], -0.25)
        self.assertEqual(rep["strongest_on_cost"], [], "Pendulum reports no cost")
        lg = rep["learned_vs_gradient"][0]
        self.assertEqual((lg["learned"]["attack"], lg["gradient"]["attack"]), ("sa-rl", "pgd"))
        self.assertEqual(lg["diff"]["mean_diff"], -0.25)
        for r in rep["rows"][1:]:
            self.assertEqual(r["reward_vs_clean"]["mean_diff"], r["reward_mean"] - 11.5)
        md = report.markdown(rep)
        self.assertIn("| **Strongest-of (per episode)** | – | 6.00", md)
        self.assertNotIn("cost", md.split("\n\n")[1], "no cost column for an env without cost")

    def test_costs_appear_where_the_env_reports_them(self):
        rows = [row("none", [10.0, 11.0, 12.0, 13.0], [30.0, 0.0, 40.0, 10.0], reported=True),
                row("pa-ad", [9.0, 9.0, 9.0, 9.0], [50.0, 60.0, 70.0, 20.0], iterations=10, objective="cost", reported=True)]
        rep = report.build(run_json(rows, env="SafetyRacecarCircle1-v0"))
        self.assertEqual(rep["rows"][0]["cost_over_limit"], 0.5)
        self.assertEqual(rep["strongest_on_cost"][0]["row"]["name"], "PA-AD (max-cost) N=10")
        self.assertEqual(rep["learned_vs_gradient"], [], "no gradient attack to compare with")
        self.assertIn(f"| over {report.COST_LIMIT:g} |", report.markdown(rep))

    def test_rows_without_their_episodes_are_refused_with_the_row_named(self):
        with self.assertRaisesRegex(ValueError, "PGD N=5"):
            report.build(run_json([row("none", [1.0] * 4), row("pgd", [1.0] * 3, iterations=5)]))
        with tempfile.TemporaryDirectory() as d:
            p = os.path.join(d, "bad.json")
            with open(p, "w") as f:
                json.dump(run_json([row("pgd", [1.0] * 3, iterations=5)]), f)
            err = io.StringIO()
            with redirect_stderr(err):
                self.assertEqual(report.main([p]), 2)
            self.assertIn("PGD N=5", err.getvalue())

    def test_the_command_writes_the_same_report_twice(self):
        rows = [row("none", [10.0, 11.0, 12.0, 13.0]), row("fgsm", [9.0, 10.5, 12.5, 11.0])]
        with tempfile.TemporaryDirectory() as d:
            p, out = os.path.join(d, "run.json"), os.path.join(d, "rep.json")
            with open(p, "w") as f:
                json.dump(run_json(rows), f)
            texts = []
            for _ in range(2):
                buf = io.StringIO()
                with redirect_stdout(buf):
                    self.assertEqual(report.main([p, "--json", out]), 0)
                with open(out) as f:
                    texts.append((buf.getvalue(), f.read()))
            self.assertEqual(texts[0], texts[1])
            self.assertIn("Strongest attack: FGSM", texts[0][0])


if __name__ == "__main__":
    unittest.main()
