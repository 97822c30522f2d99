//! Divergences between action distributions: values (f64, for diagnostics) and gradients with
//! respect to the second ("adversarial") distribution's parameters (for the attack losses).
//!
//! Gaussians are diagonal and given by mean and log-std. Tanh squashing leaves the Bhattacharyya
//! distance, KL and JS unchanged (they are invariant under a bijection of the action space), so
//! those are always computed on the pre-squash parameters; only W2 depends on the squash and uses
//! Gauss–Hermite quadrature then. Categoricals are given by logits and handled in log space.

use super::rng::Rng;
use std::f64::consts::LN_2;
use std::sync::OnceLock;

/// Sign-step attacks only need the direction, but values are floored here so the
/// variance-based terms stay finite (SAC practice).
const MIN_LOG_STD: f64 = -20.0;

fn logaddexp(a: f64, b: f64) -> f64 {
    let m = a.max(b);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + ((a - m).exp() + (b - m).exp()).ln()
}

fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

fn ls(v: f32) -> f64 {
    (v as f64).max(MIN_LOG_STD)
}

/// A diagonal Gaussian view over f32 slices.
#[derive(Clone, Copy)]
pub struct Gauss<'a> {
    pub mean: &'a [f32],
    pub log_std: &'a [f32],
}

/// Bhattacharyya distance D_B = Σ Δ²/(8v) + ½ ln(v / (s1 s2)), v = (s1² + s2²)/2.
pub fn gauss_bhattacharyya(p: Gauss, q: Gauss) -> f64 {
    let mut total = 0.0;
    for i in 0..p.mean.len() {
        let (l1, l2) = (ls(p.log_std[i]), ls(q.log_std[i]));
        // ln(v/(s1 s2)) = |l1 − l2| + ln((1 + e^{−2|l1 − l2|})/2): exactly 0 for equal stds.
        let gap = (l1 - l2).abs();
        let log_term = gap + (-0.5 * (-(-2.0 * gap).exp_m1())).ln_1p();
        let v = 0.5 * ((2.0 * l1).exp() + (2.0 * l2).exp());
        let d = p.mean[i] as f64 - q.mean[i] as f64;
        total += d * d / (8.0 * v) + (0.5 * log_term).max(0.0);
    }
    total
}

/// KL(P ‖ Q) = Σ ln(s2/s1) + (s1² + Δ²)/(2 s2²) − ½.
pub fn gauss_kl(p: Gauss, q: Gauss) -> f64 {
    let mut total = 0.0;
    for i in 0..p.mean.len() {
        let (l1, l2) = (ls(p.log_std[i]), ls(q.log_std[i]));
        let d = p.mean[i] as f64 - q.mean[i] as f64;
        total += l2 - l1 + 0.5 * ((2.0 * (l1 - l2)).exp() + d * d * (-2.0 * l2).exp()) - 0.5;
    }
    total.max(0.0)
}

/// Squared 2-Wasserstein distance. `squash`: per-dimension half-widths of the action range when
/// actions are `tanh`-squashed (1.0 without bounds); `None` for an unsquashed Gaussian.
pub fn gauss_w2_sq(p: Gauss, q: Gauss, squash: Option<&[f32]>) -> f64 {
    let mut total = 0.0;
    for i in 0..p.mean.len() {
        let (m1, m2) = (p.mean[i] as f64, q.mean[i] as f64);
        let (s1, s2) = (ls(p.log_std[i]).exp(), ls(q.log_std[i]).exp());
        match squash {
            None => total += (m1 - m2).powi(2) + (s1 - s2).powi(2),
            Some(half) => {
                // 1-D quantile coupling: E_z[(tanh(m1 + s1 z) − tanh(m2 + s2 z))²].
                let c = half[i] as f64;
                let (nodes, weights) = hermite_normal();
                let mut acc = 0.0;
                for (z, w) in nodes.iter().zip(weights) {
                    acc += w * ((m1 + s1 * z).tanh() - (m2 + s2 * z).tanh()).powi(2);
                }
                total += c * c * acc;
            }
        }
    }
    total
}

