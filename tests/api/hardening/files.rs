//! Hostile policy files: declared sizes, pickle amplification, depth, scratch memory, non-finite parameters, the registry's caps.

use super::*;

/// A ~1 KB checkpoint declaring a [100000, 100000] tensor is refused on its declared size
/// (413 naming the limit) without allocating it; one whose shape passes the limits but exceeds
/// its storage is a 422 naming the tensor. No staging file is ever written.
#[test]
fn declared_tensor_sizes_are_checked_before_allocation() {
    let (mut p, before) = paper_server(&[]);
    let huge = torch_zip(&[("", vec![("mean.0.weight", vec![100_000, 100_000], vec![1.0, 2.0]), ("mean.0.bias", vec![100_000], vec![0.0])])]);
    assert!(huge.len() < 2000, "the attack file is tiny: {} bytes", huge.len());
    let a = upload(&p.server, "huge", &huge);
    let e = a.error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_policy_params", "{e}");
    assert!(e["error"].as_str().unwrap().contains("10000100000"), "{e}");

    // Under the limits but over the storage: named, with both sizes.
    let lying = torch_zip(&[(
        "",
        vec![("mean.0.weight", vec![1000, 1000], vec![1.0, 2.0]), ("mean.0.bias", vec![1000], vec![0.0]), ("log_std", vec![1000], vec![0.0])],
    )]);
    let a = upload(&p.server, "lying", &lying);
    let e = a.error(422, "policy_format");
    let msg = e["error"].as_str().unwrap();
    assert!(msg.contains("mean.0.weight") && msg.contains("[1000, 1000]") && msg.contains("holds only 2 elements"), "{msg}");

    assert!(p.peak_mb() < 300.0, "peak RSS {} MB", p.peak_mb());
    assert!(p.tmp_files().is_empty(), "uploads left files in TMPDIR: {:?}", p.tmp_files());
    assert_eq!(get(&p.server, "/v1/policies").json()["policies"].as_array().unwrap().len(), 1, "nothing was added");
    assert_alive_and_same(&mut p, &before);
}

/// A pickle "billion laughs": each round pairs the previous object with itself.
fn laughs(rounds: usize, dict: bool) -> Vec<u8> {
    // The seed object, memoized as 0; each round is memoized as k + 1 and popped.
    let mut p = vec![b'N', b'q', 0, b'0'];
    for k in 0..rounds as u8 {
        if dict {
            p.push(b'}');
            p.push(b'(');
            binunicode(&mut p, "a");
            p.extend_from_slice(&[b'h', k]);
            binunicode(&mut p, "b");
            p.extend_from_slice(&[b'h', k, b'u']);
        } else {
            p.extend_from_slice(&[b'(', b'h', k, b'h', k, b't']);
        }
        p.extend_from_slice(&[b'q', k + 1, b'0']);
    }
    let mut out = vec![0x80, 0x02];
    out.extend_from_slice(&p);
    if dict {
        // The top level: {"pi": <the last round>}.
        out.extend_from_slice(b"}(");
        binunicode(&mut out, "pi");
        out.extend_from_slice(&[b'h', rounds as u8, b'u', b'.']);
    } else {
        out.extend_from_slice(&[b'h', rounds as u8, b'.']);
    }
    out
}

/// Memo amplification: 40 rounds of `MARK BINGET BINGET TUPLE BINPUT` (2^40 nodes if copied)
/// and the same built from dicts (2^40 paths to walk) cost one handle per opcode: refused with a
/// 4xx, memory flat.
#[test]
fn pickle_memo_amplification_is_bounded() {
    let (mut p, before) = paper_server(&[]);
    for (dict, status, error_type) in [(false, 422, "policy_format"), (true, 413, "limit_exceeded")] {
        let pkl = laughs(40, dict);
        assert!(pkl.len() < 1200, "{} bytes", pkl.len());
        let zip = zip_stored(&[("archive/data.pkl", &pkl), ("archive/version", b"3\n")]);
        let t = Instant::now();
        let a = upload(&p.server, "laughs", &zip);
        a.error(status, error_type);
        // A hang guard: the 2^40-node expansion would not end.
        assert!(t.elapsed() < Duration::from_secs(60), "refused, but after {:?}", t.elapsed());
    }
    assert!(p.peak_mb() < 300.0, "peak RSS {} MB", p.peak_mb());
    assert_alive_and_same(&mut p, &before);
}

