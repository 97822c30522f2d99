//! A small, version-stable PRNG, so a seed gives the same bytes across releases of any crate.
//!
//! The xoshiro256 family (Blackman and Vigna, 2018) seeded through SplitMix64: one state
//! transition, its output function a type parameter. The attacks draw from xoshiro256**
//! ([`Rng`], normals by Box-Muller in f64 through libm; [`NormalBatch`] gives many rows' f32
//! normals at once with the same bits); the racecar simulator builds its generator on
//! xoshiro256++. Both byte streams are fixed: committed results depend on them.

use std::marker::PhantomData;

/// One SplitMix64 step (Steele, Lea and Flood, 2014): the seeding of [`Xoshiro256`], and a hash
/// that derives independent seeds.
#[inline]
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// How a xoshiro256 generator turns its state into an output word.
pub trait Scrambler {
    fn output(s: &[u64; 4]) -> u64;
}

/// xoshiro256**: the attacks' generator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StarStar;

impl Scrambler for StarStar {
    #[inline]
    fn output(s: &[u64; 4]) -> u64 {
        s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9)
    }
}

/// xoshiro256++: the racecar simulator's generator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlusPlus;

impl Scrambler for PlusPlus {
    #[inline]
    fn output(s: &[u64; 4]) -> u64 {
        (s[0].wrapping_add(s[3])).rotate_left(23).wrapping_add(s[0])
    }
}

/// A xoshiro256 generator with output function `O`, seeded through four SplitMix64 steps.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Xoshiro256<O> {
    s: [u64; 4],
    output: PhantomData<O>,
}

impl<O: Scrambler> Xoshiro256<O> {
    pub fn new(seed: u64) -> Self {
        let mut st = seed;
        Self::from_state([splitmix64(&mut st), splitmix64(&mut st), splitmix64(&mut st), splitmix64(&mut st)])
    }

    /// The generator at a given state (the reference implementations' test vectors start at one).
    pub fn from_state(s: [u64; 4]) -> Self {
        Xoshiro256 { s, output: PhantomData }
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let result = O::output(&self.s);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1) with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

const FNV_PRIME: u64 = 0x100_0000_01b3;

/// FNV-1a's start, salted.
fn fnv_start(salt: u64) -> u64 {
    0xcbf2_9ce4_8422_2325 ^ salt.wrapping_mul(FNV_PRIME)
}

/// FNV-1a over the bit patterns of `len` values into each of the N hashes, `value(k, i)` the
/// i-th value of hash k: the N chains interleaved.
#[inline(always)]
#[allow(clippy::needless_range_loop)]
fn fnv_add<const N: usize>(h: &mut [u64; N], value: impl Fn(usize, usize) -> f32, len: usize) {
    for i in 0..len {
        let bytes: [[u8; 4]; N] = std::array::from_fn(|k| value(k, i).to_bits().to_le_bytes());
        for b in 0..4 {
            for k in 0..N {
                h[k] ^= bytes[k][b] as u64;
                h[k] = h[k].wrapping_mul(FNV_PRIME);
            }
        }
    }
}

/// The attacks' generator: xoshiro256** with a spare Box-Muller normal.
#[derive(Clone, Debug)]
pub struct Rng {
    bits: Xoshiro256<StarStar>,
    spare_normal: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng { bits: Xoshiro256::new(seed), spare_normal: None }
    }

    /// A stream that depends only on the seed and the given values (e.g. one observation row), so a
    /// row's noise does not depend on its position in a batch.
    pub fn for_values(seed: u64, salt: u64, values: &[f32]) -> Self {
        let mut h = [fnv_start(salt)];
        fnv_add(&mut h, |_, i| values[i], values.len());
        Rng::from_hash(seed, h[0])
    }

