//! The policy as plain data (weights in f32, row-major), and the differentiable-policy trait that
//! the attacks run against.
//!
//! Two implementations of [`DifferentiablePolicy`] exist: [`crate::engine::FusedMlp`]
//! (hand-written forward and input vector-Jacobian product, the fast path) and
//! [`crate::engine::CandleMlp`] (candle autograd, the generic path). Tests cross-check them.

use crate::error::{Error, Result};
use serde::Serialize;

/// A Linear layer, `y = W x + b`, with `W` stored row-major as `out_dim × in_dim`.
#[derive(Clone, Debug, PartialEq)]
pub struct Dense {
    pub in_dim: usize,
    pub out_dim: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Dense {
    pub fn new(in_dim: usize, out_dim: usize, weight: Vec<f32>, bias: Vec<f32>) -> Result<Self> {
        if weight.len() != in_dim * out_dim || bias.len() != out_dim {
            return Err(Error::internal("Dense: weight/bias sizes do not match the dimensions"));
        }
        Ok(Dense { in_dim, out_dim, weight, bias })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Tanh,
    Relu,
}

impl Activation {
    pub fn name(self) -> &'static str {
        match self {
            Activation::Tanh => "tanh",
            Activation::Relu => "relu",
        }
    }
}

/// How a Gaussian policy's log standard deviation is produced.
#[derive(Clone, Debug, PartialEq)]
pub enum LogStd {
    /// One learned vector for every state (OmniSafe's TRPO actor, SB3 PPO).
    StateIndependent(Vec<f32>),
    /// A Linear head on the last hidden layer (SAC-style). Its output is clamped only where the
    /// file's library clamps it (`clamp`: SB3's and OmniSafe's SAC actors, or a native file's
    /// `log_std_clamp` metadata); the gradient is 0 outside the clamp.
    StateDependent { head: Dense, clamp: Option<LogStdClamp> },
}

/// The range a state-dependent log-std head's output is clamped to.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LogStdClamp {
    pub min: f32,
    pub max: f32,
}

impl LogStdClamp {
    /// SB3's and OmniSafe's SAC actors: `clamp(log_std, -20, 2)`.
    pub const SAC: LogStdClamp = LogStdClamp { min: LOG_STD_MIN, max: LOG_STD_MAX };

    pub fn apply(self, v: f32) -> f32 {
        v.clamp(self.min, self.max)
    }

    /// Whether the clamp passes the gradient at the head's output `v`.
    pub fn passes(self, v: f32) -> bool {
        (self.min..=self.max).contains(&v)
    }
}

/// The log standard deviations the engine represents: σ = e^{log σ} finite and normal in f32. A
/// state-dependent head without a clamp that gives a value outside at some observation makes that
/// request a 422 (naming the row), never a silent clamp.
pub const LOG_STD_REPRESENTABLE: (f32, f32) = (-87.0, 88.0);

/// Action distribution family and its post-processing.
#[derive(Clone, Debug, PartialEq)]
pub enum Head {
    Gaussian {
        log_std: LogStd,
        /// `a = tanh(u)` (then scaled into the bounds when they are given).
        squash: bool,
        /// Without squash the environment clips to these bounds; with squash tanh's (-1, 1) maps onto them.
        action_bounds: Option<(Vec<f32>, Vec<f32>)>,
    },
    /// The last mean layer gives the logits.
    Categorical,
}

/// `z = clamp((x - mean) / std, -clip, clip)`, applied inside the policy.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub clip: Option<f32>,
}

impl Normalizer {
    /// The one rule for a normalizer, whatever file it came from: every mean finite, every std
    /// finite and > 0, the clip (if any) finite and > 0.
    pub fn check(&self) -> Result<()> {
        if let Some((i, x)) = self.mean.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(Error::policy_format(format!("observation normalizer mean[{i}] is {x}; it must be finite in f32")));
        }
        if let Some((i, s)) = self.std.iter().enumerate().find(|(_, s)| !(s.is_finite() && **s > 0.0)) {
            return Err(Error::policy_format(format!("observation normalizer std[{i}] is {s}; it must be finite in f32 and > 0")));
        }
        if let Some(c) = self.clip {
            if !(c.is_finite() && c > 0.0) {
                return Err(Error::policy_format(format!("obs_clip is {c}; it must be finite and > 0 (no clip: leave it out, or +inf)")));
            }
        }
        Ok(())
    }
}

