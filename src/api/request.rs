//! The attack request and response as plain serde types (the CLI's input/output files and the
//! HTTP API's bodies), and the validation that turns a request into an [`AttackConfig`].
//!
//! Validation runs before any work and every error names the field and the rule it broke.

use super::catalogue::{self, Choice, Range, Takes};
pub use super::diagnostics::ActionInfo;
use super::diagnostics::Diagnostics;
use super::matrix::{Batch, Matrix};
use crate::engine::attack::{AttackConfig, AttackKind, Norm};
use crate::engine::divergence::Divergence;
use crate::engine::model::{DistKind, PolicyModel};
use crate::engine::Backend;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// An optional whole number ≥ 0 as JSON Schema's `integer` allows it: `5` or `5.0` (what Python
/// writes for a numpy float); a fraction, a negative number or one past u64 is refused, by name.
pub(crate) fn whole_number<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Option<u64>, D::Error> {
    struct Whole;
    impl serde::de::Visitor<'_> for Whole {
        type Value = u64;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a whole number ≥ 0")
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<u64, E> {
            Ok(v)
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<u64, E> {
            u64::try_from(v).map_err(|_| E::custom(format!("{v} is negative; expected a whole number ≥ 0")))
        }
        fn visit_f64<E: serde::de::Error>(self, v: f64) -> std::result::Result<u64, E> {
            // 2⁶⁴ is the first f64 past u64; every integral f64 below it converts exactly.
            if v.fract() == 0.0 && (0.0..18_446_744_073_709_551_616.0).contains(&v) {
                Ok(v as u64)
            } else {
                Err(E::custom(format!("{v} is not a whole number ≥ 0 (at most 2^64 - 1)")))
            }
        }
    }
    struct Maybe;
    impl<'de> serde::de::Visitor<'de> for Maybe {
        type Value = Option<u64>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a whole number ≥ 0 or null")
        }
        fn visit_none<E: serde::de::Error>(self) -> std::result::Result<Option<u64>, E> {
            Ok(None)
        }
        fn visit_unit<E: serde::de::Error>(self) -> std::result::Result<Option<u64>, E> {
            Ok(None)
        }
        fn visit_some<D: serde::Deserializer<'de>>(self, d: D) -> std::result::Result<Option<u64>, D::Error> {
            d.deserialize_any(Whole).map(Some)
        }
    }
    d.deserialize_option(Maybe)
}

/// A budget: ε, or one ε per observation dimension (its schema is written out below).
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum NumberOrVec {
    Scalar(f64),
    PerDim(Vec<f64>),
}

/// ε's schema: a number, or an array of numbers, each in [`catalogue::EPSILON`]'s range (a derive
/// cannot put the range on both branches).
#[cfg(feature = "openapi")]
mod epsilon_schema {
    use super::{catalogue, NumberOrVec};
    use utoipa::openapi::schema::{ArrayBuilder, KnownFormat, ObjectBuilder, OneOfBuilder, SchemaFormat, Type};
    use utoipa::openapi::{RefOr, Schema};
    use utoipa::{PartialSchema, ToSchema};

    impl PartialSchema for NumberOrVec {
        fn schema() -> RefOr<Schema> {
            let range = catalogue::EPSILON;
            let number = || {
                ObjectBuilder::new()
                    .schema_type(Type::Number)
                    .format(Some(SchemaFormat::KnownFormat(KnownFormat::Double)))
                    .minimum(range.minimum)
                    .maximum(range.maximum)
            };
            OneOfBuilder::new()
                .item(number())
                .item(ArrayBuilder::new().items(number()))
                .description(Some("A number, or one number per observation dimension."))
                .into()
        }
    }

    impl ToSchema for NumberOrVec {}
}

/// One bound for every dimension, or one per dimension (null = unbounded).
// An observation bound: obs_low or obs_high.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum Bound {
    Scalar(f64),
    PerDim(Vec<Option<f64>>),
}

// "A number or an array" by hand: serde's derived untagged enums first buffer the whole value as
// a generic tree (~40 bytes per array element) to try each variant, which made a 16 MB epsilon
// array cost ~350 MB to parse. These visitors read the array straight into its Vec.
struct NumberOrSeq<T>(std::marker::PhantomData<T>);

impl<'de, T: Deserialize<'de>> serde::de::Visitor<'de> for NumberOrSeq<T> {
    type Value = std::result::Result<f64, Vec<T>>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a number or an array")
    }
    fn visit_f64<E>(self, v: f64) -> std::result::Result<Self::Value, E> {
        Ok(Ok(v))
    }
    fn visit_i64<E>(self, v: i64) -> std::result::Result<Self::Value, E> {
        Ok(Ok(v as f64))
    }
    fn visit_u64<E>(self, v: u64) -> std::result::Result<Self::Value, E> {
        Ok(Ok(v as f64))
    }
    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<Self::Value, A::Error> {
        let mut out = Vec::new();
        while let Some(v) = seq.next_element()? {
            out.push(v);
        }
        Ok(Err(out))
    }
}

