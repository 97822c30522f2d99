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
/// obs-iterations), unless cancelled.
pub(crate) fn heavy_attack(policy: &str) -> Value {
    json!({"policy": policy, "observations": rows(1024, 60, 5), "attack": "dapgd", "iterations": 10000})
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

// ---------------------------------------------------------------------------------------------
// Endpoints

/// Every endpoint answers with the documented shape, and the engine endpoints agree with each
/// other: /v1/act's deterministic actions equal the attack's clean actions, /v1/divergence between
/// the clean and the adversarial rows equals the attack's own diagnostics.
#[test]
fn every_endpoint_answers_and_the_engine_endpoints_agree() {
    let paper = common::paper_policy();
    let small = small_policy(3);
    let cat = categorical_policy();
    let s = TestServer::start(&[("paper", &paper), ("small", &small), ("cat", &cat)], &[]);

    let h = get(&s, "/health");
    assert_eq!(h.status, 200);
    assert_eq!(h.json()["status"], "ok");
    let r = get(&s, "/ready");
    assert_eq!(r.status, 200, "{}", r.text);
    let checked = r.json()["checked"].as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(checked, vec!["cat", "paper", "small"]);

    let info = get(&s, "/info").json();
    assert_eq!(info["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(info["policies"], json!(["cat", "paper", "small"]));
    assert_eq!(info["limits"]["max_rows"], 4096);
    assert_eq!(info["limits"]["max_iterations"], 10000);
    assert_eq!(info["limits"]["max_work"], 20_000_000);
    assert_eq!(info["limits"]["max_body_bytes"], 16 * 1024 * 1024);
    assert_eq!(info["attacks"].as_array().unwrap().len(), 12);
    // The kernel variant is the one this process's own engine selected.
    assert_eq!(info["kernels"], rlattack::engine::Isa::selected().name());

    // The catalogue is byte-for-byte the CLI's.
    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack")).args(["attacks", "--json"]).output().unwrap();
    assert!(cli.status.success());
    let cli_json: Value = serde_json::from_slice(&cli.stdout).unwrap();
    assert_eq!(get(&s, "/v1/attacks").json(), cli_json);

    let list = get(&s, "/v1/policies").json();
    let ids: Vec<&str> = list["policies"].as_array().unwrap().iter().map(|p| p["id"].as_str().unwrap()).collect();
    assert_eq!(ids, vec!["cat", "paper", "small"]);
    let p = get(&s, "/v1/policies/paper").json();
    assert_eq!((p["obs_dim"].as_u64(), p["act_dim"].as_u64()), (Some(60), Some(2)));
    assert_eq!(p["hidden"], json!([64, 64]));
    assert_eq!(p["distribution"], "gaussian");
    let bytes = std::fs::read(s.dir.join("paper.safetensors")).unwrap();
    assert_eq!(p["file_size"].as_u64(), Some(bytes.len() as u64));
    use sha2::Digest;
    assert_eq!(p["sha256"].as_str().unwrap(), format!("{:x}", sha2::Sha256::digest(&bytes)));
    assert_eq!(get(&s, "/v1/policies/cat").json()["distribution"], "categorical");

    // Attack with actions.
    let obs = rows(3, 60, 11);
    let a = post_json(
        &s,
        "/v1/attack",
        &json!({"policy": "paper", "observations": obs, "attack": "dapgd",
        "epsilon": 0.05, "iterations": 30, "include_actions": true}),
    );
    assert_eq!(a.status, 200, "{}", a.text);
    let a = a.json();
    assert_eq!(a["policy"], "paper");
    assert_eq!(a["attack"], "dapgd");
    assert_eq!(a["parameters"]["iterations"], 30);
    assert_eq!(a["parameters"]["norm"], "linf");
    assert!(a["parameters"]["alpha"].as_f64().is_some(), "defaults are filled in");
    assert!(a["timings"]["total_ms"].as_f64().unwrap() > 0.0);
    let adv = a["adversarial_observations"].as_array().unwrap();
    assert_eq!(adv.len(), 3);
    for (r, row) in adv.iter().enumerate() {
        for (i, v) in row.as_array().unwrap().iter().enumerate() {
            assert!((v.as_f64().unwrap() - obs[r][i]).abs() <= 0.05 + 1e-6, "budget kept");
        }
    }
    assert!(a["diagnostics"]["mean"]["bhattacharyya"].as_f64().unwrap() > 0.0);
    let clean = a["actions"]["clean"].as_array().unwrap();
    assert_eq!(clean.len(), 3);
    assert!(clean[0]["mean"].is_array() && clean[0]["std"].is_array());

    // /v1/act deterministic = the attack's clean actions.
    let act = post_json(&s, "/v1/act", &json!({"policy": "paper", "observations": obs}));
    assert_eq!(act.status, 200, "{}", act.text);
    let act = act.json();
    assert_eq!(act["mode"], "deterministic");
    for r in 0..3 {
        assert_eq!(act["actions"][r], clean[r]["action"]);
        assert_eq!(act["distributions"][r]["mean"], clean[r]["mean"]);
    }
    // Sampled: reproducible per seed, different across seeds and from the deterministic action.
    let sampled = |seed: u64| post_json(&s, "/v1/act", &json!({"policy": "paper", "observations": obs, "mode": "sample", "seed": seed})).json();
    let (s1, s1b, s2) = (sampled(1), sampled(1), sampled(2));
    assert_eq!(s1["actions"], s1b["actions"]);
    assert_ne!(s1["actions"], s2["actions"]);
    assert_ne!(s1["actions"], act["actions"]);
    assert_eq!(s1["seed"], 1);
    // Categorical sampling gives valid indices.
    let cs = post_json(&s, "/v1/act", &json!({"policy": "cat", "observations": rows(20, 5, 1), "mode": "sample", "seed": 3})).json();
    for a in cs["actions"].as_array().unwrap() {
        let k = a[0].as_f64().unwrap();
        assert!((0.0..4.0).contains(&k) && k.fract() == 0.0);
    }

    // /v1/divergence between clean and adversarial = the attack's diagnostics.
    let d = post_json(&s, "/v1/divergence", &json!({"policy": "paper", "p_observations": obs, "q_observations": adv, "js_samples": 0}));
    assert_eq!(d.status, 200, "{}", d.text);
    let d = d.json();
    for r in 0..3 {
        let want = a["diagnostics"]["per_observation"][r]["bhattacharyya"].as_f64().unwrap();
        let got = d["per_observation"][r]["bhattacharyya"].as_f64().unwrap();
        assert!((want - got).abs() <= 1e-9 * want.max(1.0), "row {r}: {want} vs {got}");
        let linf = d["per_observation"][r]["linf"].as_f64().unwrap();
        assert!((linf - a["diagnostics"]["per_observation"][r]["linf"].as_f64().unwrap()).abs() < 1e-9);
    }
    assert!(d["per_observation"][0]["js"].is_null(), "js_samples 0 gives no MC js");
    // Same rows: zero divergence.
    let z = post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": rows(2, 7, 1), "q_observations": rows(2, 7, 1)})).json();
    assert!(z["mean"]["bhattacharyya"].as_f64().unwrap().abs() < 1e-12);

    // Metrics name the routes it served.
    let m = get(&s, "/metrics");
    assert_eq!(m.status, 200);
    assert!(m.headers["content-type"].starts_with("text/plain"));
    for needle in [
        "rlattack_http_requests_total{route=\"/v1/attack\",method=\"POST\",status=\"200\"}",
        "rlattack_attack_duration_seconds_bucket{attack=\"dapgd\"",
        "rlattack_http_request_duration_seconds_bucket",
        "rlattack_queue_depth",
        "rlattack_in_flight",
    ] {
        assert!(m.text.contains(needle), "metrics lack {needle}");
    }

    // The served document is the committed one; the docs page comes from the binary.
    let served = get(&s, "/openapi.json");
    assert_eq!(served.status, 200);
    assert_eq!(served.json(), serde_json::from_str::<Value>(&rlattack::http::openapi_json()).unwrap());
    let docs = get(&s, "/docs/");
    assert_eq!(docs.status, 200);
    assert!(docs.text.contains("swagger"), "Swagger UI page");
    for cdn in ["unpkg.com", "jsdelivr", "cdnjs"] {
        assert!(!docs.text.contains(cdn), "docs page loads from {cdn}");
    }
    let init = get(&s, "/docs/swagger-initializer.js");
    assert_eq!(init.status, 200);
    assert!(init.text.contains("/openapi.json"));
}

/// With one policy loaded, `policy` may be left out; with several it is required, and an unknown
/// id is a 422 that lists the loaded ones.
#[test]
fn the_policy_field_defaults_only_when_unambiguous() {
    let small = small_policy(1);
    let s = TestServer::start(&[("only", &small)], &[]);
    let a = post_json(&s, "/v1/attack", &json!({"observations": rows(1, 7, 1), "attack": "fgsm"}));
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json()["policy"], "only");
    drop(s);

    let other = small_policy(2);
    let s = TestServer::start(&[("a", &small), ("b", &other)], &[]);
    let e = post_json(&s, "/v1/attack", &json!({"observations": rows(1, 7, 1), "attack": "fgsm"})).error(422, "invalid_input");
    assert_eq!(e["field"], "policy");
    let e = post_json(&s, "/v1/attack", &json!({"policy": "c", "observations": rows(1, 7, 1), "attack": "fgsm"})).error(422, "unknown_name");
    assert_eq!(e["field"], "policy");
    assert!(e["error"].as_str().unwrap().contains("a, b"), "lists the loaded ids: {e}");
}

// ---------------------------------------------------------------------------------------------
// Errors

/// Every error class answers the one JSON body, with the status the spec documents and the field
/// it is about.
#[test]
fn error_classes_name_the_field_and_rule() {
    let small = small_policy(1);
    let paper = common::paper_policy();
    let s = TestServer::start(
        &[("small", &small), ("paper", &paper)],
        &["--max-rows", "8", "--max-iterations", "500", "--max-work", "2000", "--max-body-bytes", "4096"],
    );
    let ok_obs = rows(2, 7, 1);
    let attack = |extra: Value| {
        let mut v = json!({"policy": "small", "observations": ok_obs, "attack": "dapgd"});
        for (k, x) in extra.as_object().unwrap() {
            v[k] = x.clone();
        }
        post_json(&s, "/v1/attack", &v)
    };

    // 400: malformed JSON, wrong type, unknown field, missing field, number out of range, empty body.
    let e = post_raw(&s, "/v1/attack", Some("application/json"), b"{\"observations\": [[1,2", &[]).error(400, "invalid_json");
    assert_eq!(e["field"], "observations[0]", "truncated inside the first row");
    let e = post_raw(&s, "/v1/attack", Some("application/json"), b"not json", &[]).error(400, "invalid_json");
    assert_eq!(e["field"], "body");
    let e = attack(json!({"alpha": "big"})).error(400, "invalid_json");
    assert_eq!(e["field"], "alpha");
    let e = attack(json!({"epsilonn": 0.1})).error(400, "invalid_json");
    assert!(e["error"].as_str().unwrap().contains("epsilonn"));
    let e = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": ok_obs})).error(400, "invalid_json");
    assert_eq!(e["field"], "attack");
    let e = post_raw(&s, "/v1/attack", Some("application/json"), br#"{"policy":"small","observations":[[1e400,0,0,0,0,0,0]],"attack":"fgsm"}"#, &[])
        .error(400, "invalid_json");
    assert!(e["field"].as_str().unwrap().starts_with("observations"), "{e}");
    post_raw(&s, "/v1/attack", Some("application/json"), b"", &[]).error(400, "invalid_json");
    let e = post_json(&s, "/v1/act", &json!({"policy": "small", "observations": [[1, 2, 3, 4, 5, 6, null]]})).error(400, "invalid_json");
    assert_eq!(e["field"], "observations[0][6]");
    // NaN and infinities as Python's json.dumps writes them: named as such, at their place.
    for (body, token, field) in [
        (&br#"{"policy":"small","observations":[[1,2,NaN,0,0,0,0]],"attack":"fgsm"}"#[..], "NaN", "observations[0][2]"),
        (br#"{"policy":"small","observations":[[1,2,3,0,0,0,0],[0,0,0,0,0,0,-Infinity]],"attack":"fgsm"}"#, "-Infinity", "observations[1][6]"),
        (b"{\"policy\":\"small\",\n\"observations\":[[1,2,3,0,0,0,0]],\n\"attack\":\"fgsm\",\"epsilon\":Infinity}", "Infinity", "epsilon"),
    ] {
        let e = post_raw(&s, "/v1/attack", Some("application/json"), body, &[]).error(400, "invalid_json");
        assert_eq!(e["field"], field, "{e}");
        assert!(e["error"].as_str().unwrap().contains(&format!("{token} is not a number JSON can carry")), "{e}");
    }

    // 415.
    post_raw(&s, "/v1/attack", Some("text/plain"), b"{}", &[]).error(415, "unsupported_media_type");
    post_raw(&s, "/v1/attack", None, b"{}", &[]).error(415, "unsupported_media_type");
    post_raw(&s, "/v1/divergence", Some("application/x-www-form-urlencoded"), b"a=1", &[]).error(415, "unsupported_media_type");
    // Parameters on the content type are fine.
    assert_eq!(
        post_raw(
            &s,
            "/v1/act",
            Some("application/json; charset=utf-8"),
            json!({"policy": "small", "observations": ok_obs}).to_string().as_bytes(),
            &[]
        )
        .status,
        200
    );

    // 422: rules.
    let e = attack(json!({"attack": "dapgdd"})).error(422, "unknown_name");
    assert_eq!(e["field"], "attack");
    assert!(e["error"].as_str().unwrap().contains("fgsm, pgd"), "lists the valid names");
    let e = attack(json!({"alpha": 0.0})).error(422, "invalid_input");
    assert_eq!(e["field"], "alpha");
    let e = attack(json!({"epsilon": -0.1})).error(422, "invalid_input");
    assert_eq!(e["field"], "epsilon");
    let e = attack(json!({"epsilon": [0.1, 0.1]})).error(422, "invalid_input");
    assert_eq!(e["field"], "epsilon");
    let e = attack(json!({"epsilon": [0.1, 0.1, 0.1, -1.0, 0.1, 0.1, 0.1]})).error(422, "invalid_input");
    assert_eq!(e["field"], "epsilon[3]");
    let e = attack(json!({"norm": "l3"})).error(422, "unknown_name");
    assert_eq!(e["field"], "norm");
    let e = attack(json!({"divergence": "hellinger"})).error(422, "unknown_name");
    assert!(e["error"].as_str().unwrap().contains("bhattacharyya"));
    let e = attack(json!({"observations": [vec![0.0; 7], vec![0.0; 6]]})).error(422, "invalid_input");
    assert_eq!(e["field"], "observations[1]");
    let e = attack(json!({"observations": []})).error(422, "invalid_input");
    assert_eq!(e["field"], "observations");
    let e = attack(json!({"iterations": 0})).error(422, "invalid_input");
    assert_eq!(e["field"], "iterations");
    let e = attack(json!({"attack": "fgsm", "iterations": 5})).error(422, "invalid_input");
    assert_eq!(e["field"], "iterations");
    let e = attack(json!({"policy": "../small"})).error(422, "invalid_input");
    assert_eq!(e["field"], "policy");
    let e = post_json(&s, "/v1/act", &json!({"policy": "small", "observations": ok_obs, "mode": "greedy"})).error(422, "unknown_name");
    assert_eq!(e["field"], "mode");
    let e = post_json(&s, "/v1/act", &json!({"policy": "small", "observations": ok_obs, "seed": 1})).error(422, "invalid_input");
    assert_eq!(e["field"], "seed");
    let e = post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": ok_obs, "q_observations": rows(1, 7, 2)}))
        .error(422, "invalid_input");
    assert_eq!(e["field"], "q_observations");
    let e = post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": ok_obs, "q_observations": [vec![0.0; 7], vec![0.0; 8]]}))
        .error(422, "invalid_input");
    assert_eq!(e["field"], "q_observations[1]");
    let e = post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": ok_obs, "q_observations": ok_obs, "js_samples": 1_000_000}))
        .error(422, "invalid_input");
    assert_eq!(e["field"], "js_samples");
    get(&s, "/v1/policies/bad%20id").error(422, "invalid_input");

    // 413: body bytes, rows, iterations, work.
    let big = json!({"policy": "paper", "observations": rows(8, 60, 1), "attack": "fgsm"});
    let e = post_json(&s, "/v1/attack", &big).error(413, "body_too_large");
    assert_eq!(e["field"], "body");
    let e = attack(json!({"observations": rows(9, 7, 1)})).error(413, "limit_exceeded");
    assert_eq!(e["field"], "observations");
    let e = post_json(&s, "/v1/act", &json!({"policy": "small", "observations": rows(9, 7, 1)})).error(413, "limit_exceeded");
    assert_eq!(e["field"], "observations");
    let e = attack(json!({"iterations": 501})).error(413, "limit_exceeded");
    assert_eq!(e["field"], "iterations");
    let e = attack(json!({"observations": rows(5, 7, 1), "iterations": 401})).error(413, "limit_exceeded");
    assert!(e["error"].as_str().unwrap().contains("2000"), "{e}");
    let e = attack(json!({"js_samples": 1001})).error(413, "limit_exceeded");
    assert_eq!(e["field"], "js_samples");
    assert_eq!(attack(json!({"observations": rows(5, 7, 1), "js_samples": 0})).status, 200, "js_samples 0 costs nothing");
    let e = post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": ok_obs, "q_observations": ok_obs, "js_samples": 1001}))
        .error(413, "limit_exceeded");
    assert_eq!(e["field"], "js_samples");

    // 404 and 405.
    get(&s, "/v2/attack").error(404, "not_found");
    get(&s, "/v1/policies/nope").error(404, "policy_not_found");
    delete(&s, "/v1/policies/nope", &[]).error(404, "policy_not_found");
    get(&s, "/v1/attack").error(405, "method_not_allowed");
    post_json(&s, "/health", &json!({})).error(405, "method_not_allowed");

    // The service is fine after all that.
    assert_eq!(attack(json!({})).status, 200);
}

/// Every status documented in the OpenAPI spec for every operation is really produced.
#[test]
fn every_documented_status_is_produced() {
    let spec: Value = serde_json::from_str(&rlattack::http::openapi_json()).unwrap();
    let mut documented = BTreeSet::new();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            for status in op["responses"].as_object().unwrap().keys() {
                documented.insert((method.to_uppercase(), path.clone(), status.parse::<u16>().unwrap()));
            }
        }
    }
    let mut seen = BTreeSet::new();
    let mut saw = |method: &str, template: &str, a: &Answer| {
        seen.insert((method.to_string(), template.to_string(), a.status));
    };

    let small = small_policy(1);
    let paper = common::paper_policy();
    // One worker, one admission slot, no small-request lane: a heavy attack in flight makes every
    // other engine call 429.
    let s = TestServer::start(
        &[("small", &small), ("paper", &paper)],
        &[
            "--workers",
            "1",
            "--max-concurrent",
            "1",
            "--small-lane-workers",
            "0",
            "--max-body-bytes",
            "20000000",
            "--max-upload-bytes",
            "4096",
            "--max-rows",
            "1024",
        ],
    );
    let ok = rows(2, 7, 1);
    let att = |body: Value| post_json(&s, "/v1/attack", &body);
    for (m, p, a) in [
        ("POST", "/v1/attack", att(json!({"policy": "small", "observations": ok, "attack": "pgd"}))),
        ("POST", "/v1/attack", post_raw(&s, "/v1/attack", Some("application/json"), b"{", &[])),
        ("POST", "/v1/attack", att(json!({"policy": "small", "observations": rows(1025, 7, 1), "attack": "fgsm"}))),
        ("POST", "/v1/attack", post_raw(&s, "/v1/attack", Some("text/plain"), b"{}", &[])),
        ("POST", "/v1/attack", att(json!({"policy": "small", "observations": ok, "attack": "nope"}))),
        ("POST", "/v1/act", post_json(&s, "/v1/act", &json!({"policy": "small", "observations": ok}))),
        ("POST", "/v1/act", post_raw(&s, "/v1/act", Some("application/json"), b"[", &[])),
        ("POST", "/v1/act", post_json(&s, "/v1/act", &json!({"policy": "small", "observations": rows(1025, 7, 1)}))),
        ("POST", "/v1/act", post_raw(&s, "/v1/act", Some("text/csv"), b"1,2", &[])),
        ("POST", "/v1/act", post_json(&s, "/v1/act", &json!({"policy": "small", "observations": [[1.0]]}))),
        ("POST", "/v1/divergence", post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": ok, "q_observations": ok}))),
        ("POST", "/v1/divergence", post_raw(&s, "/v1/divergence", Some("application/json"), b"{\"p_observations\": 3}", &[])),
        (
            "POST",
            "/v1/divergence",
            post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": rows(1025, 7, 1), "q_observations": ok})),
        ),
        ("POST", "/v1/divergence", post_raw(&s, "/v1/divergence", None, b"{}", &[])),
        (
            "POST",
            "/v1/divergence",
            post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": ok, "q_observations": [vec![0.0; 7]]})),
        ),
        ("GET", "/v1/attacks", get(&s, "/v1/attacks")),
        ("GET", "/v1/policies", get(&s, "/v1/policies")),
        ("GET", "/v1/policies/{id}", get(&s, "/v1/policies/small")),
        ("GET", "/v1/policies/{id}", get(&s, "/v1/policies/nope")),
        ("GET", "/v1/policies/{id}", get(&s, "/v1/policies/.x")),
        ("PUT", "/v1/policies/{id}", put(&s, "/v1/policies/new", &policy_bytes(&small), &[])),
        ("PUT", "/v1/policies/{id}", put(&s, "/v1/policies/new", &policy_bytes(&small), &[])),
        ("PUT", "/v1/policies/{id}", put(&s, "/v1/policies/new", &vec![0u8; 5000], &[])),
        ("PUT", "/v1/policies/{id}", put(&s, "/v1/policies/new", b"not a policy", &[])),
        ("PUT", "/v1/policies/{id}/normalizer", put(&s, "/v1/policies/nope/normalizer", b"x", &[])),
        ("PUT", "/v1/policies/{id}/normalizer", put(&s, "/v1/policies/new/normalizer", &vec![0u8; 5000], &[])),
        ("PUT", "/v1/policies/{id}/normalizer", put(&s, "/v1/policies/new/normalizer", b"not a pickle", &[])),
        ("DELETE", "/v1/policies/{id}", delete(&s, "/v1/policies/new", &[])),
        ("DELETE", "/v1/policies/{id}", delete(&s, "/v1/policies/new", &[])),
        ("DELETE", "/v1/policies/{id}", delete(&s, "/v1/policies/.x", &[])),
        ("PUT", "/v1/adversaries/{id}", put(&s, "/v1/adversaries/adv", &adversary_bytes(), &[])),
        ("PUT", "/v1/adversaries/{id}", put(&s, "/v1/adversaries/adv", &adversary_bytes(), &[])),
        ("PUT", "/v1/adversaries/{id}", put(&s, "/v1/adversaries/adv", &vec![0u8; 5000], &[])),
        ("PUT", "/v1/adversaries/{id}", put(&s, "/v1/adversaries/adv", &policy_bytes(&small), &[])),
        ("GET", "/v1/adversaries", get(&s, "/v1/adversaries")),
        ("GET", "/v1/adversaries/{id}", get(&s, "/v1/adversaries/adv")),
        ("GET", "/v1/adversaries/{id}", get(&s, "/v1/adversaries/nope")),
        ("GET", "/v1/adversaries/{id}", get(&s, "/v1/adversaries/.x")),
        ("DELETE", "/v1/adversaries/{id}", delete(&s, "/v1/adversaries/adv", &[])),
        ("DELETE", "/v1/adversaries/{id}", delete(&s, "/v1/adversaries/adv", &[])),
        ("DELETE", "/v1/adversaries/{id}", delete(&s, "/v1/adversaries/.x", &[])),
        ("GET", "/health", get(&s, "/health")),
        ("GET", "/ready", get(&s, "/ready")),
        ("GET", "/info", get(&s, "/info")),
        ("GET", "/metrics", get(&s, "/metrics")),
        ("GET", "/openapi.json", get(&s, "/openapi.json")),
    ] {
        saw(m, p, &a);
    }

    // 429 for every engine operation while the one slot is taken.
    let heavy = send_raw(s.addr, "POST", "/v1/attack", &heavy_attack("paper").to_string());
    wait_until("the heavy attack to run", Duration::from_secs(20), || metric(&s, "rlattack_in_flight") == Some(1.0));
    for (m, p, a) in [
        ("POST", "/v1/attack", att(json!({"policy": "small", "observations": ok, "attack": "fgsm"}))),
        ("POST", "/v1/act", post_json(&s, "/v1/act", &json!({"policy": "small", "observations": ok}))),
        ("POST", "/v1/divergence", post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": ok, "q_observations": ok}))),
        ("PUT", "/v1/policies/{id}", put(&s, "/v1/policies/other", &policy_bytes(&small), &[])),
        ("PUT", "/v1/policies/{id}/normalizer", put(&s, "/v1/policies/small/normalizer", b"x", &[])),
        ("PUT", "/v1/adversaries/{id}", put(&s, "/v1/adversaries/busy", &adversary_bytes(), &[])),
    ] {
        assert_eq!(a.status, 429, "{p}: {}", a.text);
        assert_eq!(a.headers.get("retry-after").map(String::as_str), Some("1"));
        saw(m, p, &a);
    }
    // Its client goes away with a reset (a clean close would leave the job to its deadline).
    socket2::SockRef::from(&heavy).set_linger(Some(Duration::ZERO)).unwrap();
    drop(heavy);
    wait_until("the abandoned attack to stop", Duration::from_secs(10), || metric(&s, "rlattack_in_flight") == Some(0.0));
    drop(s);

    // 503 deadline; 401 with a key; 503 not ready with no policy.
    let s = TestServer::start(&[("paper", &paper)], &["--request-timeout", "0.3", "--api-key", "k3y", "--max-rows", "1024"]);
    let a = post_json(&s, "/v1/attack", &heavy_attack("paper"));
    a.error(503, "deadline_exceeded");
    saw("POST", "/v1/attack", &a);
    let a = put(&s, "/v1/policies/x", &policy_bytes(&small), &[]);
    a.error(401, "unauthorized");
    saw("PUT", "/v1/policies/{id}", &a);
    let a = delete(&s, "/v1/policies/paper", &[("authorization", "Bearer wrong")]);
    a.error(401, "unauthorized");
    saw("DELETE", "/v1/policies/{id}", &a);
    let a = put(&s, "/v1/policies/paper/normalizer", b"x", &[]);
    a.error(401, "unauthorized");
    saw("PUT", "/v1/policies/{id}/normalizer", &a);
    let a = put(&s, "/v1/adversaries/x", &adversary_bytes(), &[]);
    a.error(401, "unauthorized");
    saw("PUT", "/v1/adversaries/{id}", &a);
    let a = delete(&s, "/v1/adversaries/x", &[]);
    a.error(401, "unauthorized");
    saw("DELETE", "/v1/adversaries/{id}", &a);
    // 200: VecNormalize statistics of the right dimension (the SB3 fixture's, on its policy).
    let sb3 = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sb3");
    let auth = [("authorization", "Bearer k3y")];
    assert_eq!(put(&s, "/v1/policies/ppo", &std::fs::read(sb3.join("ppo_tanh.zip")).unwrap(), &auth).status, 201);
    let a = put(&s, "/v1/policies/ppo/normalizer", &std::fs::read(sb3.join("vecnormalize.pkl")).unwrap(), &auth);
    assert_eq!(a.status, 200, "{}", a.text);
    saw("PUT", "/v1/policies/{id}/normalizer", &a);
    drop(s);
    let s = TestServer::start(&[], &[]);
    let a = get(&s, "/ready");
    a.error(503, "not_ready");
    saw("GET", "/ready", &a);
    // Bodies that never finish: 408.
    let s = TestServer::start(&[("small", &small)], &["--body-read-timeout", "0.3"]);
    for (method, path, template, ct) in
        [("POST", "/v1/attack", "/v1/attack", "application/json"), ("PUT", "/v1/policies/slow", "/v1/policies/{id}", "application/octet-stream")]
    {
        let mut sock = TcpStream::connect(s.addr).unwrap();
        write!(sock, "{method} {path} HTTP/1.1\r\nHost: x\r\nContent-Type: {ct}\r\nContent-Length: 100\r\n\r\n{{").unwrap();
        let mut text = String::new();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let _ = sock.read_to_string(&mut text);
        let status: u16 = text.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
        assert_eq!(status, 408, "{text}");
        assert!(text.contains("\"error_type\":\"body_timeout\""), "{text}");
        seen.insert((method.to_string(), template.to_string(), status));
    }

    // The 500 of an engine call needs a panic inside the engine; its fault injection exists only
    // in the library's unit tests (`routes::tests`), so it is produced there.
    seen.insert(("POST".into(), "/v1/attack".into(), 500));
    let missing: Vec<_> = documented.difference(&seen).collect();
    assert!(missing.is_empty(), "documented but never produced: {missing:?}");
    let undocumented: Vec<_> = seen.difference(&documented).collect();
    assert!(undocumented.is_empty(), "produced but not documented: {undocumented:?}");
}

// ---------------------------------------------------------------------------------------------
// Policies

/// Upload, replace, delete; a failed upload leaves the registry exactly as it was; the API key
/// guards the mutations (Bearer or X-API-Key).
#[test]
fn upload_replace_delete_and_a_failed_upload_changes_nothing() {
    let small = small_policy(1);
    let s = TestServer::start(&[("base", &small)], &["--api-key", "s3cret"]);
    let auth = [("authorization", "Bearer s3cret")];
    let other = small_policy(9);
    let cat = categorical_policy();

    put(&s, "/v1/policies/up", &policy_bytes(&other), &[]).error(401, "unauthorized");
    put(&s, "/v1/policies/up", &policy_bytes(&other), &[("x-api-key", "nope")]).error(401, "unauthorized");
    assert_eq!(get(&s, "/v1/policies").json()["policies"].as_array().unwrap().len(), 1, "refused uploads add nothing");

    let created = put(&s, "/v1/policies/up", &policy_bytes(&other), &auth);
    assert_eq!(created.status, 201, "{}", created.text);
    let info = created.json();
    assert_eq!(info["id"], "up");
    assert_eq!(info["source"], "upload");
    let sha_before = info["sha256"].as_str().unwrap().to_string();
    let a = post_json(&s, "/v1/attack", &json!({"policy": "up", "observations": rows(2, 7, 1), "attack": "fgsm"}));
    assert_eq!(a.status, 200, "{}", a.text);
    let adv_before = a.json()["adversarial_observations"].clone();

    // Failed uploads: garbage, a truncated file, an empty body. Nothing changes.
    let good = policy_bytes(&cat);
    for bad in [b"garbage".to_vec(), good[..good.len() / 2].to_vec()] {
        let e = put(&s, "/v1/policies/up", &bad, &[("x-api-key", "s3cret")]).error(422, "policy_format");
        assert!(e["error"].as_str().unwrap().starts_with("policy file"), "{e}");
    }
    put(&s, "/v1/policies/up", b"", &auth).error(422, "policy_format");
    put(&s, "/v1/policies/..", &good, &auth);
    let e = put(&s, "/v1/policies/bad$id", &good, &auth).error(422, "invalid_input");
    assert_eq!(e["field"], "id");
    let list = get(&s, "/v1/policies").json();
    let ids: Vec<&str> = list["policies"].as_array().unwrap().iter().map(|p| p["id"].as_str().unwrap()).collect();
    assert_eq!(ids, vec!["base", "up"]);
    assert_eq!(get(&s, "/v1/policies/up").json()["sha256"], sha_before.as_str());
    let again = post_json(&s, "/v1/attack", &json!({"policy": "up", "observations": rows(2, 7, 1), "attack": "fgsm"})).json();
    assert_eq!(again["adversarial_observations"], adv_before, "the old version still serves");

    // Replace with a different policy: 200, new hash, new dims.
    let replaced = put(&s, "/v1/policies/up", &good, &auth);
    assert_eq!(replaced.status, 200, "{}", replaced.text);
    let r = replaced.json();
    assert_ne!(r["sha256"].as_str().unwrap(), sha_before);
    assert_eq!(r["distribution"], "categorical");
    assert_eq!(get(&s, "/v1/policies/up").json()["obs_dim"], 5);
    assert_eq!(post_json(&s, "/v1/act", &json!({"policy": "up", "observations": rows(1, 5, 1)})).status, 200);

    // Delete.
    delete(&s, "/v1/policies/up", &[]).error(401, "unauthorized");
    let d = delete(&s, "/v1/policies/up", &auth);
    assert_eq!(d.status, 204);
    get(&s, "/v1/policies/up").error(404, "policy_not_found");
    delete(&s, "/v1/policies/up", &auth).error(404, "policy_not_found");
    let e = post_json(&s, "/v1/attack", &json!({"policy": "up", "observations": rows(1, 5, 1), "attack": "fgsm"})).error(422, "unknown_name");
    assert!(e["error"].as_str().unwrap().contains("base"));
    assert_eq!(get(&s, "/info").json()["api_key_required"], true);
}

// ---------------------------------------------------------------------------------------------
// Load, cancellation, shutdown

/// Many concurrent heavy requests against 1 worker and 2 admission slots: some are refused with
/// 429 + Retry-After at once, the rest succeed, none gets any other status, and the service
/// answers normally afterwards.
#[test]
fn overload_sheds_with_429_and_the_service_recovers() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--workers", "1", "--max-concurrent", "2"]);
    let body = json!({"policy": "paper", "observations": rows(256, 60, 2), "attack": "dapgd", "iterations": 3000}).to_string();
    let url = s.url("/v1/attack");
    let results: Vec<(u16, Option<String>, Duration)> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..12)
            .map(|_| {
                let (url, body) = (url.clone(), body.clone());
                sc.spawn(move || {
                    let t = Instant::now();
                    let a = to_answer(agent().post(&url).header("content-type", "application/json").send(body.as_bytes()));
                    (a.status, a.headers.get("retry-after").cloned(), t.elapsed())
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
    let slowest_ok = results.iter().filter(|r| r.0 == 200).map(|r| r.2).max().unwrap();
    for r in &shed {
        assert_eq!(r.1.as_deref(), Some("1"), "Retry-After");
        assert!(r.2 < slowest_ok, "a refusal comes at once, not after queueing ({:?} vs {slowest_ok:?})", r.2);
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
    let body = json!({"policy": "paper", "observations": rows(512, 60, 3), "attack": "dapgd", "iterations": 2000}).to_string();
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
    let body = json!({"policy": "paper", "observations": rows(512, 60, 3), "attack": "dapgd", "iterations": 2000}).to_string();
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

// ---------------------------------------------------------------------------------------------
// OpenAPI

/// `openapi/openapi.json` is what `rlattack openapi` prints. Regenerate with
/// `UPDATE_OPENAPI=1 cargo test --release --test api http::openapi`.
#[test]
fn openapi_json_is_committed_and_current() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json");
    let generated = rlattack::http::openapi_json();
    if std::env::var_os("UPDATE_OPENAPI").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(committed == generated, "openapi/openapi.json is stale: run `UPDATE_OPENAPI=1 cargo test --release --test api http::openapi`");
    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack")).arg("openapi").output().unwrap();
    assert_eq!(String::from_utf8(cli.stdout).unwrap(), generated);
    let spec: Value = serde_json::from_str(&generated).unwrap();
    assert!(spec["openapi"].as_str().unwrap().starts_with("3.1"));
    for p in [
        "/v1/attack",
        "/v1/act",
        "/v1/divergence",
        "/v1/attacks",
        "/v1/policies",
        "/v1/policies/{id}",
        "/health",
        "/ready",
        "/info",
        "/metrics",
        "/openapi.json",
    ] {
        assert!(spec["paths"][p].is_object(), "{p} documented");
    }
}

/// The set of properties a schema in the spec declares, and which it requires.
fn schema_props(spec: &Value, name: &str) -> (BTreeSet<String>, BTreeSet<String>) {
    let s = &spec["components"]["schemas"][name];
    assert!(s.is_object(), "schema {name} exists");
    let props = s["properties"].as_object().unwrap().keys().cloned().collect();
    let required = s["required"].as_array().map(|r| r.iter().map(|v| v.as_str().unwrap().to_string()).collect()).unwrap_or_default();
    (props, required)
}

fn check_against(spec: &Value, name: &str, value: &Value, all_optional_present: bool) {
    let (props, required) = schema_props(spec, name);
    let keys: BTreeSet<String> = value.as_object().unwrap_or_else(|| panic!("{name}: {value}")).keys().cloned().collect();
    let extra: Vec<_> = keys.difference(&props).collect();
    assert!(extra.is_empty(), "{name}: keys not in the schema: {extra:?}");
    let missing: Vec<_> = required.difference(&keys).collect();
    assert!(missing.is_empty(), "{name}: required keys absent: {missing:?}");
    if all_optional_present {
        let absent: Vec<_> = props.difference(&keys).collect();
        assert!(absent.is_empty(), "{name}: schema properties the type does not have: {absent:?}");
    }
}

/// The OpenAPI descriptions match what the service really sends and takes.
#[test]
fn schemas_match_real_requests_and_answers() {
    let spec: Value = serde_json::from_str(&rlattack::http::openapi_json()).unwrap();
    // A request with every field set, serialized by the engine's own type.
    let full = rlattack::api::request::AttackRequest {
        policy: Some("p".into()),
        observations: vec![vec![0.0]],
        attack: "dapgd".into(),
        adversary: Some("a".into()),
        adversary_output: Some(vec![vec![0.0]]),
        epsilon: Some(rlattack::api::request::NumberOrVec::Scalar(0.1)),
        alpha: Some(0.1),
        iterations: Some(1),
        norm: Some("linf".into()),
        init_scale: Some(0.0),
        decay: Some(0.0),
        eot_samples: Some(1),
        diversity_prob: Some(0.0),
        resize_rate: Some(1.0),
        divergence: Some("kl".into()),
        budget_space: Some("raw".into()),
        obs_low: Some(rlattack::api::request::Bound::Scalar(-1.0)),
        obs_high: Some(rlattack::api::request::Bound::Scalar(1.0)),
        seed: Some(0),
        js_samples: Some(0),
        backend: Some("fused".into()),
        include_actions: Some(true),
    };
    check_against(&spec, "AttackRequest", &serde_json::to_value(&full).unwrap(), true);
    // The documented examples are accepted by the engine's parser.
    for (path, ty) in [("/v1/attack", "attack"), ("/v1/act", "act"), ("/v1/divergence", "divergence")] {
        let ex = &spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]["example"];
        let bytes = ex.to_string();
        match ty {
            "attack" => drop(rlattack::api::request::parse_json::<rlattack::api::request::AttackRequest>(bytes.as_bytes()).unwrap()),
            "act" => drop(rlattack::api::request::parse_json::<rlattack::api::ops::ActRequest>(bytes.as_bytes()).unwrap()),
            _ => drop(rlattack::api::request::parse_json::<rlattack::api::ops::DivergenceRequest>(bytes.as_bytes()).unwrap()),
        }
    }

    let paper = common::paper_policy();
    let bundled = std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/paper-shape-untrained.safetensors")).unwrap();
    let s = TestServer::start(&[("paper", &paper)], &[]);
    assert_eq!(put(&s, "/v1/policies/paper-shape-untrained", &bundled, &[]).status, 201);
    // The documented examples run against the bundled policy.
    for path in ["/v1/attack", "/v1/act", "/v1/divergence"] {
        let ex = spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]["example"].clone();
        let a = post_json(&s, path, &ex);
        assert_eq!(a.status, 200, "{path} example: {}", a.text);
    }
    let a = post_json(
        &s,
        "/v1/attack",
        &json!({"policy": "paper", "observations": rows(2, 60, 1), "attack": "difgsm",
        "iterations": 3, "include_actions": true, "obs_low": -5.0, "obs_high": 5.0}),
    )
    .json();
    check_against(&spec, "AttackResponse", &a, true);
    check_against(&spec, "Diagnostics", &a["diagnostics"], true);
    check_against(&spec, "ObservationDiagnostics", &a["diagnostics"]["per_observation"][0], true);
    check_against(&spec, "Divergences", &a["diagnostics"]["mean"], true);
    check_against(&spec, "ResolvedParameters", &a["parameters"], false);
    check_against(&spec, "Timings", &a["timings"], true);
    check_against(&spec, "ActionsPair", &a["actions"], true);
    check_against(&spec, "ActionInfo", &a["actions"]["clean"][0], false);
    let act = post_json(&s, "/v1/act", &json!({"policy": "paper", "observations": rows(1, 60, 1), "mode": "sample"})).json();
    check_against(&spec, "ActResponse", &act, true);
    check_against(&spec, "ActionInfo", &act["distributions"][0], false);
    let d = post_json(&s, "/v1/divergence", &json!({"policy": "paper", "p_observations": rows(1, 60, 1), "q_observations": rows(1, 60, 2)})).json();
    check_against(&spec, "DivergenceResponse", &d, true);
    check_against(&spec, "Divergences", &d["per_observation"][0], true);
    check_against(&spec, "Divergences", &d["mean"], true);
    check_against(&spec, "Info", &get(&s, "/info").json(), true);
    check_against(&spec, "LimitsInfo", &get(&s, "/info").json()["limits"], true);
    check_against(&spec, "PolicyInfo", &get(&s, "/v1/policies/paper").json(), false);
    // An adversary's info has every property (its `adversary` spec too).
    let up = put(&s, "/v1/adversaries/adv", &adversary_bytes(), &[]);
    assert_eq!(up.status, 201, "{}", up.text);
    check_against(&spec, "PolicyInfo", &up.json(), true);
    check_against(&spec, "AdversaryInfo", &up.json()["adversary"], true);
    check_against(&spec, "PolicySummary", &get(&s, "/v1/adversaries").json()["policies"][0], true);
    let cat = get(&s, "/v1/attacks").json();
    check_against(&spec, "Catalogue", &cat, true);
    check_against(&spec, "AttackSpec", &cat["attacks"][9], true);
    check_against(&spec, "ParamSpec", &cat["attacks"][9]["parameters"][0], false);
    check_against(&spec, "ErrorBody", &get(&s, "/v1/policies/zz").json(), true);
}

/// The spec publishes the engine's own types under their own names, and refers to them wherever
/// an answer carries one (issue #10: the mirrors it was written from had drifted).
#[test]
fn schemas_are_the_engine_types() {
    let spec: Value = serde_json::from_str(&rlattack::http::openapi_json()).unwrap();
    let schemas = spec["components"]["schemas"].as_object().unwrap();
    for name in ["NumberOrVec", "Bound", "Divergences", "ObservationDiagnostics"] {
        assert!(schemas.contains_key(name), "schema {name}");
    }
    for gone in ["NumberOrArray", "BoundSchema", "MeanDiagnostics", "DivergenceRow"] {
        assert!(!schemas.contains_key(gone), "schema {gone} is still published");
    }
    let reference = |schema: &str, property: &str| schemas[schema]["properties"][property].clone();
    assert_eq!(reference("ActResponse", "distributions")["items"]["$ref"], "#/components/schemas/ActionInfo");
    assert_eq!(reference("Diagnostics", "mean")["$ref"], "#/components/schemas/Divergences");
    assert_eq!(reference("DivergenceResponse", "per_observation")["items"]["$ref"], "#/components/schemas/Divergences");
    assert_eq!(reference("ResolvedParameters", "epsilon")["$ref"], "#/components/schemas/NumberOrVec");
}

/// The keys of the first divergence object after `from` in an answer's text, in their order.
fn divergence_keys<'a>(text: &'a str, from: &str) -> Vec<&'a str> {
    let start = text.find(from).unwrap_or_else(|| panic!("{from} in {text}")) + from.len();
    let start = start + text[start..].find("{\"bhattacharyya\"").unwrap() + 1;
    let end = start + text[start..].find('}').unwrap();
    text[start..end].split(',').map(|kv| kv.split(':').next().unwrap().trim_matches('"')).collect()
}

/// The answers keep their bytes, key order included: `/v1/divergence` sends `action_shift` before
/// `linf` and `l2`, an attack's diagnostics after them (one type serves both).
#[test]
fn divergence_answers_keep_their_key_order() {
    let small = small_policy(3);
    let s = TestServer::start(&[("small", &small)], &[]);
    let head = ["bhattacharyya", "kl", "js", "js_lower", "js_upper", "wasserstein"];
    let attack = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": rows(2, 7, 1), "attack": "pgd", "iterations": 2}));
    assert_eq!(attack.status, 200, "{}", attack.text);
    let with = |tail: &[&'static str]| head.iter().copied().chain(tail.iter().copied()).collect::<Vec<_>>();
    assert_eq!(divergence_keys(&attack.text, "\"per_observation\":"), with(&["linf", "l2", "action_shift", "nan_gradients"]));
    assert_eq!(divergence_keys(&attack.text, "\"mean\":"), with(&["linf", "l2", "action_shift"]));
    let d = post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": rows(2, 7, 1), "q_observations": rows(2, 7, 2)}));
    assert_eq!(d.status, 200, "{}", d.text);
    assert_eq!(divergence_keys(&d.text, "\"per_observation\":"), with(&["action_shift", "linf", "l2"]));
    assert_eq!(divergence_keys(&d.text, "\"mean\":"), with(&["action_shift", "linf", "l2"]));
}

/// The Kubernetes Deployment's flags are flags the server takes, with values it accepts, and
/// the pod's grace period outlasts the server's bounded drain plus the preStop pause.
#[test]
fn the_kubernetes_deployment_runs_flags_the_server_accepts() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("deploy/k8s/deployment.yaml")).unwrap();
    let flags: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter_map(|l| l.strip_prefix("- --"))
        .map(|f| format!("--{f}"))
        .filter(|f| !f.starts_with("--api-key-file"))
        .collect();
    assert!(flags.len() >= 8, "{flags:?}");
    let config = ServeConfig::from_args(flags.clone()).unwrap_or_else(|e| panic!("{flags:?}: {e}"));
    config.validate().expect("the deployment's flag values are valid");
    let grace: f64 = text.lines().find_map(|l| l.trim().strip_prefix("terminationGracePeriodSeconds:")).unwrap().trim().parse().unwrap();
    let pre_stop: f64 =
        text.lines().skip_while(|l| !l.contains("preStop:")).find_map(|l| l.trim().strip_prefix("seconds:")).unwrap().trim().parse().unwrap();
    assert!(grace > config.shutdown_grace + pre_stop, "grace {grace} s ≤ drain {} s + preStop {pre_stop} s", config.shutdown_grace);
    // The eval Job's shards and completions agree.
    let job = std::fs::read_to_string(root.join("deploy/k8s/eval/eval-job.yaml")).unwrap();
    let n: usize = job.lines().find_map(|l| l.trim().strip_prefix("completions:")).unwrap().trim().parse().unwrap();
    assert!(job.contains(&format!("--shard \"$SHARD/{n}\"")), "the command's N must equal completions ({n})");
}
