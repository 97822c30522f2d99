//! OpenAPI descriptions of the engine's attack types.
//!
//! The engine's serde types ([`crate::engine::request`], [`crate::engine::diagnostics`],
//! [`crate::engine::catalogue`]) carry no OpenAPI derive, so that the engine stays free of the
//! HTTP stack; these structs describe the same JSON for the spec and are never serialized. The
//! integration tests check each one against real requests and answers (same property names,
//! every required property present), so they cannot drift unnoticed.

#![allow(dead_code)]

use serde_json::{json, Value};
use std::collections::BTreeMap;
use utoipa::ToSchema;

/// A number, or one number per observation dimension.
#[derive(serde::Serialize, ToSchema)]
#[serde(untagged)]
pub enum NumberOrArray {
    Scalar(f64),
    PerDim(Vec<f64>),
}

/// One bound for every dimension, or one per dimension (null = unbounded).
#[derive(serde::Serialize, ToSchema)]
#[serde(untagged)]
pub enum BoundSchema {
    Scalar(f64),
    PerDim(Vec<Option<f64>>),
}

/// `POST /v1/attack`. Only `observations` and `attack` are required; every other parameter
/// defaults as `GET /v1/attacks` says, and a parameter the attack does not take is an error.
#[derive(serde::Serialize, ToSchema)]
#[schema(as = AttackRequest)]
pub struct AttackRequestSchema {
    /// Policy id; may be left out when the service holds exactly one policy.
    pub policy: Option<String>,
    /// Clean observations, one row per observation, each of the policy's observation dimension;
    /// finite numbers only.
    pub observations: Vec<Vec<f64>>,
    /// Attack name: none, random, fgsm, pgd, tpgd, eotpgd, mifgsm, nifgsm, difgsm, dapgd.
    pub attack: String,
    /// Budget ε ≥ 0: one number, or one per dimension (linf only). Default 0.1.
    pub epsilon: Option<NumberOrArray>,
    /// Step size α > 0 (iterative attacks). Default 2/255.
    pub alpha: Option<f64>,
    /// Iterations N ≥ 1 (iterative attacks), at most the server's `max_iterations`. Default 50.
    pub iterations: Option<u64>,
    /// `linf` (default) or `l2`.
    pub norm: Option<String>,
    /// Scale of the Gaussian random start (tpgd, dapgd). Default 0.001.
    pub init_scale: Option<f64>,
    /// Momentum decay μ (mifgsm, nifgsm, difgsm).
    pub decay: Option<f64>,
    /// Action samples per step (eotpgd). Default 2.
    pub eot_samples: Option<u64>,
    /// Probability of the input-diversity transform (difgsm). Default 0.5.
    pub diversity_prob: Option<f64>,
    /// Shrink rate of the input-diversity transform (difgsm). Default 0.9.
    pub resize_rate: Option<f64>,
    /// Divergence DAPGD maximises: bhattacharyya (default), kl, js, wasserstein.
    pub divergence: Option<String>,
    /// `raw` (default) or `normalized` (ε in units of the policy's normalizer std).
    pub budget_space: Option<String>,
    pub obs_low: Option<BoundSchema>,
    pub obs_high: Option<BoundSchema>,
    /// Random seed (default 0): the same request and seed give the same bytes.
    pub seed: Option<u64>,
    /// Monte-Carlo draws for the js diagnostic of Gaussian policies (default 1000).
    pub js_samples: Option<u64>,
    /// `fused` (default, hand-written gradients) or `candle` (autograd reference).
    pub backend: Option<String>,
    /// Also return the action distributions and deterministic actions at the clean and
    /// adversarial observations.
    pub include_actions: Option<bool>,
}

/// Action distribution and deterministic action of one observation.
#[derive(serde::Serialize, ToSchema)]
#[schema(as = ActionInfo)]
pub struct ActionInfoSchema {
    /// Gaussian: the mean (pre-squash).
    pub mean: Option<Vec<f32>>,
    /// Gaussian: the standard deviation.
    pub std: Option<Vec<f32>>,
    /// Categorical: the action probabilities.
    pub probabilities: Option<Vec<f32>>,
    /// The deterministic action (squashed/scaled or clipped mean; `[index]` for categorical).
    pub action: Vec<f32>,
}

#[derive(serde::Serialize, ToSchema)]
#[schema(as = ActionsPair)]
pub struct ActionsPairSchema {
    pub clean: Vec<ActionInfoSchema>,
    pub adversarial: Vec<ActionInfoSchema>,
}