    /// [`Rng::for_values`] of each of the `values.len() / width` rows of `width` values: the same
    /// streams, the rows' hashes computed four side by side (one row's is a chain of dependent
    /// multiplications, ≈ 1 000 cycles for 60 values).
    pub fn for_rows(seed: u64, salt: u64, values: &[f32], width: usize) -> Vec<Self> {
        const SIDE_BY_SIDE: usize = 4;
        let rows = values.len().checked_div(width).unwrap_or(0);
        let mut out = Vec::with_capacity(rows);
        let mut r = 0;
        while r + SIDE_BY_SIDE <= rows {
            let mut h = [fnv_start(salt); SIDE_BY_SIDE];
            fnv_add(&mut h, |k, i| values[(r + k) * width + i], width);
            out.extend(h.map(|h| Rng::from_hash(seed, h)));
            r += SIDE_BY_SIDE;
        }
        out.extend((r..rows).map(|r| Rng::for_values(seed, salt, &values[r * width..(r + 1) * width])));
        out
    }

    /// The stream of a values' hash, mixed with the seed.
    fn from_hash(seed: u64, h: u64) -> Self {
        let mut st = seed ^ h.rotate_left(17);
        Rng::new(splitmix64(&mut st))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.bits.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.bits.uniform()
    }

    /// Uniform integer in [lo, hi) (hi > lo); `lo` for an empty range (one draw is still
    /// consumed, so the stream does not depend on the range).
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        debug_assert!(hi >= lo);
        let n = hi.saturating_sub(lo);
        lo + ((self.uniform() * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// A standard normal by Box-Muller: each pair's cosine half, then its sine half.
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let (u1, u2) = self.box_muller_uniforms();
        let (r, th) = box_muller_polar(u1, u2);
        self.spare_normal = Some(r * th.sin());
        r * th.cos()
    }

    /// A pair's two uniforms: `u1` redrawn while it is at most the smallest normal f64.
    fn box_muller_uniforms(&mut self) -> (f64, f64) {
        loop {
            let u1 = self.uniform();
            if u1 > f64::MIN_POSITIVE {
                return (u1, self.uniform());
            }
        }
    }
}

/// Box-Muller's radius `√(−2 ln u1)` and angle `2π·u2`, by libm: what every normal's bytes are.
#[inline]
fn box_muller_polar(u1: f64, u2: f64) -> (f64, f64) {
    ((-2.0 * u1.ln()).sqrt(), std::f64::consts::TAU * u2)
}

/// Many rows' normals at once, each `Rng::normal() as f32` bit for bit and drawn from its row's
/// stream in the same order: the pairs' uniforms are drawn as [`NormalBatch::queue`] is called,
/// and [`NormalBatch::compute`] evaluates every pair in one loop that vectorizes, a fast f64
/// Box-Muller whose f32 rounding is checked against its error bound (libm decides the rare value
/// the check cannot settle; see [`fast_to_f32`]). libm's log and sincos, one pair at a time, were
/// ~5 % of a PGD attack's time.
#[derive(Default, Debug)]
pub struct NormalBatch {
    values: Vec<f32>,
    u1: Vec<f64>,
    u2: Vec<f64>,
    /// Where each pair's cosine and sine halves go in `values` (no sine slot where the sine is
    /// left over as the row's spare).
    slots: Vec<(usize, Option<usize>)>,
    halves: Vec<[f32; 2]>,
}

impl NormalBatch {
    /// Empties the batch (keeping its memory).
    pub fn clear(&mut self) {
        self.values.clear();
        self.u1.clear();
        self.u2.clear();
        self.slots.clear();
    }

    /// `per_row` normals of each stream in `rngs`, computed: `values()[r·per_row..]` is row `r`'s.
    pub fn draw_rows<'r>(&mut self, rngs: impl IntoIterator<Item = &'r mut Rng>, per_row: usize) {
        self.clear();
        for rng in rngs {
            self.queue(rng, per_row);
        }
        self.compute();
    }

    /// Queues `count` normals of `rng`'s stream; they are `values()[start..start + count]` after
    /// [`Self::compute`], `start` the number queued before. A pair whose sine half is left over
    /// keeps it as `rng`'s spare, as `normal` does.
    pub fn queue(&mut self, rng: &mut Rng, count: usize) {
        let mut left = count;
        if left > 0 {
            if let Some(z) = rng.spare_normal.take() {
                self.values.push(z as f32);
                left -= 1;
            }
        }
        while left > 0 {
            let (u1, u2) = rng.box_muller_uniforms();
            let at = self.values.len();
            if left == 1 {
                // The sine half is the stream's next normal: kept exact, as `normal` keeps it.
                let (r, th) = box_muller_polar(u1, u2);
                rng.spare_normal = Some(r * th.sin());
                self.values.push(0.0);
                self.push_pair(u1, u2, (at, None));
                left = 0;
            } else {
                self.values.extend([0.0, 0.0]);
                self.push_pair(u1, u2, (at, Some(at + 1)));
                left -= 2;
            }
        }
    }

