//! Attack semantics: budgets, determinism, batch independence, the zero-gradient start, NaN
//! accounting, and DAPGD against the baselines on a state-dependent-std policy.

use crate::common::{architectures, observations, spec};
use proptest::prelude::*;
use rlattack::api::matrix::{Batch, Matrix};
use rlattack::api::request::{AttackRequest, Bound, Limits, NumberOrVec};
use rlattack::api::run_attack_request;
use rlattack::engine::attack::{run_attack, AttackConfig, AttackKind};
use rlattack::engine::init::{init_policy, InitSpec};
use rlattack::engine::model::{DifferentiablePolicy, DistBatch, Normalizer, PolicyModel};
use rlattack::engine::Backend;
use rlattack::engine::LoadedPolicy;

const NEVER: &(dyn Fn() -> bool + Sync) = &|| false;

fn rows_of(obs: &[f32], d: usize) -> Batch {
    Batch::from_rows(obs.chunks(d).map(|r| r.iter().map(|v| *v as f64).collect::<Vec<_>>())).unwrap()
}

/// The attacks that need no learned adversary (those are tested in `adversaries`).
const GRADIENT_ATTACKS: [&str; 10] = ["none", "random", "fgsm", "pgd", "tpgd", "eotpgd", "mifgsm", "nifgsm", "difgsm", "dapgd"];

fn request(attack: &str, obs: &[f32], d: usize) -> AttackRequest {
    let kind = AttackKind::parse(attack).unwrap();
    AttackRequest { observations: rows_of(obs, d), attack: attack.into(), iterations: kind.iterative().then_some(12), ..Default::default() }
}

fn attack(p: &LoadedPolicy, req: &AttackRequest, threads: usize) -> rlattack::api::request::AttackResponse {
    run_attack_request(p, req, &Limits::default(), threads, NEVER).unwrap_or_else(|e| panic!("{}: {e}", req.attack))
}

/// An independent check of the budget (the engine has its own; this one does not share code).
fn assert_within_budget(req: &AttackRequest, model: &PolicyModel, adv: &Matrix<f32>) {
    let d = model.obs_dim();
    let scale: Vec<f64> = if req.budget_space.as_deref() == Some("normalized") {
        model.normalizer.as_ref().map(|n| n.std.iter().map(|v| *v as f64).collect()).unwrap_or(vec![1.0; d])
    } else {
        vec![1.0; d]
    };
    let eps: Vec<f64> = match &req.epsilon {
        None => vec![0.1; d],
        Some(NumberOrVec::Scalar(e)) => vec![*e; d],
        Some(NumberOrVec::PerDim(v)) => v.clone(),
    };
    let bound = |b: &Option<Bound>, i: usize| match b {
        None => None,
        Some(Bound::Scalar(v)) => Some(*v),
        Some(Bound::PerDim(v)) => v[i],
    };
    assert_eq!(adv.rows(), req.observations.rows(), "{}: one row per input row", req.attack);
    for (row, x) in adv.iter().enumerate() {
        let x0: Vec<f64> = (0..d).map(|i| req.observations.value(row, i)).collect();
        let mut l2 = 0.0;
        for i in 0..d {
            let delta = x[i] as f64 - (x0[i] as f32) as f64;
            let tol = 1e-6 * (1.0 + x0[i].abs());
            if req.norm.as_deref() == Some("l2") {
                l2 += (delta / scale[i]).powi(2);
            } else {
                assert!(delta.abs() <= eps[i] * scale[i] + tol, "{} row {row} dim {i}: |δ| {} > ε {}", req.attack, delta.abs(), eps[i] * scale[i]);
            }
            if let Some(lo) = bound(&req.obs_low, i) {
                assert!(x[i] as f64 >= lo - 1e-6, "{}: below obs_low", req.attack);
            }
            if let Some(hi) = bound(&req.obs_high, i) {
                assert!(x[i] as f64 <= hi + 1e-6, "{}: above obs_high", req.attack);
            }
        }
        if req.norm.as_deref() == Some("l2") {
            assert!(l2.sqrt() <= eps[0] * (1.0 + 1e-5) + 1e-6, "{} row {row}: ‖δ‖₂ {} > ε {}", req.attack, l2.sqrt(), eps[0]);
        }
    }
}

