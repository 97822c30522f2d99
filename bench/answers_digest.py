#!/usr/bin/env python3
"""One SHA-256 per attack answer, to show that a speed change leaves every answer's bytes alone.

Runs `rlattack attack` (in-process, no server) on the bundled policies with a fixed batch of 37
seeded observations (an odd size: a full 6-row tile, a partial one and a tail) for every
gradient attack and divergence, and prints `policy attack digest` lines. Two binaries give the
same lines exactly when they give the same answers; the `timings` of an answer are left out.

    python3 bench/answers_digest.py target/release/rlattack > after.txt
    RLATTACK_ISA=avx2 python3 bench/answers_digest.py OLD_BIN > before.txt && diff before.txt after.txt
"""

import argparse
import hashlib
import json
import random
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
POLICIES = ["goal", "circle", "button", "goal-defended", "paper-shape-untrained"]
ROWS = 37
SETTINGS = [
    ("random", {}),
    ("fgsm", {}),
    ("pgd", {}),
    ("tpgd", {}),
    ("eotpgd", {}),
    ("mifgsm", {}),
    ("nifgsm", {}),
    ("difgsm", {}),
    ("dapgd", {"divergence": "bhattacharyya"}),
    ("dapgd", {"divergence": "kl"}),
    ("dapgd", {"divergence": "wasserstein"}),
]


def obs_dim(binary: str, policy: Path) -> int:
    out = subprocess.run([binary, "inspect", "--json", str(policy)], check=True, capture_output=True, text=True)
    return int(json.loads(out.stdout)["obs_dim"])


def digest(binary: str, policy: Path, attack: str, params: dict, observations: list) -> str:
    request = {"observations": observations, "attack": attack, "epsilon": 0.1, "seed": 7, **params}
    if attack not in ("fgsm", "random"):
        request["iterations"] = 20
    out = subprocess.run([binary, "attack", "--policy", str(policy), "--threads", "1"],
                         input=json.dumps(request), check=True, capture_output=True, text=True)
    answer = json.loads(out.stdout)
    answer.pop("timings", None)
    return hashlib.sha256(json.dumps(answer, sort_keys=True).encode()).hexdigest()[:16]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("binary", help="the rlattack binary")
    args = ap.parse_args()
    for name in POLICIES:
        policy = ROOT / "policies" / f"{name}.safetensors"
        rng = random.Random(name)
        dim = obs_dim(args.binary, policy)
        observations = [[round(rng.uniform(-1.5, 1.5), 6) for _ in range(dim)] for _ in range(ROWS)]
        for attack, params in SETTINGS:
            label = attack + "".join(f" {k}={v}" for k, v in params.items())
            print(f"{name} {label} {digest(args.binary, policy, attack, params, observations)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
