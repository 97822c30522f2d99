#!/usr/bin/env python3
"""Reliability soak of `rlattack serve`: a seeded mix of good and bad requests, slow clients,
memory and determinism checks, then a timed shutdown.

    python3 bench/soak.py [--binary target/release/rlattack] [--url URL --api-key KEY [--pid PID]]
                          [--duration 120] [--clients 6] [--slow-clients 20] [--seed 0]
                          [--json OUT.json] [--no-shutdown-probe] [-- extra server flags]

Without --url it starts the server itself on 127.0.0.1 port 0, with a temporary API key file and
its own copy of the policies folder, and stops it with SIGTERM at the end (exit status and shutdown
time are reported). With --url (loopback only) it needs --api-key for the upload requests, and
--pid for the memory samples (without --pid they are skipped).

What runs, until --duration seconds have passed:
  * --clients worker threads, each on one keep-alive connection, pick each request kind from a
    seeded random.Random: valid attack / act / divergence / candle-backend attack, /health,
    truncated JSON, an unknown field, bytes after the JSON, a wrong content type, a body over
    limits.max_body_bytes (declared by Content-Length, up to 2 MB streamed, then a half-close),
    policy uploads (a valid file then its DELETE, garbage, a zip header with garbage, no or a
    wrong API key).
  * --slow-clients threads holding raw sockets open: slowloris (a header byte every 0.5 s), silent
    (nothing sent), slow body (full headers, Content-Length 1000, a body byte a second), oversized
    stall (an over-limit body declared, 2 MB sent, then silence). Each records how long the server
    kept the connection before closing it and its first reply line (capped at 60 s, and at the
    time left in the run).
  * every 10 s a fixed reference attack whose adversarial_observations must be byte-identical.
  * every 5 s the server's VmRSS / VmHWM from /proc/PID/status.
Then, with a server of its own: one partial-header connection is held open (a client stuck at
deploy time; --no-shutdown-probe leaves it out), SIGTERM, and the time until the process exits.

Each answer is checked where it is cheap (status, row counts, error bodies with `error` and
`error_type`). A 5xx, an unparseable error body, a timeout, an unexpected status, a reference
mismatch, the server dying, a non-zero exit or a shutdown over 35 s are failures: exit status 1.
Everything ends within duration + 30 s: every socket has a timeout, and the shutdown wait is cut
to what is left of that budget (then the server is killed, which is a failure too).
Python 3 standard library only.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import random
import re
import select
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

REPO = Path(__file__).resolve().parent.parent
LOOPBACK = {"127.0.0.1", "localhost", "::1"}

REQUEST_TIMEOUT_S = 10.0  # per socket operation; an attack here takes milliseconds, so 10 s is a hang
GRACE_S = 30.0  # everything (drain, shutdown) must fit in duration + this
SHUTDOWN_LIMIT_S = 35.0  # a shutdown slower than this is a failure
SLOW_CAP_S = 60.0  # the longest a slow client holds one connection
OVERSIZE_STREAM_CAP = 2 * 1024 * 1024  # bytes of an over-limit body actually sent
RSS_EVERY_S = 5.0
REFERENCE_EVERY_S = 10.0
MAX_FAILURES_SHOWN = 20
MAX_FAILURES_PER_KIND = 5  # so one noisy kind does not hide the others in the list

# The request mix: kind -> weight. Engine requests dominate, as they would in real use.
MIX: Dict[str, int] = {
    "attack": 25,
    "attack_candle": 6,
    "act": 10,
    "divergence": 8,
    "health": 8,
    "malformed_json": 5,
    "unknown_field": 5,
    "trailing_bytes": 5,
    "wrong_content_type": 5,
    "oversized_body": 3,
    "upload_valid": 3,  # PUT soak-<n>, act on it, DELETE it
    "upload_garbage": 3,
    "upload_zip_garbage": 3,
    "upload_no_key": 4,
}

# 429 is the documented back-pressure answer of the engine endpoints, not a fault.
ENGINE_OK = {200, 429}
# JSON is parsed on the workers, behind the engine's admission limit: under load a malformed
# body may be turned away with 429 before anyone reads it, which is also correct.
BAD_JSON = {400, 429}
BAD_UPLOAD = {400, 413, 415, 422, 429}  # any refusal; uploads are parsed on the workers, so 429 too


# --------------------------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------------------------


class Recorder:
    """Every outcome, failure and slow-client lifetime, shared by all threads."""

    def __init__(self, t0: float):
        self.t0 = t0
        self.lock = threading.Lock()
        self.outcomes: List[Tuple[str, Any, float]] = []  # (kind, status | "conn_error" | "timeout", seconds)
        self.failures: List[Dict[str, Any]] = []
        self.slow: List[Dict[str, Any]] = []
        self.reference = {"checks": 0, "mismatches": 0, "skipped": 0}
        self.rss: List[Tuple[float, float, float]] = []  # (t, VmRSS MB, VmHWM MB)
        # Requests re-sent once because the server had closed their kept-alive connection, by the
        # kind of request the connection carried before (the one after which the server closed it).
        self.resent_after: Counter = Counter()

    def outcome(self, kind: str, status: Any, seconds: float) -> None:
        with self.lock:
            self.outcomes.append((kind, status, seconds))

    def failure(self, kind: str, status: Any, detail: str) -> None:
        with self.lock:
            self.failures.append({"t_s": round(time.monotonic() - self.t0, 2), "kind": kind,
                                  "status": status, "detail": detail[:300]})

    def slow_conn(self, record: Dict[str, Any]) -> None:
        with self.lock:
            self.slow.append(record)


# --------------------------------------------------------------------------------------------
# HTTP plumbing
# --------------------------------------------------------------------------------------------


class KeepAlive:
    """One keep-alive connection, reopened whenever the server closes it or an exchange fails."""

    def __init__(self, host: str, port: int, rec: Recorder):
        self.host, self.port, self.rec = host, port, rec
        self.conn: Optional[http.client.HTTPConnection] = None
        self.last_kind = "-"  # the kind of the previous request on this connection

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def exchange(self, kind: str, method: str, path: str, body: Optional[bytes],
                 headers: Dict[str, str]) -> Tuple[int, bytes]:
        """Sends one request and reads the whole answer. Raises OSError / HTTPException."""
        previous, self.last_kind = self.last_kind, kind
        for attempt in (0, 1):
            reused = self.conn is not None and self.conn.sock is not None
            if self.conn is None:
                self.conn = http.client.HTTPConnection(self.host, self.port, timeout=REQUEST_TIMEOUT_S)
            try:
                self.conn.request(method, path, body=body, headers=headers)
                resp = self.conn.getresponse()
                data = resp.read()
                if resp.will_close:
                    self.close()
                return resp.status, data
            except (BrokenPipeError, ConnectionResetError, http.client.RemoteDisconnected):
                self.close()
                # A kept-alive socket the server closed while idle: a race of keep-alive itself,
                # not a fault. Re-send once on a fresh connection; a fresh one failing is real.
                if reused and attempt == 0:
                    with self.rec.lock:
                        self.rec.resent_after[previous] += 1
                    continue
                raise
            except BaseException:
                self.close()
                raise
        raise AssertionError("unreachable")


def timed(fn: Callable[[], Tuple[int, bytes]]) -> Tuple[Any, bytes, float]:
    """Runs one exchange: (status or "timeout"/"conn_error", body, seconds)."""
    t = time.monotonic()
    try:
        status, data = fn()
    except (socket.timeout, TimeoutError):
        return "timeout", b"", time.monotonic() - t
    except (OSError, http.client.HTTPException) as e:
        return "conn_error", repr(e).encode(), time.monotonic() - t
    return status, data, time.monotonic() - t


def error_body_problem(data: bytes) -> Optional[str]:
    """None when `data` is the service's error body: JSON with `error` and `error_type`."""
    try:
        body = json.loads(data)
    except ValueError:
        return f"error body is not JSON: {data[:120]!r}"
    if not isinstance(body, dict) or "error" not in body or "error_type" not in body:
        return f"error body lacks error/error_type: {data[:120]!r}"
    return None


