//! Every endpoint answers, and the engine endpoints agree with each other.

use super::*;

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
