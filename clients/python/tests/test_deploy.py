"""The Kubernetes Jobs of the Python evaluator run commands it accepts, with agreeing shard counts."""

import pathlib
import re
import shlex
import unittest

from rlattack_client import eval as rl_eval

K8S = pathlib.Path(__file__).resolve().parents[3] / "deploy" / "k8s" / "eval-python"


def command(path: pathlib.Path) -> str:
    """The folded `args` command of a Job manifest (its `- >-` block), on one line."""
    text = path.read_text()
    block = text.split("- >-", 1)[1]
    lines = []
    for line in block.splitlines()[1:]:
        if not line.startswith(" " * 14):
            break
        lines.append(line.strip())
    return " ".join(lines)


class JobTest(unittest.TestCase):
    def test_the_shard_job_runs_a_valid_evaluation_with_n_equal_to_completions(self):
        job = (K8S / "eval-job.yaml").read_text()
        completions = int(re.search(r"completions: (\d+)", job).group(1))
        self.assertEqual(int(re.search(r"parallelism: (\d+)", job).group(1)), completions)
        argv = shlex.split(command(K8S / "eval-job.yaml").replace("$SHARD", "0"))
        self.assertEqual(argv[:4], ["exec", "python", "-m", "rlattack_client.eval"])
        args = rl_eval.parser().parse_args(argv[4:])
        self.assertEqual(args.shard, rl_eval.Shard(0, completions))
        self.assertEqual(args.json, "/results/part-0.json")
        cpus = re.search(r'limits:\s+cpu: "(\d+)"', job).group(1)
        self.assertEqual(args.workers, int(cpus), "one worker per CPU of the pod's limit")

    def test_the_merge_job_reads_the_parts_from_the_same_volume(self):
        merge = (K8S / "merge-job.yaml").read_text()
        self.assertIn("python -m rlattack_client.merge /results/part-*.json", command(K8S / "merge-job.yaml"))
        claim = re.search(r"claimName: (\S+)", (K8S / "eval-job.yaml").read_text()).group(1)
        self.assertIn(f"claimName: {claim}", merge)
        self.assertIn(f"name: {claim}", (K8S / "results-pvc.yaml").read_text())


if __name__ == "__main__":
    unittest.main()
