//! The HTTP-only answers (`/info`, `/v1/policies`, `/health`, `/ready`) and the examples of the
//! OpenAPI document.
//!
//! The wire layer's request and answer types describe themselves (they derive `ToSchema` with the
//! crate's `openapi` feature, see [`crate::api`]); the integration tests check every schema
//! against real requests and answers (same property names, every required property present).

use super::error::ErrorBody;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use utoipa::ToSchema;

// The pieces several routes' OpenAPI entries share, written once.

/// The `{id}` of every `/v1/policies/{id}` and `/v1/adversaries/{id}` route (the rule itself is
/// checked by `registry::validate_id`, which answers 422).
#[derive(serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Path)]
pub struct IdPath {
    /// Policy or adversary id: 1–128 of [A-Za-z0-9_.-], not starting with `.`
    #[param(pattern = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,127}$", min_length = 1, max_length = 128)]
    pub id: String,
}

// The shared error answers describe the document only: handlers answer with `ApiError`.

/// 401 of every route that changes what the server holds, when it has an API key.
#[derive(utoipa::IntoResponses)]
#[response(status = 401, description = "The API key is missing or wrong (`unauthorized`)")]
pub struct Unauthorized(pub ErrorBody);

/// 422 of a route whose `{id}` breaks the id rule.
#[derive(utoipa::IntoResponses)]
#[response(status = 422, description = "The id breaks the id rule (`invalid_input`)")]
pub struct BadId(pub ErrorBody);

/// 429 of every route that takes an admission permit.
#[derive(utoipa::IntoResponses)]
#[response(status = 429, description = "At the concurrency limit (`overloaded`); retry after `Retry-After` seconds",
    headers(("Retry-After" = u64, description = "Seconds to wait before retrying")))]
pub struct Overloaded(pub ErrorBody);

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
    /// Learned adversaries by id (`GET /v1/adversaries`).
    pub adversaries: Vec<String>,
    /// Attack names.
    pub attacks: Vec<String>,
    /// Whether PUT/DELETE need an API key.
    pub api_key_required: bool,
    /// The compiled variant of the fused kernels this process runs: `avx512`, `avx2` or
    /// `portable` (the best the CPU has, or the one `RLATTACK_ISA` names). Answers are
    /// byte-reproducible on one variant; the variants round differently (they agree to 1e-5
    /// relative), and a closed-loop evaluation amplifies that, so results to be compared episode
    /// by episode must come from one variant.
    pub kernels: String,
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
    /// Bytes of answers built and not yet sent, all connections together.
    pub max_response_memory: u64,
    /// Seconds a write of an answer may make no progress before the connection is closed.
    pub write_timeout_s: f64,
    /// SO_SNDBUF of each connection (Linux doubles it).
    pub send_buffer_bytes: usize,
    /// Worker threads of the small-request lane (0: none).
    pub small_lane_workers: usize,
    /// Requests the small-request lane admits at once.
    pub small_lane_concurrent: usize,
    /// Work and rows a request may have on the small-request lane.
    pub small_work: u64,
    pub small_rows: usize,
}

/// `GET /v1/policies`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, ToSchema)]
pub struct PolicyList {
    /// One short summary per policy (ids are at most 128 characters, so the whole list is
    /// bounded by `--max-policies`); `GET /v1/policies/{id}` has the detail.
    pub policies: Vec<super::registry::PolicySummary>,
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