impl<'de> Deserialize<'de> for NumberOrVec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        Ok(match d.deserialize_any(NumberOrSeq::<f64>(std::marker::PhantomData))? {
            Ok(v) => NumberOrVec::Scalar(v),
            Err(v) => NumberOrVec::PerDim(v),
        })
    }
}

impl<'de> Deserialize<'de> for Bound {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        Ok(match d.deserialize_any(NumberOrSeq::<Option<f64>>(std::marker::PhantomData))? {
            Ok(v) => Bound::Scalar(v),
            Err(v) => Bound::PerDim(v),
        })
    }
}

/// `POST /v1/attack`. Only `observations` and `attack` are required; every other parameter
/// defaults as `GET /v1/attacks` says, and a parameter the attack does not take is an error.
// Also `rlattack attack --input`, where `policy` is not used (the CLI takes `--policy FILE`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct AttackRequest {
    /// Policy id; may be left out when the service holds exactly one policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// Clean observations, one row per observation, each of the policy's observation dimension;
    /// finite numbers only.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Vec<f64>>))]
    pub observations: Batch,
    /// Attack name: none, random, fgsm, pgd, tpgd, eotpgd, mifgsm, nifgsm, difgsm, dapgd, sa-rl, pa-ad.
    pub attack: String,
    /// The id of a learned adversary (sa-rl, pa-ad only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adversary: Option<String>,
    /// A learned attack's adversary output per observation row, instead of a served `adversary`
    /// (what an adversary environment sends while it trains one): sa-rl: u(s), one value per
    /// observation dimension; pa-ad: the direction, one value per action dimension.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(value_type = Option<Vec<Vec<f64>>>))]
    pub adversary_output: Option<Batch>,
    /// Budget ε ≥ 0: one number, or one per dimension (linf only). Default 0.1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epsilon: Option<NumberOrVec>,
    /// Step size α > 0 (iterative attacks). Default 2/255.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0, maximum = 1e6))]
    pub alpha: Option<f64>,
    /// Iterations N ≥ 1 (iterative attacks), at most the server's `max_iterations`. Default 50.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "whole_number")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 100_000))]
    pub iterations: Option<u64>,
    /// `linf` (default) or `l2`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub norm: Option<String>,
    /// Scale of the Gaussian random start (tpgd, dapgd). Default 0.001.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 1e6))]
    pub init_scale: Option<f64>,
    /// Momentum decay μ (mifgsm, nifgsm, difgsm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 100))]
    pub decay: Option<f64>,
    /// Action samples per step (eotpgd). Default 2.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "whole_number")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 1000))]
    pub eot_samples: Option<u64>,
    /// Probability of the input-diversity transform (difgsm). Default 0.5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 1))]
    pub diversity_prob: Option<f64>,
    /// Shrink rate of the input-diversity transform (difgsm). Default 0.9.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0.5, maximum = 1))]
    pub resize_rate: Option<f64>,
    /// Divergence DAPGD maximises: bhattacharyya (default), kl, js, wasserstein.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub divergence: Option<String>,
    /// `raw` (default) or `normalized` (ε in units of the policy's normalizer std).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub budget_space: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_low: Option<Bound>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_high: Option<Bound>,
    /// Random seed (default 0): the same request and seed give the same bytes.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "whole_number")]
    #[cfg_attr(feature = "openapi", schema(format = "uint64"))]
    pub seed: Option<u64>,
    /// Monte-Carlo draws for the js diagnostic of Gaussian policies (default 1000).
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "whole_number")]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 100_000))]
    pub js_samples: Option<u64>,
    /// `fused` (default, hand-written gradients) or `candle` (autograd reference).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backend: Option<String>,
    /// Also return the action distributions and deterministic actions at the clean and
    /// adversarial observations.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub include_actions: Option<bool>,
}

/// The values the attack ran with, defaults filled in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ResolvedParameters {
    pub epsilon: NumberOrVec,
    pub norm: String,
    pub budget_space: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub obs_low: Option<Vec<Option<f64>>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub obs_high: Option<Vec<Option<f64>>>,
    #[cfg_attr(feature = "openapi", schema(format = "uint64"))]
    pub seed: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub iterations: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_scale: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decay: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eot_samples: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub diversity_prob: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub resize_rate: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub divergence: Option<String>,
    pub js_samples: u64,
    pub backend: String,
    /// The learned adversary that ran (sa-rl, pa-ad).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adversary: Option<AdversaryUse>,
}

/// Which learned adversary an attack used, and what it was trained for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AdversaryUse {
    pub id: String,
    /// `reward` or `cost`.
    pub objective: String,
    /// The ε it was trained with (budget_space units).
    pub trained_epsilon: f64,
    /// Set when the request's ε differs from the trained one (allowed, and said).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ActionsPair {
    pub clean: Vec<ActionInfo>,
    pub adversarial: Vec<ActionInfo>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Timings {
    pub attack_ms: f64,
    pub diagnostics_ms: f64,
    pub total_ms: f64,
}