/// Each dimension's 1/std, `exp(−log_std)`, for [`log_density_with`].
fn inv_stds(log_std: &[f32]) -> Vec<f64> {
    log_std.iter().map(|l| (-ls(*l)).exp()).collect()
}

/// The log-density of the diagonal Gaussian at `x`, its 1/stds given (computed once for many `x`).
fn log_density_with(x: &[f64], mean: &[f32], log_std: &[f32], inv_std: &[f64]) -> f64 {
    let mut lp = 0.0;
    for i in 0..x.len() {
        let l = ls(log_std[i]);
        let z = (x[i] - mean[i] as f64) * inv_std[i];
        lp += -0.5 * z * z - l - 0.5 * (2.0 * std::f64::consts::PI).ln();
    }
    lp
}

/// ln(1 + eᵗ), without overflow.
fn softplus(t: f64) -> f64 {
    t.max(0.0) + (-t.abs()).exp().ln_1p()
}

/// Jensen–Shannon divergence by Monte Carlo: `samples` draws from each of P and Q.
///
/// JS = ½ E_P[ln 2 − softplus(ln q − ln p)] + ½ E_Q[ln 2 − softplus(ln p − ln q)]; only the log
/// ratio is needed, and with x = μ₁ + σ₁ε it is Σᵢ ½(zᵢ² − εᵢ²) + ln σ₂ᵢ − ln σ₁ᵢ, zᵢ = (x − μ₂)/σ₂.
pub fn gauss_js_mc(p: Gauss, q: Gauss, samples: usize, rng: &mut Rng) -> f64 {
    if samples == 0 {
        return f64::NAN;
    }
    let a = p.mean.len();
    let per_dim: Vec<(f64, f64, f64, f64)> = (0..a)
        .map(|i| {
            let (l1, l2) = (ls(p.log_std[i]), ls(q.log_std[i]));
            (p.mean[i] as f64 - q.mean[i] as f64, l1.exp(), l2.exp(), l2 - l1)
        })
        .collect();
    // ln(own density) − ln(other density) at a draw from P (from_q false) or from Q (true).
    let log_ratio = |from_q: bool, rng: &mut Rng| {
        let mut t = 0.0;
        for &(delta, s1, s2, lgap) in &per_dim {
            let e = rng.normal();
            let (own, other, shift) = if from_q { (s2, s1, -delta) } else { (s1, s2, delta) };
            // x − μ_other = ±Δ + σ_own·e
            let z = (shift + own * e) / other;
            let lr = 0.5 * (z * z - e * e) + if from_q { -lgap } else { lgap };
            t += lr;
        }
        t
    };
    let (mut acc_p, mut acc_q) = (0.0, 0.0);
    for _ in 0..samples {
        acc_p += LN_2 - softplus(-log_ratio(false, rng));
    }
    for _ in 0..samples {
        acc_q += LN_2 - softplus(-log_ratio(true, rng));
    }
    (0.5 * (acc_p + acc_q) / samples as f64).clamp(0.0, LN_2)
}

/// Closed-form sandwich ln2·H² ≤ JS ≤ H² with H² = 1 − exp(−D_B) (nats).
pub fn js_bounds(bhattacharyya: f64) -> (f64, f64) {
    let h2 = -(-bhattacharyya).exp_m1();
    (LN_2 * h2, h2.min(LN_2))
}

fn log_softmax(logits: &[f32]) -> Vec<f64> {
    let m = logits.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64));
    let lse = m + logits.iter().map(|&v| (v as f64 - m).exp()).sum::<f64>().ln();
    logits.iter().map(|&v| v as f64 - lse).collect()
}

