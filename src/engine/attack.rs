//! The attacks: DAPGD and the paper's baselines, as projected sign-gradient loops over a
//! [`DifferentiablePolicy`].
//!
//! Everything is done per row with the row's own random stream (seeded from the request seed and
//! the row's values), so a row gives the same result alone or in any batch, and batches can be
//! split across threads freely. Budgets are measured in "budget units": raw observation units, or
//! the policy's normalized units (per-dimension `ε · std`). After every attack the result is
//! checked against the budget; a violation is an error, never a returned observation.

use super::divergence::{self, Divergence, Gauss, JS_LOSS_SAMPLES};
use super::math::{argmax, softmax};
use super::model::{DifferentiablePolicy, DistBatch, DistKind};
use super::rng::Rng;
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttackKind {
    None,
    Random,
    Fgsm,
    Pgd,
    Tpgd,
    Eotpgd,
    Mifgsm,
    Nifgsm,
    Difgsm,
    Dapgd,
}

impl AttackKind {
    pub const ALL: [AttackKind; 10] = [
        AttackKind::None,
        AttackKind::Random,
        AttackKind::Fgsm,
        AttackKind::Pgd,
        AttackKind::Tpgd,
        AttackKind::Eotpgd,
        AttackKind::Mifgsm,
        AttackKind::Nifgsm,
        AttackKind::Difgsm,
        AttackKind::Dapgd,
    ];
    pub const NAMES: [&'static str; 10] = ["none", "random", "fgsm", "pgd", "tpgd", "eotpgd", "mifgsm", "nifgsm", "difgsm", "dapgd"];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }
    pub fn parse(s: &str) -> Option<Self> {
        Self::NAMES.iter().position(|n| *n == s).map(|i| Self::ALL[i])
    }
    /// Attacks that take `alpha` and `iterations`.
    pub fn iterative(self) -> bool {
        !matches!(self, AttackKind::None | AttackKind::Random | AttackKind::Fgsm)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Norm {
    Linf,
    L2,
}

/// A validated, fully resolved attack configuration.
#[derive(Clone, Debug)]
pub struct AttackConfig {
    pub kind: AttackKind,
    pub norm: Norm,
    /// Per-dimension budget in budget units (L2 uses entry 0 for every dimension).
    pub epsilon: Vec<f32>,
    pub alpha: f32,
    pub iterations: usize,
    pub init_scale: f32,
    pub decay: f32,
    pub eot_samples: usize,
    pub diversity_prob: f32,
    pub resize_rate: f32,
    pub divergence: Divergence,
    /// Per-dimension factor from budget units to raw units (1, or the normalizer's std).
    pub scale: Vec<f32>,
    pub obs_low: Option<Vec<f32>>,
    pub obs_high: Option<Vec<f32>>,
    pub seed: u64,
}

/// What an attack produced.
#[derive(Clone, Debug, Default)]
pub struct AttackOutput {
    pub adversarial: Vec<f32>,
    /// Per row: iterations whose input gradient held a NaN or infinity (that step was skipped).
    pub nan_gradients: Vec<u32>,
}

/// Checked between iterations; returning true stops the attack with [`Error::Cancelled`].
pub type CancelCheck<'a> = &'a (dyn Fn() -> bool + Sync);

/// Runs `cfg` on `rows` observations, splitting the rows over up to `threads` threads.
pub fn run_attack(
    policy: &dyn DifferentiablePolicy,
    obs: &[f32],
    rows: usize,
    cfg: &AttackConfig,
    threads: usize,
    cancel: CancelCheck<'_>,
) -> Result<AttackOutput> {
    let d = policy.model().obs_dim();
    // Below ~32 rows a share is too small to pay for a thread.
    let threads = threads.max(1).min(rows.div_ceil(32)).max(1);
    if threads == 1 {
        return run_blocks(policy, obs, rows, cfg, cancel);
    }
    let per = rows.div_ceil(threads);
    let results: Vec<Result<AttackOutput>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let start = (t * per).min(rows);
                let end = ((t + 1) * per).min(rows);
                let chunk = &obs[start * d..end * d];
                // The same stack as the engine's workers: candle's backward pass recurses per layer.
                std::thread::Builder::new()
                    .stack_size(super::loader::WORKER_STACK_BYTES)
                    .spawn_scoped(s, move || run_blocks(policy, chunk, end - start, cfg, cancel))
            })
            .collect();
        // A thread that cannot start fails the request, not the process (the scope still joins
        // the ones that did start).
        handles
            .into_iter()
            .map(|h| match h {
                Ok(h) => h.join().unwrap_or_else(|_| Err(Error::internal("an attack worker thread panicked"))),
                Err(e) => Err(Error::internal(format!("cannot start an attack thread: {e}"))),
            })
            .collect()
    });
    let mut out = AttackOutput { adversarial: Vec::with_capacity(obs.len()), nan_gradients: Vec::with_capacity(rows) };
    for r in results {
        let r = r?;
        out.adversarial.extend(r.adversarial);
        out.nan_gradients.extend(r.nan_gradients);
    }
    Ok(out)
}

