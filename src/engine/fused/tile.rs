//! The register-tiled product `y = init + x · M` every layer is made of: the generic tile, and
//! the dispatch to the intrinsics of the pass's ISA ([`super::avx2`], [`super::avx512`]).

#[cfg(target_arch = "x86_64")]
use super::{avx2::tile_avx2, avx512::tile_avx512};
use super::{AVX2, AVX512, LANES, PORTABLE, ROWS, WIDE_ROWS};

#[inline(always)]
fn madd<const V: u8>(a: f32, b: f32, c: f32) -> f32 {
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
fn tile<const W: usize, const R: usize, const V: u8>(t: &Tile<'_>, y: &mut [f32]) {
    let Tile { x, xs, k, m, n: ms, col, init } = *t;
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
        y[r * ys + col..r * ys + col + W].copy_from_slice(&acc[r]);
    }
}

/// One tile of width `W` = 16·`NV`: the intrinsics of the pass's ISA, else the generic tile.
#[inline(always)]
fn tile_of_width<const W: usize, const NV: usize, const R: usize, const V: u8>(t: &Tile<'_>, y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if V == AVX512 {
        // SAFETY: V is AVX512 only inside `pass_avx512`; bounds are asserted inside.
        unsafe { tile_avx512::<R, NV>(t, y) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if V == AVX2 {
        // SAFETY: V is AVX2 only inside `pass_avx2` (and in tests that check the CPU first);
        // bounds are asserted inside.
        unsafe { tile_avx2::<R, NV>(t, y) };
        return;
    }
    tile::<W, R, V>(t, y)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tile_cols<const R: usize, const V: u8>(x: &[f32], xs: usize, k: usize, m: &[f32], n: usize, y: &mut [f32], init: Init<'_>) {
    let tile_at = |col| Tile { x, xs, k, m, n, col, init };
    let mut col = 0;
    while col < n {
        match (n - col).min(64) {
            64 => tile_of_width::<64, 4, R, V>(&tile_at(col), y),
            48 => tile_of_width::<48, 3, R, V>(&tile_at(col), y),
            32 => tile_of_width::<32, 2, R, V>(&tile_at(col), y),
            16 => tile_of_width::<16, 1, R, V>(&tile_at(col), y),
            _ => unreachable!("padded widths are multiples of 16"),
        }
        col += 64;
    }
}

/// One register tile's operands: rows of `x` (row stride `xs`, the first `k` columns used) times
/// the `k × n` matrix `m` (row stride `n`), into the same rows of `y` (row stride `n`), columns
/// `col..`; the accumulators start at `init`.
#[derive(Clone, Copy)]
pub(super) struct Tile<'a> {
    pub(super) x: &'a [f32],
    pub(super) xs: usize,
    pub(super) k: usize,
    pub(super) m: &'a [f32],
    pub(super) n: usize,
    pub(super) col: usize,
    pub(super) init: Init<'a>,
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

/// `y[b] = init + x[b] · m` for every row; `m` is `k × n` with row stride `n` (a multiple of 16).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn matmul<const V: u8>(x: &[f32], xs: usize, k: usize, rows: usize, m: &[f32], n: usize, y: &mut [f32], init: Init<'_>) {
    debug_assert!(n.is_multiple_of(LANES), "padded widths are multiples of 16");
    let mut r = 0;
    // Every row gets the same operations in the same order in each tile shape, so which tile a
    // row falls in changes no result.
    if V != PORTABLE {
        while r + WIDE_ROWS <= rows {
            tile_cols::<WIDE_ROWS, V>(&x[r * xs..], xs, k, m, n, &mut y[r * n..], init);
            r += WIDE_ROWS;
        }
    }
    while r + ROWS <= rows {
        tile_cols::<ROWS, V>(&x[r * xs..], xs, k, m, n, &mut y[r * n..], init);
        r += ROWS;
    }
    while r < rows {
        tile_cols::<1, V>(&x[r * xs..], xs, k, m, n, &mut y[r * n..], init);
        r += 1;
    }
}
