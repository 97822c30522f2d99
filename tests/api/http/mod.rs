//! The HTTP service, end to end: a real server on 127.0.0.1 port 0 per test, talked to over
//! HTTP (ureq, and raw sockets where a client must vanish mid-request).

use crate::common;
use rlattack::engine::init::{init_policy, InitSpec};
use rlattack::engine::loader::to_safetensors;
use rlattack::engine::model::PolicyModel;
use rlattack::http::{ServeConfig, Server};
use serde_json::{json, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

// ---------------------------------------------------------------------------------------------
// Harness

static DIRS: AtomicU64 = AtomicU64::new(0);

/// A fresh folder with `policies` written as rlattack safetensors.
pub(crate) fn policy_dir(policies: &[(&str, &PolicyModel)]) -> PathBuf {
    let n = DIRS.fetch_add(1, Ordering::SeqCst);
    let dir = std::env::temp_dir().join(format!("rlattack-http-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for (id, m) in policies {
        std::fs::write(dir.join(format!("{id}.safetensors")), policy_bytes(m)).unwrap();
    }
    dir
}

pub(crate) fn policy_bytes(m: &PolicyModel) -> Vec<u8> {
    to_safetensors(m, &BTreeMap::new()).unwrap()
}

pub(crate) fn small_policy(seed: u64) -> PolicyModel {
    init_policy(&InitSpec { seed, ..common::spec(7, &[16, 12], 3) })
}

/// A small SA-RL adversary file for `small_policy` (its victim hash is a placeholder).
pub(crate) fn adversary_bytes() -> Vec<u8> {
    let m = init_policy(&common::spec(7, &[8], 7));
    let spec = rlattack::engine::adversary::AdversarySpec {
        kind: "sa-rl".into(),
        objective: "reward".into(),
        epsilon: 0.1,
        budget_space: "raw".into(),
        victim_sha256: "0".repeat(64),
    };
    to_safetensors(&m, &spec.to_metadata()).unwrap()
}

pub(crate) fn categorical_policy() -> PolicyModel {
    init_policy(&InitSpec { categorical: true, ..common::spec(5, &[8], 4) })
}

pub(crate) struct TestServer {
    pub(crate) addr: SocketAddr,
    /// The policy folder it serves.
    pub(crate) dir: PathBuf,
    /// The in-process server (None: a server in another process, stopped by its owner).
    pub(crate) local: Option<rlattack::http::LocalServer>,
}

impl TestServer {
    /// Starts the real server (the library's `Server`, as `rlattack serve` runs it) on port 0.
    pub(crate) fn start(policies: &[(&str, &PolicyModel)], args: &[&str]) -> TestServer {
        Self::start_in(policy_dir(policies), args)
    }

    /// Serves `dir` (which the server owns from now on: it is removed on drop).
    pub(crate) fn start_in(dir: PathBuf, args: &[&str]) -> TestServer {
        let served = dir.clone();
        let mut all = vec!["--policy-dir".to_string(), dir.display().to_string(), "--port".into(), "0".into()];
        all.extend(args.iter().map(|s| s.to_string()));
        let config = ServeConfig::from_args(all).expect("valid test flags");
        let server = Server::build(config).expect("server builds").spawn_local().expect("server bound");
        TestServer { addr: server.addr(), dir: served, local: Some(server) }
    }

    pub(crate) fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// Signals shutdown and waits for `run` to return.
    fn shutdown(&mut self) -> std::io::Result<()> {
        self.local.as_mut().map(|l| l.shutdown()).unwrap_or(Ok(()))
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        let _ = self.shutdown();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// One answer: status, headers (lower-case names), body text.
pub(crate) struct Answer {
    pub(crate) status: u16,
    pub(crate) headers: BTreeMap<String, String>,
    pub(crate) text: String,
    /// The body as received (the binary encoding's answers are not text).
    pub(crate) bytes: Vec<u8>,
}

impl Answer {
    pub(crate) fn json(&self) -> Value {
        serde_json::from_str(&self.text).unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.text))
    }
    /// Asserts the one error body shape and returns it.
    pub(crate) fn error(&self, status: u16, error_type: &str) -> Value {
        assert_eq!(self.status, status, "status; body: {}", self.text);
        assert!(self.headers.get("content-type").is_some_and(|c| c.starts_with("application/json")), "error bodies are JSON");
        let v = self.json();
        assert_eq!(v["error_type"], error_type, "body: {}", self.text);
        assert!(v["error"].as_str().is_some_and(|s| !s.is_empty()));
        for k in v.as_object().unwrap().keys() {
            assert!(["error", "error_type", "field"].contains(&k.as_str()), "unexpected key {k}");
        }
        v
    }
}

pub(crate) fn agent() -> ureq::Agent {
    let config = ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(Duration::from_secs(120))).build();
    ureq::Agent::new_with_config(config)
}

pub(crate) fn to_answer(r: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> Answer {
    let mut r = r.expect("the server answers");
    let status = r.status().as_u16();
    let headers = r.headers().iter().map(|(k, v)| (k.as_str().to_ascii_lowercase(), v.to_str().unwrap_or("").to_string())).collect();
    let bytes = r.body_mut().with_config().limit(200 << 20).read_to_vec().unwrap_or_default();
    let text = String::from_utf8_lossy(&bytes).into_owned();
    Answer { status, headers, text, bytes }
}

pub(crate) fn get(s: &TestServer, path: &str) -> Answer {
    to_answer(agent().get(&s.url(path)).call())
}

pub(crate) fn post_json(s: &TestServer, path: &str, body: &Value) -> Answer {
    post_raw(s, path, Some("application/json"), body.to_string().as_bytes(), &[])
}

pub(crate) fn post_raw(s: &TestServer, path: &str, content_type: Option<&str>, body: &[u8], headers: &[(&str, &str)]) -> Answer {
    let mut req = agent().post(&s.url(path));
    if let Some(ct) = content_type {
        req = req.header("content-type", ct);
    }
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    to_answer(req.send(body))
}

pub(crate) fn put(s: &TestServer, path: &str, body: &[u8], headers: &[(&str, &str)]) -> Answer {
    let mut req = agent().put(&s.url(path)).header("content-type", "application/octet-stream");
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    to_answer(req.send(body))
}

pub(crate) fn delete(s: &TestServer, path: &str, headers: &[(&str, &str)]) -> Answer {
    let mut req = agent().delete(&s.url(path));
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    to_answer(req.call())
}

pub(crate) fn rows(n: usize, d: usize, seed: u64) -> Vec<Vec<f64>> {
    let flat = common::observations(n, d, seed);
    flat.chunks(d).map(|c| c.iter().map(|v| *v as f64).collect()).collect()
}

/// A request that keeps one worker busy for seconds on the paper-shape policy (1024 × 10 000
/// obs-iterations), unless cancelled: PGD, whose loss draws every step, so no row settles early.
pub(crate) fn heavy_attack(policy: &str) -> Value {
    json!({"policy": policy, "observations": rows(1024, 60, 5), "attack": "pgd", "iterations": 10000})
}

pub(crate) fn metric(s: &TestServer, name_and_labels: &str) -> Option<f64> {
    let text = get(s, "/metrics").text;
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| l.strip_prefix(name_and_labels).and_then(|rest| rest.trim().parse::<f64>().ok()))
}

pub(crate) fn wait_until(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Sends a request on a raw socket and returns the socket without reading the answer.
pub(crate) fn send_raw(addr: SocketAddr, method: &str, path: &str, body: &str) -> TcpStream {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(s, "{method} {path} HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}", body.len()).unwrap();
    s.flush().unwrap();
    s
}

mod endpoints;
mod errors;
mod lifecycle;
mod openapi;
mod policies;
