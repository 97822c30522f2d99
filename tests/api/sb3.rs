//! Stable-Baselines3 files as users have them (`tests/fixtures/make_sb3.py` writes them without
//! PyTorch, with an independent numpy forward pass of each policy in `expected.json`): the
//! `model.save()` zip of PPO (tanh by default, ReLU recorded), A2C, PPO-Discrete and SAC, a bare
//! ReLU `policy.pth` (the activation is not recorded: marked, and overridable), `VecNormalize`
//! statistics (pickle protocols 4 and 5), what is refused and how, and OmniSafe's `config.json`.

use crate::http::{get, post_json, put, TestServer};
use rlattack::api::diagnostics::action_infos;
use rlattack::engine::loader::{load_policy_bytes, PolicyFile};
use rlattack::engine::model::{Activation, DifferentiablePolicy, DistKind, Head, LogStd, PolicyModel};
use rlattack::engine::read_vecnormalize;
use rlattack::engine::LoadedPolicy;
use serde_json::{json, Value};
use std::path::PathBuf;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sb3")
}

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(dir().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn expected() -> Value {
    serde_json::from_slice(&fixture("expected.json")).unwrap()
}

fn observations() -> Vec<f32> {
    expected()["observations"].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32)).collect()
}

fn rows_of(v: &Value) -> Vec<Vec<f64>> {
    v.as_array().unwrap().iter().map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()).collect()
}

fn close(what: &str, got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((*g as f64 - w).abs() <= tol, "{what}[{i}]: {g} vs numpy {w}");
    }
}

/// Both backends against the numpy forward pass: the distribution and the deterministic action.
#[allow(clippy::needless_range_loop)]
fn check_against_numpy(name: &str, model: PolicyModel, want: &Value) {
    let obs = observations();
    let rows = obs.len() / model.obs_dim();
    let policy = LoadedPolicy::new(model).unwrap();
    for (backend, net) in [("fused", policy.fused() as &dyn DifferentiablePolicy), ("candle", policy.candle() as &dyn DifferentiablePolicy)] {
        let d = net.forward(&obs, rows).unwrap();
        let infos = action_infos(policy.model(), &d);
        for r in 0..rows {
            let what = format!("{name} ({backend}) row {r}");
            match policy.model().kind() {
                DistKind::Gaussian => {
                    close(&format!("{what} mean"), d.row_primary(r), &rows_of(&want["mean"])[r], 1e-5);
                    close(&format!("{what} log_std"), d.row_log_std(r), &rows_of(&want["log_std"])[r], 1e-5);
                }
                DistKind::Categorical => {
                    close(&format!("{what} probabilities"), infos[r].probabilities.as_ref().unwrap(), &rows_of(&want["probabilities"])[r], 1e-6)
                }
            }
            close(&format!("{what} action"), &infos[r].action, &rows_of(&want["action"])[r], 1e-5);
        }
    }
}

#[test]
fn sb3_zips_load_and_match_numpy() {
    let e = expected();
    for (file, key, activation, kind) in [
        ("ppo_tanh.zip", "ppo_tanh", Activation::Tanh, DistKind::Gaussian),
        ("ppo_relu.zip", "ppo_relu", Activation::Relu, DistKind::Gaussian),
        ("a2c.zip", "a2c", Activation::Tanh, DistKind::Gaussian),
        ("ppo_discrete.zip", "ppo_discrete", Activation::Tanh, DistKind::Categorical),
        ("sac.zip", "sac", Activation::Relu, DistKind::Gaussian),
    ] {
        let m = load_policy_bytes(&fixture(file)).unwrap_or_else(|err| panic!("{file}: {err}"));
        assert_eq!(m.provenance.source_format, "sb3-zip", "{file}");
        assert_eq!(m.activation, activation, "{file}");
        assert!(m.provenance.activation_source.starts_with("recorded"), "{file}: {}", m.provenance.activation_source);
        assert_eq!(m.kind(), kind, "{file}");
        assert_eq!((m.obs_dim(), m.hidden_sizes()), (5, vec![8, 8]), "{file}: the value network is not part of the actor");
        check_against_numpy(file, m, &e[key]);
    }
    let ppo = load_policy_bytes(&fixture("ppo_tanh.zip")).unwrap();
    assert_eq!(ppo.action_bounds(), Some((&[-1.0f32, -2.0][..], &[1.0f32, 3.0][..])), "a Box action space gives the clip bounds");
    assert!(ppo.provenance.activation_source.contains("sets no activation_fn"), "{}", ppo.provenance.activation_source);
    let relu = load_policy_bytes(&fixture("ppo_relu.zip")).unwrap();
    assert!(relu.provenance.activation_source.contains("ReLU"), "{}", relu.provenance.activation_source);
    // SAC: squashed into the bounds, state-dependent std clamped to [-20, 2] as SB3 does.
    let sac = load_policy_bytes(&fixture("sac.zip")).unwrap();
    assert!(matches!(&sac.head, Head::Gaussian { log_std: LogStd::StateDependent { .. }, squash: true, action_bounds: Some(_) }));
    let ls = rows_of(&e["sac"]["log_std"]);
    assert!(ls.iter().flatten().any(|v| *v == 2.0) && ls.iter().flatten().any(|v| *v == -20.0), "the fixture exercises both clamps");
}