/// Diagnostics of one observation, in nats, clean P to adversarial Q.
#[derive(serde::Serialize, ToSchema)]
#[schema(as = ObservationDiagnostics)]
pub struct ObservationDiagnosticsSchema {
    pub bhattacharyya: f64,
    pub kl: f64,
    pub js: Option<f64>,
    pub js_lower: f64,
    pub js_upper: f64,
    pub wasserstein: Option<f64>,
    /// ‖s* − s‖∞ in raw units.
    pub linf: f64,
    pub l2: f64,
    pub action_shift: f64,
    /// Steps skipped because the gradient held a NaN or infinity.
    pub nan_gradients: u32,
}

#[derive(serde::Serialize, ToSchema)]
#[schema(as = MeanDiagnostics)]
pub struct MeanDiagnosticsSchema {
    pub bhattacharyya: f64,
    pub kl: f64,
    pub js: Option<f64>,
    pub js_lower: f64,
    pub js_upper: f64,
    pub wasserstein: Option<f64>,
    pub linf: f64,
    pub l2: f64,
    pub action_shift: f64,
}

#[derive(serde::Serialize, ToSchema)]
#[schema(as = Diagnostics)]
pub struct DiagnosticsSchema {
    pub per_observation: Vec<ObservationDiagnosticsSchema>,
    pub mean: MeanDiagnosticsSchema,
    pub nan_gradients: u64,
    /// `exact` (categorical) or `monte_carlo` (Gaussian).
    pub js_method: String,
    pub js_samples: u64,
}

/// The values the attack ran with, defaults filled in.
#[derive(serde::Serialize, ToSchema)]
#[schema(as = ResolvedParameters)]
pub struct ResolvedParametersSchema {
    pub epsilon: NumberOrArray,
    pub norm: String,
    pub budget_space: String,
    pub obs_low: Option<Vec<Option<f64>>>,
    pub obs_high: Option<Vec<Option<f64>>>,
    pub seed: u64,
    pub alpha: Option<f64>,
    pub iterations: Option<u64>,
    pub init_scale: Option<f64>,
    pub decay: Option<f64>,
    pub eot_samples: Option<u64>,
    pub diversity_prob: Option<f64>,
    pub resize_rate: Option<f64>,
    pub divergence: Option<String>,
    pub js_samples: u64,
    pub backend: String,
}

#[derive(serde::Serialize, ToSchema)]
#[schema(as = Timings)]
pub struct TimingsSchema {
    pub attack_ms: f64,
    pub diagnostics_ms: f64,
    pub total_ms: f64,
}

/// The answer to `POST /v1/attack`.
#[derive(serde::Serialize, ToSchema)]
#[schema(as = AttackResponse)]
pub struct AttackResponseSchema {
    /// One row per input row, within the budget.
    pub adversarial_observations: Vec<Vec<f32>>,
    pub diagnostics: DiagnosticsSchema,
    /// Present when the request set `include_actions`.
    pub actions: Option<ActionsPairSchema>,
    pub policy: Option<String>,
    pub attack: String,
    pub parameters: ResolvedParametersSchema,
    pub timings: TimingsSchema,
}

/// One attack parameter: type, default, range or choices.
#[derive(serde::Serialize, ToSchema)]
#[schema(as = ParamSpec)]
pub struct ParamSpecSchema {
    pub name: String,
    /// `number`, `integer`, `number_or_array`, `bound`, `string`, `boolean`.
    #[serde(rename = "type")]
    pub kind: String,
    #[schema(value_type = Value)]
    pub default: Value,
    pub minimum: Option<f64>,
    /// Present (true) when the minimum itself is not allowed.
    pub exclusive_minimum: Option<bool>,
    pub maximum: Option<f64>,
    pub choices: Option<Vec<String>>,
    pub description: String,
}

#[derive(serde::Serialize, ToSchema)]
#[schema(as = AttackSpec)]
pub struct AttackSpecSchema {
    pub name: String,
    pub description: String,
    pub loss: String,
    pub start: String,
    pub action_spaces: Vec<String>,
    pub parameters: Vec<ParamSpecSchema>,
}

/// `GET /v1/attacks`: the same content as `rlattack attacks --json`.
#[derive(serde::Serialize, ToSchema)]
#[schema(as = Catalogue)]
pub struct CatalogueSchema {
    pub attacks: Vec<AttackSpecSchema>,
    pub request_options: Vec<ParamSpecSchema>,
}

/// The example observation used in the spec: a 60-dimensional row (the bundled policy's size).
fn example_row(v: f64) -> Vec<f64> {
    (0..60).map(|i| ((i as f64) * 0.37 + v).sin() * 0.5).map(|x| (x * 1000.0).round() / 1000.0).collect()
}

pub fn attack_example() -> Value {
    json!({
        "policy": "paper-shape-untrained",
        "observations": [example_row(0.0)],
        "attack": "dapgd",
        "epsilon": 0.1,
        "alpha": 0.01,
        "iterations": 100,
        "include_actions": true
    })
}

pub fn act_example() -> Value {
    json!({"policy": "paper-shape-untrained", "observations": [example_row(0.0)], "mode": "sample", "seed": 7})
}