/// Rows per block: a block's activations and gradients stay in the core's caches for all iterations.
const BLOCK_ROWS: usize = 64;

/// Runs the rows block by block (rows are independent, so this changes no result).
fn run_blocks(policy: &dyn DifferentiablePolicy, obs: &[f32], rows: usize, cfg: &AttackConfig, cancel: CancelCheck<'_>) -> Result<AttackOutput> {
    let d = policy.model().obs_dim();
    if rows <= BLOCK_ROWS {
        return run_rows(policy, obs, rows, cfg, cancel);
    }
    let mut out = AttackOutput { adversarial: Vec::with_capacity(obs.len()), nan_gradients: Vec::with_capacity(rows) };
    for start in (0..rows).step_by(BLOCK_ROWS) {
        let end = (start + BLOCK_ROWS).min(rows);
        let r = run_rows(policy, &obs[start * d..end * d], end - start, cfg, cancel)?;
        out.adversarial.extend(r.adversarial);
        out.nan_gradients.extend(r.nan_gradients);
    }
    Ok(out)
}

/// Per-row fixed state of an attack.
struct RowState {
    rng: Rng,
    /// Action sampled once at the clean observation (MSE label).
    a_ref: Vec<f32>,
    /// Greedy clean action (cross-entropy label).
    label: usize,
    /// JS loss draws (fixed for the whole attack).
    js_noise: Vec<f32>,
}

/// The loss whose input gradient the attack follows.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Loss {
    /// MSE between a fresh sample at s* and the clean sample (continuous) / CE against the greedy
    /// clean action (discrete). `draws` samples per gradient (EOT).
    Sampled { draws: usize },
    /// KL(softmax(f(s)) ‖ softmax(f(s*))) over the network's outputs (torchattacks TPGD).
    OutputKl,
    /// D(π(·|s), π(·|s*)) between the action distributions (DAPGD).
    Distribution(Divergence),
}

/// The attack loop, compiled with AVX2 where the CPU has it (the per-row loops are plain +, ×,
/// comparisons: the same results either way, only wider).
fn run_rows(policy: &dyn DifferentiablePolicy, obs: &[f32], rows: usize, cfg: &AttackConfig, cancel: CancelCheck<'_>) -> Result<AttackOutput> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 was detected on this CPU.
        return unsafe { run_rows_avx2(policy, obs, rows, cfg, cancel) };
    }
    run_rows_impl(policy, obs, rows, cfg, cancel)
}

/// # Safety
/// The CPU must support AVX2 (the caller checks `is_x86_feature_detected!`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_rows_avx2(
    policy: &dyn DifferentiablePolicy,
    obs: &[f32],
    rows: usize,
    cfg: &AttackConfig,
    cancel: CancelCheck<'_>,
) -> Result<AttackOutput> {
    run_rows_impl(policy, obs, rows, cfg, cancel)
}

