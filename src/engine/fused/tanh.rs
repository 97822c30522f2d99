//! tanh: the scalar function whose bits the portable and AVX2 variants give.

use super::tile::madd;

/// Past 9.01 tanh rounds to ±1 in f32; the argument is clamped a little beyond, where the f32
/// result of the fit reaches 1 (at 9.01 it stops an ulp short).
pub(super) const TANH_CLAMP: f32 = 9.2;
/// `P(s) = 1 + Σ P[i]·sⁱ⁺¹` and `Q(s) = 1 + Σ Q[i]·sⁱ⁺¹`: the rational minimax fit of
/// `tanh(x)/x` in `s = x²` for `|x| ≤ 9.01`, by `bench/tanh_fit.py` (worst relative error of the
/// fit in exact arithmetic 2.2e-8; in f32, 5.22 ulps with FMA and 5.79 without: see the tests).
pub(super) const TANH_P: [f32; 4] = [0.13383338, 0.0034982308, 2.0648591e-05, 1.34020866e-08];
pub(super) const TANH_Q: [f32; 4] = [0.4671666, 0.0258873, 0.00032897838, 7.7975096e-07];

/// tanh to within a few f32 ulps, branch-free so the loops over it vectorize: `x·P(x²)/Q(x²)`
/// on the clamped argument, then clamped to [−1, 1] (the rounding can pass 1 by an ulp). Odd by
/// construction, and exactly `x` for tiny `x`. Its operations in order, with FMA for the
/// multiply-adds in the AVX2 variant (`V`, see [`madd`]), whose vector kernel repeats them lane
/// by lane (AVX-512 has a tanh of its own).
#[inline(always)]
pub(super) fn tanh_f32<const V: u8>(x: f32) -> f32 {
    // max(−c, min(c, x)) as the vector code orders it; a NaN is put back at the end.
    let xc = (-TANH_CLAMP).max(TANH_CLAMP.min(x));
    let s = xc * xc;
    let mut p = TANH_P[3];
    let mut q = TANH_Q[3];
    for i in (0..3).rev() {
        p = madd::<V>(p, s, TANH_P[i]);
        q = madd::<V>(q, s, TANH_Q[i]);
    }
    p = madd::<V>(p, s, 1.0);
    q = madd::<V>(q, s, 1.0);
    let y = (-1.0f32).max(1.0f32.min(xc * p / q));
    if x.is_nan() {
        x
    } else {
        y
    }
}
