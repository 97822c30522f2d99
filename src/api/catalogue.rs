//! The attack catalogue: every attack, its parameters, defaults and allowed ranges, as data.
//! Requests are validated against it, and `rlattack attacks` / `GET /v1/attacks` print it.

use crate::engine::attack::AttackKind;
use crate::engine::divergence::Divergence;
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
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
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

/// A numeric parameter's name and allowed range, as a typed constant: requests are checked
/// against these and the catalogue prints them, so the two cannot drift.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Range {
    pub name: &'static str,
    pub minimum: Option<f64>,
    /// The minimum itself is not allowed.
    pub exclusive_minimum: bool,
    pub maximum: Option<f64>,
}

impl Range {
    const fn closed(name: &'static str, minimum: f64, maximum: f64) -> Range {
        Range { name, minimum: Some(minimum), exclusive_minimum: false, maximum: Some(maximum) }
    }
}

/// A string parameter's name, default and allowed values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Choice {
    pub name: &'static str,
    pub default: &'static str,
    pub choices: &'static [&'static str],
}

pub const EPSILON: Range = Range::closed("epsilon", 0.0, MAX_MAGNITUDE);
pub const SEED: Range = Range::closed("seed", 0.0, u64::MAX as f64);
pub const ALPHA: Range = Range { exclusive_minimum: true, ..Range::closed("alpha", 0.0, MAX_MAGNITUDE) };
pub const ITERATIONS: Range = Range::closed("iterations", 1.0, MAX_ITERATIONS as f64);
pub const INIT_SCALE: Range = Range::closed("init_scale", 0.0, MAX_MAGNITUDE);
pub const DECAY: Range = Range::closed("decay", 0.0, 100.0);
pub const EOT_SAMPLES: Range = Range::closed("eot_samples", 1.0, MAX_EOT_SAMPLES as f64);
pub const DIVERSITY_PROB: Range = Range::closed("diversity_prob", 0.0, 1.0);
pub const RESIZE_RATE: Range = Range::closed("resize_rate", 0.5, 1.0);
pub const JS_SAMPLES: Range = Range::closed("js_samples", 0.0, MAX_JS_SAMPLES as f64);

pub const NORM: Choice = Choice { name: "norm", default: "linf", choices: &["linf", "l2"] };
pub const BUDGET_SPACE: Choice = Choice { name: "budget_space", default: "raw", choices: crate::engine::attack::BUDGET_SPACES };
pub const DIVERGENCE: Choice = Choice { name: "divergence", default: "bhattacharyya", choices: &Divergence::NAMES };
pub const BACKEND: Choice = Choice { name: "backend", default: "fused", choices: &crate::engine::Backend::NAMES };

/// The parameters an attack takes beyond the common ones (each also in its catalogue entry).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Takes {
    /// `alpha` and `iterations`.
    pub iterative: bool,
    pub init_scale: bool,
    /// `decay`, with this attack's default.
    pub decay: Option<f64>,
    pub eot_samples: bool,
    /// `diversity_prob` and `resize_rate`.
    pub diversity: bool,
    pub divergence: bool,
    /// `adversary`: the id of a learned adversary (sa-rl, pa-ad).
    pub adversary: bool,
}

impl Takes {
    pub fn of(kind: AttackKind) -> Takes {
        let iterative = Takes { iterative: true, ..Takes::default() };
        match kind {
            AttackKind::None | AttackKind::Random | AttackKind::Fgsm => Takes::default(),
            AttackKind::Pgd => iterative,
            AttackKind::Tpgd => Takes { init_scale: true, ..iterative },
            AttackKind::Eotpgd => Takes { eot_samples: true, ..iterative },
            AttackKind::Mifgsm | AttackKind::Nifgsm => Takes { decay: Some(1.0), ..iterative },
            AttackKind::Difgsm => Takes { decay: Some(0.0), diversity: true, ..iterative },
            AttackKind::Dapgd => Takes { init_scale: true, divergence: true, ..iterative },
            AttackKind::SaRl => Takes { adversary: true, ..Takes::default() },
            AttackKind::PaAd => Takes { adversary: true, ..iterative },
        }
    }
}

