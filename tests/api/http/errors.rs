//! Errors: each class names the field and the rule; every documented status is produced.

use super::*;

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
    // Whole numbers as JSON Schema's integer allows them (`3.0`, as Python writes a numpy
    // float): the same answer as `3`; a fraction or a negative number is no whole number.
    let as_floats = attack(json!({"seed": 5.0, "iterations": 3.0})).json();
    let as_ints = attack(json!({"seed": 5, "iterations": 3})).json();
    assert_eq!(as_floats["adversarial_observations"], as_ints["adversarial_observations"]);
    assert_eq!(as_floats["parameters"]["iterations"], 3);
    for (field, bad) in [("seed", json!(5.5)), ("seed", json!(-1)), ("iterations", json!(1e30))] {
        let e = attack(json!({field: bad})).error(400, "invalid_json");
        assert_eq!(e["field"], field, "{e}");
    }
    let e = post_json(&s, "/v1/act", &json!({"policy": "small", "observations": ok_obs, "mode": "sample", "seed": 2.5})).error(400, "invalid_json");
    assert_eq!(e["field"], "seed");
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
    // Rows of different lengths break the rule that a batch's rows are of one length (422, at
    // the first that differs: JSON and the schema allow them); rows of one length that the policy
    // does not take break a rule of this policy (422).
    let e = attack(json!({"observations": [vec![0.0; 7], vec![0.0; 6]]})).error(422, "invalid_input");
    assert_eq!(e["field"], "observations[1]");
    assert!(e["error"].as_str().unwrap().contains("has 6 values, the rows before it have 7"), "{e}");
    let e = attack(json!({"observations": [vec![0.0; 6], vec![0.0; 6]]})).error(422, "invalid_input");
    assert_eq!(e["field"], "observations[0]");
    assert!(e["error"].as_str().unwrap().contains("has 6 values, the policy takes 7"), "{e}");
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
    let e = post_json(&s, "/v1/divergence", &json!({"policy": "small", "p_observations": ok_obs, "q_observations": [vec![0.0; 8]]}))
        .error(422, "invalid_input");
    assert_eq!(e["field"], "q_observations[0]");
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
