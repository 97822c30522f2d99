//! The attack catalogue: every attack, its parameters, defaults and allowed ranges, as data.
//! Requests are validated against it, and `rlattack attacks` / `GET /v1/attacks` print it.

use super::attack::AttackKind;
use super::divergence::Divergence;
use serde::Serialize;
use serde_json::{json, Value};

/// The paper's settings (§IV): ε = 0.1, α = 2/255, N = 50, start scale 0.001.
pub const DEFAULT_EPSILON: f64 = 0.1;
pub const DEFAULT_ALPHA: f64 = 2.0 / 255.0;
pub const DEFAULT_ITERATIONS: u64 = 50;
pub const DEFAULT_INIT_SCALE: f64 = 0.001;
/// torchattacks' defaults for the rest.
pub const DEFAULT_EOT_SAMPLES: u64 = 2;
pub const DEFAULT_DIVERSITY_PROB: f64 = 0.5;
pub const DEFAULT_RESIZE_RATE: f64 = 0.9;
/// Monte-Carlo draws per distribution for the JS diagnostic of Gaussian policies.
pub const DEFAULT_JS_SAMPLES: u64 = 1000;

/// The engine's hard caps; a server may set lower ones.
pub const MAX_ITERATIONS: u64 = 100_000;
pub const MAX_EOT_SAMPLES: u64 = 1000;
pub const MAX_JS_SAMPLES: u64 = 100_000;
pub const MAX_MAGNITUDE: f64 = 1e6;

/// One attack parameter: type, default, range or choices.
#[derive(Clone, Debug, Serialize)]
#[cfg_attr(feature = "openapi", derive(crate::openapi::ToSchema))]
pub struct ParamSpec {
    pub name: &'static str,
    /// `number`, `integer`, `number_or_array`, `bound`, `string`, `boolean`.
    #[serde(rename = "type")]
    pub kind: &'static str,
    #[cfg_attr(feature = "openapi", schema(value_type = Value))]
    pub default: Value,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub minimum: Option<f64>,
    /// Present (true) when the minimum itself is not allowed.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub exclusive_minimum: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub maximum: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub choices: Option<Vec<&'static str>>,
    pub description: &'static str,
}

#[derive(Clone, Debug, Serialize)]
#[cfg_attr(feature = "openapi", derive(crate::openapi::ToSchema))]
pub struct AttackSpec {
    pub name: &'static str,
    pub description: &'static str,
    pub loss: &'static str,
    pub start: &'static str,
    pub action_spaces: Vec<&'static str>,
    pub parameters: Vec<ParamSpec>,
}

/// `GET /v1/attacks`: the same content as `rlattack attacks --json`.
#[derive(Clone, Debug, Serialize)]
#[cfg_attr(feature = "openapi", derive(crate::openapi::ToSchema))]
pub struct Catalogue {
    pub attacks: Vec<AttackSpec>,
    pub request_options: Vec<ParamSpec>,
}

impl Catalogue {
    /// Every attack with its parameters, and the request-level options.
    pub fn full() -> Catalogue {
        Catalogue { attacks: catalogue(), request_options: request_options() }
    }
}

fn p(name: &'static str, kind: &'static str, default: Value, min: Option<f64>, max: Option<f64>, description: &'static str) -> ParamSpec {
    ParamSpec { name, kind, default, minimum: min, exclusive_minimum: false, maximum: max, choices: None, description }
}

/// Parameters every attack takes.
pub fn common_parameters() -> Vec<ParamSpec> {
    vec![
        p(
            "epsilon",
            "number_or_array",
            json!(DEFAULT_EPSILON),
            Some(0.0),
            Some(MAX_MAGNITUDE),
            "perturbation budget: one number, or one per observation dimension (linf only), in budget_space units",
        ),
        ParamSpec { choices: Some(vec!["linf", "l2"]), ..p("norm", "string", json!("linf"), None, None, "the norm of the budget ball") },
        ParamSpec {
            choices: Some(vec!["raw", "normalized"]),
            ..p(
                "budget_space",
                "string",
                json!("raw"),
                None,
                None,
                "raw observation units, or the policy's normalized units (per-dimension epsilon·std of its normalizer)",
            )
        },
        p(
            "obs_low",
            "bound",
            Value::Null,
            None,
            None,
            "optional lower observation bounds (number, or per dimension with null for none); results are clamped into them",
        ),
        p("obs_high", "bound", Value::Null, None, None, "optional upper observation bounds, as obs_low"),
        p("seed", "integer", json!(0), Some(0.0), Some(u64::MAX as f64), "random seed; the same request and seed give the same bytes"),
    ]
}

fn iterative() -> Vec<ParamSpec> {
    vec![
        ParamSpec {
            exclusive_minimum: true,
            ..p("alpha", "number", json!(DEFAULT_ALPHA), Some(0.0), Some(MAX_MAGNITUDE), "step size per iteration, in budget units")
        },
        p("iterations", "integer", json!(DEFAULT_ITERATIONS), Some(1.0), Some(MAX_ITERATIONS as f64), "number of gradient steps N"),
    ]
}