fn logsumexp(v: &[f64]) -> f64 {
    let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

/// Categorical divergences from logits: (bhattacharyya, kl(p‖q), js).
pub fn categorical_all(l1: &[f32], l2: &[f32]) -> (f64, f64, f64) {
    let (lp, lq) = (log_softmax(l1), log_softmax(l2));
    let half: Vec<f64> = lp.iter().zip(&lq).map(|(a, b)| 0.5 * (a + b)).collect();
    let db = (-logsumexp(&half)).max(0.0);
    let mut kl = 0.0;
    let mut js = 0.0;
    for i in 0..lp.len() {
        let (p, q) = (lp[i].exp(), lq[i].exp());
        if p > 0.0 {
            kl += p * (lp[i] - lq[i]);
        }
        let lm = logaddexp(lp[i], lq[i]) - LN_2;
        if p > 0.0 {
            js += 0.5 * p * (lp[i] - lm);
        }
        if q > 0.0 {
            js += 0.5 * q * (lq[i] - lm);
        }
    }
    (db, kl.max(0.0), js.clamp(0.0, LN_2))
}

/// Which divergence an attack maximises.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Divergence {
    Bhattacharyya,
    Kl,
    Js,
    Wasserstein,
}

impl Divergence {
    pub const NAMES: [&'static str; 4] = ["bhattacharyya", "kl", "js", "wasserstein"];
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "bhattacharyya" => Divergence::Bhattacharyya,
            "kl" => Divergence::Kl,
            "js" => Divergence::Js,
            "wasserstein" => Divergence::Wasserstein,
            _ => return None,
        })
    }
    pub fn name(self) -> &'static str {
        Divergence::NAMES[self as usize]
    }
}

/// Monte-Carlo draws per distribution for the JS attack loss (fixed per row, reused each iteration,
/// so the objective is a deterministic smooth function of the observation).
pub const JS_LOSS_SAMPLES: usize = 64;