def judge(status: Any, data: bytes, expect: set, check: Optional[Callable[[Any], Optional[str]]]) -> Optional[str]:
    """Why an answer is a failure, or None when it is fine."""
    if status == "timeout":
        return f"no answer within {REQUEST_TIMEOUT_S:.0f} s"
    if status == "conn_error":
        return None if "conn_error" in expect else f"connection error: {data[:160].decode('utf-8', 'replace')}"
    if status >= 500:
        return f"5xx: {data[:200]!r}"
    if status not in expect:
        return f"expected {sorted(map(str, expect))}, got {status}: {data[:160]!r}"
    if status >= 400:
        return error_body_problem(data)
    if check is not None and 200 <= status < 300:
        try:
            return check(json.loads(data) if data else None)
        except ValueError:
            return f"2xx body is not JSON: {data[:120]!r}"
    return None


def rows_check(field: str, rows: int) -> Callable[[Any], Optional[str]]:
    """A check that `field` of the answer holds `rows` rows."""

    def check(body: Any) -> Optional[str]:
        got = body.get(field) if isinstance(body, dict) else None
        if not isinstance(got, list) or len(got) != rows:
            return f"{field}: expected {rows} rows, got {len(got) if isinstance(got, list) else got!r}"
        return None

    return check


def get_json(host: str, port: int, path: str) -> Tuple[int, Any]:
    """A one-off GET for setup; raises on a connection failure."""
    conn = http.client.HTTPConnection(host, port, timeout=REQUEST_TIMEOUT_S)
    try:
        conn.request("GET", path)
        resp = conn.getresponse()
        data = resp.read()
        return resp.status, (json.loads(data) if data else None)
    finally:
        conn.close()


# --------------------------------------------------------------------------------------------
# The target: what every request needs to know about the server
# --------------------------------------------------------------------------------------------


class Target:
    def __init__(self, host: str, port: int, api_key: str, policy: str, obs_dim: int,
                 limits: Dict[str, Any], policy_bytes: bytes):
        self.host, self.port, self.api_key = host, port, api_key
        self.policy, self.obs_dim = policy, obs_dim
        self.max_body, self.max_upload = int(limits["max_body_bytes"]), int(limits["max_upload_bytes"])
        self.policy_bytes = policy_bytes
        self.upload_counter = 0
        self.lock = threading.Lock()

    def next_upload_id(self) -> str:
        with self.lock:
            self.upload_counter += 1
            return f"soak-{self.upload_counter}"


