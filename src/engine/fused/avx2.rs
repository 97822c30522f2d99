//! The AVX2 + FMA kernels: the register tile and tanh.

#[cfg(target_arch = "x86_64")]
use super::tanh::tanh_f32;
use super::tile::{Init, Tile};

/// The AVX2 tile: R rows × 16 columns (two 8-lane vectors) at a time, walked across the NV
/// 16-column blocks of the width. With R = 6 the 12 accumulators, the 2 weight vectors and the
/// broadcast fill 15 of the 16 ymm registers; the generic [`super::tile`] at 64 columns wants 32
/// accumulators, and LLVM spilled them. One row takes the whole width at once instead. Every output still adds its k products in order, one
/// FMA each, as the generic tile does, so this path changes no result.
///
/// With `TANH` the finished sums go through [`tanh8`] before they are stored: a hidden layer's
/// activation in registers, not a second pass over memory, and its long dependency chains
/// overlap the next block's FMAs. The bits are those of the tile followed by `tanh_f32`.
///
/// # Safety
/// The CPU must support AVX2 and FMA. Slice bounds are asserted inside.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)]
pub(super) unsafe fn tile_avx2<const R: usize, const NV: usize, const TANH: bool>(t: &Tile<'_>, y: &mut [f32]) {
    use std::arch::x86_64::*;
    let Tile { x, xs, k, m, n: ms, col, init } = *t;
    let ys = ms;
    let w = 16 * NV;
    // SAFETY: the asserts bound every pointer offset below by the slices' lengths; the caller
    // guarantees AVX2 and FMA.
    unsafe {
        assert!(R >= 1 && (1..=4).contains(&NV) && (k == 0 || ((R - 1) * xs + k <= x.len() && (k - 1) * ms + col + w <= m.len())));
        assert!((R - 1) * ys + col + w <= y.len());
        if let Init::Bias(b) = init {
            assert!(col + w <= b.len());
        }
        let xp = x.as_ptr();
        if R == 1 {
            // One row: every column block at once, so 2·NV independent FMA chains hide the FMA
            // latency (one block's two chains would wait on it).
            let yp = y.as_mut_ptr().add(col);
            let mut acc = [_mm256_setzero_ps(); 8];
            for v in 0..2 * NV {
                acc[v] = match init {
                    Init::Accumulate => _mm256_loadu_ps(yp.add(8 * v)),
                    Init::Bias(b) => _mm256_loadu_ps(b.as_ptr().add(col + 8 * v)),
                    Init::Zero => _mm256_setzero_ps(),
                };
            }
            let mp = m.as_ptr().wrapping_add(col);
            for kk in 0..k {
                let row = mp.add(kk * ms);
                let b = _mm256_broadcast_ss(&*xp.add(kk));
                for v in 0..2 * NV {
                    acc[v] = _mm256_fmadd_ps(b, _mm256_loadu_ps(row.add(8 * v)), acc[v]);
                }
            }
            if TANH {
                // One vector at a time: the 8 chains side by side would spill (see `tanh8_n`).
                acc[..2 * NV].iter_mut().for_each(|a| *a = tanh8(*a));
            }
            for v in 0..2 * NV {
                _mm256_storeu_ps(yp.add(8 * v), acc[v]);
            }
            return;
        }
        for j in 0..NV {
            let c = col + 16 * j;
            let yp = y.as_mut_ptr().add(c);
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            for r in 0..R {
                for h in 0..2 {
                    acc[r][h] = match init {
                        Init::Accumulate => _mm256_loadu_ps(yp.add(r * ys + 8 * h)),
                        Init::Bias(b) => _mm256_loadu_ps(b.as_ptr().add(c + 8 * h)),
                        Init::Zero => _mm256_setzero_ps(),
                    };
                }
            }
            // wrapping: with k == 0 nothing is read, and `c` may lie past an empty `m`.
            let mp = m.as_ptr().wrapping_add(c);
            for kk in 0..k {
                let row = mp.add(kk * ms);
                let w0 = _mm256_loadu_ps(row);
                let w1 = _mm256_loadu_ps(row.add(8));
                for r in 0..R {
                    let b = _mm256_broadcast_ss(&*xp.add(r * xs + kk));
                    acc[r][0] = _mm256_fmadd_ps(b, w0, acc[r][0]);
                    acc[r][1] = _mm256_fmadd_ps(b, w1, acc[r][1]);
                }
            }
            if TANH {
                tanh_rows::<R>(&mut acc);
            }
            for r in 0..R {
                for h in 0..2 {
                    _mm256_storeu_ps(yp.add(r * ys + 8 * h), acc[r][h]);
                }
            }
        }
    }
}

/// [`super::tanh_f32`] of 8 lanes with the same operations in the same order (no FMA, a true
/// division), so the bits are the scalar function's; a NaN lane is returned as it came.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn tanh8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    let mut v = [[x]];
    // SAFETY: the caller guarantees AVX2.
    unsafe { tanh8_n(&mut v) };
    v[0][0]
}