/// Gradient of the divergence between `p` (clean, fixed) and `q` (adversarial) with respect to q's
/// mean and log-std, written into `g_mean`, `g_log_std` (f32, one row). An empty `g_log_std`
/// asks for the mean's gradient only (a state-independent std, which no input moves); the mean's
/// is then the same bytes. `noise` holds the JS Monte-Carlo draws: `2 × JS_LOSS_SAMPLES × act`
/// standard normals.
#[allow(clippy::too_many_arguments)]
pub fn gauss_grad_wrt_q(
    div: Divergence,
    p: Gauss,
    q: Gauss,
    squash: Option<&[f32]>,
    noise: &[f32],
    memo: &mut ExpMemo,
    g_mean: &mut [f32],
    g_log_std: &mut [f32],
) {
    let a = p.mean.len();
    let want_log_std = !g_log_std.is_empty();
    match div {
        Divergence::Bhattacharyya => {
            for i in 0..a {
                let (l1, l2) = (ls(p.log_std[i]), ls(q.log_std[i]));
                let s1sq = memo.exp(2 * i, 2.0 * l1);
                // A state-independent std makes the two equal: one exp (of the same input) is enough.
                let s2sq = if l2 == l1 { s1sq } else { memo.exp(2 * i + 1, 2.0 * l2) };
                let v = 0.5 * (s1sq + s2sq);
                let d = p.mean[i] as f64 - q.mean[i] as f64;
                g_mean[i] = (-d / (4.0 * v)) as f32;
                if want_log_std {
                    // s2²/(2v) − ½ written as (s2² − s1²)/(4v), exactly 0 for equal stds.
                    g_log_std[i] = ((s2sq - s1sq) / (4.0 * v) - s2sq * d * d / (8.0 * v * v)) as f32;
                }
            }
        }
        Divergence::Kl => {
            for i in 0..a {
                let (l1, l2) = (ls(p.log_std[i]), ls(q.log_std[i]));
                let d = p.mean[i] as f64 - q.mean[i] as f64;
                let inv_v2 = memo.exp(2 * i, -2.0 * l2);
                g_mean[i] = (-d * inv_v2) as f32;
                if want_log_std {
                    g_log_std[i] = (1.0 - memo.exp(2 * i + 1, 2.0 * (l1 - l2)) - d * d * inv_v2) as f32;
                }
            }
        }
        Divergence::Wasserstein => {
            for i in 0..a {
                let (m1, m2) = (p.mean[i] as f64, q.mean[i] as f64);
                let (s1, s2) = (memo.exp(2 * i, ls(p.log_std[i])), memo.exp(2 * i + 1, ls(q.log_std[i])));
                match squash {
                    None => {
                        g_mean[i] = (2.0 * (m2 - m1)) as f32;
                        if want_log_std {
                            g_log_std[i] = (2.0 * (s2 - s1) * s2) as f32;
                        }
                    }
                    Some(half) => {
                        let c2 = (half[i] as f64).powi(2);
                        let (nodes, weights) = hermite_normal();
                        let (mut gm, mut gl) = (0.0, 0.0);
                        for (z, w) in nodes.iter().zip(weights) {
                            let t1 = (m1 + s1 * z).tanh();
                            let t2 = (m2 + s2 * z).tanh();
                            let common = w * 2.0 * (t2 - t1) * (1.0 - t2 * t2);
                            gm += common;
                            gl += common * s2 * z;
                        }
                        g_mean[i] = (c2 * gm) as f32;
                        if want_log_std {
                            g_log_std[i] = (c2 * gl) as f32;
                        }
                    }
                }
            }
        }
        Divergence::Js => {
            let k = JS_LOSS_SAMPLES;
            let mut gm = vec![0.0f64; a];
            let mut gl = vec![0.0f64; a];
            let mut x = vec![0.0f64; a];
            // Each dimension's std, 1/std and variance, once for all the draws (the same exps
            // the formulas name, computed once).
            let (mut s1, mut s2, mut inv1, mut inv2, mut s1sq) = (vec![0.0; a], vec![0.0; a], vec![0.0; a], vec![0.0; a], vec![0.0; a]);
            for i in 0..a {
                let (l1, l2) = (ls(p.log_std[i]), ls(q.log_std[i]));
                s1[i] = memo.exp(5 * i, l1);
                s2[i] = memo.exp(5 * i + 1, l2);
                inv1[i] = memo.exp(5 * i + 2, -l1);
                inv2[i] = memo.exp(5 * i + 3, -l2);
                s1sq[i] = memo.exp(5 * i + 4, 2.0 * l1);
            }
            // Draws from P (fixed points): d/dθ of −½ E_P[ln(p + q)].
            for s in 0..k {
                for i in 0..a {
                    x[i] = p.mean[i] as f64 + s1[i] * noise[s * a + i] as f64;
                }
                let lp = log_density_with(&x, p.mean, p.log_std, &inv1);
                let lq = log_density_with(&x, q.mean, q.log_std, &inv2);
                let wq = sigmoid(lq - lp);
                for i in 0..a {
                    let u = (x[i] - q.mean[i] as f64) / s2[i];
                    gm[i] -= 0.5 * wq * u / s2[i];
                    gl[i] -= 0.5 * wq * (u * u - 1.0);
                }
            }
            // Reparameterised draws from Q: y = m2 + s2 η.
            for s in 0..k {
                let eta = &noise[(k + s) * a..(k + s + 1) * a];
                for i in 0..a {
                    x[i] = q.mean[i] as f64 + s2[i] * eta[i] as f64;
                }
                let lp = log_density_with(&x, p.mean, p.log_std, &inv1);
                let lq = log_density_with(&x, q.mean, q.log_std, &inv2);
                let wp = sigmoid(lp - lq);
                for i in 0..a {
                    let r = (x[i] - p.mean[i] as f64) / s1sq[i];
                    gm[i] += 0.5 * wp * r;
                    gl[i] += 0.5 * wp * (-1.0 + s2[i] * eta[i] as f64 * r);
                }
            }
            for i in 0..a {
                g_mean[i] = (gm[i] / k as f64) as f32;
                if want_log_std {
                    g_log_std[i] = (gl[i] / k as f64) as f32;
                }
            }
        }
    }
}