def sized_expectation(t: Target, method: str, body: Optional[bytes], headers: Dict[str, str],
                      expect: set) -> set:
    """`expect`, or {413} when the body is over the server's byte limit (a lowered
    --max-body-bytes / --max-upload-bytes): the size is checked before anything else in the body."""
    limit = t.max_upload if method == "PUT" else t.max_body
    if body is not None and len(body) > limit and headers.get("Content-Type") in JSON_OR_UPLOAD:
        return {413}
    return expect


def observations(rng: random.Random, rows: int, dim: int) -> List[List[float]]:
    # Rounded so bodies stay small; the values are all the engine needs to be finite f32s.
    return [[round(rng.gauss(0.0, 1.0), 5) for _ in range(dim)] for _ in range(rows)]


def attack_body(rng: random.Random, t: Target, rows: int, **extra: Any) -> Dict[str, Any]:
    return {"policy": t.policy, "observations": observations(rng, rows, t.obs_dim), "attack": "dapgd",
            "epsilon": 0.1, "iterations": rng.randint(5, 20), "seed": rng.randint(0, 2**32), **extra}


JSON_CT = {"Content-Type": "application/json"}
# Content types whose bodies the server reads (and so checks against its byte limits).
JSON_OR_UPLOAD = {"application/json", "application/octet-stream"}


# --------------------------------------------------------------------------------------------
# Request kinds: each sends one (or a short sequence of) request(s) and records the outcome
# --------------------------------------------------------------------------------------------


class Worker:
    """One client thread: a connection, a seeded random stream, and one method per kind."""

    def __init__(self, index: int, target: Target, rec: Recorder, seed: int):
        self.t, self.rec = target, rec
        self.rng = random.Random(f"{seed}-worker-{index}")
        self.http = KeepAlive(target.host, target.port, rec)

    def call(self, kind: str, method: str, path: str, body: Optional[bytes], headers: Dict[str, str],
             expect: set, check: Optional[Callable[[Any], Optional[str]]] = None) -> Any:
        expect = sized_expectation(self.t, method, body, headers, expect)
        status, data, secs = timed(lambda: self.http.exchange(kind, method, path, body, headers))
        self.rec.outcome(kind, status, secs)
        problem = judge(status, data, expect, check)
        if problem:
            self.rec.failure(kind, status, problem)
        return status

    def post_json(self, kind: str, path: str, payload: Dict[str, Any], expect: set,
                  check: Optional[Callable[[Any], Optional[str]]] = None) -> Any:
        return self.call(kind, "POST", path, json.dumps(payload).encode(), JSON_CT, expect, check)

    def auth(self) -> Dict[str, str]:
        return {"Authorization": f"Bearer {self.t.api_key}", "Content-Type": "application/octet-stream"}

    # -- valid engine requests ---------------------------------------------------------------

    def attack(self) -> None:
        rows = self.rng.randint(1, 64)
        self.post_json("attack", "/v1/attack", attack_body(self.rng, self.t, rows), ENGINE_OK,
                       rows_check("adversarial_observations", rows))

    def attack_candle(self) -> None:
        # The reference backend is slower; fewer rows keep it from dominating the run.
        rows = self.rng.randint(1, 16)
        self.post_json("attack_candle", "/v1/attack", attack_body(self.rng, self.t, rows, backend="candle"),
                       ENGINE_OK, rows_check("adversarial_observations", rows))

    def act(self) -> None:
        rows = self.rng.randint(1, 64)
        payload = {"policy": self.t.policy, "observations": observations(self.rng, rows, self.t.obs_dim),
                   "mode": self.rng.choice(["deterministic", "sample"])}
        if payload["mode"] == "sample":
            payload["seed"] = self.rng.randint(0, 1000)  # a seed with `deterministic` is a 422 by design
        self.post_json("act", "/v1/act", payload, ENGINE_OK, rows_check("actions", rows))

    def divergence(self) -> None:
        rows = self.rng.randint(1, 64)
        payload = {"policy": self.t.policy, "p_observations": observations(self.rng, rows, self.t.obs_dim),
                   "q_observations": observations(self.rng, rows, self.t.obs_dim),
                   "js_samples": self.rng.choice([0, 100, 1000])}
        self.post_json("divergence", "/v1/divergence", payload, ENGINE_OK, rows_check("per_observation", rows))

    def health(self) -> None:
        self.call("health", "GET", "/health", None, {}, {200})

    # -- malformed requests ------------------------------------------------------------------

    def malformed_json(self) -> None:
        full = json.dumps(attack_body(self.rng, self.t, 2)).encode()
        cut = full[: self.rng.randint(1, len(full) - 1)]  # Content-Length matches: a truncated document
        self.call("malformed_json", "POST", "/v1/attack", cut, JSON_CT, BAD_JSON)

    def unknown_field(self) -> None:
        self.post_json("unknown_field", "/v1/attack", attack_body(self.rng, self.t, 2, soak_bogus=1), BAD_JSON)

    def trailing_bytes(self) -> None:
        body = json.dumps(attack_body(self.rng, self.t, 2)).encode() + b" xyz"
        self.call("trailing_bytes", "POST", "/v1/attack", body, JSON_CT, BAD_JSON)

    def wrong_content_type(self) -> None:
        body = json.dumps(attack_body(self.rng, self.t, 2)).encode()
        ct = self.rng.choice(["text/plain", "application/x-www-form-urlencoded", None])
        self.call("wrong_content_type", "POST", "/v1/attack", body, {"Content-Type": ct} if ct else {}, {415})

    def oversized_body(self) -> None:
        status, data, secs = timed(lambda: send_oversized(self.t.host, self.t.port, self.t.max_body))
        self.rec.outcome("oversized_body", status, secs)
        problem = judge(status, data, {413, "conn_error"}, None)
        if problem:
            self.rec.failure("oversized_body", status, problem)

    # -- uploads -----------------------------------------------------------------------------

    def upload_valid(self) -> None:
        policy_id = self.t.next_upload_id()
        path = f"/v1/policies/{policy_id}"
        if self.call("upload_valid", "PUT", path, self.t.policy_bytes, self.auth(), {201, 429}) != 201:
            return
        # The upload must be usable at once, and then go away cleanly.
        payload = {"policy": policy_id, "observations": observations(self.rng, 1, self.t.obs_dim)}
        self.post_json("act_uploaded", "/v1/act", payload, ENGINE_OK, rows_check("actions", 1))
        self.call("delete_uploaded", "DELETE", path, None, {"Authorization": f"Bearer {self.t.api_key}"}, {204})

    def upload_garbage(self) -> None:
        junk = self.rng.randbytes(self.rng.randint(1, 4096))
        self.call("upload_garbage", "PUT", f"/v1/policies/{self.t.next_upload_id()}", junk, self.auth(),
                  BAD_UPLOAD)

    def upload_zip_garbage(self) -> None:
        # A zip signature routes the file to the .pt/.pth loaders, a different parser.
        junk = b"PK\x03\x04" + self.rng.randbytes(self.rng.randint(0, 4096))
        self.call("upload_zip_garbage", "PUT", f"/v1/policies/{self.t.next_upload_id()}", junk, self.auth(),
                  BAD_UPLOAD)

    def upload_no_key(self) -> None:
        headers = {"Content-Type": "application/octet-stream"}
        if self.rng.random() < 0.5:
            headers["Authorization"] = "Bearer not-the-key"
        self.call("upload_no_key", "PUT", f"/v1/policies/{self.t.next_upload_id()}", self.t.policy_bytes,
                  headers, {401})

    # -- the loop ----------------------------------------------------------------------------

    def run(self, run_end: float, stop: threading.Event) -> None:
        kinds, weights = list(MIX), list(MIX.values())
        try:
            while time.monotonic() < run_end and not stop.is_set():
                getattr(self, self.rng.choices(kinds, weights)[0])()
        finally:
            self.http.close()


