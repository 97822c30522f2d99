//! Every loader path: OmniSafe `.pt` (nested and flat), SB3 `policy.pth` (continuous and
//! discrete), rlattack safetensors (with and without metadata), uploads from bytes, and the error
//! for each wrong name, shape, dtype and metadata value.

use crate::common;
use rlattack::engine::loader::{load_policy_bytes, load_policy_file, load_safetensors, to_safetensors};
use rlattack::engine::model::*;
use rlattack::engine::LoadedPolicy;
use rlattack::Error;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::Mutex;

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------

/// Serialises the tests that stage PyTorch zips through `load_policy_bytes`, so the count of
/// `rlattack-upload-*` files in the temp dir is not disturbed by a concurrent test.
static UPLOADS: Mutex<()> = Mutex::new(());

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

/// A tensor of a fixture's `.json` companion.
#[derive(Clone, Debug)]
struct JTensor {
    shape: Vec<usize>,
    values: Vec<f64>,
}

fn fixture_json(name: &str) -> HashMap<String, JTensor> {
    let text = std::fs::read_to_string(fixture(&format!("{name}.json"))).expect("fixture json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("valid json");
    let mut out = HashMap::new();
    for (k, t) in v["tensors"].as_object().expect("tensors object") {
        let shape = t["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
        let values = t["values"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        out.insert(k.clone(), JTensor { shape, values });
    }
    out
}

/// The JSON values are exact float32 values; compare the loaded f32 with them bit for bit.
fn assert_exact(what: &str, got: &[f32], want: &JTensor) {
    assert_eq!(got.len(), want.values.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(&want.values).enumerate() {
        assert_eq!(*g, *w as f32, "{what}[{i}]: loaded {g} but the fixture holds {w}");
    }
}

fn assert_dense_eq(what: &str, got: &Dense, w: &JTensor, b: &JTensor) {
    assert_eq!(w.shape.len(), 2, "{what}: fixture weight is 2-D");
    assert_eq!((got.out_dim, got.in_dim), (w.shape[0], w.shape[1]), "{what}: dims");
    assert_exact(&format!("{what}.weight"), &got.weight, w);
    assert_exact(&format!("{what}.bias"), &got.bias, b);
}

/// An f64 layer `(out, in, W row-major, b)` taken from the fixture JSON.
struct RefLayer {
    out: usize,
    inp: usize,
    w: Vec<f64>,
    b: Vec<f64>,
}

fn ref_layer(j: &HashMap<String, JTensor>, prefix: &str) -> RefLayer {
    let w = &j[&format!("{prefix}weight")];
    let b = &j[&format!("{prefix}bias")];
    RefLayer { out: w.shape[0], inp: w.shape[1], w: w.values.clone(), b: b.values.clone() }
}

/// Independent f64 forward: optional normalizer `clamp((x - mean)/std, ±clip)`, then Linear
/// layers with tanh between them (not after the last).
fn ref_forward(layers: &[RefLayer], norm: Option<(&[f64], &[f64], f64)>, x: &[f64]) -> Vec<f64> {
    let mut h: Vec<f64> = match norm {
        Some((mean, std, clip)) => x.iter().enumerate().map(|(i, v)| ((v - mean[i]) / std[i]).clamp(-clip, clip)).collect(),
        None => x.to_vec(),
    };
    for (li, l) in layers.iter().enumerate() {
        assert_eq!(h.len(), l.inp);
        let mut y: Vec<f64> = (0..l.out).map(|o| l.b[o] + (0..l.inp).map(|i| l.w[o * l.inp + i] * h[i]).sum::<f64>()).collect();
        if li + 1 < layers.len() {
            y.iter_mut().for_each(|v| *v = v.tanh());
        }
        h = y;
    }
    h
}

/// Runs both backends' forward on `obs` and checks the primary output against `want` (per row).
fn check_forward(model: &PolicyModel, obs: &[Vec<f64>], want: &[Vec<f64>], want_log_std: Option<&[f64]>) {
    let policy = LoadedPolicy::new(model.clone()).expect("policy builds");
    let d = model.obs_dim();
    let flat: Vec<f32> = obs.iter().flat_map(|r| r.iter().map(|v| *v as f32)).collect();
    assert_eq!(flat.len(), obs.len() * d);
    let nets: [(&str, &dyn DifferentiablePolicy); 2] = [("fused", policy.fused()), ("candle", policy.candle())];
    for (name, net) in nets {
        let out = net.forward(&flat, obs.len()).expect("forward");
        assert_eq!(out.rows, obs.len());
        assert_eq!(out.act_dim, model.act_dim());
        for (r, w) in want.iter().enumerate() {
            let got = out.row_primary(r);
            assert_eq!(got.len(), w.len());
            for (k, (g, e)) in got.iter().zip(w).enumerate() {
                assert!((*g as f64 - e).abs() <= 1e-5, "{name} row {r} output {k}: {g} vs independent {e}");
            }
            match want_log_std {
                Some(ls) => {
                    let got = out.row_log_std(r);
                    assert_eq!(got.len(), ls.len(), "{name}: log_std row length");
                    for (g, e) in got.iter().zip(ls) {
                        assert!((*g as f64 - e).abs() <= 1e-6, "{name} row {r} log_std {g} vs {e}");
                    }
                }
                None => assert!(out.row_log_std(r).is_empty(), "{name}: categorical has no log_std"),
            }
        }
    }
}

/// Observations that exercise the normalizer clip too (large magnitudes).
fn test_observations(d: usize) -> Vec<Vec<f64>> {
    let mut rows: Vec<Vec<f64>> = common::observations(4, d, 11).chunks(d).map(|c| c.iter().map(|v| *v as f64).collect()).collect();
    rows.push(vec![0.0; d]);
    rows.push((0..d).map(|i| if i % 2 == 0 { 10.0 } else { -12.5 }).collect());
    rows.push((0..d).map(|i| 0.3 * i as f64 - 0.7).collect());
    rows
}

fn assert_policy_format(err: &Error, needles: &[&str]) {
    assert!(matches!(err, Error::PolicyFormat { .. }), "expected a PolicyFormat error, got {err:?}");
    let msg = err.to_string();
    assert!(!msg.contains('\n'), "error message has a newline: {msg:?}");
    let lower = msg.to_lowercase();
    assert!(!lower.contains("backtrace"), "error message carries a backtrace: {msg:?}");
    for n in needles {
        assert!(msg.contains(n), "error message {msg:?} should contain {n:?}");
    }
}

/// A safetensors file from `(name, shape)` entries with deterministic F32 values.
fn st_file(entries: &[(&str, &[usize])], meta: Option<&[(&str, &str)]>) -> Vec<u8> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let blobs: Vec<(String, Vec<usize>, Vec<u8>)> = entries
        .iter()
        .enumerate()
        .map(|(j, (name, shape))| {
            let n: usize = shape.iter().product();
            let bytes = (0..n)
                .flat_map(|k| {
                    // Positive for std-like tensors, small elsewhere.
                    let v = if name.ends_with("std") { 0.5 + 0.1 * k as f32 } else { 0.2 * ((0.7 * k as f32) + 1.3 * j as f32).sin() };
                    v.to_le_bytes()
                })
                .collect();
            (name.to_string(), shape.to_vec(), bytes)
        })
        .collect();
    let views: Vec<(String, TensorView)> = blobs.iter().map(|(n, s, b)| (n.clone(), TensorView::new(Dtype::F32, s.clone(), b).unwrap())).collect();
    let meta = meta.map(|m| m.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect::<HashMap<_, _>>());
    safetensors::serialize(views, meta).expect("serialize")
}

/// A valid 4 → 3 → 2 gaussian policy's tensors.
const BASE: [(&str, &[usize]); 5] =
    [("mean.0.weight", &[3, 4]), ("mean.0.bias", &[3]), ("mean.2.weight", &[2, 3]), ("mean.2.bias", &[2]), ("log_std", &[2])];

fn base_with(replace: &[(&str, &'static [usize])], drop: &[&str], add: &[(&'static str, &'static [usize])]) -> Vec<(&'static str, &'static [usize])> {
    let mut v: Vec<(&str, &[usize])> = BASE.iter().filter(|(n, _)| !drop.contains(n)).cloned().collect();
    for (name, shape) in replace {
        let e = v.iter_mut().find(|(n, _)| *n == *name).expect("replaced tensor exists");
        e.1 = shape;
    }
    v.extend_from_slice(add);
    v
}

fn load_err(bytes: &[u8]) -> Error {
    match load_safetensors(bytes) {
        Ok(m) => panic!("expected an error, got a model: {:?}", m.provenance),
        Err(e) => e,
    }
}

fn upload_files() -> usize {
    let prefix = format!("rlattack-upload-{}-", std::process::id());
    std::fs::read_dir(std::env::temp_dir())
        .expect("temp dir readable")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .count()
}

// ---------------------------------------------------------------------------------------------
// PyTorch checkpoints
// ---------------------------------------------------------------------------------------------

#[test]
fn omnisafe_nested_checkpoint_loads_exactly() {
    let j = fixture_json("omnisafe_actor.pt");
    let m = load_policy_file(&fixture("omnisafe_actor.pt")).expect("omnisafe checkpoint loads");
    assert_eq!(m.provenance.source_format, "omnisafe-pt");
    assert_eq!(m.activation, Activation::Tanh);
    assert_eq!((m.obs_dim(), m.hidden_sizes(), m.act_dim()), (5, vec![8, 8], 2));
    assert_eq!(m.layers.len(), 3);
    for (i, idx) in [0, 2, 4].iter().enumerate() {
        assert_dense_eq(&format!("mean.{idx}"), &m.layers[i], &j[&format!("pi/mean.{idx}.weight")], &j[&format!("pi/mean.{idx}.bias")]);
    }
    match &m.head {
        Head::Gaussian { log_std: LogStd::StateIndependent(v), squash, action_bounds } => {
            assert_exact("log_std", v, &j["pi/log_std"]);
            assert!(!squash);
            assert!(action_bounds.is_none());
        }
        other => panic!("expected a state-independent gaussian head, got {other:?}"),
    }
    let n = m.normalizer.as_ref().expect("normalizer loaded");
    assert_exact("normalizer mean", &n.mean, &j["obs_normalizer/_mean"]);
    assert_exact("normalizer std", &n.std, &j["obs_normalizer/_std"]);
    assert_eq!(n.clip, Some(5.0));
    // _var and _sumsq are not the std: make sure the right tensor was taken.
    assert_ne!(j["obs_normalizer/_std"].values, j["obs_normalizer/_var"].values);

    let layers: Vec<RefLayer> = [0, 2, 4].iter().map(|i| ref_layer(&j, &format!("pi/mean.{i}."))).collect();
    let mean = &j["obs_normalizer/_mean"].values;
    let std = &j["obs_normalizer/_std"].values;
    let obs = test_observations(5);
    let want: Vec<Vec<f64>> = obs.iter().map(|x| ref_forward(&layers, Some((mean.as_slice(), std.as_slice(), 5.0)), x)).collect();
    // The clip matters for the large rows: without it the output would differ.
    let unclipped = ref_forward(&layers, Some((mean.as_slice(), std.as_slice(), f64::INFINITY)), &obs[5]);
    assert!(unclipped.iter().zip(&want[5]).any(|(a, b)| (a - b).abs() > 1e-4), "test row 5 must exercise the clip");
    check_forward(&m, &obs, &want, Some(j["pi/log_std"].values.as_slice()));
}

#[test]
fn omnisafe_flat_state_dict_loads_without_normalizer() {
    let nested = fixture_json("omnisafe_actor.pt");
    let own = fixture_json("omnisafe_state_dict.pt");
    let m = load_policy_file(&fixture("omnisafe_state_dict.pt")).expect("flat state dict loads");
    assert_eq!(m.provenance.source_format, "omnisafe-pt");
    assert!(m.normalizer.is_none());
    assert_eq!((m.obs_dim(), m.hidden_sizes(), m.act_dim()), (5, vec![8, 8], 2));
    for (i, idx) in [0, 2, 4].iter().enumerate() {
        let (w, b) = (format!("mean.{idx}.weight"), format!("mean.{idx}.bias"));
        assert_dense_eq(&format!("mean.{idx}"), &m.layers[i], &nested[&format!("pi/{w}")], &nested[&format!("pi/{b}")]);
        assert_dense_eq(&format!("mean.{idx} (own json)"), &m.layers[i], &own[&w], &own[&b]);
    }
    match &m.head {
        Head::Gaussian { log_std: LogStd::StateIndependent(v), .. } => assert_exact("log_std", v, &nested["pi/log_std"]),
        other => panic!("expected a gaussian head, got {other:?}"),
    }
    let with_norm = load_policy_file(&fixture("omnisafe_actor.pt")).unwrap();
    assert_eq!(m.layers, with_norm.layers);
    assert_eq!(m.head, with_norm.head);

    let layers: Vec<RefLayer> = [0, 2, 4].iter().map(|i| ref_layer(&own, &format!("mean.{i}."))).collect();
    let obs = test_observations(5);
    let want: Vec<Vec<f64>> = obs.iter().map(|x| ref_forward(&layers, None, x)).collect();
    check_forward(&m, &obs, &want, Some(own["log_std"].values.as_slice()));
}

#[test]
fn sb3_continuous_policy_uses_policy_net_and_action_net() {
    let j = fixture_json("sb3_ppo_policy.pth");
    let m = load_policy_file(&fixture("sb3_ppo_policy.pth")).expect("sb3 policy loads");
    assert_eq!(m.provenance.source_format, "sb3-pth");
    assert_eq!(m.kind(), DistKind::Gaussian);
    assert_eq!(m.activation, Activation::Tanh);
    assert!(m.normalizer.is_none());
    assert_eq!((m.obs_dim(), m.hidden_sizes(), m.act_dim()), (5, vec![8, 8], 2));
    assert_eq!(m.layers.len(), 3, "policy_net.0, policy_net.2, action_net; the value net is not part of it");
    assert_dense_eq("policy_net.0", &m.layers[0], &j["mlp_extractor.policy_net.0.weight"], &j["mlp_extractor.policy_net.0.bias"]);
    assert_dense_eq("policy_net.2", &m.layers[1], &j["mlp_extractor.policy_net.2.weight"], &j["mlp_extractor.policy_net.2.bias"]);
    assert_dense_eq("action_net", &m.layers[2], &j["action_net.weight"], &j["action_net.bias"]);
    // The value network has the same shapes but other values: it must not have been taken.
    let vw: Vec<f32> = j["mlp_extractor.value_net.0.weight"].values.iter().map(|v| *v as f32).collect();
    assert_ne!(m.layers[0].weight, vw);
    match &m.head {
        Head::Gaussian { log_std: LogStd::StateIndependent(v), squash: false, action_bounds: None } => assert_exact("log_std", v, &j["log_std"]),
        other => panic!("expected a plain state-independent gaussian head, got {other:?}"),
    }
    let layers = vec![ref_layer(&j, "mlp_extractor.policy_net.0."), ref_layer(&j, "mlp_extractor.policy_net.2."), ref_layer(&j, "action_net.")];
    let obs = test_observations(5);
    let want: Vec<Vec<f64>> = obs.iter().map(|x| ref_forward(&layers, None, x)).collect();
    check_forward(&m, &obs, &want, Some(j["log_std"].values.as_slice()));
}

#[test]
fn sb3_discrete_policy_is_categorical() {
    let j = fixture_json("sb3_ppo_discrete.pth");
    let m = load_policy_file(&fixture("sb3_ppo_discrete.pth")).expect("sb3 discrete policy loads");
    assert_eq!(m.provenance.source_format, "sb3-pth");
    assert_eq!(m.kind(), DistKind::Categorical);
    assert!(matches!(m.head, Head::Categorical));
    assert_eq!(m.act_dim(), 3);
    assert_eq!((m.obs_dim(), m.hidden_sizes()), (5, vec![8, 8]));
    assert_dense_eq("action_net", &m.layers[2], &j["action_net.weight"], &j["action_net.bias"]);
    let layers = vec![ref_layer(&j, "mlp_extractor.policy_net.0."), ref_layer(&j, "mlp_extractor.policy_net.2."), ref_layer(&j, "action_net.")];
    let obs = test_observations(5);
    let want: Vec<Vec<f64>> = obs.iter().map(|x| ref_forward(&layers, None, x)).collect();
    check_forward(&m, &obs, &want, None);
}

#[test]
fn broken_shape_names_the_tensor_and_both_shapes() {
    let j = fixture_json("broken_shape.pt");
    assert_eq!(j["pi/mean.2.weight"].shape, vec![8, 7]);
    let err = load_policy_file(&fixture("broken_shape.pt")).expect_err("broken shape is rejected");
    assert_policy_format(&err, &["mean.2.weight", "[8, 7]", "[8, 8]"]);
    // Same through the upload path.
    let _g = UPLOADS.lock().unwrap_or_else(|e| e.into_inner());
    let bytes = std::fs::read(fixture("broken_shape.pt")).unwrap();
    let err2 = load_policy_bytes(&bytes).expect_err("broken shape is rejected from bytes");
    assert_eq!(err, err2);
}

// ---------------------------------------------------------------------------------------------
// safetensors
// ---------------------------------------------------------------------------------------------

#[test]
fn safetensors_round_trip_every_architecture() {
    let mut failures = Vec::new();
    for (name, model) in common::architectures() {
        let mut extra = BTreeMap::new();
        extra.insert("task".to_string(), "SafetyPointGoal1-v0".to_string());
        extra.insert("algorithm".to_string(), "TRPO".to_string());
        let bytes = match to_safetensors(&model, &extra) {
            Ok(b) => b,
            Err(e) => {
                failures.push(format!("{name}: to_safetensors failed: {e}"));
                continue;
            }
        };
        let back = match load_safetensors(&bytes) {
            Ok(m) => m,
            Err(e) => {
                failures.push(format!("{name}: load_safetensors failed: {e}"));
                continue;
            }
        };
        if back.layers != model.layers {
            failures.push(format!("{name}: layers differ"));
        }
        if back.head != model.head {
            failures.push(format!("{name}: head differs: {:?} vs {:?}", back.head, model.head));
        }
        if back.normalizer != model.normalizer {
            failures.push(format!("{name}: normalizer differs: loaded {:?}, wrote {:?}", back.normalizer, model.normalizer));
        }
        if back.activation != model.activation {
            failures.push(format!("{name}: activation differs"));
        }
        if back.provenance.source_format != "rlattack-safetensors" {
            failures.push(format!("{name}: source_format {}", back.provenance.source_format));
        }
        for (k, v) in &extra {
            if back.provenance.metadata.get(k) != Some(v) {
                failures.push(format!("{name}: metadata {k} = {:?}, wrote {v:?}", back.provenance.metadata.get(k)));
            }
        }
        // Through the bytes entry point too (not a zip: no staging).
        match load_policy_bytes(&bytes) {
            Ok(m) if m == back => {}
            Ok(_) => failures.push(format!("{name}: load_policy_bytes differs from load_safetensors")),
            Err(e) => failures.push(format!("{name}: load_policy_bytes failed: {e}")),
        }
    }
    assert!(failures.is_empty(), "safetensors round trip failures:\n{}", failures.join("\n"));
}

#[test]
fn safetensors_round_trip_keeps_a_normalizer() {
    // Kept separate from the loop above so this one property has its own name in the report.
    let (_, model) = common::architectures().into_iter().find(|(n, _)| *n == "normalizer").unwrap();
    assert!(model.normalizer.is_some());
    let bytes = to_safetensors(&model, &BTreeMap::new()).unwrap();
    let back = load_safetensors(&bytes).expect("loads");
    assert_eq!(back.normalizer, model.normalizer, "the normalizer written by to_safetensors must load back");
}

/// A pickle (an SB3 `vec_normalize.pkl`) is named for what it is; a safetensors file whose header
/// length starts with the same two bytes (0x80 0x03: 896 bytes) still loads.
#[test]
fn a_pickle_is_told_apart_from_a_safetensors_file_with_the_same_first_bytes() {
    let err = load_policy_bytes(&std::fs::read(fixture("sb3/vecnormalize.pkl")).unwrap()).unwrap_err();
    assert_policy_format(&err, &["a Python pickle, not a policy file", "normalizer"]);
    let (_, model) = common::architectures().into_iter().find(|(n, _)| *n == "normalizer").unwrap();
    let bytes = to_safetensors(&model, &BTreeMap::new()).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    assert!(n < 896, "the header fits in 896 bytes ({n})");
    // The format allows the header to be padded with spaces.
    let mut padded = 896u64.to_le_bytes().to_vec();
    padded.extend_from_slice(&bytes[8..8 + n]);
    padded.resize(8 + 896, b' ');
    padded.extend_from_slice(&bytes[8 + n..]);
    assert_eq!(&padded[..2], &[0x80, 0x03]);
    assert_eq!(load_policy_bytes(&padded).expect("a safetensors file, not a pickle").normalizer, model.normalizer);
}

#[test]
fn safetensors_without_metadata_infers_the_head() {
    let gaussian = st_file(&BASE, None);
    let m = load_safetensors(&gaussian).expect("metadata-free gaussian loads");
    assert_eq!(m.provenance.source_format, "safetensors");
    assert_eq!(m.kind(), DistKind::Gaussian);
    assert_eq!(m.activation, Activation::Tanh);
    assert!(!m.squash() && !m.state_dependent_std() && m.action_bounds().is_none());
    assert!(m.normalizer.is_none());
    assert_eq!((m.obs_dim(), m.hidden_sizes(), m.act_dim()), (4, vec![3], 2));
    assert!(m.provenance.metadata.is_empty());

    let cat = st_file(&base_with(&[], &["log_std"], &[]), None);
    let m = load_safetensors(&cat).expect("metadata-free categorical loads");
    assert_eq!(m.kind(), DistKind::Categorical);
    assert_eq!(m.act_dim(), 2);

    // A state-dependent head by name alone.
    let sd = st_file(&base_with(&[], &["log_std"], &[("log_std.weight", &[2, 3]), ("log_std.bias", &[2])]), None);
    let m = load_safetensors(&sd).expect("state-dependent head loads");
    assert!(m.state_dependent_std());
}

#[test]
fn safetensors_errors_name_the_tensor_or_rule() {
    // Missing bias.
    let e = load_err(&st_file(&base_with(&[], &["mean.0.bias"], &[]), None));
    assert_policy_format(&e, &["mean.0.bias"]);

    // Wrong input size of the second layer: names it, its shape and the expected one.
    let e = load_err(&st_file(&base_with(&[("mean.2.weight", &[2, 4])], &[], &[]), None));
    assert_policy_format(&e, &["mean.2.weight", "[2, 4]", "[2, 3]"]);

    // log_std of the wrong length.
    let e = load_err(&st_file(&base_with(&[("log_std", &[3])], &[], &[]), None));
    assert_policy_format(&e, &["log_std", "[3]", "[2]"]);

    // State-dependent head with the bias missing.
    let e = load_err(&st_file(&base_with(&[], &["log_std"], &[("log_std.weight", &[2, 3])]), None));
    assert_policy_format(&e, &["log_std.bias"]);

    // Metadata: wrong format, unknown activation, categorical with log_std, half the bounds.
    let e = load_err(&st_file(&BASE, Some(&[("format", "something-else")])));
    assert_policy_format(&e, &["format", "something-else"]);
    let e = load_err(&st_file(&BASE, Some(&[("activation", "gelu")])));
    assert_policy_format(&e, &["activation", "gelu"]);
    let e = load_err(&st_file(&BASE, Some(&[("distribution", "categorical")])));
    assert_policy_format(&e, &["categorical", "log_std"]);
    let e = load_err(&st_file(&BASE, Some(&[("action_low", "[-1, -1]")])));
    assert_policy_format(&e, &["action_low", "action_high"]);
    let e = load_err(&st_file(&BASE, Some(&[("distribution", "beta")])));
    assert_policy_format(&e, &["distribution", "beta"]);
    let e = load_err(&st_file(&BASE, Some(&[("squash", "yes")])));
    assert_policy_format(&e, &["squash"]);

    // An unexpected name under the mean prefix.
    let e = load_err(&st_file(&base_with(&[], &[], &[("mean.out.weight", &[2, 3])]), None));
    assert_policy_format(&e, &["mean.out.weight"]);

    // An F16 tensor: the dtype is named.
    {
        use safetensors::tensor::TensorView;
        use safetensors::Dtype;
        let f32_bytes: Vec<u8> = vec![0u8; 12 * 4];
        let b0: Vec<u8> = vec![0u8; 3 * 4];
        let f16_bytes: Vec<u8> = vec![0u8; 6 * 2];
        let b2: Vec<u8> = vec![0u8; 2 * 4];
        let views = vec![
            ("mean.0.weight".to_string(), TensorView::new(Dtype::F32, vec![3, 4], &f32_bytes).unwrap()),
            ("mean.0.bias".to_string(), TensorView::new(Dtype::F32, vec![3], &b0).unwrap()),
            ("mean.2.weight".to_string(), TensorView::new(Dtype::F16, vec![2, 3], &f16_bytes).unwrap()),
            ("mean.2.bias".to_string(), TensorView::new(Dtype::F32, vec![2], &b2).unwrap()),
        ];
        let bytes = safetensors::serialize(views, None).unwrap();
        let e = load_err(&bytes);
        assert_policy_format(&e, &["F16", "mean.2.weight"]);
    }

    // Garbage: neither safetensors nor a zip.
    let garbage: Vec<u8> = (0..200u32).map(|i| (i * 37 % 251) as u8).collect();
    let e = load_err(&garbage);
    assert_policy_format(&e, &[]);
    let e = load_policy_bytes(&garbage).expect_err("garbage is rejected");
    assert_policy_format(&e, &[]);
    let e = load_policy_bytes(b"").expect_err("empty input is rejected");
    assert_policy_format(&e, &[]);
}

#[test]
fn safetensors_normalizer_needs_both_tensors() {
    let e = load_err(&st_file(&base_with(&[], &[], &[("obs_normalizer._mean", &[4])]), None));
    assert_policy_format(&e, &["obs_normalizer._std"]);
    let e = load_err(&st_file(&base_with(&[], &[], &[("obs_normalizer._std", &[4])]), None));
    assert_policy_format(&e, &["obs_normalizer._mean"]);
}

#[test]
fn safetensors_normalizer_by_omnisafe_names_loads() {
    let bytes = st_file(&base_with(&[], &[], &[("obs_normalizer._mean", &[4]), ("obs_normalizer._std", &[4])]), Some(&[("obs_clip", "5")]));
    let m = load_safetensors(&bytes).expect("loads");
    let n = m.normalizer.expect("the obs_normalizer._mean/_std tensors become the normalizer");
    assert_eq!(n.std.len(), 4);
    for (k, s) in n.std.iter().enumerate() {
        assert!((s - (0.5 + 0.1 * k as f32)).abs() < 1e-6, "std[{k}] = {s}");
    }
    assert_eq!(n.clip, Some(5.0));
}

// ---------------------------------------------------------------------------------------------
// Zips and uploads
// ---------------------------------------------------------------------------------------------

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// A minimal stored (uncompressed) zip archive.
pub(crate) fn zip_stored(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in entries {
        let offset = out.len() as u32;
        let crc = crc32(data);
        let mut common = Vec::new();
        common.extend_from_slice(&20u16.to_le_bytes()); // version needed
        common.extend_from_slice(&0u16.to_le_bytes()); // flags
        common.extend_from_slice(&0u16.to_le_bytes()); // stored
        common.extend_from_slice(&0u16.to_le_bytes()); // time
        common.extend_from_slice(&0x21u16.to_le_bytes()); // date 1980-01-01
        common.extend_from_slice(&crc.to_le_bytes());
        common.extend_from_slice(&(data.len() as u32).to_le_bytes());
        common.extend_from_slice(&(data.len() as u32).to_le_bytes());
        common.extend_from_slice(&(name.len() as u16).to_le_bytes());
        common.extend_from_slice(&0u16.to_le_bytes()); // extra
        out.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        out.extend_from_slice(&common);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        central.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        central.extend_from_slice(&20u16.to_le_bytes()); // made by
        central.extend_from_slice(&common);
        central.extend_from_slice(&0u16.to_le_bytes()); // comment
        central.extend_from_slice(&0u16.to_le_bytes()); // disk
        central.extend_from_slice(&0u16.to_le_bytes()); // internal attrs
        central.extend_from_slice(&0u32.to_le_bytes()); // external attrs
        central.extend_from_slice(&offset.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
    }
    let cd_offset = out.len() as u32;
    out.extend_from_slice(&central);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&(central.len() as u32).to_le_bytes());
    out.extend_from_slice(&cd_offset.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out
}

pub(crate) fn binunicode(out: &mut Vec<u8>, s: &str) {
    out.push(b'X');
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// A torch.save-style pickle of `{"foo.weight": FloatTensor of shape [2]}` (storage key "0").
fn pickle_one_tensor() -> Vec<u8> {
    let mut p = vec![0x80, 0x02, b'}', b'('];
    binunicode(&mut p, "foo.weight");
    p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n");
    p.push(b'('); // args
    p.push(b'('); // persistent id
    binunicode(&mut p, "storage");
    p.extend_from_slice(b"ctorch\nFloatStorage\n");
    binunicode(&mut p, "0");
    binunicode(&mut p, "cpu");
    p.extend_from_slice(&[b'K', 2, b't', b'Q']);
    p.extend_from_slice(&[b'K', 0]); // offset
    p.extend_from_slice(&[b'K', 2, 0x85]); // size (2,)
    p.extend_from_slice(&[b'K', 1, 0x85]); // stride (1,)
    p.push(0x89); // requires_grad False
    p.extend_from_slice(b"ccollections\nOrderedDict\n");
    p.extend_from_slice(b")R");
    p.extend_from_slice(b"tRu.");
    p
}

#[test]
fn zip_without_recognised_tensors_is_a_format_error() {
    let _g = UPLOADS.lock().unwrap_or_else(|e| e.into_inner());
    let before = upload_files();

    let data: Vec<u8> = [1.0f32, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
    let pkl = pickle_one_tensor();
    let zip = zip_stored(&[("archive/data.pkl", &pkl), ("archive/byteorder", b"little"), ("archive/data/0", &data), ("archive/version", b"3\n")]);
    let e = load_policy_bytes(&zip).expect_err("a checkpoint without actor tensors is rejected");
    assert_policy_format(&e, &["foo.weight"]);

    // An empty state dict.
    let empty = zip_stored(&[("archive/data.pkl", &[0x80, 0x02, b'}', b'.']), ("archive/version", b"3\n")]);
    let e = load_policy_bytes(&empty).expect_err("an empty checkpoint is rejected");
    assert_policy_format(&e, &[]);

    // A zip magic followed by garbage: candle's reader fails, the message stays one line.
    let mut fake = b"PK\x03\x04".to_vec();
    fake.extend((0..300u32).map(|i| (i * 13 % 256) as u8));
    let e = load_policy_bytes(&fake).expect_err("a broken zip is rejected");
    assert_policy_format(&e, &[]);

    assert_eq!(upload_files(), before, "failed uploads must not leave staging files behind");
}

#[test]
fn load_policy_bytes_equals_load_policy_file_and_cleans_up() {
    let _g = UPLOADS.lock().unwrap_or_else(|e| e.into_inner());
    let before = upload_files();
    for name in ["omnisafe_actor.pt", "omnisafe_state_dict.pt", "sb3_ppo_policy.pth", "sb3_ppo_discrete.pth"] {
        let path = fixture(name);
        let from_file = load_policy_file(&path).expect("file loads");
        let bytes = std::fs::read(&path).unwrap();
        let from_bytes = load_policy_bytes(&bytes).expect("bytes load");
        assert_eq!(from_bytes, from_file, "{name}: load_policy_bytes must equal load_policy_file");
        assert_eq!(upload_files(), before, "{name}: load_policy_bytes left an rlattack-upload-* file behind");
    }
    // Safetensors through both entry points (via a file).
    let model = common::paper_policy();
    let bytes = to_safetensors(&model, &BTreeMap::new()).unwrap();
    let path = std::env::temp_dir().join(format!("rlattack-loaders-test-{}.safetensors", std::process::id()));
    std::fs::write(&path, &bytes).unwrap();
    let a = load_policy_file(&path);
    let _ = std::fs::remove_file(&path);
    assert_eq!(a.expect("safetensors file loads"), load_policy_bytes(&bytes).expect("safetensors bytes load"));
    // A missing file is a format error with one line.
    let e = load_policy_file(&std::env::temp_dir().join("rlattack-no-such-file-xyz.pt")).expect_err("missing file");
    assert_policy_format(&e, &["cannot read"]);
}
