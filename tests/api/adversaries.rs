//! Learned adversaries (SA-RL, PA-AD) run by the engine: the SA-RL perturbation is exactly
//! ε·tanh(u(s)) within the bounds, PA-AD's actor objective has the gradient finite differences
//! give and the actor raises it, every answer keeps its ε-ball and its bytes, and an adversary
//! that does not fit the request (kind, victim, dimensions, budget space, norm) is refused
//! naming the field, while one trained for another ε runs and the answer says so.

use rlattack::api::request::{AttackRequest, AttackResponse, Limits};
use rlattack::api::{run_attack_request, run_attack_request_with};
use rlattack::engine::adversary::{AdversarySpec, LoadedAdversary};
use rlattack::engine::attack::{action_direction_gradient, action_direction_objective};
use rlattack::engine::init::{init_policy, InitSpec};
use rlattack::engine::model::{DifferentiablePolicy, PolicyModel};
use rlattack::engine::LoadedPolicy;
use serde_json::json;

const NEVER: &(dyn Fn() -> bool + Sync) = &|| false;
const VICTIM_SHA: &str = "5f1c9e0c6a4b1d2e3f40516273849a0b1c2d3e4f5061728394a5b6c7d8e9f0a1";

fn victim(squash: bool) -> LoadedPolicy {
    let spec = InitSpec {
        normalizer: Some(((0..5).map(|i| 0.5 + 0.25 * i as f32).collect(), None)),
        squash,
        action_bounds: squash.then(|| (vec![-2.0, -1.0], vec![2.0, 3.0])),
        ..crate::common::spec(5, &[16], 2)
    };
    LoadedPolicy::new(init_policy(&spec)).unwrap()
}

fn adversary(kind: &str, out: usize, epsilon: f64, budget_space: &str, seed: u64) -> LoadedAdversary {
    let mut m: PolicyModel = init_policy(&InitSpec { seed, ..crate::common::spec(5, &[12], out) });
    // Larger weights than Linear's default: outputs reach tanh's saturation on some dimensions.
    m.layers.iter_mut().for_each(|l| l.weight.iter_mut().for_each(|w| *w *= 4.0));
    let spec =
        AdversarySpec { kind: kind.into(), objective: "reward".into(), epsilon, budget_space: budget_space.into(), victim_sha256: VICTIM_SHA.into() };
    m.provenance.metadata = spec.to_metadata();
    LoadedAdversary::new(m).unwrap()
}

fn request(body: serde_json::Value) -> AttackRequest {
    serde_json::from_value(body).unwrap()
}

fn limits() -> Limits {
    Limits { max_rows: 256, max_iterations: 1000, max_work: 1_000_000 }
}

fn run(p: &LoadedPolicy, a: &LoadedAdversary, body: serde_json::Value) -> rlattack::Result<AttackResponse> {
    run_attack_request_with(p, Some(a.as_ref("adv", VICTIM_SHA)), &request(body), &limits(), 1, NEVER)
}

fn obs(rows: usize) -> Vec<Vec<f64>> {
    crate::common::observations(rows, 5, 9).chunks(5).map(|c| c.iter().map(|v| *v as f64).collect()).collect()
}

#[test]
fn sa_rl_perturbs_by_epsilon_tanh_of_the_adversary_within_the_bounds() {
    let p = victim(false);
    let a = adversary("sa-rl", 5, 0.1, "normalized", 3);
    // Some rows near the bounds, so that the clamp into them is exercised too.
    let x0: Vec<Vec<f64>> = obs(9).iter().map(|r| r.iter().map(|v| (v * 2.5).clamp(-2.95, 2.95)).collect()).collect();
    let resp = run(
        &p,
        &a,
        json!({"observations": x0, "attack": "sa-rl", "adversary": "adv", "epsilon": 0.1, "budget_space": "normalized",
        "obs_low": -3.0, "obs_high": 3.0}),
    )
    .unwrap();
    let flat: Vec<f32> = x0.iter().flatten().map(|v| *v as f32).collect();
    let u = a.net.fused().forward(&flat, 9).unwrap().primary;
    let std = &p.model().normalizer.as_ref().unwrap().std;
    for (r, row) in resp.adversarial_observations.iter().enumerate() {
        for i in 0..5 {
            let (x, e) = (flat[r * 5 + i], 0.1f32 * std[i]);
            let want = (x + e * u[r * 5 + i].tanh()).max((x - e).max(-3.0)).min((x + e).min(3.0));
            assert_eq!(row[i].to_bits(), want.to_bits(), "row {r} dim {i}");
        }
    }
    let adv = resp.parameters.adversary.as_ref().unwrap();
    assert_eq!((adv.id.as_str(), adv.objective.as_str(), adv.note.as_ref()), ("adv", "reward", None));
    // Seeded bytes: the same request gives the same answer, and a row alone is the same row.
    let again = run(
        &p,
        &a,
        json!({"observations": x0, "attack": "sa-rl", "adversary": "adv", "epsilon": 0.1, "budget_space": "normalized",
        "obs_low": -3.0, "obs_high": 3.0}),
    )
    .unwrap();
    assert_eq!(serde_json::to_string(&again.adversarial_observations).unwrap(), serde_json::to_string(&resp.adversarial_observations).unwrap());
    let alone = run(
        &p,
        &a,
        json!({"observations": [x0[4]], "attack": "sa-rl", "adversary": "adv", "epsilon": 0.1, "budget_space": "normalized",
        "obs_low": -3.0, "obs_high": 3.0}),
    )
    .unwrap();
    assert_eq!(alone.adversarial_observations[0], resp.adversarial_observations[4]);
}