/// The answer to `POST /v1/attack`.
// Also what `rlattack attack` writes.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AttackResponse {
    /// One row per input row, within the budget.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Vec<f32>>))]
    pub adversarial_observations: Matrix<f32>,
    pub diagnostics: Diagnostics,
    /// Present when the request set `include_actions`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actions: Option<ActionsPair>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    pub attack: String,
    pub parameters: ResolvedParameters,
    pub timings: Timings,
}

/// Size limits a request is checked against before any work.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub max_rows: usize,
    pub max_iterations: u64,
    /// rows × iterations × eot samples.
    pub max_work: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits { max_rows: 65_536, max_iterations: catalogue::MAX_ITERATIONS, max_work: 2_000_000_000 }
    }
}

/// Everything needed to run and report one request.
#[derive(Clone, Debug)]
pub struct ResolvedRequest {
    pub config: AttackConfig,
    pub parameters: ResolvedParameters,
    pub observations: Vec<f32>,
    pub rows: usize,
    pub js_samples: usize,
    pub backend: Backend,
    pub include_actions: bool,
}

fn check_range(spec: &Range, v: f64) -> Result<()> {
    let name = spec.name;
    if !v.is_finite() {
        return Err(Error::invalid(name, "must be a finite number"));
    }
    if let Some(min) = spec.minimum {
        if spec.exclusive_minimum && v <= min {
            return Err(Error::invalid(name, format!("must be > {min}, got {v}")));
        }
        if v < min {
            return Err(Error::invalid(name, format!("must be ≥ {min}, got {v}")));
        }
    }
    if let Some(max) = spec.maximum {
        if v > max {
            return Err(Error::invalid(name, format!("must be ≤ {max}, got {v}")));
        }
    }
    Ok(())
}

/// A choice read into its type once (`parse` knows every name of `spec.choices`).
fn choice_of<T>(spec: &Choice, given: &Option<String>, parse: fn(&str) -> Option<T>) -> Result<T> {
    let name = choice(spec, given)?;
    parse(&name).ok_or_else(|| Error::internal(format!("`{}`: the catalogue's {name:?} has no meaning here", spec.name)))
}

fn choice(spec: &Choice, given: &Option<String>) -> Result<String> {
    match given {
        None => Ok(spec.default.to_string()),
        Some(s) if spec.choices.contains(&s.as_str()) => Ok(s.clone()),
        Some(s) => Err(Error::unknown(spec.name, s.as_str(), spec.choices)),
    }
}

fn to_f32(field: &str, v: f64) -> Result<f32> {
    if !v.is_finite() {
        return Err(Error::invalid(field, "must be a finite number"));
    }
    if v.abs() > f32::MAX as f64 {
        return Err(Error::invalid(field, format!("{v} is outside the f32 range the policy computes in")));
    }
    Ok(v as f32)
}

fn resolve_bound(field: &str, b: &Option<Bound>, d: usize) -> Result<Option<Vec<Option<f64>>>> {
    let v = match b {
        None => return Ok(None),
        Some(Bound::Scalar(x)) => vec![Some(*x); d],
        Some(Bound::PerDim(v)) => {
            if v.len() != d {
                return Err(Error::invalid(field, format!("has {} entries, the policy's observations have {d}", v.len())));
            }
            v.clone()
        }
    };
    for (i, x) in v.iter().enumerate() {
        if let Some(x) = x {
            to_f32(&format!("{field}[{i}]"), *x)?;
        }
    }
    Ok(Some(v))
}

/// The budget a request names: its norm, space and ε, as the attack uses them.
struct Budget {
    norm_name: String,
    norm: Norm,
    budget_space: String,
    epsilon: NumberOrVec,
    /// ε per dimension, in budget units.
    per_dim: Vec<f32>,
    /// Budget units → raw units per dimension.
    scale: Vec<f32>,
}

/// The observation bounds as given (for the answer) and as the attack clamps into them.
struct Bounds {
    given_low: Option<Vec<Option<f64>>>,
    given_high: Option<Vec<Option<f64>>>,
    low: Option<Vec<f32>>,
    high: Option<Vec<f32>>,
}

/// The attack's own parameters, defaults filled in; None for those it does not take.
struct Parameters {
    alpha: Option<f64>,
    iterations: Option<u64>,
    init_scale: Option<f64>,
    decay: Option<f64>,
    eot_samples: Option<u64>,
    diversity_prob: Option<f64>,
    resize_rate: Option<f64>,
    divergence: Option<Divergence>,
}

/// A parameter the attack takes gets its default when not given; one it does not take stays None.
fn number(taken: bool, spec: &Range, given: Option<f64>, default: f64) -> Result<Option<f64>> {
    if !taken {
        return Ok(None);
    }
    let v = given.unwrap_or(default);
    check_range(spec, v)?;
    Ok(Some(v))
}