/// A normalizer clip as a file gives it (native `obs_clip` metadata, OmniSafe's `_clip` buffer,
/// SB3's `clip_obs`), read by one rule: +inf (or beyond f32) clips nothing and is no clip; NaN, 0
/// and negative values are refused by [`Normalizer::check`].
pub fn clip_from(value: f64) -> Option<f32> {
    if value == f64::INFINITY || (value.is_finite() && value > f32::MAX as f64) {
        None
    } else {
        Some(value as f32)
    }
}

/// The largest |output| of `layer` when every input lies in [−bound, bound] (None: unbounded).
fn output_bound(layer: &Dense, input: Option<f64>) -> Option<f64> {
    let b = input?;
    let rows = layer.weight.chunks(layer.in_dim.max(1));
    rows.zip(&layer.bias).map(|(w, bias)| w.iter().map(|x| (*x as f64).abs()).sum::<f64>() * b + (*bias as f64).abs()).reduce(f64::max)
}

/// Where a policy came from and what its file said about it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Provenance {
    /// `rlattack-safetensors`, `safetensors` (no metadata), `omnisafe-pt`, `sb3-pth` or `sb3-zip`.
    pub source_format: String,
    /// Where the activation came from: `recorded: ...` (the file says it), `assumed: ...` (the
    /// format does not record it and the library's default was taken), or `override: ...`.
    pub activation_source: String,
    /// Free-form metadata from the file (task, algorithm, steps, seed, ...).
    pub metadata: std::collections::BTreeMap<String, String>,
}

/// What the free-form metadata a policy keeps may hold (a file's own keys beyond the structural
/// ones): it is echoed in `GET /v1/policies/{id}` and `inspect`, so its size is bounded at load.
pub const MAX_METADATA_ENTRIES: usize = 64;
pub const MAX_METADATA_KEY_BYTES: usize = 128;
pub const MAX_METADATA_VALUE_BYTES: usize = 4096;
pub const MAX_METADATA_BYTES: usize = 16 << 10;

/// Bounds of a state-independent log-std (SB3's SAC clamps to the same range): outside it the
/// distribution is degenerate (std below 2e-9) or meaningless for a bounded action (std above 7.4),
/// and divergences overflow.
pub const LOG_STD_MIN: f32 = -20.0;
pub const LOG_STD_MAX: f32 = 2.0;

/// A complete MLP policy as plain data.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyModel {
    /// Mean network: Linear layers with `activation` between them (not after the last).
    pub layers: Vec<Dense>,
    pub activation: Activation,
    pub head: Head,
    pub normalizer: Option<Normalizer>,
    pub provenance: Provenance,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DistKind {
    Gaussian,
    Categorical,
}

impl PolicyModel {
    pub fn obs_dim(&self) -> usize {
        self.layers[0].in_dim
    }
    pub fn act_dim(&self) -> usize {
        self.layers.last().map(|l| l.out_dim).unwrap_or(0)
    }
    pub fn kind(&self) -> DistKind {
        match self.head {
            Head::Gaussian { .. } => DistKind::Gaussian,
            Head::Categorical => DistKind::Categorical,
        }
    }
    pub fn hidden_sizes(&self) -> Vec<usize> {
        self.layers[..self.layers.len() - 1].iter().map(|l| l.out_dim).collect()
    }
    pub fn squash(&self) -> bool {
        matches!(self.head, Head::Gaussian { squash: true, .. })
    }
    pub fn state_dependent_std(&self) -> bool {
        matches!(self.head, Head::Gaussian { log_std: LogStd::StateDependent { .. }, .. })
    }
    /// The clamp of a state-dependent log-std head, where it has one.
    pub fn log_std_clamp(&self) -> Option<LogStdClamp> {
        match &self.head {
            Head::Gaussian { log_std: LogStd::StateDependent { clamp, .. }, .. } => *clamp,
            _ => None,
        }
    }
    pub fn action_bounds(&self) -> Option<(&[f32], &[f32])> {
        match &self.head {
            Head::Gaussian { action_bounds: Some((lo, hi)), .. } => Some((lo, hi)),
            _ => None,
        }
    }

