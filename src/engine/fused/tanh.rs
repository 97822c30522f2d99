//! tanh: the scalar function whose bits the portable and AVX2 variants give.

/// tanh to within a few f32 ulps, branch-free so the loops over it vectorize.
///
/// tanh|x| = −expm1(−2|x|) / (2 + expm1(−2|x|)); expm1 by range reduction t = n·ln2 + r and
/// expm1(t) = 2ⁿ·expm1(r) + (2ⁿ − 1), which keeps full relative accuracy near 0 (n = 0 there).
#[inline(always)]
pub(super) fn tanh_f32(x: f32) -> f32 {
    let t = -2.0 * x.abs().min(9.0);
    // Round t·log2(e) to the nearest integer n with the 1.5·2²³ trick: the integer lands in the
    // low mantissa bits, so 2ⁿ is built with integer ops (an `as i32` cast would not vectorize).
    const MAGIC: f32 = 12_582_912.0;
    let shifted = t * std::f32::consts::LOG2_E + MAGIC;
    let n = shifted - MAGIC;
    let r = t - n * 0.693_145_75 - n * 1.428_606_8e-6;
    // expm1(r) = r + r²/2 + ... + r⁸/8!, |r| ≤ ln2/2.
    let mut q = 1.0 / 40320.0f32;
    q = q * r + 1.0 / 5040.0;
    q = q * r + 1.0 / 720.0;
    q = q * r + 1.0 / 120.0;
    q = q * r + 1.0 / 24.0;
    q = q * r + 1.0 / 6.0;
    q = q * r + 0.5;
    q = q * r * r + r;
    let two_n = f32::from_bits((shifted.to_bits().wrapping_sub(MAGIC.to_bits()).wrapping_add(127)) << 23);
    let em1 = two_n * q + (two_n - 1.0);
    let y = (-em1 / (2.0 + em1)).copysign(x);
    // Keep NaN a NaN (min() above would have turned it into 9).
    if x.is_nan() {
        x
    } else {
        y
    }
}