/// As [`number`], for an integer with an optional server limit.
fn integer(taken: bool, spec: &Range, given: Option<u64>, default: u64, cap: Option<u64>) -> Result<Option<u64>> {
    if !taken {
        return Ok(None);
    }
    let v = given.unwrap_or(default);
    check_range(spec, v as f64)?;
    if let Some(cap) = cap {
        if v > cap {
            return Err(Error::LimitExceeded { field: spec.name.into(), message: format!("{v} exceeds the limit of {cap}") });
        }
    }
    Ok(Some(v))
}

impl AttackRequest {
    /// Validates the request against the catalogue, the policy and the limits, in this order:
    /// the parameters it names, the observations, the budget, the bounds, the attack's
    /// parameters, the request options, the work.
    pub fn resolve(&self, model: &PolicyModel, limits: &Limits) -> Result<ResolvedRequest> {
        let kind = AttackKind::parse(&self.attack).ok_or_else(|| Error::unknown("attack", &self.attack, &AttackKind::NAMES))?;
        let takes = Takes::of(kind);
        self.check_applies(kind, takes)?;
        if kind == AttackKind::Tpgd && model.act_dim() < 2 {
            return Err(Error::invalid(
                "attack",
                "`tpgd` maximises the KL between softmaxes of the policy's outputs, and a softmax over this policy's one output is constant: \
                     the attack could not move it. Use `dapgd` (the divergence between the action distributions) or `pgd`",
            ));
        }
        match (&self.adversary, &self.adversary_output) {
            (None, None) if kind.learned() => {
                return Err(Error::invalid(
                    "adversary",
                    format!("attack `{}` needs `adversary` (the id of a loaded {0} adversary) or `adversary_output`", kind.name()),
                ))
            }
            (Some(_), Some(_)) => return Err(Error::invalid("adversary_output", "give `adversary` or `adversary_output`, not both")),
            _ => {}
        }
        if kind == AttackKind::PaAd && model.kind() == DistKind::Categorical {
            return Err(Error::invalid("attack", "`pa-ad` moves a continuous action along a direction; this policy is categorical"));
        }
        let observations = validate_batch("observations", &self.observations, model, limits)?;
        let rows = self.observations.rows();
        let guide_width = if kind == AttackKind::SaRl { model.obs_dim() } else { model.act_dim() };
        let guide = match &self.adversary_output {
            Some(out) if out.rows() != rows => {
                return Err(Error::invalid("adversary_output", format!("has {} rows for {rows} observations", out.rows())))
            }
            Some(out) => flat_rows("adversary_output", out, guide_width, "the attack takes")?,
            None => Vec::new(),
        };
        let budget = self.resolve_budget(model)?;
        if kind == AttackKind::SaRl && budget.norm == Norm::L2 {
            return Err(Error::invalid("norm", "`sa-rl` perturbs each dimension by ε·tanh(u): it takes linf only"));
        }
        let bounds = self.resolve_bounds(model.obs_dim(), &observations)?;
        let params = self.resolve_parameters(takes, model, limits)?;
        check_reach(&budget, &params, &observations, model.obs_dim())?;
        let backend = choice_of(&catalogue::BACKEND, &self.backend, Backend::parse)?;
        check_work(rows, &params, limits)?;
        let js_samples = js_samples(self.js_samples, model, rows, limits)?;

        let seed = self.seed.unwrap_or(0);
        let config = AttackConfig {
            kind,
            norm: budget.norm,
            epsilon: budget.per_dim,
            alpha: params.alpha.unwrap_or(catalogue::DEFAULT_ALPHA) as f32,
            iterations: params.iterations.unwrap_or(1) as usize,
            init_scale: params.init_scale.unwrap_or(0.0) as f32,
            decay: params.decay.unwrap_or(0.0) as f32,
            eot_samples: params.eot_samples.unwrap_or(1) as usize,
            diversity_prob: params.diversity_prob.unwrap_or(0.0) as f32,
            resize_rate: params.resize_rate.unwrap_or(1.0) as f32,
            divergence: params.divergence.unwrap_or(Divergence::Bhattacharyya),
            scale: budget.scale,
            obs_low: bounds.low,
            obs_high: bounds.high,
            seed,
            guide_width: if guide.is_empty() { 0 } else { guide_width },
            guide,
            settle: true,
        };
        let parameters = ResolvedParameters {
            epsilon: budget.epsilon,
            norm: budget.norm_name,
            budget_space: budget.budget_space,
            obs_low: bounds.given_low,
            obs_high: bounds.given_high,
            seed,
            alpha: params.alpha,
            iterations: params.iterations,
            init_scale: params.init_scale,
            decay: params.decay,
            eot_samples: params.eot_samples,
            diversity_prob: params.diversity_prob,
            resize_rate: params.resize_rate,
            divergence: params.divergence.map(|d| d.name().to_string()),
            js_samples,
            backend: backend.name().to_string(),
            adversary: None,
        };
        Ok(ResolvedRequest {
            config,
            parameters,
            observations,
            rows,
            js_samples: js_samples as usize,
            backend,
            include_actions: self.include_actions.unwrap_or(false),
        })
    }

