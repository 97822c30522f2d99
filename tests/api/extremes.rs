//! Rule: every number that leaves the service is finite. Policies made of finite but extreme
//! values (weights up to 3.4e38, squash bounds near ±f32::MAX, normalizer stds from 1e-30 to
//! 3e38, clamped and unclamped log-std heads) and extreme requests (observations near f32::MAX,
//! ε up to 1e6 in raw and normalized units) are generated and run through every answer the
//! service builds: `/v1/act` (both modes), `/v1/divergence` and every attack. Each outcome must
//! be a refusal of the user's input (the 4xx classes) or an answer whose JSON reads back into its
//! typed form (a `null` where a number belongs does not) and whose adversarial rows lie in the
//! ε-ball (checked here in f64, independently of the engine's own check).

use proptest::prelude::*;
use rlattack::api::matrix::Batch;
use rlattack::api::ops::{self, ActRequest, ActResponse, DivergenceRequest, DivergenceResponse};
use rlattack::api::request::{AttackRequest, AttackResponse, Limits};
use rlattack::api::run_attack_request;
use rlattack::engine::attack::AttackKind;
use rlattack::engine::init::{init_policy, InitSpec};
use rlattack::engine::model::{Activation, Head, LogStd, LogStdClamp, PolicyModel};
use rlattack::engine::LoadedPolicy;
use rlattack::Error;

const NEVER: &(dyn Fn() -> bool + Sync) = &|| false;

fn limits() -> Limits {
    Limits { max_rows: 64, max_iterations: 100, max_work: 10_000 }
}

/// The outcome is a refusal of the input (a 4xx), never an internal error or a budget violation.
fn refused_for_the_input(e: &Error) -> bool {
    matches!(e, Error::InvalidInput { .. } | Error::UnknownName { .. } | Error::LimitExceeded { .. } | Error::PolicyFormat { .. })
}

/// The answer as a client reads it: JSON text parsed back into the typed answer. A non-finite
/// number is written as `null`, which does not parse where a number belongs.
fn round_trip<T: serde::Serialize + serde::de::DeserializeOwned>(answer: &T) -> T {
    let text = serde_json::to_string(answer).unwrap();
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("the answer does not read back ({e}): {}", &text[..text.len().min(400)]))
}

#[derive(Debug, Clone)]
struct Case {
    obs: usize,
    hidden: Vec<usize>,
    act: usize,
    relu: bool,
    head: u8,
    weight_scale: f32,
    bound: f32,
    std: f32,
    clip: Option<f32>,
    obs_value: f32,
    epsilon: f64,
    normalized: bool,
    attack: usize,
}

fn extreme_f32() -> impl Strategy<Value = f32> {
    prop::sample::select(vec![1.0f32, 1e10, 1e19, 1e30, 3.0e38, f32::MAX])
}

fn case() -> impl Strategy<Value = Case> {
    (
        (1usize..5, prop::collection::vec(1usize..6, 0..3), 1usize..4, any::<bool>(), 0u8..5),
        (extreme_f32(), extreme_f32(), prop::sample::select(vec![1e-30f32, 1e-3, 1.0, 1e20, 3.0e38])),
        (prop::option::of(prop::sample::select(vec![1.0f32, 1e30, f32::MAX])), prop::sample::select(vec![0.0f32, -1.0, 1e20, 3.0e38, -f32::MAX])),
        // The gradient attacks (the first ten; the learned ones need an adversary: `adversaries`).
        (prop::sample::select(vec![0.0f64, 0.1, 1e6]), any::<bool>(), 0usize..10),
    )
        .prop_map(|((obs, hidden, act, relu, head), (weight_scale, bound, std), (clip, obs_value), (epsilon, normalized, attack))| Case {
            obs,
            hidden,
            act,
            relu,
            head,
            weight_scale,
            bound,
            std,
            clip,
            obs_value,
            epsilon,
            normalized,
            attack,
        })
}

