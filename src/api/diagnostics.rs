//! Per-observation divergence diagnostics between the clean and the adversarial action
//! distributions, plus the size of each perturbation.

use crate::engine::divergence::{self, Gauss};
use crate::engine::math::softmax;
use crate::engine::model::{DistBatch, DistKind, PolicyModel};
use crate::engine::rng::Rng;
use crate::error::Result;
use serde::{Deserialize, Serialize};

/// Divergences from one action distribution P to another Q, in nats, and the distances between
/// their observations and their actions: of one observation (clean P, adversarial Q), of one row
/// pair of `POST /v1/divergence`, or a batch's means (a null value is left out of its mean).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Divergences {
    pub bhattacharyya: f64,
    /// KL(P ‖ Q).
    pub kl: f64,
    /// Jensen–Shannon: exact for categorical policies, a seeded Monte-Carlo estimate for Gaussian
    /// ones (`js_samples` draws from each distribution); null when `js_samples` is 0.
    pub js: Option<f64>,
    /// Closed-form bounds ln2·H² ≤ JS ≤ H², H² = 1 − exp(−bhattacharyya).
    pub js_lower: f64,
    pub js_upper: f64,
    /// W2 (not squared) in action space; null for categorical policies.
    pub wasserstein: Option<f64>,
    /// ‖q − p‖∞ and ‖q − p‖₂ between the two observations (adversarial minus clean), in raw units.
    pub linf: f64,
    pub l2: f64,
    /// ‖a(q) − a(p)‖₂ between the deterministic actions (categorical: between the probability vectors).
    pub action_shift: f64,
}

/// What the batch means of an attack's diagnostics were called before there was one divergence
/// type (code that reads `diagnostics.mean` still names it).
pub type MeanDiagnostics = Divergences;

impl Divergences {
    /// The mean of each value over `rows`; a null value is left out of its mean (null when every
    /// row has none), and no rows give zeros.
    pub fn mean<'a>(rows: impl IntoIterator<Item = &'a Divergences>) -> Divergences {
        let rows: Vec<&Divergences> = rows.into_iter().collect();
        let n = rows.len().max(1) as f64;
        let mean = |f: fn(&Divergences) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / n;
        let mean_opt = |f: fn(&Divergences) -> Option<f64>| {
            let v: Vec<f64> = rows.iter().filter_map(|r| f(r)).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        Divergences {
            bhattacharyya: mean(|d| d.bhattacharyya),
            kl: mean(|d| d.kl),
            js: mean_opt(|d| d.js),
            js_lower: mean(|d| d.js_lower),
            js_upper: mean(|d| d.js_upper),
            wasserstein: mean_opt(|d| d.wasserstein),
            linf: mean(|d| d.linf),
            l2: mean(|d| d.l2),
            action_shift: mean(|d| d.action_shift),
        }
    }
}

/// ‖q − p‖∞ and ‖q − p‖₂ of two observation rows, summed in f64.
pub fn distances(p: &[f32], q: &[f32]) -> (f64, f64) {
    let (mut linf, mut l2) = (0.0f64, 0.0f64);
    for (a, b) in p.iter().zip(q) {
        let v = (*b as f64 - *a as f64).abs();
        linf = linf.max(v);
        l2 += v * v;
    }
    (linf, l2.sqrt())
}

/// Diagnostics of one observation: its divergences, and the steps its attack skipped.
// Flattened: the answer carries the ten values side by side. The OpenAPI schema is written by hand
// below (a derive would publish the flattening as an `allOf`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ObservationDiagnostics {
    #[serde(flatten)]
    pub divergences: Divergences,
    /// Steps of this observation skipped because its gradient held a NaN or infinity.
    pub nan_gradients: u32,
}