/// [`gauss_grad_wrt_q`]'s Bhattacharyya mean gradient for a whole block of rows whose log-stds,
/// clean and adversarial, are all one vector (a state-independent std): the same operations per
/// value, so the same bytes, in one loop over the block that vectorizes (the f64 division, one
/// per row and dimension, was most of DAPGD's divergence time). Rows whose means are equal get
/// zero, as the attack gives a stationary point. Returns false, writing nothing, when the
/// log-stds are not one vector or there are more than 8 dimensions.
pub fn bhattacharyya_mean_grad_shared_std(
    p_mean: &[f32],
    q_mean: &[f32],
    p_log_std: &[f32],
    q_log_std: &[f32],
    act: usize,
    memo: &mut ExpMemo,
    g_mean: &mut [f32],
) -> bool {
    const MAX_DIMS: usize = 8;
    let n = p_mean.len();
    if act == 0 || act > MAX_DIMS || !n.is_multiple_of(act) || [q_mean.len(), p_log_std.len(), q_log_std.len(), g_mean.len()] != [n; 4] {
        return false;
    }
    let shared = &p_log_std[..act];
    let same = |v: &[f32]| v.chunks_exact(act).all(|row| row.iter().zip(shared).all(|(a, b)| a.to_bits() == b.to_bits()));
    if !same(p_log_std) || !same(q_log_std) {
        return false;
    }
    // 4v per dimension: v = ½(s1² + s2²) with s1 = s2.
    let mut four_v = [0.0f64; MAX_DIMS];
    for (i, f) in four_v.iter_mut().enumerate().take(act) {
        let s1sq = memo.exp(2 * i, 2.0 * ls(shared[i]));
        *f = 4.0 * (0.5 * (s1sq + s1sq));
    }
    for ((g, p), q) in g_mean.chunks_exact_mut(act).zip(p_mean.chunks_exact(act)).zip(q_mean.chunks_exact(act)) {
        for (((g, p), q), f) in g.iter_mut().zip(p).zip(q).zip(&four_v) {
            *g = (-(*p as f64 - *q as f64) / f) as f32;
        }
    }
    for ((g, p), q) in g_mean.chunks_exact_mut(act).zip(p_mean.chunks_exact(act)).zip(q_mean.chunks_exact(act)) {
        if p == q {
            g.fill(0.0);
        }
    }
    true
}

/// The exponentials a divergence gradient takes of log-stds, remembered per slot (a slot per
/// use and action dimension): a state-independent std gives every row of an attack, at every
/// iteration, the same log-std, so the same `exp` came back thousands of times per call (6 % of a
/// DAPGD attack). The same input bits give the stored output, so no result changes.
#[derive(Clone, Debug, Default)]
pub struct ExpMemo {
    slots: Vec<Option<(u64, f64)>>,
}

impl ExpMemo {
    /// `x.exp()`, from `slot` when `slot` last held this `x`.
    pub fn exp(&mut self, slot: usize, x: f64) -> f64 {
        if slot >= self.slots.len() {
            self.slots.resize(slot + 1, None);
        }
        match self.slots[slot] {
            Some((bits, value)) if bits == x.to_bits() => value,
            _ => {
                let value = x.exp();
                self.slots[slot] = Some((x.to_bits(), value));
                value
            }
        }
    }
}

/// The JS Monte-Carlo objective with fixed draws (what [`gauss_grad_wrt_q`] differentiates).
pub fn gauss_js_fixed(p: Gauss, q: Gauss, noise: &[f32]) -> f64 {
    let a = p.mean.len();
    let k = JS_LOSS_SAMPLES;
    let mut x = vec![0.0; a];
    let mut total = 0.0;
    let (inv_p, inv_q) = (inv_stds(p.log_std), inv_stds(q.log_std));
    for s in 0..2 * k {
        let (g, eta) = if s < k { (p, &noise[s * a..(s + 1) * a]) } else { (q, &noise[s * a..(s + 1) * a]) };
        for i in 0..a {
            x[i] = g.mean[i] as f64 + ls(g.log_std[i]).exp() * eta[i] as f64;
        }
        let lp = log_density_with(&x, p.mean, p.log_std, &inv_p);
        let lq = log_density_with(&x, q.mean, q.log_std, &inv_q);
        let own = if s < k { lp } else { lq };
        total += 0.5 * (LN_2 + own - logaddexp(lp, lq)) / k as f64;
    }
    total
}

