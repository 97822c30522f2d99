//! Hostile clients: deadlines, slow and silent connections, SIGTERM, body budgets, /ready, keys, trailing bytes, writing clients.

use super::*;

/// Deadlines hold outside the attack loop: a slow `/v1/act`, `/v1/divergence` or attack
/// diagnostics answer 503 at the deadline *and stop the work*: the worker counts the job it cut
/// short (once), its slot empties, and the next tiny request on the single worker is answered.
#[test]
fn deadlines_stop_act_divergence_and_diagnostics() {
    let wide = init_policy(&InitSpec { seed: 2, ..common::spec(64, &[2048, 2048], 2) });
    let paper = common::paper_policy();
    let s = TestServer::start(
        &[("wide", &wide), ("paper", &paper)],
        &["--workers", "1", "--request-timeout", "0.5", "--max-rows", "16384", "--max-body-bytes", "64000000"],
    );
    let slow: Vec<(&str, Value)> = vec![
        ("/v1/act", json!({"policy": "wide", "observations": rows(16384, 64, 1)})),
        ("/v1/divergence", json!({"policy": "paper", "p_observations": rows(1000, 60, 1), "q_observations": rows(1000, 60, 2), "js_samples": 20000})),
        ("/v1/attack", json!({"policy": "paper", "observations": rows(2000, 60, 1), "attack": "fgsm", "js_samples": 10000})),
    ];
    let stopped = || metric(&s, "rlattack_cancelled_total{reason=\"deadline_exceeded\"}").unwrap_or(0.0);
    for (path, body) in slow {
        let before = stopped();
        let a = post_json(&s, path, &body);
        a.error(503, "deadline_exceeded");
        // Counted by the worker when it stops the job; a job that ran to its end is not counted.
        wait_until("the slow job to stop", Duration::from_secs(60), || metric(&s, "rlattack_in_flight") == Some(0.0));
        assert_eq!(stopped(), before + 1.0, "{path}: the worker stopped the job once");
        let b = post_json(&s, "/v1/act", &json!({"policy": "paper", "observations": rows(1, 60, 1)}));
        assert_eq!(b.status, 200, "{path}: the next request: {}", b.text);
    }
}

/// Reads until the server closes the connection; returns how long that took (None: still open
/// after `limit`).
fn closed_within(mut sock: TcpStream, limit: Duration) -> Option<Duration> {
    let t = Instant::now();
    sock.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let mut buf = [0u8; 4096];
    while t.elapsed() < limit {
        match sock.read(&mut buf) {
            Ok(0) => return Some(t.elapsed()),
            Ok(_) => {}
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(_) => return Some(t.elapsed()),
        }
    }
    None
}