fn init_scale() -> ParamSpec {
    p(
        "init_scale",
        "number",
        json!(DEFAULT_INIT_SCALE),
        Some(0.0),
        Some(MAX_MAGNITUDE),
        "scale of the Gaussian random start s + init_scale·N(0, I) (budget units); 0 disables it",
    )
}

fn decay(default: f64) -> ParamSpec {
    p("decay", "number", json!(default), Some(0.0), Some(100.0), "momentum decay μ")
}

/// The full catalogue, in a stable order.
pub fn catalogue() -> Vec<AttackSpec> {
    AttackKind::ALL.iter().map(|k| spec(*k)).collect()
}

pub fn spec(kind: AttackKind) -> AttackSpec {
    let both = vec!["continuous", "discrete"];
    let sampled =
        "MSE between an action sampled at s* and one sampled once at s (continuous); cross-entropy against the clean greedy action (discrete)";
    let mut params = common_parameters();
    let (description, loss, start) = match kind {
        AttackKind::None => ("no perturbation: the clean observations, with diagnostics (a baseline row)", "none", "s"),
        AttackKind::Random => ("uniform noise in the ε-ball (per-coordinate U(−ε, ε) for linf, uniform in the ball for l2)", "none", "random"),
        AttackKind::Fgsm => ("FGSM: one signed-gradient step of size ε (l2: one normalised step of length ε)", sampled, "s"),
        AttackKind::Pgd => {
            params.extend(iterative());
            ("PGD: N signed-gradient steps of α from a uniform random start, projected onto the ε-ball", sampled, "s + U(−ε, ε)")
        }
        AttackKind::Tpgd => {
            params.extend(iterative());
            params.push(init_scale());
            (
                "TPGD: PGD on KL(softmax(f(s)) ‖ softmax(f(s*))) over the policy network's outputs (means or logits), as torchattacks",
                "KL between softmaxed network outputs",
                "s + init_scale·N(0, I)",
            )
        }
        AttackKind::Eotpgd => {
            params.extend(iterative());
            params.push(p(
                "eot_samples",
                "integer",
                json!(DEFAULT_EOT_SAMPLES),
                Some(1.0),
                Some(MAX_EOT_SAMPLES as f64),
                "action samples whose gradients are summed per step (expectation over transformation)",
            ));
            ("EOT-PGD: PGD whose gradient is summed over eot_samples fresh action samples per step", sampled, "s + U(−ε, ε)")
        }
        AttackKind::Mifgsm => {
            params.extend(iterative());
            params.push(decay(1.0));
            ("MI-FGSM: signed steps along a momentum of per-observation L1-normalised gradients", sampled, "s")
        }
        AttackKind::Nifgsm => {
            params.extend(iterative());
            params.push(decay(1.0));
            ("NI-FGSM: MI-FGSM with the gradient taken at the Nesterov look-ahead s* + μ·α·m", sampled, "s")
        }
        AttackKind::Difgsm => {
            params.extend(iterative());
            params.push(decay(0.0));
            params.push(p(
                "diversity_prob",
                "number",
                json!(DEFAULT_DIVERSITY_PROB),
                Some(0.0),
                Some(1.0),
                "probability of applying the input-diversity transform",
            ));
            params.push(p("resize_rate", "number", json!(DEFAULT_RESIZE_RATE), Some(0.5), Some(1.0),
              "the transform shrinks the observation vector to a length in [⌊rate·D⌋, D) by linear interpolation and zero-pads it back at a random offset"));
            (
                "DI²-FGSM: MI-FGSM through a random shrink-and-pad of the observation vector, drawn per observation and step (decay 0 by default)",
                sampled,
                "s",
            )
        }
        AttackKind::Dapgd => {
            params.extend(iterative());
            params.push(init_scale());
            params.push(ParamSpec {
                choices: Some(Divergence::NAMES.to_vec()),
                ..p("divergence", "string", json!("bhattacharyya"), None, None,
                  "divergence maximised between π(·|s) and π(·|s*); js uses a Monte-Carlo estimate with 64 fixed draws per distribution; wasserstein is continuous only")
            });
            (
                "DAPGD (the paper's Algorithm 1): PGD on the divergence between the action distributions at s and s*",
                "divergence between action distributions (default Bhattacharyya)",
                "s + init_scale·N(0, I)",
            )
        }
    };
    AttackSpec { name: kind.name(), description, loss, start, action_spaces: both, parameters: params }
}

/// Request-level options that are not attack parameters.
pub fn request_options() -> Vec<ParamSpec> {
    vec![
        p(
            "js_samples",
            "integer",
            json!(DEFAULT_JS_SAMPLES),
            Some(0.0),
            Some(MAX_JS_SAMPLES as f64),
            "Monte-Carlo draws per distribution for the js diagnostic of Gaussian policies (0 reports only the closed-form bounds)",
        ),
        ParamSpec {
            choices: Some(vec!["fused", "candle"]),
            ..p(
                "backend",
                "string",
                json!("fused"),
                None,
                None,
                "fused: hand-written forward and input gradient (fast); candle: candle autograd (reference)",
            )
        },
        p(
            "include_actions",
            "boolean",
            json!(false),
            None,
            None,
            "also return the action distributions and deterministic actions at the clean and adversarial observations",
        ),
    ]
}
