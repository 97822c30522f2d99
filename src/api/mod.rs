//! The API's wire layer: the request and answer types, their validation and the limits they are
//! checked against (`request`, `ops`), the attack catalogue as data (`catalogue`), the answer's
//! diagnostics (`diagnostics`), the flat row batches both wires carry (`matrix`), the
//! safetensors encoding of both directions (`binary`) and the check that an answer holds only
//! finite numbers (`finite`). It turns a request into calls of
//! [`crate::engine`], which knows none of this; [`crate::http`] serves it. With the feature
//! `openapi` these types derive their schemas.

pub mod adversary;
pub mod binary;
pub mod catalogue;
pub mod diagnostics;
pub mod finite;
pub mod matrix;
pub mod ops;
pub mod request;

use crate::engine::attack::CancelCheck;
use crate::engine::{AdversaryRef, LoadedPolicy};
use crate::error::Result;
use request::{AttackRequest, AttackResponse, Limits, Timings};
use std::time::Instant;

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
    let learned = crate::engine::attack::AttackKind::parse(&req.attack).is_some_and(|k| k.learned());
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
    let mut out = crate::engine::attack::run_attack(net, &resolved.observations, rows, &resolved.config, threads, cancel)?;
    let attack_ms = started.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let clean = match out.clean.take() {
        Some(clean) => clean,
        None => net.forward_blocks(&resolved.observations, rows, cancel)?,
    };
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
        adversarial_observations: matrix::Matrix::new(rows, d, out.adversarial)
            .ok_or_else(|| crate::Error::internal(format!("the attack gave an output that is not {rows} rows of {d}")))?,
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