pub fn divergence_example() -> Value {
    json!({
        "policy": "paper-shape-untrained",
        "p_observations": [example_row(0.0)],
        "q_observations": [example_row(0.1)],
        "js_samples": 1000
    })
}

pub fn attack_response_example() -> Value {
    json!({
        "adversarial_observations": [example_row(0.05)],
        "diagnostics": {
            "per_observation": [{"bhattacharyya": 0.0123, "kl": 0.0492, "js": 0.0061, "js_lower": 0.0085,
              "js_upper": 0.0122, "wasserstein": 0.157, "linf": 0.1, "l2": 0.77, "action_shift": 0.157, "nan_gradients": 0}],
            "mean": {"bhattacharyya": 0.0123, "kl": 0.0492, "js": 0.0061, "js_lower": 0.0085, "js_upper": 0.0122,
              "wasserstein": 0.157, "linf": 0.1, "l2": 0.77, "action_shift": 0.157},
            "nan_gradients": 0, "js_method": "monte_carlo", "js_samples": 1000
        },
        "actions": {
            "clean": [{"mean": [0.08, -0.11], "std": [0.6065, 0.6065], "action": [0.08, -0.11]}],
            "adversarial": [{"mean": [0.19, -0.22], "std": [0.6065, 0.6065], "action": [0.19, -0.22]}]
        },
        "policy": "paper-shape-untrained",
        "attack": "dapgd",
        "parameters": {"epsilon": 0.1, "norm": "linf", "budget_space": "raw", "seed": 0, "alpha": 0.01,
          "iterations": 100, "init_scale": 0.001, "divergence": "bhattacharyya", "js_samples": 1000, "backend": "fused"},
        "timings": {"attack_ms": 0.9, "diagnostics_ms": 0.2, "total_ms": 1.2}
    })
}

/// `GET /info`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, ToSchema)]
pub struct Info {
    pub name: String,
    pub version: String,
    pub limits: LimitsInfo,
    /// Loaded policy ids.
    pub policies: Vec<String>,
    /// Attack names.
    pub attacks: Vec<String>,
    /// Whether PUT/DELETE need an API key.
    pub api_key_required: bool,
}

/// The limits every request is checked against (all settable by flag or environment variable).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, ToSchema)]
pub struct LimitsInfo {
    /// Largest JSON request body, bytes (`--max-body-bytes`).
    pub max_body_bytes: usize,
    /// Largest policy upload, bytes (`--max-upload-bytes`).
    pub max_upload_bytes: usize,
    /// Rows per request (`--max-rows`).
    pub max_rows: usize,
    /// Iterations per attack request (`--max-iterations`).
    pub max_iterations: u64,
    /// rows × iterations × eot_samples per attack request, and rows × js_samples per attack or divergence request (`--max-work`).
    pub max_work: u64,
    /// Engine requests admitted at once, running or waiting; past it the answer is 429 (`--max-concurrent`).
    pub max_concurrent: usize,
    /// Engine worker threads (`--workers`).
    pub workers: usize,
    /// Threads one attack may split its rows over (`--attack-threads`).
    pub attack_threads: usize,
    /// Per-request deadline, seconds (`--request-timeout`).
    pub request_timeout_s: f64,
    /// RAYON_NUM_THREADS in effect.
    pub rayon_num_threads: Option<String>,
    /// Linear layers one policy may have (`--max-layers`).
    pub max_layers: usize,
    /// Parameters one policy file may declare (`--max-policy-params`).
    pub max_policy_params: usize,
    /// Estimated resident bytes of all policies together (`--max-policy-memory`).
    pub max_policy_memory: u64,
    /// Estimated resident bytes of the policies held now.
    pub policy_memory_used: u64,
    /// Policies held at once (`--max-policies`).
    pub max_policies: usize,
    /// Seconds to send a request header, or to start the next request on an idle connection (`--header-read-timeout`).
    pub header_read_timeout_s: f64,
    /// Seconds to send a request body (`--body-read-timeout`).
    pub body_read_timeout_s: f64,
    /// Bytes of request bodies in memory at once (`--max-body-memory`).
    pub max_body_memory: u64,
    /// Open connections at once (`--max-connections`).
    pub max_connections: usize,
    /// Seconds shutdown waits for requests in flight (`--shutdown-grace`).
    pub shutdown_grace_s: f64,
}

/// `GET /v1/policies`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, ToSchema)]
pub struct PolicyList {
    pub policies: Vec<super::registry::PolicyInfo>,
}

/// `GET /health` and `GET /ready`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, ToSchema)]
pub struct Status {
    /// `ok`.
    pub status: String,
    /// `/ready`: every policy, with the time in ms its load-time self-check (a forward pass of
    /// both backends, outputs finite) took.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checked: Option<BTreeMap<String, f64>>,
}
