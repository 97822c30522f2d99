#!/usr/bin/env python3
"""What the HTTP path adds to an attack: client wall time vs the server's own engine time, per
encoding (JSON, safetensors), with the server's breakdown (its `Server-Timing` header).

    python3 bench/http_overhead.py --url http://127.0.0.1:8080 --policy goal --rows 1,3000 --repeats 200,20

For each batch size and encoding it sends the same request `repeats` times over one keep-alive
connection (DAPGD, N = --iterations, include_actions, js_samples 0 — what the closed-loop
evaluator sends) and reports medians (p50) in ms of:
  wall      the client's time from sending the request to holding the decoded answer
  encode_c  the client building the body (JSON text, or the safetensors file)
  decode_c  the client reading the answer (json.loads, or the safetensors arrays)
  queue, parse, engine (attack + diagnostics), encode   the server's Server-Timing parts
  overhead  wall − engine: everything that is not the attack and its diagnostics
Needs numpy (for the binary encoding), nothing else.
"""

import argparse
import http.client
import json
import statistics
import sys
import time
import urllib.parse

import numpy as np

sys.path.insert(0, __file__.rsplit("/bench/", 1)[0] + "/clients/python")
from rlattack_client import binary  # noqa: E402


def server_timing(header):
    out = {}
    for part in (header or "").split(","):
        name, _, dur = part.strip().partition(";dur=")
        if name:
            out[name] = float(dur)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--policy", default="goal")
    ap.add_argument("--rows", default="1,3000")
    ap.add_argument("--repeats", default="200,20", help="requests per batch size (one per --rows entry)")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--json", help="write the table's numbers here")
    args = ap.parse_args()

    u = urllib.parse.urlparse(args.url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=120)
    conn.request("GET", f"/v1/policies/{args.policy}")
    info = json.loads(conn.getresponse().read())
    dim = info["obs_dim"]
    rng = np.random.default_rng(0)
    params = {"policy": args.policy, "attack": "dapgd", "iterations": args.iterations, "include_actions": True, "js_samples": 0, "seed": 1}
    rows_out = []
    for rows, repeats in zip((int(r) for r in args.rows.split(",")), (int(r) for r in args.repeats.split(","))):
        obs = rng.standard_normal((rows, dim)).astype(np.float32)
        for wire in ("json", "safetensors"):
            samples = []
            for i in range(repeats + 2):  # two warm-up requests
                t0 = time.perf_counter()
                if wire == "json":
                    body = json.dumps({**params, "observations": obs.astype(np.float64).tolist()}).encode()
                    ct = "application/json"
                else:
                    body = binary.encode_request(obs, params)
                    ct = binary.MEDIA_TYPE
                t1 = time.perf_counter()
                conn.request("POST", "/v1/attack", body, {"Content-Type": ct, "Accept": ct})
                resp = conn.getresponse()
                raw = resp.read()
                t2 = time.perf_counter()
                if resp.status != 200:
                    sys.exit(f"HTTP {resp.status}: {raw[:300]!r}")
                ans = json.loads(raw) if wire == "json" else binary.decode_response(raw)
                t3 = time.perf_counter()
                assert len(ans["adversarial_observations"]) == rows
                st = server_timing(resp.getheader("Server-Timing"))
                if i >= 2:
                    samples.append({"wall": (t3 - t0) * 1e3, "encode_c": (t1 - t0) * 1e3, "http": (t2 - t1) * 1e3, "decode_c": (t3 - t2) * 1e3,
                                    "request_bytes": len(body), "answer_bytes": len(raw), **st})
            med = {k: statistics.median(s[k] for s in samples) for k in samples[0]}
            med["overhead"] = statistics.median(s["wall"] - s["engine"] for s in samples)
            med["overhead_pct_of_attack"] = 100.0 * med["overhead"] / med["attack"] if med["attack"] > 0 else None
            med.update({"rows": rows, "wire": wire, "repeats": repeats})
            rows_out.append(med)
            print(f"rows {rows:>5} {wire:>11}: wall {med['wall']:.3f} ms = client encode {med['encode_c']:.3f} + HTTP {med['http']:.3f} "
                  f"(queue {med['queue']:.3f}, parse {med['parse']:.3f}, engine {med['engine']:.3f} [attack {med['attack']:.3f}, "
                  f"diagnostics {med['diagnostics']:.3f}], encode {med['encode']:.3f}) + client decode {med['decode_c']:.3f}; "
                  f"overhead {med['overhead']:.3f} ms; bodies {med['request_bytes'] / 1e6:.2f} / {med['answer_bytes'] / 1e6:.2f} MB",
                  flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"policy": args.policy, "iterations": args.iterations, "rows": rows_out}, f, indent=1)


if __name__ == "__main__":
    main()
