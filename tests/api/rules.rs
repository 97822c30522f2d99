//! The second hardening round, one rule at a time, against a real server: answers nobody reads
//! are bounded and dropped, protocol edges (`Expect: 100-continue`, a long over-limit body, a
//! half-close), one reading of every input (metadata caps, repeated query parameters, duplicate
//! archive members, one JSON error body before the handlers too), what a served policy computes
//! (log-std clamps as the file's library applies them), VecNormalize files found or reported,
//! and a small-request lane that long attacks cannot shut out.

use crate::http::{get, metric, policy_bytes, policy_dir, post_json, put, rows, small_policy, wait_until, TestServer};
use crate::loaders::zip_stored;
use rlattack::engine::init::{init_policy, InitSpec};
use rlattack::engine::loader::to_safetensors;
use rlattack::engine::model::{Head, LogStd};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// Sends `head` (and `body`) raw and reads what comes back within `wait`.
fn exchange(addr: std::net::SocketAddr, head: &str, body: &[u8], wait: Duration) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(wait)).unwrap();
    s.write_all(head.as_bytes()).unwrap();
    let _ = s.write_all(body);
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    String::from_utf8_lossy(&buf).into_owned()
}

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sb3/").to_string() + name).unwrap()
}

// ---------------------------------------------------------------------------------------------
// Protocol edges

/// `Expect: 100-continue` with a declared length over the limit, a wrong API key, or an unknown
/// route is answered at once, without `100 Continue` (the client never sends the body).
#[test]
fn expect_100_continue_is_answered_before_the_body_when_it_would_be_refused() {
    let s = TestServer::start(&[("small", &small_policy(1))], &["--api-key", "k", "--body-read-timeout", "600"]);
    for (head, status) in [
        (
            "POST /v1/attack HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nContent-Length: 100000000000\r\nExpect: 100-continue\r\n\r\n",
            "413",
        ),
        ("PUT /v1/policies/x HTTP/1.1\r\nHost: t\r\nContent-Length: 1000\r\nExpect: 100-continue\r\n\r\n", "401"),
        ("POST /v1/nothing-here HTTP/1.1\r\nHost: t\r\nContent-Length: 1000\r\nExpect: 100-continue\r\n\r\n", "404"),
    ] {
        // The exchange waits up to 60 s, the server's body timeout is 600 s: an answer at all
        // means it did not wait for the body.
        let answer = exchange(s.addr, head, b"", Duration::from_secs(60));
        assert!(answer.starts_with(&format!("HTTP/1.1 {status}")), "{head:?} → {answer:?}");
        assert!(!answer.contains("100 Continue"), "no go-ahead for a refused body: {answer:?}");
        assert!(answer.contains("\"error_type\""), "the JSON error body: {answer:?}");
    }
    // A body within the limits gets its 100 Continue and its answer.
    let body = json!({"policy": "small", "observations": rows(1, 7, 1), "attack": "fgsm"}).to_string();
    let mut sock = TcpStream::connect(s.addr).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(sock, "POST /v1/attack HTTP/1.1\r\nHost: t\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\nExpect: 100-continue\r\n\r\n", body.len()).unwrap();
    let mut first = [0u8; 25];
    sock.read_exact(&mut first).unwrap();
    assert!(String::from_utf8_lossy(&first).starts_with("HTTP/1.1 100 Continue"), "{:?}", String::from_utf8_lossy(&first));
    sock.write_all(body.as_bytes()).unwrap();
    let mut rest = String::new();
    let _ = sock.read_to_string(&mut rest);
    assert!(rest.contains("HTTP/1.1 200"), "{rest:?}");
}

/// A 120 MB JSON body over loopback, written whole before the client reads (as urllib does), gets
/// the 413 JSON answer: the drain is bounded by time, not by bytes.
#[test]
fn a_long_over_limit_body_is_drained_and_gets_its_413() {
    let s = TestServer::start(&[("small", &small_policy(1))], &[]);
    let body = vec![b' '; 120 << 20];
    let head = "POST /v1/attack HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n";
    let mut sock = TcpStream::connect(s.addr).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    sock.write_all(head.as_bytes()).unwrap();
    // Chunked, so that the length is not declared: the limit is found while reading.
    for chunk in body.chunks(1 << 20) {
        write!(sock, "{:x}\r\n", chunk.len()).unwrap();
        sock.write_all(chunk).expect("the server reads the whole body before it answers");
        sock.write_all(b"\r\n").unwrap();
    }
    sock.write_all(b"0\r\n\r\n").unwrap();
    let mut answer = String::new();
    let _ = sock.read_to_string(&mut answer);
    assert!(answer.starts_with("HTTP/1.1 413"), "{:?}", &answer[..answer.len().min(300)]);
    assert!(answer.contains("body_too_large"), "{answer:?}");
}

