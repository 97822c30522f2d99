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
/// # Safety
/// The CPU must support AVX-512F. Slice bounds are asserted inside.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::needless_range_loop)]
pub(super) unsafe fn tile_avx512<const R: usize, const NV: usize>(t: &Tile<'_>, y: &mut [f32]) {
    use std::arch::x86_64::*;
    let Tile { x, xs, k, m, n: ms, col, init } = *t;
    let ys = ms;
    let w = 16 * NV;
    // SAFETY: the asserts bound every pointer offset below by the slices' lengths; the caller
    // guarantees AVX-512F.
    unsafe {
        assert!(R >= 1 && (1..=4).contains(&NV) && (k == 0 || ((R - 1) * xs + k <= x.len() && (k - 1) * ms + col + w <= m.len())));
        assert!((R - 1) * ys + col + w <= y.len());
        let yp = y.as_mut_ptr().add(col);
        let mut acc = [[_mm512_setzero_ps(); NV]; R];
        for r in 0..R {
            for j in 0..NV {
                acc[r][j] = match init {
                    Init::Accumulate => _mm512_loadu_ps(yp.add(r * ys + 16 * j)),
                    Init::Bias(b) => {
                        assert!(col + w <= b.len());
                        _mm512_loadu_ps(b.as_ptr().add(col + 16 * j))
                    }
                    Init::Zero => _mm512_setzero_ps(),
                };
            }
        }
        let xp = x.as_ptr();
        // wrapping: with k == 0 nothing is read, and `col` may lie past an empty `m`.
        let mp = m.as_ptr().wrapping_add(col);
        for kk in 0..k {
            let row = mp.add(kk * ms);
            let mut wv = [_mm512_setzero_ps(); NV];
            for j in 0..NV {
                wv[j] = _mm512_loadu_ps(row.add(16 * j));
            }
            for r in 0..R {
                let b = _mm512_set1_ps(*xp.add(r * xs + kk));
                for j in 0..NV {
                    acc[r][j] = _mm512_fmadd_ps(b, wv[j], acc[r][j]);
                }
            }
        }
        for r in 0..R {
            for j in 0..NV {
                _mm512_storeu_ps(yp.add(r * ys + 16 * j), acc[r][j]);
            }
        }
    }
}

/// tanh 16 lanes at a time by expm1 (worst error 2.49 ulps, see the tanh tests), not the rational
/// fit the other variants compute (not yet measured on an AVX-512 machine):
/// tanh|x| = −expm1(−2|x|) / (2 + expm1(−2|x|)), expm1 by range reduction t = n·ln2 + r and
/// expm1(t) = 2ⁿ·expm1(r) + (2ⁿ − 1) with a degree-8 polynomial on |r| ≤ ln2/2. The division
/// stays a division: on Zen 5 it measured faster than a refined reciprocal (rcp14 and a Newton
/// step take three of the FMA pipes' slots the products need; the divider is a unit of its own).
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn tanh_slice_avx512(v: &mut [f32]) {
    use std::arch::x86_64::*;
    // SAFETY: loads and stores stay inside each 16-float chunk; the caller guarantees AVX-512F.
    unsafe {
        assert!(v.len().is_multiple_of(16));
        let magic = _mm512_set1_ps(12_582_912.0);
        let magic_bits = _mm512_set1_epi32(12_582_912.0f32.to_bits() as i32);
        let sign_mask = _mm512_set1_epi32(i32::MIN);
        let coeffs = [1.0 / 40320.0f32, 1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5];
        for chunk in v.chunks_exact_mut(16) {
            let x = _mm512_loadu_ps(chunk.as_ptr());
            let sign = _mm512_and_si512(_mm512_castps_si512(x), sign_mask);
            let ax = _mm512_castsi512_ps(_mm512_andnot_si512(sign_mask, _mm512_castps_si512(x)));
            let t = _mm512_mul_ps(_mm512_set1_ps(-2.0), _mm512_min_ps(ax, _mm512_set1_ps(9.0)));
            let shifted = _mm512_fmadd_ps(t, _mm512_set1_ps(std::f32::consts::LOG2_E), magic);
            let n = _mm512_sub_ps(shifted, magic);
            let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428_606_8e-6), _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_145_75), t));
            let mut q = _mm512_set1_ps(coeffs[0]);
            for c in &coeffs[1..] {
                q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(*c));
            }
            q = _mm512_fmadd_ps(_mm512_mul_ps(q, r), r, r);
            let e = _mm512_add_epi32(_mm512_sub_epi32(_mm512_castps_si512(shifted), magic_bits), _mm512_set1_epi32(127));
            let two_n = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(e));
            let em1 = _mm512_fmadd_ps(two_n, q, _mm512_sub_ps(two_n, _mm512_set1_ps(1.0)));
            let den = _mm512_add_ps(_mm512_set1_ps(2.0), em1);
            let y = _mm512_div_ps(_mm512_sub_ps(_mm512_setzero_ps(), em1), den);
            let y = _mm512_castsi512_ps(_mm512_or_si512(_mm512_castps_si512(y), sign));
            // NaN stays NaN.
            let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(x, x);
            _mm512_storeu_ps(chunk.as_mut_ptr(), _mm512_mask_blend_ps(nan, y, x));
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
    use std::arch::x86_64::*;
    let nv = dot_rows_vectors(16, x, xs, k, rows, w, ws, outs, bias, y);
    // The last vector's lanes past k are not read from x (they may be the next row's).
    let tail: __mmask16 = if k.is_multiple_of(16) { 0xffff } else { (1u16 << (k % 16)) - 1 };
    // SAFETY: every offset is bounded by the asserts above; the caller guarantees AVX-512F.
    unsafe {
        for r in 0..rows {
            let xp = x.as_ptr().add(r * xs);
            let row = &mut y[r * 16..r * 16 + 16];
            row.fill(0.0);
            for o in 0..outs {
                let wp = w.as_ptr().add(o * ws);
                let mut acc = _mm512_setzero_ps();
                for j in 0..nv {
                    let mask = if j + 1 == nv { tail } else { 0xffff };
                    acc = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mask, xp.add(16 * j)), _mm512_loadu_ps(wp.add(16 * j)), acc);
                }
                row[o] = bias[o] + sum_lanes(acc);
            }
        }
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