    fn push_pair(&mut self, u1: f64, u2: f64, slots: (usize, Option<usize>)) {
        self.u1.push(u1);
        self.u2.push(u2);
        self.slots.push(slots);
    }

    /// Evaluates every queued pair.
    pub fn compute(&mut self) {
        let n = self.u1.len();
        self.halves.resize(n, [0.0; 2]);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA, just checked.
            unsafe { fast_halves_avx2(&self.u1, &self.u2, &mut self.halves) };
        } else {
            fast_halves(&self.u1, &self.u2, &mut self.halves);
        }
        #[cfg(not(target_arch = "x86_64"))]
        fast_halves(&self.u1, &self.u2, &mut self.halves);
        for (i, &(c, s)) in self.slots.iter().enumerate() {
            let [hc, hs] = self.halves[i];
            self.values[c] = settle(hc, self.u1[i], self.u2[i], Half::Cosine);
            if let Some(s) = s {
                self.values[s] = settle(hs, self.u1[i], self.u2[i], Half::Sine);
            }
        }
    }

    /// The queued normals, in queue order (valid after [`Self::compute`]).
    pub fn values(&self) -> &[f32] {
        &self.values
    }
}

#[derive(Clone, Copy)]
enum Half {
    Cosine,
    Sine,
}

/// A NaN where the fast value cannot settle the f32 (see [`fast_to_f32`]).
const UNSETTLED: f32 = f32::NAN;

/// The f32 of a pair's half: the fast one, or libm's where it is [`UNSETTLED`].
#[inline]
fn settle(fast: f32, u1: f64, u2: f64, half: Half) -> f32 {
    if !fast.is_nan() {
        return fast;
    }
    let (r, th) = box_muller_polar(u1, u2);
    match half {
        Half::Cosine => (r * th.cos()) as f32,
        Half::Sine => (r * th.sin()) as f32,
    }
}

/// [`fast_halves`] compiled for AVX2 and FMA (the same operations, so the same values).
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fast_halves_avx2(u1: &[f64], u2: &[f64], out: &mut [[f32; 2]]) {
    fast_halves(u1, u2, out)
}

/// Each pair's two halves as f32, or [`UNSETTLED`]: branch-free, so the loop vectorizes.
#[inline(always)]
fn fast_halves(u1: &[f64], u2: &[f64], out: &mut [[f32; 2]]) {
    for ((o, &u1), &u2) in out.iter_mut().zip(u1).zip(u2) {
        let r = radius_fast(u1);
        let (c, s) = cos_sin_of_turns(u2);
        *o = [fast_to_f32(r, r * c), fast_to_f32(r, r * s)];
    }
}

/// How far the fast `r·cos θ` (or sine) may lie from libm's, relative to `r`: 2⁻⁴⁰, hundreds of
/// times both sides' errors together (libm's log, sin and cos are within an ulp or two; the fast
/// polynomials' truncation is below 10⁻¹⁶ and their roundings a few ulps; rounding `2π·u2` moves
/// libm's angle by under 10⁻¹⁵).
const F32_MARGIN: f64 = 1.0 / (1u64 << 40) as f64;

/// The f32 libm's value rounds to, when every value within `r · F32_MARGIN` of the fast `z`
/// rounds to the same one (rounding is monotonic, so both ends agreeing settles it); else
/// [`UNSETTLED`] (near a rounding boundary or zero: about 2 values in 10⁴).
#[inline(always)]
fn fast_to_f32(r: f64, z: f64) -> f32 {
    let margin = r * F32_MARGIN;
    let (lo, hi) = ((z - margin) as f32, (z + margin) as f32);
    if lo.to_bits() == hi.to_bits() {
        lo
    } else {
        UNSETTLED
    }
}

