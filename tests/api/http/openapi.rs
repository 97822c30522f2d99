//! The OpenAPI document: committed and current, and its schemas match real requests and answers.

use super::*;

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
        observations: rlattack::api::matrix::Batch::from_rows([[0.0]]).unwrap(),
        attack: "dapgd".into(),
        adversary: Some("a".into()),
        adversary_output: rlattack::api::matrix::Batch::from_rows([[0.0]]),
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

/// The spec publishes the wire layer's own types under their own names, and refers to them
/// wherever an answer carries one (hand-written mirrors of them would drift).
#[test]
fn schemas_are_the_wire_types() {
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

/// Every `$ref` in the document names a schema it holds (a type used only in a parameter must be
/// registered by hand, or a generated client finds nothing there).
#[test]
fn every_reference_resolves() {
    let spec: Value = serde_json::from_str(&rlattack::http::openapi_json()).unwrap();
    fn refs(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => {
                if let Some(Value::String(r)) = m.get("$ref") {
                    out.push(r.clone());
                }
                m.values().for_each(|x| refs(x, out));
            }
            Value::Array(a) => a.iter().for_each(|x| refs(x, out)),
            _ => {}
        }
    }
    let mut found = Vec::new();
    refs(&spec, &mut found);
    assert!(found.len() > 50, "{} references", found.len());
    for r in found {
        let name = r.strip_prefix("#/components/schemas/").unwrap_or_else(|| panic!("{r}: not a schema reference"));
        assert!(spec["components"]["schemas"][name].is_object(), "{r} names no schema");
    }
}

/// Every numeric parameter's range in the spec is the catalogue's, which validation enforces; the
/// seeds are unsigned 64-bit integers (a generated client must not cap them at i64).
#[test]
fn the_spec_states_the_parameter_ranges_the_server_enforces() {
    use rlattack::api::catalogue as c;
    let spec: Value = serde_json::from_str(&rlattack::http::openapi_json()).unwrap();
    let props = &spec["components"]["schemas"]["AttackRequest"]["properties"];
    for range in [c::ALPHA, c::ITERATIONS, c::INIT_SCALE, c::DECAY, c::EOT_SAMPLES, c::DIVERSITY_PROB, c::RESIZE_RATE, c::JS_SAMPLES] {
        let p = &props[range.name];
        let (low, high) = (range.minimum.unwrap(), range.maximum.unwrap());
        let key = if range.exclusive_minimum { "exclusiveMinimum" } else { "minimum" };
        assert_eq!(p[key].as_f64(), Some(low), "{}: {key} in {p}", range.name);
        assert_eq!(p["maximum"].as_f64(), Some(high), "{}: maximum in {p}", range.name);
    }
    for schema in ["AttackRequest", "ActRequest", "DivergenceRequest"] {
        let seed = &spec["components"]["schemas"][schema]["properties"]["seed"];
        assert_eq!(seed["format"], "uint64", "{schema}.seed: {seed}");
    }
    let js = &spec["components"]["schemas"]["DivergenceRequest"]["properties"]["js_samples"];
    assert_eq!(js["maximum"].as_f64(), c::JS_SAMPLES.maximum, "DivergenceRequest.js_samples: {js}");
    // ε, one number or one per dimension: the range on both branches.
    let epsilon = &spec["components"]["schemas"]["NumberOrVec"]["oneOf"];
    for branch in [&epsilon[0], &epsilon[1]["items"]] {
        assert_eq!(branch["minimum"].as_f64(), c::EPSILON.minimum, "epsilon: {branch}");
        assert_eq!(branch["maximum"].as_f64(), c::EPSILON.maximum, "epsilon: {branch}");
    }
}