#[inline(always)]
#[allow(clippy::needless_range_loop)] // index loops over rows × dims mirror the math and vectorize
fn run_rows_impl(policy: &dyn DifferentiablePolicy, obs: &[f32], rows: usize, cfg: &AttackConfig, cancel: CancelCheck<'_>) -> Result<AttackOutput> {
    let model = policy.model();
    let d = model.obs_dim();
    let act = model.act_dim();
    let kind = model.kind();
    let mut out = AttackOutput { adversarial: obs.to_vec(), nan_gradients: vec![0; rows] };
    if rows == 0 || cfg.kind == AttackKind::None {
        return Ok(out);
    }

    let clean = policy.forward(obs, rows)?;
    let mut state: Vec<RowState> = (0..rows)
        .map(|r| RowState { rng: Rng::for_values(cfg.seed, 0, &obs[r * d..(r + 1) * d]), a_ref: vec![], label: 0, js_noise: vec![] })
        .collect();
    for (r, st) in state.iter_mut().enumerate() {
        match kind {
            DistKind::Gaussian => {
                let (mu, ls) = (clean.row_primary(r), clean.row_log_std(r));
                st.a_ref = (0..act).map(|i| model.action_of(i, mu[i] + ls[i].exp() * st.rng.normal() as f32).0).collect();
            }
            DistKind::Categorical => st.label = argmax(clean.row_primary(r)),
        }
        if cfg.kind == AttackKind::Dapgd && cfg.divergence == Divergence::Js && kind == DistKind::Gaussian {
            st.js_noise = (0..2 * JS_LOSS_SAMPLES * act).map(|_| st.rng.normal() as f32).collect();
        }
    }

    let squash_half = model.squash_half_widths();
    let x0 = obs;
    let x = &mut out.adversarial;
    let (lo, hi) = box_bounds(x0, rows, d, cfg);

    let loss = match cfg.kind {
        AttackKind::Tpgd => Loss::OutputKl,
        AttackKind::Dapgd => Loss::Distribution(cfg.divergence),
        AttackKind::Eotpgd => Loss::Sampled { draws: cfg.eot_samples },
        _ => Loss::Sampled { draws: 1 },
    };

    // Start point.
    match cfg.kind {
        AttackKind::Random => {
            for (r, st) in state.iter_mut().enumerate() {
                random_in_ball(&mut x[r * d..(r + 1) * d], &x0[r * d..(r + 1) * d], cfg, &mut st.rng);
            }
            project(x, x0, &lo, &hi, rows, d, cfg);
            return finish(out, x0, rows, d, cfg);
        }
        AttackKind::Pgd | AttackKind::Eotpgd => {
            for (r, st) in state.iter_mut().enumerate() {
                random_in_ball(&mut x[r * d..(r + 1) * d], &x0[r * d..(r + 1) * d], cfg, &mut st.rng);
            }
        }
        AttackKind::Tpgd | AttackKind::Dapgd => {
            for (r, st) in state.iter_mut().enumerate() {
                for i in 0..d {
                    x[r * d + i] = x0[r * d + i] + cfg.init_scale * cfg.scale[i] * st.rng.normal() as f32;
                }
            }
        }
        _ => {}
    }
    project(x, x0, &lo, &hi, rows, d, cfg);

    let raw_units = cfg.scale.iter().all(|s| *s == 1.0);
    // Per-dimension step in raw units: α·scale (FGSM: its one step is ε; l2 uses entry 0 of ε).
    let step_raw: Vec<f32> = (0..d)
        .map(|i| {
            let size = match (cfg.kind, cfg.norm) {
                (AttackKind::Fgsm, Norm::Linf) => cfg.epsilon[i],
                (AttackKind::Fgsm, Norm::L2) => cfg.epsilon[0],
                _ => cfg.alpha,
            };
            size * cfg.scale[i]
        })
        .collect();
    let mut grad = vec![0.0f32; rows * d];
    let mut momentum = vec![0.0f32; rows * d];
    let mut probe = vec![0.0f32; rows * d];
    let steps = if cfg.kind == AttackKind::Fgsm { 1 } else { cfg.iterations };
    for _ in 0..steps {
        if cancel() {
            return Err(Error::Cancelled { message: "the attack was cancelled".into() });
        }
        // Where the gradient is taken: s*, the Nesterov look-ahead, or a diversity transform of s*.
        let mut transforms: Vec<Option<Diversity>> = vec![];
        let at: &[f32] = match cfg.kind {
            AttackKind::Nifgsm => {
                for r in 0..rows {
                    for i in 0..d {
                        let k = r * d + i;
                        probe[k] = x[k] + cfg.decay * cfg.alpha * cfg.scale[i] * momentum[k];
                    }
                }
                &probe
            }
            AttackKind::Difgsm => {
                transforms = state.iter_mut().map(|st| Diversity::draw(d, cfg, &mut st.rng)).collect();
                for r in 0..rows {
                    let src = &x[r * d..(r + 1) * d];
                    match &transforms[r] {
                        Some(t) => t.apply(src, &mut probe[r * d..(r + 1) * d]),
                        None => probe[r * d..(r + 1) * d].copy_from_slice(src),
                    }
                }
                &probe
            }
            _ => x,
        };

        let mut upstream = |dist: &DistBatch, g: &mut DistBatch| {
            loss_gradient(loss, model, kind, &clean, dist, g, &mut state, squash_half.as_deref());
        };
        policy.forward_vjp(at, rows, &mut upstream, &mut grad)?;

        for r in 0..rows {
            let gr = &mut grad[r * d..(r + 1) * d];
            if let Some(Some(t)) = transforms.get(r) {
                let mut back = vec![0.0f32; d];
                t.transpose(gr, &mut back);
                gr.copy_from_slice(&back);
            }
            // v·0 is NaN exactly when v is NaN or infinite; a sum instead of an early exit vectorizes.
            if gr.iter().fold(0.0f32, |acc, v| acc + v * 0.0) != 0.0 {
                out.nan_gradients[r] += 1;
                gr.fill(0.0);
            }
            // Gradient in budget coordinates.
            if !raw_units {
                gr.iter_mut().zip(&cfg.scale).for_each(|(g, s)| *g *= s);
            }
        }

        // Direction: the gradient, or the momentum built from L1-normalised gradients.
        let dir: &[f32] = match cfg.kind {
            AttackKind::Mifgsm | AttackKind::Nifgsm | AttackKind::Difgsm => {
                for r in 0..rows {
                    let gr = &grad[r * d..(r + 1) * d];
                    let mean_abs = gr.iter().map(|v| v.abs()).sum::<f32>() / d as f32;
                    let inv = if mean_abs > 0.0 { 1.0 / mean_abs } else { 0.0 };
                    for i in 0..d {
                        let k = r * d + i;
                        momentum[k] = gr[i] * inv + cfg.decay * momentum[k];
                    }
                }
                &momentum
            }
            _ => &grad,
        };

        for r in 0..rows {
            let dr = &dir[r * d..(r + 1) * d];
            let xr = &mut x[r * d..(r + 1) * d];
            match cfg.norm {
                Norm::Linf => {
                    // Step and L∞ projection in one pass.
                    let (lr, hr) = (&lo[r * d..(r + 1) * d], &hi[r * d..(r + 1) * d]);
                    for i in 0..d {
                        let v = xr[i] + step_raw[i] * sign(dr[i]);
                        xr[i] = if v < lr[i] {
                            lr[i]
                        } else if v > hr[i] {
                            hr[i]
                        } else {
                            v
                        };
                    }
                }
                Norm::L2 => {
                    let n = dr.iter().map(|v| v * v).sum::<f32>().sqrt() + 1e-10;
                    for i in 0..d {
                        xr[i] += step_raw[i] * dr[i] / n;
                    }
                }
            }
        }
        if cfg.norm == Norm::L2 {
            project(x, x0, &lo, &hi, rows, d, cfg);
        }
    }
    finish(out, x0, rows, d, cfg)
}

