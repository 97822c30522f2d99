//! Load, cancellation and shutdown: shedding, a client that goes away, draining.

use super::*;

/// Many concurrent heavy requests against 1 worker and 2 admission slots: some are refused with
/// 429 + Retry-After at once, the rest succeed, none gets any other status, and the service
/// answers normally afterwards.
#[test]
fn overload_sheds_with_429_and_the_service_recovers() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--workers", "1", "--max-concurrent", "2"]);
    let body = json!({"policy": "paper", "observations": rows(256, 60, 2), "attack": "pgd", "iterations": 3000}).to_string();
    let url = s.url("/v1/attack");
    // Each answer's place in the order the answers arrived (an event order, not a clock).
    let arrived = AtomicU64::new(0);
    let results: Vec<(u16, Option<String>, u64)> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..12)
            .map(|_| {
                let (url, body, arrived) = (url.clone(), body.clone(), &arrived);
                sc.spawn(move || {
                    let a = to_answer(agent().post(&url).header("content-type", "application/json").send(body.as_bytes()));
                    (a.status, a.headers.get("retry-after").cloned(), arrived.fetch_add(1, Ordering::SeqCst))
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let ok = results.iter().filter(|r| r.0 == 200).count();
    let shed: Vec<_> = results.iter().filter(|r| r.0 == 429).collect();
    let other: Vec<_> = results.iter().filter(|r| r.0 != 200 && r.0 != 429).collect();
    assert!(other.is_empty(), "no other statuses: {other:?}");
    assert!(ok >= 1, "some succeed: {results:?}");
    assert!(!shed.is_empty(), "some are shed: {results:?}");
    let last_ok = results.iter().filter(|r| r.0 == 200).map(|r| r.2).max().unwrap();
    for r in &shed {
        assert_eq!(r.1.as_deref(), Some("1"), "Retry-After");
        assert!(r.2 < last_ok, "a refusal comes while the admitted work runs, not after queueing: answer {} of 12, the last success {last_ok}", r.2);
    }
    assert!(metric(&s, "rlattack_rejected_total{reason=\"overloaded\"}").unwrap_or(0.0) >= shed.len() as f64);
    // Afterwards: healthy, and an attack goes through.
    assert_eq!(get(&s, "/health").status, 200);
    let a = post_json(&s, "/v1/attack", &json!({"policy": "paper", "observations": rows(1, 60, 1), "attack": "dapgd", "iterations": 10}));
    assert_eq!(a.status, 200, "{}", a.text);
}

/// A client whose connection fails mid-attack (a reset: the socket closed with data unread, or
/// SO_LINGER 0) stops the work: in-flight work drops to zero long before the attack would have
/// finished, and the cancellation is counted.
#[test]
fn a_client_that_goes_away_stops_the_work() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--workers", "1"]);
    let before = metric(&s, "rlattack_cancelled_total{reason=\"client_gone\"}").unwrap_or(0.0);
    let sock = send_raw(s.addr, "POST", "/v1/attack", &heavy_attack("paper").to_string());
    wait_until("the attack to start", Duration::from_secs(20), || metric(&s, "rlattack_in_flight") == Some(1.0));
    socket2::SockRef::from(&sock).set_linger(Some(Duration::ZERO)).unwrap();
    drop(sock);
    wait_until("the attack to stop", Duration::from_secs(60), || metric(&s, "rlattack_in_flight") == Some(0.0));
    let after = metric(&s, "rlattack_cancelled_total{reason=\"client_gone\"}").unwrap_or(0.0);
    assert!(after >= before + 1.0, "cancellation counted ({before} → {after})");
    assert_eq!(post_json(&s, "/v1/act", &json!({"policy": "paper", "observations": rows(1, 60, 1)})).status, 200);
}

/// A client that half-closes its sending side after a whole request (shutdown(SHUT_WR), as some
/// HTTP/1.0 tools do) still gets its answer: a read EOF after a complete request is not a
/// disconnect. Also for an engine call that runs a while.
#[test]
fn a_half_closed_client_gets_its_answer() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--workers", "1"]);
    for (method, path, body) in [
        ("GET", "/health", String::new()),
        ("POST", "/v1/attack", json!({"policy": "paper", "observations": rows(64, 60, 1), "attack": "dapgd", "iterations": 400}).to_string()),
    ] {
        let mut sock = TcpStream::connect(s.addr).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        let ct = if body.is_empty() { String::new() } else { "Content-Type: application/json\r\n".to_string() };
        write!(sock, "{method} {path} HTTP/1.1\r\nHost: t\r\n{ct}Content-Length: {}\r\n\r\n{body}", body.len()).unwrap();
        sock.shutdown(std::net::Shutdown::Write).unwrap();
        let mut answer = String::new();
        let _ = sock.read_to_string(&mut answer);
        assert!(answer.starts_with("HTTP/1.1 200"), "{method} {path} after a half-close: {:?}", &answer[..answer.len().min(200)]);
    }
}

/// Shutdown while requests are in flight: they finish with 200, `run` returns Ok, and the port
/// stops accepting.
#[test]
fn shutdown_finishes_requests_in_flight() {
    let paper = common::paper_policy();
    let mut s = TestServer::start(&[("paper", &paper)], &["--workers", "2"]);
    let url = s.url("/v1/attack");
    let body = json!({"policy": "paper", "observations": rows(512, 60, 3), "attack": "pgd", "iterations": 2000}).to_string();
    let clients: Vec<_> = (0..2)
        .map(|_| {
            let (url, body) = (url.clone(), body.clone());
            std::thread::spawn(move || to_answer(agent().post(&url).header("content-type", "application/json").send(body.as_bytes())))
        })
        .collect();
    wait_until("both attacks to run", Duration::from_secs(20), || metric(&s, "rlattack_in_flight") == Some(2.0));
    let addr = s.addr;
    s.shutdown().expect("run returns Ok");
    for c in clients {
        let a = c.join().unwrap();
        assert_eq!(a.status, 200, "{}", a.text);
        assert_eq!(a.json()["adversarial_observations"].as_array().unwrap().len(), 512);
    }
    assert!(TcpStream::connect_timeout(&addr, Duration::from_millis(500)).is_err(), "no longer listening");
}

/// The binary: `rlattack serve --port 0` prints its address, serves, and on SIGTERM finishes the
/// request in flight and exits 0.
#[cfg(unix)]
#[test]
fn the_binary_serves_and_exits_0_on_sigterm() {
    let paper = common::paper_policy();
    let dir = policy_dir(&[("paper", &paper)]);
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack"))
        .args(["serve", "--port", "0", "--policy-dir", dir.to_str().unwrap(), "--log-format", "json"])
        .env_remove("RAYON_NUM_THREADS")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let addr: SocketAddr = line.trim().strip_prefix("rlattack: listening on http://").expect(&line).parse().unwrap();
    let s = TestServer { addr, dir: dir.clone(), local: None };
    let info = get(&s, "/info").json();
    assert_eq!(info["limits"]["rayon_num_threads"], "1", "serve defaults RAYON_NUM_THREADS to 1");
    let url = s.url("/v1/attack");
    let body = json!({"policy": "paper", "observations": rows(512, 60, 3), "attack": "pgd", "iterations": 2000}).to_string();
    let client = std::thread::spawn(move || to_answer(agent().post(&url).header("content-type", "application/json").send(body.as_bytes())));
    wait_until("the attack to run", Duration::from_secs(20), || metric(&s, "rlattack_in_flight") == Some(1.0));
    let killed = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(killed.success());
    let a = client.join().unwrap();
    assert_eq!(a.status, 200, "{}", a.text);
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(0));
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    let first: Value = serde_json::from_str(err.lines().next().unwrap()).expect("JSON log lines");
    assert!(first["fields"]["message"].is_string());
}

/// The binary refuses a policy folder holding a file that does not load, naming the file.
#[test]
fn the_binary_refuses_a_bad_policy_file_at_start() {
    let dir = policy_dir(&[]);
    std::fs::write(dir.join("broken.safetensors"), b"nope").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack"))
        .args(["serve", "--port", "0", "--policy-dir", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.safetensors"), "{err}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack")).args(["serve", "--port", "0", "--policy", "x"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("ID=FILE"));
}