/// Every string field that takes a name lists in the spec exactly the names the server takes: a
/// live server accepts each (no `unknown_name`), and refuses the same name in capitals, which the
/// spec's enum excludes. The adversary upload's query names and rules are in the spec too.
#[test]
fn the_spec_lists_the_names_the_server_accepts() {
    let spec: Value = serde_json::from_str(&rlattack::http::openapi_json()).unwrap();
    let s = TestServer::start(&[("small", &small_policy(1))], &[]);
    for (schema, field, names) in rlattack::http::named_fields() {
        let listed: Vec<&str> = spec["components"]["schemas"][schema]["properties"][field]["enum"]
            .as_array()
            .unwrap_or_else(|| panic!("{schema}.{field} has an enum"))
            .iter()
            .filter_map(Value::as_str)
            .collect();
        assert_eq!(listed, names, "{schema}.{field}");
        let path = if schema == "ActRequest" { "/v1/act" } else { "/v1/attack" };
        let with = |value: &str| {
            let mut body = json!({"policy": "small", "observations": rows(1, 7, 1)});
            if schema == "AttackRequest" {
                body["attack"] = "dapgd".into();
            }
            body[field] = value.into();
            body
        };
        for name in names.iter().copied() {
            let body = with(name);
            let answer = post_json(&s, path, &body);
            let refused_by_name = answer.status == 422 && answer.json()["error_type"] == "unknown_name" && answer.json()["field"] == field;
            assert!(!refused_by_name, "{schema}.{field} = {name:?} is listed but refused: {}", answer.text);
        }
        let e = post_json(&s, path, &with(&names[0].to_uppercase())).error(422, "unknown_name");
        assert_eq!(e["field"], field, "{e}");
    }
    // Every batch: no rows, or a row of no values, is refused where the spec says so, by name.
    for (schema, field) in rlattack::http::batch_fields() {
        let prop = &spec["components"]["schemas"][schema]["properties"][field];
        assert_eq!((&prop["minItems"], &prop["items"]["minItems"]), (&json!(1), &json!(1)), "{schema}.{field}");
        let (path, mut body) = match schema {
            "AttackRequest" if field == "observations" => {
                ("/v1/attack", json!({"policy": "small", "observations": rows(1, 7, 1), "attack": "dapgd"}))
            }
            "AttackRequest" => ("/v1/attack", json!({"policy": "small", "observations": rows(1, 7, 1), "attack": "sa-rl", field: rows(1, 7, 3)})),
            "ActRequest" => ("/v1/act", json!({"policy": "small", "observations": rows(1, 7, 1)})),
            _ => ("/v1/divergence", json!({"policy": "small", "p_observations": rows(1, 7, 1), "q_observations": rows(1, 7, 2)})),
        };
        for (bad, named) in [(json!([]), field.to_string()), (json!([[]]), format!("{field}[0]"))] {
            body[field] = bad.clone();
            let answer = post_json(&s, path, &body);
            assert_eq!(answer.status, 422, "{schema}.{field} = {bad}: {}", answer.text);
            assert!(answer.json()["field"].as_str().unwrap().starts_with(&named), "{schema}.{field} = {bad}: {}", answer.text);
        }
    }
    let params = spec["paths"]["/v1/adversaries/{id}"]["put"]["parameters"].as_array().unwrap();
    let param = |n: &str| params.iter().find(|p| p["name"] == n).unwrap_or_else(|| panic!("parameter {n}"))["schema"].clone();
    for (name, names) in rlattack::http::named_adversary_query() {
        assert_eq!(param(name)["enum"], json!(names), "{name}");
    }
    assert_eq!(param("victim_sha256")["pattern"], "^[0-9A-Fa-f]{64}$");
    assert_eq!(param("epsilon")["exclusiveMinimum"], 0);
    // The learned kinds are the attacks that run a learned adversary.
    let learned: Vec<&str> = rlattack::engine::attack::AttackKind::ALL.iter().filter(|k| k.learned()).map(|k| k.name()).collect();
    assert_eq!(learned, rlattack::engine::attack::LEARNED_NAMES);
}