    /// Checks that the layer chain, heads and normalizer fit together; the message names the part.
    pub fn validate(&self) -> Result<()> {
        if self.layers.is_empty() {
            return Err(Error::policy_format("the mean network has no Linear layers"));
        }
        if let Some(i) = self.layers.iter().position(|l| l.in_dim == 0 || l.out_dim == 0) {
            return Err(Error::policy_format(format!("layer {i} has an empty dimension")));
        }
        for (i, pair) in self.layers.windows(2).enumerate() {
            if pair[0].out_dim != pair[1].in_dim {
                return Err(Error::policy_format(format!(
                    "layer {} has {} outputs but layer {} takes {} inputs",
                    i,
                    pair[0].out_dim,
                    i + 1,
                    pair[1].in_dim
                )));
            }
        }
        let act = self.act_dim();
        let last_hidden = self.layers.last().unwrap().in_dim;
        if let Head::Gaussian { log_std, action_bounds, .. } = &self.head {
            match log_std {
                LogStd::StateIndependent(v) if v.len() != act => {
                    return Err(Error::policy_format(format!("log_std has {} entries, expected {act}", v.len())))
                }
                LogStd::StateDependent { head: d, .. } if d.in_dim != last_hidden || d.out_dim != act => {
                    return Err(Error::policy_format(format!("log_std head is {}→{}, expected {last_hidden}→{act}", d.in_dim, d.out_dim)))
                }
                LogStd::StateDependent { clamp: Some(c), .. }
                    if !(c.min.is_finite()
                        && c.max.is_finite()
                        && c.min < c.max
                        && LOG_STD_REPRESENTABLE.0 <= c.min
                        && c.max <= LOG_STD_REPRESENTABLE.1) =>
                {
                    return Err(Error::policy_format(format!(
                        "log_std_clamp is [{}, {}]; it must be finite with min < max, within [{}, {}]",
                        c.min, c.max, LOG_STD_REPRESENTABLE.0, LOG_STD_REPRESENTABLE.1
                    )))
                }
                _ => {}
            }
            if let Some((lo, hi)) = action_bounds {
                if lo.len() != act || hi.len() != act {
                    return Err(Error::policy_format(format!("action bounds must have {act} entries")));
                }
                if lo.iter().zip(hi).any(|(l, h)| !(l.is_finite() && h.is_finite() && l < h)) {
                    return Err(Error::policy_format("action bounds must be finite with low < high"));
                }
                // A squashed action is low + (tanh(u) + 1)·(high − low)/2 in f32: the width must be
                // too. (Unsquashed bounds only clip; ±f32::MAX there stands for "no bound".)
                let squash = matches!(self.head, Head::Gaussian { squash: true, .. });
                if let Some(i) = lo.iter().zip(hi).position(|(l, h)| squash && !(h - l).is_finite()) {
                    return Err(Error::policy_format(format!(
                        "action bounds of dimension {i}: high − low = {} − ({}) overflows f32; the width of every bound must be finite",
                        hi[i], lo[i]
                    )));
                }
            }
        }
        if let Some(n) = &self.normalizer {
            let d = self.obs_dim();
            if n.mean.len() != d || n.std.len() != d {
                return Err(Error::policy_format(format!(
                    "observation normalizer has {} means and {} stds, expected {d}",
                    n.mean.len(),
                    n.std.len()
                )));
            }
            n.check()?;
        }
        for (i, l) in self.layers.iter().enumerate() {
            if let Some(v) = l.weight.iter().chain(&l.bias).find(|v| !v.is_finite()) {
                return Err(Error::policy_format(format!("the mean network's layer {i} holds a non-finite parameter ({v})")));
            }
        }
        if let Head::Gaussian { log_std, .. } = &self.head {
            match log_std {
                LogStd::StateIndependent(v) => {
                    if let Some(x) = v.iter().find(|x| !(LOG_STD_MIN..=LOG_STD_MAX).contains(*x)) {
                        return Err(Error::policy_format(format!(
                            "log_std holds {x}; it must be finite and within [{LOG_STD_MIN}, {LOG_STD_MAX}] (std from 2e-9 to 7.4)"
                        )));
                    }
                }
                LogStd::StateDependent { head: d, .. } => {
                    if let Some(x) = d.weight.iter().chain(&d.bias).find(|x| !x.is_finite()) {
                        return Err(Error::policy_format(format!("the log_std head holds a non-finite parameter ({x})")));
                    }
                }
            }
        }
        self.check_output_range()
    }