fn normalized_policy() -> LoadedPolicy {
    LoadedPolicy::new(init_policy(&InitSpec {
        state_dependent_std: true,
        normalizer: Some(((0..9).map(|i| 0.2 + 0.4 * i as f32).collect(), Some(4.0))),
        ..spec(9, &[24, 16], 2)
    }))
    .unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, .. ProptestConfig::default() })]

    /// The ε-ball (and the observation bounds) hold for every attack, norm, ε form and budget space.
    #[test]
    fn budget_holds(
        attack_idx in 0usize..10,
        l2 in any::<bool>(),
        per_dim in any::<bool>(),
        normalized in any::<bool>(),
        bounded in any::<bool>(),
        eps in 0.0f64..0.8,
        alpha in 0.001f64..0.5,
        seed in any::<u64>(),
    ) {
        let p = normalized_policy();
        let d = 9;
        let obs = observations(5, d, seed);
        let name = GRADIENT_ATTACKS[attack_idx];
        let mut req = request(name, &obs, d);
        req.seed = Some(seed);
        if l2 { req.norm = Some("l2".into()); }
        req.epsilon = Some(if per_dim && !l2 {
            NumberOrVec::PerDim((0..d).map(|i| eps * (i as f64 + 1.0) / d as f64).collect())
        } else {
            NumberOrVec::Scalar(eps)
        });
        if normalized { req.budget_space = Some("normalized".into()); }
        if bounded {
            // The clean rows lie inside; some dimensions stay unbounded.
            req.obs_low = Some(Bound::PerDim((0..d).map(|i| if i % 3 == 0 { None } else { Some(-6.0) }).collect()));
            req.obs_high = Some(Bound::Scalar(6.0));
        }
        if AttackKind::parse(name).unwrap().iterative() { req.alpha = Some(alpha); }
        let resp = attack(&p, &req, 1);
        assert_within_budget(&req, p.model(), &resp.adversarial_observations);
    }
}

#[test]
fn same_seed_same_bytes_and_seed_matters() {
    let p = normalized_policy();
    let obs = observations(6, 9, 1);
    for name in GRADIENT_ATTACKS {
        let mut req = request(name, &obs, 9);
        req.seed = Some(42);
        let a = attack(&p, &req, 1);
        let b = attack(&p, &req, 2);
        let bytes = |r: &rlattack::api::request::AttackResponse| serde_json::to_string(&(&r.adversarial_observations, &r.diagnostics)).unwrap();
        assert_eq!(bytes(&a), bytes(&b), "{name}: same request, different bytes");
        if matches!(name, "random" | "pgd" | "eotpgd" | "tpgd" | "dapgd") {
            req.seed = Some(43);
            let c = attack(&p, &req, 1);
            assert_ne!(a.adversarial_observations, c.adversarial_observations, "{name}: the seed has no effect");
        }
    }
}

/// A row's result does not depend on its batch, its position, blocking or threads.
#[test]
fn batch_row_equals_row_alone() {
    for (arch, model) in architectures() {
        let p = LoadedPolicy::new(model).unwrap();
        let d = p.model().obs_dim();
        let rows = 70; // more than one 64-row block, split over two threads
        let obs = observations(rows, d, 77);
        for name in GRADIENT_ATTACKS {
            let mut req = request(name, &obs, d);
            req.seed = Some(5);
            if name == "dapgd" && p.model().kind() == rlattack::engine::model::DistKind::Gaussian {
                req.divergence = Some("js".into());
            }
            let batch = attack(&p, &req, 2);
            for r in [0, 1, 63, 64, 69] {
                let mut single = request(name, &obs[r * d..(r + 1) * d], d);
                single.seed = Some(5);
                single.divergence = req.divergence.clone();
                let alone = attack(&p, &single, 1);
                assert_eq!(alone.adversarial_observations[0], batch.adversarial_observations[r], "{arch} / {name}: row {r} differs in a batch");
                assert_eq!(alone.diagnostics.per_observation[0], batch.diagnostics.per_observation[r], "{arch} / {name}: row {r} diagnostics");
            }
        }
    }
}

#[test]
fn none_returns_the_input_and_random_stays_in_the_ball() {
    let p = normalized_policy();
    let obs = observations(4, 9, 2);
    let none = attack(&p, &request("none", &obs, 9), 1);
    assert_eq!(none.adversarial_observations, obs.chunks(9).map(|c| c.to_vec()).collect::<Vec<_>>());
    assert_eq!(none.diagnostics.mean.bhattacharyya, 0.0);
    assert_eq!(none.diagnostics.mean.linf, 0.0);
    let random = attack(&p, &request("random", &obs, 9), 1);
    assert!(random.diagnostics.mean.linf > 0.05 && random.diagnostics.mean.linf <= 0.1 + 1e-6);
}

