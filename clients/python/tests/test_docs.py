"""The manuals' `python -m rlattack_client.eval` and `python -m rlattack_client.merge` command
lines parse with the commands' own argument parsers (every option exists, every value converts),
so the docs cannot drift from `--help`. The Rust crates check their binaries' command lines the same way."""

import os
import re
import shlex
import unittest

from rlattack_client import eval as evaluator
from rlattack_client import merge

ROOT = os.path.join(os.path.dirname(__file__), "..", "..", "..")
MANUALS = ["README.md", "docs/api.md", "docs/attacks.md", "docs/results.md", "docs/operations.md",
           "bench/README.md", "clients/racecar/README.md", "clients/python/README.md"]
OPERATORS = {"&&", "||", "|", ";", "&"}
REDIRECTS = {">", ">>", "<", "2>"}


def shell_lines(text):
    """(line number, logical line) of the sh/bash blocks, continuations joined."""
    out, block, pending = [], False, None
    for i, raw in enumerate(text.splitlines(), 1):
        stripped = raw.strip()
        if stripped.startswith("```"):
            block = not block and stripped.strip("`").strip() in ("sh", "bash", "shell")
            continue
        if not block:
            continue
        start, acc = pending or (i, "")
        if raw.rstrip().endswith("\\"):
            pending = (start, acc + raw.rstrip()[:-1] + " ")
        else:
            pending = None
            out.append((start, acc + raw))
    return out


def evaluator_commands(module="rlattack_client.eval"):
    """Each `python -m MODULE ARGS` in the manuals: (file, line, ARGS)."""
    found = []
    for name in MANUALS:
        with open(os.path.join(ROOT, name), encoding="utf-8") as f:
            text = f.read()
        for line, logical in shell_lines(text):
            if module not in logical:
                continue
            lexer = shlex.shlex(logical, posix=True, punctuation_chars="&|;<>")
            lexer.whitespace_split = True
            lexer.commenters = "#"
            words, segment, redirected = list(lexer), [], False
            for w in words + [";"]:
                if w in OPERATORS:
                    if segment:
                        m = [i for i in range(len(segment) - 1) if segment[i] == "-m" and segment[i + 1] == module]
                        if m and re.search(r"python[0-9.]*$", segment[m[0] - 1] if m[0] else ""):
                            found.append((name, line, segment[m[0] + 2:]))
                    segment, redirected = [], False
                elif w in REDIRECTS:
                    redirected = True
                elif not redirected:
                    segment.append(w)
    return found


class ManualCommands(unittest.TestCase):
    def check_commands(self, module, parser):
        found = evaluator_commands(module)
        self.assertGreaterEqual(len(found), 1, found)
        for name, line, args in found:
            with self.subTest(f"{name}:{line}"):
                try:
                    parser.parse_args(args)
                except SystemExit as e:
                    self.fail(f"{name}:{line}: python -m {module} {' '.join(args)} (exit {e.code})")
        return found

    def test_the_manuals_evaluator_commands_parse(self):
        self.assertGreaterEqual(len(self.check_commands("rlattack_client.eval", evaluator.parser())), 2)

    def test_the_manuals_merge_commands_parse(self):
        self.check_commands("rlattack_client.merge", merge.parser())

    def test_a_wrong_option_is_caught(self):
        with self.assertRaises(SystemExit):
            evaluator.parser().parse_args(["--env", "Pendulum-v1", "--policy", "p", "--no-such-option"])


if __name__ == "__main__":
    unittest.main()