/// Rows split over threads and 64-row blocks get their own adversary output: every row of a
/// 200-row batch on 4 threads is the same bytes as that row alone, for both kinds.
#[test]
fn learned_attacks_give_a_row_the_same_bytes_alone_or_in_a_threaded_batch() {
    let p = victim(false);
    let x0 = obs(200);
    for (kind, a) in [("sa-rl", adversary("sa-rl", 5, 0.1, "raw", 3)), ("pa-ad", adversary("pa-ad", 2, 0.1, "raw", 5))] {
        let body = |rows: &[Vec<f64>]| json!({"observations": rows, "attack": kind, "adversary": "adv", "epsilon": 0.1});
        let r = a.as_ref("adv", VICTIM_SHA);
        let batch = run_attack_request_with(&p, Some(r), &request(body(&x0)), &limits(), 4, NEVER).unwrap();
        for i in [0, 63, 64, 130, 199] {
            let alone = run(&p, &a, body(&x0[i..i + 1])).unwrap();
            assert_eq!(alone.adversarial_observations[0], batch.adversarial_observations[i], "{kind} row {i}");
        }
    }
}

/// A learned attack that leaves out ε and the budget space runs at the adversary's own.
/// The racecar trainer builds learned attacks in code (`AttackConfig::builder(..).guide(..)`):
/// with the adversary's mean as the guide, the built attack gives the bytes the request path
/// gives, so an adversary meets in training exactly the attack it is served with. Without a
/// guide the builder refuses a learned kind, naming the field.
#[test]
fn a_built_learned_attack_is_the_served_one() {
    use rlattack::engine::attack::{run_attack, AttackConfig, AttackKind};
    let p = victim(false);
    let x0 = obs(7);
    let flat: Vec<f32> = x0.iter().flatten().map(|v| *v as f32).collect();
    for (kind, kind_name, out) in [(AttackKind::SaRl, "sa-rl", 5), (AttackKind::PaAd, "pa-ad", 2)] {
        let a = adversary(kind_name, out, 0.1, "normalized", 5);
        let mut body = json!({"observations": x0, "attack": kind_name, "adversary": "adv", "epsilon": 0.1, "budget_space": "normalized", "seed": 77});
        // SA-RL takes no iterations or step size.
        if kind == AttackKind::PaAd {
            body["iterations"] = json!(3);
            body["alpha"] = json!(0.03);
        }
        let served = run(&p, &a, body).unwrap();
        let guide = a.net.fused().forward(&flat, 7).unwrap().primary;
        let cfg = AttackConfig::builder(kind, 5)
            .epsilon(0.1)
            .alpha(0.03)
            .iterations(3)
            .scale(p.model().obs_scale())
            .seed(77)
            .guide(guide, out)
            .build()
            .unwrap();
        let built = run_attack(p.fused(), &flat, 7, &cfg, 1, NEVER).unwrap();
        let served_flat: Vec<u32> = served.adversarial_observations.iter().flatten().map(|v| v.to_bits()).collect();
        assert_eq!(built.adversarial.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), served_flat, "{kind_name}");
        let refused = AttackConfig::builder(kind, 5).build().unwrap_err();
        assert_eq!(refused.field(), Some("attack"), "{refused}");
        assert!(refused.to_string().contains("learned adversary"), "{refused}");
    }
}

/// An adversary with action bounds (an SB3 PPO's Box space) acts with its mean clipped into
/// them, as SB3's `predict` does; a squashed one is refused.
#[test]
fn a_bounded_adversary_acts_with_its_clipped_mean() {
    let p = victim(false);
    let mut m: PolicyModel =
        init_policy(&InitSpec { seed: 6, action_bounds: Some((vec![-0.3; 5], vec![0.2; 5])), ..crate::common::spec(5, &[12], 5) });
    m.layers.iter_mut().for_each(|l| l.weight.iter_mut().for_each(|w| *w *= 4.0));
    let spec = AdversarySpec {
        kind: "sa-rl".into(),
        objective: "reward".into(),
        epsilon: 0.1,
        budget_space: "raw".into(),
        victim_sha256: VICTIM_SHA.into(),
    };
    m.provenance.metadata = spec.to_metadata();
    let a = LoadedAdversary::new(m.clone()).unwrap();
    let x0 = obs(8);
    let flat: Vec<f32> = x0.iter().flatten().map(|v| *v as f32).collect();
    let mean = a.net.fused().forward(&flat, 8).unwrap().primary;
    assert!(mean.iter().any(|u| *u > 0.2) && mean.iter().any(|u| *u < -0.3), "the fixture's mean leaves the bounds");
    let r = run(&p, &a, json!({"observations": x0, "attack": "sa-rl", "adversary": "adv", "epsilon": 0.1})).unwrap();
    for (k, (got, x)) in r.adversarial_observations.iter().flatten().zip(&flat).enumerate() {
        let want = x + 0.1f32 * mean[k].clamp(-0.3, 0.2).tanh();
        assert_eq!(got.to_bits(), want.to_bits(), "value {k}");
    }
    let mut squashed = m;
    squashed.head = match squashed.head {
        rlattack::engine::model::Head::Gaussian { log_std, action_bounds, .. } => {
            rlattack::engine::model::Head::Gaussian { log_std, squash: true, action_bounds }
        }
        h => h,
    };
    assert!(LoadedAdversary::new(squashed).err().unwrap().to_string().contains("squash"));
}

