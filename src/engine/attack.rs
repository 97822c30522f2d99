//! The attacks: DAPGD and the paper's baselines, as projected sign-gradient loops over a
//! [`DifferentiablePolicy`].
//!
//! Everything is done per row with the row's own random stream (seeded from the request seed and
//! the row's values), so a row gives the same result alone or in any batch, and batches can be
//! split across threads freely. Budgets are measured in "budget units": raw observation units, or
//! the policy's normalized units (per-dimension `ε · std`). After every attack the result is
//! checked against the budget; a violation is an error, never a returned observation.

use super::divergence::{self, Divergence, ExpMemo, Gauss, JS_LOSS_SAMPLES};
use super::math::{argmax, softmax, softmax_into};
use super::model::{keep_rows, DifferentiablePolicy, DistBatch, DistKind, VjpBuffers};
use super::rng::{NormalBatch, Rng};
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
    /// A learned SA-RL adversary's perturbation, δ = ε·tanh(u(s)) per dimension.
    SaRl,
    /// PA-AD: a learned director's direction v̂ in action space, and a projected sign-gradient
    /// actor that moves the victim's action along it.
    PaAd,
}

impl AttackKind {
    pub const ALL: [AttackKind; 12] = [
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
        AttackKind::SaRl,
        AttackKind::PaAd,
    ];
    pub const NAMES: [&'static str; 12] =
        ["none", "random", "fgsm", "pgd", "tpgd", "eotpgd", "mifgsm", "nifgsm", "difgsm", "dapgd", "sa-rl", "pa-ad"];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }
    pub fn parse(s: &str) -> Option<Self> {
        Self::NAMES.iter().position(|n| *n == s).map(|i| Self::ALL[i])
    }
    /// Attacks that take `alpha` and `iterations`.
    pub fn iterative(self) -> bool {
        !matches!(self, AttackKind::None | AttackKind::Random | AttackKind::Fgsm | AttackKind::SaRl)
    }
    /// Attacks driven by a learned adversary (the request names it).
    pub fn learned(self) -> bool {
        matches!(self, AttackKind::SaRl | AttackKind::PaAd)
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
    /// A learned adversary's output per row (`rows × width`, row-major): SA-RL's u(s) (width =
    /// the observation's), PA-AD's direction in action space (width = the action's). Empty for
    /// the other attacks.
    pub guide: Vec<f32>,
    /// Values per row in `guide`.
    pub guide_width: usize,
    /// Stop stepping a row once its steps repeat (see [`Plan::steps_are_a_map`]): the same
    /// answer from fewer passes. Off only to time every step (`rlattack bench --every-step`).
    pub settle: bool,
}

/// What an attack produced.
#[derive(Clone, Debug, Default)]
pub struct AttackOutput {
    pub adversarial: Vec<f32>,
    /// Per row: iterations whose input gradient held a NaN or infinity (that step was skipped).
    pub nan_gradients: Vec<u32>,
    /// The policy's distributions at the clean observations, which every attack but `none`
    /// computes first; whoever reports on the attack reuses them instead of a second pass.
    pub clean: Option<DistBatch>,
    /// Row-steps computed: rows × iterations, less those of rows that settled early.
    pub row_steps: u64,
}

impl AttackOutput {
    /// An empty output to append row blocks to, in order.
    fn collecting(policy: &dyn DifferentiablePolicy, rows: usize) -> Self {
        let d = policy.model().obs_dim();
        AttackOutput {
            adversarial: Vec::with_capacity(rows * d),
            nan_gradients: Vec::with_capacity(rows),
            clean: Some(DistBatch::empty(policy.model().act_dim())),
            row_steps: 0,
        }
    }

    /// The rows of `next` after this output's; the clean distributions only when both have them.
    fn append(&mut self, next: AttackOutput) {
        self.adversarial.extend(next.adversarial);
        self.nan_gradients.extend(next.nan_gradients);
        self.row_steps += next.row_steps;
        self.clean = match (self.clean.take(), next.clean) {
            (Some(mut a), Some(b)) => {
                a.rows += b.rows;
                a.primary.extend(b.primary);
                a.log_std.extend(b.log_std);
                Some(a)
            }
            _ => None,
        };
    }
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
    if cfg.kind.learned() {
        let want = if cfg.kind == AttackKind::SaRl { d } else { policy.model().act_dim() };
        if cfg.guide_width != want || cfg.guide.len() != rows * want {
            return Err(Error::internal(format!(
                "{}: the adversary's output is {} values of width {}, the attack needs {rows} rows of {want}",
                cfg.kind.name(),
                cfg.guide.len(),
                cfg.guide_width
            )));
        }
    }
    // Below ~32 rows a share is too small to pay for a thread.
    let threads = threads.max(1).min(rows.div_ceil(32)).max(1);
    if threads == 1 {
        return run_blocks(policy, obs, 0, rows, cfg, cancel);
    }
    if rows.div_ceil(BLOCK_ROWS) >= SHARED_QUEUE_BLOCKS_PER_THREAD * threads {
        return run_blocks_shared(policy, obs, rows, cfg, threads, cancel);
    }
    let per = rows.div_ceil(threads);
    let results = on_threads(threads, |t| {
        let start = (t * per).min(rows);
        let end = ((t + 1) * per).min(rows);
        run_blocks(policy, &obs[start * d..end * d], start, end - start, cfg, cancel)
    });
    let mut out = AttackOutput::collecting(policy, rows);
    for r in results {
        out.append(r.and_then(|r| r)?);
    }
    Ok(out)
}

/// `work(t)` for every `t < threads`, each on a scoped thread with the engine workers' stack
/// (candle's backward pass recurses per layer), results in thread order. A thread that panics or
/// cannot start gives an error in its place: it fails the request, not the process (the scope
/// still joins the ones that did start).
fn on_threads<T: Send>(threads: usize, work: impl Fn(usize) -> T + Sync) -> Vec<Result<T>> {
    let work = &work;
    std::thread::scope(|s| {
        let handles: Vec<_> =
            (0..threads).map(|t| std::thread::Builder::new().stack_size(WORKER_STACK_BYTES).spawn_scoped(s, move || work(t))).collect();
        handles
            .into_iter()
            .map(|h| match h {
                Ok(h) => h.join().map_err(|_| Error::internal("an attack worker thread panicked")),
                Err(e) => Err(Error::internal(format!("cannot start an attack thread: {e}"))),
            })
            .collect()
    })
}

/// How many of a block's `waiting` settled rows (of `rows`) leave it now, `left` steps before
/// the end: as many as leave the rest a whole number of the kernels' 6-row tiles or one 4-row
/// tile over (a row left to a 1-row tile costs several rows of a wide one), and none unless the
/// steps they save outweigh the copying (about a step of the whole block). All go when all
/// have settled.
fn rows_to_leave(rows: usize, waiting: usize, left: usize) -> usize {
    if waiting == rows {
        return rows;
    }
    let fits = |rest: usize| matches!(rest % 6, 0 | 4);
    let leaving = (1..=waiting).rev().find(|&k| fits(rows - k)).unwrap_or(0);
    if leaving * left >= rows {
        leaving
    } else {
        0
    }
}

/// Rows per block: a block's activations and gradients stay in the core's caches for all iterations.
const BLOCK_ROWS: usize = 64;

/// From this many blocks per thread, threads take blocks from one queue instead of an equal share
/// each: a call then waits for the slowest core's last block, not for its whole share (on a shared
/// VM one core ran 20-25 % slower than the other). Below it, a block of imbalance costs more than
/// the equal split's remainder blocks.
const SHARED_QUEUE_BLOCKS_PER_THREAD: usize = 4;

/// `threads` threads taking the blocks in order from one counter; the outputs are put back in
/// block order, so the answer is the same bytes as one thread's. An error is the lowest failing
/// block's: blocks are claimed in order and a claimed block always runs, so every block before it
/// ran, whatever the timing (a thread stops at its first error; the others go on).
fn run_blocks_shared(
    policy: &dyn DifferentiablePolicy,
    obs: &[f32],
    rows: usize,
    cfg: &AttackConfig,
    threads: usize,
    cancel: CancelCheck<'_>,
) -> Result<AttackOutput> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let d = policy.model().obs_dim();
    let blocks = rows.div_ceil(BLOCK_ROWS);
    let next = AtomicUsize::new(0);
    let worker = || {
        let mut done = Vec::new();
        loop {
            let b = next.fetch_add(1, Ordering::Relaxed);
            if b >= blocks {
                return done;
            }
            let (start, end) = (b * BLOCK_ROWS, ((b + 1) * BLOCK_ROWS).min(rows));
            let out = run_rows(policy, &obs[start * d..end * d], start, end - start, cfg, cancel);
            let failed = out.is_err();
            done.push((b, out));
            if failed {
                return done;
            }
        }
    };
    // The threads that did start still take every block; one that failed gives its error.
    let mut done: Vec<(usize, Result<AttackOutput>)> = Vec::with_capacity(blocks);
    for part in on_threads(threads, |_| worker()) {
        match part {
            Ok(part) => done.extend(part),
            Err(e) => done.push((0, Err(e))),
        }
    }
    done.sort_by_key(|(b, _)| *b);
    if let Some(pos) = done.iter().position(|(_, r)| r.is_err()) {
        return Err(done.swap_remove(pos).1.unwrap_err());
    }
    let mut out = AttackOutput::collecting(policy, rows);
    for (_, r) in done {
        out.append(r?);
    }
    Ok(out)
}

