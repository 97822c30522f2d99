//! Plain engine operations beside the attack: the policy's actions for a batch (`POST /v1/act`)
//! and the divergences between its distributions at two batches (`POST /v1/divergence`).
//!
//! Like [`super::request`], these are serde types plus validation whose errors name the field and
//! the rule; nothing here knows about HTTP. With the `openapi` feature they also derive the
//! schemas of their JSON for the OpenAPI document.

use super::diagnostics::{self, action_infos, ActionInfo, Divergences};
use super::matrix::{Batch, Matrix};
use super::request::{self, Limits};
use crate::engine::attack::CancelCheck;
use crate::engine::model::{DifferentiablePolicy, DistKind, PolicyModel};
use crate::engine::rng::Rng;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// `POST /v1/act`: the policy's action distribution and action at each observation.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ActRequest {
    /// Policy id (see `GET /v1/policies`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// Observations, one row per observation, each of the policy's observation dimension.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Vec<f64>>))]
    pub observations: Batch,
    /// `deterministic` (default): the mean mapped into the action space, or the most probable
    /// discrete action. `sample`: one draw from the distribution, seeded by `seed`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    /// Seed of the draws in `sample` mode (default 0); the same request and seed give the same actions.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "request::whole_number")]
    #[cfg_attr(feature = "openapi", schema(format = "uint64"))]
    pub seed: Option<u64>,
}

/// The answer to an [`ActRequest`].
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ActResponse {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// `deterministic` or `sample`.
    pub mode: String,
    /// The seed the draws used (sample mode only).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(format = "uint64"))]
    pub seed: Option<u64>,
    /// The action each observation gets in this mode (categorical: `[index]`).
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Vec<f32>>))]
    pub actions: Matrix<f32>,
    /// The distribution behind each action, and its deterministic action.
    pub distributions: Vec<ActionInfo>,
}

/// `POST /v1/divergence`: divergences from π(·|p) to π(·|q), row by row.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct DivergenceRequest {
    /// Policy id (see `GET /v1/policies`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// The first batch (P, e.g. the clean observations).
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Vec<f64>>))]
    pub p_observations: Batch,
    /// The second batch (Q, e.g. perturbed observations); as many rows as `p_observations`.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Vec<f64>>))]
    pub q_observations: Batch,
    /// Monte-Carlo draws per distribution for `js` of Gaussian policies (default 1000; 0 gives
    /// only the closed-form bounds).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "request::whole_number")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 100_000))]
    pub js_samples: Option<u64>,
    /// Seed of the Monte-Carlo draws (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "request::whole_number")]
    #[cfg_attr(feature = "openapi", schema(format = "uint64"))]
    pub seed: Option<u64>,
}

/// The answer to a [`DivergenceRequest`].
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct DivergenceResponse {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    #[serde(serialize_with = "in_row_order::rows")]
    pub per_observation: Vec<Divergences>,
    /// Batch means (null fields are left out of the mean).
    #[serde(serialize_with = "in_row_order::one")]
    pub mean: Divergences,
    /// `exact` (categorical) or `monte_carlo` (Gaussian).
    pub js_method: String,
    pub js_samples: u64,
}

/// The two action modes `POST /v1/act` takes.
pub const ACT_MODES: [&str; 2] = ["deterministic", "sample"];

pub use super::request::validate_batch;

/// A request answered on the one policy it names (`POST /v1/act`, `POST /v1/divergence`): the
/// HTTP layer resolves the policy, runs the request on it and names the policy in the answer.
pub trait PolicyOp: serde::de::DeserializeOwned + Send + 'static {
    type Answer: Send + 'static;
    /// The policy the request names (`None`: the only one loaded).
    fn policy(&self) -> Option<&str>;
    fn run(&self, net: &dyn DifferentiablePolicy, limits: &Limits, cancel: CancelCheck<'_>) -> Result<Self::Answer>;
    /// Records the id of the policy that answered.
    fn answered_by(answer: &mut Self::Answer, id: &str);
}

impl PolicyOp for ActRequest {
    type Answer = ActResponse;
    fn policy(&self) -> Option<&str> {
        self.policy.as_deref()
    }
    fn run(&self, net: &dyn DifferentiablePolicy, limits: &Limits, cancel: CancelCheck<'_>) -> Result<ActResponse> {
        act(net, self, limits, cancel)
    }
    fn answered_by(answer: &mut ActResponse, id: &str) {
        answer.policy = Some(id.into());
    }
}