// ---------------------------------------------------------------------------------------------
// Answers nobody reads

/// An answer the client does not read is dropped with its connection after `--write-timeout`,
/// and what it held of `--max-response-memory` comes back; the service answers meanwhile.
#[test]
fn an_unread_answer_is_dropped_after_the_write_timeout() {
    let paper = crate::common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--write-timeout", "1", "--send-buffer-bytes", "4096"]);
    let body = json!({"policy": "paper", "observations": rows(2048, 60, 3), "attack": "fgsm", "include_actions": true}).to_string();
    let sock = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    sock.connect(&s.addr.into()).unwrap();
    let mut sock: TcpStream = sock.into();
    write!(sock, "POST /v1/attack HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}", body.len()).unwrap();
    // The answer (megabytes) is built, partly sent, and waits on the unread socket.
    wait_until("the answer to be held", Duration::from_secs(20), || metric(&s, "rlattack_response_memory_bytes").unwrap_or(0.0) > 1e6);
    assert_eq!(get(&s, "/health").status, 200, "the service answers beside it");
    wait_until("the write timeout to drop it", Duration::from_secs(10), || metric(&s, "rlattack_response_memory_bytes") == Some(0.0));
    assert!(metric(&s, "rlattack_write_timeouts_total").unwrap_or(0.0) >= 1.0);
    // The client, reading now, gets the start of the answer and then the end of the connection.
    sock.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut got = Vec::new();
    let _ = sock.read_to_end(&mut got);
    assert!(got.len() < body.len(), "the answer was cut ({} bytes read)", got.len());
}

/// Past `--max-response-memory`, a built answer is dropped and the request answered 429 while
/// unsent answers hold the budget, 413 when it is larger than the whole budget; small answers
/// and the answers of uploads are never refused.
#[test]
fn answers_past_the_response_budget_are_refused() {
    let s = TestServer::start(
        &[("small", &small_policy(1))],
        &["--max-response-memory", "1000000", "--write-timeout", "5", "--send-buffer-bytes", "4096"],
    );
    let attack = |n: usize| json!({"policy": "small", "observations": rows(n, 7, 1), "attack": "fgsm"});
    // ~660 KB held by a client that does not read (more than hyper's queue of 16 chunks takes).
    let body = attack(1500).to_string();
    let sock = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    sock.connect(&s.addr.into()).unwrap();
    let mut sock: TcpStream = sock.into();
    write!(sock, "POST /v1/attack HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}", body.len()).unwrap();
    wait_until("the answer to be held", Duration::from_secs(20), || metric(&s, "rlattack_response_memory_bytes").unwrap_or(0.0) > 1e5);
    let busy = post_json(&s, "/v1/attack", &attack(1500));
    let e = busy.error(429, "overloaded");
    assert!(e["error"].as_str().unwrap().contains("--max-response-memory"), "{e}");
    assert_eq!(busy.headers.get("retry-after").map(String::as_str), Some("1"));
    assert_eq!(post_json(&s, "/v1/attack", &attack(1)).status, 200, "a small answer fits");
    assert_eq!(put(&s, "/v1/policies/up", &policy_bytes(&small_policy(4)), &[]).status, 201, "an upload's answer is never refused");
    let e = post_json(&s, "/v1/attack", &attack(3000)).error(413, "limit_exceeded");
    assert!(e["error"].as_str().unwrap().contains("more than the service holds"), "{e}");
    drop(sock);
}

// ---------------------------------------------------------------------------------------------
// Bounded metadata and listings