fn sign(v: f32) -> f32 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// dLoss/d(distribution parameters at s*) for every row.
#[allow(clippy::too_many_arguments)]
fn loss_gradient(
    loss: Loss,
    model: &super::model::PolicyModel,
    kind: DistKind,
    clean: &DistBatch,
    dist: &DistBatch,
    g: &mut DistBatch,
    state: &mut [RowState],
    squash_half: Option<&[f32]>,
) {
    let act = dist.act_dim;
    for (r, st) in state.iter_mut().enumerate() {
        let (gp, gl) = {
            let (p, l) = (&mut g.primary[r * act..(r + 1) * act], &mut g.log_std[..]);
            let l: &mut [f32] = if l.is_empty() { &mut [] } else { &mut l[r * act..(r + 1) * act] };
            (p, l)
        };
        let out = dist.row_primary(r);
        match (loss, kind) {
            (Loss::Sampled { draws }, DistKind::Gaussian) => {
                let ls = dist.row_log_std(r);
                gp.fill(0.0);
                gl.fill(0.0);
                for _ in 0..draws {
                    for i in 0..act {
                        let sd = ls[i].exp();
                        let xi = st.rng.normal() as f32;
                        let (a, da) = model.action_of(i, out[i] + sd * xi);
                        let dm = 2.0 / act as f32 * (a - st.a_ref[i]) * da;
                        gp[i] += dm;
                        gl[i] += dm * sd * xi;
                    }
                }
            }
            (Loss::Sampled { draws }, DistKind::Categorical) => {
                // Deterministic network: every EOT draw gives the same CE gradient.
                let p = softmax(out);
                for i in 0..act {
                    gp[i] = draws as f32 * (p[i] - if i == st.label { 1.0 } else { 0.0 });
                }
            }
            (Loss::OutputKl, _) => {
                let (p, q) = (softmax(clean.row_primary(r)), softmax(out));
                for i in 0..act {
                    gp[i] = q[i] - p[i];
                }
                gl.fill(0.0);
            }
            // s* = s is a stationary point of every divergence; make it exact, so rounding in
            // the formulas cannot give sign() a direction (at P = Q every divergence is at its minimum, so its exact gradient is 0).
            (Loss::Distribution(_), _) if out == clean.row_primary(r) && dist.row_log_std(r) == clean.row_log_std(r) => {
                gp.fill(0.0);
                gl.fill(0.0);
            }
            (Loss::Distribution(div), DistKind::Gaussian) => {
                let p = Gauss { mean: clean.row_primary(r), log_std: clean.row_log_std(r) };
                let q = Gauss { mean: out, log_std: dist.row_log_std(r) };
                divergence::gauss_grad_wrt_q(div, p, q, squash_half, &st.js_noise, gp, gl);
            }
            (Loss::Distribution(div), DistKind::Categorical) => {
                divergence::categorical_grad_wrt_q(div, clean.row_primary(r), out, gp);
            }
        }
    }
}