fn number(r: Range, kind: &'static str, default: Value, description: &'static str) -> ParamSpec {
    ParamSpec {
        name: r.name,
        kind,
        default,
        minimum: r.minimum,
        exclusive_minimum: r.exclusive_minimum,
        maximum: r.maximum,
        choices: None,
        description,
    }
}

fn choice(c: Choice, description: &'static str) -> ParamSpec {
    ParamSpec {
        name: c.name,
        kind: "string",
        default: json!(c.default),
        minimum: None,
        exclusive_minimum: false,
        maximum: None,
        choices: Some(c.choices.to_vec()),
        description,
    }
}

fn unranged(name: &'static str, kind: &'static str, default: Value, description: &'static str) -> ParamSpec {
    ParamSpec { name, kind, default, minimum: None, exclusive_minimum: false, maximum: None, choices: None, description }
}

/// Parameters every attack takes.
pub fn common_parameters() -> Vec<ParamSpec> {
    vec![
        number(
            EPSILON,
            "number_or_array",
            json!(DEFAULT_EPSILON),
            "perturbation budget: one number, or one per observation dimension (linf only), in budget_space units",
        ),
        choice(NORM, "the norm of the budget ball"),
        choice(BUDGET_SPACE, "raw observation units, or the policy's normalized units (per-dimension epsilon·std of its normalizer)"),
        unranged(
            "obs_low",
            "bound",
            Value::Null,
            "optional lower observation bounds (number, or per dimension with null for none); results are clamped into them",
        ),
        unranged("obs_high", "bound", Value::Null, "optional upper observation bounds, as obs_low"),
        number(SEED, "integer", json!(0), "random seed; the same request and seed give the same bytes"),
    ]
}

/// The parameters `takes` names, in the catalogue's order.
fn own_parameters(takes: Takes) -> Vec<ParamSpec> {
    let mut params = Vec::new();
    if takes.iterative {
        params.push(number(ALPHA, "number", json!(DEFAULT_ALPHA), "step size per iteration, in budget units"));
        params.push(number(ITERATIONS, "integer", json!(DEFAULT_ITERATIONS), "number of gradient steps N"));
    }
    if takes.init_scale {
        params.push(number(
            INIT_SCALE,
            "number",
            json!(DEFAULT_INIT_SCALE),
            "scale of the Gaussian random start s + init_scale·N(0, I) (budget units); 0 disables it",
        ));
    }
    if let Some(default) = takes.decay {
        params.push(number(DECAY, "number", json!(default), "momentum decay μ"));
    }
    if takes.eot_samples {
        params.push(number(
            EOT_SAMPLES,
            "integer",
            json!(DEFAULT_EOT_SAMPLES),
            "action samples whose gradients are summed per step (expectation over transformation)",
        ));
    }
    if takes.diversity {
        params.push(number(DIVERSITY_PROB, "number", json!(DEFAULT_DIVERSITY_PROB), "probability of applying the input-diversity transform"));
        params.push(number(RESIZE_RATE, "number", json!(DEFAULT_RESIZE_RATE),
          "the transform shrinks the observation vector to a length in [⌊rate·D⌋, D) by linear interpolation and zero-pads it back at a random offset"));
    }
    if takes.adversary {
        params.push(unranged(
            "adversary",
            "string",
            Value::Null,
            "the id of a loaded adversary of this kind, trained against this policy (GET /v1/adversaries); this or adversary_output is required",
        ));
        params.push(unranged(
            "adversary_output",
            "array",
            Value::Null,
            "instead of adversary: the adversary's output per observation row (sa-rl: u(s), one value per observation dimension; pa-ad: a direction, one per action dimension), as an adversary environment sends it while training one",
        ));
    }
    if takes.divergence {
        params.push(choice(DIVERGENCE,
          "divergence maximised between π(·|s) and π(·|s*); js uses a Monte-Carlo estimate with 64 fixed draws per distribution; wasserstein is continuous only"));
    }
    params
}

/// The full catalogue, in a stable order.
pub fn catalogue() -> Vec<AttackSpec> {
    AttackKind::ALL.iter().map(|k| spec(*k)).collect()
}

