#!/usr/bin/env python3
"""Fairness under load: long attacks from many clients beside small requests.

    python3 bench/fairness.py [--binary target/release/rlattack] [--heavy 24] [--small 32] [-- extra server flags]

Starts `rlattack serve` (default flags) on the bundled policies. --heavy clients keep the workers
busy with ~1 s DAPGD attacks (64 rows × 3000 iterations on `goal`), retrying at once after a 429;
once they run, --small clients each send one small `/v1/act` (one row) and one short attack (one
row, PGD-10). Prints how many small requests got 200, their latencies, and what the heavy
clients got. Python 3 standard library only.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import random
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

REPO = pathlib.Path(__file__).resolve().parents[1]


def post(port: int, path: str, body: dict) -> tuple:
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
    t = time.monotonic()
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            r.read()
            return r.status, time.monotonic() - t
    except urllib.error.HTTPError as e:
        e.read()
        return e.code, time.monotonic() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", default=str(REPO / "target" / "release" / "rlattack"))
    ap.add_argument("--heavy", type=int, default=24)
    ap.add_argument("--small", type=int, default=32)
    ap.add_argument("--seconds", type=float, default=8.0, help="how long the heavy clients keep going")
    ap.add_argument("extra", nargs="*")
    args = ap.parse_args()
    proc = subprocess.Popen([args.binary, "serve", "--port", "0", "--policy-dir", str(REPO / "policies"), *args.extra],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env={**os.environ, "RUST_LOG": "warn"})
    try:
        port = int(proc.stdout.readline().strip().rsplit(":", 1)[1])
        rng = random.Random(0)
        heavy_body = {"policy": "goal", "attack": "dapgd", "iterations": 3000,
                      "observations": [[rng.uniform(-1, 1) for _ in range(60)] for _ in range(64)]}
        stop = time.monotonic() + args.seconds
        heavy: dict = {}
        lock = threading.Lock()

        def heavy_client() -> None:
            while time.monotonic() < stop:
                status, _ = post(port, "/v1/attack", heavy_body)
                with lock:
                    heavy[status] = heavy.get(status, 0) + 1

        threads = [threading.Thread(target=heavy_client, daemon=True) for _ in range(args.heavy)]
        for t in threads:
            t.start()
        time.sleep(1.5)
        row = [[rng.uniform(-1, 1) for _ in range(60)]]
        small: list = []

        def small_client() -> None:
            a = post(port, "/v1/act", {"policy": "goal", "observations": row})
            b = post(port, "/v1/attack", {"policy": "goal", "observations": row, "attack": "pgd", "iterations": 10})
            with lock:
                small.extend([("act", *a), ("attack", *b)])

        st = [threading.Thread(target=small_client) for _ in range(args.small)]
        for t in st:
            t.start()
        for t in st:
            t.join()
        for t in threads:
            t.join()
        for kind in ("act", "attack"):
            got = [s for s in small if s[0] == kind]
            ok = [s for s in got if s[1] == 200]
            lat = sorted(s[2] * 1e3 for s in ok)
            p50 = lat[len(lat) // 2] if lat else float("nan")
            print(f"small {kind:6}: {len(ok)}/{len(got)} answered 200 (others: {sorted(set(s[1] for s in got if s[1] != 200))}); "
                  f"latency p50 {p50:.0f} ms, max {max(lat) if lat else float('nan'):.0f} ms")
        print(f"heavy clients: {dict(sorted(heavy.items()))} (status: count)")
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    return 0


if __name__ == "__main__":
    sys.exit(main())