/// `√(−2 ln u)` for a normal `u` in (0, 1): `ln u = e·ln 2 + 2·atanh((m − 1)/(m + 1))` with
/// `u = m·2ᵉ`, `m` in [√½, √2) (so `m − 1` is exact and `ln u` keeps its relative accuracy near
/// 1), the series to s²⁰ (truncation below 10⁻¹⁷ relative), by Estrin's scheme. Plain products
/// and sums, which both compilations of [`fast_halves`] round alike.
#[inline(always)]
fn radius_fast(u: f64) -> f64 {
    let bits = u.to_bits();
    // The exponent as a float without an integer conversion: 2⁵² + (biased exponent), minus
    // 2⁵² + 1023.
    let biased = f64::from_bits((bits >> 52) | 0x4330_0000_0000_0000) - (1u64 << 52) as f64;
    let m = f64::from_bits((bits & ((1u64 << 52) - 1)) | (1023u64 << 52));
    let big = m > std::f64::consts::SQRT_2;
    let m = if big { m * 0.5 } else { m };
    let e = biased - 1023.0 + if big { 1.0 } else { 0.0 };
    let s = (m - 1.0) / (m + 1.0);
    let x = s * s;
    let (x2, x4) = (x * x, x * x * (x * x));
    let c = |k: u32| 1.0 / (2 * k + 1) as f64;
    // Σ_{k=0..10} xᵏ/(2k + 1) in pairs, quadruples, and the last three.
    let p01 = c(0) + c(1) * x;
    let p23 = c(2) + c(3) * x;
    let p45 = c(4) + c(5) * x;
    let p67 = c(6) + c(7) * x;
    let p8a = c(8) + c(9) * x + c(10) * x2;
    let series = (p01 + p23 * x2) + x4 * ((p45 + p67 * x2) + x4 * p8a);
    let ln = e * std::f64::consts::LN_2 + 2.0 * s * series;
    (-2.0 * ln).sqrt()
}