def stream_oversized(sock: socket.socket, host: str, port: int, limit: int) -> None:
    """Sends headers declaring a body of limit+1 bytes, then up to 2 MB of it; stops early once
    the server has answered, stopped reading, or closed (its answer may still be waiting)."""
    declared = limit + 1
    sock.sendall((f"POST /v1/attack HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
                  f"Content-Length: {declared}\r\nConnection: close\r\n\r\n").encode())
    to_send, sent, chunk = min(declared, OVERSIZE_STREAM_CAP), 0, b" " * 65536
    while sent < to_send:
        readable, _, _ = select.select([sock], [], [], 0)
        if readable:
            return  # the answer is there already
        n = min(len(chunk), to_send - sent)
        try:
            sock.sendall(chunk[:n])
        except (BrokenPipeError, ConnectionResetError, socket.timeout, TimeoutError):
            return
        sent += n


def send_oversized(host: str, port: int, limit: int) -> Tuple[int, bytes]:
    """POSTs an over-limit body (declared by Content-Length, partly streamed), half-closes, reads.

    The half-close says "no more bytes are coming", so the answer comes at once; a client that
    stops sending and just waits is the `oversized_stall` slow client instead.
    """
    sock = socket.create_connection((host, port), timeout=REQUEST_TIMEOUT_S)
    try:
        stream_oversized(sock, host, port, limit)
        try:
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass  # already reset by the server: the read below tells what it said
        resp = http.client.HTTPResponse(sock)
        resp.begin()
        return resp.status, resp.read()
    finally:
        sock.close()


# --------------------------------------------------------------------------------------------
# Slow clients
# --------------------------------------------------------------------------------------------

SLOW_MODES = ("slowloris", "silent", "slow_body", "oversized_stall")


def slowloris_bytes() -> Iterator[int]:
    # A header that never ends: the request line, then padding headers forever.
    yield from b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    while True:
        yield from b"X-Soak-Pad: 0123456789\r\n"


def slow_body_bytes() -> Iterator[int]:
    yield from b'{"policy": "goal", "observations": [['
    while True:
        yield from b" "


