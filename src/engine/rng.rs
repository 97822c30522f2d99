//! A small, version-stable PRNG, so a seed gives the same bytes across releases of any crate.
//!
//! The xoshiro256 family (Blackman and Vigna, 2018) seeded through SplitMix64: one state
//! transition, its output function a type parameter. The attacks draw from xoshiro256**
//! ([`Rng`], normals by Box-Muller in f64); the racecar simulator builds its generator on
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
        // FNV-1a over the bit patterns, then mixed with the seed.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ salt.wrapping_mul(0x100_0000_01b3);
        for v in values {
            for b in v.to_bits().to_le_bytes() {
                h ^= b as u64;
                h = h.wrapping_mul(0x100_0000_01b3);
            }
        }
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

    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        loop {
            let u1 = self.uniform();
            if u1 <= f64::MIN_POSITIVE {
                continue;
            }
            let u2 = self.uniform();
            let r = (-2.0 * u1.ln()).sqrt();
            let th = std::f64::consts::TAU * u2;
            self.spare_normal = Some(r * th.sin());
            return r * th.cos();
        }
    }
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
}