#[test]
fn fgsm_moves_every_coordinate_by_epsilon() {
    let p = LoadedPolicy::new(init_policy(&spec(12, &[16], 2))).unwrap();
    let obs = observations(3, 12, 4);
    let resp = attack(&p, &request("fgsm", &obs, 12), 1);
    for (x0, x) in obs.chunks(12).zip(&resp.adversarial_observations) {
        for (a, b) in x0.iter().zip(x) {
            assert!(((b - a).abs() - 0.1).abs() < 1e-6, "FGSM moved a coordinate by {}", (b - a).abs());
        }
    }
}

/// At s* = s the divergence is at its minimum and its gradient is exactly zero, so without the start noise DAPGD
/// and TPGD return s exactly; with it they move well away from it.
#[test]
fn zero_gradient_start() {
    let p = normalized_policy();
    let obs = observations(4, 9, 6);
    for name in ["dapgd", "tpgd"] {
        let mut req = request(name, &obs, 9);
        req.init_scale = Some(0.0);
        let still = attack(&p, &req, 1);
        assert_eq!(still.adversarial_observations, obs.chunks(9).map(|c| c.to_vec()).collect::<Vec<_>>(), "{name} moved without a start");
        req.init_scale = None;
        req.iterations = Some(1);
        let start_only = attack(&p, &AttackRequest { iterations: Some(1), alpha: Some(1e-7), ..req.clone() }, 1);
        req.iterations = Some(30);
        let moved = attack(&p, &req, 1);
        assert!(
            moved.diagnostics.mean.bhattacharyya > 100.0 * start_only.diagnostics.mean.bhattacharyya.max(1e-12),
            "{name}: D_B {} not well above the start's {}",
            moved.diagnostics.mean.bhattacharyya,
            start_only.diagnostics.mean.bhattacharyya
        );
    }
}

/// A policy whose input gradient `poison` spoils after each pass (given the pass's inputs, its
/// row count and the gradient).
struct Poisoned<'a, F: Fn(&[f32], usize, &mut [f32]) + Send + Sync> {
    inner: &'a dyn DifferentiablePolicy,
    poison: F,
}

impl<F: Fn(&[f32], usize, &mut [f32]) + Send + Sync> DifferentiablePolicy for Poisoned<'_, F> {
    fn model(&self) -> &PolicyModel {
        self.inner.model()
    }
    fn forward(&self, obs: &[f32], rows: usize) -> rlattack::Result<DistBatch> {
        self.inner.forward(obs, rows)
    }
    fn forward_vjp(&self, obs: &[f32], rows: usize, up: &mut dyn FnMut(&DistBatch, &mut DistBatch), g: &mut [f32]) -> rlattack::Result<DistBatch> {
        let out = self.inner.forward_vjp(obs, rows, up, g)?;
        (self.poison)(obs, rows, g);
        Ok(out)
    }
}

/// Row 1's gradient NaN on every third call.
fn nan_every_third_call(inner: &dyn DifferentiablePolicy) -> Poisoned<'_, impl Fn(&[f32], usize, &mut [f32]) + Send + Sync> {
    let d = inner.model().obs_dim();
    let calls = std::sync::atomic::AtomicUsize::new(0);
    Poisoned {
        inner,
        poison: move |_: &[f32], _: usize, g: &mut [f32]| {
            if calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed).is_multiple_of(3) {
                g[d + 2] = f32::NAN; // row 1 only
            }
        },
    }
}

#[test]
fn nan_gradients_are_counted_and_skipped() {
    let p = normalized_policy();
    let obs = observations(3, 9, 9);
    for name in ["pgd", "mifgsm", "dapgd"] {
        let poisoned = nan_every_third_call(p.fused());
        let req = request(name, &obs, 9);
        let resolved = req.resolve(p.model(), &Limits::default()).unwrap();
        let out = run_attack(&poisoned, &resolved.observations, 3, &resolved.config, 1, NEVER).unwrap();
        // 12 iterations, poisoned on calls 0, 3, 6, 9.
        assert_eq!(out.nan_gradients, vec![0, 4, 0], "{name}");
        assert!(out.adversarial.iter().all(|v| v.is_finite()), "{name}: NaN leaked into the observation");
        // The other rows are unaffected by row 1's NaN.
        let clean = run_attack(p.fused(), &resolved.observations, 3, &resolved.config, 1, NEVER).unwrap();
        assert_eq!(clean.adversarial[..9], out.adversarial[..9], "{name}: row 0 changed");
        assert_eq!(clean.nan_gradients, vec![0, 0, 0]);
    }
}