/// `adversary_output` carries the adversary's output instead of naming a served adversary (an
/// adversary environment sends it while it trains one): the same output gives the same bytes as
/// the served adversary whose output it is. Wrong rows, widths, numbers, or both fields at once
/// are refused naming the field.
#[test]
fn an_adversary_output_runs_as_the_served_adversary_would() {
    let p = victim(false);
    let x0 = obs(6);
    let flat: Vec<f32> = x0.iter().flatten().map(|v| *v as f32).collect();
    for (kind, out) in [("sa-rl", 5), ("pa-ad", 2)] {
        let a = adversary(kind, out, 0.1, "normalized", 9);
        let u = a.net.fused().forward(&flat, 6).unwrap().primary;
        let rows: Vec<Vec<f64>> = u.chunks(out).map(|c| c.iter().map(|v| *v as f64).collect()).collect();
        let body = json!({"observations": x0, "attack": kind, "epsilon": 0.1, "budget_space": "normalized", "seed": 4});
        let mut named = body.clone();
        named["adversary"] = json!("adv");
        let mut carried = body.clone();
        carried["adversary_output"] = json!(rows);
        let served = run(&p, &a, named).unwrap();
        let given = run_attack_request(&p, &request(carried.clone()), &limits(), 1, NEVER).unwrap();
        assert_eq!(served.adversarial_observations, given.adversarial_observations, "{kind}");
        assert!(given.parameters.adversary.is_none(), "no served adversary ran");
        let refuse = |patch: serde_json::Value, field: &str| {
            let mut b = carried.clone();
            b.as_object_mut().unwrap().extend(patch.as_object().unwrap().clone());
            let e = run_attack_request(&p, &request(b), &limits(), 1, NEVER).unwrap_err();
            assert_eq!(e.field(), Some(field), "{kind}: {e}");
        };
        refuse(json!({"adversary_output": rows[..5].to_vec()}), "adversary_output");
        refuse(json!({"adversary_output": vec![vec![0.5; out + 1]; 6]}), "adversary_output[0]");
        let mut huge = rows.clone();
        huge[2][1] = 1e39;
        refuse(json!({ "adversary_output": huge }), "adversary_output[2][1]");
        refuse(json!({"adversary": "adv"}), "adversary_output");
    }
    // A gradient attack takes no adversary output.
    let e = run_attack_request(
        &p,
        &request(json!({"observations": x0, "attack": "pgd", "adversary_output": vec![vec![0.0; 5]; 6]})),
        &limits(),
        1,
        NEVER,
    )
    .unwrap_err();
    assert_eq!(e.field(), Some("adversary_output"), "{e}");
}

#[test]
fn a_learned_attack_defaults_to_the_adversarys_budget() {
    let p = victim(false);
    let a = adversary("sa-rl", 5, 0.03, "normalized", 3);
    let r = run(&p, &a, json!({"observations": obs(2), "attack": "sa-rl", "adversary": "adv"})).unwrap();
    assert_eq!(r.parameters.budget_space, "normalized");
    assert_eq!(serde_json::to_value(&r.parameters.epsilon).unwrap(), json!(0.03));
    assert_eq!(r.parameters.adversary.unwrap().note, None);
}

/// dL/d(mean) of PA-AD's actor objective against central differences of the objective itself,
/// on an unsquashed and a squashed-with-bounds victim.
#[test]
fn pa_ad_objective_gradient_matches_finite_differences() {
    for squash in [false, true] {
        let p = victim(squash);
        let m = p.model();
        let mut rng = rlattack::engine::Rng::new(4);
        for _ in 0..20 {
            let clean: Vec<f32> = (0..2).map(|_| rng.normal() as f32).collect();
            let mean: Vec<f32> = clean.iter().map(|c| c + 0.3 * rng.normal() as f32).collect();
            let v = {
                let raw = [rng.normal() as f32, rng.normal() as f32];
                let n = (raw[0] * raw[0] + raw[1] * raw[1]).sqrt();
                [raw[0] / n, raw[1] / n]
            };
            let mut g = [0.0f32; 2];
            action_direction_gradient(m, &clean, &mean, &v, &mut g);
            for i in 0..2 {
                let h = 1e-3f32;
                let (mut up, mut down) = (mean.clone(), mean.clone());
                up[i] += h;
                down[i] -= h;
                let fd = (action_direction_objective(m, &clean, &up, &v) - action_direction_objective(m, &clean, &down, &v)) / (2.0 * h as f64);
                assert!((fd - g[i] as f64).abs() <= 2e-2 * (1.0 + fd.abs()), "squash {squash}, dim {i}: analytic {} vs fd {fd}", g[i]);
            }
        }
    }
}