    /// Parameters the attack does not take are an error, not silently ignored.
    fn check_applies(&self, kind: AttackKind, takes: Takes) -> Result<()> {
        let given: [(&str, bool, bool); 10] = [
            ("adversary", self.adversary.is_some(), takes.adversary),
            ("adversary_output", self.adversary_output.is_some(), takes.adversary),
            (catalogue::ALPHA.name, self.alpha.is_some(), takes.iterative),
            (catalogue::ITERATIONS.name, self.iterations.is_some(), takes.iterative),
            (catalogue::INIT_SCALE.name, self.init_scale.is_some(), takes.init_scale),
            (catalogue::DECAY.name, self.decay.is_some(), takes.decay.is_some()),
            (catalogue::EOT_SAMPLES.name, self.eot_samples.is_some(), takes.eot_samples),
            (catalogue::DIVERSITY_PROB.name, self.diversity_prob.is_some(), takes.diversity),
            (catalogue::RESIZE_RATE.name, self.resize_rate.is_some(), takes.diversity),
            (catalogue::DIVERGENCE.name, self.divergence.is_some(), takes.divergence),
        ];
        for (name, present, taken) in given {
            if present && !taken {
                let takes: Vec<&str> = catalogue::spec(kind).parameters.iter().map(|p| p.name).collect();
                return Err(Error::invalid(name, format!("does not apply to attack `{}` (it takes: {})", kind.name(), takes.join(", "))));
            }
        }
        Ok(())
    }

    /// Norm, budget space and ε (one, or one per dimension for linf).
    fn resolve_budget(&self, model: &PolicyModel) -> Result<Budget> {
        let d = model.obs_dim();
        let norm_name = choice(&catalogue::NORM, &self.norm)?;
        let norm = if norm_name == "l2" { Norm::L2 } else { Norm::Linf };
        let budget_space = choice(&catalogue::BUDGET_SPACE, &self.budget_space)?;
        let eps_spec = catalogue::EPSILON;
        let epsilon = self.epsilon.clone().unwrap_or(NumberOrVec::Scalar(catalogue::DEFAULT_EPSILON));
        let per_dim: Vec<f32> = match &epsilon {
            NumberOrVec::Scalar(e) => {
                check_range(&eps_spec, *e)?;
                vec![*e as f32; d]
            }
            NumberOrVec::PerDim(v) => {
                if norm == Norm::L2 {
                    return Err(Error::invalid("epsilon", "one value per dimension needs norm `linf`; l2 takes one number"));
                }
                if v.len() != d {
                    return Err(Error::invalid("epsilon", format!("has {} entries, the policy's observations have {d}", v.len())));
                }
                for (i, e) in v.iter().enumerate() {
                    check_range(&eps_spec, *e).map_err(|_| {
                        Error::invalid(format!("epsilon[{i}]"), format!("must be finite, ≥ 0 and ≤ {}, got {e}", catalogue::MAX_MAGNITUDE))
                    })?;
                }
                v.iter().map(|e| *e as f32).collect()
            }
        };
        if budget_space == "normalized" && model.normalizer.is_none() {
            return Err(Error::invalid(
                "budget_space",
                "`normalized` measures ε in the policy's normalized input units, and this policy has no observation normalizer; \
                 use `raw`, or attach its VecNormalize statistics (PUT /v1/policies/{id}/normalizer)",
            ));
        }
        let scale = if budget_space == "normalized" { model.obs_scale() } else { vec![1.0; d] };
        Ok(Budget { norm_name, norm, budget_space, epsilon, per_dim, scale })
    }

    /// obs_low / obs_high: each in the f32 range, low ≤ high, and every observation inside them.
    fn resolve_bounds(&self, d: usize, observations: &[f32]) -> Result<Bounds> {
        let given_low = resolve_bound("obs_low", &self.obs_low, d)?;
        let given_high = resolve_bound("obs_high", &self.obs_high, d)?;
        let to_vec =
            |b: &Option<Vec<Option<f64>>>, fill: f32| b.as_ref().map(|v| v.iter().map(|x| x.map(|x| x as f32).unwrap_or(fill)).collect::<Vec<f32>>());
        let low = to_vec(&given_low, f32::NEG_INFINITY);
        let high = to_vec(&given_high, f32::INFINITY);
        if let (Some(l), Some(h)) = (&low, &high) {
            if let Some(i) = (0..d).find(|&i| l[i] > h[i]) {
                return Err(Error::invalid("obs_low", format!("dimension {i}: obs_low {} > obs_high {}", l[i], h[i])));
            }
        }
        for r in 0..observations.len() / d.max(1) {
            for i in 0..d {
                let v = observations[r * d + i];
                if low.as_ref().is_some_and(|l| v < l[i]) || high.as_ref().is_some_and(|h| v > h[i]) {
                    return Err(Error::invalid(format!("observations[{r}][{i}]"), format!("{v} lies outside obs_low/obs_high")));
                }
            }
        }
        Ok(Bounds { given_low, given_high, low, high })
    }