/// A file's free-form metadata is bounded (keys, key and value length, total; the header before
/// it is parsed), and `GET /v1/policies` lists short summaries whatever the files held.
#[test]
fn metadata_is_capped_and_the_listing_is_small() {
    let s = TestServer::start(&[("small", &small_policy(1))], &[]);
    let m = small_policy(2);
    let with = |meta: BTreeMap<String, String>| to_safetensors(&m, &meta).unwrap();
    let many: BTreeMap<String, String> = (0..100).map(|i| (format!("k{i}"), "v".to_string())).collect();
    let long_value: BTreeMap<String, String> = [("notes".to_string(), "x".repeat(10_000))].into();
    let huge: BTreeMap<String, String> = [("notes".to_string(), "x".repeat(6 << 20))].into();
    for (what, meta) in [("keys", many), ("a value", long_value), ("the header", huge)] {
        let e = put(&s, "/v1/policies/meta", &with(meta), &[]).error(413, "limit_exceeded");
        assert_eq!(e["field"], "metadata", "{what}: {e}");
    }
    let fine: BTreeMap<String, String> = (0..20).map(|i| (format!("k{i}"), "v".repeat(500))).collect();
    for i in 0..20 {
        assert_eq!(put(&s, &format!("/v1/policies/p{i}"), &with(fine.clone()), &[]).status, 201);
    }
    let list = get(&s, "/v1/policies");
    let v = list.json();
    let entries = v["policies"].as_array().unwrap();
    assert_eq!(entries.len(), 21);
    assert!(entries.iter().all(|e| e.get("metadata").is_none() && e["obs_dim"] == 7), "{}", list.text);
    assert!(list.text.len() < 21 * 400, "the listing is {} bytes", list.text.len());
    assert_eq!(get(&s, "/v1/policies/p3").json()["metadata"]["k7"], "v".repeat(500), "the detail per id keeps it");
}

// ---------------------------------------------------------------------------------------------
// One reading of every input

