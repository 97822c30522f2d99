//! The fast path: an MLP forward pass and input vector-Jacobian product written out by hand.
//!
//! candle's autograd pays per-op allocation, graph and threading costs that dominate on matrices
//! this small (60→64→64→2), and it always computes the weight gradients an attack throws away.
//! Here every layer is one padded, register-tiled matrix product (`y += x · M`), the activations
//! are kept for the backward pass, and the whole pass is compiled three times (AVX-512, AVX2+FMA,
//! portable) and picked at run time. Each row is computed by the same sequence of operations
//! whatever the batch size or the row's position, so a row attacked in a batch gives the same
//! bytes as that row attacked alone. Tests compare this path with candle autograd and with
//! finite differences.

use super::model::{Activation, DifferentiablePolicy, DistBatch, Head, LogStd, Normalizer, PolicyModel, VjpBuffers};
use crate::error::{Error, Result};
#[cfg(target_arch = "x86_64")]
use avx2::{dot_rows_avx2, output_backward_avx2, tanh_slice_avx2, tile_avx2};
#[cfg(target_arch = "x86_64")]
use avx512::{dot_rows_avx512, output_backward_avx512, tanh_slice_avx512, tile_avx512};
use std::cell::RefCell;
use std::ops::Range;
use tanh::tanh_f32;
use tile::{tile, Derivative, Init, Tile, AVX2, AVX512, LANES, NARROW_OUTPUTS, PORTABLE, ROWS, WIDE_ROWS};

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod tanh;
mod tile;

fn pad(n: usize) -> usize {
    n.div_ceil(LANES) * LANES
}

/// One layer, stored twice: transposed for the forward product and as-is for the backward one.
struct PaddedLayer {
    in_dim: usize,
    out_dim: usize,
    in_pad: usize,
    out_pad: usize,
    /// `in_pad × out_pad`: forward `y[b] += x[b] · wt`.
    wt: Vec<f32>,
    /// `out_pad × in_pad`: backward `g_in[b] += g_out[b] · w`.
    w: Vec<f32>,
    bias: Vec<f32>,
}

impl PaddedLayer {
    fn new(d: &super::model::Dense) -> Self {
        let (in_pad, out_pad) = (pad(d.in_dim), pad(d.out_dim));
        let mut wt = vec![0.0; in_pad * out_pad];
        let mut w = vec![0.0; out_pad * in_pad];
        for o in 0..d.out_dim {
            for i in 0..d.in_dim {
                let v = d.weight[o * d.in_dim + i];
                wt[i * out_pad + o] = v;
                w[o * in_pad + i] = v;
            }
        }
        let mut bias = vec![0.0; out_pad];
        bias[..d.out_dim].copy_from_slice(&d.bias);
        PaddedLayer { in_dim: d.in_dim, out_dim: d.out_dim, in_pad, out_pad, wt, w, bias }
    }
}

/// A [`PolicyModel`] prepared for the fused kernels.
pub struct FusedMlp {
    model: PolicyModel,
    layers: Vec<PaddedLayer>,
    std_head: Option<PaddedLayer>,
    fixed_log_std: Vec<f32>,
    /// Normalizer as `(mean, 1/std, clip)`; identity when absent.
    norm_mean: Vec<f32>,
    norm_inv_std: Vec<f32>,
    norm_clip: f32,
    relu: bool,
    isa: Isa,
    layout: Layout,
}

/// The normalizer as `(mean, 1/std, clip)`; identity when absent.
fn normalizer_parts(model: &PolicyModel) -> (Vec<f32>, Vec<f32>, f32) {
    let d = model.obs_dim();
    match &model.normalizer {
        Some(n) => (n.mean.clone(), n.std.iter().map(|s| 1.0 / s).collect(), n.clip.unwrap_or(f32::INFINITY)),
        None => (vec![0.0; d], vec![1.0; d], f32::INFINITY),
    }
}

/// Scratch a thread keeps between calls (4 MiB): enough for the attack's 64-row blocks of any
/// policy up to ~8000 units of total padded width; larger calls allocate and free their own.
const SCRATCH_KEEP_FLOATS: usize = 1 << 20;

