//! The AVX-512 kernels: the register tile, tanh and the narrow output layer.

use super::tile::{dot_rows_vectors, Init, Tile};

/// The hot tile: R rows × (16·NV) columns, written with AVX-512 intrinsics so the NV weight
/// vectors are loaded once per k and reused by all R rows (LLVM otherwise re-reads them per row,
/// and for widths under 64 it spilled the accumulators: the Circle policy, whose 64→32 input gradient
/// took that path, ran its attacks 2.8× slower than with this tile).
/// R = 6, NV = 4 fills the register file (24 accumulators, 4 weight vectors, the broadcast) and
/// reads each weight row once per 6 rows. Every width and row count does the same FMAs in the
/// same order as the generic [`super::tile`], so which path a product takes changes no result.
///
/// With `times`, the sums are multiplied by the derivative in registers before they are stored.
/// With `TANH` the stored sums go through [`tanh16_n`] a row at a time while they are in L1: a
/// hidden layer's activation in the product, not a second pass over the layer. The bits are those
/// of the tile followed by `tanh_f32::<AVX2>`.
///
/// # Safety
/// The CPU must support AVX-512F. Slice bounds are asserted inside.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::needless_range_loop)]
#[inline]
pub(super) unsafe fn tile_avx512<const R: usize, const NV: usize, const TANH: bool>(t: &Tile<'_>, y: &mut [f32]) {
    use std::arch::x86_64::*;
    let Tile { x, xs, k, m, n: ms, col, init, times } = *t;
    let ys = ms;
    let w = 16 * NV;
    // SAFETY: the asserts bound every pointer offset below by the slices' lengths; the caller
    // guarantees AVX-512F.
    unsafe {
        assert!(R >= 1 && (1..=4).contains(&NV) && (k == 0 || ((R - 1) * xs + k <= x.len() && (k - 1) * ms + col + w <= m.len())));
        assert!((R - 1) * ys + col + w <= y.len());
        let yp = y.as_mut_ptr().add(col);
        // The start made once, from registers, and the rows' addresses before the k loop (as the
        // AVX2 tile does): a `match` per element put the accumulators through the stack.
        let mut acc: [[__m512; NV]; R] = match init {
            Init::Accumulate => std::array::from_fn(|r| std::array::from_fn(|j| _mm512_loadu_ps(yp.add(r * ys + 16 * j)))),
            Init::Bias(b) => {
                assert!(col + w <= b.len());
                [std::array::from_fn(|j| _mm512_loadu_ps(b.as_ptr().add(col + 16 * j))); R]
            }
            Init::Zero => [[_mm512_setzero_ps(); NV]; R],
        };
        let xp = x.as_ptr();
        // wrapping: with k == 0 nothing is read, and the rows may lie past an empty `x`.
        let x_rows: [*const f32; R] = std::array::from_fn(|r| xp.wrapping_add(r * xs));
        // wrapping: with k == 0 nothing is read, and `col` may lie past an empty `m`.
        let mp = m.as_ptr().wrapping_add(col);
        for kk in 0..k {
            let row = mp.add(kk * ms);
            let wv: [__m512; NV] = std::array::from_fn(|j| _mm512_loadu_ps(row.add(16 * j)));
            for r in 0..R {
                let b = _mm512_set1_ps(*x_rows[r].add(kk));
                for j in 0..NV {
                    acc[r][j] = _mm512_fmadd_ps(b, wv[j], acc[r][j]);
                }
            }
        }
        if let Some(d) = times {
            // In registers: the derivative's operations on each sum (see `Derivative`).
            assert!((R - 1) * ys + col + w <= d.a.len());
            let ap = d.a.as_ptr().add(col);
            for r in 0..R {
                for j in 0..NV {
                    acc[r][j] = times_derivative(acc[r][j], _mm512_loadu_ps(ap.add(r * ys + 16 * j)), d.relu);
                }
            }
        }
        for r in 0..R {
            for j in 0..NV {
                _mm512_storeu_ps(yp.add(r * ys + 16 * j), acc[r][j]);
            }
        }
        if TANH {
            // From the stored rows (in L1), not from `acc`: a row index into `acc` in a loop LLVM
            // does not unroll put the accumulators in memory, stored at every k (×0.6).
            for r in 0..R {
                let rp = yp.add(r * ys);
                let mut v: [__m512; NV] = std::array::from_fn(|j| _mm512_loadu_ps(rp.add(16 * j)));
                tanh16_n::<NV, false>(&mut v);
                for (j, v) in v.iter().enumerate() {
                    _mm512_storeu_ps(rp.add(16 * j), *v);
                }
            }
        }
    }
}