impl PolicyOp for DivergenceRequest {
    type Answer = DivergenceResponse;
    fn policy(&self) -> Option<&str> {
        self.policy.as_deref()
    }
    fn run(&self, net: &dyn DifferentiablePolicy, limits: &Limits, cancel: CancelCheck<'_>) -> Result<DivergenceResponse> {
        divergence(net, self, limits, cancel)
    }
    fn answered_by(answer: &mut DivergenceResponse, id: &str) {
        answer.policy = Some(id.into());
    }
}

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
    dist.check_representable("observations", "at this observation")?;
    let infos = action_infos(model, &dist);
    let seed = (mode == "sample").then(|| req.seed.unwrap_or(0));
    // The sample mode's draws; none in deterministic mode.
    let mut rng = seed.map(Rng::new);
    // One buffer, row after row; every row's action has the policy's width (categorical: 1).
    let width = infos.first().map_or(0, |i| i.action.len());
    let mut values = Vec::with_capacity(rows * width);
    for info in &infos {
        match rng.as_mut() {
            Some(rng) => values.extend(sample_action(model, info, rng)),
            None => values.extend_from_slice(&info.action),
        }
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()).filter(|_| rng.is_some()) {
        return Err(Error::invalid(
            format!("observations[{}]", i / width.max(1)),
            "the action sampled here lies beyond f32's range (the policy's σ at this observation is too large for an unbounded action)",
        ));
    }
    let actions = Matrix::new(rows, width, values).ok_or_else(|| Error::internal("the rows' actions differ in length"))?;
    let response = ActResponse { policy: req.policy.clone(), mode: mode.into(), seed, actions, distributions: infos };
    super::finite::check(&response)?;
    Ok(response)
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
            (0..mean.len()).map(|i| model.to_action(i, mean[i] + std[i] * rng.normal() as f32)).collect()
        }
    }
}

/// Runs `POST /v1/divergence` on `net`.
/// `cancel` is polled between blocks of rows and between rows of the Monte-Carlo JS.
pub fn divergence(net: &dyn DifferentiablePolicy, req: &DivergenceRequest, limits: &Limits, cancel: CancelCheck<'_>) -> Result<DivergenceResponse> {
    let model = net.model();
    let (p, q, js_samples) = validate_divergence(req, model, limits)?;
    let rows = req.p_observations.len();
    let dp = net.forward_blocks(&p, rows, cancel)?;
    dp.check_representable("p_observations", "at this observation")?;
    let dq = net.forward_blocks(&q, rows, cancel)?;
    dq.check_representable("q_observations", "at this observation")?;
    let seed = req.seed.unwrap_or(0);
    let d = model.obs_dim();
    let per: Vec<Divergences> = (0..rows)
        .map(|r| {
            if cancel() {
                return Err(Error::Cancelled { message: "the request was cancelled".into() });
            }
            let (p_row, q_row) = (&p[r * d..(r + 1) * d], &q[r * d..(r + 1) * d]);
            let mut rng = Rng::for_values(seed, 0x6476, q_row);
            let mut o = diagnostics::row_divergences(model, &dp, &dq, r, js_samples as usize, &mut rng);
            (o.linf, o.l2) = diagnostics::distances(p_row, q_row);
            Ok(o)
        })
        .collect::<Result<_>>()?;
    let categorical = model.kind() == DistKind::Categorical;
    let response = DivergenceResponse {
        policy: req.policy.clone(),
        mean: Divergences::mean(&per),
        per_observation: per,
        js_method: if categorical { "exact".into() } else { "monte_carlo".into() },
        js_samples: if categorical { 0 } else { js_samples },
    };
    super::finite::check(&response)?;
    Ok(response)
}

/// Checks a divergence request before any work: both batches, their row counts, `js_samples` and
/// the work it makes. Gives both batches as f32 rows and the Monte-Carlo draws per row.
fn validate_divergence(req: &DivergenceRequest, model: &PolicyModel, limits: &Limits) -> Result<(Vec<f32>, Vec<f32>, u64)> {
    let p = validate_batch("p_observations", &req.p_observations, model, limits)?;
    let q = validate_batch("q_observations", &req.q_observations, model, limits)?;
    let rows = req.p_observations.len();
    if req.q_observations.len() != rows {
        return Err(Error::invalid(
            "q_observations",
            format!("has {} rows, p_observations has {rows}; they are compared row by row", req.q_observations.len()),
        ));
    }
    let js_samples = request::js_samples(req.js_samples, model, rows, limits)?;
    Ok((p, q, js_samples))
}

/// `POST /v1/divergence` has always sent `action_shift` before `linf` and `l2` (an attack's
/// diagnostics send it after them): the same values in this answer's own key order, so that its
/// bytes stay what they were.
mod in_row_order {
    use super::Divergences;
    use serde::ser::{Serialize, SerializeStruct, Serializer};

    struct InRowOrder<'a>(&'a Divergences);

    impl Serialize for InRowOrder<'_> {
        fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            let d = self.0;
            let mut m = s.serialize_struct("Divergences", 9)?;
            m.serialize_field("bhattacharyya", &d.bhattacharyya)?;
            m.serialize_field("kl", &d.kl)?;
            m.serialize_field("js", &d.js)?;
            m.serialize_field("js_lower", &d.js_lower)?;
            m.serialize_field("js_upper", &d.js_upper)?;
            m.serialize_field("wasserstein", &d.wasserstein)?;
            m.serialize_field("action_shift", &d.action_shift)?;
            m.serialize_field("linf", &d.linf)?;
            m.serialize_field("l2", &d.l2)?;
            m.end()
        }
    }

    pub fn one<S: Serializer>(d: &Divergences, s: S) -> Result<S::Ok, S::Error> {
        InRowOrder(d).serialize(s)
    }

    pub fn rows<S: Serializer>(rows: &[Divergences], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(rows.iter().map(InRowOrder))
    }
}