    /// The attack's own parameters against the catalogue's ranges and the iteration limit.
    fn resolve_parameters(&self, takes: Takes, model: &PolicyModel, limits: &Limits) -> Result<Parameters> {
        let alpha = number(takes.iterative, &catalogue::ALPHA, self.alpha, catalogue::DEFAULT_ALPHA)?;
        let iterations =
            integer(takes.iterative, &catalogue::ITERATIONS, self.iterations, catalogue::DEFAULT_ITERATIONS, Some(limits.max_iterations))?;
        let init_scale = number(takes.init_scale, &catalogue::INIT_SCALE, self.init_scale, catalogue::DEFAULT_INIT_SCALE)?;
        let decay = number(takes.decay.is_some(), &catalogue::DECAY, self.decay, takes.decay.unwrap_or_default())?;
        let eot_samples = integer(takes.eot_samples, &catalogue::EOT_SAMPLES, self.eot_samples, catalogue::DEFAULT_EOT_SAMPLES, None)?;
        let diversity_prob = number(takes.diversity, &catalogue::DIVERSITY_PROB, self.diversity_prob, catalogue::DEFAULT_DIVERSITY_PROB)?;
        let resize_rate = number(takes.diversity, &catalogue::RESIZE_RATE, self.resize_rate, catalogue::DEFAULT_RESIZE_RATE)?;
        let divergence = if takes.divergence { Some(choice_of(&catalogue::DIVERGENCE, &self.divergence, Divergence::parse)?) } else { None };
        if divergence == Some(Divergence::Wasserstein) && model.kind() == DistKind::Categorical {
            return Err(Error::invalid("divergence", "wasserstein needs a metric on actions; for a categorical policy use bhattacharyya, kl or js"));
        }
        Ok(Parameters { alpha, iterations, init_scale, decay, eot_samples, diversity_prob, resize_rate, divergence })
    }
}

/// Every point an attack may visit must stay inside f32's range: ε (and α, and the Gaussian start)
/// times the budget's scale, and each observation moved by them. A 422 names what overflows
/// (a normalizer's std of 3e38 with a normalized ε makes ε·std infinite), where the attack would
/// otherwise produce a non-finite observation.
fn check_reach(budget: &Budget, params: &Parameters, observations: &[f32], d: usize) -> Result<()> {
    let max = f32::MAX as f64;
    let space = if budget.budget_space == "normalized" { " (budget_space normalized: ε times the normalizer's std)" } else { "" };
    let mut reach = vec![0.0f64; d];
    for (i, reach) in reach.iter_mut().enumerate() {
        let scale = budget.scale[i] as f64;
        let eps = budget.per_dim[i] as f64 * scale;
        if eps > max {
            return Err(Error::invalid("epsilon", format!("ε of dimension {i} is {eps:.3e} in raw units{space}, beyond f32's range")));
        }
        let alpha = params.alpha.unwrap_or(0.0) * scale;
        if alpha > max {
            return Err(Error::invalid("alpha", format!("α of dimension {i} is {alpha:.3e} in raw units{space}, beyond f32's range")));
        }
        // The Gaussian start s + init_scale·N(0, 1): its draws stay within 8 standard deviations.
        let start = 8.0 * params.init_scale.unwrap_or(0.0) * scale;
        if start > max {
            return Err(Error::invalid(
                "init_scale",
                format!("init_scale of dimension {i} is {:.3e} in raw units{space}, beyond f32's range", start / 8.0),
            ));
        }
        *reach = eps.max(alpha).max(start);
    }
    for (k, x) in observations.iter().enumerate() {
        let i = k % d;
        // In f32, as the attack computes: a step far below x's ulp leaves x as it is.
        if !(x.abs() + reach[i] as f32).is_finite() {
            return Err(Error::invalid(
                format!("observations[{}][{i}]", k / d),
                format!("{x} moved by the attack's steps ({:.3e}) leaves f32's range", reach[i]),
            ));
        }
    }
    Ok(())
}

/// rows × iterations × eot_samples against the work limit.
fn check_work(rows: usize, params: &Parameters, limits: &Limits) -> Result<()> {
    let work = rows as u64 * params.iterations.unwrap_or(1) * params.eot_samples.unwrap_or(1);
    if work > limits.max_work {
        return Err(Error::LimitExceeded {
            field: "observations".into(),
            message: format!("rows × iterations × eot_samples = {work} exceeds the limit of {} per request", limits.max_work),
        });
    }
    Ok(())
}