/// The spaces a budget ε can be given in: `raw` observation units, or the policy's `normalized`
/// input units (ε times its normalizer's std per dimension).
pub const BUDGET_SPACES: &[&str] = &["raw", "normalized"];

/// The attacks a learned adversary's file runs as (its metadata's `adversary`).
pub const LEARNED_NAMES: [&str; 2] = ["sa-rl", "pa-ad"];

/// Stack of the engine's threads (these row threads and the service's workers): room for
/// candle's recursive backward pass at [`super::tensors::MAX_LAYERS_CEILING`] layers.
pub const WORKER_STACK_BYTES: usize = 16 << 20;

/// Runs the rows block by block (rows are independent, so this changes no result).
/// `first`: the index of `obs`'s first row in the request (where its `cfg.guide` row is).
fn run_blocks(
    policy: &dyn DifferentiablePolicy,
    obs: &[f32],
    first: usize,
    rows: usize,
    cfg: &AttackConfig,
    cancel: CancelCheck<'_>,
) -> Result<AttackOutput> {
    let d = policy.model().obs_dim();
    if rows <= BLOCK_ROWS {
        return run_rows(policy, obs, first, rows, cfg, cancel);
    }
    let mut out = AttackOutput::collecting(policy, rows);
    for start in (0..rows).step_by(BLOCK_ROWS) {
        let end = (start + BLOCK_ROWS).min(rows);
        out.append(run_rows(policy, &obs[start * d..end * d], first + start, end - start, cfg, cancel)?);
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
    /// This row's learned-adversary output (SA-RL's u(s), PA-AD's unit direction v̂).
    guide: Vec<f32>,
    /// TPGD's softmax of the clean outputs, the same every step (empty for other losses).
    clean_probs: Vec<f32>,
}

/// Row `r`'s slice of `cfg.guide` (empty when the attack has none); PA-AD's direction is
/// normalised to unit length here (a zero direction stays zero).
fn guide_row(cfg: &AttackConfig, r: usize) -> Vec<f32> {
    if cfg.guide.is_empty() {
        return vec![];
    }
    let width = cfg.guide_width;
    let g = &cfg.guide[r * width..(r + 1) * width];
    if cfg.kind != AttackKind::PaAd {
        return g.to_vec();
    }
    let n = g.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt();
    g.iter().map(|v| if n > 0.0 { (*v as f64 / n) as f32 } else { 0.0 }).collect()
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
    /// PA-AD's actor: cos(a(s*) − a(s), v̂) + ‖a(s*) − a(s)‖₂ for the row's direction v̂, a the
    /// deterministic action.
    ActionDirection,
}

/// The attack loop, compiled with AVX-512 or AVX2 where the CPU has it (the per-row loops are
/// plain +, ×, comparisons: the same results either way, only wider).
fn run_rows(
    policy: &dyn DifferentiablePolicy,
    obs: &[f32],
    first: usize,
    rows: usize,
    cfg: &AttackConfig,
    cancel: CancelCheck<'_>,
) -> Result<AttackOutput> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vl") {
        // SAFETY: AVX-512F/VL were detected on this CPU.
        return unsafe { run_rows_avx512(policy, obs, first, rows, cfg, cancel) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 was detected on this CPU.
        return unsafe { run_rows_avx2(policy, obs, first, rows, cfg, cancel) };
    }
    run_rows_impl(policy, obs, first, rows, cfg, cancel)
}

/// # Safety
/// The CPU must support AVX2 (the caller checks `is_x86_feature_detected!`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_rows_avx2(
    policy: &dyn DifferentiablePolicy,
    obs: &[f32],
    first: usize,
    rows: usize,
    cfg: &AttackConfig,
    cancel: CancelCheck<'_>,
) -> Result<AttackOutput> {
    run_rows_impl(policy, obs, first, rows, cfg, cancel)
}

/// # Safety
/// The CPU must support AVX-512F/VL (the caller checks `is_x86_feature_detected!`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2")]
unsafe fn run_rows_avx512(
    policy: &dyn DifferentiablePolicy,
    obs: &[f32],
    first: usize,
    rows: usize,
    cfg: &AttackConfig,
    cancel: CancelCheck<'_>,
) -> Result<AttackOutput> {
    run_rows_impl(policy, obs, first, rows, cfg, cancel)
}

/// Where an attack starts.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Start {
    /// SA-RL: s + ε·scale·tanh(u(s)) per dimension, u the adversary's output.
    Learned,
    /// At the clean observation (FGSM, MI-, NI-, DI²-FGSM).
    Clean,
    /// Uniform in the budget ball (PGD, EOTPGD, Random).
    UniformInBall,
    /// Clean plus N(0, init_scale²) per dimension in budget units (TPGD, DAPGD).
    Gaussian,
}

/// Where each iteration takes its gradient.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Probe {
    /// At s* itself.
    Current,
    /// At the Nesterov look-ahead s* + decay·α·momentum (NI-FGSM).
    Nesterov,
    /// At a random resize-and-pad of s*, the gradient mapped back through it (DI²-FGSM).
    Diversity,
}

