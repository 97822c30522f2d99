//! # rlattack
//!
//! Adversarial observation attacks on reinforcement-learning policies: DAPGD (projected
//! sign-gradient ascent on the Bhattacharyya distance between the policy's action distributions
//! at the clean and the perturbed observation) and the baselines FGSM, DI²-FGSM, MI-FGSM,
//! NI-FGSM, PGD, TPGD and EOT-PGD, with divergence diagnostics.
//!
//! ## Layout
//!
//! - [`engine`]: everything numerical, and no wire format or web crate.
//!   - [`engine::model`]: the policy as plain data and the [`engine::model::DifferentiablePolicy`]
//!     trait (forward + input vector-Jacobian product).
//!   - [`engine::FusedMlp`]: hand-written MLP forward/backward (the fast path);
//!     [`engine::CandleMlp`]: the same through candle autograd (the reference path).
//!   - [`engine::loader`]: safetensors, OmniSafe `.pt`, SB3 `policy.pth`; [`engine::tensors`]:
//!     what every file reader shares (the tensors, their limits, the layers built from them).
//!   - [`engine::divergence`]: closed forms, Monte-Carlo JS, and their gradients.
//!   - [`engine::attack`]: the attack loops, projections and the budget check.
//!   - [`engine::adversary`]: learned adversaries (SA-RL, PA-AD) and their checks.
//!   - crate-private: `engine::math` (argmax, softmax), the file readers (`pickle`, `torchfile`,
//!     `zipread`, `sb3`, `le_bytes`) and `rng`; the parts callers need are re-exported at
//!     [`engine`]'s root ([`engine::Rng`], [`engine::read_vecnormalize`], [`engine::ZipArchive`],
//!     [`engine::Isa`]).
//! - [`api`]: the wire layer between the engine and the service.
//!   - [`api::request`]: request/response types and validation; [`api::run_attack_request`] runs
//!     one on the engine.
//!   - [`api::catalogue`]: attacks, parameters, defaults and ranges as data.
//!   - [`api::diagnostics`]: per-observation divergences and perturbation sizes.
//!   - [`api::ops`]: actions (`/v1/act`) and divergences between two batches (`/v1/divergence`).
//!   - [`api::binary`]: the safetensors encoding of requests and answers.
//! - [`http`]: the HTTP/JSON service (`rlattack serve`), and nothing numerical; it never touches
//!   candle, and the engine never touches axum.
//!   - [`http::config`]: the serve flags (clap, each also an `RLATTACK_*` environment variable).
//!   - [`http::routes`]: the handlers, each with its OpenAPI annotation; [`http::schema`]: the
//!     service's own answers (info, policies, health) and the document's examples.
//!   - [`http::pool`]: the engine's dedicated worker threads, admission limit, cancellation.
//!   - [`http::registry`]: the policies by id; [`http::error`]: the one JSON error body;
//!     [`http::metrics`]: Prometheus.
//! - [`error`]: the one domain error enum every layer shares.
//! - `src/main.rs`: the `rlattack` binary (offline commands, `serve`, `openapi`).
//!
//! The feature `openapi` (on by default) builds [`http`] and makes the wire types of [`api`]
//! derive their OpenAPI schemas; without it the crate is the engine, the wire layer and the
//! offline commands, and compiles none of the web stack.

pub mod api;
pub mod engine;
pub mod error;
#[cfg(feature = "openapi")]
pub mod http;

pub use error::{Error, Result};