/// Header, body and idle timeouts and the connection cap: silent, slowloris and idle
/// kept-alive connections are closed after `--header-read-timeout`, a slow body answers 408, and
/// more connections than the cap (with a file-descriptor limit below the attack) are shed with
/// a 503 while `/health` keeps answering.
#[test]
fn slow_and_silent_connections_are_timed_out_and_capped() {
    let paper = common::paper_policy();
    let p =
        Proc::start_with(&[("paper", &paper)], &["--header-read-timeout", "1", "--body-read-timeout", "1", "--max-connections", "100"], Some(256));
    let addr = p.server.addr;
    // Silent, slowloris, idle after one request.
    let silent: Vec<TcpStream> = (0..20).map(|_| TcpStream::connect(addr).unwrap()).collect();
    let slowloris = TcpStream::connect(addr).unwrap();
    let mut loris = slowloris.try_clone().unwrap();
    let dribble = std::thread::spawn(move || {
        for b in b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa".iter() {
            if loris.write_all(&[*b]).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    });
    let mut idle = TcpStream::connect(addr).unwrap();
    write!(idle, "GET /health HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut first = [0u8; 512];
    let n = idle.read(&mut first).unwrap();
    assert!(String::from_utf8_lossy(&first[..n]).starts_with("HTTP/1.1 200"));
    for (what, sock) in silent.into_iter().map(|s| ("silent", s)).chain([("slowloris", slowloris), ("idle keep-alive", idle)]) {
        // Without the 1-s timeouts these would stay open for good.
        closed_within(sock, Duration::from_secs(60)).unwrap_or_else(|| panic!("a {what} connection stayed open 60 s"));
    }
    let _ = dribble.join();

    // A slow body: 408 with the JSON body.
    let mut slow = TcpStream::connect(addr).unwrap();
    write!(slow, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{{\"obs").unwrap();
    let mut text = String::new();
    slow.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let _ = slow.read_to_string(&mut text);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("\"error_type\":\"body_timeout\""), "{text}");

    // Over the cap (and over the fd limit of 256 if there were no cap): 300 silent connections.
    let flood: Vec<TcpStream> = (0..300).filter_map(|_| TcpStream::connect(addr).ok()).collect();
    let h = to_answer(agent().get(&p.server.url("/health")).call());
    assert!(h.status == 200 || (h.status == 503 && h.json()["error_type"] == "overloaded"), "{} {}", h.status, h.text);
    // Once the header timeout has shed the flood, /health is 200 again.
    wait_until("the flood to be shed", Duration::from_secs(60), || get(&p.server, "/health").status == 200);
    drop(flood);
}

/// SIGTERM while clients hold a half-sent header and a half-sent body: the server exits 0
/// within `--shutdown-grace` (plus a margin), instead of hanging.
#[cfg(unix)]
#[test]
fn sigterm_drains_within_the_grace_time() {
    let paper = common::paper_policy();
    let mut p = Proc::start(&[("paper", &paper)], &["--header-read-timeout", "600", "--body-read-timeout", "600", "--shutdown-grace", "2"]);
    let addr = p.server.addr;
    let mut header = TcpStream::connect(addr).unwrap();
    write!(header, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Ty").unwrap();
    let mut body = TcpStream::connect(addr).unwrap();
    write!(body, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 500\r\n\r\n{{\"observations\":").unwrap();
    wait_until("both connections to be open, the body's bytes received", Duration::from_secs(30), || {
        crate::http::metric(&p.server, "rlattack_open_connections").is_some_and(|n| n >= 2.0)
            && crate::http::metric(&p.server, "rlattack_body_memory_bytes").is_some_and(|b| b > 0.0)
    });
    let t = Instant::now();
    p.sigterm();
    let status = loop {
        if let Some(s) = p.child.try_wait().unwrap() {
            break s;
        }
        // The grace is 2 s and the connections' timeouts 600 s: a server that waited for them hangs.
        assert!(t.elapsed() < Duration::from_secs(60), "still running {:?} after SIGTERM", t.elapsed());
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(status.code(), Some(0));
    drop((header, body));
}

/// Bodies are received under a shared byte budget and parsed only behind the engine's
/// admission limit, on a worker: with the only slot taken a 16 MB body is refused 429 unparsed;
/// slow bodies hold budget, not engine slots (a normal request still runs); past
/// `--max-body-memory` a new body is refused 429 before it is read; `/health` stays fast while
/// big bodies are parsed, and peak memory stays bounded.
#[test]
fn bodies_are_budgeted_and_parsed_behind_admission() {
    let paper = common::paper_policy();
    let p = Proc::start(
        &[("paper", &paper)],
        &[
            "--workers",
            "1",
            "--max-concurrent",
            "1",
            "--max-body-memory",
            "20000000",
            "--max-body-bytes",
            "16777216",
            "--max-upload-bytes",
            "16777216",
        ],
    );
    let s = &p.server;
    // Slow bodies (more of them than engine slots) do not block the engine, and declaring a size
    // reserves nothing: budget is taken as bytes arrive.
    let slow: Vec<TcpStream> = (0..4)
        .map(|_| {
            let mut c = TcpStream::connect(s.addr).unwrap();
            write!(c, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 5000000\r\n\r\n{{").unwrap();
            c
        })
        .collect();
    wait_until("the slow bodies' first bytes", Duration::from_secs(30), || {
        crate::http::metric(s, "rlattack_body_memory_bytes").is_some_and(|b| b >= 4.0)
    });
    let a = post_json(s, "/v1/act", &json!({"policy": "paper", "observations": rows(1, 60, 1)}));
    assert_eq!(a.status, 200, "slow bodies held the engine: {}", a.text);
    // A client that has sent 12 MB of its body holds 12 MB of the 20 MB budget: a 10 MB body then
    // runs out of room and is refused (without the 12 MB one it would fit).
    let ten = format!("{{\"policy\":\"paper\",\"observations\":[[0]],\"pad\":\"{}\"}}", "x".repeat(10_000_000));
    let mut first = TcpStream::connect(s.addr).unwrap();
    write!(first, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 15000000\r\n\r\n").unwrap();
    first.write_all(&vec![b' '; 12_000_000]).unwrap();
    wait_until("12 MB of the first body", Duration::from_secs(30), || {
        crate::http::metric(s, "rlattack_body_memory_bytes").is_some_and(|b| b >= 12_000_000.0)
    });
    let a = post_raw(s, "/v1/act", Some("application/json"), ten.as_bytes(), &[]);
    let e = a.error(429, "overloaded");
    assert!(e["error"].as_str().unwrap().contains("--max-body-memory"), "{e}");
    drop((slow, first));

    let big = format!("{{\"policy\":\"paper\",\"observations\":[[0]],\"attack\":\"fgsm\",\"epsilon\":[{}0]}}", "0,".repeat(8_300_000));
    assert!(big.len() > 16_000_000 && big.len() < 16 << 20);
    let heavy = crate::http::send_raw(s.addr, "POST", "/v1/attack", &crate::http::heavy_attack("paper").to_string());
    wait_until("the heavy attack to hold the slot", Duration::from_secs(20), || crate::http::metric(s, "rlattack_in_flight") == Some(1.0));
    // Refused, not queued behind the heavy attack (which would parse it and answer 413 or 422).
    let a = post_raw(s, "/v1/attack", Some("application/json"), big.as_bytes(), &[]);
    let e = a.error(429, "overloaded");
    assert!(e["error"].as_str().unwrap().contains("concurrent engine requests"), "{e}");
    // The heavy attack's client resets (a clean close would leave the job to its deadline).
    socket2::SockRef::from(&heavy).set_linger(Some(Duration::ZERO)).unwrap();
    drop(heavy);
    wait_until("the slot to free", Duration::from_secs(10), || crate::http::metric(s, "rlattack_in_flight") == Some(0.0));

    // Two clients sending 16 MB bodies (parsed on the worker, then refused): /health stays fast.
    let base = p.rss_mb();
    let url = s.url("/v1/attack");
    let senders: Vec<_> = (0..2)
        .map(|_| {
            let (url, big) = (url.clone(), big.clone());
            std::thread::spawn(move || {
                let mut statuses = Vec::new();
                for _ in 0..3 {
                    statuses.push(to_answer(agent().post(&url).header("content-type", "application/json").send(big.as_bytes())).status);
                }
                statuses
            })
        })
        .collect();
    // /health answers throughout (its latency is a benchmark's business, printed below).
    let mut worst = Duration::ZERO;
    for _ in 0..40 {
        let t = Instant::now();
        assert_eq!(get(s, "/health").status, 200);
        worst = worst.max(t.elapsed());
    }
    for h in senders {
        for st in h.join().unwrap() {
            assert!(st == 413 || st == 422 || st == 429, "big body answered {st}");
        }
    }
    let peak = p.peak_mb();
    eprintln!("big bodies: base {base:.0} MB, peak {peak:.0} MB, worst /health {worst:?}");
    assert!(peak < base + 600.0, "peak {peak} MB from {base} MB: parse memory is bounded by the admission limit");
}

/// `/ready` does no work and starts no thread: 64 concurrent calls leave the thread count as
/// it was.
#[test]
fn ready_is_a_lookup() {
    let paper = common::paper_policy();
    let p = Proc::start(&[("paper", &paper)], &["--workers", "2"]);
    assert_eq!(get(&p.server, "/ready").status, 200);
    let threads = p.status("Threads");
    let url = p.server.url("/ready");
    let callers: Vec<_> = (0..64)
        .map(|_| {
            let url = url.clone();
            std::thread::spawn(move || to_answer(agent().get(&url).call()))
        })
        .collect();
    for c in callers {
        let a = c.join().unwrap();
        assert_eq!(a.status, 200, "{}", a.text);
        assert!(a.json()["checked"]["paper"].as_f64().is_some());
    }
    assert_eq!(p.status("Threads"), threads, "/ready started threads");
}

/// An empty API key refuses to start (flag and environment); `--api-key-file` works; the
/// bearer scheme is case-insensitive.
#[test]
fn api_keys_cannot_be_empty_and_bearer_is_case_insensitive() {
    let bin = env!("CARGO_BIN_EXE_rlattack");
    for (args, env) in [(vec!["--api-key", ""], None), (vec![], Some("")), (vec!["--api-key", "  "], None)] {
        let mut c = std::process::Command::new(bin);
        c.args(["serve", "--port", "0", "--policy-dir", "/nonexistent-dir-x"]).args(&args).env_remove("RLATTACK_API_KEY");
        if let Some(v) = env {
            c.env("RLATTACK_API_KEY", v);
        }
        let out = c.output().unwrap();
        assert!(!out.status.success(), "{args:?} {env:?} must not start");
        assert!(String::from_utf8_lossy(&out.stderr).contains("--api-key"), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let paper = common::paper_policy();
    let keyfile = std::env::temp_dir().join(format!("rlattack-keyfile-{}", std::process::id()));
    std::fs::write(&keyfile, "file-key\n").unwrap();
    let p = Proc::start(&[("paper", &paper)], &["--api-key-file", keyfile.to_str().unwrap()]);
    let bytes = policy_bytes(&paper);
    put(&p.server, "/v1/policies/x", &bytes, &[]).error(401, "unauthorized");
    put(&p.server, "/v1/policies/x", &bytes, &[("authorization", "Bearer wrong")]).error(401, "unauthorized");
    for scheme in ["Bearer", "bearer", "BEARER"] {
        let a = put(&p.server, "/v1/policies/x", &bytes, &[("authorization", &format!("{scheme} file-key"))]);
        assert!(a.status == 201 || a.status == 200, "{scheme}: {}", a.text);
    }
    let _ = std::fs::remove_file(keyfile);
}

/// Bytes after the JSON value are a 400, and a huge unknown field name is not echoed back in
/// full.
#[test]
fn trailing_bytes_and_huge_field_names_are_refused_briefly() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &[]);
    let one = json!({"policy": "paper", "observations": rows(1, 60, 1)}).to_string();
    for body in [format!("{one} xyz"), format!("{one}{one}"), format!("{one}\n}}")] {
        let a = post_raw(&s, "/v1/act", Some("application/json"), body.as_bytes(), &[]);
        let e = a.error(400, "invalid_json");
        assert_eq!(e["field"], "body", "{e}");
    }
    assert_eq!(post_raw(&s, "/v1/act", Some("application/json"), format!("{one}\n  \t").as_bytes(), &[]).status, 200, "trailing whitespace is fine");
    let name = "f".repeat(10 << 20);
    let body = format!("{{\"policy\":\"paper\",\"observations\":[[0]],\"{name}\":1}}");
    let a = post_raw(&s, "/v1/act", Some("application/json"), body.as_bytes(), &[]);
    a.error(400, "invalid_json");
    assert!(a.text.len() < 2048, "the error body is {} bytes", a.text.len());
}

/// An over-limit body reaches a client that writes it all before reading (a raw socket, and
/// the project's Python client on urllib) as the 413 JSON body, not a broken pipe.
#[test]
fn over_limit_bodies_reach_writing_clients_as_413() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--max-body-bytes", "100000"]);
    let big = json!({"policy": "paper", "observations": rows(2000, 60, 1)}).to_string();
    assert!(big.len() > 1_000_000);
    // Raw: write everything, then read.
    let mut sock = TcpStream::connect(s.addr).unwrap();
    write!(sock, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n", big.len()).unwrap();
    sock.write_all(big.as_bytes()).expect("the whole body is accepted (drained) before the answer");
    let mut text = String::new();
    sock.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let _ = sock.read_to_string(&mut text);
    assert!(text.starts_with("HTTP/1.1 413"), "{text}");
    assert!(text.contains("\"error_type\":\"body_too_large\""), "{text}");
    // The Python client.
    let client_dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("clients/python");
    let script = format!(
        "import sys, rlattack_client as r\n\
         c = r.Client('{}')\n\
         try:\n    c.act([[0.1] * 60] * 2000, policy='paper')\nexcept r.ApiError as e:\n    print(e.status, e.error_type, e.field)\n",
        s.url("")
    );
    let out = std::process::Command::new("python3").arg("-c").arg(&script).env("PYTHONPATH", &client_dir).output().expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.trim(), "413 body_too_large body", "stderr: {}", String::from_utf8_lossy(&out.stderr));
}