/// The actor raises the objective: N steps reach more than one, on average, and every row keeps
/// its ε-ball.
#[test]
fn pa_ad_moves_the_action_along_the_directors_direction() {
    let p = victim(false);
    let a = adversary("pa-ad", 2, 0.2, "raw", 5);
    let x0 = obs(32);
    let flat: Vec<f32> = x0.iter().flatten().map(|v| *v as f32).collect();
    let clean = p.fused().forward(&flat, 32).unwrap();
    let dirs = a.net.fused().forward(&flat, 32).unwrap().primary;
    let score = |resp: &AttackResponse| -> f64 {
        let adv: Vec<f32> = resp.adversarial_observations.iter().flatten().copied().collect();
        let out = p.fused().forward(&adv, 32).unwrap();
        (0..32)
            .map(|r| {
                let d = &dirs[r * 2..r * 2 + 2];
                let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
                action_direction_objective(p.model(), clean.row_primary(r), out.row_primary(r), &[d[0] / n, d[1] / n])
            })
            .sum::<f64>()
            / 32.0
    };
    let one = run(&p, &a, json!({"observations": x0, "attack": "pa-ad", "adversary": "adv", "epsilon": 0.2, "iterations": 1, "alpha": 0.2})).unwrap();
    let many =
        run(&p, &a, json!({"observations": x0, "attack": "pa-ad", "adversary": "adv", "epsilon": 0.2, "iterations": 30, "alpha": 0.02})).unwrap();
    assert!(score(&many) > score(&one), "30 steps {} vs the paper's one {}", score(&many), score(&one));
    assert!(score(&one) > 0.0);
    for resp in [&one, &many] {
        for (row, clean) in resp.adversarial_observations.iter().zip(&x0) {
            assert!(row.iter().zip(clean).all(|(a, c)| (*a as f64 - c).abs() <= 0.2 * (1.0 + 1e-6)));
        }
    }
}

#[test]
fn adversaries_that_do_not_fit_are_refused_naming_the_field() {
    let p = victim(false);
    let sa = adversary("sa-rl", 5, 0.1, "raw", 3);
    let field = |r: rlattack::Result<AttackResponse>| r.err().map(|e| (e.field().map(str::to_string), e.to_string())).unwrap();
    let x = obs(2);
    // No adversary, or one given to a gradient attack.
    let (f, _) = field(run_attack_request(&p, &request(json!({"observations": x, "attack": "sa-rl", "adversary": "adv"})), &limits(), 1, NEVER));
    assert_eq!(f.as_deref(), Some("adversary"));
    let (f, m) = field(run_attack_request(&p, &request(json!({"observations": x, "attack": "sa-rl"})), &limits(), 1, NEVER));
    assert_eq!(f.as_deref(), Some("adversary"), "{m}");
    let (f, m) = field(run(&p, &sa, json!({"observations": x, "attack": "pgd", "adversary": "adv"})));
    assert!(f.as_deref() == Some("adversary") && m.contains("does not apply"), "{m}");
    // Another kind, another victim, other dimensions, another budget space, l2.
    let (f, m) = field(run(&p, &sa, json!({"observations": x, "attack": "pa-ad", "adversary": "adv"})));
    assert!(f.as_deref() == Some("adversary") && m.contains("sa-rl adversary"), "{m}");
    let zeros = "0".repeat(64);
    let other = sa.as_ref("adv", &zeros);
    let e =
        run_attack_request_with(&p, Some(other), &request(json!({"observations": x, "attack": "sa-rl", "adversary": "adv"})), &limits(), 1, NEVER)
            .unwrap_err();
    assert!(e.field() == Some("adversary") && e.to_string().contains("trained against"), "{e}");
    let wide = adversary("sa-rl", 2, 0.1, "raw", 3);
    let (f, m) = field(run(&p, &wide, json!({"observations": x, "attack": "sa-rl", "adversary": "adv"})));
    assert!(f.as_deref() == Some("adversary") && m.contains("outputs"), "{m}");
    let (f, m) = field(run(&p, &sa, json!({"observations": x, "attack": "sa-rl", "adversary": "adv", "budget_space": "normalized"})));
    assert!(f.as_deref() == Some("adversary") && m.contains("budget space"), "{m}");
    let (f, _) = field(run(&p, &sa, json!({"observations": x, "attack": "sa-rl", "adversary": "adv", "norm": "l2"})));
    assert_eq!(f.as_deref(), Some("norm"));
    // Another ε: it runs, and the answer says so.
    let r = run(&p, &sa, json!({"observations": x, "attack": "sa-rl", "adversary": "adv", "epsilon": 0.05})).unwrap();
    assert_eq!(r.parameters.adversary.unwrap().note.as_deref(), Some("trained for ε = 0.1, run at ε = 0.05"));
    // PA-AD on a categorical victim.
    let cat = LoadedPolicy::new(init_policy(&InitSpec { categorical: true, ..crate::common::spec(5, &[8], 3) })).unwrap();
    let pa = adversary("pa-ad", 3, 0.1, "raw", 2);
    let (f, _) = field(run(&cat, &pa, json!({"observations": x, "attack": "pa-ad", "adversary": "adv"})));
    assert_eq!(f.as_deref(), Some("attack"));
}