/// Opcode amplification: 20 MB of NONE opcodes is refused at the value limit; memory stays
/// within a small multiple of the upload.
#[test]
fn pickle_opcode_amplification_is_bounded() {
    let (mut p, before) = paper_server(&[]);
    let mut pkl = vec![0x80, 0x02];
    pkl.resize(20 << 20, b'N');
    pkl.push(b'.');
    let zip = zip_stored(&[("archive/data.pkl", &pkl), ("archive/version", b"3\n")]);
    let base = p.rss_mb();
    let e = upload(&p.server, "nones", &zip).error(413, "limit_exceeded");
    assert!(e["error"].as_str().unwrap().contains("values"), "{e}");
    let peak = p.peak_mb();
    eprintln!("opcodes: base {base:.0} MB, peak {peak:.0} MB");
    assert!(peak < base + 200.0, "peak RSS {peak} MB from {base} MB for a 20 MB upload");
    assert_alive_and_same(&mut p, &before);
}

/// Depth: 5000 width-1 layers are refused at `--max-layers` before any backend is built; a
/// 1024-layer policy under `--max-layers 1024` runs on the candle backend (recursive backward)
/// without overflowing a worker's stack.
#[test]
fn deep_networks_are_refused_or_fit_the_stack() {
    let (mut p, before) = paper_server(&["--max-layers", "1024"]);
    let e = upload(&p.server, "deep", &policy_bytes(&deep_policy(5000))).error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_layers", "{e}");
    let a = upload(&p.server, "deep", &policy_bytes(&deep_policy(1024)));
    assert_eq!(a.status, 201, "{}", a.text);
    let a = post_json(
        &p.server,
        "/v1/attack",
        &json!({"policy": "deep", "observations": [[0.3], [-0.2]], "attack": "dapgd", "iterations": 3, "backend": "candle"}),
    );
    assert_eq!(a.status, 200, "{}", a.text);
    assert_alive_and_same(&mut p, &before);
    // The default is 64.
    let (mut q, before) = paper_server(&[]);
    let e = upload(&q.server, "deep", &policy_bytes(&deep_policy(65))).error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_layers");
    assert_eq!(upload(&q.server, "ok", &policy_bytes(&deep_policy(64))).status, 201);
    assert_alive_and_same(&mut q, &before);
    // The flag itself is bounded.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack")).args(["serve", "--port", "0", "--max-layers", "5000"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--max-layers"));
}

/// Scratch memory: a 60→100000→2 policy answers 1024- and 4096-row `/v1/act` requests in
/// blocks, so the peak stays far below rows × width, and deleting it gives the memory back.
#[test]
fn scratch_memory_is_bounded_and_returned() {
    let (mut p, before) = paper_server(&["--max-policy-params", "8388608"]);
    let wide = init_policy(&InitSpec { seed: 9, ..common::spec(60, &[100_000], 2) });
    let base = p.rss_mb();
    assert_eq!(upload(&p.server, "wide", &policy_bytes(&wide)).status, 201);
    let loaded = p.rss_mb();
    for n in [1024, 4096] {
        let a = post_json(&p.server, "/v1/act", &json!({"policy": "wide", "observations": rows(n, 60, 2)}));
        assert_eq!(a.status, 200, "{}", a.text);
        assert_eq!(a.json()["actions"].as_array().unwrap().len(), n);
    }
    let peak = p.peak_mb();
    eprintln!("scratch: base {base:.0} MB, loaded {loaded:.0} MB, peak {peak:.0} MB, after {:.0} MB", p.rss_mb());
    // Before: 900 MB resident after 1024 rows; 4096 rows aborted on a 3.3 GB allocation.
    assert!(peak < loaded + 400.0, "peak {peak} MB with the policy loaded at {loaded} MB (base {base} MB)");
    let after_requests = p.rss_mb();
    assert!(after_requests < loaded + 150.0, "scratch kept: {after_requests} MB vs {loaded} MB loaded");
    assert_eq!(crate::http::delete(&p.server, "/v1/policies/wide", &auth()).status, 204);
    assert_alive_and_same(&mut p, &before);
    let after_delete = p.rss_mb();
    eprintln!("scratch: after DELETE {after_delete:.0} MB");
    assert!(after_delete < base + 0.5 * (loaded - base) + 30.0, "DELETE gave back too little: {after_delete} MB (base {base}, loaded {loaded})");
}