/// [`tanh8`] of N vectors at once, each step over all N before the next: one vector's chain is
/// ~35 dependent operations with a division, longer than the reorder window can overlap from
/// vectors written one after another, so N chains side by side keep the FP pipes busy. Each
/// lane still gets [`super::tanh_f32`]'s operations in its order: the same bits.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(clippy::needless_range_loop)]
unsafe fn tanh8_n<const N: usize, const H: usize>(v: &mut [[std::arch::x86_64::__m256; H]; N]) {
    use std::arch::x86_64::*;
    const MAGIC: f32 = 12_582_912.0;
    let sign_mask = _mm256_castsi256_ps(_mm256_set1_epi32(i32::MIN));
    let c = |x: f32| _mm256_set1_ps(x);
    let coeffs = [1.0 / 5040.0f32, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5];
    let x = *v;
    let x = x.as_flattened();
    let mut shifted = [[_mm256_setzero_ps(); H]; N];
    let mut r = [[_mm256_setzero_ps(); H]; N];
    let mut q = [[c(1.0 / 40320.0); H]; N];
    let (shifted, r, q, v) = (shifted.as_flattened_mut(), r.as_flattened_mut(), q.as_flattened_mut(), v.as_flattened_mut());
    for i in 0..N * H {
        let ax = _mm256_andnot_ps(sign_mask, x[i]);
        // min(NaN, 9) is 9 here as in f32::min (minps returns its second operand on NaN).
        let t = _mm256_mul_ps(c(-2.0), _mm256_min_ps(ax, c(9.0)));
        shifted[i] = _mm256_add_ps(_mm256_mul_ps(t, c(std::f32::consts::LOG2_E)), c(MAGIC));
        let n = _mm256_sub_ps(shifted[i], c(MAGIC));
        r[i] = _mm256_sub_ps(_mm256_sub_ps(t, _mm256_mul_ps(n, c(0.693_145_75))), _mm256_mul_ps(n, c(1.428_606_8e-6)));
    }
    for k in coeffs {
        for i in 0..N * H {
            q[i] = _mm256_add_ps(_mm256_mul_ps(q[i], r[i]), c(k));
        }
    }
    for i in 0..N * H {
        let q = _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(q[i], r[i]), r[i]), r[i]);
        let e =
            _mm256_add_epi32(_mm256_sub_epi32(_mm256_castps_si256(shifted[i]), _mm256_set1_epi32(MAGIC.to_bits() as i32)), _mm256_set1_epi32(127));
        let two_n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(e));
        let em1 = _mm256_add_ps(_mm256_mul_ps(two_n, q), _mm256_sub_ps(two_n, c(1.0)));
        let neg = _mm256_xor_ps(em1, sign_mask);
        let y = _mm256_div_ps(neg, _mm256_add_ps(c(2.0), em1));
        // copysign(y, x)
        let y = _mm256_or_ps(_mm256_andnot_ps(sign_mask, y), _mm256_and_ps(sign_mask, x[i]));
        let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(x[i], x[i]);
        // An empty asm block hides that `kept` is `x`: where `x` was just loaded from the address
        // the result goes to, LLVM made the blend and the store one masked store (microcoded on
        // AMD, ~15 % of a pass).
        let mut kept = x[i];
        // SAFETY: the block is empty: it reads and writes only the register it is given.
        unsafe { std::arch::asm!("/* {0} */", inout(ymm_reg) kept, options(pure, nomem, nostack, preserves_flags)) };
        v[i] = _mm256_blendv_ps(y, kept, nan);
    }
}

/// [`tanh8_n`] over a tile's accumulators, `TANH_GROUP` rows (2 vectors each) at a time: 3 rows'
/// chains side by side measured +4–6 % at batch 64–4096 over one vector at a time, 2 rows less;
/// a one-row tile's 8 vectors at once spilled the 16 ymm registers and lost 4 % at batch 1.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn tanh_rows<const R: usize>(acc: &mut [[std::arch::x86_64::__m256; 2]; R]) {
    const TANH_GROUP: usize = 3;
    let mut chunks = acc.chunks_exact_mut(TANH_GROUP);
    for chunk in &mut chunks {
        let group: &mut [[std::arch::x86_64::__m256; 2]; TANH_GROUP] = chunk.try_into().expect("chunks_exact");
        // SAFETY: the caller guarantees AVX2.
        unsafe { tanh8_n(group) };
    }
    for row in chunks.into_remainder() {
        // SAFETY: as above.
        unsafe { tanh8_n(std::array::from_mut(row)) };
    }
}

/// [`tanh8`] over a slice, the tail by [`super::tanh_f32`]: the activation of the layers whose
/// product did not apply it (see [`tile_avx2`]).
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn tanh_slice_avx2(v: &mut [f32]) {
    use std::arch::x86_64::*;
    let tail = v.len() / 8 * 8;
    // SAFETY: loads and stores stay inside each 8-float chunk; the caller guarantees AVX2.
    unsafe {
        for chunk in v[..tail].chunks_exact_mut(8) {
            _mm256_storeu_ps(chunk.as_mut_ptr(), tanh8(_mm256_loadu_ps(chunk.as_ptr())));
        }
    }
    v[tail..].iter_mut().for_each(|x| *x = tanh_f32(*x));
}
