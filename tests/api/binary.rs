//! The binary (safetensors) encoding of `/v1/attack`: the same answer as JSON, byte for byte
//! where it carries the same numbers, and a 400 naming the part at fault for every malformed file.

use crate::common;
use crate::http::{categorical_policy, post_json, post_raw, rows, small_policy, TestServer};
use rlattack::api::binary::{decode_attack_request, decode_attack_response, encode_attack_request, encode_attack_response, MEDIA_TYPE};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde_json::{json, Value};
use std::collections::HashMap;

/// A request file: the observations as `dtype` and the other fields as the `request` metadata.
fn request_file(observations: &[Vec<f64>], dtype: Dtype, params: &Value) -> Vec<u8> {
    let d = observations.first().map_or(0, Vec::len);
    let bytes: Vec<u8> = match dtype {
        Dtype::F32 => observations.iter().flatten().flat_map(|v| (*v as f32).to_le_bytes()).collect(),
        Dtype::F64 => observations.iter().flatten().flat_map(|v| v.to_le_bytes()).collect(),
        _ => unreachable!(),
    };
    let view = TensorView::new(dtype, vec![observations.len(), d], &bytes).unwrap();
    let meta: HashMap<String, String> = [("request".to_string(), params.to_string())].into();
    safetensors::serialize([("observations", view)], Some(meta)).unwrap()
}

