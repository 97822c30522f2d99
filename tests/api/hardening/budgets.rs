//! Budgets and keys at their edges: declared-but-unsent bodies, trimmed keys, concurrent replacement.

use super::*;

/// Sixteen connections that declare 16 MiB bodies and send nothing hold no body budget: a normal
/// request still answers 200 (budget is reserved as bytes arrive).
#[test]
fn declared_but_unsent_bodies_hold_no_budget() {
    let paper = common::paper_policy();
    let p = Proc::start(&[("paper", &paper)], &["--max-body-memory", "20000000", "--max-body-bytes", "16000000", "--max-upload-bytes", "16000000"]);
    let idle: Vec<TcpStream> = (0..16)
        .map(|_| {
            let mut c = TcpStream::connect(p.server.addr).unwrap();
            write!(c, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 15000000\r\n\r\n").unwrap();
            c
        })
        .collect();
    wait_until("the 16 connections to be open", Duration::from_secs(30), || {
        crate::http::metric(&p.server, "rlattack_open_connections").is_some_and(|n| n >= 16.0)
    });
    let a = post_json(&p.server, "/v1/act", &json!({"policy": "paper", "observations": rows(2, 60, 1)}));
    assert_eq!(a.status, 200, "{}", a.text);
    drop(idle);
    // The budget must hold the largest single body.
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_rlattack")).args(["serve", "--port", "0", "--max-body-memory", "1000000"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--max-body-memory"));
}

/// An API key with spaces around it (a key file's line, an env var) matches the same key sent
/// back.
#[test]
fn api_keys_are_trimmed_on_both_sides() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--api-key", "  spaced-key "]);
    let a = put(&s, "/v1/policies/x", &policy_bytes(&paper), &[("authorization", "Bearer spaced-key")]);
    assert_eq!(a.status, 201, "{}", a.text);
}

/// Statistics attached by PUT are attached to the policy held *then*: a policy replaced between
/// the read and the swap is not overwritten (the registry's compare-and-swap).
#[test]
fn replace_if_current_does_not_undo_a_concurrent_change() {
    use rlattack::http::registry::{entry_from_model, Registry};
    let reg = Registry::default();
    let a = common::paper_policy();
    let b = init_policy(&InitSpec { seed: 99, ..common::spec(60, &[64, 64], 2) });
    reg.insert(entry_from_model("p", "upload", a.clone(), b"a").unwrap()).unwrap();
    let seen = reg.get("p").unwrap();
    reg.insert(entry_from_model("p", "upload", b.clone(), b"b").unwrap()).unwrap();
    let stale = entry_from_model("p", "upload", a, b"a").unwrap();
    assert!(!reg.replace_if_current(&seen, stale).unwrap(), "the entry changed: no swap");
    assert_eq!(reg.get("p").unwrap().policy.model(), &b, "the newer upload stays");
    let now = reg.get("p").unwrap();
    assert!(reg.replace_if_current(&now, entry_from_model("p", "upload", b, b"b").unwrap()).unwrap());
    reg.remove("p").unwrap();
    assert!(
        !reg.replace_if_current(&now, entry_from_model("p", "upload", common::paper_policy(), b"a").unwrap()).unwrap(),
        "a deleted policy is not brought back"
    );
    assert!(reg.get("p").is_err());
}