/// Builds an [`AttackConfig`] in code, for callers without a request (the racecar trainer's
/// adversarial training): it starts from what a request naming only the attack resolves to, and
/// [`AttackConfigBuilder::build`] checks the values by the same rules as a request.
#[derive(Clone, Debug)]
pub struct AttackConfigBuilder {
    config: AttackConfig,
    epsilon: f64,
    alpha: f64,
    iterations: u64,
}

impl AttackConfig {
    /// A builder for `kind` on observations of `obs_dim` dimensions: linf, ε = 0.1 in raw units,
    /// the catalogue's defaults for the parameters `kind` takes, no bounds, seed 0.
    pub fn builder(kind: AttackKind, obs_dim: usize) -> AttackConfigBuilder {
        let takes = Takes::of(kind);
        let given = |taken: bool, default: f64, otherwise: f64| (if taken { default } else { otherwise }) as f32;
        let config = AttackConfig {
            kind,
            norm: Norm::Linf,
            epsilon: Vec::new(),
            alpha: 0.0,
            iterations: 0,
            init_scale: given(takes.init_scale, catalogue::DEFAULT_INIT_SCALE, 0.0),
            decay: takes.decay.unwrap_or(0.0) as f32,
            eot_samples: if takes.eot_samples { catalogue::DEFAULT_EOT_SAMPLES as usize } else { 1 },
            diversity_prob: given(takes.diversity, catalogue::DEFAULT_DIVERSITY_PROB, 0.0),
            resize_rate: given(takes.diversity, catalogue::DEFAULT_RESIZE_RATE, 1.0),
            divergence: Divergence::Bhattacharyya,
            scale: vec![1.0; obs_dim],
            obs_low: None,
            obs_high: None,
            seed: 0,
            guide: Vec::new(),
            guide_width: 0,
            settle: true,
        };
        let iterations = if takes.iterative { catalogue::DEFAULT_ITERATIONS } else { 1 };
        AttackConfigBuilder { config, epsilon: catalogue::DEFAULT_EPSILON, alpha: catalogue::DEFAULT_ALPHA, iterations }
    }
}

impl AttackConfigBuilder {
    /// One budget ε for every dimension, in budget units.
    pub fn epsilon(mut self, epsilon: f64) -> Self {
        self.epsilon = epsilon;
        self
    }

    /// Iterations of an iterative attack.
    pub fn iterations(mut self, iterations: u64) -> Self {
        self.iterations = iterations;
        self
    }

    pub fn seed(mut self, seed: u64) -> Self {
        self.config.seed = seed;
        self
    }

    /// Budget units → raw units per dimension (`budget_space: normalized` is the normalizer's
    /// std, [`PolicyModel::obs_scale`]).
    pub fn scale(mut self, scale: Vec<f32>) -> Self {
        self.config.scale = scale;
        self
    }

    /// Step size of an iterative attack, in budget units.
    pub fn alpha(mut self, alpha: f64) -> Self {
        self.alpha = alpha;
        self
    }

    /// A learned attack's adversary output per row (`rows × width`): SA-RL's u(s), PA-AD's
    /// direction (the racecar trainer's samples while it trains an adversary).
    pub fn guide(mut self, guide: Vec<f32>, width: usize) -> Self {
        self.config.guide = guide;
        self.config.guide_width = width;
        self
    }

    /// Checks ε, α and the iterations as a request's are checked, and gives the config.
    pub fn build(self) -> Result<AttackConfig> {
        let AttackConfigBuilder { mut config, epsilon, alpha, iterations } = self;
        if config.kind.learned() && config.guide.is_empty() {
            return Err(Error::invalid(
                "attack",
                format!("`{}` runs a learned adversary: give its output (guide) or use run_attack_request_with", config.kind.name()),
            ));
        }
        check_range(&catalogue::EPSILON, epsilon)?;
        check_range(&catalogue::ALPHA, alpha)?;
        if config.kind.iterative() {
            check_range(&catalogue::ITERATIONS, iterations as f64)?;
        }
        config.epsilon = vec![epsilon as f32; config.scale.len()];
        config.alpha = alpha as f32;
        config.iterations = iterations as usize;
        Ok(config)
    }
}

/// A request's `js_samples` (the Monte-Carlo draws of the JS diagnostic per row), defaulted and
/// checked against its range. For a Gaussian policy the draws are work too: rows × js_samples is
/// capped by the same limit as an attack's own work, here so that the CLI and HTTP, the attack
/// and the divergence endpoint refuse the same requests.
pub(super) fn js_samples(given: Option<u64>, model: &PolicyModel, rows: usize, limits: &Limits) -> Result<u64> {
    let js_samples = given.unwrap_or(catalogue::DEFAULT_JS_SAMPLES);
    check_range(&catalogue::JS_SAMPLES, js_samples as f64)?;
    if model.kind() != DistKind::Gaussian {
        return Ok(js_samples);
    }
    let work = rows as u64 * js_samples;
    if work > limits.max_work {
        return Err(Error::LimitExceeded {
            field: "js_samples".into(),
            message: format!(
                "rows × js_samples = {work} exceeds the limit of {} per request (js_samples 0 skips the Monte-Carlo JS)",
                limits.max_work
            ),
        });
    }
    Ok(js_samples)
}