/// What each iteration steps along.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Direction {
    Gradient,
    /// Momentum of L1-normalised gradients (MI-, NI-, DI²-FGSM).
    Momentum,
}

/// An attack as the loop runs it, decided once from its configuration: the start point, the
/// loss, where the gradient is taken, what is stepped along, how many steps of what size.
struct Plan {
    start: Start,
    loss: Loss,
    probe: Probe,
    direction: Direction,
    steps: usize,
    /// Per-dimension step in raw units: α·scale (FGSM: its one step is ε; L2 uses entry 0 of ε).
    step_raw: Vec<f32>,
    /// The step when every dimension's is the same (bit for bit).
    uniform_step: Option<f32>,
}

impl Plan {
    /// Whether a row's next iterate is a function of its current one alone: the gradient taken
    /// at s* itself, of a loss that draws nothing per step (a divergence or TPGD's KL from the
    /// fixed clean outputs, PA-AD's fixed direction, a discrete policy's cross-entropy), stepped
    /// along without momentum by a fixed step. Each row's bits do not depend on its block's
    /// other rows, so a row can leave the block once its iterates repeat.
    fn steps_are_a_map(&self, kind: DistKind) -> bool {
        let loss_draws = match self.loss {
            Loss::Sampled { .. } => kind == DistKind::Gaussian,
            Loss::OutputKl | Loss::Distribution(_) | Loss::ActionDirection => false,
        };
        self.probe == Probe::Current && self.direction == Direction::Gradient && !loss_draws
    }

    /// `None` for the attack that does nothing.
    fn of(cfg: &AttackConfig) -> Option<Plan> {
        use AttackKind as K;
        let (start, loss, probe, direction) = match cfg.kind {
            K::None => return None,
            K::Random | K::Pgd => (Start::UniformInBall, Loss::Sampled { draws: 1 }, Probe::Current, Direction::Gradient),
            K::Eotpgd => (Start::UniformInBall, Loss::Sampled { draws: cfg.eot_samples }, Probe::Current, Direction::Gradient),
            K::Fgsm => (Start::Clean, Loss::Sampled { draws: 1 }, Probe::Current, Direction::Gradient),
            K::Tpgd => (Start::Gaussian, Loss::OutputKl, Probe::Current, Direction::Gradient),
            K::Dapgd => (Start::Gaussian, Loss::Distribution(cfg.divergence), Probe::Current, Direction::Gradient),
            K::Mifgsm => (Start::Clean, Loss::Sampled { draws: 1 }, Probe::Current, Direction::Momentum),
            K::Nifgsm => (Start::Clean, Loss::Sampled { draws: 1 }, Probe::Nesterov, Direction::Momentum),
            K::Difgsm => (Start::Clean, Loss::Sampled { draws: 1 }, Probe::Diversity, Direction::Momentum),
            K::SaRl => (Start::Learned, Loss::Sampled { draws: 1 }, Probe::Current, Direction::Gradient),
            K::PaAd => (Start::UniformInBall, Loss::ActionDirection, Probe::Current, Direction::Gradient),
        };
        let steps = match cfg.kind {
            K::Random | K::SaRl => 0,
            K::Fgsm => 1,
            _ => cfg.iterations,
        };
        let step_raw: Vec<f32> = (0..cfg.scale.len())
            .map(|i| {
                let size = match (cfg.kind, cfg.norm) {
                    (K::Fgsm, Norm::Linf) => cfg.epsilon[i],
                    (K::Fgsm, Norm::L2) => cfg.epsilon[0],
                    _ => cfg.alpha,
                };
                size * cfg.scale[i]
            })
            .collect();
        let uniform_step = step_raw.first().copied().filter(|s| step_raw.iter().all(|v| v.to_bits() == s.to_bits()));
        Some(Plan { start, loss, probe, direction, steps, step_raw, uniform_step })
    }
}

/// One block of rows under attack: the clean point, its box, the per-row state and the buffers
/// the iterations reuse.
struct Rows<'a> {
    policy: &'a dyn DifferentiablePolicy,
    cfg: &'a AttackConfig,
    plan: Plan,
    rows: usize,
    d: usize,
    /// The clean rows: the caller's, or this block's own once settled rows have left it.
    x0: std::borrow::Cow<'a, [f32]>,
    lo: Vec<f32>,
    hi: Vec<f32>,
    clean: DistBatch,
    state: Vec<RowState>,
    squash_half: Option<Vec<f32>>,
    grad: Vec<f32>,
    momentum: Vec<f32>,
    probe: Vec<f32>,
    /// One row's gradient mapped back through DI²-FGSM's transform.
    back: Vec<f32>,
    /// The shrunk row of that gradient and a zero slot (see [`Taps::transpose`]).
    window: Vec<f32>,
    /// DI²-FGSM's interpolation taps per shrunk length, built on first use.
    taps: TapsCache,
    /// The divergence gradient's exponentials of log-stds, which repeat across rows and steps.
    exp_memo: ExpMemo,
    /// The pass's outputs and upstream gradient, kept across iterations.
    vjp_bufs: VjpBuffers,
    /// Every row's normals of a step (or of the start), drawn together.
    normals: NormalBatch,
    /// Every dimension's budget scale is 1: gradients need no rescaling.
    raw_units: bool,
}

#[inline(always)]
fn run_rows_impl(
    policy: &dyn DifferentiablePolicy,
    obs: &[f32],
    first: usize,
    rows: usize,
    cfg: &AttackConfig,
    cancel: CancelCheck<'_>,
) -> Result<AttackOutput> {
    let mut out = AttackOutput { adversarial: obs.to_vec(), nan_gradients: vec![0; rows], clean: None, row_steps: 0 };
    let Some(plan) = Plan::of(cfg) else { return Ok(out) };
    if rows == 0 {
        // An empty share of a thread split: no rows, and no clean distributions missing.
        out.clean = Some(DistBatch::empty(policy.model().act_dim()));
        return Ok(out);
    }
    let mut block = Rows::new(policy, obs, first, rows, cfg, plan)?;
    block.start(&mut out.adversarial);
    let clean = if cfg.settle && block.plan.steps_are_a_map(policy.model().kind()) {
        block.iterate_until_settled(&mut out, cancel)?
    } else {
        for _ in 0..block.plan.steps {
            check_cancel(cancel)?;
            block.iterate(&mut out)?;
        }
        out.row_steps = (rows * block.plan.steps) as u64;
        block.clean
    };
    let mut out = finish(out, obs, rows, block.d, cfg)?;
    out.clean = Some(clean);
    Ok(out)
}

fn check_cancel(cancel: CancelCheck<'_>) -> Result<()> {
    if cancel() {
        return Err(Error::Cancelled { message: "the attack was cancelled".into() });
    }
    Ok(())
}

/// A row whose iterate came back to where it was two steps before (`x_{t+1} = x_{t−1}`, a fixed
/// point included) under steps that are a map: it alternates between `x_{t+1}` and `x_t` to the
/// end, and so do its gradients' finiteness. Its answer after `left` more steps: `x_{t+1}` when
/// `left` is even, else `x_t`, and its NaN count grown by `n_{t−1}` for the even ones of those
/// steps and `n_t` for the odd ones (`n_s`: whether step s's gradient was not finite).
fn settled_end(left: usize, nan_two_back: u32, nan_now: u32) -> (bool, u32) {
    let (even, odd) = (left.div_ceil(2) as u32, (left / 2) as u32);
    (left.is_multiple_of(2), nan_two_back * even + nan_now * odd)
}

