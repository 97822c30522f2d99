//! Statistics that can rank attacks: bootstrap confidence intervals stratified by seed, paired
//! differences between cells (every cell of a task runs the same environment seeds, so episode
//! `k` of one cell and of another start from the same layout), and the Wilcoxon signed-rank test.
//!
//! Methods, as the reports state them:
//! - **CI of a mean**: percentile bootstrap, [`BOOTSTRAP_RESAMPLES`] resamples, episodes resampled
//!   with replacement *within each seed* (stratified), so every resample keeps the design's
//!   episodes-per-seed; the statistic is the mean over episodes (= the mean of the seed means).
//! - **Paired difference** `a − b`: the same bootstrap over the per-episode differences.
//! - **p-value**: two-sided Wilcoxon signed-rank test on the per-episode differences; zero
//!   differences are dropped (Wilcoxon's convention); the exact null distribution when n ≤ 50 and
//!   there are neither zeros nor tied |d|, otherwise the normal approximation with tie and
//!   continuity corrections: the choices of scipy.stats.wilcoxon with `zero_method="wilcox"`,
//!   `correction=True`, `method="auto"`.
//!
//! The generator is seeded from the evaluation's seed and the cell, so a report is the same
//! bytes on every run.

use crate::rng::{mix_seed, Rng};
use serde::Serialize;

/// Bootstrap resamples per interval.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;
/// Two-sided level of every interval and test.
pub const ALPHA: f64 = 0.05;

/// What the reports say about how their numbers were made.
pub const METHOD: &str = "95% CIs: percentile bootstrap (2000 resamples) over episodes, stratified by seed; \
paired differences per episode (cells of a task share their environment seeds); p-values: two-sided Wilcoxon \
signed-rank test on the per-episode differences (zeros dropped; exact for n ≤ 50 without zeros or ties, else \
normal approximation with tie and continuity correction)";

/// A mean with its confidence interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct Estimate {
    pub mean: f64,
    pub ci_low: f64,
    pub ci_high: f64,
}

/// A paired comparison `a − b`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct Paired {
    pub mean_diff: f64,
    pub ci_low: f64,
    pub ci_high: f64,
    /// Two-sided Wilcoxon signed-rank p-value (1 when every difference is 0).
    pub p_value: f64,
    /// p < [`ALPHA`].
    pub significant: bool,
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len().max(1) as f64
}

/// Percentile `q` ∈ [0, 1] of sorted data, linear interpolation (numpy's default).
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// The bootstrap distribution of the mean of `values`, resampled within `strata` (one stratum
/// label per value).
fn bootstrap_means(values: &[f64], strata: &[usize], resamples: usize, seed: u64) -> Vec<f64> {
    let mut groups: Vec<Vec<f64>> = Vec::new();
    for (v, &s) in values.iter().zip(strata) {
        if groups.len() <= s {
            groups.resize(s + 1, Vec::new());
        }
        groups[s].push(*v);
    }
    groups.retain(|g| !g.is_empty());
    let n: usize = groups.iter().map(|g| g.len()).sum();
    let mut rng = Rng::new(seed);
    let mut out = Vec::with_capacity(resamples);
    for _ in 0..resamples {
        let mut total = 0.0;
        for g in &groups {
            for _ in 0..g.len() {
                let i = ((rng.uniform() * g.len() as f64) as usize).min(g.len() - 1);
                total += g[i];
            }
        }
        out.push(total / n.max(1) as f64);
    }
    out.sort_by(f64::total_cmp);
    out
}

/// Mean and percentile-bootstrap CI, stratified.
pub fn estimate(values: &[f64], strata: &[usize], seed: u64) -> Estimate {
    let boot = bootstrap_means(values, strata, BOOTSTRAP_RESAMPLES, seed);
    Estimate { mean: mean(values), ci_low: percentile(&boot, ALPHA / 2.0), ci_high: percentile(&boot, 1.0 - ALPHA / 2.0) }
}

/// Paired comparison of `a` and `b` (same episodes, same order).
pub fn paired(a: &[f64], b: &[f64], strata: &[usize], seed: u64) -> Paired {
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let e = estimate(&d, strata, seed);
    let p = wilcoxon_p(&d);
    Paired { mean_diff: e.mean, ci_low: e.ci_low, ci_high: e.ci_high, p_value: p, significant: p < ALPHA }
}