pub fn spec(kind: AttackKind) -> AttackSpec {
    let both = vec!["continuous", "discrete"];
    let sampled =
        "MSE between an action sampled at s* and one sampled once at s (continuous); cross-entropy against the clean greedy action (discrete)";
    let continuous = vec!["continuous"];
    let (description, loss, start) = match kind {
        AttackKind::None => ("no perturbation: the clean observations, with diagnostics (a baseline row)", "none", "s"),
        AttackKind::Random => ("uniform noise in the ε-ball (per-coordinate U(−ε, ε) for linf, uniform in the ball for l2)", "none", "random"),
        AttackKind::Fgsm => ("FGSM: one signed-gradient step of size ε (l2: one normalised step of length ε)", sampled, "s"),
        AttackKind::Pgd => ("PGD: N signed-gradient steps of α from a uniform random start, projected onto the ε-ball", sampled, "s + U(−ε, ε)"),
        AttackKind::Tpgd => (
            "TPGD: PGD on KL(softmax(f(s)) ‖ softmax(f(s*))) over the policy network's outputs (means or logits), as torchattacks",
            "KL between softmaxed network outputs",
            "s + init_scale·N(0, I)",
        ),
        AttackKind::Eotpgd => ("EOT-PGD: PGD whose gradient is summed over eot_samples fresh action samples per step", sampled, "s + U(−ε, ε)"),
        AttackKind::Mifgsm => ("MI-FGSM: signed steps along a momentum of per-observation L1-normalised gradients", sampled, "s"),
        AttackKind::Nifgsm => ("NI-FGSM: MI-FGSM with the gradient taken at the Nesterov look-ahead s* + μ·α·m", sampled, "s"),
        AttackKind::Difgsm => (
            "DI²-FGSM: MI-FGSM through a random shrink-and-pad of the observation vector, drawn per observation and step (decay 0 by default)",
            sampled,
            "s",
        ),
        AttackKind::Dapgd => (
            "DAPGD (the paper's Algorithm 1): PGD on the divergence between the action distributions at s and s*",
            "divergence between action distributions (default Bhattacharyya)",
            "s + init_scale·N(0, I)",
        ),
        AttackKind::SaRl => (
            "SA-RL optimal attack (Zhang et al., ICLR 2021): a learned adversary's deterministic output u(s) is the perturbation, δ = ε·tanh(u) per dimension (linf)",
            "none (learned: the adversary was trained on the victim's return or cost)",
            "s + ε·tanh(u(s))",
        ),
        AttackKind::PaAd => (
            "PA-AD (Sun et al., ICLR 2022): a learned director's direction v̂ in action space; N signed-gradient steps of α from a uniform random start move the victim's deterministic action along it (N = 1, α = ε: the paper's actor)",
            "cos(a(s*) − a(s), v̂) + ‖a(s*) − a(s)‖₂",
            "s + U(−ε, ε)",
        ),
    };
    let mut params = common_parameters();
    params.extend(own_parameters(Takes::of(kind)));
    let action_spaces = if kind == AttackKind::PaAd { continuous } else { both };
    AttackSpec { name: kind.name(), description, loss, start, action_spaces, parameters: params }
}

/// Request-level options that are not attack parameters.
pub fn request_options() -> Vec<ParamSpec> {
    vec![
        number(
            JS_SAMPLES,
            "integer",
            json!(DEFAULT_JS_SAMPLES),
            "Monte-Carlo draws per distribution for the js diagnostic of Gaussian policies (0 reports only the closed-form bounds)",
        ),
        choice(BACKEND, "fused: hand-written forward and input gradient (fast); candle: candle autograd (reference)"),
        unranged(
            "include_actions",
            "boolean",
            json!(false),
            "also return the action distributions and deterministic actions at the clean and adversarial observations",
        ),
    ]
}

/// The activations an upload's `?activation=` may name (as `engine::loader::parse_activation`
/// reads them): the schema of that query parameter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum ActivationName {
    Tanh,
    Relu,
}

impl ActivationName {
    pub const ALL: [ActivationName; 2] = [ActivationName::Tanh, ActivationName::Relu];

    pub fn name(self) -> &'static str {
        match self {
            ActivationName::Tanh => "tanh",
            ActivationName::Relu => "relu",
        }
    }
}
