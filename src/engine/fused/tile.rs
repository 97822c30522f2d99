//! The register tile of the product `y = init + x · M` every layer is made of: its operands, the
//! kernels' constants, and the generic tile whose order of operations every ISA's tile keeps.

/// Floats per padded vector: every padded width is a multiple of it.
pub(super) const LANES: usize = 16;
/// Rows per register tile.
pub(super) const ROWS: usize = 4;
/// Rows per AVX-512 and AVX2 tile where that many are left (see `avx512::tile_avx512`, `avx2::tile_avx2`).
pub(super) const WIDE_ROWS: usize = 6;
/// Outputs this few are computed as dot products (`avx512::dot_rows_avx512`,
/// `avx2::dot_rows_avx2`), not by a register tile padded to 16.
pub(super) const NARROW_OUTPUTS: usize = 4;

/// The vectors of `lanes` floats a row's dot products take (`k` rounded up), after asserting the
/// bounds those output layers read and write within: `outs` ≤ [`NARROW_OUTPUTS`] rows of `w`
/// (stride `ws`) and of the bias, `rows` rows of `x` (stride `xs`, `k` read), rows of 16 in `y`.
#[allow(clippy::too_many_arguments)]
pub(super) fn dot_rows_vectors(
    lanes: usize,
    x: &[f32],
    xs: usize,
    k: usize,
    rows: usize,
    w: &[f32],
    ws: usize,
    outs: usize,
    bias: &[f32],
    y: &[f32],
) -> usize {
    let nv = k.div_ceil(lanes);
    assert!(outs <= NARROW_OUTPUTS && bias.len() >= outs && ws >= nv * lanes);
    assert!(rows == 0 || ((rows - 1) * xs + k <= x.len() && (outs == 0 || (outs - 1) * ws + nv * lanes <= w.len())));
    assert!(y.len() >= rows * 16, "rows of 16 outputs (the padded width of up to 4)");
    nv
}

// The variants as const-generic parameters of the kernels (enum const generics are unstable).
pub(super) const PORTABLE: u8 = 0;
pub(super) const AVX2: u8 = 1;
pub(super) const AVX512: u8 = 2;

#[inline(always)]
pub(super) fn madd<const V: u8>(a: f32, b: f32, c: f32) -> f32 {
    if V != PORTABLE {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `y[r][col..col+W] = init[r][col..col+W] + Σ_k x[r][k] · m[k][col..col+W]` for `R` rows at
/// once, accumulators in registers; the start is `y` itself ([`Init::Accumulate`]), the bias or zero.
#[inline(always)]
#[allow(clippy::needless_range_loop)]
pub(super) fn tile<const W: usize, const R: usize, const V: u8>(t: &Tile<'_>, y: &mut [f32]) {
    let Tile { x, xs, k, m, n: ms, col, init, .. } = *t;
    let ys = ms;
    let mut acc = [[0f32; W]; R];
    for r in 0..R {
        match init {
            Init::Accumulate => acc[r].copy_from_slice(&y[r * ys + col..r * ys + col + W]),
            Init::Bias(b) => acc[r].copy_from_slice(&b[col..col + W]),
            Init::Zero => {}
        }
    }
    for kk in 0..k {
        let mrow: &[f32; W] = m[kk * ms + col..kk * ms + col + W].try_into().unwrap();
        for r in 0..R {
            let xv = x[r * xs + kk];
            for j in 0..W {
                acc[r][j] = madd::<V>(xv, mrow[j], acc[r][j]);
            }
        }
    }
    for r in 0..R {
        let out = &mut y[r * ys + col..r * ys + col + W];
        out.copy_from_slice(&acc[r]);
        if let Some(d) = t.times {
            d.apply(r * ys + col, out);
        }
    }
}

/// One register tile's operands: rows of `x` (row stride `xs`, the first `k` columns used) times
/// the `k × n` matrix `m` (row stride `n`), into the same rows of `y` (row stride `n`), columns
/// `col..`; the accumulators start at `init`, and with `times` the sums are multiplied by an
/// activation's derivative before they are stored.
#[derive(Clone, Copy)]
pub(super) struct Tile<'a> {
    pub(super) x: &'a [f32],
    pub(super) xs: usize,
    pub(super) k: usize,
    pub(super) m: &'a [f32],
    pub(super) n: usize,
    pub(super) col: usize,
    pub(super) init: Init<'a>,
    pub(super) times: Option<Derivative<'a>>,
}

/// A backward product's sums times the derivative of the activation that made `a` (laid out as
/// the product's output: the same rows, stride and columns): `g · (1 − a²)` for tanh, `g` where
/// `a > 0` else 0 for ReLU; the operations of the pass over the product's output they replace
/// (a product, a difference and a product; a comparison), so the same bits.
#[derive(Clone, Copy)]
pub(super) struct Derivative<'a> {
    pub(super) a: &'a [f32],
    pub(super) relu: bool,
}

impl<'a> Derivative<'a> {
    /// The same derivative for the rows from `row` on (stride `n`).
    pub(super) fn rows_from(self, row: usize, n: usize) -> Self {
        Derivative { a: &self.a[row * n..], ..self }
    }

    /// `g[i] ·= f'(a[offset + i])`, the scalar form every variant's matches.
    pub(super) fn apply(&self, offset: usize, g: &mut [f32]) {
        let a = &self.a[offset..offset + g.len()];
        if self.relu {
            g.iter_mut().zip(a).for_each(|(g, a)| *g = if *a > 0.0 { *g } else { 0.0 });
        } else {
            g.iter_mut().zip(a).for_each(|(g, a)| *g *= 1.0 - a * a);
        }
    }
}

/// Where a product's accumulators start.
#[derive(Clone, Copy)]
pub(super) enum Init<'a> {
    /// At `y`'s values (`y += x · m`).
    Accumulate,
    /// At the layer's bias, the same for every row (`y = b + x · m`): no copy into `y` first.
    Bias(&'a [f32]),
    /// At zero (`y = x · m`): no fill first.
    Zero,
}