    /// The metadata bounds ([`MAX_METADATA_ENTRIES`] and the others) on what a file brought, a 413
    /// naming `metadata` (keys the engine adds later, `normalizer_source`, are its own).
    pub fn check_metadata(&self) -> Result<()> {
        let m = &self.provenance.metadata;
        let over = |message: String| Err(Error::LimitExceeded { field: "metadata".into(), message });
        if m.len() > MAX_METADATA_ENTRIES {
            return over(format!("the file's metadata has {} keys; a policy keeps at most {MAX_METADATA_ENTRIES}", m.len()));
        }
        let mut total = 0;
        for (k, v) in m {
            let shown: String = k.chars().take(64).collect();
            if k.len() > MAX_METADATA_KEY_BYTES {
                return over(format!("metadata key `{shown}` is {} bytes; at most {MAX_METADATA_KEY_BYTES}", k.len()));
            }
            if v.len() > MAX_METADATA_VALUE_BYTES {
                return over(format!("metadata `{shown}` is {} bytes; a value holds at most {MAX_METADATA_VALUE_BYTES}", v.len()));
            }
            total += k.len() + v.len();
        }
        if total > MAX_METADATA_BYTES {
            return over(format!("the file's metadata is {total} bytes; a policy keeps at most {MAX_METADATA_BYTES}"));
        }
        Ok(())
    }

    /// Refuses a network that can leave f32's range for inputs in range: the bound of a layer's
    /// output given a bounded input (the normalizer's clip for the first layer, tanh's ±1 for the
    /// others) must be finite in f32. A relu output is left unbounded (its worst case compounds
    /// over the layers and would refuse deep networks that never get near it), as is an unclipped
    /// input: what stays open is checked per request instead.
    fn check_output_range(&self) -> Result<()> {
        let mut bound: Option<f64> = self.normalizer.as_ref().and_then(|n| n.clip).map(f64::from);
        let mut hidden_last = bound;
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            if i + 1 == n {
                hidden_last = bound;
            }
            let out = output_bound(l, bound);
            if let Some(b) = out.filter(|b| *b > f32::MAX as f64) {
                return Err(Error::policy_format(format!(
                    "the mean network's layer {i} can reach {b:.3e} for inputs in range (its weights are too large for f32, whose limit is 3.4e38)"
                )));
            }
            bound = if i + 1 == n {
                out
            } else {
                match self.activation {
                    Activation::Tanh => Some(1.0),
                    Activation::Relu => None,
                }
            };
        }
        if let Head::Gaussian { log_std: LogStd::StateDependent { head, .. }, .. } = &self.head {
            if let Some(b) = output_bound(head, hidden_last).filter(|b| *b > f32::MAX as f64) {
                return Err(Error::policy_format(format!("the log_std head can reach {b:.3e} for inputs in range, beyond f32's 3.4e38")));
            }
        }
        Ok(())
    }

    /// Per-dimension observation scale of the normalized budget space (the normalizer's std, or 1).
    pub fn obs_scale(&self) -> Vec<f32> {
        match &self.normalizer {
            Some(n) => n.std.clone(),
            None => vec![1.0; self.obs_dim()],
        }
    }

    /// Half-widths of the squashed action range (None when the policy is not squashed).
    pub fn squash_half_widths(&self) -> Option<Vec<f32>> {
        if !self.squash() {
            return None;
        }
        Some(match self.action_bounds() {
            Some((lo, hi)) => lo.iter().zip(hi).map(|(l, h)| 0.5 * (h - l)).collect(),
            None => vec![1.0; self.act_dim()],
        })
    }

    /// The deterministic action for row `r` of distribution parameters: the mean mapped into the
    /// action space (squashed and scaled, or clipped), or the most probable discrete action's index.
    pub fn deterministic_action(&self, dist: &DistBatch, r: usize) -> Vec<f32> {
        let out = dist.row_primary(r);
        match &self.head {
            Head::Categorical => vec![super::math::argmax(out) as f32],
            Head::Gaussian { .. } => (0..out.len()).map(|i| self.to_action(i, out[i])).collect(),
        }
    }

    /// The action the environment receives for the pre-squash value `u` of dimension `dim`
    /// ([`map_action`] with this policy's head).
    pub fn to_action(&self, dim: usize, u: f32) -> f32 {
        map_action(self.squash(), self.action_bounds(), dim, u)
    }

    /// Maps a pre-squash value through the squash, and its derivative: unsquashed policies pass
    /// `u` through (their bounds clamp the action, which the attack does not differentiate).
    pub fn action_of(&self, dim: usize, u: f32) -> (f32, f32) {
        if !self.squash() {
            return (u, 1.0);
        }
        let t = u.tanh();
        let d = 1.0 - t * t;
        match self.action_bounds() {
            Some((lo, hi)) => (self.to_action(dim, u), d * (0.5 * (hi[dim] - lo[dim]))),
            None => (self.to_action(dim, u), d),
        }
    }
}