#[test]
fn sb3_zips_that_cannot_be_attacked_are_refused_with_the_reason() {
    for (file, needle) in [("td3.zip", "TD3"), ("ppo_gsde.zip", "gSDE"), ("ppo_image.zip", "[3, 8, 8]")] {
        let err = load_policy_bytes(&fixture(file)).expect_err(file).to_string();
        assert!(err.contains("not supported") && err.contains(needle), "{file}: {err}");
    }
    // A zip that is neither format lists what it holds.
    let other = crate::loaders::zip_stored(&[("weights.bin", b"abc"), ("notes.txt", b"hi")]);
    let err = load_policy_bytes(&other).unwrap_err().to_string();
    assert!(err.contains("model.save()") && err.contains("weights.bin, notes.txt"), "{err}");
}

#[test]
fn a_bare_relu_policy_pth_is_marked_assumed_and_can_be_overridden() {
    let bytes = fixture("ppo_relu_policy.pth");
    let m = load_policy_bytes(&bytes).unwrap();
    assert_eq!(m.provenance.source_format, "sb3-pth");
    assert_eq!(m.activation, Activation::Tanh);
    assert!(m.provenance.activation_source.starts_with("assumed"), "{}", m.provenance.activation_source);
    // Run as tanh it is wrong (the numpy ReLU actions differ), which is why the mark matters.
    let want = &expected()["ppo_relu"];
    let policy = LoadedPolicy::new(m.clone()).unwrap();
    let obs = observations();
    let d = policy.fused().forward(&obs, 6).unwrap();
    let diff = d.primary.iter().zip(rows_of(&want["mean"]).iter().flatten()).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
    assert!(diff > 1e-3, "tanh and relu must differ on the fixture ({diff})");
    // Overridden (as --policy ID=FILE:relu does), it matches numpy.
    let path = std::env::temp_dir().join(format!("rlattack-sb3-bare-{}.pth", std::process::id()));
    std::fs::write(&path, &bytes).unwrap();
    let (m, _) = PolicyFile::parse(&format!("{}:relu", path.display())).unwrap().load(&Default::default()).unwrap();
    let _ = std::fs::remove_file(&path);
    assert_eq!(m.activation, Activation::Relu);
    assert!(m.provenance.activation_source.starts_with("override"), "{}", m.provenance.activation_source);
    check_against_numpy("ppo_relu_policy.pth:relu", m, want);
}

