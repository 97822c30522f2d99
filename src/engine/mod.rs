//! The attack engine: policies, divergences, attacks and diagnostics. It knows nothing about HTTP.

pub mod adversary;
pub mod attack;
pub(crate) mod autograd;
pub mod binary;
pub mod catalogue;
pub mod diagnostics;
pub mod divergence;
pub mod finite;
pub(crate) mod fused;
pub mod init;
pub(crate) mod le_bytes;
pub mod loader;
pub(crate) mod math;
pub mod model;
pub mod ops;
// The file readers behind `loader`: a bounded pickle reader and PyTorch's checkpoint layout.
pub(crate) mod pickle;
pub mod request;
pub(crate) mod rng;
pub(crate) mod sb3;
pub mod tensors;
pub(crate) mod torchfile;
pub(crate) mod zipread;

// The two implementations of a policy, by name; their modules are internal.
pub use autograd::CandleMlp;
pub use fused::{FusedMlp, Isa};
// The internals' few parts that callers need, by name.
pub use rng::Rng;
pub use sb3::read_vecnormalize;
pub use zipread::Archive as ZipArchive;

use crate::error::Result;
use attack::CancelCheck;
use model::{DifferentiablePolicy, PolicyModel};
use request::{AttackRequest, AttackResponse, Backend, Limits, Timings};
use std::time::Instant;

/// A policy ready to attack, with both implementations built.
pub struct LoadedPolicy {
    model: PolicyModel,
    fused: FusedMlp,
    candle: CandleMlp,
}

impl LoadedPolicy {
    pub fn new(model: PolicyModel) -> Result<Self> {
        model.validate()?;
        let p = LoadedPolicy { fused: FusedMlp::new(model.clone())?, candle: CandleMlp::new(model.clone())?, model };
        p.self_check()?;
        Ok(p)
    }

    /// One forward pass of each backend at the normalizer's mean (or 0) must give finite outputs:
    /// a policy that fails here is refused when it is loaded, so it can never poison readiness.
    pub fn self_check(&self) -> Result<()> {
        let m = &self.model;
        let obs: Vec<f32> = m.normalizer.as_ref().map(|n| n.mean.clone()).unwrap_or_else(|| vec![0.0; m.obs_dim()]);
        for (name, net) in [("fused", &self.fused as &dyn DifferentiablePolicy), ("candle", &self.candle as &dyn DifferentiablePolicy)] {
            let d = net.forward(&obs, 1)?;
            if d.primary.iter().chain(&d.log_std).any(|v| !v.is_finite()) {
                return Err(crate::Error::format(format!("a forward pass of the {name} backend gives a non-finite output")));
            }
        }
        Ok(())
    }

    /// Replaces the observation normalizer, keeping the networks: cheaper than building the
    /// policy again when only the normalizer moves (the racecar trainer's running statistics).
    /// Checked like a new policy; on an error the policy keeps its old normalizer.
    pub fn set_normalizer(&mut self, normalizer: Option<model::Normalizer>) -> Result<()> {
        let old = self.model.normalizer.clone();
        let checked = self.apply_normalizer(normalizer).and_then(|()| self.model.validate()).and_then(|()| self.self_check());
        if checked.is_err() {
            self.apply_normalizer(old)?;
        }
        checked
    }

    fn apply_normalizer(&mut self, normalizer: Option<model::Normalizer>) -> Result<()> {
        self.model.normalizer = normalizer.clone();
        self.fused.set_normalizer(normalizer.clone());
        self.candle.set_normalizer(normalizer)
    }

    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        Self::new(loader::load_policy_file(path)?)
    }

    pub fn model(&self) -> &PolicyModel {
        &self.model
    }

    /// The hand-written implementation (the fast path).
    pub fn fused(&self) -> &FusedMlp {
        &self.fused
    }

    /// The candle autograd implementation (the reference path).
    pub fn candle(&self) -> &CandleMlp {
        &self.candle
    }

    pub fn backend(&self, b: Backend) -> &dyn DifferentiablePolicy {
        match b {
            Backend::Fused => &self.fused,
            Backend::Candle => &self.candle,
        }
    }
}