/// A repeated query parameter is refused (as a repeated JSON field is), a percent-encoded one is
/// decoded, and errors raised before a handler (path decoding, Swagger UI) are the JSON body.
#[test]
fn query_path_and_pre_handler_errors_are_the_one_body() {
    let s = TestServer::start(&[("small", &small_policy(1))], &[]);
    let bytes = policy_bytes(&small_policy(3));
    let e = put(&s, "/v1/policies/q?activation=relu&activation=tanh", &bytes, &[]).error(422, "invalid_input");
    assert_eq!(e["field"], "activation");
    let ok = put(&s, "/v1/policies/q?activation=%72elu", &bytes, &[]);
    assert_eq!(ok.status, 201, "{}", ok.text);
    assert_eq!(ok.json()["activation"], "relu");
    let e = put(&s, "/v1/policies/q?activation=%zz", &bytes, &[]).error(422, "invalid_input");
    assert_eq!(e["field"], "activation");
    // Invalid percent-encoding in a path segment: axum's rejection, as the JSON body.
    let answer = exchange(s.addr, "GET /v1/policies/%FF%FE HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n", b"", Duration::from_secs(5));
    assert!(answer.starts_with("HTTP/1.1 400"), "{answer:?}");
    assert!(answer.to_ascii_lowercase().contains("content-type: application/json"), "{answer:?}");
    let body: Value = serde_json::from_str(answer.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    assert_eq!(body["error_type"], "invalid_request", "{body}");
    get(&s, "/docs/no-such-file.js").error(404, "not_found");
}

/// An archive with two members of the same name has no one meaning: refused, in the SB3 zip and
/// in the PyTorch zip alike.
#[test]
fn archives_with_duplicate_members_are_refused() {
    let s = TestServer::start(&[("small", &small_policy(1))], &[]);
    let sb3 = zip_stored(&[("data", b"{}"), ("policy.pth", b"a"), ("policy.pth", b"b")]);
    let torch = zip_stored(&[("archive/data.pkl", b"\x80\x02}q\x00."), ("archive/data.pkl", b"\x80\x02}q\x00.")]);
    for (what, zip) in [("sb3", sb3), ("torch", torch)] {
        let e = put(&s, "/v1/policies/dup", &zip, &[]).error(422, "policy_format");
        assert!(e["error"].as_str().unwrap().contains("two members are named"), "{what}: {e}");
    }
}

/// One rule for a normalizer's clip whatever the format: +inf is no clip, 0 is refused, in the
/// native format as in SB3's VecNormalize.
#[test]
fn a_normalizer_clip_reads_by_one_rule_in_every_format() {
    use rlattack::engine::loader::load_policy_bytes;
    use rlattack::engine::model::{clip_from, Normalizer};
    let m = init_policy(&InitSpec { normalizer: Some((vec![1.0; 7], None)), ..crate::common::spec(7, &[4], 2) });
    let with_clip = |clip: &str| load_policy_bytes(&to_safetensors(&m, &[("obs_clip".to_string(), clip.to_string())].into()).unwrap());
    assert!(with_clip("0").unwrap_err().to_string().contains("obs_clip is 0"));
    assert!(with_clip("-1").unwrap_err().to_string().contains("obs_clip is -1"));
    assert_eq!(with_clip("inf").unwrap().normalizer.unwrap().clip, None, "+inf clips nothing: no clip");
    assert_eq!(with_clip("5").unwrap().normalizer.unwrap().clip, Some(5.0));
    // VecNormalize's clip_obs goes through the same reading and check.
    let n = rlattack::engine::read_vecnormalize(&fixture("vecnormalize.pkl")).unwrap();
    assert_eq!(n.clip, Some(1.5));
    assert_eq!(clip_from(f64::INFINITY), None);
    let zero = Normalizer { clip: clip_from(0.0), ..n.clone() };
    assert!(zero.check().unwrap_err().to_string().contains("obs_clip is 0"));
    let nan = Normalizer { clip: clip_from(f64::NAN), ..n };
    assert!(nan.check().is_err());
}

// ---------------------------------------------------------------------------------------------
// A served policy computes what its file says

/// A native state-dependent head is served as the file computes it (no clamp unless the file's
/// `log_std_clamp` says so), and the clamp is shown; SB3's SAC carries SB3's clamp.
#[test]
fn log_std_clamps_are_recorded_and_applied_as_the_file_says() {
    let s = TestServer::start(&[("small", &small_policy(1))], &[]);
    let mut m = init_policy(&InitSpec { state_dependent_std: true, ..crate::common::spec(3, &[4], 2) });
    // A head whose output is log σ = 2.11 everywhere (zero weights, bias 2.11).
    if let Head::Gaussian { log_std: LogStd::StateDependent { head, clamp }, .. } = &mut m.head {
        head.weight.iter_mut().for_each(|w| *w = 0.0);
        head.bias.iter_mut().for_each(|b| *b = 2.11);
        *clamp = None;
    }
    assert_eq!(put(&s, "/v1/policies/free", &policy_bytes(&m), &[]).status, 201);
    let info = get(&s, "/v1/policies/free").json();
    assert_eq!(info["log_std_clamp"], Value::Null);
    let act = post_json(&s, "/v1/act", &json!({"policy": "free", "observations": [[0.1, 0.2, 0.3]]})).json();
    let std = act["distributions"][0]["std"][0].as_f64().unwrap();
    assert!((std - 2.11f64.exp()).abs() < 1e-4, "served σ = e^2.11, not e^2: {std}");
    // The same head with the clamp recorded.
    if let Head::Gaussian { log_std: LogStd::StateDependent { clamp, .. }, .. } = &mut m.head {
        *clamp = Some(rlattack::engine::model::LogStdClamp::SAC);
    }
    assert_eq!(put(&s, "/v1/policies/clamped", &policy_bytes(&m), &[]).status, 201);
    assert_eq!(get(&s, "/v1/policies/clamped").json()["log_std_clamp"], json!([-20.0, 2.0]));
    let act = post_json(&s, "/v1/act", &json!({"policy": "clamped", "observations": [[0.1, 0.2, 0.3]]})).json();
    assert!((act["distributions"][0]["std"][0].as_f64().unwrap() - 2f64.exp()).abs() < 1e-4);
    // SB3's SAC actor clamps as SB3 does.
    let sac = put(&s, "/v1/policies/sac", &fixture("sac.zip"), &[]);
    assert_eq!(sac.status, 201, "{}", sac.text);
    assert_eq!(sac.json()["log_std_clamp"], json!([-20.0, 2.0]));
    // A clamp outside what the engine represents is refused.
    if let Head::Gaussian { log_std: LogStd::StateDependent { clamp, .. }, .. } = &mut m.head {
        *clamp = Some(rlattack::engine::model::LogStdClamp { min: -200.0, max: 2.0 });
    }
    put(&s, "/v1/policies/bad", &policy_bytes(&m), &[]).error(422, "policy_format");
}

// ---------------------------------------------------------------------------------------------
// VecNormalize files are attached or reported

static LOGS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// A server in another process, for the helpers (its folder: a fresh empty one, removed on drop).
fn remote(addr: std::net::SocketAddr) -> TestServer {
    TestServer { addr, dir: policy_dir(&[]), local: None }
}

/// Runs `rlattack serve` on `args` until it listens; gives the child, its address and the file
/// its stderr goes to.
fn serve_log(args: &[&str]) -> (std::process::Child, std::net::SocketAddr, std::path::PathBuf) {
    use std::io::BufRead;
    let n = LOGS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let log = std::env::temp_dir().join(format!("rlattack-rules-log-{}-{n}", std::process::id()));
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack"))
        .arg("serve")
        .args(["--port", "0"])
        .args(args)
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let addr = line
        .trim()
        .strip_prefix("rlattack: listening on http://")
        .unwrap_or_else(|| panic!("{line:?}: {}", std::fs::read_to_string(&log).unwrap()))
        .parse()
        .unwrap();
    (child, addr, log)
}

/// `vec_normalize.pkl` (SB3's name) and `vecnormalize.pkl` (rl-zoo's) beside a lone policy are
/// attached; in a folder of several policies they are reported, not attached; `--normalizer
/// ID=PKL` attaches by name; every policy's normalizer is logged at start.
#[test]
fn vecnormalize_files_are_attached_or_reported() {
    let dir = policy_dir(&[]);
    std::fs::write(dir.join("ppo_pendulum.zip"), fixture("ppo_tanh.zip")).unwrap();
    std::fs::write(dir.join("vec_normalize.pkl"), fixture("vecnormalize.pkl")).unwrap();
    let d = dir.display().to_string();
    let (mut child, addr, log) = serve_log(&["--policy-dir", &d]);
    let s = remote(addr);
    let info = get(&s, "/v1/policies/ppo_pendulum").json();
    assert!(info["normalizer"].is_object(), "{info}");
    assert!(info["metadata"]["normalizer_source"].as_str().unwrap().ends_with("vec_normalize.pkl"));
    let _ = child.kill();
    let _ = child.wait();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("policy loaded") && text.contains("vec_normalize.pkl"), "{text}");

    // Two policies in the folder: the folder-wide file is not theirs; a warning names it.
    std::fs::write(dir.join("other.zip"), fixture("ppo_tanh.zip")).unwrap();
    let (mut child, addr, log) = serve_log(&["--policy-dir", &d]);
    let s = remote(addr);
    assert_eq!(get(&s, "/v1/policies/ppo_pendulum").json()["normalizer"], Value::Null);
    let _ = child.kill();
    let _ = child.wait();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("not attached") && text.contains("vec_normalize.pkl"), "{text}");

    // Named explicitly.
    let pkl = dir.join("vec_normalize.pkl").display().to_string();
    let (mut child, addr, _) = serve_log(&["--policy-dir", &d, "--normalizer", &format!("other={pkl}")]);
    let s = remote(addr);
    assert!(get(&s, "/v1/policies/other").json()["normalizer"].is_object());
    let _ = child.kill();
    let _ = child.wait();
    // And with --policy ID=FILE, whose folder's vecnormalize.pkl is its own.
    let zoo = policy_dir(&[]);
    std::fs::write(zoo.join("model.zip"), fixture("ppo_tanh.zip")).unwrap();
    std::fs::write(zoo.join("vecnormalize.pkl"), fixture("vecnormalize.pkl")).unwrap();
    let file = zoo.join("model.zip").display().to_string();
    let (mut child, addr, _) = serve_log(&["--policy-dir", &policy_dir(&[]).display().to_string(), "--policy", &format!("zoo={file}")]);
    let s = remote(addr);
    assert!(get(&s, "/v1/policies/zoo").json()["normalizer"].is_object());
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&zoo);
}

