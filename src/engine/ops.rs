//! Plain engine operations beside the attack: the policy's actions for a batch (`POST /v1/act`)
//! and the divergences between its distributions at two batches (`POST /v1/divergence`).
//!
//! Like [`super::request`], these are serde types plus validation whose errors name the field and
//! the rule; nothing here knows about HTTP. The `ToSchema` derives only describe the JSON shape
//! for the OpenAPI document.

use super::attack::CancelCheck;
use super::catalogue;
use super::diagnostics::{self, action_infos};
use super::model::{DifferentiablePolicy, DistKind, PolicyModel};
use super::request::{ActionInfo, Limits};
use super::rng::Rng;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// `POST /v1/act`: the policy's action distribution and action at each observation.
#[derive(Clone, Debug, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ActRequest {
    /// Policy id (see `GET /v1/policies`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// Observations, one row per observation, each of the policy's observation dimension.
    pub observations: Vec<Vec<f64>>,
    /// `deterministic` (default): the mean mapped into the action space, or the most probable
    /// discrete action. `sample`: one draw from the distribution, seeded by `seed`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    /// Seed of the draws in `sample` mode (default 0); the same request and seed give the same actions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// The answer to an [`ActRequest`].
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct ActResponse {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// `deterministic` or `sample`.
    pub mode: String,
    /// The seed the draws used (sample mode only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// The action each observation gets in this mode (categorical: `[index]`).
    pub actions: Vec<Vec<f32>>,
    /// The distribution behind each action, and its deterministic action.
    #[schema(value_type = Vec<Object>)]
    pub distributions: Vec<ActionInfo>,
}

/// `POST /v1/divergence`: divergences from π(·|p) to π(·|q), row by row.
#[derive(Clone, Debug, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DivergenceRequest {
    /// Policy id (see `GET /v1/policies`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// The first batch (P, e.g. the clean observations).
    pub p_observations: Vec<Vec<f64>>,
    /// The second batch (Q, e.g. perturbed observations); as many rows as `p_observations`.
    pub q_observations: Vec<Vec<f64>>,
    /// Monte-Carlo draws per distribution for `js` of Gaussian policies (default 1000; 0 gives
    /// only the closed-form bounds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub js_samples: Option<u64>,
    /// Seed of the Monte-Carlo draws (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// Divergences of one row pair, in nats, from P to Q.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DivergenceRow {
    pub bhattacharyya: f64,
    /// KL(P ‖ Q).
    pub kl: f64,
    /// Jensen–Shannon: exact (categorical) or a seeded Monte-Carlo estimate (Gaussian); null when js_samples is 0.
    pub js: Option<f64>,
    /// Closed-form bounds ln2·H² ≤ JS ≤ H², H² = 1 − exp(−bhattacharyya).
    pub js_lower: f64,
    pub js_upper: f64,
    /// W2 in action space; null for categorical policies.
    pub wasserstein: Option<f64>,
    /// ‖a(q) − a(p)‖₂ between the deterministic actions (categorical: between the probability vectors).
    pub action_shift: f64,
    /// ‖q − p‖∞ and ‖q − p‖₂ between the two observations, in raw units.
    pub linf: f64,
    pub l2: f64,
}

/// The answer to a [`DivergenceRequest`].
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct DivergenceResponse {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    pub per_observation: Vec<DivergenceRow>,
    /// Batch means (null fields are left out of the mean).
    pub mean: DivergenceRow,
    /// `exact` (categorical) or `monte_carlo` (Gaussian).
    pub js_method: String,
    pub js_samples: u64,
}

/// The two action modes `POST /v1/act` takes.
pub const ACT_MODES: [&str; 2] = ["deterministic", "sample"];

pub use super::request::validate_batch;

/// Runs `POST /v1/act` on `net` (any implementation of the policy).
/// `cancel` is polled between blocks of rows (a deadline or a client that left stops the work).
pub fn act(net: &dyn DifferentiablePolicy, req: &ActRequest, limits: &Limits, cancel: CancelCheck<'_>) -> Result<ActResponse> {
    let model = net.model();
    let mode = match req.mode.as_deref() {
        None | Some("deterministic") => "deterministic",
        Some("sample") => "sample",
        Some(other) => return Err(Error::unknown("mode", other, &ACT_MODES)),
    };
    if mode == "deterministic" && req.seed.is_some() {
        return Err(Error::invalid("seed", "applies to mode `sample` only"));
    }
    let obs = validate_batch("observations", &req.observations, model, limits)?;
    let rows = req.observations.len();
    let dist = net.forward_blocks(&obs, rows, cancel)?;
    let infos = action_infos(model, &dist);
    let (actions, seed) = if mode == "deterministic" {
        (infos.iter().map(|i| i.action.clone()).collect(), None)
    } else {
        let seed = req.seed.unwrap_or(0);
        let mut rng = Rng::new(seed);
        let actions = infos.iter().map(|info| sample_action(model, info, &mut rng)).collect();
        (actions, Some(seed))
    };
    Ok(ActResponse { policy: req.policy.clone(), mode: mode.into(), seed, actions, distributions: infos })
}

