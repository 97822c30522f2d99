//! The attack engine: policies, divergences, attacks and diagnostics. It knows nothing about HTTP.

pub mod attack;
pub mod autograd;
pub mod catalogue;
pub mod diagnostics;
pub mod divergence;
pub mod fused;
pub mod init;
pub mod loader;
pub mod model;
pub mod ops;
pub mod request;
pub mod rng;

use crate::error::Result;
use attack::CancelCheck;
use model::{DifferentiablePolicy, PolicyModel};
use request::{AttackRequest, AttackResponse, Backend, Limits, Timings};
use std::time::Instant;

/// A policy ready to attack, with both implementations built.
pub struct LoadedPolicy {
    pub model: PolicyModel,
    pub fused: fused::FusedMlp,
    pub candle: autograd::CandleMlp,
}

impl LoadedPolicy {
    pub fn new(model: PolicyModel) -> Result<Self> {
        model.validate()?;
        Ok(LoadedPolicy { fused: fused::FusedMlp::new(model.clone())?, candle: autograd::CandleMlp::new(model.clone())?, model })
    }

    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        Self::new(loader::load_policy_file(path)?)
    }

    pub fn backend(&self, b: Backend) -> &dyn DifferentiablePolicy {
        match b {
            Backend::Fused => &self.fused,
            Backend::Candle => &self.candle,
        }
    }
}

/// Validates and runs one attack request end to end: attack, budget check, diagnostics.
pub fn run_attack_request(
    policy: &LoadedPolicy,
    req: &AttackRequest,
    limits: &Limits,
    threads: usize,
    cancel: CancelCheck<'_>,
) -> Result<AttackResponse> {
    let started = Instant::now();
    let resolved = req.resolve(&policy.model, limits)?;
    let net = policy.backend(resolved.backend);
    let rows = resolved.rows;
    let d = policy.model.obs_dim();
    let out = attack::run_attack(net, &resolved.observations, rows, &resolved.config, threads, cancel)?;
    let attack_ms = started.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let clean = net.forward(&resolved.observations, rows)?;
    let adv = net.forward(&out.adversarial, rows)?;
    let diagnostics = diagnostics::diagnose(
        &policy.model,
        &clean,
        &adv,
        &resolved.observations,
        &out.adversarial,
        &out.nan_gradients,
        resolved.js_samples,
        resolved.config.seed,
    );
    let actions = resolved.include_actions.then(|| request::ActionsPair {
        clean: diagnostics::action_infos(&policy.model, &clean),
        adversarial: diagnostics::action_infos(&policy.model, &adv),
    });
    let diagnostics_ms = t1.elapsed().as_secs_f64() * 1e3;
    Ok(AttackResponse {
        adversarial_observations: out.adversarial.chunks(d).map(|c| c.to_vec()).collect(),
        diagnostics,
        actions,
        policy: req.policy.clone(),
        attack: req.attack.clone(),
        parameters: resolved.parameters,
        timings: Timings { attack_ms, diagnostics_ms, total_ms: started.elapsed().as_secs_f64() * 1e3 },
    })
}
