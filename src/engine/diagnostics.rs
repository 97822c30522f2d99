//! Per-observation divergence diagnostics between the clean and the adversarial action
//! distributions, plus the size of each perturbation.

use super::divergence::{self, Gauss};
use super::model::{DistBatch, DistKind, Head, PolicyModel};
use super::request::ActionInfo;
use super::rng::Rng;
use crate::error::Result;
use serde::{Deserialize, Serialize};

/// Diagnostics of one observation. Divergences are in nats, from the clean distribution P to the
/// adversarial one Q.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ObservationDiagnostics {
    pub bhattacharyya: f64,
    /// KL(P ‖ Q), clean ‖ adversarial.
    pub kl: f64,
    /// Jensen–Shannon: exact for categorical policies, a seeded Monte-Carlo estimate for Gaussian
    /// ones (`js_samples` draws from each distribution); null when `js_samples` is 0.
    pub js: Option<f64>,
    /// Closed-form bounds ln2·H² ≤ JS ≤ H², H² = 1 − exp(−bhattacharyya).
    pub js_lower: f64,
    pub js_upper: f64,
    /// W2 (not squared) in action space; null for categorical policies.
    pub wasserstein: Option<f64>,
    /// ‖s* − s‖∞ and ‖s* − s‖₂ in raw observation units.
    pub linf: f64,
    pub l2: f64,
    /// ‖a(s*) − a(s)‖₂ between the deterministic actions (categorical: between the probability vectors).
    pub action_shift: f64,
    /// Steps of this observation skipped because its gradient held a NaN or infinity.
    pub nan_gradients: u32,
}

/// Batch means of the per-observation values (null fields are left out of the mean).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MeanDiagnostics {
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

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    pub per_observation: Vec<ObservationDiagnostics>,
    pub mean: MeanDiagnostics,
    /// Total skipped steps over the batch.
    pub nan_gradients: u64,
    /// `exact` (categorical) or `monte_carlo` (Gaussian).
    pub js_method: String,
    /// Monte-Carlo draws per distribution behind each Gaussian `js`.
    pub js_samples: usize,
}

/// The deterministic action for a row of distribution parameters.
pub fn deterministic_action(model: &PolicyModel, dist: &DistBatch, r: usize) -> Vec<f32> {
    let out = dist.row_primary(r);
    match &model.head {
        Head::Categorical => vec![super::attack::argmax(out) as f32],
        Head::Gaussian { squash: true, .. } => (0..out.len()).map(|i| model.action_of(i, out[i]).0).collect(),
        Head::Gaussian { squash: false, action_bounds, .. } => match action_bounds {
            Some((lo, hi)) => (0..out.len()).map(|i| out[i].clamp(lo[i], hi[i])).collect(),
            None => out.to_vec(),
        },
    }
}

pub fn action_infos(model: &PolicyModel, dist: &DistBatch) -> Vec<ActionInfo> {
    (0..dist.rows)
        .map(|r| match model.kind() {
            DistKind::Gaussian => ActionInfo {
                mean: Some(dist.row_primary(r).to_vec()),
                std: Some(dist.row_log_std(r).iter().map(|l| l.exp()).collect()),
                probabilities: None,
                action: deterministic_action(model, dist, r),
            },
            DistKind::Categorical => ActionInfo {
                mean: None,
                std: None,
                probabilities: Some(super::attack::softmax(dist.row_primary(r))),
                action: deterministic_action(model, dist, r),
            },
        })
        .collect()
}

/// Half-widths of the squashed action range (None when the policy is not squashed).
pub fn squash_half_widths(model: &PolicyModel) -> Option<Vec<f32>> {
    if !model.squash() {
        return None;
    }
    Some(match model.action_bounds() {
        Some((lo, hi)) => lo.iter().zip(hi).map(|(l, h)| 0.5 * (h - l)).collect(),
        None => vec![1.0; model.act_dim()],
    })
}

/// Divergences between two distributions of one row (no perturbation sizes).
pub fn row_divergences(model: &PolicyModel, p: &DistBatch, q: &DistBatch, r: usize, js_samples: usize, rng: &mut Rng) -> ObservationDiagnostics {
    let mut o = ObservationDiagnostics::default();
    match model.kind() {
        DistKind::Gaussian => {
            let gp = Gauss { mean: p.row_primary(r), log_std: p.row_log_std(r) };
            let gq = Gauss { mean: q.row_primary(r), log_std: q.row_log_std(r) };
            o.bhattacharyya = divergence::gauss_bhattacharyya(gp, gq);
            o.kl = divergence::gauss_kl(gp, gq);
            o.js = if js_samples > 0 { Some(divergence::gauss_js_mc(gp, gq, js_samples, rng)) } else { None };
            let half = squash_half_widths(model);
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
        DistKind::Gaussian => (deterministic_action(model, p, r), deterministic_action(model, q, r)),
        DistKind::Categorical => (super::attack::softmax(p.row_primary(r)), super::attack::softmax(q.row_primary(r))),
    };
    o.action_shift = a.iter().zip(&b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt();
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
        let mut rng = Rng::for_values(seed, 0x6a73, &x[r * d..(r + 1) * d]);
        let mut o = row_divergences(model, clean, adv, r, js_samples, &mut rng);
        let delta = x0[r * d..(r + 1) * d].iter().zip(&x[r * d..(r + 1) * d]).map(|(a, b)| (*b as f64 - *a as f64).abs());
        let (mut linf, mut l2) = (0.0f64, 0.0f64);
        for v in delta {
            linf = linf.max(v);
            l2 += v * v;
        }
        o.linf = linf;
        o.l2 = l2.sqrt();
        o.nan_gradients = nan.get(r).copied().unwrap_or(0);
        per.push(o);
    }
    let n = rows.max(1) as f64;
    let mean_of = |f: &dyn Fn(&ObservationDiagnostics) -> f64| per.iter().map(f).sum::<f64>() / n;
    let mean_opt = |f: &dyn Fn(&ObservationDiagnostics) -> Option<f64>| {
        let v: Vec<f64> = per.iter().filter_map(f).collect();
        if v.is_empty() {
            None
        } else {
            Some(v.iter().sum::<f64>() / v.len() as f64)
        }
    };
    let mean = MeanDiagnostics {
        bhattacharyya: mean_of(&|o| o.bhattacharyya),
        kl: mean_of(&|o| o.kl),
        js: mean_opt(&|o| o.js),
        js_lower: mean_of(&|o| o.js_lower),
        js_upper: mean_of(&|o| o.js_upper),
        wasserstein: mean_opt(&|o| o.wasserstein),
        linf: mean_of(&|o| o.linf),
        l2: mean_of(&|o| o.l2),
        action_shift: mean_of(&|o| o.action_shift),
    };
    let categorical = model.kind() == DistKind::Categorical;
    Ok(Diagnostics {
        nan_gradients: per.iter().map(|o| o.nan_gradients as u64).sum(),
        per_observation: per,
        mean,
        js_method: if categorical { "exact".into() } else { "monte_carlo".into() },
        js_samples: if categorical { 0 } else { js_samples },
    })
}