thread_local! {
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

impl FusedMlp {
    /// Prepared for [`Isa::selected`], the best variant this CPU has.
    pub fn new(model: PolicyModel) -> Result<Self> {
        Self::with_isa(model, Isa::selected())
    }

    /// Prepared for the kernels of `isa`; refused when this CPU lacks its features.
    pub fn with_isa(model: PolicyModel, isa: Isa) -> Result<Self> {
        if !isa.supported() {
            return Err(Error::invalid("isa", format!("this CPU cannot run the {} kernels", isa.name())));
        }
        model.validate()?;
        let layers: Vec<PaddedLayer> = model.layers.iter().map(PaddedLayer::new).collect();
        let (std_head, fixed_log_std) = match &model.head {
            Head::Gaussian { log_std: LogStd::StateDependent { head: d, .. }, .. } => (Some(PaddedLayer::new(d)), vec![]),
            Head::Gaussian { log_std: LogStd::StateIndependent(v), .. } => (None, v.clone()),
            Head::Categorical => (None, vec![]),
        };
        let (norm_mean, norm_inv_std, norm_clip) = normalizer_parts(&model);
        let relu = model.activation == Activation::Relu;
        let layout = Layout::new(&layers);
        Ok(FusedMlp { model, layers, std_head, fixed_log_std, norm_mean, norm_inv_std, norm_clip, relu, isa, layout })
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Swaps the observation normalizer (the caller validates it).
    pub(crate) fn set_normalizer(&mut self, normalizer: Option<Normalizer>) {
        self.model.normalizer = normalizer;
        (self.norm_mean, self.norm_inv_std, self.norm_clip) = normalizer_parts(&self.model);
    }

    /// Floats of scratch one call needs for `rows` rows (see [`Layout`]).
    fn scratch_len(&self, rows: usize) -> usize {
        (self.layout.per_row + 64) * rows
    }

    fn run(&self, obs: &[f32], rows: usize, vjp: Vjp<'_>, bufs: &mut VjpBuffers) -> Result<()> {
        let d = self.model.obs_dim();
        if obs.len() != rows * d {
            return Err(Error::internal(format!("fused forward: {} values for {rows} rows of {d}", obs.len())));
        }
        let need = self.scratch_len(rows);
        if need > SCRATCH_KEEP_FLOATS {
            // Too large to keep per thread: this call's own buffer, freed when it returns.
            let mut buf = vec![0.0f32; need];
            dispatch(self, obs, rows, &mut buf, vjp, bufs);
            return Ok(());
        }
        SCRATCH.with(|cell| {
            let mut buf = cell.borrow_mut();
            if buf.len() < need {
                buf.resize(need, 0.0);
            }
            dispatch(self, obs, rows, &mut buf[..need], vjp, bufs)
        });
        Ok(())
    }
}

/// Where each buffer of a pass lies in its scratch, in floats per row (a buffer of `w` floats per
/// row at `o` is `scratch[rows·o .. rows·(o + w)]`): the normalized input and its derivative
/// factor, then each layer's output and its gradient, then the log-std head's output/gradient.
struct Layout {
    /// Per layer: where its output lies; its gradient follows at `+ out_pad`.
    act: Vec<usize>,
    log_std: usize,
    per_row: usize,
}

impl Layout {
    fn new(layers: &[PaddedLayer]) -> Layout {
        let mut at = 2 * layers[0].in_pad; // z0 and dz0
        let act = layers
            .iter()
            .map(|l| {
                let o = at;
                at += 2 * l.out_pad;
                o
            })
            .collect();
        let last = layers.last().map_or(0, |l| l.out_pad);
        Layout { act, log_std: at, per_row: at + last }
    }
}

/// `dst = src` for the few values of a row of actions: element moves where a `copy_from_slice`
/// would call `memcpy` (which cost more than the copy, twice per row and pass).
#[inline(always)]
fn copy_short(dst: &mut [f32], src: &[f32]) {
    match (dst, src) {
        ([d0], [s0]) => *d0 = *s0,
        ([d0, d1], [s0, s1]) => (*d0, *d1) = (*s0, *s1),
        ([d0, d1, d2], [s0, s1, s2]) => (*d0, *d1, *d2) = (*s0, *s1, *s2),
        ([d0, d1, d2, d3], [s0, s1, s2, s3]) => (*d0, *d1, *d2, *d3) = (*s0, *s1, *s2, *s3),
        (dst, src) => dst.copy_from_slice(src),
    }
}

/// A layer's input and its row stride, and `buf[write]`: the output of the layer before
/// (`prev`: its range and stride), or for the first layer `outside` (the observations with their
/// stride), else `buf[z0]` of stride `p0`.
fn read_input<'a>(
    buf: &'a mut [f32],
    prev: Option<(Range<usize>, usize)>,
    outside: Option<(&'a [f32], usize)>,
    z0: Range<usize>,
    p0: usize,
    write: Range<usize>,
) -> (&'a [f32], usize, &'a mut [f32]) {
    let (read, xs) = match (prev, outside) {
        (Some(prev), _) => prev,
        (None, Some((x, xs))) => return (x, xs, &mut buf[write]),
        (None, None) => (z0, p0),
    };
    let (x, out) = read_write(buf, read, write);
    (x, xs, out)
}

/// `buf[r1]` and `buf[r2]` to read and `buf[write]` to write: each read range must not overlap
/// the written one.
fn reads_and_write(buf: &mut [f32], r1: Range<usize>, r2: Range<usize>, write: Range<usize>) -> (&[f32], &[f32], &mut [f32]) {
    let (before, rest) = buf.split_at_mut(write.start);
    let (out, after) = rest.split_at_mut(write.end - write.start);
    let (before, after): (&[f32], &[f32]) = (before, after);
    let read = |r: Range<usize>| -> &[f32] {
        if r.end <= write.start {
            &before[r]
        } else {
            assert!(r.start >= write.end, "overlapping scratch ranges");
            &after[r.start - write.end..r.end - write.end]
        }
    };
    (read(r1), read(r2), out)
}

/// `buf[read]` to read and `buf[write]` to write: two ranges that must not overlap.
fn read_write(buf: &mut [f32], read: Range<usize>, write: Range<usize>) -> (&[f32], &mut [f32]) {
    if read.end <= write.start {
        let (lo, hi) = buf.split_at_mut(write.start);
        (&lo[read], &mut hi[..write.end - write.start])
    } else {
        assert!(write.end <= read.start, "overlapping scratch ranges");
        let (lo, hi) = buf.split_at_mut(read.start);
        (&hi[..read.end - read.start], &mut lo[write])
    }
}

impl DifferentiablePolicy for FusedMlp {
    fn model(&self) -> &PolicyModel {
        &self.model
    }

    fn forward(&self, obs: &[f32], rows: usize) -> Result<DistBatch> {
        let mut bufs = VjpBuffers::default();
        self.run(obs, rows, None, &mut bufs)?;
        Ok(bufs.outputs)
    }

    fn forward_vjp(&self, obs: &[f32], rows: usize, upstream: &mut dyn FnMut(&DistBatch, &mut DistBatch), grad_obs: &mut [f32]) -> Result<DistBatch> {
        let mut bufs = VjpBuffers::default();
        self.forward_vjp_reusing(obs, rows, upstream, grad_obs, &mut bufs)?;
        Ok(bufs.outputs)
    }

    fn forward_vjp_reusing(
        &self,
        obs: &[f32],
        rows: usize,
        upstream: &mut dyn FnMut(&DistBatch, &mut DistBatch),
        grad_obs: &mut [f32],
        bufs: &mut VjpBuffers,
    ) -> Result<()> {
        if grad_obs.len() != obs.len() {
            return Err(Error::internal("fused vjp: gradient buffer has the wrong size"));
        }
        self.run(obs, rows, Some((upstream, grad_obs)), bufs)
    }
}

/// Which compiled variant of the kernels runs: a parameter of each [`FusedMlp`], fixed when it is
/// built, so every variant this CPU supports can be built and tested side by side.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Portable,
}

impl Isa {
    pub const ALL: [Isa; 3] = [Isa::Avx512, Isa::Avx2, Isa::Portable];

    /// Whether this CPU can run the variant.
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        let (avx512, avx2) = {
            let avx2 = std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
            (avx2 && std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vl"), avx2)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let (avx512, avx2) = (false, false);
        match self {
            Isa::Avx512 => avx512,
            Isa::Avx2 => avx2,
            Isa::Portable => true,
        }
    }

    /// The best variant this CPU supports, or the one `RLATTACK_ISA` (avx512, avx2, portable)
    /// names when the CPU has it: the default of [`FusedMlp::new`], read once per process (for
    /// benchmarks and for running the whole test suite on each variant).
    pub fn selected() -> Isa {
        static CHOICE: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *CHOICE.get_or_init(|| {
            let wanted = match std::env::var("RLATTACK_ISA").ok().as_deref() {
                Some("portable") => Some(Isa::Portable),
                Some("avx2") => Some(Isa::Avx2),
                Some("avx512") => Some(Isa::Avx512),
                _ => None,
            };
            wanted.filter(|isa| isa.supported()).unwrap_or_else(|| Isa::ALL.into_iter().find(|isa| isa.supported()).unwrap_or(Isa::Portable))
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }
}

type Vjp<'a> = Option<(&'a mut (dyn FnMut(&DistBatch, &mut DistBatch) + 'a), &'a mut [f32])>;

fn dispatch(p: &FusedMlp, obs: &[f32], rows: usize, scratch: &mut [f32], vjp: Vjp<'_>, bufs: &mut VjpBuffers) {
    match p.isa {
        // SAFETY: `FusedMlp::with_isa` only keeps a variant whose features this CPU has.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { pass_avx512(p, obs, rows, scratch, vjp, bufs) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { pass_avx2(p, obs, rows, scratch, vjp, bufs) },
        _ => pass::<PORTABLE>(p, obs, rows, scratch, vjp, bufs),
    }
}

/// # Safety
/// The CPU must support AVX-512F/VL, AVX2 and FMA ([`Isa::supported`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn pass_avx512(p: &FusedMlp, obs: &[f32], rows: usize, scratch: &mut [f32], vjp: Vjp<'_>, bufs: &mut VjpBuffers) {
    pass::<AVX512>(p, obs, rows, scratch, vjp, bufs)
}

/// # Safety
/// The CPU must support AVX2 and FMA ([`Isa::supported`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pass_avx2(p: &FusedMlp, obs: &[f32], rows: usize, scratch: &mut [f32], vjp: Vjp<'_>, bufs: &mut VjpBuffers) {
    pass::<AVX2>(p, obs, rows, scratch, vjp, bufs)
}

/// One tile of width `W` = 16·`NV`: the intrinsics of the pass's ISA, else the generic tile;
/// with `TANH` the tile's outputs then go through tanh (in registers on AVX2), with `t.times`
/// they are multiplied by the derivative (in registers on AVX-512 and in the generic tile).
#[inline(always)]
fn tile_of_width<const W: usize, const NV: usize, const R: usize, const V: u8, const TANH: bool>(t: &Tile<'_>, y: &mut [f32]) {
    match V {
        #[cfg(target_arch = "x86_64")]
        AVX2 => {
            // SAFETY: V is AVX2 only inside `pass_avx2` (and in tests that check the CPU first);
            // bounds are asserted inside.
            unsafe { tile_avx2::<R, NV, TANH>(t, y) };
            if let Some(d) = t.times {
                for r in 0..R {
                    let at = r * t.n + t.col;
                    d.apply(at, &mut y[at..at + W]);
                }
            }
            return;
        }
        #[cfg(target_arch = "x86_64")]
        AVX512 => {
            // SAFETY: V is AVX512 only inside `pass_avx512` (and in tests that check the CPU
            // first); bounds are asserted inside.
            unsafe { tile_avx512::<R, NV, TANH>(t, y) };
            return;
        }
        _ => tile::<W, R, V>(t, y),
    }
    if TANH {
        for r in 0..R {
            tanh_slice::<V>(&mut y[r * t.n + t.col..r * t.n + t.col + W]);
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tile_cols<const R: usize, const V: u8, const TANH: bool>(
    x: &[f32],
    xs: usize,
    k: usize,
    m: &[f32],
    n: usize,
    cols: Range<usize>,
    y: &mut [f32],
    init: Init<'_>,
    times: Option<Derivative<'_>>,
) {
    let tile_at = |col| Tile { x, xs, k, m, n, col, init, times };
    let mut col = cols.start;
    while col < cols.end {
        match (cols.end - col).min(64) {
            64 => tile_of_width::<64, 4, R, V, TANH>(&tile_at(col), y),
            48 => tile_of_width::<48, 3, R, V, TANH>(&tile_at(col), y),
            32 => tile_of_width::<32, 2, R, V, TANH>(&tile_at(col), y),
            16 => tile_of_width::<16, 1, R, V, TANH>(&tile_at(col), y),
            _ => unreachable!("padded widths are multiples of 16"),
        }
        col += 64;
    }
}

/// From this many rows the AVX2 products walk the 16-column panels of `m` outermost, every row
/// tile through one panel before the next: the panel (k × 16 floats, 4 KiB at k = 64) stays in
/// L1 while the rows stream past it, where row tiles outermost read the whole matrix (16 KiB)
/// once per tile beside the rows' inputs and outputs. Measured ×1.06–1.07 at batch 64–4096
/// (DAPGD, paper shape, AVX2 Zen 3; 32-column panels ×1.04). Each output's sum is unchanged.
const PANEL_ORDER_ROWS: usize = 12;

/// `y[b] = init + x[b] · m` for every row, then tanh of it with `TANH`, or times the derivative
/// `times` (laid out as `y`); `m` is `k × n` with row stride `n` (a multiple of 16).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn matmul<const V: u8, const TANH: bool>(
    x: &[f32],
    xs: usize,
    k: usize,
    rows: usize,
    m: &[f32],
    n: usize,
    y: &mut [f32],
    init: Init<'_>,
    times: Option<Derivative<'_>>,
) {
    debug_assert!(n.is_multiple_of(LANES), "padded widths are multiples of 16");
    if V == AVX2 && rows >= PANEL_ORDER_ROWS {
        // The rows left over by the multi-row tiles go after the panels, each across the whole
        // width: inside a 16-column panel a one-row tile has 2 FMA chains, which wait on the
        // FMA's latency (×4 the time a row takes in a 6-row tile); across 64 columns it has 8.
        let tiled = rows_in_multi_row_tiles::<V>(rows);
        for col in (0..n).step_by(LANES) {
            row_tiles::<V, TANH>(x, xs, k, tiled, m, n, col..col + LANES, y, init, times);
        }
        if tiled < rows {
            let times = times.map(|d| d.rows_from(tiled, n));
            row_tiles::<V, TANH>(&x[tiled * xs..], xs, k, rows - tiled, m, n, 0..n, &mut y[tiled * n..], init, times);
        }
    } else {
        row_tiles::<V, TANH>(x, xs, k, rows, m, n, 0..n, y, init, times);
    }
}

/// How many of `rows` [`row_tiles`] gives to its multi-row tiles (the rest go one by one).
fn rows_in_multi_row_tiles<const V: u8>(rows: usize) -> usize {
    let wide = if V != PORTABLE { rows / WIDE_ROWS * WIDE_ROWS } else { 0 };
    wide + (rows - wide) / ROWS * ROWS
}

/// Columns `cols` of [`matmul`]'s product, row tile after row tile.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn row_tiles<const V: u8, const TANH: bool>(
    x: &[f32],
    xs: usize,
    k: usize,
    rows: usize,
    m: &[f32],
    n: usize,
    cols: Range<usize>,
    y: &mut [f32],
    init: Init<'_>,
    times: Option<Derivative<'_>>,
) {
    let mut r = 0;
    let from = |r: usize| times.map(|d| d.rows_from(r, n));
    // Every row gets the same operations in the same order in each tile shape, so which tile a
    // row falls in changes no result.
    if V != PORTABLE {
        while r + WIDE_ROWS <= rows {
            tile_cols::<WIDE_ROWS, V, TANH>(&x[r * xs..], xs, k, m, n, cols.clone(), &mut y[r * n..], init, from(r));
            r += WIDE_ROWS;
        }
    }
    while r + ROWS <= rows {
        tile_cols::<ROWS, V, TANH>(&x[r * xs..], xs, k, m, n, cols.clone(), &mut y[r * n..], init, from(r));
        r += ROWS;
    }
    while r < rows {
        tile_cols::<1, V, TANH>(&x[r * xs..], xs, k, m, n, cols.clone(), &mut y[r * n..], init, from(r));
        r += 1;
    }
}

/// An output layer's `y[b] = bias + x[b] · Wᵀ` (no activation): on AVX-512 and AVX2, a few
/// outputs as dot products ([`dot_rows_avx512`], [`dot_rows_avx2`]), else the padded tiles.
#[inline(always)]
fn output_product<const V: u8>(x: &[f32], xs: usize, rows: usize, l: &PaddedLayer, y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if V == AVX512 && l.out_dim <= NARROW_OUTPUTS {
        // SAFETY: V is AVX512 only inside `pass_avx512`; bounds are asserted inside. `l.w` holds
        // output o's weights in row o, zero-padded to `in_pad`.
        unsafe { dot_rows_avx512(x, xs, l.in_dim, rows, &l.w, l.in_pad, l.out_dim, &l.bias, y) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if V == AVX2 && l.out_dim <= NARROW_OUTPUTS {
        // SAFETY: V is AVX2 only inside `pass_avx2` (and in tests that check the CPU first);
        // bounds are asserted inside; `l.w` as above.
        unsafe { dot_rows_avx2(x, xs, l.in_dim, rows, &l.w, l.in_pad, l.out_dim, &l.bias, y) };
        return;
    }
    matmul::<V, false>(x, xs, l.in_dim, rows, &l.wt, l.out_pad, y, Init::Bias(&l.bias), None);
}

/// tanh over a padded buffer (length a multiple of 16).
#[inline(always)]
fn tanh_slice<const V: u8>(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if V == AVX512 {
        // SAFETY: V is AVX512 only inside `pass_avx512`; the buffer length is a multiple of 16 (padded layers).
        unsafe { tanh_slice_avx512::<true>(v) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if V == AVX2 {
        // SAFETY: V is AVX2 only inside `pass_avx2` (and in tests that check the CPU first).
        unsafe { tanh_slice_avx2::<true>(v) };
        return;
    }
    v.iter_mut().for_each(|x| *x = tanh_f32::<V>(*x));
}

#[inline(always)]
fn pass<const V: u8>(p: &FusedMlp, obs: &[f32], rows: usize, scratch: &mut [f32], vjp: Vjp<'_>, bufs: &mut VjpBuffers) {
    let d = p.model.obs_dim();
    let act = p.model.act_dim();
    let p0 = p.layers[0].in_pad;
    let normalized = p.model.normalizer.is_some();
    if normalized {
        // z0 = the normalized input; dz0 keeps dz/dx (1/std where not clipped, else 0). Without
        // a normalizer the first layer reads `obs` itself.
        let (z0, rest) = scratch.split_at_mut(rows * p0);
        let dz0 = &mut rest[..rows * p0];
        let clip = p.norm_clip;
        for r in 0..rows {
            let x = &obs[r * d..(r + 1) * d];
            let z = &mut z0[r * p0..(r + 1) * p0];
            let dz = &mut dz0[r * p0..(r + 1) * p0];
            // Zipped equal-length slices (no bounds checks) so the loop vectorizes.
            for ((((z, dz), &x), &mean), &inv) in z[..d].iter_mut().zip(&mut dz[..d]).zip(x).zip(&p.norm_mean).zip(&p.norm_inv_std) {
                let v = (x - mean) * inv;
                // Comparisons and selects of values (not f32::max/min, whose NaN rules keep this
                // scalar; an if-else chain into `*z` became masked stores, microcoded on AMD).
                let inside = v >= -clip && v <= clip;
                let above_low = if v < -clip { -clip } else { v };
                *z = if above_low > clip { clip } else { above_low };
                *dz = if inside { inv } else { 0.0 };
            }
            dz[d..].fill(0.0);
            z[d..].fill(0.0);
        }
    }

    // Forward; layer l's output is post-activation for hidden layers.
    let lay = &p.layout;
    let n_layers = p.layers.len();
    let act_range = |li: usize| rows * lay.act[li]..rows * (lay.act[li] + p.layers[li].out_pad);
    let grad_range = |li: usize| rows * (lay.act[li] + p.layers[li].out_pad)..rows * (lay.act[li] + 2 * p.layers[li].out_pad);
    let z0_range = 0..rows * p0;
    let last = &p.layers[n_layers - 1];
    let ls_range = rows * lay.log_std..rows * (lay.log_std + last.out_pad);
    // The first layer's input and its row stride: the normalized z0, or the observations.
    let z0_input = if normalized { None } else { Some((obs, d)) };
    for (li, l) in p.layers.iter().enumerate() {
        let prev = (li > 0).then(|| (act_range(li - 1), l.in_pad));
        let (input, xs, out) = read_input(scratch, prev, z0_input, z0_range.clone(), p0, act_range(li));
        let hidden = li + 1 < n_layers;
        if !hidden {
            output_product::<V>(input, xs, rows, l, out);
        } else if !p.relu {
            matmul::<V, true>(input, xs, l.in_dim, rows, &l.wt, l.out_pad, out, Init::Bias(&l.bias), None);
        } else {
            matmul::<V, false>(input, xs, l.in_dim, rows, &l.wt, l.out_pad, out, Init::Bias(&l.bias), None);
            out.iter_mut().for_each(|v| *v = v.max(0.0));
        }
    }
    if let Some(h) = &p.std_head {
        let prev = (n_layers >= 2).then(|| (act_range(n_layers - 2), h.in_pad));
        let (input, xs, out) = read_input(scratch, prev, z0_input, z0_range.clone(), p0, ls_range.clone());
        output_product::<V>(input, xs, rows, h, out);
    }

    let gaussian = matches!(p.model.head, Head::Gaussian { .. });
    let dist = &mut bufs.outputs;
    dist.reset_zeros(rows, act, gaussian);
    let out = &scratch[act_range(n_layers - 1)];
    let ls_buf = &scratch[ls_range.clone()];
    for r in 0..rows {
        copy_short(&mut dist.primary[r * act..(r + 1) * act], &out[r * last.out_pad..r * last.out_pad + act]);
        if gaussian {
            let dst = &mut dist.log_std[r * act..(r + 1) * act];
            match &p.std_head {
                Some(h) => {
                    let head = &ls_buf[r * h.out_pad..r * h.out_pad + act];
                    match p.model.log_std_clamp() {
                        Some(c) => dst.iter_mut().zip(head).for_each(|(d, v)| *d = c.apply(*v)),
                        None => copy_short(dst, head),
                    }
                }
                None => copy_short(dst, &p.fixed_log_std),
            }
        }
    }

    let Some((upstream, grad_obs)) = vjp else { return };
    let g = &mut bufs.upstream;
    g.reset_zeros(rows, act, gaussian);
    upstream(&bufs.outputs, g);

    // Backward. Layer l's gradient buffer holds dL/d(pre-activation output of layer l). A few
    // outputs and no std head on AVX2: the output layer's product and the last hidden layer's
    // derivative in one pass from `g` (output_backward_avx2), its buffer unused.
    let fused_output = (V == AVX2 || V == AVX512)
        && cfg!(target_arch = "x86_64")
        && n_layers >= 2
        && p.std_head.is_none()
        && last.out_dim <= NARROW_OUTPUTS
        && last.out_dim == act;
    if !fused_output {
        let gl_all = &mut scratch[grad_range(n_layers - 1)];
        gl_all.fill(0.0);
        for (gl, gp) in gl_all.chunks_exact_mut(last.out_pad).zip(g.primary.chunks_exact(act)) {
            copy_short(&mut gl[..act], gp);
        }
    }
    if let Some(h) = &p.std_head {
        let ls_all = &mut scratch[ls_range.clone()];
        // The clamp passes the gradient only where the head's output lies inside it.
        let clamp = p.model.log_std_clamp();
        for r in 0..rows {
            let gl = &mut ls_all[r * h.out_pad..(r + 1) * h.out_pad];
            for (k, x) in gl[..act].iter_mut().enumerate() {
                let inside = clamp.is_none_or(|c| c.passes(*x));
                *x = if inside { g.log_std[r * act + k] } else { 0.0 };
            }
            gl[act..].fill(0.0);
        }
    }
    // z0 is no longer needed as an input; it takes dL/dz0.
    for li in (0..n_layers).rev() {
        let l = &p.layers[li];
        #[cfg(target_arch = "x86_64")]
        if fused_output && li == n_layers - 1 {
            let (a, t) = read_write(scratch, act_range(li - 1), grad_range(li - 1));
            // SAFETY: V is AVX2 only inside `pass_avx2` and AVX512 only inside `pass_avx512` (and
            // in tests that check the CPU first); bounds are asserted inside; `l.w` holds output
            // o's weights in row o, stride `in_pad`.
            unsafe {
                if V == AVX512 {
                    output_backward_avx512(&g.primary, act, rows, &l.w, l.in_pad, a, p.relu, t)
                } else {
                    output_backward_avx2(&g.primary, act, rows, &l.w, l.in_pad, a, p.relu, t)
                }
            };
            continue;
        }
        let target = if li == 0 { z0_range.clone() } else { grad_range(li - 1) };
        let std_head_adds = li == n_layers - 1 && p.std_head.is_some();
        if li > 0 && !std_head_adds {
            // Through the activation of layer li-1 in the product's tiles.
            let (gout, a, t) = reads_and_write(scratch, grad_range(li), act_range(li - 1), target);
            matmul::<V, false>(gout, l.out_pad, l.out_dim, rows, &l.w, l.in_pad, t, Init::Zero, Some(Derivative { a, relu: p.relu }));
            continue;
        }
        let (gout, t) = read_write(scratch, grad_range(li), target.clone());
        matmul::<V, false>(gout, l.out_pad, l.out_dim, rows, &l.w, l.in_pad, t, Init::Zero, None);
        if let (true, Some(h)) = (std_head_adds, &p.std_head) {
            let (ls_grad, t) = read_write(scratch, ls_range.clone(), target.clone());
            matmul::<V, false>(ls_grad, h.out_pad, h.out_dim, rows, &h.w, h.in_pad, t, Init::Accumulate, None);
        }
        if li > 0 {
            // Through the activation of layer li-1, after the log-std head's product added in.
            let (a, t) = read_write(scratch, act_range(li - 1), target);
            Derivative { a, relu: p.relu }.apply(0, t);
        }
    }
    assert_eq!(grad_obs.len(), rows * d, "the gradient buffer holds every row");
    let (z0, rest) = scratch.split_at(rows * p0);
    if normalized {
        let dz0 = &rest[..rows * p0];
        for ((g, z), dz) in grad_obs.chunks_exact_mut(d).zip(z0.chunks_exact(p0)).zip(dz0.chunks_exact(p0)).take(rows) {
            for ((g, z), dz) in g.iter_mut().zip(&z[..d]).zip(&dz[..d]) {
                *g = z * dz;
            }
        }
    } else {
        for (g, z) in grad_obs.chunks_exact_mut(d).zip(z0.chunks_exact(p0)).take(rows) {
            g.copy_from_slice(&z[..d]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::tanh_f32;
    use super::{AVX2, AVX512, PORTABLE};

    /// Every `stride`-th f32 bit pattern from 2⁻³⁰ up to 10 (each binade equally often: the
    /// rational's region near 0, the curved part and the saturation past the clamp), then the
    /// same values negated.
    fn bit_walk(stride: usize) -> Vec<f32> {
        let (lo, hi) = (2f32.powi(-30).to_bits(), 10f32.to_bits());
        let mut pos: Vec<f32> = (lo..hi).step_by(stride).map(f32::from_bits).collect();
        pos.truncate(pos.len() / 8 * 8); // whole 16-lane vectors for the AVX-512 loop
        pos.iter().copied().chain(pos.iter().map(|x| -x)).collect()
    }

    /// The worst error of `got` against tanh of `xs` in f64, in units of the last place of the
    /// f32 nearest the true value, and where it is.
    fn worst_ulps(xs: &[f32], got: &[f32]) -> (f64, f32) {
        let mut worst = (0.0, 0.0);
        for (x, y) in xs.iter().zip(got) {
            let want = (*x as f64).tanh();
            let ulp = 2f64.powi(want.abs().max(1e-38).log2().floor() as i32 - 23);
            let err = (*y as f64 - want).abs() / ulp;
            if err > worst.0 {
                worst = (err, *x);
            }
        }
        worst
    }

    fn tanh_of<const V: u8>(xs: &[f32]) -> Vec<f32> {
        let mut v = xs.to_vec();
        super::tanh_slice::<V>(&mut v);
        v
    }

    /// Both scalar forms (two roundings per multiply-add, and FMA as AVX2 computes it): exact at
    /// 0 and for tiny values, ±1 from the clamp on, NaN kept as it came, odd to the bit, and
    /// never past ±1 (the rounding can take it an ulp or two back and forth: it is not monotone).
    #[test]
    fn tanh_keeps_its_special_values_and_shape() {
        for tanh in [tanh_f32::<{ PORTABLE }> as fn(f32) -> f32, tanh_f32::<{ AVX2 }>] {
            assert_eq!(tanh(0.0).to_bits(), 0.0f32.to_bits());
            assert_eq!(tanh(-0.0).to_bits(), (-0.0f32).to_bits());
            for tiny in [1e-20f32, -3e-12, 1e-45, f32::MIN_POSITIVE] {
                assert_eq!(tanh(tiny), tiny);
            }
            for big in [9.2f32, 9.5, 50.0, f32::MAX, f32::INFINITY] {
                assert_eq!(tanh(big), 1.0, "{big}");
                assert_eq!(tanh(-big), -1.0, "{big}");
            }
            for nan in [f32::NAN, -f32::NAN, f32::from_bits(0x7fc0_1234)] {
                assert_eq!(tanh(nan).to_bits(), nan.to_bits());
            }
            let walk = bit_walk(997);
            let half = walk.len() / 2;
            for (x, neg) in walk[..half].iter().zip(&walk[half..]) {
                let y = tanh(*x);
                assert_eq!(tanh(*neg).to_bits(), (-y).to_bits(), "odd at {x}");
                assert!(y > 0.0 && y <= 1.0, "tanh({x}) = {y}");
            }
        }
    }

    /// The worst error of every variant this CPU has over a walk of every 61st f32 (9 million
    /// values). Over every f32 (the ignored test below) measured 5.22 ulps with FMA (at 8.789),
    /// 5.79 portable (at 5.393); the AVX-512 and AVX2 kernels give the FMA form's bits.
    #[test]
    fn tanh_error_is_within_its_bound() {
        let walk = bit_walk(61);
        let (portable, at) = worst_ulps(&walk, &tanh_of::<{ PORTABLE }>(&walk));
        assert!(portable < 5.8, "portable tanh: worst error {portable} ulps at {at}");
        let scalar_fma: Vec<f32> = walk.iter().map(|x| tanh_f32::<{ AVX2 }>(*x)).collect();
        let (fma, at) = worst_ulps(&walk, &scalar_fma);
        assert!(fma < 5.23, "tanh with FMA: worst error {fma} ulps at {at}");
        if super::Isa::Avx512.supported() {
            let (avx512, at) = worst_ulps(&walk, &tanh_of::<{ AVX512 }>(&walk));
            assert!(avx512 < 5.23, "AVX-512 tanh: worst error {avx512} ulps at {at}");
        }
    }

    /// The worst error over every f32 in [2⁻³⁰, 10] and their negations (5.6·10⁸ values, a minute,
    /// ≈ 4.5 GB of memory): the measurement behind the bounds above and docs/architecture.md.
    #[test]
    #[ignore = "a measurement over every f32: cargo test --release tanh_error_over_every_f32 -- --ignored --nocapture"]
    fn tanh_error_over_every_f32() {
        let walk = bit_walk(1);
        let (portable, at) = worst_ulps(&walk, &tanh_of::<{ PORTABLE }>(&walk));
        println!("portable: worst {portable:.3} ulps at {at}");
        let scalar_fma: Vec<f32> = walk.iter().map(|x| tanh_f32::<{ AVX2 }>(*x)).collect();
        let (fma, at) = worst_ulps(&walk, &scalar_fma);
        println!("with FMA (AVX2): worst {fma:.3} ulps at {at}");
        assert!(portable < 5.8 && fma < 5.23);
    }

    /// The AVX2 and AVX-512 tanh loops give the scalar FMA form's bits: over a walk of every 61st
    /// f32, at ±0, ±inf, huge and tiny values, NaNs (kept as they came), and (AVX2) a tail shorter
    /// than a vector; so do the tiles' forms, but for a signaling NaN.
    #[test]
    fn simd_tanh_is_the_scalar_tanh_bit_for_bit() {
        if super::Isa::Avx512.supported() {
            avx512_tanh_is_the_scalar_tanh_bit_for_bit();
        }
        if !super::Isa::Avx2.supported() {
            return;
        }
        let mut v = bit_walk(61);
        v.extend([0.0, -0.0, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, 1e-38, -1e-45, f32::NAN, -f32::NAN, 8.99, 9.01, 3.0]);
        v.push(f32::from_bits(0x7fc0_1234));
        let want: Vec<u32> = v.iter().map(|x| tanh_f32::<{ AVX2 }>(*x).to_bits()).collect();
        let got: Vec<u32> = tanh_of::<{ AVX2 }>(&v).iter().map(|x| x.to_bits()).collect();
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(g, w, "index {i}: tanh({})", v[i]);
        }
        // The tiles' form, without the NaN blend: the same bits for every input but a signaling
        // NaN (quiet NaNs of either sign and any payload included), which comes back quieted.
        #[cfg(target_arch = "x86_64")]
        {
            let quiet_nans = [0x7fc0_0000u32, 0xffc0_0000, 0x7fc0_1234, 0xffff_ffff, 0x7fff_fffe];
            // Whole vectors only, the NaNs included.
            v.truncate(v.len() / 8 * 8);
            v.extend(quiet_nans.map(f32::from_bits));
            v.resize(v.len().div_ceil(8) * 8, 0.5);
            let want: Vec<u32> = v.iter().map(|x| tanh_f32::<{ AVX2 }>(*x).to_bits()).collect();
            let mut got = v.clone();
            // SAFETY: AVX2 and FMA checked above.
            unsafe { super::avx2::tanh_slice_avx2::<false>(&mut got) };
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.to_bits(), *w, "index {i}: tile tanh({})", v[i]);
            }
            assert!(quiet_nans.iter().all(|n| got.iter().any(|g| g.to_bits() == *n)), "every quiet NaN came back as itself");
            let mut signaling = [f32::from_bits(0x7f80_0001); 8];
            // SAFETY: as above.
            unsafe { super::avx2::tanh_slice_avx2::<false>(&mut signaling) };
            assert!(signaling.iter().all(|x| x.to_bits() == 0x7fc0_0001), "a signaling NaN comes back quieted: {:x}", signaling[0].to_bits());
        }
    }

    /// [`simd_tanh_is_the_scalar_tanh_bit_for_bit`] for the AVX-512 loops (whole vectors: their
    /// slices are padded layers), the slice form and the tiles' form.
    fn avx512_tanh_is_the_scalar_tanh_bit_for_bit() {
        let mut v = bit_walk(61);
        v.extend([0.0, -0.0, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, 1e-38, -1e-45, f32::NAN, -f32::NAN, 8.99, 9.01, 3.0]);
        v.extend([0x7fc0_1234u32, 0x7f80_0001, 0xffc0_0000, 0xffff_ffff].map(f32::from_bits));
        // 16 whole vectors and one more: the loop's pairs and its single vector.
        v.resize(v.len().div_ceil(32) * 32 + 16, 0.25);
        let want: Vec<u32> = v.iter().map(|x| tanh_f32::<{ AVX2 }>(*x).to_bits()).collect();
        let got: Vec<u32> = tanh_of::<{ AVX512 }>(&v).iter().map(|x| x.to_bits()).collect();
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(g, w, "index {i}: tanh({})", v[i]);
        }
        #[cfg(target_arch = "x86_64")]
        {
            let mut tiles = v.clone();
            // SAFETY: AVX-512F checked by the caller.
            unsafe { super::avx512::tanh_slice_avx512::<false>(&mut tiles) };
            for (i, (g, w)) in tiles.iter().zip(&want).enumerate() {
                let signaling = v[i].is_nan() && v[i].to_bits() & 0x0040_0000 == 0;
                let w = if signaling { v[i].to_bits() | 0x0040_0000 } else { *w };
                assert_eq!(g.to_bits(), w, "index {i}: tile tanh({})", v[i]);
            }
        }
    }

    /// Each SIMD tile this CPU has gives the bytes of the plain loop that adds every output's k
    /// products in order with one FMA each, for every row count (6-, 4- and 1-row tiles), width
    /// (16 to 80 columns: every block size and a second block) and start (bias, zero, y), and
    /// with the activation applied in the product, those sums' tanh (the variant's own).
    #[test]
    fn simd_tiles_add_in_the_generic_order() {
        use super::*;
        let mut rng = crate::engine::rng::Rng::new(11);
        for isa in [Isa::Avx2, Isa::Avx512] {
            if !isa.supported() {
                continue;
            }
            // From 12 rows AVX2 walks the column panels outermost (`PANEL_ORDER_ROWS`).
            for (rows, k, n) in [(1, 7, 16), (4, 23, 32), (6, 64, 48), (13, 60, 64), (11, 5, 80), (3, 0, 16), (12, 9, 32), (16, 20, 48), (27, 64, 80)]
            {
                let xs = k + 3; // a row stride wider than k, as the padded layers have
                let x: Vec<f32> = (0..rows * xs).map(|_| rng.normal() as f32).collect();
                let m: Vec<f32> = (0..k * n).map(|_| rng.normal() as f32).collect();
                let b: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
                let y0: Vec<f32> = (0..rows * n).map(|_| rng.normal() as f32).collect();
                for init in [Init::Bias(&b), Init::Zero, Init::Accumulate] {
                    let mut want = y0.clone();
                    for r in 0..rows {
                        for c in 0..n {
                            let mut acc = match init {
                                Init::Bias(b) => b[c],
                                Init::Zero => 0.0,
                                Init::Accumulate => y0[r * n + c],
                            };
                            for kk in 0..k {
                                acc = x[r * xs + kk].mul_add(m[kk * n + c], acc);
                            }
                            want[r * n + c] = acc;
                        }
                    }
                    let mut got = y0.clone();
                    match isa {
                        Isa::Avx2 => matmul::<AVX2, false>(&x, xs, k, rows, &m, n, &mut got, init, None),
                        _ => matmul::<AVX512, false>(&x, xs, k, rows, &m, n, &mut got, init, None),
                    }
                    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&got), bits(&want), "{isa:?} rows {rows} k {k} n {n}");
                    // With the activation applied by the product: the sums' scalar tanh, bit for bit.
                    let mut got = y0.clone();
                    match isa {
                        Isa::Avx2 => matmul::<AVX2, true>(&x, xs, k, rows, &m, n, &mut got, init, None),
                        _ => matmul::<AVX512, true>(&x, xs, k, rows, &m, n, &mut got, init, None),
                    }
                    // Both tanh kernels are `tanh_f32`'s FMA form bit for bit.
                    want.iter_mut().for_each(|v| *v = tanh_f32::<AVX2>(*v));
                    assert_eq!(bits(&got), bits(&want), "{isa:?} with tanh, rows {rows} k {k} n {n}");
                }
            }
        }
    }

    /// A product with the derivative applied in its tiles gives the bytes of the product followed
    /// by the derivative's pass over its output, on every variant this CPU has, for tanh and ReLU,
    /// every row-tile shape and width, and in AVX2's panel order.
    #[test]
    fn products_times_the_derivative_are_the_product_then_its_pass() {
        use super::*;
        let mut rng = crate::engine::rng::Rng::new(29);
        for isa in Isa::ALL {
            if !isa.supported() {
                continue;
            }
            for (rows, k, n) in [(1, 7, 16), (6, 64, 64), (11, 5, 80), (13, 60, 64), (27, 64, 48)] {
                let x: Vec<f32> = (0..rows * k).map(|_| rng.normal() as f32).collect();
                let m: Vec<f32> = (0..k * n).map(|_| rng.normal() as f32).collect();
                // Activations in (-1, 1), some exactly 0 (ReLU's zeros) and some negative.
                let a: Vec<f32> = (0..rows * n).map(|i| if i % 5 == 0 { 0.0 } else { (rng.normal() as f32).tanh() }).collect();
                for relu in [false, true] {
                    let times = Some(Derivative { a: &a, relu });
                    let (mut want, mut got) = (vec![0.0f32; rows * n], vec![f32::NAN; rows * n]);
                    match isa {
                        Isa::Avx512 => {
                            matmul::<AVX512, false>(&x, k, k, rows, &m, n, &mut want, Init::Zero, None);
                            matmul::<AVX512, false>(&x, k, k, rows, &m, n, &mut got, Init::Zero, times);
                        }
                        Isa::Avx2 => {
                            matmul::<AVX2, false>(&x, k, k, rows, &m, n, &mut want, Init::Zero, None);
                            matmul::<AVX2, false>(&x, k, k, rows, &m, n, &mut got, Init::Zero, times);
                        }
                        Isa::Portable => {
                            matmul::<PORTABLE, false>(&x, k, k, rows, &m, n, &mut want, Init::Zero, None);
                            matmul::<PORTABLE, false>(&x, k, k, rows, &m, n, &mut got, Init::Zero, times);
                        }
                    }
                    for (i, (g, av)) in want.iter_mut().zip(&a).enumerate() {
                        *g = if relu {
                            if *av > 0.0 {
                                *g
                            } else {
                                0.0
                            }
                        } else {
                            *g * (1.0 - av * av)
                        };
                        assert_eq!(got[i].to_bits(), g.to_bits(), "{isa:?} relu {relu} rows {rows} k {k} n {n} at {i}");
                    }
                }
            }
        }
    }

    /// The AVX-512 and AVX2 output layers of a few actions give the bytes of their documented
    /// order: 16 (8) lane sums by FMA from zero, the fixed halving tree, then the bias; outputs
    /// past `outs` are zero, and a row's columns past `k` are never read (NaNs there would show
    /// through the zero weights).
    #[test]
    fn narrow_output_layer_adds_in_its_documented_order() {
        use super::*;
        type DotRows = unsafe fn(&[f32], usize, usize, usize, &[f32], usize, usize, &[f32], &mut [f32]);
        let variants: [(Isa, usize, DotRows); 2] = [(Isa::Avx512, 16, dot_rows_avx512), (Isa::Avx2, 8, dot_rows_avx2)];
        for (isa, width, dot_rows) in variants {
            if !isa.supported() {
                continue;
            }
            let mut rng = crate::engine::rng::Rng::new(17);
            for (rows, k, outs) in [(1, 64, 2), (7, 60, 1), (13, 5, 4), (2, 33, 3), (3, 0, 2), (0, 16, 2), (4, 8, 2)] {
                let (xs, ws) = (k + 3, pad(k).max(16));
                let mut x: Vec<f32> = (0..rows * xs).map(|_| rng.normal() as f32).collect();
                for r in 0..rows {
                    x[r * xs + k..r * xs + xs].fill(f32::NAN);
                }
                let mut w = vec![0.0f32; outs * ws];
                for o in 0..outs {
                    for i in 0..k {
                        w[o * ws + i] = rng.normal() as f32;
                    }
                }
                let bias: Vec<f32> = (0..outs).map(|_| rng.normal() as f32).collect();
                let mut got = vec![f32::NAN; rows * 16];
                // SAFETY: the CPU's support checked above.
                unsafe { dot_rows(&x, xs, k, rows, &w, ws, outs, &bias, &mut got) };
                for r in 0..rows {
                    for o in 0..16 {
                        let want = if o >= outs {
                            0.0
                        } else {
                            let mut lanes = vec![0.0f32; width];
                            for (l, lane) in lanes.iter_mut().enumerate() {
                                for j in (0..k.div_ceil(width)).map(|j| width * j + l) {
                                    let xv = if j < k { x[r * xs + j] } else { 0.0 };
                                    *lane = xv.mul_add(w[o * ws + j], *lane);
                                }
                            }
                            while lanes.len() > 1 {
                                let half = lanes.len() / 2;
                                lanes = (0..half).map(|l| lanes[l] + lanes[l + half]).collect();
                            }
                            bias[o] + lanes[0]
                        };
                        assert_eq!(got[r * 16 + o].to_bits(), want.to_bits(), "{isa:?} rows {rows} k {k} row {r} output {o}");
                    }
                }
            }
        }
    }

    /// The AVX-512 and AVX2 output layers' backward passes give the bytes of the product's tile
    /// over its few outputs (FMAs from zero, in order) followed by the hidden layer's derivative
    /// pass, for tanh (g · (1 − a²)) and ReLU (g where a > 0, else 0), NaNs in the upstream included.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn output_backward_is_the_product_then_the_derivative() {
        use super::*;
        let variants: [(Isa, usize, OutputBackward); 2] = [(Isa::Avx512, 16, output_backward_avx512), (Isa::Avx2, 8, output_backward_avx2)];
        for (isa, lanes, output_backward) in variants {
            if isa.supported() {
                output_backward_matches(output_backward, lanes);
            }
        }
    }

    /// An output layer's backward pass: `output_backward_avx512` or `output_backward_avx2`.
    #[cfg(target_arch = "x86_64")]
    type OutputBackward = unsafe fn(&[f32], usize, usize, &[f32], usize, &[f32], bool, &mut [f32]);

    #[cfg(target_arch = "x86_64")]
    fn output_backward_matches(output_backward: OutputBackward, lanes: usize) {
        let mut rng = crate::engine::rng::Rng::new(23);
        for (rows, outs, width) in [(1, 2, 64), (7, 1, 16), (13, 4, 48), (3, 3, 8), (0, 2, 16)] {
            if width % lanes != 0 {
                continue;
            }
            let mut g: Vec<f32> = (0..rows * outs).map(|_| rng.normal() as f32).collect();
            if let Some(v) = g.get_mut(1) {
                *v = f32::NAN;
            }
            let w: Vec<f32> = (0..outs * width).map(|_| rng.normal() as f32).collect();
            // Activations in (-1, 1), some exactly 0 and some negative (ReLU's zeros).
            let a: Vec<f32> = (0..rows * width).map(|i| if i % 7 == 0 { 0.0 } else { (rng.normal() as f32).tanh() }).collect();
            for relu in [false, true] {
                let mut got = vec![f32::NAN; rows * width];
                // SAFETY: the caller checked the variant's support.
                unsafe { output_backward(&g, outs, rows, &w, width, &a, relu, &mut got) };
                for r in 0..rows {
                    for j in 0..width {
                        let mut acc = 0.0f32;
                        for o in 0..outs {
                            acc = g[r * outs + o].mul_add(w[o * width + j], acc);
                        }
                        let av = a[r * width + j];
                        let want = if relu {
                            if av > 0.0 {
                                acc
                            } else {
                                0.0
                            }
                        } else {
                            acc * (1.0 - av * av)
                        };
                        assert_eq!(got[r * width + j].to_bits(), want.to_bits(), "rows {rows} outs {outs} relu {relu} at {r},{j}");
                    }
                }
            }
        }
    }

    /// Every compiled variant this CPU has computes the same function through the public entry
    /// point (FMA changes rounding, not results), and a variant the CPU lacks is refused.
    #[test]
    fn isa_variants_agree() {
        use super::*;
        use crate::engine::init::{init_policy, InitSpec};
        for (sd, relu) in [(false, false), (true, false), (true, true)] {
            let model = init_policy(&InitSpec {
                obs_dim: 23,
                // 64 + 16 columns and 64: the AVX-512 64-column tiles and the generic ones.
                hidden: vec![70, 64],
                act_dim: 3,
                activation: if relu { Activation::Relu } else { Activation::Tanh },
                categorical: false,
                log_std: -0.5,
                state_dependent_std: sd,
                squash: false,
                action_bounds: None,
                normalizer: Some((vec![0.7; 23], Some(2.0))),
                seed: 3,
            });
            // 11 rows: a 6-, a 4- and a 1-row tile; 17: AVX2's panel order (6, 6, 4, 1).
            for rows in [11usize, 17] {
                let mut rng = crate::engine::rng::Rng::new(5);
                let obs: Vec<f32> = (0..rows * 23).map(|_| 2.0 * rng.normal() as f32).collect();
                let run = |isa: Isa| {
                    let p = match FusedMlp::with_isa(model.clone(), isa) {
                        Ok(p) => p,
                        Err(e) => {
                            assert!(!isa.supported(), "{isa:?} refused although supported: {e}");
                            return None;
                        }
                    };
                    assert_eq!(p.isa(), isa);
                    let mut grad = vec![0.0; obs.len()];
                    let mut up = |d: &DistBatch, g: &mut DistBatch| {
                        for (i, v) in g.primary.iter_mut().enumerate() {
                            *v = d.primary[i].sin() + 0.3;
                        }
                        for (i, v) in g.log_std.iter_mut().enumerate() {
                            *v = 0.2 - 0.1 * (i % 3) as f32;
                        }
                    };
                    let dist = p.forward_vjp(&obs, rows, &mut up, &mut grad).unwrap();
                    Some((dist, grad))
                };
                let (d0, g0) = run(Isa::Portable).expect("the portable kernels run everywhere");
                for isa in [Isa::Avx2, Isa::Avx512] {
                    if let Some((d, g)) = run(isa) {
                        for (a, b) in d0.primary.iter().chain(&d0.log_std).zip(d.primary.iter().chain(&d.log_std)) {
                            assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "{isa:?}: {a} vs {b}");
                        }
                        for (a, b) in g0.iter().zip(&g) {
                            assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "{isa:?} gradient: {a} vs {b}");
                        }
                    }
                }
            }
        }
    }
}