/// [`super::tanh_f32`] of N vectors of 16 lanes, each step over all of them before the next (one
/// vector's chain is 12 dependent operations and a division, so several side by side keep the FP
/// pipes busy), with the same operations in the same order as the scalar function (FMA where it
/// calls `madd`, a true division): the bits of `tanh_f32::<AVX2>`, as the AVX2 kernel gives.
/// With `EXACT_NAN` every NaN lane is put back as it came (the slice form); without, only a
/// signaling NaN comes back quieted (the tiles' form: their sums are FMA results, never
/// signaling; see `avx2::tanh8_n`).
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tanh16_n<const N: usize, const EXACT_NAN: bool>(v: &mut [std::arch::x86_64::__m512; N]) {
    use super::tanh::{TANH_CLAMP, TANH_P, TANH_Q};
    use std::arch::x86_64::*;
    let c = |x: f32| _mm512_set1_ps(x);
    let x = *v;
    let mut xc = [_mm512_setzero_ps(); N];
    let mut s = [_mm512_setzero_ps(); N];
    let mut p = [c(TANH_P[3]); N];
    let mut q = [c(TANH_Q[3]); N];
    for i in 0..N {
        // vminps returns its second operand on NaN: the NaN goes on.
        xc[i] = _mm512_max_ps(c(-TANH_CLAMP), _mm512_min_ps(c(TANH_CLAMP), x[i]));
        s[i] = _mm512_mul_ps(xc[i], xc[i]);
    }
    for k in (0..3).rev() {
        for i in 0..N {
            p[i] = _mm512_fmadd_ps(p[i], s[i], c(TANH_P[k]));
            q[i] = _mm512_fmadd_ps(q[i], s[i], c(TANH_Q[k]));
        }
    }
    for i in 0..N {
        let p = _mm512_fmadd_ps(p[i], s[i], c(1.0));
        let q = _mm512_fmadd_ps(q[i], s[i], c(1.0));
        let y = _mm512_div_ps(_mm512_mul_ps(xc[i], p), q);
        let y = _mm512_max_ps(c(-1.0), _mm512_min_ps(c(1.0), y));
        v[i] = if EXACT_NAN { _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_UNORD_Q>(x[i], x[i]), y, x[i]) } else { y };
    }
}

/// [`tanh16_n`] over a slice (a multiple of 16 long) with `EXACT_NAN`, two vectors at a time: the
/// activation of the layers whose product did not apply it; without, the tiles' form, for the tests.
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn tanh_slice_avx512<const EXACT_NAN: bool>(v: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(v.len().is_multiple_of(16));
    // SAFETY: loads and stores stay inside each chunk; the caller guarantees AVX-512F.
    unsafe {
        let mut pairs = v.chunks_exact_mut(32);
        for chunk in &mut pairs {
            let p = chunk.as_mut_ptr();
            let mut x = [_mm512_loadu_ps(p), _mm512_loadu_ps(p.add(16))];
            tanh16_n::<2, EXACT_NAN>(&mut x);
            _mm512_storeu_ps(p, x[0]);
            _mm512_storeu_ps(p.add(16), x[1]);
        }
        for chunk in pairs.into_remainder().chunks_exact_mut(16) {
            let mut x = [_mm512_loadu_ps(chunk.as_ptr())];
            tanh16_n::<1, EXACT_NAN>(&mut x);
            _mm512_storeu_ps(chunk.as_mut_ptr(), x[0]);
        }
    }
}

/// `y[r·16 + o] = bias[o] + x[r] · w[o]` for `o < outs` (≤ [`super::tile::NARROW_OUTPUTS`]) and zero for the
/// rest of the row's 16: an output layer of a few actions as dot products. The 16-column tile
/// would spend 16 lanes on each of its `k` FMAs for 2 useful outputs, and at one row run a single
/// chain of `k` dependent FMAs. Each output's sum: 16 lane sums over `k` (one FMA per 16 inputs,
/// from zero), halved by a fixed tree (lanes l + l⁺⁸, + l⁺⁴, + l⁺², + l⁺¹), then the bias. Every
/// row takes the same operations, so a row's bytes do not depend on its batch.
///
/// `x`: rows of stride `xs`, the first `k` columns read; `w`: `outs` rows of stride `ws` ≥ `k`
/// (zero beyond `k` up to the next multiple of 16, as padded layers are).
///
/// # Safety
/// The CPU must support AVX-512F. Slice bounds are asserted inside.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn dot_rows_avx512(x: &[f32], xs: usize, k: usize, rows: usize, w: &[f32], ws: usize, outs: usize, bias: &[f32], y: &mut [f32]) {
    let nv = dot_rows_vectors(16, x, xs, k, rows, w, ws, outs, bias, y);
    // SAFETY: the caller guarantees AVX-512F; bounds asserted above.
    unsafe {
        match outs {
            0 => y[..rows * 16].fill(0.0),
            1 => dot_rows_n::<1>(x, xs, k, nv, rows, w, ws, bias, y),
            2 => dot_rows_n::<2>(x, xs, k, nv, rows, w, ws, bias, y),
            3 => dot_rows_n::<3>(x, xs, k, nv, rows, w, ws, bias, y),
            _ => dot_rows_n::<4>(x, xs, k, nv, rows, w, ws, bias, y),
        }
    }
}

