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
  transport http − engine: the round trip's own cost (client encode and decode left out)
--client raw sends prebuilt request bytes over a plain socket and reads the answer by its
Content-Length, so the transport column is the service's HTTP path plus a loopback round trip,
not Python's `http.client` (which adds its own header formatting and parsing, ~0.1 ms).
Needs numpy (for the binary encoding), nothing else.
"""

import argparse
import http.client
import json
import socket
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


class RawConnection:
    """HTTP/1.1 keep-alive over a plain socket: the request is one prebuilt byte string and the
    answer is read by its Content-Length (the service always sends one)."""

    def __init__(self, host, port):
        self.sock = socket.create_connection((host, port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.host = f"{host}:{port}"
        self.buf = b""

    def prepare(self, path, body, ct):
        head = f"POST {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Type: {ct}\r\nAccept: {ct}\r\nContent-Length: {len(body)}\r\n\r\n"
        return head.encode() + body

    def roundtrip(self, request):
        """Sends `request`; returns (status, headers dict with lower-case names, body)."""
        self.sock.sendall(request)
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.sock.recv(1 << 16)
        head, _, rest = self.buf.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        n = int(headers["content-length"])
        chunks, have = [rest], len(rest)
        while have < n:
            c = self.sock.recv(max(1 << 16, n - have))
            if not c:
                raise ConnectionError("the server closed the connection mid-answer")
            chunks.append(c)
            have += len(c)
        data = b"".join(chunks)
        self.buf = data[n:]
        return status, headers, data[:n]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--policy", default="goal")
    ap.add_argument("--rows", default="1,3000")
    ap.add_argument("--repeats", default="200,20", help="requests per batch size (one per --rows entry)")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--json", help="write the table's numbers here")
    ap.add_argument("--client", choices=("http.client", "raw"), default="http.client",
                    help="Python's http.client, or prebuilt bytes over a plain socket (see above)")
    args = ap.parse_args()

    u = urllib.parse.urlparse(args.url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=120)
    conn.request("GET", f"/v1/policies/{args.policy}")
    info = json.loads(conn.getresponse().read())
    raw_conn = RawConnection(u.hostname, u.port) if args.client == "raw" else None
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
                if raw_conn:
                    request = raw_conn.prepare("/v1/attack", body, ct)
                t1 = time.perf_counter()
                if raw_conn:
                    status, headers, raw = raw_conn.roundtrip(request)
                    timing = headers.get("server-timing")
                else:
                    conn.request("POST", "/v1/attack", body, {"Content-Type": ct, "Accept": ct})
                    resp = conn.getresponse()
                    raw = resp.read()
                    status, timing = resp.status, resp.getheader("Server-Timing")
                t2 = time.perf_counter()
                if status != 200:
                    sys.exit(f"HTTP {status}: {raw[:300]!r}")
                ans = json.loads(raw) if wire == "json" else binary.decode_response(raw)
                t3 = time.perf_counter()
                assert len(ans["adversarial_observations"]) == rows
                st = server_timing(timing)
                if i >= 2:
                    samples.append({"wall": (t3 - t0) * 1e3, "encode_c": (t1 - t0) * 1e3, "http": (t2 - t1) * 1e3, "decode_c": (t3 - t2) * 1e3,
                                    "request_bytes": len(body), "answer_bytes": len(raw), **st})
            med = {k: statistics.median(s[k] for s in samples) for k in samples[0]}
            med["overhead"] = statistics.median(s["wall"] - s["engine"] for s in samples)
            med["transport"] = statistics.median(s["http"] - s["engine"] for s in samples)
            med["overhead_pct_of_attack"] = 100.0 * med["overhead"] / med["attack"] if med["attack"] > 0 else None
            med.update({"rows": rows, "wire": wire, "repeats": repeats, "client": args.client})
            rows_out.append(med)
            print(f"rows {rows:>5} {wire:>11}: wall {med['wall']:.3f} ms = client encode {med['encode_c']:.3f} + HTTP {med['http']:.3f} "
                  f"(queue {med['queue']:.3f}, parse {med['parse']:.3f}, engine {med['engine']:.3f} [attack {med['attack']:.3f}, "
                  f"diagnostics {med['diagnostics']:.3f}], encode {med['encode']:.3f}) + client decode {med['decode_c']:.3f}; "
                  f"overhead {med['overhead']:.3f} ms, transport {med['transport']:.3f} ms; bodies {med['request_bytes'] / 1e6:.2f} / {med['answer_bytes'] / 1e6:.2f} MB",
                  flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"policy": args.policy, "iterations": args.iterations, "rows": rows_out}, f, indent=1)


if __name__ == "__main__":
    main()