// ---------------------------------------------------------------------------------------------
// Fairness

/// Clients that keep every main worker busy with long attacks do not shut out small requests:
/// they are served on the small-request lane; a large request there is a 429.
#[test]
fn long_attacks_do_not_shut_out_small_requests() {
    let paper = crate::common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--workers", "1", "--max-concurrent", "2"]);
    let heavy: Vec<TcpStream> =
        (0..2).map(|_| crate::http::send_raw(s.addr, "POST", "/v1/attack", &crate::http::heavy_attack("paper").to_string())).collect();
    wait_until("the main lane to fill", Duration::from_secs(20), || {
        metric(&s, "rlattack_in_flight") == Some(1.0) && metric(&s, "rlattack_queue_depth") == Some(1.0)
    });
    for _ in 0..16 {
        let a = post_json(&s, "/v1/act", &json!({"policy": "paper", "observations": rows(1, 60, 2)}));
        assert_eq!(a.status, 200, "a small act beside long attacks: {}", a.text);
    }
    let a = post_json(&s, "/v1/attack", &json!({"policy": "paper", "observations": rows(1, 60, 2), "attack": "pgd", "iterations": 10}));
    assert_eq!(a.status, 200, "{}", a.text);
    // A small body with much work: parsed on the small lane, and refused there.
    let big = post_json(&s, "/v1/attack", &json!({"policy": "paper", "observations": rows(20, 60, 2), "attack": "pgd", "iterations": 10000}));
    let e = big.error(429, "overloaded");
    assert!(e["error"].as_str().unwrap().contains("small requests"), "{e}");
    // A large body is not parsed there at all: the main lane's 429.
    let large = post_json(&s, "/v1/attack", &json!({"policy": "paper", "observations": rows(300, 60, 2), "attack": "fgsm"}));
    assert!(large.error(429, "overloaded")["error"].as_str().unwrap().contains("concurrent engine requests"));
    // The long attacks' clients leave (a reset): their jobs stop.
    for h in heavy {
        socket2::SockRef::from(&h).set_linger(Some(Duration::ZERO)).unwrap();
    }
}

