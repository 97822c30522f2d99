#!/usr/bin/env python3
"""Memory of answers nobody reads, measured on the real server with the Kubernetes Deployment's
flags: the process's RSS (/proc/PID/status) and the kernel's TCP memory (/proc/net/sockstat,
all TCP sockets of this machine, the clients' included), while clients ask and do not read.

    python3 bench/unread_answers.py [--binary target/release/rlattack] [--clients 128]
                                    [--json OUT.json] [-- extra server flags]

(--clients defaults to 120, below the Deployment's --max-connections 128: past the cap a new
connection, /health's too, gets the canned 503 until a connection is dropped.)

Two phases, each with --clients connections whose receive buffers are 4 KiB and which never read:
  listing  64 policies held, each with the most metadata a policy may keep (16 KiB), and every
           client pipelining 50 `GET /v1/policies/{id}` and `GET /v1/policies` requests (the
           audit: 60 MB of metadata and 40 such clients took a server to 2.1 GB and an abort);
  attack   every client sends a 4096-row attack (the binary request, 1 MB) whose JSON answer,
           with the actions, is about 6 MB; run twice (the second shows whether the first left
           anything behind that grows).
Each phase samples RSS and TCP memory every 0.25 s while the answers are held, then waits past
--write-timeout and samples again (everything dropped, /health answering). The peak of each is
printed beside the bound the flags give (docs/api.md, "Limits"): answers not yet handed to hyper ≤
--max-response-memory; per connection hyper's write queue ≤ 16 × 16 KiB and the kernel's send
buffer ≤ 2 × --send-buffer-bytes. Python 3 standard library only.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request

REPO = pathlib.Path(__file__).resolve().parents[1]
# The flags of deploy/k8s/deployment.yaml that bound memory (kept in step by hand; the test
# `the_kubernetes_deployment_runs_flags_the_server_accepts` checks that the Deployment's flags parse).
DEPLOYMENT_FLAGS = [
    "--workers=2", "--attack-threads=1", "--max-concurrent=8", "--max-policy-memory=268435456",
    "--max-body-memory=67108864", "--max-response-memory=67108864", "--max-connections=128",
]


def rss_kb(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def tcp_mem_bytes() -> int:
    for line in open("/proc/net/sockstat"):
        if line.startswith("TCP:"):
            f = line.split()
            return int(f[f.index("mem") + 1]) * os.sysconf("SC_PAGE_SIZE")
    return 0


def with_metadata(policy: bytes, extra: dict) -> bytes:
    """A safetensors file with `extra` added to its metadata (offsets are relative: unchanged)."""
    n = struct.unpack("<Q", policy[:8])[0]
    header = json.loads(policy[8:8 + n])
    header.setdefault("__metadata__", {}).update(extra)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + policy[8 + n:]


def binary_request(rows: int, dim: int, request: dict) -> bytes:
    header = {"__metadata__": {"request": json.dumps(request)},
              "observations": {"dtype": "F32", "shape": [rows, dim], "data_offsets": [0, rows * dim * 4]}}
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    data = struct.pack(f"<{rows * dim}f", *[((i * 7919) % 1000) / 1000.0 - 0.5 for i in range(rows * dim)])
    return struct.pack("<Q", len(text)) + text + data


def unread_client(port: int, payload: bytes, hold: threading.Event, socks: list) -> None:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(120)
    s.connect(("127.0.0.1", port))
    socks.append(s)
    try:
        s.sendall(payload)
    except OSError:
        pass
    hold.wait()


def health(port: int) -> int:
    try:
        return urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=10).status
    except urllib.error.HTTPError as e:
        return e.code


def sample(pid: int, seconds: float) -> tuple:
    peak_rss, peak_tcp = 0, 0
    t = time.monotonic()
    while time.monotonic() - t < seconds:
        peak_rss, peak_tcp = max(peak_rss, rss_kb(pid)), max(peak_tcp, tcp_mem_bytes())
        time.sleep(0.25)
    return peak_rss, peak_tcp


def phase(name: str, pid: int, port: int, payload: bytes, clients: int, hold_s: float, write_timeout: float) -> dict:
    hold, socks = threading.Event(), []
    before = (rss_kb(pid), tcp_mem_bytes())
    threads = [threading.Thread(target=unread_client, args=(port, payload, hold, socks), daemon=True) for _ in range(clients)]
    t0 = time.monotonic()
    for th in threads:
        th.start()
    peak_rss, peak_tcp = sample(pid, hold_s)
    health_during = health(port)
    # Past the write timeout every held answer has been dropped with its connection.
    time.sleep(max(0.0, write_timeout + 3 - (time.monotonic() - t0)))
    after = (rss_kb(pid), tcp_mem_bytes())
    health_after = health(port)
    metrics = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    hold.set()
    for s in socks:
        s.close()
    held = next((float(l.split()[-1]) for l in metrics.splitlines() if l.startswith("rlattack_response_memory_bytes ")), None)
    timeouts = next((float(l.split()[-1]) for l in metrics.splitlines() if l.startswith("rlattack_write_timeouts_total")), 0.0)
    r = {"phase": name, "clients": clients, "payload_bytes": len(payload),
         "rss_mb": {"before": before[0] / 1024, "peak": peak_rss / 1024, "after": after[0] / 1024},
         "tcp_mem_mb": {"before": before[1] / 2**20, "peak": peak_tcp / 2**20, "after": after[1] / 2**20},
         "response_memory_after_bytes": held, "write_timeouts_total": timeouts,
         "health": [health_during, health_after]}
    print(f"{name:8} clients {clients}: RSS MB {r['rss_mb']['before']:.1f} → peak {r['rss_mb']['peak']:.1f} → after {r['rss_mb']['after']:.1f}; "
          f"TCP mem MB {r['tcp_mem_mb']['before']:.1f} → peak {r['tcp_mem_mb']['peak']:.1f} → after {r['tcp_mem_mb']['after']:.1f}; "
          f"held answers after the timeout {held:.0f} B; write timeouts {timeouts:.0f}; /health {health_during}, {health_after}")
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", default=str(REPO / "target" / "release" / "rlattack"))
    # Below --max-connections (128), so that /health finds a connection slot beside them.
    ap.add_argument("--clients", type=int, default=120)
    ap.add_argument("--write-timeout", type=float, default=30.0)
    ap.add_argument("--json")
    ap.add_argument("extra", nargs="*")
    args = ap.parse_args()
    flags = DEPLOYMENT_FLAGS + [f"--write-timeout={args.write_timeout}"] + args.extra
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen([args.binary, "serve", "--port", "0", "--policy-dir", str(REPO / "policies"), *flags],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env={**os.environ, "RUST_LOG": "warn"})
        try:
            port = int(proc.stdout.readline().strip().rsplit(":", 1)[1])
            base = (REPO / "policies" / "paper-shape-untrained.safetensors").read_bytes()
            meta = {f"note{i}": "x" * 3900 for i in range(4)}
            ids = []
            for i in range(64 - 7):
                req = urllib.request.Request(f"http://127.0.0.1:{port}/v1/policies/meta{i}", data=with_metadata(base, meta), method="PUT")
                urllib.request.urlopen(req, timeout=30).read()
                ids.append(f"meta{i}")
            listing = b"".join(f"GET /v1/policies/{ids[k % len(ids)]} HTTP/1.1\r\nHost: b\r\n\r\nGET /v1/policies HTTP/1.1\r\nHost: b\r\n\r\n".encode()
                               for k in range(25))
            rows = [phase("listing", proc.pid, port, listing, args.clients, 5.0, args.write_timeout)]
            body = binary_request(4096, 60, {"policy": "paper-shape-untrained", "attack": "fgsm", "include_actions": True, "js_samples": 0})
            attack = f"POST /v1/attack HTTP/1.1\r\nHost: b\r\nContent-Type: application/x-safetensors\r\nContent-Length: {len(body)}\r\n\r\n".encode() + body
            rows.append(phase("attack", proc.pid, port, attack, args.clients, 8.0, args.write_timeout))
            # Again: what the first left resident is the allocator's to reuse, not answers held.
            rows.append(phase("attack", proc.pid, port, attack, args.clients, 8.0, args.write_timeout))
        finally:
            proc.terminate()
            proc.wait(timeout=60)
    bound = {"max_response_memory_mb": 64, "per_connection_kb": 16 * 16 + 2 * 128, "max_connections": 128}
    bound["total_mb"] = bound["max_response_memory_mb"] + bound["max_connections"] * bound["per_connection_kb"] / 1024
    print(f"bound from the flags: answers ≤ {bound['max_response_memory_mb']} MB + {bound['max_connections']} connections × "
          f"{bound['per_connection_kb']} KiB = {bound['total_mb']:.0f} MB")
    out = {"date": time.strftime("%Y-%m-%d"), "flags": flags, "phases": rows, "bound": bound}
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