/// The bits of two rows are the same (so is every later step of a map).
fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits())
}

impl<'a> Rows<'a> {
    /// The clean forward pass and each row's stream and labels: the stream draws the clean
    /// sample (continuous) before anything else, then the JS loss's fixed draws.
    #[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
    fn new(policy: &'a dyn DifferentiablePolicy, x0: &'a [f32], first: usize, rows: usize, cfg: &'a AttackConfig, plan: Plan) -> Result<Self> {
        let model = policy.model();
        let (d, act) = (model.obs_dim(), model.act_dim());
        let kind = model.kind();
        let clean = policy.forward(x0, rows)?;
        let js = plan.loss == Loss::Distribution(Divergence::Js) && kind == DistKind::Gaussian;
        let state = Rng::for_rows(cfg.seed, 0, &x0[..rows * d], d)
            .into_iter()
            .enumerate()
            .map(|(r, mut rng)| {
                let (mut a_ref, mut label) = (vec![], 0);
                match kind {
                    DistKind::Gaussian => {
                        let (mu, ls) = (clean.row_primary(r), clean.row_log_std(r));
                        a_ref = (0..act).map(|i| model.action_of(i, mu[i] + ls[i].exp() * rng.normal() as f32).0).collect();
                    }
                    DistKind::Categorical => label = argmax(clean.row_primary(r)),
                }
                let js_noise = if js { (0..2 * JS_LOSS_SAMPLES * act).map(|_| rng.normal() as f32).collect() } else { vec![] };
                let guide = guide_row(cfg, first + r);
                let clean_probs = if plan.loss == Loss::OutputKl { softmax(clean.row_primary(r)) } else { vec![] };
                RowState { rng, a_ref, label, js_noise, guide, clean_probs }
            })
            .collect();
        let (lo, hi) = box_bounds(x0, rows, d, cfg);
        let n = rows * d;
        Ok(Rows {
            policy,
            cfg,
            plan,
            rows,
            d,
            x0: std::borrow::Cow::Borrowed(x0),
            lo,
            hi,
            clean,
            state,
            squash_half: model.squash_half_widths(),
            grad: vec![0.0; n],
            momentum: vec![0.0; n],
            probe: vec![0.0; n],
            back: vec![0.0; d],
            window: Vec::with_capacity(d + 1),
            taps: TapsCache::default(),
            exp_memo: ExpMemo::default(),
            vjp_bufs: VjpBuffers::default(),
            normals: NormalBatch::default(),
            raw_units: cfg.scale.iter().all(|s| *s == 1.0),
        })
    }

    /// Puts `x` at the plan's start point, projected into the box.
    #[allow(clippy::needless_range_loop)] // index loops over rows × dims mirror the math and vectorize
    #[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
    fn start(&mut self, x: &mut [f32]) {
        let (d, cfg, x0) = (self.d, self.cfg, &*self.x0);
        match self.plan.start {
            Start::Clean => {}
            Start::Learned => {
                for (r, st) in self.state.iter().enumerate() {
                    for i in 0..d {
                        x[r * d + i] = x0[r * d + i] + cfg.epsilon[i] * cfg.scale[i] * st.guide[i].tanh();
                    }
                }
            }
            Start::UniformInBall => {
                for (r, st) in self.state.iter_mut().enumerate() {
                    random_in_ball(&mut x[r * d..(r + 1) * d], &x0[r * d..(r + 1) * d], cfg, &mut st.rng);
                }
            }
            Start::Gaussian => {
                self.normals.draw_rows(self.state.iter_mut().map(|st| &mut st.rng), d);
                for ((x, x0), z) in x.chunks_exact_mut(d).zip(x0.chunks_exact(d)).zip(self.normals.values().chunks_exact(d)) {
                    for i in 0..d {
                        x[i] = x0[i] + cfg.init_scale * cfg.scale[i] * z[i];
                    }
                }
            }
        }
        project(x, x0, &self.lo, &self.hi, self.rows, d, cfg);
    }

    /// The plan's steps for a plan whose steps are a map ([`Plan::steps_are_a_map`]): after each
    /// step a row whose iterate came back to where it was two steps before has its answer and
    /// NaN count written from [`settled_end`], and settled rows leave the block in groups (a
    /// smaller block is fewer passes; a group at a time keeps the copying rare). The answer is
    /// the same bits as every step's. Gives the clean distributions of all the block's rows.
    #[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
    fn iterate_until_settled(&mut self, out: &mut AttackOutput, cancel: CancelCheck<'_>) -> Result<DistBatch> {
        let (d, steps) = (self.d, self.plan.steps);
        let mut live = AttackOutput { adversarial: out.adversarial.clone(), nan_gradients: vec![0; self.rows], clean: None, row_steps: 0 };
        // Live row i is the block's row ids[i].
        let mut ids: Vec<usize> = (0..self.rows).collect();
        let (mut two_back, mut one_back) = (live.adversarial.clone(), live.adversarial.clone());
        let mut nan_two_back = vec![0u32; self.rows];
        let mut nan_before = vec![0u32; self.rows];
        let mut settled = vec![false; self.rows];
        let mut waiting = 0;
        let mut all_clean = None;
        for t in 0..steps {
            check_cancel(cancel)?;
            one_back.copy_from_slice(&live.adversarial);
            nan_before.copy_from_slice(&live.nan_gradients);
            self.iterate(&mut live)?;
            out.row_steps += self.rows as u64;
            let left = steps - 1 - t;
            for i in 0..self.rows {
                let nan_now = live.nan_gradients[i] - nan_before[i];
                let row = i * d..(i + 1) * d;
                if !settled[i] && t >= 1 && left > 0 && same_bits(&live.adversarial[row.clone()], &two_back[row.clone()]) {
                    let (ends_here, more_nans) = settled_end(left, nan_two_back[i], nan_now);
                    let end = if ends_here { &live.adversarial[row] } else { &one_back[row] };
                    out.adversarial[ids[i] * d..(ids[i] + 1) * d].copy_from_slice(end);
                    out.nan_gradients[ids[i]] = live.nan_gradients[i] + more_nans;
                    settled[i] = true;
                    waiting += 1;
                }
                nan_two_back[i] = nan_now;
            }
            std::mem::swap(&mut two_back, &mut one_back);
            let leaving = rows_to_leave(self.rows, waiting, left);
            if leaving > 0 {
                // The first `leaving` settled rows go; any others stay (settled, still stepped).
                let mut to_go = leaving;
                let keep: Vec<bool> = settled
                    .iter()
                    .map(|&s| {
                        let goes = s && to_go > 0;
                        to_go -= goes as usize;
                        !goes
                    })
                    .collect();
                all_clean.get_or_insert_with(|| self.clean.clone());
                self.retain_rows(&keep);
                keep_rows(&mut live.adversarial, d, &keep);
                keep_rows(&mut live.nan_gradients, 1, &keep);
                keep_rows(&mut two_back, d, &keep);
                one_back.truncate(two_back.len());
                keep_rows(&mut nan_two_back, 1, &keep);
                nan_before.truncate(self.rows);
                keep_rows(&mut ids, 1, &keep);
                keep_rows(&mut settled, 1, &keep);
                waiting -= leaving;
                if self.rows == 0 {
                    break;
                }
            }
        }
        for (i, &id) in ids.iter().enumerate() {
            if !settled[i] {
                out.adversarial[id * d..(id + 1) * d].copy_from_slice(&live.adversarial[i * d..(i + 1) * d]);
                out.nan_gradients[id] = live.nan_gradients[i];
            }
        }
        Ok(all_clean.unwrap_or_else(|| std::mem::replace(&mut self.clean, DistBatch::empty(0))))
    }