/// head: 0 gaussian, 1 state-dependent without clamp, 2 with SAC's clamp, 3 squashed with
/// bounds ±bound, 4 categorical.
fn model(c: &Case) -> PolicyModel {
    let spec = InitSpec {
        obs_dim: c.obs,
        hidden: c.hidden.clone(),
        act_dim: c.act,
        activation: if c.relu { Activation::Relu } else { Activation::Tanh },
        categorical: c.head == 4,
        log_std: -0.5,
        state_dependent_std: matches!(c.head, 1..=3),
        squash: c.head == 3,
        action_bounds: (c.head == 3).then(|| (vec![-c.bound; c.act], vec![c.bound; c.act])),
        normalizer: Some((vec![c.std; c.obs], c.clip)),
        seed: 5,
    };
    let mut m = init_policy(&spec);
    for l in &mut m.layers {
        l.weight.iter_mut().for_each(|w| *w *= c.weight_scale);
    }
    if let Head::Gaussian { log_std: LogStd::StateDependent { head, clamp }, .. } = &mut m.head {
        head.weight.iter_mut().for_each(|w| *w *= c.weight_scale);
        *clamp = (c.head != 1).then_some(LogStdClamp::SAC);
    }
    m
}

fn check_ball(resp: &AttackResponse, x0: &[Vec<f64>], eps: &[f64]) {
    for (r, (adv, clean)) in resp.adversarial_observations.iter().zip(x0).enumerate() {
        for (i, (a, c)) in adv.iter().zip(clean).enumerate() {
            assert!(a.is_finite(), "row {r} dim {i} not finite");
            let d = (*a as f64 - c).abs();
            assert!(d <= eps[i] * (1.0 + 1e-6) + 4.0 * f32::EPSILON as f64 * c.abs().max(1e-30), "row {r} dim {i}: |δ| = {d} > ε = {}", eps[i]);
        }
    }
}

/// What one generated case came to, per answer kind.
#[derive(Default, Debug)]
struct Tally {
    refused_at_load: usize,
    answered: usize,
    refused: usize,
}

/// Runs one case through act (both modes), divergence and its attack, checking every outcome.
fn run_case(c: &Case, tally: &mut Tally) -> Result<(), TestCaseError> {
    let policy = match LoadedPolicy::new(model(c)) {
        Ok(p) => p,
        // Refused when it is loaded: the upload's 422/413, which is an answer too.
        Err(e) => {
            prop_assert!(refused_for_the_input(&e), "load: {e:?}");
            tally.refused_at_load += 1;
            return Ok(());
        }
    };
    let net = policy.fused();
    let rows: Vec<Vec<f64>> =
        vec![vec![c.obs_value as f64; c.obs], (0..c.obs).map(|i| if i % 2 == 0 { 0.5 } else { -(c.obs_value as f64) }).collect()];
    let mut outcome = |r: Result<(), Error>, what: &str| -> Result<(), TestCaseError> {
        match r {
            Ok(()) => tally.answered += 1,
            Err(e) => {
                prop_assert!(refused_for_the_input(&e), "{what}: {e:?}");
                tally.refused += 1;
            }
        }
        Ok(())
    };
    for mode in ["deterministic", "sample"] {
        let req = ActRequest { policy: None, observations: Batch::from_rows(&rows).unwrap(), mode: Some(mode.into()), seed: None };
        outcome(ops::act(net, &req, &limits(), NEVER).map(|a| drop::<ActResponse>(round_trip(&a))), mode)?;
    }
    let req = DivergenceRequest {
        policy: None,
        p_observations: Batch::from_rows(&rows).unwrap(),
        q_observations: Batch::from_rows(rows.iter().rev()).unwrap(),
        js_samples: Some(16),
        seed: None,
    };
    outcome(ops::divergence(net, &req, &limits(), NEVER).map(|d| drop::<DivergenceResponse>(round_trip(&d))), "divergence")?;
    let attack = AttackKind::NAMES[c.attack];
    let mut body = serde_json::json!({"observations": rows, "attack": attack, "epsilon": c.epsilon,
        "budget_space": if c.normalized { "normalized" } else { "raw" }, "js_samples": 8});
    if !matches!(attack, "none" | "random" | "fgsm") {
        body["iterations"] = serde_json::json!(2);
    }
    let req: AttackRequest = serde_json::from_value(body).unwrap();
    let answer = run_attack_request(&policy, &req, &limits(), 1, NEVER).map(|resp| {
        let back: AttackResponse = round_trip(&resp);
        let scale = if c.normalized { c.std as f64 } else { 1.0 };
        check_ball(&back, &rows, &vec![c.epsilon as f32 as f64 * scale; c.obs]);
    });
    outcome(answer, attack)
}

#[test]
fn extreme_finite_policies_and_requests_answer_finite_numbers_or_a_4xx() {
    let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig { cases: 600, ..ProptestConfig::default() });
    let tally = std::cell::RefCell::new(Tally::default());
    runner.run(&case(), |c| run_case(&c, &mut tally.borrow_mut())).unwrap();
    let t = tally.into_inner();
    // The generator reaches every outcome: some policies refused at load, many answers, and
    // refusals of requests among them (else the extremes would not be extreme).
    assert!(t.refused_at_load > 0 && t.refused > 50 && t.answered > 500, "{t:?}");
}