def hold_connection(mode: str, t: Target, cap: float, stop: threading.Event) -> Dict[str, Any]:
    """Opens one slow connection; returns how long the server kept it and what it said.

    slowloris: a never-ending header, a byte every 0.5 s. silent: nothing. slow_body: full headers,
    Content-Length 1000, a body byte a second. oversized_stall: an over-limit body declared, up to
    2 MB of it sent, then nothing (neither the rest nor a half-close).
    """
    host, port = t.host, t.port
    start = time.monotonic()
    end = start + cap
    record: Dict[str, Any] = {"mode": mode, "closed_by_server": False, "reply": None}
    try:
        sock = socket.create_connection((host, port), timeout=REQUEST_TIMEOUT_S)
    except OSError as e:
        record.update(lifetime_s=0.0, connect_error=repr(e))
        return record
    feed: Optional[Iterator[int]] = None
    interval = 0.5
    try:
        if mode == "slowloris":
            feed = slowloris_bytes()
        elif mode == "slow_body":
            sock.sendall(f"POST /v1/attack HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/json\r\n"
                         f"Content-Length: 1000\r\n\r\n".encode())
            feed, interval = slow_body_bytes(), 1.0
        elif mode == "oversized_stall":
            stream_oversized(sock, host, port, t.max_body)
        next_send = start + interval
        while not stop.is_set():
            now = time.monotonic()
            if now >= end:
                break
            # Wake for the next byte to send, or at least twice a second to notice `stop`.
            wait = min(end, next_send if feed else end, now + 0.5) - now
            readable, _, _ = select.select([sock], [], [], max(0.0, wait))
            if readable:
                try:
                    data = sock.recv(4096)
                except OSError:
                    data = b""
                if not data:
                    record["closed_by_server"] = True
                    break
                if record["reply"] is None:
                    record["reply"] = data.split(b"\r\n", 1)[0].decode("latin-1")[:60]
                continue
            if feed is not None and time.monotonic() >= next_send:
                try:
                    sock.send(bytes([next(feed)]))
                except OSError:
                    record["closed_by_server"] = True
                    break
                next_send += interval
    except OSError:
        record["closed_by_server"] = True  # reset while the opening bytes were being sent
    finally:
        sock.close()
    record["lifetime_s"] = round(time.monotonic() - start, 2)
    return record


def slow_client(index: int, t: Target, rec: Recorder, run_end: float, stop: threading.Event) -> None:
    """Holds slow connections one after another, cycling through the modes."""
    k = 0
    while not stop.is_set():
        left = run_end - time.monotonic()
        if left < 1.0:
            return
        mode = SLOW_MODES[(index + k) % len(SLOW_MODES)]
        k += 1
        record = hold_connection(mode, t, min(SLOW_CAP_S, left), stop)
        rec.slow_conn(record)
        if (record["reply"] or "").startswith("HTTP/1.1 5"):
            rec.failure(f"slow_{mode}", record["reply"], "a 5xx answer to a slow client")
        if "connect_error" in record:
            stop.wait(0.5)  # a refused connect returns at once; do not spin on it


# --------------------------------------------------------------------------------------------
# Reference answer and memory
# --------------------------------------------------------------------------------------------


def reference_loop(t: Target, rec: Recorder, run_end: float, stop: threading.Event) -> None:
    """Sends the same seeded attack every 10 s; its adversarial rows must never change."""
    body = json.dumps(attack_body(random.Random("soak-reference"), t, 8, iterations=20, seed=1234)).encode()
    conn = KeepAlive(t.host, t.port, rec)
    first: Optional[str] = None
    next_at = time.monotonic()
    try:
        while time.monotonic() < run_end and not stop.is_set():
            if time.monotonic() < next_at:
                stop.wait(min(0.5, next_at - time.monotonic()))
                continue
            next_at += REFERENCE_EVERY_S
            status, data, secs = timed(lambda: conn.exchange("reference", "POST", "/v1/attack", body, JSON_CT))
            rec.outcome("reference", status, secs)
            expect = sized_expectation(t, "POST", body, JSON_CT, ENGINE_OK)
            problem = judge(status, data, expect, rows_check("adversarial_observations", 8))
            if problem:
                rec.failure("reference", status, problem)
                continue
            if status != 200:
                rec.reference["skipped"] += 1  # overloaded (or over a lowered body limit): nothing to compare
                continue
            answer = json.dumps(json.loads(data)["adversarial_observations"])
            rec.reference["checks"] += 1
            if first is None:
                first = answer
            elif answer != first:
                rec.reference["mismatches"] += 1
                rec.failure("reference", status, "adversarial_observations differ from the first answer")
    finally:
        conn.close()