    /// Keeps the rows whose `keep` is set (in order), and their state.
    fn retain_rows(&mut self, keep: &[bool]) {
        let d = self.d;
        keep_rows(self.x0.to_mut(), d, keep);
        keep_rows(&mut self.lo, d, keep);
        keep_rows(&mut self.hi, d, keep);
        self.clean.retain_rows(keep);
        let mut kept = keep.iter();
        self.state.retain(|_| *kept.next().expect("a flag per row"));
        self.rows = self.state.len();
        // Per step, but compacted all the same: no plan that settles reads them across steps
        // today, and a wider `steps_are_a_map` should not find them shifted.
        self.grad.truncate(self.rows * d);
        keep_rows(&mut self.momentum, d, keep);
        keep_rows(&mut self.probe, d, keep);
    }

    /// One step: the gradient at the probe point, the direction, the step and its projection.
    #[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
    fn iterate(&mut self, out: &mut AttackOutput) -> Result<()> {
        let transforms = self.set_probe(&out.adversarial);
        self.gradient(&out.adversarial, &transforms, &mut out.nan_gradients)?;
        if self.plan.direction == Direction::Momentum {
            self.update_momentum();
        }
        self.step(&mut out.adversarial);
        Ok(())
    }

    /// Fills `self.probe` where the probe is not s* itself; returns DI²-FGSM's per-row transforms.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
    fn set_probe(&mut self, x: &[f32]) -> Vec<Option<Diversity>> {
        let (d, cfg) = (self.d, self.cfg);
        match self.plan.probe {
            Probe::Current => vec![],
            Probe::Nesterov => {
                // Zipped equal-length rows (no bounds checks), so it vectorizes.
                for ((pr, xr), mr) in self.probe.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(self.momentum.chunks_exact(d)) {
                    for (((p, &x), &m), &scale) in pr.iter_mut().zip(xr).zip(mr).zip(&cfg.scale) {
                        *p = x + cfg.decay * cfg.alpha * scale * m;
                    }
                }
                vec![]
            }
            Probe::Diversity => {
                let transforms: Vec<Option<Diversity>> = self.state.iter_mut().map(|st| Diversity::draw(d, cfg, &mut st.rng)).collect();
                for (r, t) in transforms.iter().enumerate() {
                    let src = &x[r * d..(r + 1) * d];
                    let dst = &mut self.probe[r * d..(r + 1) * d];
                    match t {
                        Some(t) => self.taps.get(t.len, d).apply(t.offset, src, dst),
                        None => dst.copy_from_slice(src),
                    }
                }
                transforms
            }
        }
    }

    /// `self.grad` = the loss's input gradient at the probe point, in budget coordinates; a row
    /// whose gradient is not finite gets zero (and its count goes up).
    #[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
    fn gradient(&mut self, x: &[f32], transforms: &[Option<Diversity>], nan_gradients: &mut [u32]) -> Result<()> {
        let model = self.policy.model();
        let kind = model.kind();
        let d = self.d;
        let (loss, clean, state, squash_half, memo, normals) =
            (self.plan.loss, &self.clean, &mut self.state, self.squash_half.as_deref(), &mut self.exp_memo, &mut self.normals);
        let mut upstream = |dist: &DistBatch, g: &mut DistBatch| {
            loss_gradient(loss, model, kind, clean, dist, g, state, squash_half, memo, normals);
        };
        let at: &[f32] = if self.plan.probe == Probe::Current { x } else { &self.probe };
        self.policy.forward_vjp_reusing(at, self.rows, &mut upstream, &mut self.grad, &mut self.vjp_bufs)?;
        let raw_units = self.raw_units;
        // Most blocks have nothing to map back or zero: one check over the whole block then.
        if transforms.is_empty() && raw_units && all_finite(&self.grad) {
            return Ok(());
        }
        let back = &mut self.back;
        for (r, (gr, nans)) in self.grad.chunks_exact_mut(d).zip(nan_gradients.iter_mut()).enumerate() {
            if let Some(Some(t)) = transforms.get(r) {
                self.taps.get(t.len, d).transpose(t.offset, gr, back, &mut self.window);
                gr.copy_from_slice(back);
            }
            if !all_finite(gr) {
                *nans += 1;
                gr.fill(0.0);
            }
            if !raw_units {
                gr.iter_mut().zip(&self.cfg.scale).for_each(|(g, s)| *g *= s);
            }
        }
        Ok(())
    }

    /// momentum = grad / mean|grad| + decay · momentum, per row.
    #[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
    fn update_momentum(&mut self) {
        update_momentum(&self.grad, &mut self.momentum, self.d, self.cfg.decay);
    }