/// Gradient of a categorical divergence between softmax(l1) (fixed) and softmax(l2) w.r.t. l2.
pub fn categorical_grad_wrt_q(div: Divergence, l1: &[f32], l2: &[f32], g: &mut [f32]) {
    let (lp, lq) = (log_softmax(l1), log_softmax(l2));
    let q: Vec<f64> = lq.iter().map(|v| v.exp()).collect();
    match div {
        Divergence::Bhattacharyya => {
            let half: Vec<f64> = lp.iter().zip(&lq).map(|(a, b)| 0.5 * (a + b)).collect();
            let lse = logsumexp(&half);
            for i in 0..g.len() {
                g[i] = (0.5 * (q[i] - (half[i] - lse).exp())) as f32;
            }
        }
        Divergence::Kl | Divergence::Wasserstein => {
            for i in 0..g.len() {
                g[i] = (q[i] - lp[i].exp()) as f32;
            }
        }
        Divergence::Js => {
            let dq: Vec<f64> = (0..g.len()).map(|i| 0.5 * (lq[i] - (logaddexp(lp[i], lq[i]) - LN_2))).collect();
            let mean: f64 = (0..g.len()).map(|i| q[i] * dq[i]).sum();
            for i in 0..g.len() {
                g[i] = (q[i] * (dq[i] - mean)) as f32;
            }
        }
    }
}

/// Nodes and weights for E_{z∼N(0,1)}[f(z)] ≈ Σ w f(z), 100-point Gauss–Hermite (the tanh integrand needs ~100 nodes for 1e-9).
pub fn hermite_normal() -> &'static (Vec<f64>, Vec<f64>) {
    static CELL: OnceLock<(Vec<f64>, Vec<f64>)> = OnceLock::new();
    CELL.get_or_init(|| {
        let (x, w) = gauss_hermite(100);
        let sqrt_pi = std::f64::consts::PI.sqrt();
        (x.iter().map(|v| v * std::f64::consts::SQRT_2).collect(), w.iter().map(|v| v / sqrt_pi).collect())
    })
}

/// Physicists' Gauss–Hermite rule (weight e^{−x²}) by Newton's method on the orthonormal recurrence.
pub fn gauss_hermite(n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut x = vec![0.0; n];
    let mut w = vec![0.0; n];
    let nf = n as f64;
    let mut z = 0.0f64;
    for i in 0..n.div_ceil(2) {
        z = match i {
            0 => (2.0 * nf + 1.0).sqrt() - 1.85575 * (2.0 * nf + 1.0).powf(-1.0 / 6.0),
            1 => z - 1.14 * nf.powf(0.426) / z,
            2 => 1.86 * z - 0.86 * x[0],
            3 => 1.91 * z - 0.91 * x[1],
            _ => 2.0 * z - x[i - 2],
        };
        let mut pp = 0.0;
        for _ in 0..100 {
            let mut p1 = std::f64::consts::PI.powf(-0.25);
            let mut p2 = 0.0;
            for j in 1..=n {
                let p3 = p2;
                p2 = p1;
                let jf = j as f64;
                p1 = z * (2.0 / jf).sqrt() * p2 - ((jf - 1.0) / jf).sqrt() * p3;
            }
            pp = (2.0 * nf).sqrt() * p2;
            let z1 = z;
            z = z1 - p1 / pp;
            if (z - z1).abs() < 1e-15 {
                break;
            }
        }
        x[i] = z;
        x[n - 1 - i] = -z;
        w[i] = 2.0 / (pp * pp);
        w[n - 1 - i] = w[i];
    }
    (x, w)
}