/// Validates and runs one attack request end to end: attack, budget check, diagnostics. A
/// learned attack (`sa-rl`, `pa-ad`) needs [`run_attack_request_with`].
pub fn run_attack_request(
    policy: &LoadedPolicy,
    req: &AttackRequest,
    limits: &Limits,
    threads: usize,
    cancel: CancelCheck<'_>,
) -> Result<AttackResponse> {
    run_attack_request_with(policy, None, req, limits, threads, cancel)
}

pub use adversary::AdversaryRef;

/// [`run_attack_request`] with the adversary the request names (checked against the victim,
/// the attack and the budget space; its output per row guides the attack).
pub fn run_attack_request_with(
    policy: &LoadedPolicy,
    adversary: Option<AdversaryRef<'_>>,
    req: &AttackRequest,
    limits: &Limits,
    threads: usize,
    cancel: CancelCheck<'_>,
) -> Result<AttackResponse> {
    let started = Instant::now();
    // A learned attack that leaves out ε or the budget space runs at the adversary's own.
    let learned = attack::AttackKind::parse(&req.attack).is_some_and(|k| k.learned());
    let defaulted;
    let req = match &adversary {
        Some(a) if learned && (req.epsilon.is_none() || req.budget_space.is_none()) => {
            let mut r = req.clone();
            r.epsilon = r.epsilon.or(Some(request::NumberOrVec::Scalar(a.spec.epsilon)));
            r.budget_space = r.budget_space.or(Some(a.spec.budget_space.clone()));
            defaulted = r;
            &defaulted
        }
        _ => req,
    };
    let mut resolved = req.resolve(policy.model(), limits)?;
    // A learned attack runs the served adversary the request names, or the output it carries.
    if resolved.config.kind.learned() && req.adversary_output.is_none() {
        let a = adversary.ok_or_else(|| {
            let id = req.adversary.as_deref().unwrap_or("");
            crate::Error::invalid(
                "adversary",
                format!("no adversary {:?} is loaded (GET /v1/adversaries lists them)", id.chars().take(64).collect::<String>()),
            )
        })?;
        a.check_fits(resolved.config.kind.name(), policy.model(), &resolved.parameters.budget_space)?;
        resolved.config.guide = a.guide(&resolved.observations, resolved.rows, cancel)?;
        resolved.config.guide_width = a.net.model().act_dim();
        let trained = a.spec.epsilon;
        let asked = match &resolved.parameters.epsilon {
            request::NumberOrVec::Scalar(e) => Some(*e),
            request::NumberOrVec::PerDim(_) => None,
        };
        let note = match asked {
            Some(e) if (e - trained).abs() <= 1e-9 * trained.max(1.0) => None,
            Some(e) => Some(format!("trained for ε = {trained}, run at ε = {e}")),
            None => Some(format!("trained for ε = {trained}, run with a per-dimension ε")),
        };
        resolved.parameters.adversary =
            Some(request::AdversaryUse { id: a.id.to_string(), objective: a.spec.objective.clone(), trained_epsilon: trained, note });
    }
    let net = policy.backend(resolved.backend);
    let rows = resolved.rows;
    let d = policy.model().obs_dim();
    let out = attack::run_attack(net, &resolved.observations, rows, &resolved.config, threads, cancel)?;
    let attack_ms = started.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let clean = net.forward_blocks(&resolved.observations, rows, cancel)?;
    clean.check_representable("observations", "at this observation")?;
    let adv = net.forward_blocks(&out.adversarial, rows, cancel)?;
    adv.check_representable("observations", "at this row's adversarial observation")?;
    let diagnostics = diagnostics::diagnose(
        policy.model(),
        &clean,
        &adv,
        &resolved.observations,
        &out.adversarial,
        &out.nan_gradients,
        resolved.js_samples,
        resolved.config.seed,
        cancel,
    )?;
    let actions = resolved.include_actions.then(|| request::ActionsPair {
        clean: diagnostics::action_infos(policy.model(), &clean),
        adversarial: diagnostics::action_infos(policy.model(), &adv),
    });
    let diagnostics_ms = t1.elapsed().as_secs_f64() * 1e3;
    let response = AttackResponse {
        adversarial_observations: out.adversarial.chunks(d).map(|c| c.to_vec()).collect(),
        diagnostics,
        actions,
        policy: req.policy.clone(),
        attack: req.attack.clone(),
        parameters: resolved.parameters,
        timings: Timings { attack_ms, diagnostics_ms, total_ms: started.elapsed().as_secs_f64() * 1e3 },
    };
    finite::check(&response)?;
    Ok(response)
}