fn tensor_f32(st: &SafeTensors<'_>, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st.tensor(name).unwrap_or_else(|_| panic!("tensor {name}"));
    assert_eq!(t.dtype(), Dtype::F32, "{name}");
    (t.shape().to_vec(), t.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
}

fn tensor_f64(st: &SafeTensors<'_>, name: &str) -> Vec<f64> {
    let t = st.tensor(name).unwrap_or_else(|_| panic!("tensor {name}"));
    assert_eq!(t.dtype(), Dtype::F64, "{name}");
    t.data().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
}

/// The JSON part of a binary answer with its arrays put back where the JSON answer has them.
fn reassemble(bytes: &[u8]) -> Value {
    let (_, meta) = SafeTensors::read_metadata(bytes).unwrap();
    let st = SafeTensors::deserialize(bytes).unwrap();
    let mut v: Value = serde_json::from_str(&meta.metadata().as_ref().unwrap()["response"]).unwrap();
    let (shape, adv) = tensor_f32(&st, "adversarial_observations");
    v["adversarial_observations"] = Value::Array(adv.chunks(shape[1]).map(f32v).collect());
    let n = shape[0];
    let nan: Vec<u32> =
        st.tensor("diagnostics.nan_gradients").unwrap().data().chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect();
    let mut per: Vec<serde_json::Map<String, Value>> = (0..n).map(|_| serde_json::Map::new()).collect();
    for name in ["bhattacharyya", "kl", "js", "js_lower", "js_upper", "wasserstein", "linf", "l2", "action_shift"] {
        let present = st.names().contains(&format!("diagnostics.{name}").as_str());
        let values = present.then(|| tensor_f64(&st, &format!("diagnostics.{name}")));
        for (r, row) in per.iter_mut().enumerate() {
            row.insert(name.into(), values.as_ref().map_or(Value::Null, |v| json!(v[r])));
        }
    }
    for (r, row) in per.iter_mut().enumerate() {
        row.insert("nan_gradients".into(), json!(nan[r]));
    }
    v["diagnostics"]["per_observation"] = json!(per);
    let mut actions = serde_json::Map::new();
    for side in ["clean", "adversarial"] {
        let mut infos: Vec<serde_json::Map<String, Value>> = (0..n).map(|_| serde_json::Map::new()).collect();
        for part in ["mean", "std", "probabilities", "action"] {
            let name = format!("actions.{side}.{part}");
            if st.names().contains(&name.as_str()) {
                let (shape, vals) = tensor_f32(&st, &name);
                for (r, info) in infos.iter_mut().enumerate() {
                    info.insert(part.into(), f32v(&vals[r * shape[1]..(r + 1) * shape[1]]));
                }
            }
        }
        if infos.iter().any(|i| !i.is_empty()) {
            actions.insert(side.into(), json!(infos));
        }
    }
    if !actions.is_empty() {
        v["actions"] = Value::Object(actions);
    }
    v
}

/// An f32 as the JSON answer writes it (shortest round-trip decimal), read back as JSON reads it.
fn f32v(values: &[f32]) -> Value {
    serde_json::from_str(&serde_json::to_string(values).unwrap()).unwrap()
}

fn without_timings(mut v: Value) -> Value {
    v.as_object_mut().unwrap().remove("timings");
    v
}

/// Every attack family, Gaussian and categorical, F32 and F64 bodies: the binary answer is the
/// JSON answer, the same numbers to the bit (adversarial rows, per-row diagnostics, actions).
#[test]
fn binary_and_json_give_the_same_answer() {
    let small = small_policy(11);
    let cat = categorical_policy();
    let s = TestServer::start(&[("small", &small), ("cat", &cat)], &[]);
    for (policy, d) in [("small", 7), ("cat", 5)] {
        // f32-exact values, so F32 and F64 files carry the same observations as the JSON.
        let obs: Vec<Vec<f64>> = rows(9, d, 4).into_iter().map(|r| r.into_iter().map(|v| v as f32 as f64).collect()).collect();
        for (attack, extra) in [
            ("dapgd", json!({"iterations": 7, "include_actions": true})),
            ("pgd", json!({"norm": "l2", "epsilon": 0.4})),
            ("difgsm", json!({})),
            ("none", json!({})),
        ] {
            let mut params = json!({"policy": policy, "attack": attack, "seed": 5});
            for (k, v) in extra.as_object().unwrap() {
                params[k] = v.clone();
            }
            let mut full = params.clone();
            full["observations"] = json!(obs);
            let via_json = post_json(&s, "/v1/attack", &full);
            assert_eq!(via_json.status, 200, "{}", via_json.text);
            let want = without_timings(via_json.json());
            for dtype in [Dtype::F32, Dtype::F64] {
                let body = request_file(&obs, dtype, &params);
                let a = post_raw(&s, "/v1/attack", Some(MEDIA_TYPE), &body, &[("accept", MEDIA_TYPE)]);
                assert_eq!(a.status, 200, "{}", a.text);
                assert_eq!(a.headers["content-type"], MEDIA_TYPE);
                let timing: Vec<(String, f64)> = a.headers["server-timing"]
                    .split(", ")
                    .map(|p| {
                        let (name, dur) = p.split_once(";dur=").unwrap();
                        (name.to_string(), dur.parse().unwrap())
                    })
                    .collect();
                let names: Vec<&str> = timing.iter().map(|(n, _)| n.as_str()).collect();
                assert_eq!(names, ["queue", "parse", "engine", "attack", "diagnostics", "encode"]);
                let get = |n: &str| timing.iter().find(|(m, _)| m == n).unwrap().1;
                // The engine's time holds the attack's and the diagnostics' (each rounded to 1 µs).
                assert!(timing.iter().all(|(_, d)| d.is_finite()), "{timing:?}");
                assert!(get("engine") + 0.002 >= get("attack") + get("diagnostics"), "{timing:?}");
                assert_eq!(without_timings(reassemble(&a.bytes)), want, "{policy} {attack} {dtype:?}");
                // A binary request with a JSON answer, and the reverse.
                let a = post_raw(&s, "/v1/attack", Some(MEDIA_TYPE), &body, &[]);
                assert_eq!(a.headers["content-type"], "application/json");
                assert_eq!(without_timings(a.json()), want);
            }
            // Accept with q-values: the binary answer only where it is preferred (or tied).
            for (accept, binary) in [
                ("application/x-safetensors, application/json;q=0.5", true),
                ("application/json;q=0.8, application/x-safetensors;q=0.8", true),
                ("*/*;q=0.1, application/x-safetensors;q=0.2", true),
                ("application/json, application/x-safetensors;q=0.9", false),
                ("application/x-safetensors;q=0", false),
                ("text/html, application/x-safetensors;q=bogus", false),
            ] {
                let a = post_raw(&s, "/v1/attack", Some("application/json"), full.to_string().as_bytes(), &[("accept", accept)]);
                if binary {
                    assert_eq!(a.headers["content-type"], MEDIA_TYPE, "{accept}");
                    assert_eq!(without_timings(reassemble(&a.bytes)), want);
                } else {
                    assert_eq!(a.headers["content-type"], "application/json", "{accept}");
                }
            }
        }
    }
}

/// Each malformed file is a 400 `invalid_body` naming the part at fault; rule-breaking values are
/// the same 422 as in JSON; other media types stay 415.
#[test]
fn malformed_binary_requests_are_named_400s() {
    let small = small_policy(12);
    let s = TestServer::start(&[("small", &small)], &[]);
    let obs = rows(3, 7, 1);
    let params = json!({"attack": "fgsm"});
    let send = |body: &[u8]| post_raw(&s, "/v1/attack", Some(MEDIA_TYPE), body, &[]);
    let field = |a: &crate::http::Answer, status: u16, kind: &str| a.error(status, kind)["field"].as_str().unwrap_or("").to_string();

    assert_eq!(field(&send(b""), 400, "invalid_body"), "body");
    assert_eq!(field(&send(b"not safetensors at all"), 400, "invalid_body"), "body");
    // A header that declares more bytes than the file holds.
    let mut short = request_file(&obs, Dtype::F32, &params);
    short.truncate(short.len() - 4);
    assert_eq!(field(&send(&short), 400, "invalid_body"), "body");
    // Another tensor, a wrong dtype, a wrong rank, no observations.
    let extra_bytes = [0u8; 4];
    let obs_bytes: Vec<u8> = obs.iter().flatten().flat_map(|v| (*v as f32).to_le_bytes()).collect();
    let two = safetensors::serialize(
        [
            ("observations", TensorView::new(Dtype::F32, vec![3, 7], &obs_bytes).unwrap()),
            ("labels", TensorView::new(Dtype::F32, vec![1], &extra_bytes).unwrap()),
        ],
        None,
    )
    .unwrap();
    assert_eq!(field(&send(&two), 400, "invalid_body"), "labels");
    let ints: Vec<u8> = (0..21i32).flat_map(i32::to_le_bytes).collect();
    let int_file = safetensors::serialize([("observations", TensorView::new(Dtype::I32, vec![3, 7], &ints).unwrap())], None).unwrap();
    assert_eq!(field(&send(&int_file), 400, "invalid_body"), "observations");
    // A zero width: any number of rows in no bytes (2^40 here) is refused before anything is allocated.
    let wide_header = format!(
        r#"{{"observations":{{"dtype":"F32","shape":[{},0],"data_offsets":[0,0]}},"__metadata__":{{"request":"{{\"attack\":\"fgsm\"}}"}}}}"#,
        1u64 << 40
    );
    let mut zero_width = (wide_header.len() as u64).to_le_bytes().to_vec();
    zero_width.extend_from_slice(wide_header.as_bytes());
    assert_eq!(field(&send(&zero_width), 400, "invalid_body"), "observations");
    let flat = safetensors::serialize([("observations", TensorView::new(Dtype::F32, vec![21], &obs_bytes).unwrap())], None).unwrap();
    assert_eq!(field(&send(&flat), 400, "invalid_body"), "observations");
    let none = safetensors::serialize([("other", TensorView::new(Dtype::F32, vec![1], &extra_bytes).unwrap())], None).unwrap();
    assert_eq!(field(&send(&none), 400, "invalid_body"), "other");
    // The parameters: malformed JSON, an unknown field, a wrong type, observations in the metadata.
    let with_meta = |meta: &str| {
        let m: HashMap<String, String> = [("request".to_string(), meta.to_string())].into();
        safetensors::serialize([("observations", TensorView::new(Dtype::F32, vec![3, 7], &obs_bytes).unwrap())], Some(m)).unwrap()
    };
    assert_eq!(field(&send(&with_meta("[1, 2")), 400, "invalid_body"), "request");
    assert_eq!(field(&send(&with_meta("{\"attack\":")), 400, "invalid_body"), "request.attack");
    assert_eq!(field(&send(&with_meta(r#"{"attack":"fgsm","bogus":1}"#)), 400, "invalid_body"), "request.bogus");
    assert_eq!(field(&send(&with_meta(r#"{"attack":"fgsm","iterations":"many"}"#)), 400, "invalid_body"), "request.iterations");
    assert_eq!(field(&send(&with_meta(r#"{"attack":"fgsm","observations":[[1]]}"#)), 400, "invalid_body"), "request.observations");
    assert_eq!(field(&send(&with_meta("{}")), 400, "invalid_body"), "request.attack");
    // Decodes, but breaks a rule: the JSON path's 422s.
    assert_eq!(field(&send(&request_file(&rows(3, 6, 1), Dtype::F32, &params)), 422, "invalid_input"), "observations[0]");
    assert_eq!(field(&send(&with_meta(r#"{"attack":"nope"}"#)), 422, "unknown_name"), "attack");
    let nan: Vec<u8> = (0..21).flat_map(|i| if i == 4 { f32::NAN } else { 0.5 }.to_le_bytes()).collect();
    let nan_file = safetensors::serialize(
        [("observations", TensorView::new(Dtype::F32, vec![3, 7], &nan).unwrap())],
        Some([("request".to_string(), params.to_string())].into()),
    )
    .unwrap();
    assert_eq!(send(&nan_file).status, 422);
    // /v1/act has no binary encoding.
    post_raw(&s, "/v1/act", Some(MEDIA_TYPE), &request_file(&obs, Dtype::F32, &params), &[]).error(415, "unsupported_media_type");
    // Still serving.
    assert_eq!(send(&request_file(&obs, Dtype::F32, &params)).status, 200);
}

/// In-process round trip on the bundled-shape policy, and the encoder's layout: what a client
/// decodes without the server (the engine's two functions).
#[test]
fn encoder_layout_and_parser_round_trip() {
    let policy = rlattack::engine::LoadedPolicy::new(common::paper_policy()).unwrap();
    let obs: Vec<Vec<f64>> = rows(4, 60, 2).into_iter().map(|r| r.into_iter().map(|v| v as f32 as f64).collect()).collect();
    let body = request_file(&obs, Dtype::F64, &json!({"attack": "dapgd", "iterations": 3, "js_samples": 0, "include_actions": true}));
    let req = decode_attack_request(&body).unwrap();
    assert_eq!(req.observations, rlattack::api::matrix::Batch::from_rows(&obs).unwrap());
    let never = || false;
    let resp = rlattack::api::run_attack_request(&policy, &req, &Default::default(), 1, &never).unwrap();
    let adv = resp.adversarial_observations.clone();
    let as_json = serde_json::to_value(&resp).unwrap();
    let bytes = encode_attack_response(resp).unwrap();
    // The client side: the answer decodes to what the JSON answer holds, the request re-encodes.
    assert_eq!(serde_json::to_value(decode_attack_response(&bytes).unwrap()).unwrap(), as_json);
    let again = decode_attack_request(&encode_attack_request(&req).unwrap()).unwrap();
    assert_eq!(serde_json::to_value(&again).unwrap(), serde_json::to_value(&req).unwrap());
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (shape, flat) = tensor_f32(&st, "adversarial_observations");
    assert_eq!(shape, vec![4, 60]);
    assert_eq!(flat, adv.values());
    let mut names: Vec<&str> = st.names();
    names.sort();
    // js_samples 0: no JS estimate, so no `diagnostics.js` tensor.
    assert!(!names.contains(&"diagnostics.js"), "{names:?}");
    for n in [
        "actions.adversarial.action",
        "actions.adversarial.mean",
        "actions.adversarial.std",
        "actions.clean.action",
        "diagnostics.bhattacharyya",
        "diagnostics.nan_gradients",
        "diagnostics.wasserstein",
    ] {
        assert!(names.contains(&n), "{n} in {names:?}");
    }
    assert_eq!(tensor_f32(&st, "actions.clean.mean").0, vec![4, 2]);
}