#[test]
fn zero_gradient_policy_gives_no_nan_in_momentum_attacks() {
    let mut model = init_policy(&spec(6, &[8], 2));
    for l in &mut model.layers {
        l.weight.iter_mut().for_each(|w| *w = 0.0);
    }
    let p = LoadedPolicy::new(model).unwrap();
    let obs = observations(2, 6, 1);
    for name in ["mifgsm", "nifgsm", "difgsm"] {
        let resp = attack(&p, &request(name, &obs, 6), 1);
        assert_eq!(resp.diagnostics.nan_gradients, 0);
        assert_eq!(resp.adversarial_observations, obs.chunks(6).map(|c| c.to_vec()).collect::<Vec<_>>(), "{name}");
    }
}

/// The paper's claim, made testable: with a state-dependent std, maximising the divergence
/// between the action distributions beats every sample- or output-based baseline on D_B.
#[test]
fn dapgd_beats_every_baseline_on_a_state_dependent_std_policy() {
    let p = LoadedPolicy::new(init_policy(&InitSpec { state_dependent_std: true, seed: 12, ..spec(20, &[64, 64], 2) })).unwrap();
    let obs = observations(64, 20, 13);
    let run = |name: &str| {
        let mut req = request(name, &obs, 20);
        req.epsilon = Some(NumberOrVec::Scalar(0.3));
        if AttackKind::parse(name).unwrap().iterative() {
            req.iterations = Some(50);
        }
        attack(&p, &req, 2).diagnostics.mean.bhattacharyya
    };
    let dapgd = run("dapgd");
    for name in ["random", "fgsm", "pgd", "tpgd", "eotpgd", "mifgsm", "nifgsm", "difgsm"] {
        let b = run(name);
        assert!(dapgd > b, "DAPGD mean D_B {dapgd} is not above {name}'s {b}");
    }
}

#[test]
fn every_divergence_runs_and_increases_its_own_objective() {
    let p = normalized_policy();
    let obs = observations(8, 9, 14);
    for div in ["bhattacharyya", "kl", "js", "wasserstein"] {
        let mut req = request("dapgd", &obs, 9);
        req.divergence = Some(div.into());
        req.iterations = Some(30);
        let resp = attack(&p, &req, 1);
        let m = &resp.diagnostics.mean;
        let value = match div {
            "bhattacharyya" => m.bhattacharyya,
            "kl" => m.kl,
            "js" => m.js.unwrap(),
            _ => m.wasserstein.unwrap(),
        };
        let random = attack(&p, &request("random", &obs, 9), 1).diagnostics.mean.clone();
        let base = match div {
            "bhattacharyya" => random.bhattacharyya,
            "kl" => random.kl,
            "js" => random.js.unwrap(),
            _ => random.wasserstein.unwrap(),
        };
        assert!(value > base, "dapgd/{div}: {value} not above random noise's {base}");
    }
}

#[test]
fn categorical_policies_are_attacked_through_cross_entropy_and_divergences() {
    let p = LoadedPolicy::new(init_policy(&InitSpec { categorical: true, ..spec(10, &[32], 5) })).unwrap();
    let obs = observations(16, 10, 15);
    for name in GRADIENT_ATTACKS {
        let mut req = request(name, &obs, 10);
        req.epsilon = Some(NumberOrVec::Scalar(0.5));
        let resp = attack(&p, &req, 1);
        assert!(resp.diagnostics.per_observation.iter().all(|o| o.wasserstein.is_none()));
        assert_eq!(resp.diagnostics.js_method, "exact");
        if name != "none" {
            assert!(resp.diagnostics.mean.bhattacharyya > 0.0, "{name} did nothing");
        }
    }
    let mut req = request("dapgd", &obs, 10);
    req.divergence = Some("wasserstein".into());
    let err = run_attack_request(&p, &req, &Limits::default(), 1, NEVER).unwrap_err();
    assert_eq!(err.field(), Some("divergence"));
}