def read_rss(pid: int) -> Optional[Tuple[float, float]]:
    """(VmRSS, VmHWM) in MB from /proc/PID/status, or None when the process is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    kb = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            kb[key] = int(value.split()[0])
    if "VmRSS" not in kb:
        return None  # a zombie has no memory lines
    return kb["VmRSS"] / 1024.0, kb.get("VmHWM", 0) / 1024.0


def sample_rss(pid: Optional[int], rec: Recorder) -> None:
    if pid is None:
        return
    m = read_rss(pid)
    if m is not None:
        with rec.lock:
            rec.rss.append((round(time.monotonic() - rec.t0, 1), m[0], m[1]))


def monitor_loop(pid: Optional[int], alive: Callable[[], bool], rec: Recorder, run_end: float,
                 stop: threading.Event) -> None:
    """Samples memory every 5 s and stops the run at once if the server dies."""
    next_rss = time.monotonic() + RSS_EVERY_S
    while time.monotonic() < run_end and not stop.is_set():
        if not alive():
            rec.failure("server", "died", "the server process exited during the run")
            stop.set()
            return
        if time.monotonic() >= next_rss:
            sample_rss(pid, rec)
            next_rss += RSS_EVERY_S
        stop.wait(0.5)


# --------------------------------------------------------------------------------------------
# The server process (when the soak starts its own)
# --------------------------------------------------------------------------------------------


class OwnServer:
    """A `rlattack serve` child on loopback port 0, with its own key, policies and log files."""

    def __init__(self, binary: str, policy_dir: Path, extra: List[str], tmp: Path):
        self.api_key = os.urandom(16).hex()
        key_file = tmp / "api-key"
        key_file.write_text(self.api_key + "\n")
        policies = tmp / "policies"
        shutil.copytree(policy_dir, policies)  # uploads and deletes must not touch the repository's copy
        self.out_path, self.err_path = tmp / "stdout", tmp / "stderr"
        cmd = [binary, "serve", "--port", "0", "--policy-dir", str(policies), "--api-key-file", str(key_file), *extra]
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_listening(self, deadline: float) -> Tuple[str, int]:
        """Waits for the `listening on http://HOST:PORT` line."""
        pattern = re.compile(r"listening on http://(\[[^\]]+\]|[^:/\s]+):(\d+)")
        while time.monotonic() < deadline:
            m = pattern.search(self.out_path.read_text(errors="replace"))
            if m:
                return m.group(1).strip("[]"), int(m.group(2))
            if not self.alive():
                raise RuntimeError(f"the server exited with {self.proc.returncode}: {self.log_tail(10)}")
            time.sleep(0.05)
        raise RuntimeError("the server did not print its address in time")

    def stop(self, limit: float) -> Tuple[Optional[int], Optional[float], bool]:
        """SIGTERM, then waits up to `limit` s: (exit code, seconds or None if it was gone, killed)."""
        t = time.monotonic()
        if not self.alive():
            return self.proc.returncode, None, False
        self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout=max(0.1, limit))
            return code, time.monotonic() - t, False
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
            return self.proc.returncode, time.monotonic() - t, True

    def log_tail(self, n: int) -> str:
        lines = strip_ansi(self.err_path.read_text(errors="replace")).splitlines()
        return "\n".join(lines[-n:])

    def log_problems(self) -> List[str]:
        """Lines of the server's log at ERROR level or mentioning a panic."""
        text = strip_ansi(self.err_path.read_text(errors="replace"))
        return [l for l in text.splitlines() if " ERROR " in l or "panic" in l.lower()]