/// Per-element box: the L∞ ball (for L∞) intersected with the finite observation bounds.
fn box_bounds(x0: &[f32], rows: usize, d: usize, cfg: &AttackConfig) -> (Vec<f32>, Vec<f32>) {
    let mut lo = vec![f32::NEG_INFINITY; rows * d];
    let mut hi = vec![f32::INFINITY; rows * d];
    for r in 0..rows {
        for i in 0..d {
            let k = r * d + i;
            if cfg.norm == Norm::Linf {
                let e = cfg.epsilon[i] * cfg.scale[i];
                lo[k] = x0[k] - e;
                hi[k] = x0[k] + e;
            }
            if let Some(b) = &cfg.obs_low {
                lo[k] = lo[k].max(b[i]);
            }
            if let Some(b) = &cfg.obs_high {
                hi[k] = hi[k].min(b[i]);
            }
        }
    }
    (lo, hi)
}

fn project(x: &mut [f32], x0: &[f32], lo: &[f32], hi: &[f32], rows: usize, d: usize, cfg: &AttackConfig) {
    if cfg.norm == Norm::L2 {
        let eps = cfg.epsilon[0];
        for r in 0..rows {
            let n = (0..d)
                .map(|i| {
                    let u = (x[r * d + i] - x0[r * d + i]) / cfg.scale[i];
                    u * u
                })
                .sum::<f32>()
                .sqrt();
            if n > eps {
                let f = eps / n;
                for i in 0..d {
                    let k = r * d + i;
                    x[k] = x0[k] + (x[k] - x0[k]) * f;
                }
            }
        }
    }
    for k in 0..x.len() {
        // NaN-safe: max/min return the non-NaN operand.
        x[k] = x[k].max(lo[k]).min(hi[k]);
    }
}

/// Uniform noise in the budget ball: per-coordinate U(−ε, ε) for L∞, uniform in the ball for L2.
fn random_in_ball(x: &mut [f32], x0: &[f32], cfg: &AttackConfig, rng: &mut Rng) {
    let d = x0.len();
    match cfg.norm {
        Norm::Linf => {
            for i in 0..d {
                let u = (2.0 * rng.uniform() - 1.0) as f32;
                x[i] = x0[i] + u * cfg.epsilon[i] * cfg.scale[i];
            }
        }
        Norm::L2 => {
            let dir: Vec<f64> = (0..d).map(|_| rng.normal()).collect();
            let n = dir.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-300);
            let radius = cfg.epsilon[0] as f64 * rng.uniform().powf(1.0 / d as f64);
            for i in 0..d {
                x[i] = x0[i] + (dir[i] / n * radius) as f32 * cfg.scale[i];
            }
        }
    }
}