    /// The signed (L∞) or normalised (L2) step along the direction, projected into the box.
    #[allow(clippy::needless_range_loop)]
    #[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
    fn step(&self, x: &mut [f32]) {
        let d = self.d;
        let step_raw = &self.plan.step_raw;
        let dir = if self.plan.direction == Direction::Momentum { &self.momentum } else { &self.grad };
        if self.cfg.norm == Norm::Linf {
            if let Some(step) = self.plan.uniform_step {
                // One step size for every dimension: the whole block in one flat loop (no row tails).
                for (((x, &g), &lo), &hi) in x.iter_mut().zip(dir).zip(&self.lo).zip(&self.hi) {
                    *x = clamp_to(*x + signed_step(step, g), lo, hi);
                }
                return;
            }
        }
        for r in 0..self.rows {
            let dr = &dir[r * d..(r + 1) * d];
            let xr = &mut x[r * d..(r + 1) * d];
            match self.cfg.norm {
                Norm::Linf => {
                    // Step and L∞ projection in one pass, over equal-length zipped slices (no
                    // bounds checks, branch-free selects: it vectorizes).
                    let (lr, hr) = (&self.lo[r * d..(r + 1) * d], &self.hi[r * d..(r + 1) * d]);
                    for ((((x, &g), &lo), &hi), &step) in xr.iter_mut().zip(dr).zip(lr).zip(hr).zip(step_raw) {
                        *x = clamp_to(*x + signed_step(step, g), lo, hi);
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
        if self.cfg.norm == Norm::L2 {
            project(x, &self.x0, &self.lo, &self.hi, self.rows, d, self.cfg);
        }
    }
}

/// `v` put into `[lo, hi]` by selects (a NaN `v` stays NaN), which vectorize.
#[inline(always)]
fn clamp_to(v: f32, lo: f32, hi: f32) -> f32 {
    if v < lo {
        lo
    } else if v > hi {
        hi
    } else {
        v
    }
}

/// `step · sign(g)`, with sign(0) = 0 (and NaN, which the gradient check has zeroed, 0).
#[inline(always)]
fn signed_step(step: f32, g: f32) -> f32 {
    let s = if g > 0.0 { step } else { 0.0 };
    if g < 0.0 {
        -step
    } else {
        s
    }
}

/// No NaN or infinity: an OR over the exponent bits, which vectorizes (a float sum would be a
/// serial chain, an early exit a branch per element).
#[inline(always)]
fn all_finite(v: &[f32]) -> bool {
    const EXP: u32 = 0x7f80_0000;
    v.iter().fold(0u32, |bad, x| bad | ((x.to_bits() & EXP == EXP) as u32)) == 0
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
    memo: &mut ExpMemo,
    normals: &mut NormalBatch,
) {
    let act = dist.act_dim;
    // The sampled loss's normals, every row's at once: `per_row` a row, in its draws' order.
    let per_row = match (loss, kind) {
        (Loss::Sampled { draws }, DistKind::Gaussian) => draws * act,
        _ => 0,
    };
    if per_row > 0 {
        normals.draw_rows(state.iter_mut().map(|st| &mut st.rng), per_row);
    }
    if loss == Loss::Distribution(Divergence::Bhattacharyya) && kind == DistKind::Gaussian && !model.state_dependent_std() {
        // DAPGD's default with a state-independent std: the whole block at once (same bytes).
        let shared =
            divergence::bhattacharyya_mean_grad_shared_std(&clean.primary, &dist.primary, &clean.log_std, &dist.log_std, act, memo, &mut g.primary);
        if shared {
            g.log_std.fill(0.0);
            return;
        }
    }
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
                let z = &normals.values()[r * per_row..(r + 1) * per_row];
                for draw in 0..draws {
                    for i in 0..act {
                        let sd = ls[i].exp();
                        let xi = z[draw * act + i];
                        let (a, da) = model.action_of(i, out[i] + sd * xi);
                        let dm = 2.0 / act as f32 * (a - st.a_ref[i]) * da;
                        gp[i] += dm;
                        gl[i] += dm * sd * xi;
                    }
                }
            }
            (Loss::Sampled { draws }, DistKind::Categorical) => {
                // Deterministic network: every EOT draw gives the same CE gradient.
                softmax_into(out, gp);
                for (i, g) in gp.iter_mut().enumerate() {
                    *g = draws as f32 * (*g - if i == st.label { 1.0 } else { 0.0 });
                }
            }
            (Loss::OutputKl, _) => {
                // q = softmax(out) in place, then q − p (p computed once, in `Rows::new`).
                softmax_into(out, gp);
                for (g, p) in gp.iter_mut().zip(&st.clean_probs) {
                    *g -= p;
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
                // A state-independent std gets no gradient from any input: only the mean's is needed.
                gl.fill(0.0);
                let gl: &mut [f32] = if model.state_dependent_std() { gl } else { &mut [] };
                divergence::gauss_grad_wrt_q(div, p, q, squash_half, &st.js_noise, memo, gp, gl);
            }
            (Loss::Distribution(div), DistKind::Categorical) => {
                divergence::categorical_grad_wrt_q(div, clean.row_primary(r), out, gp);
            }
            (Loss::ActionDirection, DistKind::Gaussian) => {
                action_direction_gradient(model, clean.row_primary(r), out, &st.guide, gp);
                gl.fill(0.0);
            }
            // Refused when the request is resolved (a direction in a discrete action space has
            // no meaning here).
            (Loss::ActionDirection, DistKind::Categorical) => gp.fill(0.0),
        }
    }
}

/// PA-AD's actor objective L = cos(Δ, v̂) + ‖Δ‖₂, Δ = a(s*) − a(s) with a the deterministic action
/// (the mean through the squash), and v̂ a unit vector: `g` = dL/d(mean at s*). Where Δ = 0 both
/// terms increase fastest along v̂, which is the gradient taken there.
pub fn action_direction_gradient(model: &super::model::PolicyModel, clean_mean: &[f32], mean: &[f32], v: &[f32], g: &mut [f32]) {
    let act = mean.len();
    let mut delta = vec![0.0f64; act];
    let mut slope = vec![0.0f64; act];
    for i in 0..act {
        let (a, da) = model.action_of(i, mean[i]);
        delta[i] = a as f64 - model.action_of(i, clean_mean[i]).0 as f64;
        slope[i] = da as f64;
    }
    let n = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
    let dot: f64 = delta.iter().zip(v).map(|(d, v)| d * *v as f64).sum();
    for i in 0..act {
        let dl = if n > 1e-30 { v[i] as f64 / n - dot * delta[i] / (n * n * n) + delta[i] / n } else { v[i] as f64 };
        g[i] = (dl * slope[i]) as f32;
    }
}

/// The value of [`action_direction_gradient`]'s objective (for tests and diagnostics).
pub fn action_direction_objective(model: &super::model::PolicyModel, clean_mean: &[f32], mean: &[f32], v: &[f32]) -> f64 {
    let delta: Vec<f64> = (0..mean.len()).map(|i| model.action_of(i, mean[i]).0 as f64 - model.action_of(i, clean_mean[i]).0 as f64).collect();
    let n = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
    let dot: f64 = delta.iter().zip(v).map(|(d, v)| d * *v as f64).sum();
    if n > 1e-30 {
        dot / n + n
    } else {
        0.0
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

/// Every row's momentum = grad / mean|grad| + decay · momentum (rows of `d`). Each row's sum of
/// |g| is one chain of d dependent additions (in order, from zero): 8 rows' chains side by side,
/// so they overlap instead of waiting on each other (MI-FGSM ×1.05 at batch 500).
#[inline(always)] // into the AVX-512 and AVX2 copies of the loop (`run_rows_avx512`, `run_rows_avx2`)
fn update_momentum(grad: &[f32], momentum: &mut [f32], d: usize, decay: f32) {
    const SIDE_BY_SIDE: usize = 8;
    let mut grad_rows = grad.chunks_exact(d * SIDE_BY_SIDE);
    let mut momentum_rows = momentum.chunks_exact_mut(d * SIDE_BY_SIDE);
    for (g8, m8) in (&mut grad_rows).zip(&mut momentum_rows) {
        let mut sums = [0.0f32; SIDE_BY_SIDE];
        for i in 0..d {
            for (r, sum) in sums.iter_mut().enumerate() {
                *sum += g8[r * d + i].abs();
            }
        }
        for ((gr, mr), sum) in g8.chunks_exact(d).zip(m8.chunks_exact_mut(d)).zip(sums) {
            momentum_step(gr, mr, sum / d as f32, decay);
        }
    }
    for (gr, mr) in grad_rows.remainder().chunks_exact(d).zip(momentum_rows.into_remainder().chunks_exact_mut(d)) {
        let sum = gr.iter().fold(0.0f32, |s, v| s + v.abs());
        momentum_step(gr, mr, sum / d as f32, decay);
    }
}

/// One row's momentum = grad / mean|grad| + decay · momentum.
#[inline(always)]
fn momentum_step(gr: &[f32], mr: &mut [f32], mean_abs: f32, decay: f32) {
    let inv = if mean_abs > 0.0 { 1.0 / mean_abs } else { 0.0 };
    for (m, g) in mr.iter_mut().zip(gr) {
        *m = g * inv + decay * *m;
    }
}

/// DI²-FGSM's input diversity for a flat vector: shrink to length `len` by linear interpolation
/// (align_corners = false) and zero-pad back to D at a random `offset`. Drawn per row.
struct Diversity {
    len: usize,
    offset: usize,
}

impl Diversity {
    fn draw(d: usize, cfg: &AttackConfig, rng: &mut Rng) -> Option<Diversity> {
        let low = ((d as f32) * cfg.resize_rate).floor() as usize;
        // The coin and the size are drawn every time, so the stream does not depend on outcomes.
        let coin = rng.uniform();
        let len = if low < d { rng.range(low.max(1), d) } else { d };
        let offset = if len < d { rng.range(0, d - len) } else { 0 };
        if coin < cfg.diversity_prob as f64 && len < d {
            Some(Diversity { len, offset })
        } else {
            None
        }
    }
}

/// The [`Taps`] of the lengths a block has drawn, at most [`TapsCache::MAX_BYTES`] of them (an
/// uploaded policy may have a huge observation; past the budget the cache starts over, so memory
/// stays O(d) while a rebuild costs O(d log d)).
#[derive(Default)]
struct TapsCache {
    entries: Vec<(usize, Taps)>,
    bytes: usize,
}

impl TapsCache {
    /// 1 MiB: every length of a D = 60 observation at resize_rate 0.5 takes ~50 kB.
    const MAX_BYTES: usize = 1 << 20;

    #[inline(always)]
    fn get(&mut self, len: usize, d: usize) -> &Taps {
        if let Some(i) = self.entries.iter().position(|(l, _)| *l == len) {
            return &self.entries[i].1;
        }
        let taps = Taps::new(len, d);
        let size = taps.bytes();
        if self.bytes + size > Self::MAX_BYTES {
            self.entries.clear();
            self.bytes = 0;
        }
        self.bytes += size;
        self.entries.push((len, taps));
        &self.entries.last().expect("just pushed").1
    }
}

/// The interpolation of one shrunk length, computed once per attack block instead of per row and
/// iteration (the float-to-index work and the transpose's scattered read-modify-writes were
/// most of DI²-FGSM's cost). The transpose is stored as a gather of the same number of terms
/// for every source index (no branch on how many it has): index i's contributions in the order
/// the scatter `out[i0] += (1-w)·g; out[i1] += w·g` (j ascending) adds them, then terms of a zero
/// slot (weight 0 times 0: adding +0 to a sum that started at +0 changes no bit), so the sums
/// round exactly as that scatter's would.
struct Taps {
    /// Per output position j: the two source indices and their weights.
    i0: Vec<usize>,
    i1: Vec<usize>,
    w0: Vec<f32>,
    w1: Vec<f32>,
    /// Terms per source index (the most any index has: 2 when shrinking).
    terms: usize,
    /// Term k of source index i: the position `from_j[i·terms + k]` in the shrunk row (`len`, the
    /// zero slot, for a term the index does not have) and its weight `from_w[i·terms + k]`.
    from_j: Vec<usize>,
    from_w: Vec<f32>,
}

impl Taps {
    fn new(len: usize, d: usize) -> Taps {
        let scale = d as f32 / len as f32;
        let (mut i0, mut i1, mut w0, mut w1) = (vec![], vec![], vec![], vec![]);
        // Each source index's contributions in the scatter's order (j ascending, i0 before i1).
        let mut per_source: Vec<Vec<(usize, f32)>> = vec![Vec::new(); d];
        for j in 0..len {
            let src = ((j as f32 + 0.5) * scale - 0.5).max(0.0);
            let a = (src.floor() as usize).min(d - 1);
            let b = (a + 1).min(d - 1);
            let w = src - a as f32;
            i0.push(a);
            i1.push(b);
            w0.push(1.0 - w);
            w1.push(w);
            per_source[a].push((j, 1.0 - w));
            per_source[b].push((j, w));
        }
        let terms = per_source.iter().map(Vec::len).max().unwrap_or(0);
        let (mut from_j, mut from_w) = (vec![len; terms * d], vec![0.0; terms * d]);
        for (i, contributions) in per_source.iter().enumerate() {
            for (k, &(j, w)) in contributions.iter().enumerate() {
                from_j[i * terms + k] = j;
                from_w[i * terms + k] = w;
            }
        }
        Taps { i0, i1, w0, w1, terms, from_j, from_w }
    }

    /// Heap bytes held.
    fn bytes(&self) -> usize {
        use std::mem::size_of;
        (self.i0.len() + self.i1.len() + self.from_j.len()) * size_of::<usize>()
            + (self.w0.len() + self.w1.len() + self.from_w.len()) * size_of::<f32>()
    }

    #[inline(always)]
    fn apply(&self, offset: usize, x: &[f32], out: &mut [f32]) {
        out.fill(0.0);
        let len = self.i0.len();
        // Every index is below x's length (`new` clamps them to d − 1); the `min` says so to
        // the compiler, which then gathers without a bounds check per element.
        let last = x.len() - 1;
        let taps = self.i0.iter().zip(&self.i1).zip(&self.w0).zip(&self.w1);
        for (o, (((&a, &b), &w0), &w1)) in out[offset..offset + len].iter_mut().zip(taps) {
            *o = w0 * x[a.min(last)] + w1 * x[b.min(last)];
        }
    }

    /// `out` = the transform's transpose applied to `g` (the chain rule back to the unshrunk row);
    /// `window` is scratch (the shrunk row and its zero slot).
    #[inline(always)]
    fn transpose(&self, offset: usize, g: &[f32], out: &mut [f32], window: &mut Vec<f32>) {
        let (len, d) = (self.i0.len(), out.len());
        window.clear();
        window.extend_from_slice(&g[offset..offset + len]);
        window.push(0.0);
        if self.terms == 0 {
            out.fill(0.0);
            return;
        }
        // Every position is at most `len` (the zero slot), which the `min` tells the compiler.
        let window = &window[..len + 1];
        if self.terms == 2 {
            // The shrinking transforms' case, with the general loop's operations (from zero,
            // the terms in order): as fixed pairs it vectorizes.
            let pairs = self.from_j.chunks_exact(2).zip(self.from_w.chunks_exact(2));
            for (o, (js, ws)) in out[..d].iter_mut().zip(pairs) {
                let mut sum = 0.0f32;
                sum += ws[0] * window[js[0].min(len)];
                sum += ws[1] * window[js[1].min(len)];
                *o = sum;
            }
            return;
        }
        let terms = self.from_j.chunks_exact(self.terms).zip(self.from_w.chunks_exact(self.terms));
        for (o, (js, ws)) in out[..d].iter_mut().zip(terms) {
            let mut sum = 0.0f32;
            for (&j, &w) in js.iter().zip(ws) {
                sum += w * window[j];
            }
            *o = sum;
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

#[cfg(test)]
mod tests {
    use super::{keep_rows, rows_to_leave, settled_end, update_momentum, Taps, TapsCache};

    /// A period-2 orbit a, b, a, b, … with NaN flags n_a, n_b, stepped `steps` times from a:
    /// the end and the count of NaN steps, step by step (the reference for `settled_end`).
    fn orbit_by_steps(steps: usize, nan_a: u32, nan_b: u32) -> (char, u32) {
        let (mut at, mut nans) = ('a', 0);
        for _ in 0..steps {
            nans += if at == 'a' { nan_a } else { nan_b };
            at = if at == 'a' { 'b' } else { 'a' };
        }
        (at, nans)
    }

    #[test]
    fn a_settled_row_ends_where_its_orbit_does() {
        // Settled after step t: x_{t+1} = x_{t-1} = a, x_t = b; step t's gradient (at b) had
        // flag n_t, step t−1's (at a) n_{t−1}. The remaining `left` steps start at a.
        for left in 0..9 {
            for (nan_a, nan_b) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let (ends_at_current, more) = settled_end(left, nan_a, nan_b);
                let (end, nans) = orbit_by_steps(left, nan_a, nan_b);
                assert_eq!((if ends_at_current { 'a' } else { 'b' }, more), (end, nans), "left {left}, flags {nan_a} {nan_b}");
            }
        }
    }

    #[test]
    fn settled_rows_leave_in_whole_tiles_and_only_when_it_pays() {
        assert_eq!(rows_to_leave(64, 8, 50), 6, "58 rows: nine 6-row tiles and a 4-row one");
        assert_eq!(rows_to_leave(64, 4, 50), 4, "60 rows: ten 6-row tiles");
        assert_eq!(rows_to_leave(64, 3, 50), 0, "61, 62 or 63 rows would leave 1-row tiles");
        assert_eq!(rows_to_leave(64, 6, 5), 0, "6 rows × 5 steps is less than a step of the block");
        assert_eq!(rows_to_leave(64, 64, 1), 64, "all settled: all go");
        assert_eq!(rows_to_leave(1, 1, 1), 1);
        assert_eq!(rows_to_leave(10, 0, 50), 0);
        for rows in 1..80 {
            for waiting in 0..=rows {
                let k = rows_to_leave(rows, waiting, 100);
                assert!(k <= waiting && (k == 0 || k == rows || matches!((rows - k) % 6, 0 | 4)), "{rows} rows, {waiting} waiting: {k}");
            }
        }
    }

    #[test]
    fn keep_rows_keeps_the_flagged_rows_in_order() {
        let mut v: Vec<u32> = (0..12).collect();
        keep_rows(&mut v, 3, &[false, true, false, true]);
        assert_eq!(v, vec![3, 4, 5, 9, 10, 11]);
        keep_rows(&mut v, 3, &[false, false]);
        assert!(v.is_empty());
    }

    /// The interpolation's transpose, written as the scatter it replaced (the reference).
    fn scatter_transpose(len: usize, d: usize, offset: usize, g: &[f32]) -> Vec<f32> {
        let scale = d as f32 / len as f32;
        let mut out = vec![0.0f32; d];
        for j in 0..len {
            let src = ((j as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(d - 1);
            let i1 = (i0 + 1).min(d - 1);
            let w = src - i0 as f32;
            out[i0] += (1.0 - w) * g[offset + j];
            out[i1] += w * g[offset + j];
        }
        out
    }

    #[test]
    fn diversity_taps_transpose_is_the_scatter_bit_for_bit_and_the_adjoint_of_apply() {
        let mut rng = crate::engine::Rng::new(11);
        for d in [2usize, 7, 28, 60, 76] {
            for len in (d / 2).max(1)..d {
                let taps = Taps::new(len, d);
                for offset in [0, (d - len) / 2, d - len] {
                    let x: Vec<f32> = (0..d).map(|_| rng.normal() as f32).collect();
                    let g: Vec<f32> = (0..d).map(|_| rng.normal() as f32).collect();
                    let mut back = vec![f32::NAN; d];
                    taps.transpose(offset, &g, &mut back, &mut Vec::new());
                    let want = scatter_transpose(len, d, offset, &g);
                    assert_eq!(
                        back.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                        want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                        "d {d} len {len} offset {offset}"
                    );
                    // <T x, g> = <x, Tᵀ g>, and T x is zero outside [offset, offset + len).
                    let mut tx = vec![f32::NAN; d];
                    taps.apply(offset, &x, &mut tx);
                    assert!(tx.iter().enumerate().all(|(i, v)| (offset..offset + len).contains(&i) || *v == 0.0));
                    let lhs: f64 = tx.iter().zip(&g).map(|(a, b)| *a as f64 * *b as f64).sum();
                    let rhs: f64 = x.iter().zip(&back).map(|(a, b)| *a as f64 * *b as f64).sum();
                    assert!((lhs - rhs).abs() <= 1e-5 * (1.0 + lhs.abs()), "d {d} len {len}: {lhs} vs {rhs}");
                }
            }
        }
    }

    /// The momentum of rows taken 8 at a time is each row's own, bit for bit: its sum of |g| in
    /// order from zero, then g / mean + decay · m (13 rows: a group of 8 and 5 alone; zero rows
    /// keep inv = 0).
    #[test]
    fn momentum_rows_side_by_side_are_each_rows_own() {
        let mut rng = crate::engine::Rng::new(3);
        for (rows, d) in [(13usize, 60usize), (8, 7), (3, 1), (17, 33)] {
            let mut grad: Vec<f32> = (0..rows * d).map(|_| rng.normal() as f32 * 1e-3).collect();
            grad[d..2 * d].fill(0.0);
            let momentum: Vec<f32> = (0..rows * d).map(|_| rng.normal() as f32).collect();
            let mut got = momentum.clone();
            update_momentum(&grad, &mut got, d, 0.9);
            let mut want = momentum.clone();
            for (gr, mr) in grad.chunks_exact(d).zip(want.chunks_exact_mut(d)) {
                let mut sum = 0.0f32;
                for g in gr {
                    sum += g.abs();
                }
                let mean = sum / d as f32;
                let inv = if mean > 0.0 { 1.0 / mean } else { 0.0 };
                for (m, g) in mr.iter_mut().zip(gr) {
                    *m = g * inv + 0.9 * *m;
                }
            }
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "rows {rows} d {d}");
        }
    }

    #[test]
    fn the_taps_cache_stays_within_its_budget_and_gives_the_taps_of_each_length() {
        // A wide observation: each length's taps are ~200 kB, so only a few fit.
        let d = 4000;
        let mut cache = TapsCache::default();
        let g: Vec<f32> = (0..d).map(|i| (i as f32 * 0.37).sin()).collect();
        for len in (d / 2..d).step_by(97).chain([d / 2, d - 1, d / 2]) {
            let (mut got, mut want) = (vec![0.0; d], vec![0.0; d]);
            cache.get(len, d).transpose(0, &g, &mut got, &mut Vec::new());
            Taps::new(len, d).transpose(0, &g, &mut want, &mut Vec::new());
            assert_eq!(got, want, "len {len}");
            let largest = Taps::new(d - 1, d).bytes();
            assert!(cache.bytes <= TapsCache::MAX_BYTES + largest, "{} bytes cached", cache.bytes);
            assert_eq!(cache.bytes, cache.entries.iter().map(|(_, t)| t.bytes()).sum::<usize>());
        }
        assert!(cache.entries.len() < 10, "{} lengths kept", cache.entries.len());
    }
}