// ---------------------------------------------------------------------------------------------
// The same rules on generated inputs

mod generated {
    use proptest::prelude::*;
    use rlattack::engine::init::init_policy;
    use rlattack::engine::loader::{load_policy_bytes, to_safetensors};
    use rlattack::engine::model::{
        clip_from, Normalizer, MAX_METADATA_BYTES, MAX_METADATA_ENTRIES, MAX_METADATA_KEY_BYTES, MAX_METADATA_VALUE_BYTES,
    };
    use std::collections::BTreeMap;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

        /// Metadata is kept iff it is within every cap; past one, the load is a 413 naming
        /// `metadata`, never a policy that echoes it.
        #[test]
        fn metadata_is_kept_iff_within_the_caps(keys in 0usize..80, key_len in 1usize..160, value_len in 0usize..6000) {
            let m = init_policy(&crate::common::spec(3, &[4], 2));
            let meta: BTreeMap<String, String> = (0..keys).map(|i| (format!("{i:0>width$}", width = key_len), "v".repeat(value_len))).collect();
            let total: usize = meta.iter().map(|(k, v)| k.len() + v.len()).sum();
            let within = keys == 0
                || (keys <= MAX_METADATA_ENTRIES
                    && key_len.max(keys.to_string().len()) <= MAX_METADATA_KEY_BYTES
                    && value_len <= MAX_METADATA_VALUE_BYTES
                    && total <= MAX_METADATA_BYTES);
            match load_policy_bytes(&to_safetensors(&m, &meta).unwrap()) {
                Ok(loaded) => {
                    prop_assert!(within, "{keys} keys of {key_len}, values of {value_len}: kept");
                    prop_assert_eq!(loaded.provenance.metadata, meta);
                }
                Err(e) => {
                    prop_assert!(!within, "refused within the caps: {e}");
                    prop_assert_eq!(e.field(), Some("metadata"));
                }
            }
        }

        /// A clip reads by one rule in the native format and in the VecNormalize/OmniSafe path
        /// (`clip_from` + `Normalizer::check`): accepted or refused alike, to the same value.
        #[test]
        fn a_clip_reads_alike_in_every_format(v in prop_oneof![any::<f64>(), Just(0.0), Just(f64::INFINITY), Just(-1.0), Just(1e39), Just(f64::NAN)]) {
            let m = init_policy(&rlattack::engine::init::InitSpec { normalizer: Some((vec![1.0; 3], None)), ..crate::common::spec(3, &[4], 2) });
            let native = load_policy_bytes(&to_safetensors(&m, &[("obs_clip".to_string(), format!("{v:e}"))].into()).unwrap());
            let shared = Normalizer { mean: vec![0.0; 3], std: vec![1.0; 3], clip: clip_from(v) };
            match (&native, shared.check()) {
                (Ok(p), Ok(())) => prop_assert_eq!(p.normalizer.as_ref().unwrap().clip.map(f32::to_bits), shared.clip.map(f32::to_bits)),
                (Err(_), Err(_)) => {}
                (n, s) => prop_assert!(false, "clip {v}: native {:?}, shared {:?}", n.as_ref().map(|_| ()), s),
            }
        }
    }
}

/// The `?activation=` values the spec publishes are exactly those the loader reads.
#[test]
fn the_published_activations_are_the_ones_read() {
    use rlattack::api::catalogue::ActivationName;
    use rlattack::engine::loader::parse_activation;
    for a in ActivationName::ALL {
        assert!(parse_activation("activation", a.name()).is_ok(), "{}", a.name());
    }
    let e = parse_activation("activation", "sigmoid").unwrap_err().to_string();
    let names: Vec<&str> = ActivationName::ALL.iter().map(|a| a.name()).collect();
    assert!(e.contains(&names.join(", ")), "the loader's list is the published one: {e}");
}