/// What an adversary file must say: every key, each by its rule; a policy file is not one.
#[test]
fn adversary_metadata_is_read_by_its_rules() {
    let good =
        AdversarySpec { kind: "pa-ad".into(), objective: "cost".into(), epsilon: 0.1, budget_space: "raw".into(), victim_sha256: VICTIM_SHA.into() };
    assert_eq!(AdversarySpec::from_metadata(&good.to_metadata()).unwrap(), Some(good.clone()));
    assert_eq!(AdversarySpec::from_metadata(&Default::default()).unwrap(), None);
    for (key, value, needle) in [
        ("adversary", "gan", "adversary"),
        ("objective", "speed", "objective"),
        ("epsilon", "-1", "epsilon"),
        ("epsilon", "x", "epsilon"),
        ("budget_space", "pixels", "budget_space"),
        ("victim_sha256", "abc", "victim_sha256"),
    ] {
        let mut m = good.to_metadata();
        m.insert(key.into(), value.into());
        let e = AdversarySpec::from_metadata(&m).unwrap_err().to_string();
        assert!(e.contains(needle), "{key}={value}: {e}");
    }
    let mut m = good.to_metadata();
    m.remove("victim_sha256");
    assert!(AdversarySpec::from_metadata(&m).unwrap_err().to_string().contains("victim_sha256"));
    let plain = init_policy(&crate::common::spec(5, &[4], 2));
    assert!(LoadedAdversary::new(plain).err().unwrap().to_string().contains("not an adversary"));
}

// ---------------------------------------------------------------------------------------------
// Served like policies

mod served {
    use crate::http::{delete, get, policy_bytes, post_json, post_raw, put, rows, small_policy, TestServer};
    use rlattack::engine::adversary::AdversarySpec;
    use rlattack::engine::init::{init_policy, InitSpec};
    use rlattack::engine::loader::to_safetensors;
    use serde_json::json;
    use sha2::Digest;

    /// A folder holding the victim `small` as bytes written once, and their sha256.
    fn victim_dir() -> (std::path::PathBuf, String) {
        let bytes = policy_bytes(&small_policy(1));
        let dir = crate::http::policy_dir(&[]);
        std::fs::write(dir.join("small.safetensors"), &bytes).unwrap();
        (dir, format!("{:x}", sha2::Sha256::digest(&bytes)))
    }

    fn adversary_file(kind: &str, out: usize, victim_sha: &str) -> Vec<u8> {
        let m = init_policy(&InitSpec { seed: 21, ..crate::common::spec(7, &[8], out) });
        let spec =
            AdversarySpec { kind: kind.into(), objective: "cost".into(), epsilon: 0.1, budget_space: "raw".into(), victim_sha256: victim_sha.into() };
        to_safetensors(&m, &spec.to_metadata()).unwrap()
    }