/// The raw output → action mapping, written once: a squashed policy's tanh (scaled into the
/// bounds when it has some), or an unsquashed policy's value clamped into its bounds. Diagnostics,
/// `/v1/act` and the racecar client (which knows a served policy only by its squash and bounds)
/// all map through it.
pub fn map_action(squash: bool, bounds: Option<(&[f32], &[f32])>, dim: usize, u: f32) -> f32 {
    match (squash, bounds) {
        (true, Some((lo, hi))) => {
            let half = 0.5 * (hi[dim] - lo[dim]);
            lo[dim] + (u.tanh() + 1.0) * half
        }
        (true, None) => u.tanh(),
        (false, Some((lo, hi))) => u.clamp(lo[dim], hi[dim]),
        (false, None) => u,
    }
}

/// The distribution parameters a policy produced for a batch of rows.
///
/// Gaussian: `primary` is the mean (pre-squash), `log_std` the log standard deviation, both
/// `rows × act_dim`. Categorical: `primary` holds the logits and `log_std` is empty.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DistBatch {
    pub rows: usize,
    pub act_dim: usize,
    pub primary: Vec<f32>,
    pub log_std: Vec<f32>,
}

/// Keeps the rows of `v` (rows of `width`) whose `keep` is set, in order, moved down in place.
pub(crate) fn keep_rows<T: Copy>(v: &mut Vec<T>, width: usize, keep: &[bool]) {
    let mut to = 0;
    for (r, _) in keep.iter().enumerate().filter(|(_, k)| **k) {
        v.copy_within(r * width..(r + 1) * width, to * width);
        to += 1;
    }
    v.truncate(to * width);
}

impl DistBatch {
    /// No rows yet, of a policy with `act_dim` outputs (to append blocks of rows to).
    pub fn empty(act_dim: usize) -> DistBatch {
        DistBatch { rows: 0, act_dim, primary: Vec::new(), log_std: Vec::new() }
    }
    pub fn zeros_like(other: &DistBatch) -> DistBatch {
        DistBatch { rows: other.rows, act_dim: other.act_dim, primary: vec![0.0; other.primary.len()], log_std: vec![0.0; other.log_std.len()] }
    }
    /// Zeros of `rows × act_dim` (and as many log-stds when `with_log_std`), in the buffers this
    /// one already has: no allocation once they are large enough.
    pub fn reset_zeros(&mut self, rows: usize, act_dim: usize, with_log_std: bool) {
        (self.rows, self.act_dim) = (rows, act_dim);
        self.primary.clear();
        self.primary.resize(rows * act_dim, 0.0);
        self.log_std.clear();
        self.log_std.resize(if with_log_std { rows * act_dim } else { 0 }, 0.0);
    }
    /// Keeps the rows whose `keep` is set, in order.
    pub fn retain_rows(&mut self, keep: &[bool]) {
        keep_rows(&mut self.primary, self.act_dim, keep);
        if !self.log_std.is_empty() {
            keep_rows(&mut self.log_std, self.act_dim, keep);
        }
        self.rows = keep.iter().filter(|k| **k).count();
    }
    pub fn row_primary(&self, r: usize) -> &[f32] {
        &self.primary[r * self.act_dim..(r + 1) * self.act_dim]
    }
    pub fn row_log_std(&self, r: usize) -> &[f32] {
        if self.log_std.is_empty() {
            &[]
        } else {
            &self.log_std[r * self.act_dim..(r + 1) * self.act_dim]
        }
    }