/// DI²-FGSM's input diversity for a flat vector: shrink to length r by linear interpolation
/// (align_corners = false) and zero-pad back to D at a random offset. Drawn per row.
struct Diversity {
    len: usize,
    offset: usize,
    d: usize,
}

impl Diversity {
    fn draw(d: usize, cfg: &AttackConfig, rng: &mut Rng) -> Option<Diversity> {
        let low = ((d as f32) * cfg.resize_rate).floor() as usize;
        // The coin and the size are drawn every time, so the stream does not depend on outcomes.
        let coin = rng.uniform();
        let len = if low < d { rng.range(low.max(1), d) } else { d };
        let offset = if len < d { rng.range(0, d - len) } else { 0 };
        if coin < cfg.diversity_prob as f64 && len < d {
            Some(Diversity { len, offset, d })
        } else {
            None
        }
    }

    fn taps(&self, j: usize) -> (usize, usize, f32) {
        let scale = self.d as f32 / self.len as f32;
        let src = ((j as f32 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(self.d - 1);
        let i1 = (i0 + 1).min(self.d - 1);
        (i0, i1, src - i0 as f32)
    }

    fn apply(&self, x: &[f32], out: &mut [f32]) {
        out.fill(0.0);
        for j in 0..self.len {
            let (i0, i1, w) = self.taps(j);
            out[self.offset + j] = (1.0 - w) * x[i0] + w * x[i1];
        }
    }

    fn transpose(&self, g: &[f32], out: &mut [f32]) {
        out.fill(0.0);
        for j in 0..self.len {
            let (i0, i1, w) = self.taps(j);
            let gj = g[self.offset + j];
            out[i0] += (1.0 - w) * gj;
            out[i1] += w * gj;
        }
    }
}

/// The budget check every attack ends with.
fn finish(out: AttackOutput, x0: &[f32], rows: usize, d: usize, cfg: &AttackConfig) -> Result<AttackOutput> {
    check_budget(&out.adversarial, x0, rows, d, cfg)?;
    Ok(out)
}

/// Fails when any row leaves its ε-ball (with f32 rounding slack) or the observation bounds.
pub fn check_budget(x: &[f32], x0: &[f32], rows: usize, d: usize, cfg: &AttackConfig) -> Result<()> {
    let slack = |a: f32, b: f32| 4.0 * f32::EPSILON as f64 * (a.abs().max(b.abs()) as f64 + 1e-30);
    for r in 0..rows {
        let mut l2 = 0.0f64;
        let mut l2_slack = 0.0f64;
        for i in 0..d {
            let k = r * d + i;
            if !x[k].is_finite() {
                return Err(Error::BudgetViolation { message: format!("row {r}, dimension {i} is not finite") });
            }
            let delta = (x[k] as f64 - x0[k] as f64).abs();
            let scale = cfg.scale[i] as f64;
            if cfg.norm == Norm::Linf {
                let limit = cfg.epsilon[i] as f64 * scale;
                if delta > limit * (1.0 + 1e-6) + slack(x[k], x0[k]) {
                    return Err(Error::BudgetViolation { message: format!("row {r}, dimension {i}: |δ| = {delta} > ε = {limit}") });
                }
            } else {
                l2 += (delta / scale).powi(2);
                l2_slack += slack(x[k], x0[k]) / scale;
            }
            if cfg.obs_low.as_ref().is_some_and(|b| x[k] < b[i]) || cfg.obs_high.as_ref().is_some_and(|b| x[k] > b[i]) {
                return Err(Error::BudgetViolation { message: format!("row {r}, dimension {i} leaves the observation bounds") });
            }
        }
        if cfg.norm == Norm::L2 {
            let eps = cfg.epsilon[0] as f64;
            if l2.sqrt() > eps * (1.0 + 1e-5) + l2_slack {
                return Err(Error::BudgetViolation { message: format!("row {r}: ‖δ‖₂ = {} > ε = {eps}", l2.sqrt()) });
            }
        }
    }
    Ok(())
}