/// [`dot_rows_avx512`] for `OUTS` outputs: each of a row's input vectors is loaded once for all of
/// them (their chains side by side). Each output's chain is the one documented there.
///
/// # Safety
/// The CPU must support AVX-512F; the bounds are those [`dot_rows_vectors`] asserted.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn dot_rows_n<const OUTS: usize>(x: &[f32], xs: usize, k: usize, nv: usize, rows: usize, w: &[f32], ws: usize, bias: &[f32], y: &mut [f32]) {
    use std::arch::x86_64::*;
    // The last vector's lanes past k are not read from x (they may be the next row's, or past
    // the slice): a masked load, which neither reads nor faults there.
    let tail: __mmask16 = if k.is_multiple_of(16) { 0xffff } else { (1u16 << (k % 16)) - 1 };
    // SAFETY: every offset is bounded by the caller's asserts; the caller guarantees AVX-512F.
    unsafe {
        let wp: [*const f32; OUTS] = std::array::from_fn(|o| w.as_ptr().add(o * ws));
        for r in 0..rows {
            let xp = x.as_ptr().add(r * xs);
            let mut acc = [_mm512_setzero_ps(); OUTS];
            for j in 0..nv {
                let mask = if j + 1 == nv { tail } else { 0xffff };
                let xv = _mm512_maskz_loadu_ps(mask, xp.add(16 * j));
                for o in 0..OUTS {
                    acc[o] = _mm512_fmadd_ps(xv, _mm512_loadu_ps(wp[o].add(16 * j)), acc[o]);
                }
            }
            let mut out = [0.0f32; 16];
            for o in 0..OUTS {
                out[o] = bias[o] + sum_lanes(acc[o]);
            }
            y[r * 16..r * 16 + 16].copy_from_slice(&out);
        }
    }
}

/// The output layer's backward product and the last hidden layer's activation derivative in one
/// pass over the rows, 16 lanes at a time: `avx2::output_backward_avx2`'s operations (the product's
/// tile over `k = outs` from zero, then the derivative's pass), so the same bits. `width` is a
/// multiple of 16.
///
/// # Safety
/// The CPU must support AVX-512F. Slice bounds are asserted inside.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn output_backward_avx512(g: &[f32], outs: usize, rows: usize, w: &[f32], width: usize, a: &[f32], relu: bool, t: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!((1..=super::tile::NARROW_OUTPUTS).contains(&outs) && width.is_multiple_of(16));
    assert!(g.len() >= rows * outs && w.len() >= outs * width && a.len() >= rows * width && t.len() >= rows * width);
    // SAFETY: the asserts bound every offset; the caller guarantees AVX-512F.
    unsafe {
        for r in 0..rows {
            let gr = &g[r * outs..(r + 1) * outs];
            let ap = a.as_ptr().add(r * width);
            let tp = t.as_mut_ptr().add(r * width);
            for v in 0..width / 16 {
                let mut acc = _mm512_setzero_ps();
                for (o, &go) in gr.iter().enumerate() {
                    acc = _mm512_fmadd_ps(_mm512_set1_ps(go), _mm512_loadu_ps(w.as_ptr().add(o * width + 16 * v)), acc);
                }
                _mm512_storeu_ps(tp.add(16 * v), times_derivative(acc, _mm512_loadu_ps(ap.add(16 * v)), relu));
            }
        }
    }
}

/// `g` times the derivative of the activation that gave `a`, 16 lanes: `g · (1 − a²)` (tanh) or
/// `g` where `a > 0`, else 0 (ReLU); the operations of `tile::Derivative::apply`, so its bits.
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn times_derivative(g: std::arch::x86_64::__m512, a: std::arch::x86_64::__m512, relu: bool) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    if relu {
        _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(a, _mm512_setzero_ps()), g)
    } else {
        _mm512_mul_ps(g, _mm512_sub_ps(_mm512_set1_ps(1.0), _mm512_mul_ps(a, a)))
    }
}

/// The 16 lanes' sum by the fixed tree of [`dot_rows_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx")]
#[inline]
unsafe fn sum_lanes(v: std::arch::x86_64::__m512) -> f32 {
    use std::arch::x86_64::*;
    let lo8 = _mm512_castps512_ps256(v);
    let hi8 = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)));
    let s8 = _mm256_add_ps(lo8, hi8);
    let s4 = _mm_add_ps(_mm256_castps256_ps128(s8), _mm256_extractf128_ps::<1>(s8));
    let s2 = _mm_add_ps(s4, _mm_movehl_ps(s4, s4));
    _mm_cvtss_f32(_mm_add_ss(s2, _mm_shuffle_ps::<1>(s2, s2)))
}