    /// Every row's outputs must be ones the engine can answer with: finite means or logits, and
    /// log-stds in [`LOG_STD_REPRESENTABLE`]. Otherwise a 422 names the row (`{field}[r]`): a
    /// finite input that takes the policy out of f32's range is the request's problem, and an
    /// answer with `null`s would be silent.
    pub fn check_representable(&self, field: &str, what: &str) -> Result<()> {
        let (lo, hi) = LOG_STD_REPRESENTABLE;
        for r in 0..self.rows {
            if let Some(v) = self.row_primary(r).iter().find(|v| !v.is_finite()) {
                return Err(Error::invalid(
                    format!("{field}[{r}]"),
                    format!("the policy's output {what} is {v}: these values take it beyond f32's range"),
                ));
            }
            if let Some(v) = self.row_log_std(r).iter().find(|v| !(lo..=hi).contains(*v)) {
                return Err(Error::invalid(
                    format!("{field}[{r}]"),
                    format!("the policy's log-std {what} is {v}, outside the [{lo}, {hi}] the engine represents (its head has no clamp)"),
                ));
            }
        }
        Ok(())
    }
}

/// A policy whose input gradient can be taken: a forward pass and an input vector-Jacobian product.
pub trait DifferentiablePolicy: Send + Sync {
    fn model(&self) -> &PolicyModel;

    /// Distribution parameters at `obs` (`rows × obs_dim`, row-major).
    fn forward(&self, obs: &[f32], rows: usize) -> Result<DistBatch>;

    /// Runs the forward pass at `obs`, asks `upstream` for dLoss/d(parameters) given the outputs, and
    /// writes dLoss/d(obs) into `grad_obs`. Returns the forward outputs.
    fn forward_vjp(&self, obs: &[f32], rows: usize, upstream: &mut dyn FnMut(&DistBatch, &mut DistBatch), grad_obs: &mut [f32]) -> Result<DistBatch>;

    /// [`Self::forward_vjp`] with the forward outputs and the upstream gradient in `bufs`, which
    /// the caller keeps across calls (an attack's iterations), so that a pass need not allocate.
    fn forward_vjp_reusing(
        &self,
        obs: &[f32],
        rows: usize,
        upstream: &mut dyn FnMut(&DistBatch, &mut DistBatch),
        grad_obs: &mut [f32],
        bufs: &mut VjpBuffers,
    ) -> Result<()> {
        bufs.outputs = self.forward_vjp(obs, rows, upstream, grad_obs)?;
        Ok(())
    }

    /// [`Self::forward`] over blocks of [`FORWARD_BLOCK_ROWS`] rows, checking `cancel` before each:
    /// a large batch then needs one block's scratch memory, and a deadline or a client that
    /// left stops it within one block. Rows are independent, so the answer is the same bytes.
    fn forward_blocks(&self, obs: &[f32], rows: usize, cancel: &(dyn Fn() -> bool + Sync)) -> Result<DistBatch> {
        let d = self.model().obs_dim();
        let mut out = DistBatch { rows, act_dim: self.model().act_dim(), primary: Vec::new(), log_std: Vec::new() };
        for start in (0..rows).step_by(FORWARD_BLOCK_ROWS) {
            if cancel() {
                return Err(Error::Cancelled { message: "the request was cancelled".into() });
            }
            let end = (start + FORWARD_BLOCK_ROWS).min(rows);
            let block = self.forward(&obs[start * d..end * d], end - start)?;
            out.primary.extend_from_slice(&block.primary);
            out.log_std.extend_from_slice(&block.log_std);
        }
        Ok(out)
    }
}

/// What [`DifferentiablePolicy::forward_vjp_reusing`] writes: the forward outputs, and the
/// upstream gradient `upstream` filled in.
#[derive(Debug, Default)]
pub struct VjpBuffers {
    pub outputs: DistBatch,
    pub upstream: DistBatch,
}

/// Rows per block of [`DifferentiablePolicy::forward_blocks`].
pub const FORWARD_BLOCK_ROWS: usize = 64;