def strip_ansi(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def wait_health(host: str, port: int, deadline: float) -> None:
    while True:
        try:
            if get_json(host, port, "/health")[0] == 200:
                return
        except (OSError, http.client.HTTPException, ValueError):
            pass
        if time.monotonic() > deadline:
            raise RuntimeError("/health did not answer 200 in time")
        time.sleep(0.1)


def open_shutdown_probe(host: str, port: int) -> Optional[socket.socket]:
    """A connection stuck inside its request header, held open across SIGTERM."""
    try:
        sock = socket.create_connection((host, port), timeout=REQUEST_TIMEOUT_S)
        sock.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Soak: ")
        time.sleep(0.5)  # let the server read the partial header; unread, the connection counts as idle
        return sock
    except OSError:
        return None


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def percentile(sorted_values: List[float], q: float) -> float:
    """Nearest-rank percentile of an already sorted, non-empty list."""
    idx = max(0, min(len(sorted_values) - 1, int(-(-q * len(sorted_values) // 1)) - 1))
    return sorted_values[idx]


PROCESS_KINDS = ("setup", "ready", "server", "soak", "shutdown")  # about the server as a whole


def first_failures(failures: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """The process-level failures, then the first others in time order, at most
    MAX_FAILURES_PER_KIND of each kind (a dead server would otherwise hide behind its refusals)."""
    seen: Counter = Counter()
    shown = []
    ordered = sorted(failures, key=lambda f: f["kind"] not in PROCESS_KINDS)  # stable: time order kept
    for f in ordered:
        if seen[f["kind"]] < MAX_FAILURES_PER_KIND and len(shown) < MAX_FAILURES_SHOWN:
            seen[f["kind"]] += 1
            shown.append(f)
    return shown


def summarize(rec: Recorder, run_s: float, server: Dict[str, Any]) -> Dict[str, Any]:
    by_kind: Dict[str, List[float]] = defaultdict(list)
    statuses: Dict[str, Counter] = defaultdict(Counter)
    for kind, status, secs in rec.outcomes:
        by_kind[kind].append(secs * 1000.0)
        statuses[kind][str(status)] += 1
    kinds = {}
    for kind in sorted(by_kind):
        lat = sorted(by_kind[kind])
        kinds[kind] = {"count": len(lat), "statuses": dict(sorted(statuses[kind].items())),
                       "p50_ms": round(percentile(lat, 0.50), 2), "p99_ms": round(percentile(lat, 0.99), 2),
                       "max_ms": round(lat[-1], 2)}
    slow = {}
    for mode in SLOW_MODES:
        recs = [r for r in rec.slow if r["mode"] == mode]
        if not recs:
            continue
        life = [r["lifetime_s"] for r in recs]
        slow[mode] = {"connections": len(recs), "closed_by_server": sum(r["closed_by_server"] for r in recs),
                      "median_s": round(statistics.median(life), 2), "max_s": round(max(life), 2),
                      "replies": dict(Counter(r["reply"] for r in recs if r["reply"])),
                      "connect_errors": sum("connect_error" in r for r in recs)}
    rss = None
    if rec.rss:
        rss = {"start_mb": round(rec.rss[0][1], 1), "max_mb": round(max(r[1] for r in rec.rss), 1),
               "end_mb": round(rec.rss[-1][1], 1), "hwm_mb": round(max(r[2] for r in rec.rss), 1),
               "samples": len(rec.rss)}
    total = len(rec.outcomes)
    return {"duration_s": round(run_s, 1), "total_requests": total,
            "requests_per_s": round(total / run_s, 1) if run_s > 0 else None,
            "keepalive_resent_after": dict(rec.resent_after.most_common()),
            "kinds": kinds, "slow_clients": slow, "rss": rss,
            "reference": rec.reference, "failure_count": len(rec.failures),
            "failures_by_kind": dict(Counter(f["kind"] for f in rec.failures).most_common()),
            "failures": first_failures(rec.failures), "server": server}


def print_report(r: Dict[str, Any]) -> None:
    p = print
    p(f"\n== rlattack soak: {r['duration_s']} s, {r['total_requests']} requests ({r['requests_per_s']}/s)")
    resent = r["keepalive_resent_after"]
    if resent:
        p(f"keep-alive: {sum(resent.values())} requests re-sent because the server had closed the connection "
          f"without `Connection: close`, after: " + ", ".join(f"{k} x{n}" for k, n in resent.items()))
    p(f"\n{'kind':<20} {'count':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>9}  statuses")
    for kind, k in r["kinds"].items():
        sts = " ".join(f"{s}:{n}" for s, n in k["statuses"].items())
        p(f"{kind:<20} {k['count']:>6} {k['p50_ms']:>8.2f} {k['p99_ms']:>8.2f} {k['max_ms']:>9.2f}  {sts}")
    p(f"\n{'slow client':<16} {'conns':>6} {'closed':>7} {'median s':>9} {'max s':>7}  replies")
    for mode, s in r["slow_clients"].items():
        replies = ", ".join(f"{k} x{n}" for k, n in s["replies"].items()) or "-"
        extra = f" ({s['connect_errors']} connect errors)" if s["connect_errors"] else ""
        p(f"{mode:<16} {s['connections']:>6} {s['closed_by_server']:>7} {s['median_s']:>9.2f} {s['max_s']:>7.2f}  "
          f"{replies}{extra}")
    p("  (closed = connections the server closed; the rest were still open at the cap and closed by the soak)")
    if r["rss"]:
        m = r["rss"]
        p(f"\nRSS MB: start {m['start_mb']}, max {m['max_mb']}, end {m['end_mb']} (VmHWM {m['hwm_mb']}, "
          f"{m['samples']} samples)")
    else:
        p("\nRSS: not sampled (no --pid)")
    ref = r["reference"]
    p(f"reference attack: {ref['checks']} checks, {ref['mismatches']} mismatches, {ref['skipped']} skipped (not 200)")
    s = r["server"]
    if s.get("managed"):
        took = "-" if s["shutdown_s"] is None else f"{s['shutdown_s']:.3f} s"
        died = " (it died during the run)" if s["shutdown_s"] is None and s["exit_code"] is not None else ""
        killed = " (KILLED after the wait)" if s["killed"] else ""
        probe = ", with a partial-header connection open" if s["shutdown_probe"] else ""
        p(f"server: exit code {s['exit_code']}{died}, shutdown {took}{killed}{probe}")
        if s["log_problems"]:
            p(f"server log: {len(s['log_problems'])} ERROR/panic lines, first: {s['log_problems'][0][:200]}")
    by_kind = ", ".join(f"{k} x{n}" for k, n in r["failures_by_kind"].items())
    p(f"\nfailures: {r['failure_count']}" + (f" ({by_kind})" if by_kind else ""))
    for f in r["failures"]:
        p(f"  t={f['t_s']:>7}s {f['kind']:<20} {str(f['status']):<10} {f['detail'][:150]}")
    if r["failure_count"] > len(r["failures"]):
        p(f"  ... {r['failure_count'] - len(r['failures'])} more (the list shows at most "
          f"{MAX_FAILURES_PER_KIND} per kind)")
    p(f"\nresult: {'FAIL' if r['failure_count'] else 'PASS'}")


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def parse_args(argv: List[str]) -> Tuple[argparse.Namespace, List[str]]:
    extra: List[str] = []
    if "--" in argv:  # everything after `--` goes to `rlattack serve` unchanged
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 usage="%(prog)s [options] [-- extra server flags]")
    ap.add_argument("--binary", default=str(REPO / "target/release/rlattack"))
    ap.add_argument("--url", help="a running server (loopback only) instead of starting one")
    ap.add_argument("--api-key", help="with --url: the server's API key")
    ap.add_argument("--pid", type=int, help="with --url: the server's pid, for RSS samples")
    ap.add_argument("--policy-dir", default=str(REPO / "policies"),
                    help="copied for the server; the source of uploads")
    ap.add_argument("--policy", default="goal", help="policy id the requests use (its file is also uploaded)")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--clients", type=int, default=6)
    ap.add_argument("--slow-clients", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the report here")
    ap.add_argument("--no-shutdown-probe", action="store_true",
                    help="do not hold a partial-header connection open across SIGTERM")
    args = ap.parse_args(argv)
    if args.url and not args.api_key:
        ap.error("--url needs --api-key (the upload requests use it)")
    if args.url and extra:
        ap.error("extra server flags need a server of the soak's own (no --url)")
    return args, extra


def loopback_address(url: str) -> Tuple[str, int]:
    """HOST, PORT of an http:// URL, refusing anything but loopback."""
    m = re.fullmatch(r"http://(\[[^\]]+\]|[^:/]+)(?::(\d+))?/?", url)
    if not m:
        raise SystemExit(f"--url must look like http://127.0.0.1:PORT, got {url!r}")
    host = m.group(1).strip("[]")
    if host not in LOOPBACK:
        raise SystemExit(f"--url must be loopback ({', '.join(sorted(LOOPBACK))}), got {host!r}")
    return host, int(m.group(2) or 80)


def discover(host: str, port: int, api_key: str, args: argparse.Namespace) -> Target:
    """Reads the body limit and the policy's dimension from the server."""
    status, info = get_json(host, port, "/info")
    if status != 200:
        raise RuntimeError(f"GET /info answered {status}")
    status, pol = get_json(host, port, f"/v1/policies/{args.policy}")
    if status != 200:
        raise RuntimeError(f"GET /v1/policies/{args.policy} answered {status}: {pol}")
    policy_bytes = (Path(args.policy_dir) / f"{args.policy}.safetensors").read_bytes()
    return Target(host, port, api_key, args.policy, int(pol["obs_dim"]), info["limits"], policy_bytes)


def run_load(target: Target, rec: Recorder, args: argparse.Namespace, pid: Optional[int],
             alive: Callable[[], bool], run_end: float) -> float:
    """Runs every thread until run_end (or the server dies); returns the seconds it ran."""
    stop = threading.Event()
    start = time.monotonic()
    threads = [threading.Thread(target=Worker(i, target, rec, args.seed).run, args=(run_end, stop), daemon=True)
               for i in range(args.clients)]
    threads += [threading.Thread(target=slow_client, args=(i, target, rec, run_end, stop), daemon=True)
                for i in range(args.slow_clients)]
    threads.append(threading.Thread(target=reference_loop, args=(target, rec, run_end, stop), daemon=True))
    threads.append(threading.Thread(target=monitor_loop, args=(pid, alive, rec, run_end, stop), daemon=True))
    for t in threads:
        t.start()
    # Every thread ends by run_end plus one socket timeout; the join bound is only a safety net.
    for t in threads:
        t.join(timeout=max(0.1, run_end + REQUEST_TIMEOUT_S + 2 - time.monotonic()))
    stuck = sum(t.is_alive() for t in threads)
    if stuck:
        rec.failure("soak", "stuck", f"{stuck} client threads still running after the run")
    return time.monotonic() - start


def main(argv: List[str]) -> int:
    t0 = time.monotonic()
    args, extra = parse_args(argv)
    run_end, hard_end = t0 + args.duration, t0 + args.duration + GRACE_S
    rec = Recorder(t0)
    run_s = 0.0  # stays 0 when setup fails: no load ran
    server_info: Dict[str, Any] = {"managed": not args.url, "exit_code": None, "shutdown_s": None,
                                   "killed": False, "shutdown_probe": False, "log_problems": []}
    with tempfile.TemporaryDirectory(prefix="rlattack-soak-") as tmp:
        own: Optional[OwnServer] = None
        try:
            if args.url:
                host, port = loopback_address(args.url)
                api_key, pid = args.api_key, args.pid
                alive = (lambda: read_rss(pid) is not None) if pid else (lambda: True)
            else:
                own = OwnServer(args.binary, Path(args.policy_dir), extra, Path(tmp))
                host, port = own.wait_listening(min(run_end, t0 + 15))
                if host not in LOOPBACK:
                    raise RuntimeError(f"the server listens on {host}, not loopback; check the extra flags")
                api_key, pid, alive = own.api_key, own.proc.pid, own.alive
            wait_health(host, port, min(run_end, t0 + 15))
            target = discover(host, port, api_key, args)
            status, ready = get_json(host, port, "/ready")
            if status != 200:
                rec.failure("ready", status, f"/ready: {ready}")
            sample_rss(pid, rec)
            run_s = run_load(target, rec, args, pid, alive, run_end)
            sample_rss(pid, rec)
            if own is not None:
                probe = None if args.no_shutdown_probe else open_shutdown_probe(host, port)
                # Wait as long as the rules allow, but never past the overall time budget.
                code, took, killed = own.stop(min(SHUTDOWN_LIMIT_S, hard_end - time.monotonic() - 1.0))
                if probe is not None:
                    probe.close()
                server_info.update(exit_code=code, shutdown_s=None if took is None else round(took, 3),
                                   killed=killed, shutdown_probe=probe is not None,
                                   log_problems=own.log_problems()[:10])
                if killed:
                    rec.failure("shutdown", "killed", f"still running {took:.1f} s after SIGTERM (the time budget)")
                elif took is None:
                    pass  # it had died during the run, a failure recorded already
                elif code != 0:
                    rec.failure("shutdown", code, f"exit code {code}; log: {own.log_tail(5)}")
                elif took > SHUTDOWN_LIMIT_S:
                    rec.failure("shutdown", code, f"took {took:.1f} s > {SHUTDOWN_LIMIT_S:.0f} s")
        except (RuntimeError, OSError, http.client.HTTPException, ValueError, KeyError) as e:
            rec.failure("setup", "error", str(e))
        finally:
            if own is not None and own.alive():
                own.proc.kill()  # only after an error above: never leave the child behind
                own.proc.wait(timeout=5)
                server_info.update(exit_code=own.proc.returncode, killed=True)
    report = summarize(rec, run_s, server_info)
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 1 if report["failure_count"] else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
