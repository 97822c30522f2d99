"""Runs the README's Stable-Baselines3 section, block by block, as a user would type it.

Needs stable-baselines3 (and so torch), which the main suite does not, so it is not named test_*:
`.ci/run` runs it in a venv of its own. Run from clients/python:

    python -m unittest tests.sb3_path

The Python blocks run in one namespace, in order; the shell blocks run in bash with this Python
first on PATH and the client importable. The block marked background (the server) runs until the
end. The only change made to the blocks: the documented port 8080 becomes a free one.
"""

import json
import os
import pathlib
import re
import socket
import subprocess
import sys
import tempfile
import unittest

HERE = pathlib.Path(__file__).resolve().parents[1]
REPO = HERE.parents[1]
README = HERE / "README.md"


def blocks(text: str):
    """(language, code, background) of each fenced block between the sb3-path markers."""
    start, end = text.index("<!-- sb3-path:start -->"), text.index("<!-- sb3-path:end -->")
    section = text[start:end]
    found = []
    for m in re.finditer(r"(<!-- sb3-path:background -->\n)?```(\w+)\n(.*?)```", section, re.S):
        found.append((m.group(2), m.group(3), m.group(1) is not None))
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Sb3Path(unittest.TestCase):
    def test_the_readme_path_runs_as_written(self):
        steps = blocks(README.read_text())
        self.assertEqual([(lang, bg) for lang, _, bg in steps],
                         [("python", False), ("sh", True), ("python", False), ("python", False), ("python", False),
                          ("sh", False)], "the section's six steps")
        port = free_port()
        env = dict(os.environ, PATH=f"{REPO / 'target' / 'release'}:{pathlib.Path(sys.executable).parent}:{os.environ['PATH']}",
                   PYTHONPATH=str(HERE))
        server = None
        namespace = {"__name__": "readme"}
        with tempfile.TemporaryDirectory() as d:
            os.makedirs(os.path.join(d, "sb3"))
            cwd = os.getcwd()
            os.chdir(d)
            try:
                for i, (lang, code, background) in enumerate(steps, 1):
                    code = code.replace("8080", str(port))
                    if lang == "python":
                        exec(compile(code, f"README step {i}", "exec"), namespace)
                    elif background:
                        with open(os.path.join(d, "serve.log"), "w") as log:
                            server = subprocess.Popen(["bash", "-c", "exec " + code.strip()], env=env, stdout=log,
                                                      stderr=subprocess.STDOUT)
                    else:
                        done = subprocess.run(["bash", "-ec", code], env=env, capture_output=True, text=True, timeout=600)
                        self.assertEqual(done.returncode, 0, f"step {i}:\n{done.stdout}\n{done.stderr}")
                        report = done.stdout
                with open(os.path.join(d, "serve.log")) as f:
                    log = f.read()
                with open("pendulum.json") as f:
                    run = json.load(f)
            finally:
                os.chdir(cwd)
                if server is not None:
                    server.terminate()
                    server.wait(10)
        # The service attached the saved normalizer to the policy and said so.
        self.assertRegex(log, r"pendulum.*vecnormalize")
        # The attacked episode ran through the wrapper (Pendulum's returns are negative).
        self.assertLess(namespace["attacked_return"], 0.0)
        # The evaluation has its three rows of 3 × 2 episodes and the report with the strongest attack.
        self.assertEqual([r["attack"] for r in run["rows"]], ["none", "pgd", "dapgd"])
        self.assertTrue(all(len(r["per_episode_reward"]) == 6 for r in run["rows"]))
        self.assertIn("Strongest attack", report)


if __name__ == "__main__":
    unittest.main()