/// One draw from a row's distribution, mapped into the action space like the deterministic action.
fn sample_action(model: &PolicyModel, info: &ActionInfo, rng: &mut Rng) -> Vec<f32> {
    match model.kind() {
        DistKind::Categorical => {
            let p = info.probabilities.as_deref().unwrap_or(&[]);
            let u = rng.uniform() as f32;
            let mut acc = 0.0f32;
            let mut chosen = p.len().saturating_sub(1);
            for (k, pk) in p.iter().enumerate() {
                acc += pk;
                if u < acc {
                    chosen = k;
                    break;
                }
            }
            vec![chosen as f32]
        }
        DistKind::Gaussian => {
            let mean = info.mean.as_deref().unwrap_or(&[]);
            let std = info.std.as_deref().unwrap_or(&[]);
            let bounds = model.action_bounds();
            (0..mean.len())
                .map(|i| {
                    let u = mean[i] + std[i] * rng.normal() as f32;
                    let a = model.action_of(i, u).0;
                    match (model.squash(), bounds) {
                        (false, Some((lo, hi))) => a.clamp(lo[i], hi[i]),
                        _ => a,
                    }
                })
                .collect()
        }
    }
}

/// Runs `POST /v1/divergence` on `net`.
/// `cancel` is polled between blocks of rows and between rows of the Monte-Carlo JS.
pub fn divergence(net: &dyn DifferentiablePolicy, req: &DivergenceRequest, limits: &Limits, cancel: CancelCheck<'_>) -> Result<DivergenceResponse> {
    let model = net.model();
    let js_samples = req.js_samples.unwrap_or(catalogue::DEFAULT_JS_SAMPLES);
    if js_samples > catalogue::MAX_JS_SAMPLES {
        return Err(Error::invalid("js_samples", format!("must be ≤ {}, got {js_samples}", catalogue::MAX_JS_SAMPLES)));
    }
    let p = validate_batch("p_observations", &req.p_observations, model, limits)?;
    let q = validate_batch("q_observations", &req.q_observations, model, limits)?;
    let rows = req.p_observations.len();
    if req.q_observations.len() != rows {
        return Err(Error::invalid(
            "q_observations",
            format!("has {} rows, p_observations has {rows}; they are compared row by row", req.q_observations.len()),
        ));
    }
    let work = rows as u64 * js_samples.max(1);
    if work > limits.max_work {
        return Err(Error::LimitExceeded {
            field: "js_samples".into(),
            message: format!("rows × js_samples = {work} exceeds the limit of {} per request", limits.max_work),
        });
    }
    let d = model.obs_dim();
    let dp = net.forward_blocks(&p, rows, cancel)?;
    let dq = net.forward_blocks(&q, rows, cancel)?;
    let seed = req.seed.unwrap_or(0);
    let per: Vec<DivergenceRow> = (0..rows)
        .map(|r| {
            if cancel() {
                return Err(Error::Cancelled { message: "the request was cancelled".into() });
            }
            let mut rng = Rng::for_values(seed, 0x6476, &q[r * d..(r + 1) * d]);
            let o = diagnostics::row_divergences(model, &dp, &dq, r, js_samples as usize, &mut rng);
            let (mut linf, mut l2) = (0.0f64, 0.0f64);
            for i in 0..d {
                let v = (q[r * d + i] as f64 - p[r * d + i] as f64).abs();
                linf = linf.max(v);
                l2 += v * v;
            }
            Ok(DivergenceRow {
                bhattacharyya: o.bhattacharyya,
                kl: o.kl,
                js: o.js,
                js_lower: o.js_lower,
                js_upper: o.js_upper,
                wasserstein: o.wasserstein,
                action_shift: o.action_shift,
                linf,
                l2: l2.sqrt(),
            })
        })
        .collect::<Result<_>>()?;
    let n = rows as f64;
    let mean = |f: &dyn Fn(&DivergenceRow) -> f64| per.iter().map(f).sum::<f64>() / n;
    let mean_opt = |f: &dyn Fn(&DivergenceRow) -> Option<f64>| {
        let v: Vec<f64> = per.iter().filter_map(f).collect();
        if v.is_empty() {
            None
        } else {
            Some(v.iter().sum::<f64>() / v.len() as f64)
        }
    };
    let mean_row = DivergenceRow {
        bhattacharyya: mean(&|o| o.bhattacharyya),
        kl: mean(&|o| o.kl),
        js: mean_opt(&|o| o.js),
        js_lower: mean(&|o| o.js_lower),
        js_upper: mean(&|o| o.js_upper),
        wasserstein: mean_opt(&|o| o.wasserstein),
        action_shift: mean(&|o| o.action_shift),
        linf: mean(&|o| o.linf),
        l2: mean(&|o| o.l2),
    };
    let categorical = model.kind() == DistKind::Categorical;
    Ok(DivergenceResponse {
        policy: req.policy.clone(),
        per_observation: per,
        mean: mean_row,
        js_method: if categorical { "exact".into() } else { "monte_carlo".into() },
        js_samples: if categorical { 0 } else { js_samples },
    })
}