#[test]
fn cancellation_stops_an_attack() {
    let p = normalized_policy();
    let obs = observations(2, 9, 1);
    let mut req = request("pgd", &obs, 9);
    req.iterations = Some(10_000);
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let cancel = || calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed) >= 5;
    let err = run_attack_request(&p, &req, &Limits::default(), 1, &cancel).unwrap_err();
    assert_eq!(err.error_type(), "cancelled");
    assert!(calls.load(std::sync::atomic::Ordering::Relaxed) < 10);
}

#[test]
fn validation_names_fields_and_rules() {
    let p = normalized_policy();
    let obs = observations(2, 9, 1);
    let check = |req: AttackRequest, field: &str, needle: &str| {
        let err = run_attack_request(&p, &req, &Limits::default(), 1, NEVER).unwrap_err();
        assert_eq!(err.field(), Some(field), "{err}");
        assert!(err.to_string().contains(needle), "{err} lacks {needle:?}");
    };
    let base = request("pgd", &obs, 9);
    check(AttackRequest { attack: "pgdx".into(), ..base.clone() }, "attack", "dapgd");
    check(AttackRequest { alpha: Some(0.0), ..base.clone() }, "alpha", "> 0");
    check(AttackRequest { epsilon: Some(NumberOrVec::Scalar(-1.0)), ..base.clone() }, "epsilon", "≥ 0");
    check(AttackRequest { epsilon: Some(NumberOrVec::PerDim(vec![0.1; 3])), ..base.clone() }, "epsilon", "9");
    check(AttackRequest { iterations: Some(0), ..base.clone() }, "iterations", "≥ 1");
    check(AttackRequest { decay: Some(1.0), ..base.clone() }, "decay", "does not apply");
    check(AttackRequest { norm: Some("l1".into()), ..base.clone() }, "norm", "linf");
    check(AttackRequest { budget_space: Some("whitened".into()), ..base.clone() }, "budget_space", "normalized");
    check(AttackRequest { divergence: Some("kl".into()), ..base.clone() }, "divergence", "does not apply");
    check(AttackRequest { observations: Batch::default(), ..base.clone() }, "observations", "at least one");
    let narrow = rows_of(&obs[..16], 8);
    check(AttackRequest { observations: narrow, ..base.clone() }, "observations[0]", "9");
    let mut huge: Vec<Vec<f64>> = (0..2).map(|r| (0..9).map(|i| base.observations.value(r, i)).collect()).collect();
    huge[1][3] = 1e39;
    check(AttackRequest { observations: Batch::from_rows(&huge).unwrap(), ..base.clone() }, "observations[1][3]", "f32");
    // Rows of different lengths do not form a batch: the parser names the first that differs.
    let err = rlattack::api::request::parse_attack_request(br#"{"attack": "pgd", "observations": [[1, 2], [3, 4], [5]]}"#).unwrap_err();
    assert_eq!(err.field(), Some("observations[2]"), "{err}");
    assert!(err.to_string().contains("has 1 values, the rows before it have 2"), "{err}");
    let err = rlattack::api::request::parse_attack_request(br#"{"attack": "pgd", "observations": [[1, 2], [3, 1e39]]}"#);
    assert!(err.is_ok(), "a JSON number beyond f32 is read, and refused by the validation that names it");
    check(AttackRequest { obs_high: Some(Bound::Scalar(-100.0)), ..base.clone() }, "observations[0][0]", "outside");
    let limits = Limits { max_rows: 1, max_iterations: 5, max_work: 1000 };
    let err = run_attack_request(&p, &base, &limits, 1, NEVER).unwrap_err();
    assert_eq!((err.error_type(), err.field()), ("limit_exceeded", Some("observations")));
    let one = AttackRequest { observations: rows_of(&obs[..9], 9), ..base.clone() };
    let err = run_attack_request(&p, &AttackRequest { iterations: Some(6), ..one.clone() }, &limits, 1, NEVER).unwrap_err();
    assert_eq!((err.error_type(), err.field()), ("limit_exceeded", Some("iterations")));
    let limits = Limits { max_rows: 10, max_iterations: 100, max_work: 20 };
    let err = run_attack_request(&p, &AttackRequest { iterations: Some(11), ..base.clone() }, &limits, 1, NEVER).unwrap_err();
    assert!(err.to_string().contains("rows × iterations"), "{err}");
}

/// `js_samples` is one rule for the attack and the divergence endpoint: its range, and rows ×
/// js_samples under the work limit for a Gaussian policy, refused by both with the same error.
#[test]
fn the_attack_and_the_divergence_endpoint_judge_js_samples_alike() {
    use rlattack::api::ops::{self, DivergenceRequest};
    let p = LoadedPolicy::new(init_policy(&spec(9, &[16], 2))).unwrap();
    let obs = observations(4, 9, 5);
    let rows = rows_of(&obs, 9);
    let limits = Limits { max_rows: 10, max_iterations: 100, max_work: 1000 };
    for (js, error_type) in [(Some(100_001), "invalid_input"), (Some(251), "limit_exceeded")] {
        let attack = AttackRequest { js_samples: js, ..request("none", &obs, 9) };
        let a = run_attack_request(&p, &attack, &limits, 1, NEVER).unwrap_err();
        let div = DivergenceRequest { policy: None, p_observations: rows.clone(), q_observations: rows.clone(), js_samples: js, seed: None };
        let d = ops::divergence(p.fused() as &dyn DifferentiablePolicy, &div, &limits, NEVER).unwrap_err();
        assert_eq!((a.error_type(), a.field()), (error_type, Some("js_samples")), "{a}");
        assert_eq!(a.to_string(), d.to_string());
    }
    // 4 rows × 250 draws is the limit itself: allowed.
    let div = DivergenceRequest { policy: None, p_observations: rows.clone(), q_observations: rows, js_samples: Some(250), seed: None };
    assert!(ops::divergence(p.fused() as &dyn DifferentiablePolicy, &div, &limits, NEVER).is_ok());
}

/// A config from the builder is the one a request naming only the attack resolves to.
#[test]
fn the_config_builder_starts_where_a_minimal_request_resolves() {
    let model = crate::common::paper_policy();
    let d = model.obs_dim();
    for kind in AttackKind::ALL.into_iter().filter(|k| !k.learned()) {
        let req = AttackRequest { observations: Batch::from_rows([vec![0.0; d]]).unwrap(), attack: kind.name().into(), ..Default::default() };
        let resolved = req.resolve(&model, &Limits::default()).unwrap().config;
        let built = AttackConfig::builder(kind, d).build().unwrap();
        assert_eq!(format!("{built:?}"), format!("{resolved:?}"), "{}", kind.name());
    }
    let bad = AttackConfig::builder(AttackKind::Pgd, d).epsilon(-1.0).build().unwrap_err();
    assert_eq!(bad.to_string(), "`epsilon`: must be ≥ 0, got -1");
    let bad = AttackConfig::builder(AttackKind::Pgd, d).iterations(0).build().unwrap_err();
    assert_eq!(bad.to_string(), "`iterations`: must be ≥ 1, got 0");
}

/// The racecar trainer builds the attacked policy once per epoch and swaps in the running
/// normalizer at each step, with a config from the builder: that attacks bit for bit as a policy
/// built with that normalizer and attacked through a request did.
#[test]
fn a_swapped_normalizer_attacks_as_a_policy_built_with_it() {
    let model = crate::common::paper_policy();
    let d = model.obs_dim();
    let rows = 5;
    let obs = observations(rows, d, 7);
    let mut target = model.clone();
    target.normalizer =
        Some(Normalizer { mean: (0..d).map(|i| 0.01 * i as f32).collect(), std: (0..d).map(|i| 0.5 + 0.02 * i as f32).collect(), clip: Some(5.0) });
    let req = AttackRequest {
        observations: rows_of(&obs, d),
        attack: "pgd".into(),
        iterations: Some(7),
        epsilon: Some(NumberOrVec::Scalar(0.05)),
        budget_space: Some("normalized".into()),
        seed: Some(11),
        ..Default::default()
    };
    let fresh = LoadedPolicy::new(target.clone()).unwrap();
    let resolved = req.resolve(&target, &Limits::default()).unwrap().config;
    let mut swapped = LoadedPolicy::new(model.clone()).unwrap();
    swapped.set_normalizer(target.normalizer.clone()).unwrap();
    let built = AttackConfig::builder(AttackKind::Pgd, d).epsilon(0.05).iterations(7).scale(target.obs_scale()).seed(11).build().unwrap();
    assert_eq!(format!("{built:?}"), format!("{resolved:?}"));
    for backend in [Backend::Fused, Backend::Candle] {
        let want = run_attack(fresh.backend(backend), &obs, rows, &resolved, 1, NEVER).unwrap().adversarial;
        let got = run_attack(swapped.backend(backend), &obs, rows, &built, 1, NEVER).unwrap().adversarial;
        assert_eq!(bits(&got), bits(&want), "{backend:?}");
    }
    // A normalizer that does not fit is refused and the policy keeps the one it had.
    let bad = Normalizer { mean: vec![0.0; d], std: vec![0.0; d], clip: None };
    assert!(swapped.set_normalizer(Some(bad)).is_err());
    assert_eq!(swapped.model().normalizer, target.normalizer);
    let want = run_attack(fresh.backend(Backend::Fused), &obs, rows, &resolved, 1, NEVER).unwrap().adversarial;
    assert_eq!(bits(&run_attack(swapped.backend(Backend::Fused), &obs, rows, &built, 1, NEVER).unwrap().adversarial), bits(&want));
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The clean distributions an attack hands back (which the diagnostics use instead of a second
/// forward pass) are those of a forward pass of their own, bit for bit, over blocks and threads.
#[test]
fn the_clean_distributions_an_attack_returns_are_the_policys() {
    for (arch, model) in architectures() {
        let p = LoadedPolicy::new(model).unwrap();
        let d = p.model().obs_dim();
        let rows = 70; // more than one 64-row block, split over two threads
        let obs = observations(rows, d, 3);
        let direct = p.fused().forward_blocks(&obs, rows, NEVER).unwrap();
        for name in GRADIENT_ATTACKS {
            let resolved = request(name, &obs, d).resolve(p.model(), &Limits::default()).unwrap();
            for threads in [1, 2] {
                let out = run_attack(p.fused(), &resolved.observations, rows, &resolved.config, threads, NEVER).unwrap();
                match (name, out.clean) {
                    ("none", clean) => assert!(clean.is_none(), "{arch}: none computes nothing"),
                    (_, Some(clean)) => assert_eq!(clean, direct, "{arch} / {name} / {threads} threads"),
                    (_, None) => panic!("{arch} / {name}: no clean distributions"),
                }
            }
        }
    }
}

/// Enough blocks per thread that the threads take them from one queue: the answer (adversarial
/// rows, clean distributions, NaN counts) is one thread's, bit for bit, for every attack; and a
/// cancel mid-call is an error, never a partial answer.
#[test]
fn threads_taking_blocks_from_a_queue_give_one_threads_bytes() {
    let p = normalized_policy();
    let d = p.model().obs_dim();
    let rows = 9 * 64 + 5; // 10 blocks: at least 4 per thread for 2 threads
    let obs = observations(rows, d, 13);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for name in ["dapgd", "pgd", "mifgsm"] {
        let mut req = request(name, &obs, d);
        req.iterations = Some(4);
        let resolved = req.resolve(p.model(), &Limits::default()).unwrap();
        let one = run_attack(p.fused(), &resolved.observations, rows, &resolved.config, 1, NEVER).unwrap();
        for threads in [2, 3] {
            let many = run_attack(p.fused(), &resolved.observations, rows, &resolved.config, threads, NEVER).unwrap();
            assert_eq!(bits(&many.adversarial), bits(&one.adversarial), "{name} / {threads} threads");
            assert_eq!(many.nan_gradients, one.nan_gradients, "{name} / {threads} threads");
            assert_eq!(many.clean, one.clean, "{name} / {threads} threads");
        }
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let cancel_later = || calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed) > 12;
        let e = run_attack(p.fused(), &resolved.observations, rows, &resolved.config, 2, &cancel_later).unwrap_err();
        assert!(e.to_string().contains("cancelled"), "{name}: {e}");
    }
}

/// A policy whose input gradient is NaN for a row wherever that row's first value has some
/// bits (about one value in seven): a pure function of the input, as every backend is.
fn nan_where_first_value(inner: &dyn DifferentiablePolicy) -> Poisoned<'_, impl Fn(&[f32], usize, &mut [f32]) + Send + Sync> {
    let d = inner.model().obs_dim();
    Poisoned {
        inner,
        poison: move |obs: &[f32], rows: usize, g: &mut [f32]| {
            for r in 0..rows {
                if obs[r * d].to_bits().is_multiple_of(7) {
                    g[r * d + 1] = f32::NAN;
                }
            }
        },
    }
}

/// Rows whose steps came back to where they were two steps before stop being stepped
/// (`AttackConfig::settle`): the same bytes, NaN counts and clean outputs as every step computed,
/// for the attacks whose steps are a map (every divergence, TPGD, a discrete policy's PGD), on
/// every architecture, both norms, in blocks and over threads; fewer row-steps where rows
/// settled; every step for the attacks that draw per step or carry momentum.
#[test]
fn settled_rows_give_the_answer_of_every_step() {
    let mut settled_somewhere = 0;
    for (arch, model) in architectures() {
        let p = LoadedPolicy::new(model).unwrap();
        let d = p.model().obs_dim();
        let categorical = p.model().kind() == rlattack::engine::model::DistKind::Categorical;
        let rows = 150; // three blocks of the attack loop, the last one partial
        let obs = observations(rows, d, 5);
        let mut cases: Vec<(&str, Option<&str>, bool)> =
            vec![("dapgd", Some("bhattacharyya"), true), ("dapgd", Some("kl"), true), ("tpgd", None, true), ("mifgsm", None, false)];
        if !categorical {
            cases.extend([("dapgd", Some("wasserstein"), true), ("dapgd", Some("js"), true), ("pgd", None, false)]);
        } else {
            cases.push(("pgd", None, true));
        }
        let normalized = p.model().normalizer.is_some();
        for (name, divergence, a_map) in cases {
            for (norm, space) in [("linf", "raw"), ("l2", "raw"), ("linf", "normalized")] {
                if space == "normalized" && !normalized {
                    continue;
                }
                let mut req = request(name, &obs, d);
                req.iterations = Some(60);
                req.norm = Some(norm.into());
                req.budget_space = Some(space.into());
                req.divergence = divergence.map(String::from);
                let what = format!("{arch} / {name} {divergence:?} {norm} {space}");
                let mut cfg = req.resolve(p.model(), &Limits::default()).unwrap_or_else(|e| panic!("{what}: {e}")).config;
                assert!(cfg.settle, "settling is the default");
                let poisoned = nan_where_first_value(p.fused());
                let (fused, candle): (&dyn DifferentiablePolicy, &dyn DifferentiablePolicy) = (p.fused(), p.backend(Backend::Candle));
                let mut runs = vec![(fused, 1), (fused, 2), (&poisoned as &dyn DifferentiablePolicy, 1)];
                if name == "dapgd" && norm == "linf" && space == "raw" {
                    runs.push((candle, 1));
                }
                for (policy, threads) in runs {
                    cfg.settle = true;
                    let settled = run_attack(policy, &obs, rows, &cfg, threads, NEVER).unwrap_or_else(|e| panic!("{what}: {e}"));
                    cfg.settle = false;
                    let every = run_attack(policy, &obs, rows, &cfg, threads, NEVER).unwrap();
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&settled.adversarial), bits(&every.adversarial), "{what}, {threads} threads");
                    assert_eq!(settled.nan_gradients, every.nan_gradients, "{what}, {threads} threads");
                    let (sc, ec) = (settled.clean.unwrap(), every.clean.unwrap());
                    assert_eq!((bits(&sc.primary), bits(&sc.log_std), sc.rows), (bits(&ec.primary), bits(&ec.log_std), ec.rows), "{what}");
                    assert_eq!(every.row_steps, rows as u64 * 60, "{what}");
                    if a_map {
                        settled_somewhere += (settled.row_steps < every.row_steps) as usize;
                    } else {
                        assert_eq!(settled.row_steps, every.row_steps, "{what}: not a map, so every step");
                    }
                }
            }
        }
    }
    assert!(settled_somewhere >= 20, "rows settled in only {settled_somewhere} of the cases");
}

/// PA-AD's actor (its steps a map of the iterate: the direction is fixed per row) settles too,
/// with every step's answer.
#[test]
fn pa_ad_actor_settles_with_every_steps_answer() {
    let p = normalized_policy();
    let (d, act, rows) = (p.model().obs_dim(), p.model().act_dim(), 70);
    let obs = observations(rows, d, 21);
    let guide: Vec<f32> = (0..rows)
        .flat_map(|r| {
            let a = r as f32 * 0.7;
            [a.cos(), a.sin()]
        })
        .collect();
    assert_eq!(act, 2);
    let mut cfg = AttackConfig::builder(AttackKind::PaAd, d).iterations(80).guide(guide, act).build().unwrap();
    let settled = run_attack(p.fused(), &obs, rows, &cfg, 1, NEVER).unwrap();
    cfg.settle = false;
    let every = run_attack(p.fused(), &obs, rows, &cfg, 1, NEVER).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&settled.adversarial), bits(&every.adversarial));
    assert_eq!(settled.nan_gradients, every.nan_gradients);
    assert!(settled.row_steps < every.row_steps, "no PA-AD row settled in 80 steps ({} row-steps)", settled.row_steps);
}