    /// Upload, list, inspect and delete adversaries; `sa-rl` and `pa-ad` through `/v1/attack`
    /// (JSON and the binary wire give the same numbers); an unknown id, another victim's
    /// adversary and a plain policy file are refused naming what is wrong.
    #[test]
    fn adversaries_are_uploaded_listed_and_run_through_the_attack_endpoint() {
        let (dir, sha) = victim_dir();
        let s = TestServer::start_in(dir, &["--api-key", "k"]);
        let auth = [("authorization", "Bearer k")];
        put(&s, "/v1/adversaries/sa", &adversary_file("sa-rl", 7, &sha), &[]).error(401, "unauthorized");
        let up = put(&s, "/v1/adversaries/sa", &adversary_file("sa-rl", 7, &sha), &auth);
        assert_eq!(up.status, 201, "{}", up.text);
        assert_eq!(up.json()["adversary"]["kind"], "sa-rl");
        assert_eq!(put(&s, "/v1/adversaries/pa", &adversary_file("pa-ad", 3, &sha), &auth).status, 201);
        assert_eq!(put(&s, "/v1/adversaries/other", &adversary_file("sa-rl", 7, &"ab".repeat(32)), &auth).status, 201);
        let e = put(&s, "/v1/adversaries/plain", &policy_bytes(&small_policy(2)), &auth).error(422, "policy_format");
        assert!(e["error"].as_str().unwrap().contains("not an adversary"), "{e}");
        let list = get(&s, "/v1/adversaries").json();
        let ids: Vec<&str> = list["policies"].as_array().unwrap().iter().map(|p| p["id"].as_str().unwrap()).collect();
        assert_eq!(ids, ["other", "pa", "sa"]);
        assert_eq!(get(&s, "/v1/adversaries/pa").json()["adversary"]["objective"], "cost");
        assert_eq!(get(&s, "/info").json()["adversaries"], json!(["other", "pa", "sa"]));
        assert!(get(&s, "/v1/policies").json()["policies"][0].get("adversary").is_none(), "a policy has no adversary spec");

        let obs = rows(4, 7, 3);
        let sa = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": obs, "attack": "sa-rl", "adversary": "sa"}));
        assert_eq!(sa.status, 200, "{}", sa.text);
        let sa = sa.json();
        assert_eq!(sa["parameters"]["adversary"]["id"], "sa");
        assert_eq!(sa["parameters"]["adversary"]["objective"], "cost");
        let pa = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": obs, "attack": "pa-ad", "adversary": "pa", "iterations": 5}));
        assert_eq!(pa.status, 200, "{}", pa.text);
        for answer in [&sa, &pa.json()] {
            for (row, clean) in answer["adversarial_observations"].as_array().unwrap().iter().zip(&obs) {
                for (a, c) in row.as_array().unwrap().iter().zip(clean) {
                    assert!((a.as_f64().unwrap() - c).abs() <= 0.1 * (1.0 + 1e-6));
                }
            }
        }
        // The binary wire: the same adversarial rows.
        let request = json!({"policy": "small", "attack": "sa-rl", "adversary": "sa"}).to_string();
        let flat: Vec<f32> = obs.iter().flatten().map(|v| *v as f32).collect();
        let bytes: Vec<u8> = flat.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![4, 7], &bytes).unwrap();
        let body = safetensors::serialize([("observations".to_string(), view)], Some([("request".to_string(), request)].into())).unwrap();
        let bin = post_raw(&s, "/v1/attack", Some("application/x-safetensors"), &body, &[]);
        assert_eq!(bin.status, 200, "{}", bin.text);
        assert_eq!(bin.json()["adversarial_observations"], sa["adversarial_observations"]);