/// The audit's cases, by name: a policy that overflows f32 answers 422 naming the row, never a
/// `null`; bounds whose width overflows are refused at load; ε·std = inf is a 422 on `epsilon`.
#[test]
fn the_audits_extreme_policies_are_refused_with_a_reason() {
    let base = InitSpec { normalizer: None, ..crate::common::spec(3, &[4], 2) };
    // Weights of 3e38: the policy loads (its output at 0 is finite), and act refuses the row.
    let mut big = init_policy(&base);
    big.layers[1].weight.iter_mut().for_each(|w| *w = 3.0e38);
    match LoadedPolicy::new(big) {
        Ok(p) => {
            let req = ActRequest { policy: None, observations: Batch::from_rows([[1.0, 2.0, 3.0]]).unwrap(), mode: None, seed: None };
            let e = ops::act(p.fused(), &req, &limits(), NEVER).unwrap_err();
            assert_eq!(e.field(), Some("observations[0]"), "{e}");
        }
        Err(e) => assert!(e.to_string().contains("beyond") || e.to_string().contains("f32"), "{e}"),
    }
    // Squash bounds of ±3e38: high − low overflows.
    let squashed = init_policy(&InitSpec { squash: true, action_bounds: Some((vec![-3.0e38; 2], vec![3.0e38; 2])), ..base.clone() });
    let e = LoadedPolicy::new(squashed).err().expect("refused");
    assert!(matches!(e, Error::PolicyFormat { .. }) && e.to_string().contains("high − low"), "{e}");
    // A normalizer std of 3e38 and a normalized ε of 2: ε·std is infinite (ε = 0.1 is 3e37, fine).
    let wide = LoadedPolicy::new(init_policy(&InitSpec { normalizer: Some((vec![3.0e38; 3], None)), ..base.clone() })).unwrap();
    let req: AttackRequest = serde_json::from_value(
        serde_json::json!({"observations": [[0.0, 0.0, 0.0]], "attack": "fgsm", "epsilon": 2.0, "budget_space": "normalized"}),
    )
    .unwrap();
    let e = run_attack_request(&wide, &req, &limits(), 1, NEVER).unwrap_err();
    assert_eq!((e.error_type(), e.field()), ("invalid_input", Some("epsilon")), "{e}");
    // Observations at f32::MAX moved by ε leave f32: 422 on the observation, not a 500.
    let plain = LoadedPolicy::new(init_policy(&InitSpec { normalizer: Some((vec![1e33; 3], None)), ..base.clone() })).unwrap();
    let req: AttackRequest = serde_json::from_value(
        serde_json::json!({"observations": [[3.4e38, 0.0, 0.0]], "attack": "pgd", "epsilon": 1e5, "budget_space": "normalized"}),
    )
    .unwrap();
    let e = run_attack_request(&plain, &req, &limits(), 1, NEVER).unwrap_err();
    assert_eq!(e.field(), Some("observations[0][0]"), "{e}");
}

/// A normalized budget on a policy without a normalizer, and TPGD on one action dimension, are
/// refused with the reason (they used to run as raw units and as a no-op).
#[test]
fn silent_budgets_and_no_op_attacks_are_refused() {
    let p = LoadedPolicy::new(init_policy(&crate::common::spec(3, &[4], 1))).unwrap();
    let run = |body: serde_json::Value| run_attack_request(&p, &serde_json::from_value(body).unwrap(), &limits(), 1, NEVER);
    let e = run(serde_json::json!({"observations": [[0.0, 0.0, 0.0]], "attack": "fgsm", "budget_space": "normalized"})).unwrap_err();
    assert_eq!(e.field(), Some("budget_space"), "{e}");
    assert!(e.to_string().contains("no observation normalizer"), "{e}");
    let e = run(serde_json::json!({"observations": [[0.0, 0.0, 0.0]], "attack": "tpgd"})).unwrap_err();
    assert_eq!(e.field(), Some("attack"), "{e}");
    assert!(e.to_string().contains("constant"), "{e}");
    // Raw budgets and DAPGD on the same policy run.
    assert!(run(serde_json::json!({"observations": [[0.0, 0.0, 0.0]], "attack": "dapgd", "iterations": 3})).is_ok());
}