#[test]
fn vecnormalize_statistics_are_read_and_attached() {
    let e = expected();
    for file in ["vecnormalize.pkl", "vecnormalize_p5.pkl", "vecnormalize_p2.pkl"] {
        let n = read_vecnormalize(&fixture(file)).unwrap_or_else(|err| panic!("{file}: {err}"));
        let want = &e["vecnormalize"];
        let m: Vec<f64> = want["mean"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let s: Vec<f64> = want["std"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        close(&format!("{file} mean"), &n.mean, &m, 1e-7);
        close(&format!("{file} std"), &n.std, &s, 1e-6);
        assert_eq!(n.clip, Some(1.5));
    }
    // Beside the zip as <stem>.vecnormalize.pkl, it is found and used.
    let tmp = std::env::temp_dir().join(format!("rlattack-sb3-vn-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    std::fs::write(tmp.join("agent.zip"), fixture("ppo_tanh.zip")).unwrap();
    std::fs::write(tmp.join("agent.vecnormalize.pkl"), fixture("vecnormalize.pkl")).unwrap();
    let (m, _) = PolicyFile::new(tmp.join("agent.zip")).load(&Default::default()).unwrap();
    assert!(m.normalizer.is_some());
    assert!(m.provenance.metadata["normalizer_source"].contains("agent.vecnormalize.pkl"));
    check_against_numpy("ppo_tanh + vecnormalize", m, &e["ppo_tanh_vecnormalize"]);
    // Malformed statistics are errors, not panics; other pickles are named.
    assert!(read_vecnormalize(b"\x80\x04N.").is_err());
    let err = read_vecnormalize(&fixture("vecnormalize.pkl")[..400]).unwrap_err();
    assert!(matches!(err, rlattack::Error::PolicyFormat { .. }), "{err}");
    let _ = std::fs::remove_dir_all(&tmp);
}

#[test]
fn omnisafe_config_json_beside_the_file_sets_the_activation() {
    let tmp = std::env::temp_dir().join(format!("rlattack-omnisafe-cfg-{}", std::process::id()));
    let saves = tmp.join("torch_save");
    std::fs::create_dir_all(&saves).unwrap();
    let pt = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/omnisafe_actor.pt");
    std::fs::copy(&pt, saves.join("epoch-10.pt")).unwrap();
    let (m, _) = PolicyFile::new(saves.join("epoch-10.pt")).load(&Default::default()).unwrap();
    assert_eq!(m.activation, Activation::Tanh);
    assert!(m.provenance.activation_source.starts_with("assumed"), "{}", m.provenance.activation_source);
    std::fs::write(tmp.join("config.json"), json!({"model_cfgs": {"actor": {"activation": "relu", "hidden_sizes": [8, 8]}}}).to_string()).unwrap();
    let (m, _) = PolicyFile::new(saves.join("epoch-10.pt")).load(&Default::default()).unwrap();
    assert_eq!(m.activation, Activation::Relu);
    assert!(m.provenance.activation_source.contains("config.json"), "{}", m.provenance.activation_source);
    let _ = std::fs::remove_dir_all(&tmp);
}

/// The service: `--policy-dir` serves zips (with their VecNormalize beside them), the policy info
/// shows where the activation came from, a PUT can override it and attach statistics, and the
/// actions `/v1/act` answers are numpy's.
#[test]
fn the_service_reads_sb3_files() {
    // A server over a folder with zips and one zip's statistics.
    let tmp = std::env::temp_dir().join(format!("rlattack-sb3-serve-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    std::fs::write(tmp.join("ppo.zip"), fixture("ppo_tanh.zip")).unwrap();
    std::fs::write(tmp.join("ppo.vecnormalize.pkl"), fixture("vecnormalize.pkl")).unwrap();
    std::fs::write(tmp.join("sac.zip"), fixture("sac.zip")).unwrap();
    let s = TestServer::start_in(tmp.clone(), &[]);
    let e = expected();
    let obs = rows_of(&e["observations"]);
    let info = get(&s, "/v1/policies/ppo").json();
    assert_eq!(info["source_format"], "sb3-zip");
    assert!(info["activation_source"].as_str().unwrap().starts_with("recorded"), "{info}");
    assert!(info["normalizer"]["std"].is_array());
    let a = post_json(&s, "/v1/act", &json!({"policy": "ppo", "observations": obs})).json();
    for (r, want) in rows_of(&e["ppo_tanh_vecnormalize"]["action"]).iter().enumerate() {
        let got: Vec<f32> = a["actions"][r].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
        close(&format!("/v1/act ppo row {r}"), &got, want, 1e-5);
    }
    let a = post_json(&s, "/v1/act", &json!({"policy": "sac", "observations": obs})).json();
    let got: Vec<f32> = a["actions"][0].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    close("/v1/act sac row 0", &got, &rows_of(&e["sac"]["action"])[0], 1e-5);
    // Upload a bare ReLU policy.pth: marked assumed; with ?activation=relu, overridden.
    let bare = fixture("ppo_relu_policy.pth");
    let a = put(&s, "/v1/policies/bare", &bare, &[]);
    assert_eq!(a.status, 201, "{}", a.text);
    assert!(a.json()["activation_source"].as_str().unwrap().starts_with("assumed"));
    let a = put(&s, "/v1/policies/bare?activation=relu", &bare, &[]);
    assert_eq!(a.status, 200, "{}", a.text);
    assert_eq!(a.json()["activation"], "relu");
    assert!(a.json()["activation_source"].as_str().unwrap().starts_with("override"));
    put(&s, "/v1/policies/bare?activation=gelu", &bare, &[]).error(422, "unknown_name");
    put(&s, "/v1/policies/bare?act=relu", &bare, &[]).error(422, "unknown_name");
    // Attach statistics by PUT, then the actions are the normalized ones; a second time is refused.
    assert_eq!(put(&s, "/v1/policies/plain", &fixture("ppo_tanh.zip"), &[]).status, 201);
    let a = put(&s, "/v1/policies/plain/normalizer", &fixture("vecnormalize_p5.pkl"), &[]);
    assert_eq!(a.status, 200, "{}", a.text);
    let act = post_json(&s, "/v1/act", &json!({"policy": "plain", "observations": obs})).json();
    let got: Vec<f32> = act["actions"][3].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    close("/v1/act after PUT normalizer", &got, &rows_of(&e["ppo_tanh_vecnormalize"]["action"])[3], 1e-5);
    put(&s, "/v1/policies/plain/normalizer", &fixture("vecnormalize.pkl"), &[]).error(422, "policy_format");
    put(&s, "/v1/policies/nope/normalizer", &fixture("vecnormalize.pkl"), &[]).error(404, "policy_not_found");
    put(&s, "/v1/policies/bare/normalizer", b"not a pickle", &[]).error(422, "policy_format");
}

/// An SB3 zip with its `data` edited (the rest as `model.save()` wrote it).
fn with_data(zip: &[u8], edit: impl Fn(&mut Value)) -> Vec<u8> {
    let archive = rlattack::engine::ZipArchive::parse(zip).unwrap();
    let mut entries: Vec<(String, Vec<u8>)> = archive.entries.iter().map(|e| (e.name.clone(), e.data.to_vec())).collect();
    for (name, data) in entries.iter_mut() {
        if name == "data" {
            let mut v: Value = serde_json::from_slice(data).unwrap();
            edit(&mut v);
            *data = serde_json::to_vec(&v).unwrap();
        }
    }
    let refs: Vec<(&str, &[u8])> = entries.iter().map(|(n, d)| (n.as_str(), d.as_slice())).collect();
    crate::loaders::zip_stored(&refs)
}

/// A huge action `_shape` is refused before anything is expanded, a Box with one
/// infinite bound still clips the other dimension (as SB3 does), statistics of the wrong dimension
/// and a dtype of size 0 are 422s, and protocol 2 pickles (bytes as `_codecs.encode`) are read.
#[test]
fn sb3_edge_cases_are_read_or_refused_by_name() {
    let zip = fixture("ppo_tanh.zip");
    let huge = with_data(&zip, |v| v["action_space"]["_shape"] = json!([100_000_000_000u64]));
    let err = load_policy_bytes(&huge).unwrap_err().to_string();
    assert!(err.contains("dimensions"), "{err}");
    let half = with_data(&zip, |v| {
        v["action_space"]["low_repr"] = json!("[-1. -inf]");
        v["action_space"]["high_repr"] = json!("[ 1.  inf]");
    });
    let m = load_policy_bytes(&half).unwrap();
    let (lo, hi) = m.action_bounds().expect("dimension 0 is still clipped");
    assert_eq!((lo[0], hi[0]), (-1.0, 1.0));
    assert!(lo[1] <= -3.0e38 && hi[1] >= 3.0e38, "dimension 1 unbounded: {lo:?} {hi:?}");
    // Protocol 2.
    let n2 = read_vecnormalize(&fixture("vecnormalize_p2.pkl")).unwrap();
    assert_eq!(n2, read_vecnormalize(&fixture("vecnormalize.pkl")).unwrap());
    // A dtype of item size 0 over empty data.
    use crate::loaders::binunicode;
    let mut p = b"\x80\x02cstable_baselines3.common.vec_env.vec_normalize\nVecNormalize\n)\x81}(".to_vec();
    binunicode(&mut p, "obs_rms");
    p.extend_from_slice(b"cstable_baselines3.common.running_mean_std\nRunningMeanStd\n)\x81}(");
    binunicode(&mut p, "mean");
    p.extend_from_slice(b"cnumpy.core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(K\x00tC\x01btR(K\x01(K\x00tcnumpy\ndtype\n(");
    binunicode(&mut p, "f0");
    p.extend_from_slice(b"\x89\x88tR(K\x03");
    binunicode(&mut p, "<");
    p.extend_from_slice(b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89C\x00tbub");
    binunicode(&mut p, "norm_obs");
    p.extend_from_slice(b"\x88ub.");
    let err = read_vecnormalize(&p).unwrap_err();
    assert!(matches!(err, rlattack::Error::PolicyFormat { .. }) && err.to_string().contains("f0"), "{err}");
    // Wrong dimension, by PUT: 5-dimensional statistics on a 60-input policy.
    let paper = crate::common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &[]);
    let e = put(&s, "/v1/policies/paper/normalizer", &fixture("vecnormalize.pkl"), &[]).error(422, "policy_format");
    assert!(e["error"].as_str().unwrap().contains("5 dimensions"), "{e}");
}