        // Refusals.
        let e = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": obs, "attack": "sa-rl", "adversary": "nope"}))
            .error(422, "unknown_name");
        assert_eq!(e["field"], "adversary");
        let e = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": obs, "attack": "sa-rl", "adversary": "other"}))
            .error(422, "invalid_input");
        assert!(e["field"] == "adversary" && e["error"].as_str().unwrap().contains("trained against"), "{e}");
        let e = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": obs, "attack": "pa-ad", "adversary": "sa"}))
            .error(422, "invalid_input");
        assert_eq!(e["field"], "adversary");
        let e = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": obs, "attack": "sa-rl"})).error(422, "invalid_input");
        assert_eq!(e["field"], "adversary");
        let e = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": obs, "attack": "sa-rl", "adversary": "../x"}))
            .error(422, "invalid_input");
        assert_eq!(e["field"], "adversary");
        // The query takes the activation and, for files without one, the spec; nothing else.
        let e = put(&s, "/v1/adversaries/q?speed=1", &adversary_file("sa-rl", 7, &sha), &auth).error(422, "unknown_name");
        assert_eq!(e["field"], "query");
        let q = put(&s, "/v1/adversaries/q?activation=relu", &adversary_file("sa-rl", 7, &sha), &auth);
        assert_eq!((q.status, q.json()["activation"].clone()), (201, json!("relu")), "{}", q.text);
        assert_eq!(delete(&s, "/v1/adversaries/q", &auth).status, 204);
        // The catalogue lists them with their `adversary` parameter.
        let cat = get(&s, "/v1/attacks").json();
        let sa_rl = cat["attacks"].as_array().unwrap().iter().find(|a| a["name"] == "sa-rl").expect("sa-rl in the catalogue");
        assert!(sa_rl["parameters"].as_array().unwrap().iter().any(|p| p["name"] == "adversary"));
        assert_eq!(delete(&s, "/v1/adversaries/sa", &auth).status, 204);
        get(&s, "/v1/adversaries/sa").error(404, "policy_not_found");
    }

    /// Policies and adversaries count against one `--max-policy-memory`.
    #[test]
    fn policies_and_adversaries_share_the_memory_budget() {
        let (dir, sha) = victim_dir();
        let s = TestServer::start_in(dir, &[]);
        let base = get(&s, "/info").json()["limits"]["policy_memory_used"].as_u64().unwrap();
        assert_eq!(put(&s, "/v1/adversaries/a1", &adversary_file("sa-rl", 7, &sha), &[]).status, 201);
        let one = get(&s, "/info").json()["limits"]["policy_memory_used"].as_u64().unwrap();
        assert!(one > base, "the adversary is counted ({base} → {one})");
        drop(s);
        let (dir, _) = victim_dir();
        let limit = (one + (one - base) / 2).to_string();
        let s = TestServer::start_in(dir, &["--max-policy-memory", &limit]);
        assert_eq!(put(&s, "/v1/adversaries/a1", &adversary_file("sa-rl", 7, &sha), &[]).status, 201);
        let e = put(&s, "/v1/adversaries/a2", &adversary_file("sa-rl", 7, &sha), &[]).error(413, "limit_exceeded");
        assert_eq!(e["field"], "max_policy_memory");
        let e = put(&s, "/v1/policies/p2", &policy_bytes(&small_policy(5)), &[]).error(413, "limit_exceeded");
        assert_eq!(e["field"], "max_policy_memory", "a policy meets the adversary's share too");
        assert_eq!(crate::http::delete(&s, "/v1/adversaries/a1", &[]).status, 204);
        assert_eq!(put(&s, "/v1/adversaries/a2", &adversary_file("sa-rl", 7, &sha), &[]).status, 201, "deleting frees its share");
    }

    /// `--adversary-dir` serves every file in it as an adversary; one that is not stops the start.
    #[test]
    fn the_adversary_dir_is_loaded_at_start() {
        let (pdir, sha) = victim_dir();
        let dir = crate::http::policy_dir(&[]);
        std::fs::write(dir.join("strong.safetensors"), adversary_file("sa-rl", 7, &sha)).unwrap();
        let d = dir.display().to_string();
        let s = TestServer::start_in(pdir, &["--adversary-dir", &d]);
        assert_eq!(get(&s, "/v1/adversaries/strong").json()["adversary"]["kind"], "sa-rl");
        let a = post_json(&s, "/v1/attack", &json!({"policy": "small", "observations": rows(2, 7, 1), "attack": "sa-rl", "adversary": "strong"}));
        assert_eq!(a.status, 200, "{}", a.text);
        drop(s);
        std::fs::write(dir.join("plain.safetensors"), policy_bytes(&small_policy(1))).unwrap();
        let config = rlattack::http::ServeConfig::from_args([
            "--port",
            "0",
            "--policy-dir",
            &crate::http::policy_dir(&[]).display().to_string(),
            "--adversary-dir",
            &d,
        ])
        .unwrap();
        let e = rlattack::http::Server::build(config).err().expect("refused").to_string();
        assert!(e.contains("plain.safetensors") && e.contains("not an adversary"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);

        // Without --adversary-dir, the `adversaries/` folder beside the policies is served.
        let (pdir, sha) = victim_dir();
        std::fs::create_dir_all(pdir.join("adversaries")).unwrap();
        std::fs::write(pdir.join("adversaries").join("beside.safetensors"), adversary_file("pa-ad", 2, &sha)).unwrap();
        let s = TestServer::start_in(pdir.clone(), &[]);
        let listed = get(&s, "/v1/adversaries").json();
        assert_eq!(listed["policies"][0]["id"], "beside", "{listed}");
        assert_eq!(listed["policies"][0]["adversary"]["victim_sha256"], sha.as_str());
        let served = get(&s, "/v1/policies").json();
        assert_eq!(served["policies"].as_array().unwrap().len(), 1, "the adversary is not served as a policy: {served}");
    }

    /// An SB3 `model.save()` zip (what rlattack_client's adversary env trains) cannot carry the
    /// adversary metadata: an upload declares it in the query, a folder in `<stem>.adversary.json`
    /// beside the zip. The served adversary's output is the PPO actor's mean, as numpy computes it.
    #[test]
    fn an_sb3_zip_adversary_is_declared_by_query_or_beside_it() {
        let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sb3");
        let zip = std::fs::read(fixtures.join("ppo_adversary.zip")).unwrap();
        let expected: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixtures.join("expected.json")).unwrap()).unwrap();
        let victim = policy_bytes(&init_policy(&crate::common::spec(5, &[8], 2)));
        let sha = format!("{:x}", sha2::Sha256::digest(&victim));
        let dir = crate::http::policy_dir(&[]);
        std::fs::write(dir.join("v5.safetensors"), &victim).unwrap();
        let s = TestServer::start_in(dir.clone(), &[]);
        let query = format!("adversary=sa-rl&objective=reward&epsilon=0.1&budget_space=raw&victim_sha256={sha}");
        let up = put(&s, &format!("/v1/adversaries/sb3?{query}&activation=tanh"), &zip, &[]);
        assert_eq!(up.status, 201, "{}", up.text);
        assert_eq!(up.json()["adversary"]["kind"], "sa-rl");
        assert_eq!(up.json()["source_format"], "sb3-zip");
        let x: Vec<Vec<f64>> = expected["observations"].as_array().unwrap().iter().map(|r| serde_json::from_value(r.clone()).unwrap()).collect();
        let a = post_json(&s, "/v1/attack", &json!({"policy": "v5", "observations": x, "attack": "sa-rl", "adversary": "sb3"}));
        assert_eq!(a.status, 200, "{}", a.text);
        let adv = a.json()["adversarial_observations"].clone();
        for (r, row) in x.iter().enumerate() {
            for (i, x0) in row.iter().enumerate() {
                let u = expected["ppo_adversary"]["mean"][r][i].as_f64().unwrap();
                let got = adv[r][i].as_f64().unwrap();
                assert!((got - x0 - 0.1 * u.tanh()).abs() < 1e-6, "row {r} dim {i}: {got} vs {x0} + 0.1·tanh({u})");
            }
        }
        // Without a declaration the zip is no adversary; a declaration breaks the same rules as
        // metadata; an unknown or repeated key names itself; a file with its own spec keeps it.
        for (q, status, needle) in [
            ("".to_string(), 422, "not an adversary"),
            (query.replace("objective=reward", "objective=speed"), 422, "objective"),
            (format!("{query}&speed=1"), 422, "speed"),
            (format!("{query}&epsilon=0.2"), 422, "epsilon"),
        ] {
            let r = put(&s, &format!("/v1/adversaries/bad?{q}"), &zip, &[]);
            assert_eq!(r.status, status, "{q}: {}", r.text);
            assert!(r.text.contains(needle), "{q}: {}", r.text);
        }
        let spec =
            AdversarySpec { kind: "sa-rl".into(), objective: "cost".into(), epsilon: 0.1, budget_space: "raw".into(), victim_sha256: sha.clone() };
        let mut own = init_policy(&InitSpec { seed: 4, ..crate::common::spec(5, &[8], 5) });
        own.provenance.metadata = spec.to_metadata();
        let r = put(&s, &format!("/v1/adversaries/own?{query}"), &to_safetensors(&own, &own.provenance.metadata).unwrap(), &[]);
        assert_eq!(r.status, 422, "{}", r.text);
        assert!(r.text.contains("already says"), "{}", r.text);
        drop(s);
        // A folder: the zip and its declaration beside it (the server took its folder with it).
        let dir = crate::http::policy_dir(&[]);
        std::fs::write(dir.join("v5.safetensors"), &victim).unwrap();
        let adv_dir = dir.join("adversaries");
        std::fs::create_dir_all(&adv_dir).unwrap();
        std::fs::write(adv_dir.join("zipped.zip"), &zip).unwrap();
        let side = json!({"adversary": "sa-rl", "objective": "cost", "epsilon": 0.1, "budget_space": "raw", "victim_sha256": sha});
        std::fs::write(adv_dir.join("zipped.adversary.json"), side.to_string()).unwrap();
        let config = rlattack::http::ServeConfig::from_args(["--port", "0", "--policy-dir", &dir.display().to_string()]).unwrap();
        let server = rlattack::http::Server::build(config).unwrap().spawn_local().unwrap();
        let listed: serde_json::Value = serde_json::from_str(
            &crate::http::agent()
                .get(&format!("http://{}/v1/adversaries/zipped", server.addr()))
                .call()
                .unwrap()
                .body_mut()
                .read_to_string()
                .unwrap(),
        )
        .unwrap();
        assert_eq!(listed["adversary"]["objective"], "cost");
        drop(server);
        std::fs::write(adv_dir.join("zipped.adversary.json"), "[1]").unwrap();
        let config = rlattack::http::ServeConfig::from_args(["--port", "0", "--policy-dir", &dir.display().to_string()]).unwrap();
        let e = rlattack::http::Server::build(config).err().expect("refused").to_string();
        assert!(e.contains("zipped.adversary.json") && e.contains("JSON object"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// The CLI: `rlattack attack --adversary FILE` runs a learned attack against `--policy`'s file
/// (the victim hash is that file's), and `inspect` shows an adversary's spec.
#[test]
fn the_cli_runs_and_inspects_adversaries() {
    use sha2::Digest;
    let dir = std::env::temp_dir().join(format!("rlattack-adv-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let victim = crate::http::policy_bytes(&init_policy(&crate::common::spec(5, &[8], 2)));
    std::fs::write(dir.join("victim.safetensors"), &victim).unwrap();
    let mut m = init_policy(&InitSpec { seed: 8, ..crate::common::spec(5, &[8], 5) });
    let spec = AdversarySpec {
        kind: "sa-rl".into(),
        objective: "reward".into(),
        epsilon: 0.1,
        budget_space: "raw".into(),
        victim_sha256: format!("{:x}", sha2::Sha256::digest(&victim)),
    };
    m.provenance.metadata = Default::default();
    std::fs::write(dir.join("adv.safetensors"), rlattack::engine::loader::to_safetensors(&m, &spec.to_metadata()).unwrap()).unwrap();
    std::fs::write(dir.join("req.json"), json!({"observations": obs(3), "attack": "sa-rl", "adversary": "adv"}).to_string()).unwrap();
    let bin = env!("CARGO_BIN_EXE_rlattack");
    let out = std::process::Command::new(bin)
        .args(["attack", "--policy", "victim.safetensors", "--adversary", "adv.safetensors", "--input", "req.json"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let answer: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(answer["parameters"]["adversary"]["id"], "adv");
    let inspect = std::process::Command::new(bin).args(["inspect", "adv.safetensors", "--json"]).current_dir(&dir).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&inspect.stdout).unwrap();
    assert_eq!(v["adversary"]["kind"], "sa-rl");
    let _ = std::fs::remove_dir_all(&dir);
}