/// A row reads as the divergences it carries (`row.kl`), as it did before they were a type.
impl std::ops::Deref for ObservationDiagnostics {
    type Target = Divergences;
    fn deref(&self) -> &Divergences {
        &self.divergences
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Diagnostics {
    pub per_observation: Vec<ObservationDiagnostics>,
    pub mean: Divergences,
    /// Total skipped steps over the batch.
    pub nan_gradients: u64,
    /// `exact` (categorical) or `monte_carlo` (Gaussian).
    pub js_method: String,
    /// Monte-Carlo draws per distribution behind each Gaussian `js`.
    #[cfg_attr(feature = "openapi", schema(value_type = u64))]
    pub js_samples: usize,
}

/// Action distribution and deterministic action of one observation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ActionInfo {
    /// Gaussian: the mean (pre-squash).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean: Option<Vec<f32>>,
    /// Gaussian: the standard deviation.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub std: Option<Vec<f32>>,
    /// Categorical: the action probabilities.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub probabilities: Option<Vec<f32>>,
    /// The deterministic action (squashed/scaled or clipped mean; `[index]` for categorical).
    // The mean mapped into the action space (squashed and scaled, or clipped to the bounds), or
    // the index of the most probable discrete action.
    pub action: Vec<f32>,
}

pub fn action_infos(model: &PolicyModel, dist: &DistBatch) -> Vec<ActionInfo> {
    (0..dist.rows)
        .map(|r| match model.kind() {
            DistKind::Gaussian => ActionInfo {
                mean: Some(dist.row_primary(r).to_vec()),
                std: Some(dist.row_log_std(r).iter().map(|l| l.exp()).collect()),
                probabilities: None,
                action: model.deterministic_action(dist, r),
            },
            DistKind::Categorical => {
                ActionInfo { mean: None, std: None, probabilities: Some(softmax(dist.row_primary(r))), action: model.deterministic_action(dist, r) }
            }
        })
        .collect()
}

/// Divergences between two distributions of one row (the observation distances are left at 0:
/// see [`distances`]).
pub fn row_divergences(model: &PolicyModel, p: &DistBatch, q: &DistBatch, r: usize, js_samples: usize, rng: &mut Rng) -> Divergences {
    let mut o = Divergences::default();
    match model.kind() {
        DistKind::Gaussian => {
            let gp = Gauss { mean: p.row_primary(r), log_std: p.row_log_std(r) };
            let gq = Gauss { mean: q.row_primary(r), log_std: q.row_log_std(r) };
            o.bhattacharyya = divergence::gauss_bhattacharyya(gp, gq);
            o.kl = divergence::gauss_kl(gp, gq);
            o.js = if js_samples > 0 { Some(divergence::gauss_js_mc(gp, gq, js_samples, rng)) } else { None };
            let half = model.squash_half_widths();
            o.wasserstein = Some(divergence::gauss_w2_sq(gp, gq, half.as_deref()).max(0.0).sqrt());
        }
        DistKind::Categorical => {
            let (db, kl, js) = divergence::categorical_all(p.row_primary(r), q.row_primary(r));
            o.bhattacharyya = db;
            o.kl = kl;
            o.js = Some(js);
        }
    }
    let (lo, hi) = divergence::js_bounds(o.bhattacharyya);
    o.js_lower = lo;
    o.js_upper = hi;
    let (a, b) = match model.kind() {
        DistKind::Gaussian => (model.deterministic_action(p, r), model.deterministic_action(q, r)),
        DistKind::Categorical => (softmax(p.row_primary(r)), softmax(q.row_primary(r))),
    };
    // In f64: two f32 actions near ±3.4e38 differ by more than f32 holds.
    o.action_shift = a.iter().zip(&b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>().sqrt();
    o
}

/// Diagnostics for a batch: `x0`, `x` are the clean and adversarial observations (`rows × d`).
#[allow(clippy::too_many_arguments)]
pub fn diagnose(
    model: &PolicyModel,
    clean: &DistBatch,
    adv: &DistBatch,
    x0: &[f32],
    x: &[f32],
    nan: &[u32],
    js_samples: usize,
    seed: u64,
    cancel: &(dyn Fn() -> bool + Sync),
) -> Result<Diagnostics> {
    let d = model.obs_dim();
    let rows = clean.rows;
    let mut per = Vec::with_capacity(rows);
    for r in 0..rows {
        // The Monte-Carlo JS of one row is up to js_samples draws: poll between rows.
        if cancel() {
            return Err(crate::Error::Cancelled { message: "the request was cancelled".into() });
        }
        let (clean_row, adv_row) = (&x0[r * d..(r + 1) * d], &x[r * d..(r + 1) * d]);
        let mut rng = Rng::for_values(seed, 0x6a73, adv_row);
        let mut divergences = row_divergences(model, clean, adv, r, js_samples, &mut rng);
        (divergences.linf, divergences.l2) = distances(clean_row, adv_row);
        per.push(ObservationDiagnostics { divergences, nan_gradients: nan.get(r).copied().unwrap_or(0) });
    }
    let categorical = model.kind() == DistKind::Categorical;
    Ok(Diagnostics {
        nan_gradients: per.iter().map(|o| o.nan_gradients as u64).sum(),
        mean: Divergences::mean(per.iter().map(|o| &o.divergences)),
        per_observation: per,
        js_method: if categorical { "exact".into() } else { "monte_carlo".into() },
        js_samples: if categorical { 0 } else { js_samples },
    })
}

/// An observation's diagnostics are its [`Divergences`] flattened beside `nan_gradients`. A derive
/// publishes a flattened field as an `allOf`; the answer is one flat object, and so is this schema.
#[cfg(feature = "openapi")]
mod schema {
    use super::{Divergences, ObservationDiagnostics};
    use utoipa::openapi::{schema::Object, RefOr, Schema};
    use utoipa::{PartialSchema, ToSchema};

    impl PartialSchema for ObservationDiagnostics {
        fn schema() -> RefOr<Schema> {
            let mut object = inline_object(Divergences::schema());
            let mut count = inline_object(u32::schema());
            count.description = Some("Steps skipped because the gradient held a NaN or infinity.".into());
            object.properties.insert("nan_gradients".into(), count.into());
            object.required.push("nan_gradients".into());
            object.description = Some("Diagnostics of one observation, in nats, clean P to adversarial Q.".into());
            object.into()
        }
    }

    impl ToSchema for ObservationDiagnostics {}

    /// The object a derived struct or a primitive describes itself with (never a reference).
    fn inline_object(schema: RefOr<Schema>) -> Object {
        match schema {
            RefOr::T(Schema::Object(object)) => object,
            _ => unreachable!("a struct's or a primitive's own schema is an inline object"),
        }
    }
}