/// Non-finite parameters and an absurd log_std are refused (422 naming the part), in `.pt`
/// and safetensors files alike, and `/ready` stays 200.
#[test]
fn non_finite_parameters_are_refused() {
    let (mut p, before) = paper_server(&[]);
    let cases: Vec<(&str, f32, &str)> = vec![
        ("pi.log_std", f32::NAN, "log_std"),
        ("pi.log_std", f32::INFINITY, "log_std"),
        ("pi.log_std", 100.0, "log_std"),
        ("pi.log_std", -25.0, "log_std"),
        ("obs_normalizer._mean", f32::NAN, "normalizer mean"),
        ("obs_normalizer._std", f32::INFINITY, "normalizer std"),
        ("pi.mean.0.weight", f32::NEG_INFINITY, "layer 0"),
    ];
    for (tensor, value, needle) in cases {
        let zip = torch_zip(&omnisafe_groups(|name, v| {
            if name == tensor {
                v[0] = value;
            }
        }));
        let e = upload(&p.server, "bad", &zip).error(422, "policy_format");
        assert!(e["error"].as_str().unwrap().contains(needle), "{tensor} = {value}: {e}");
    }
    // The same file unedited loads: the refusals are about the values.
    assert_eq!(upload(&p.server, "good", &torch_zip(&omnisafe_groups(|_, _| {}))).status, 201);
    // A state-dependent head (safetensors) with a NaN bias.
    let mut sd = init_policy(&InitSpec { state_dependent_std: true, ..common::spec(7, &[16], 3) });
    if let rlattack::engine::model::Head::Gaussian { log_std: rlattack::engine::model::LogStd::StateDependent { head: d, .. }, .. } = &mut sd.head {
        d.bias[1] = f32::NAN;
    }
    let bytes = rlattack::engine::loader::to_safetensors(&sd, &Default::default()).unwrap();
    let e = upload(&p.server, "bad", &bytes).error(422, "policy_format");
    assert!(e["error"].as_str().unwrap().contains("log_std head"), "{e}");
    assert_eq!(get(&p.server, "/ready").status, 200);
    assert_alive_and_same(&mut p, &before);
}

/// What uploads may hold: `--max-policies` counts policies (a replacement is not a new one),
/// `--max-policy-memory` their estimated resident bytes (padding included: a [1, 4M] layer is
/// refused on its declared shape, before it is read).
#[test]
fn policy_count_and_memory_are_capped() {
    let (mut p, before) = paper_server(&["--max-policies", "2", "--max-policy-memory", "300000000"]);
    let small = common::paper_policy();
    assert_eq!(upload(&p.server, "second", &policy_bytes(&small)).status, 201);
    let e = upload(&p.server, "third", &policy_bytes(&small)).error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_policies");
    assert_eq!(upload(&p.server, "second", &policy_bytes(&small)).status, 200, "replacing is not adding");

    // [1, 4M]: 16 MB on disk, ~540 MB once padded to 16 lanes.
    let flat = init_policy(&InitSpec { seed: 4, ..common::spec(4 << 20, &[], 1) });
    let bytes = policy_bytes(&flat);
    let base = p.rss_mb();
    let e = upload(&p.server, "second", &bytes).error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_policy_memory", "{e}");
    assert!(p.peak_mb() < base + 150.0, "refused before the padded copies were made: peak {} MB from {base} MB", p.peak_mb());
    let info = get(&p.server, "/info").json();
    assert_eq!(info["limits"]["max_policies"], 2);
    assert!(info["limits"]["policy_memory_used"].as_u64().unwrap() > 0);
    assert_alive_and_same(&mut p, &before);
}
