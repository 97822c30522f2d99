//! The AVX2 + FMA kernels: the register tile, tanh and the narrow output layer.

#[cfg(target_arch = "x86_64")]
use super::tanh::tanh_f32;
use super::tile::{dot_rows_vectors, Init, Tile, AVX2};

/// The AVX2 tile: R rows × 16 columns (two 8-lane vectors) at a time, walked across the NV
/// 16-column blocks of the width. With R = 6 the 12 accumulators, the 2 weight vectors and the
/// broadcast fill 15 of the 16 ymm registers; the generic [`super::tile`] at 64 columns wants 32
/// accumulators, and LLVM spilled them. One row takes the whole width at once instead. Every output still adds its k products in order, one
/// FMA each, as the generic tile does, so this path changes no result.
///
/// With `TANH` the finished sums go through [`tanh8`] before they are stored: a hidden layer's
/// activation in registers, not a second pass over memory, and its long dependency chains
/// overlap the next block's FMAs. The bits are those of the tile followed by `tanh_f32::<AVX2>`.
///
/// # Safety
/// The CPU must support AVX2 and FMA. Slice bounds are asserted inside.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)]
// Inlined into the pass: out of line, the tanh tile's k loop spilled accumulators (×0.6 of the
// whole attack), and whether LLVM inlined it on its own changed with unrelated code elsewhere.
#[inline]
pub(super) unsafe fn tile_avx2<const R: usize, const NV: usize, const TANH: bool>(t: &Tile<'_>, y: &mut [f32]) {
    use std::arch::x86_64::*;
    let Tile { x, xs, k, m, n: ms, col, init, .. } = *t;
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
                // Two vectors at a time: +4 % at batch 1 over one; four at a time lost (spills).
                for pair in acc[..2 * NV].chunks_exact_mut(2) {
                    let pair: &mut [_; 2] = pair.try_into().expect("chunks_exact");
                    tanh8_n::<1, 2, false>(std::array::from_mut(pair));
                }
            }
            for v in 0..2 * NV {
                _mm256_storeu_ps(yp.add(8 * v), acc[v]);
            }
            return;
        }
        for j in 0..NV {
            let c = col + 16 * j;
            let yp = y.as_mut_ptr().add(c);
            // The start and the rows' addresses made once, before the k loop: building `acc` by
            // a `match` per element, and each row's address inside the loop, cost 3–5 % at batch
            // ≥ 64 (the accumulators went through the stack around the loop).
            let mut acc: [[__m256; 2]; R] = match init {
                Init::Accumulate => std::array::from_fn(|r| [_mm256_loadu_ps(yp.add(r * ys)), _mm256_loadu_ps(yp.add(r * ys + 8))]),
                Init::Bias(b) => [[_mm256_loadu_ps(b.as_ptr().add(c)), _mm256_loadu_ps(b.as_ptr().add(c + 8))]; R],
                Init::Zero => [[_mm256_setzero_ps(); 2]; R],
            };
            // wrapping: with k == 0 nothing is read, and the rows may lie past an empty `x`.
            let x_rows: [*const f32; R] = std::array::from_fn(|r| xp.wrapping_add(r * xs));
            // wrapping: with k == 0 nothing is read, and `c` may lie past an empty `m`.
            let mp = m.as_ptr().wrapping_add(c);
            for kk in 0..k {
                let row = mp.add(kk * ms);
                let w0 = _mm256_loadu_ps(row);
                let w1 = _mm256_loadu_ps(row.add(8));
                for r in 0..R {
                    let b = _mm256_broadcast_ss(&*x_rows[r].add(kk));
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

/// [`super::tanh_f32`] of 8 lanes with the same operations in the same order (FMA where the
/// scalar calls `madd`, a true division), so the bits are the scalar function's; with
/// `EXACT_NAN` a NaN lane is returned as it came (see [`tanh8_n`]).
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tanh8<const EXACT_NAN: bool>(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    let mut v = [[x]];
    // SAFETY: the caller guarantees AVX2 and FMA.
    unsafe { tanh8_n::<1, 1, EXACT_NAN>(&mut v) };
    v[0][0]
}

/// [`tanh8`] of N·H vectors at once, each step over all of them before the next: one vector's
/// chain is 12 dependent operations and a division, so several chains side by side keep the FP
/// pipes busy. Each lane still gets [`super::tanh_f32`]'s operations in its order: the same bits.
///
/// With `EXACT_NAN` every NaN lane is put back as it came (the slice form, whose inputs may come
/// from anywhere). Without, a quiet NaN still comes back bit for bit (each operation passes its
/// NaN operand on) and only a signaling NaN comes back quieted: the form for the tiles, whose
/// sums are FMA results (every layer has k ≥ 1 inputs) and never signaling; the blend cost 1–2 %
/// of a pass at batch ≥ 64.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::needless_range_loop)]
unsafe fn tanh8_n<const N: usize, const H: usize, const EXACT_NAN: bool>(v: &mut [[std::arch::x86_64::__m256; H]; N]) {
    use super::tanh::{TANH_CLAMP, TANH_P, TANH_Q};
    use std::arch::x86_64::*;
    let c = |x: f32| _mm256_set1_ps(x);
    let x = *v;
    let x = x.as_flattened();
    let mut xc = [[_mm256_setzero_ps(); H]; N];
    let mut s = [[_mm256_setzero_ps(); H]; N];
    let mut p = [[c(TANH_P[3]); H]; N];
    let mut q = [[c(TANH_Q[3]); H]; N];
    let (xc, s, p, q, v) = (xc.as_flattened_mut(), s.as_flattened_mut(), p.as_flattened_mut(), q.as_flattened_mut(), v.as_flattened_mut());
    for i in 0..N * H {
        // minps returns its second operand on NaN: the NaN goes on.
        xc[i] = _mm256_max_ps(c(-TANH_CLAMP), _mm256_min_ps(c(TANH_CLAMP), x[i]));
        s[i] = _mm256_mul_ps(xc[i], xc[i]);
    }
    for k in (0..3).rev() {
        for i in 0..N * H {
            p[i] = _mm256_fmadd_ps(p[i], s[i], c(TANH_P[k]));
            q[i] = _mm256_fmadd_ps(q[i], s[i], c(TANH_Q[k]));
        }
    }
    for i in 0..N * H {
        let p = _mm256_fmadd_ps(p[i], s[i], c(1.0));
        let q = _mm256_fmadd_ps(q[i], s[i], c(1.0));
        let y = _mm256_div_ps(_mm256_mul_ps(xc[i], p), q);
        let y = _mm256_max_ps(c(-1.0), _mm256_min_ps(c(1.0), y));
        if !EXACT_NAN {
            v[i] = y;
            continue;
        }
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

/// [`tanh8_n`] over a tile's accumulators, `TANH_GROUP` rows (2 vectors each) at a time: 3 rows
/// side by side measured best at batch 64–4096 (over 1 and 2 rows by 0–6 %; all 6 rows at once
/// spilled the 16 ymm registers and lost 36 %).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tanh_rows<const R: usize>(acc: &mut [[std::arch::x86_64::__m256; 2]; R]) {
    const TANH_GROUP: usize = 3;
    let mut chunks = acc.chunks_exact_mut(TANH_GROUP);
    for chunk in &mut chunks {
        let group: &mut [[std::arch::x86_64::__m256; 2]; TANH_GROUP] = chunk.try_into().expect("chunks_exact");
        // SAFETY: the caller guarantees AVX2 and FMA.
        unsafe { tanh8_n::<TANH_GROUP, 2, false>(group) };
    }
    for row in chunks.into_remainder() {
        // SAFETY: as above.
        unsafe { tanh8_n::<1, 2, false>(std::array::from_mut(row)) };
    }
}

/// [`tanh8`] over a slice, the tail by [`super::tanh_f32`]: the activation of the layers whose
/// product did not apply it (see [`tile_avx2`]), with `EXACT_NAN`; without, the tiles' form, for
/// the tests.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn tanh_slice_avx2<const EXACT_NAN: bool>(v: &mut [f32]) {
    use std::arch::x86_64::*;
    let tail = v.len() / 8 * 8;
    // SAFETY: loads and stores stay inside each 8-float chunk; the caller guarantees AVX2.
    unsafe {
        for chunk in v[..tail].chunks_exact_mut(8) {
            _mm256_storeu_ps(chunk.as_mut_ptr(), tanh8::<EXACT_NAN>(_mm256_loadu_ps(chunk.as_ptr())));
        }
    }
    v[tail..].iter_mut().for_each(|x| *x = tanh_f32::<AVX2>(*x));
}

/// `y[r·16 + o] = bias[o] + x[r] · w[o]` for `o < outs` (≤ [`super::tile::NARROW_OUTPUTS`]) and
/// zero for the rest of the row's 16: an output layer of a few actions as dot products, as on
/// AVX-512 (see `dot_rows_avx512`, whose reasons hold here too). Each output's sum: 8 lane sums
/// over `k` (one FMA per 8 inputs, from zero), halved by a fixed tree (lanes l + l⁺⁴, + l⁺², + l⁺¹),
/// then the bias. Every row takes the same operations, so a row's bytes do not depend on its batch.
///
/// `x`: rows of stride `xs`, the first `k` columns read; `w`: `outs` rows of stride `ws` ≥ `k`
/// rounded up to 8 (zero beyond `k`, as padded layers are).
///
/// # Safety
/// The CPU must support AVX2 and FMA. Slice bounds are asserted inside.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn dot_rows_avx2(x: &[f32], xs: usize, k: usize, rows: usize, w: &[f32], ws: usize, outs: usize, bias: &[f32], y: &mut [f32]) {
    let nv = dot_rows_vectors(8, x, xs, k, rows, w, ws, outs, bias, y);
    // SAFETY: the caller guarantees AVX2 and FMA; bounds asserted above.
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

/// [`dot_rows_avx2`] for `OUTS` outputs: each of a row's input vectors is loaded once for all of
/// them (their chains side by side), and only a last vector that is not whole is a masked load.
/// Each output's chain is the one documented there.
///
/// # Safety
/// The CPU must support AVX2 and FMA; the bounds are those [`dot_rows_vectors`] asserted.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn dot_rows_n<const OUTS: usize>(x: &[f32], xs: usize, k: usize, nv: usize, rows: usize, w: &[f32], ws: usize, bias: &[f32], y: &mut [f32]) {
    use std::arch::x86_64::*;
    // The lanes past k are not read from x (they may be the next row's, or past the slice): a
    // masked load, which neither reads nor faults there.
    let whole = if k.is_multiple_of(8) { nv } else { nv - 1 };
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let tail = _mm256_cmpgt_epi32(_mm256_set1_epi32((k % 8) as i32), lanes);
    // SAFETY: every offset is bounded by the caller's asserts; the caller guarantees AVX2 and FMA.
    unsafe {
        let wp: [*const f32; OUTS] = std::array::from_fn(|o| w.as_ptr().add(o * ws));
        for r in 0..rows {
            let xp = x.as_ptr().add(r * xs);
            let mut acc = [_mm256_setzero_ps(); OUTS];
            for j in 0..whole {
                let xv = _mm256_loadu_ps(xp.add(8 * j));
                for o in 0..OUTS {
                    acc[o] = _mm256_fmadd_ps(xv, _mm256_loadu_ps(wp[o].add(8 * j)), acc[o]);
                }
            }
            if whole < nv {
                let xv = _mm256_maskload_ps(xp.add(8 * whole), tail);
                for o in 0..OUTS {
                    acc[o] = _mm256_fmadd_ps(xv, _mm256_loadu_ps(wp[o].add(8 * whole)), acc[o]);
                }
            }
            let row = &mut y[r * 16..r * 16 + 16];
            let mut out = [0.0f32; 16];
            for o in 0..OUTS {
                out[o] = bias[o] + sum_lanes(acc[o]);
            }
            row.copy_from_slice(&out);
        }
    }
}

/// The output layer's backward product and the last hidden layer's activation derivative in one
/// pass over the rows: `t[r] = (Σ_o g[r][o] · w[o]) ⊙ f'(a[r])`, for `outs` ≤
/// [`super::tile::NARROW_OUTPUTS`] outputs, `f'` = 1 − a² (tanh, `a` the activation) or a > 0
/// (ReLU). The same operations as the product's tile over `k = outs` (FMAs from zero, o in
/// order) followed by the derivative's pass, so the same bits, without the tile padded to 16
/// columns for a 2-long sum nor a second pass over `t`.
///
/// `g`: rows of `outs`; `w`: `outs` rows of stride `width`; `a`, `t`: rows of `width` (a multiple
/// of 8).
///
/// # Safety
/// The CPU must support AVX2 and FMA. Slice bounds are asserted inside.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn output_backward_avx2(g: &[f32], outs: usize, rows: usize, w: &[f32], width: usize, a: &[f32], relu: bool, t: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!((1..=super::tile::NARROW_OUTPUTS).contains(&outs) && width.is_multiple_of(8));
    assert!(g.len() >= rows * outs && w.len() >= outs * width && a.len() >= rows * width && t.len() >= rows * width);
    // SAFETY: the asserts bound every offset; the caller guarantees AVX2 and FMA.
    unsafe {
        let one = _mm256_set1_ps(1.0);
        for r in 0..rows {
            let gr = &g[r * outs..(r + 1) * outs];
            let ap = a.as_ptr().add(r * width);
            let tp = t.as_mut_ptr().add(r * width);
            for v in 0..width / 8 {
                let mut acc = _mm256_setzero_ps();
                for (o, &go) in gr.iter().enumerate() {
                    acc = _mm256_fmadd_ps(_mm256_set1_ps(go), _mm256_loadu_ps(w.as_ptr().add(o * width + 8 * v)), acc);
                }
                let av = _mm256_loadu_ps(ap.add(8 * v));
                let d = if relu {
                    _mm256_and_ps(acc, _mm256_cmp_ps::<_CMP_GT_OQ>(av, _mm256_setzero_ps()))
                } else {
                    _mm256_mul_ps(acc, _mm256_sub_ps(one, _mm256_mul_ps(av, av)))
                };
                _mm256_storeu_ps(tp.add(8 * v), d);
            }
        }
    }
}

/// The 8 lanes' sum by the fixed tree of [`dot_rows_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn sum_lanes(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let s4 = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s2 = _mm_add_ps(s4, _mm_movehl_ps(s4, s4));
    _mm_cvtss_f32(_mm_add_ss(s2, _mm_shuffle_ps::<1>(s2, s2)))
}