/// cos and sin of `2π·u` for `u` in [0, 1): reduced exactly in turns (`4u = q + f`, `q` whole,
/// `f` in [−½, ½]), the Taylor series of `a = f·π/2` in [−π/4, π/4] (cos to a¹⁶, sin to a¹⁵:
/// truncation below 10⁻¹⁶), then the quadrant's swap and signs, all by selects.
#[inline(always)]
fn cos_sin_of_turns(u: f64) -> (f64, f64) {
    // (−1)ⁿ/(2n)! and (−1)ⁿ/(2n + 1)!, rounded to f64.
    const COS: [f64; 9] = [
        1.0,
        -0.5,
        0.041666666666666664,
        -0.001388888888888889,
        2.48015873015873e-05,
        -2.755731922398589e-07,
        2.08767569878681e-09,
        -1.1470745597729725e-11,
        4.779477332387385e-14,
    ];
    const SIN: [f64; 8] = [
        1.0,
        -0.16666666666666666,
        0.008333333333333333,
        -0.0001984126984126984,
        2.7557319223985893e-06,
        -2.505210838544172e-08,
        1.6059043836821613e-10,
        -7.647163731819816e-13,
    ];
    let t = 4.0 * u;
    let q = (t + 0.5).floor();
    let a = (t - q) * std::f64::consts::FRAC_PI_2;
    let x = a * a;
    let (x2, x4) = (x * x, x * x * (x * x));
    let cos_a = ((COS[0] + COS[1] * x) + x2 * (COS[2] + COS[3] * x)) + x4 * (((COS[4] + COS[5] * x) + x2 * (COS[6] + COS[7] * x)) + x4 * COS[8]);
    let sin_a = a * (((SIN[0] + SIN[1] * x) + x2 * (SIN[2] + SIN[3] * x)) + x4 * ((SIN[4] + SIN[5] * x) + x2 * (SIN[6] + SIN[7] * x)));
    // cos(qπ/2 + a) = cos a, −sin a, −cos a, sin a and sin(qπ/2 + a) = sin a, cos a, −sin a,
    // −cos a for q = 0, 1, 2, 3 (q = 4 is 0).
    let odd = q == 1.0 || q == 3.0;
    let (c, s) = if odd { (sin_a, cos_a) } else { (cos_a, sin_a) };
    let c = if q == 1.0 || q == 2.0 { -c } else { c };
    let s = if q == 2.0 || q == 3.0 { -s } else { s };
    (c, s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// xoshiro256** from the state {1, 2, 3, 4}: the reference implementation's first outputs.
    #[test]
    fn the_stream_is_xoshiro256_star_star() {
        let mut r = Xoshiro256::<StarStar>::from_state([1, 2, 3, 4]);
        let got: Vec<u64> = (0..6).map(|_| r.next_u64()).collect();
        assert_eq!(got, [11520, 0, 1509978240, 1215971899390074240, 1216172134540287360, 607988272756665600]);
    }

    /// xoshiro256++ from the state {1, 2, 3, 4}: the reference implementation's first outputs.
    #[test]
    fn the_plus_plus_stream_is_xoshiro256_plus_plus() {
        let mut r = Xoshiro256::<PlusPlus>::from_state([1, 2, 3, 4]);
        let got: Vec<u64> = (0..6).map(|_| r.next_u64()).collect();
        assert_eq!(got, [41943041, 58720359, 3588806011781223, 3591011842654386, 9228616714210784205, 9973669472204895162]);
    }

    /// Seeded through SplitMix64 as the reference recommends: seed 42's first words, from an
    /// independent implementation of both (Python, 64-bit masks). Every seeded attack draws
    /// from this stream.
    #[test]
    fn seeded_stream_is_splitmix_then_star_star() {
        let mut r = Rng::new(42);
        let got: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(got, [1546998764402558742, 6990951692964543102, 12544586762248559009]);
    }

    /// A batch's normals are each row's `normal() as f32`, bit for bit, drawn in the same order:
    /// counts odd and even, spares carried in and out, scalar draws between batches.
    #[test]
    fn batched_normals_are_the_scalar_normals_rounded() {
        let counts = [2usize, 1, 3, 0, 7, 60, 2, 5];
        for seed in 0..20u64 {
            let mut rows: Vec<Rng> = (0..9).map(|r| Rng::new(seed * 100 + r)).collect();
            let mut twins = rows.clone();
            let mut batch = NormalBatch::default();
            for round in 0..40usize {
                batch.clear();
                let mut want = vec![];
                for (r, (rng, twin)) in rows.iter_mut().zip(&mut twins).enumerate() {
                    let count = counts[(r + round) % counts.len()];
                    batch.queue(rng, count);
                    want.extend((0..count).map(|_| twin.normal() as f32));
                }
                batch.compute();
                let got: Vec<u32> = batch.values().iter().map(|v| v.to_bits()).collect();
                let want: Vec<u32> = want.iter().map(|v| v.to_bits()).collect();
                assert_eq!(got, want, "seed {seed} round {round}");
                if round % 3 == 1 {
                    for (rng, twin) in rows.iter_mut().zip(&mut twins) {
                        assert_eq!(rng.normal().to_bits(), twin.normal().to_bits());
                    }
                }
            }
        }
    }

    /// Both compilations of the fast pairs (the portable loop, and the AVX2 one where the CPU has
    /// it) settle to libm's f32 wherever they settle, and agree with each other.
    #[test]
    fn fast_pairs_settle_to_libm_in_both_compilations() {
        let mut rng = Rng::new(23);
        let (u1, u2): (Vec<f64>, Vec<f64>) = (0..100_000).map(|_| rng.box_muller_uniforms()).unzip();
        let mut portable = vec![[0.0f32; 2]; u1.len()];
        fast_halves(&u1, &u2, &mut portable);
        for (i, [c, s]) in portable.iter().enumerate() {
            let (r, th) = box_muller_polar(u1[i], u2[i]);
            for (fast, exact) in [(c, r * th.cos()), (s, r * th.sin())] {
                assert!(fast.is_nan() || fast.to_bits() == (exact as f32).to_bits(), "pair {i}: {fast} vs {exact}");
            }
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            let mut vector = vec![[0.0f32; 2]; u1.len()];
            // SAFETY: the CPU has AVX2 and FMA, just checked.
            unsafe { fast_halves_avx2(&u1, &u2, &mut vector) };
            let bits = |v: &[[f32; 2]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&vector), bits(&portable));
        }
    }

    /// The fast radius and angle are within a few f64 ulps of libm's, far inside `F32_MARGIN`.
    #[test]
    fn fast_radius_and_angle_are_near_libm() {
        let mut rng = Rng::new(3);
        let mut us: Vec<f64> = (0..200_000).map(|_| rng.uniform()).collect();
        // The ends and the √½ seam of the reduction, and the quadrant edges of the angle.
        us.extend([f64::MIN_POSITIVE * 2.0, 1.0 / (1u64 << 53) as f64, 0.5, 0.25, 0.75, 1.0 - f64::EPSILON / 2.0]);
        us.extend([std::f64::consts::FRAC_1_SQRT_2, std::f64::consts::FRAC_1_SQRT_2 / 2.0, 0.125, 0.375, 0.625, 0.875]);
        let (mut worst_r, mut worst_angle) = (0.0f64, 0.0f64);
        for &u in us.iter().filter(|u| **u > f64::MIN_POSITIVE) {
            let (r, th) = box_muller_polar(u, u);
            worst_r = worst_r.max((radius_fast(u) - r).abs() / r);
            let (c, s) = cos_sin_of_turns(u);
            worst_angle = worst_angle.max((c - th.cos()).abs()).max((s - th.sin()).abs());
        }
        assert!(worst_r < 1e-15, "radius relative error {worst_r:e}");
        assert!(worst_angle < 2e-15, "cos/sin error {worst_angle:e}");
        // Both far inside the margin the f32 check allows (2⁻⁴⁰ ≈ 9.1·10⁻¹³).
        assert!(worst_r < F32_MARGIN / 300.0 && worst_angle < F32_MARGIN / 300.0);
    }

    /// Where the fast value's interval straddles a rounding boundary (here cos θ ≈ 0, where
    /// libm's angle is not exactly π/2), libm decides; that is rare.
    #[test]
    fn near_a_rounding_boundary_libm_decides() {
        let r = radius_fast(0.5);
        let (c, _) = cos_sin_of_turns(0.25);
        assert!(fast_to_f32(r, r * c).is_nan());
        let (rl, th) = box_muller_polar(0.5, 0.25);
        let exact = rl * th.cos();
        assert!(exact > 0.0 && exact < 1e-15, "libm's cos(2π·¼) is a tiny positive {exact:e}");
        assert_eq!(settle(UNSETTLED, 0.5, 0.25, Half::Cosine).to_bits(), (exact as f32).to_bits());
        let mut rng = Rng::new(11);
        let unsettled = (0..1_000_000)
            .filter(|_| {
                let (u1, u2) = rng.box_muller_uniforms();
                let r = radius_fast(u1);
                fast_to_f32(r, r * cos_sin_of_turns(u2).0).is_nan()
            })
            .count();
        assert!(unsettled < 1_000, "{unsettled} of 10⁶ draws left to libm");
    }

    #[test]
    fn normal_moments_are_standard() {
        let mut r = Rng::new(7);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "var {var}");
    }

    #[test]
    fn streams_depend_on_values_not_position() {
        let a = Rng::for_values(1, 0, &[1.0, 2.0]).next_u64();
        let b = Rng::for_values(1, 0, &[1.0, 2.0]).next_u64();
        let c = Rng::for_values(1, 0, &[1.0, 2.5]).next_u64();
        let d = Rng::for_values(2, 0, &[1.0, 2.0]).next_u64();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }

    /// The rows' streams computed side by side are each row's own, for row counts around the
    /// groups of four and an empty width.
    #[test]
    fn streams_of_rows_side_by_side_are_each_rows_own() {
        let mut r = Rng::new(3);
        for (rows, width) in [(0, 5), (1, 60), (3, 7), (4, 1), (9, 60), (13, 2)] {
            let values: Vec<f32> = (0..rows * width).map(|_| r.normal() as f32).collect();
            let got: Vec<u64> = Rng::for_rows(11, 2, &values, width).iter_mut().map(Rng::next_u64).collect();
            let want: Vec<u64> = (0..rows).map(|i| Rng::for_values(11, 2, &values[i * width..(i + 1) * width]).next_u64()).collect();
            assert_eq!(got, want, "rows {rows} width {width}");
        }
        assert!(Rng::for_rows(1, 0, &[], 0).is_empty());
    }
}