/// Two-sided Wilcoxon signed-rank p-value of differences `d` (see the module docs).
pub fn wilcoxon_p(d: &[f64]) -> f64 {
    let had_zeros = d.contains(&0.0);
    let mut nz: Vec<f64> = d.iter().copied().filter(|x| *x != 0.0 && x.is_finite()).collect();
    let n = nz.len();
    if n == 0 {
        return 1.0;
    }
    nz.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    // Average ranks of |d|, and the tie groups' sizes.
    let mut ranks = vec![0.0; n];
    let mut ties: Vec<usize> = Vec::new();
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && nz[j + 1].abs() == nz[i].abs() {
            j += 1;
        }
        let r = (i + j) as f64 / 2.0 + 1.0;
        for rank in ranks.iter_mut().take(j + 1).skip(i) {
            *rank = r;
        }
        ties.push(j - i + 1);
        i = j + 1;
    }
    let w_plus: f64 = nz.iter().zip(&ranks).filter(|(x, _)| **x > 0.0).map(|(_, r)| r).sum();
    let total = (n * (n + 1)) as f64 / 2.0;
    let has_ties = ties.iter().any(|&t| t > 1);
    if n <= 50 && !has_ties && !had_zeros {
        return exact_two_sided(n, w_plus.min(total - w_plus));
    }
    let mean_w = total / 2.0;
    let tie_term: f64 = ties.iter().map(|&t| (t * t * t - t) as f64).sum::<f64>() / 48.0;
    let var = (n * (n + 1) * (2 * n + 1)) as f64 / 24.0 - tie_term;
    if var <= 0.0 {
        return 1.0;
    }
    let t = w_plus.min(total - w_plus);
    // Continuity correction toward the mean (scipy: z = (T − mean + 0.5)/σ, p = 2·Φ(−|z|)).
    let z = (t - mean_w + 0.5) / var.sqrt();
    (2.0 * normal_cdf(-z.abs())).min(1.0)
}

/// P(W ≤ w) · 2 under the exact null distribution of the signed-rank statistic with n ranks.
fn exact_two_sided(n: usize, w: f64) -> f64 {
    let max = n * (n + 1) / 2;
    // counts[s] = number of sign assignments with W+ = s.
    let mut counts = vec![0f64; max + 1];
    counts[0] = 1.0;
    for k in 1..=n {
        for s in (k..=max).rev() {
            counts[s] += counts[s - k];
        }
    }
    let total = 2f64.powi(n as i32);
    let w = w.floor() as usize;
    let tail: f64 = counts[..=w.min(max)].iter().sum();
    (2.0 * tail / total).min(1.0)
}

/// Φ(z), from erfc (Abramowitz–Stegun 7.1.26 is too coarse for tails; this uses the
/// Numerical Recipes erfc Chebyshev fit, relative error < 1.2e-7).
pub fn normal_cdf(z: f64) -> f64 {
    0.5 * erfc(-z / std::f64::consts::SQRT_2)
}

fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07 + t * (-1.135_203_98 + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

/// A seed for one statistic of one cell: the evaluation seed and a label.
pub fn stat_seed(base: u64, label: &str) -> u64 {
    mix_seed(&[base, label.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, c| (h ^ c as u64).wrapping_mul(0x100_0000_01b3))])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_matches_numpy_linear() {
        let v = [1.0, 2.0, 4.0, 8.0];
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v, 1.0), 8.0);
        assert!((percentile(&v, 0.5) - 3.0).abs() < 1e-12);
        assert!((percentile(&v, 0.25) - 1.75).abs() < 1e-12);
    }

    #[test]
    fn normal_cdf_known_values() {
        for (z, p) in [(0.0, 0.5), (-1.959_963_985, 0.025), (1.0, 0.841_344_746), (-3.0, 0.001_349_898)] {
            assert!((normal_cdf(z) - p).abs() < 2e-7, "Φ({z}) = {} vs {p}", normal_cdf(z));
        }
    }
}