/// Validates a batch of observations against the policy and the row limit; errors name `field[r][i]`.
pub fn validate_batch(field: &str, rows: &Batch, model: &PolicyModel, limits: &Limits) -> Result<Vec<f32>> {
    if rows.is_empty() {
        return Err(Error::invalid(field, "must hold at least one row"));
    }
    if rows.rows() > limits.max_rows {
        return Err(Error::LimitExceeded {
            field: field.into(),
            message: format!("{} rows exceed the limit of {} per request", rows.rows(), limits.max_rows),
        });
    }
    flat_rows(field, rows, model.obs_dim(), "the policy takes")
}

/// `rows` of `width` finite f32-representable numbers each, in one buffer; errors name
/// `field[r][i]`. (Every row of a batch has the first row's length: the parser checks that.)
fn flat_rows(field: &str, rows: &Batch, width: usize, taker: &str) -> Result<Vec<f32>> {
    if rows.rows() > 0 && rows.width() != width {
        return Err(Error::invalid(format!("{field}[0]"), format!("has {} values, {taker} {width}", rows.width())));
    }
    rows.to_f32(field)
}

/// Parses a JSON attack request; errors name the offending field path.
pub fn parse_attack_request(bytes: &[u8]) -> Result<AttackRequest> {
    parse_json(bytes)
}

/// Deserializes JSON with the path of the first bad field in the error.
pub fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    let value: T = serde_path_to_error::deserialize(&mut *de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let msg = match non_finite_token(bytes, inner.line(), inner.column()) {
            Some(token) => format!("{token} is not a number JSON can carry; every value must be finite"),
            None => inner.to_string(),
        };
        field_error(&path, msg)
    })?;
    // `{...} xyz` or `{A}{B}`: a body is one JSON value and nothing after it but whitespace.
    de.end().map_err(|_| Error::invalid("body", "unexpected bytes after the JSON value; a body is exactly one JSON object"))?;
    Ok(value)
}

/// [`parse_json`] of a value already parsed (the binary request's metadata).
pub fn from_json_value<T: serde::de::DeserializeOwned>(value: serde_json::Value) -> Result<T> {
    serde_path_to_error::deserialize(value).map_err(|e| field_error(&e.path().to_string(), e.into_inner().to_string()))
}

/// The error of a bad field at `path` (`.` for the root), named as a client reads it.
fn field_error(path: &str, msg: String) -> Error {
    // serde reports a missing field at its parent; name the field itself.
    let root = path == "." || path.is_empty();
    let field = match extract_backticked(&msg).filter(|_| msg.starts_with("missing field")) {
        Some(f) if root => f,
        Some(f) => format!("{path}.{f}"),
        None if root => "body".into(),
        None => path.to_string(),
    };
    let msg = match msg.find(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg,
    };
    Error::invalid(shorten(&field, MAX_ECHO_CHARS), shorten_quoted(&msg))
}

/// The NaN or infinity literal (as Python's `json.dumps` and JavaScript write them) where the JSON
/// parser stopped at (1-based) `line`, `column`, if that is what it stopped at.
fn non_finite_token(bytes: &[u8], line: usize, column: usize) -> Option<&'static str> {
    let start = bytes.split(|b| *b == b'\n').take(line.saturating_sub(1)).map(|l| l.len() + 1).sum::<usize>();
    let at = start + column.saturating_sub(1);
    // The parser reports the column of the byte it could not use, or the one after it.
    [at.saturating_sub(1), at].into_iter().find_map(|i| {
        let rest = bytes.get(i..)?;
        ["-Infinity", "Infinity", "NaN", "-NaN", "-inf", "inf", "nan"].into_iter().find(|t| rest.starts_with(t.as_bytes()))
    })
}

/// Characters of a name from the request echoed back in an error (an unknown field name can
/// be megabytes long).
pub(crate) const MAX_ECHO_CHARS: usize = 64;

pub(crate) fn shorten(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s.to_string(),
    }
}

/// Shortens every `backticked` name in a serde message to [`MAX_ECHO_CHARS`].
fn shorten_quoted(msg: &str) -> String {
    let mut out = String::with_capacity(msg.len().min(1024));
    for (i, part) in msg.split('`').enumerate() {
        if i > 0 {
            out.push('`');
        }
        if i % 2 == 1 {
            out.push_str(&shorten(part, MAX_ECHO_CHARS))
        } else {
            out.push_str(&shorten(part, 4 * MAX_ECHO_CHARS))
        }
    }
    out
}

fn extract_backticked(msg: &str) -> Option<String> {
    let start = msg.find('`')? + 1;
    let end = msg[start..].find('`')? + start;
    Some(msg[start..end].to_string())
}
