//! A small, version-stable PRNG, so a seed gives the same bytes across releases of any crate.
//!
//! xoshiro256** seeded through SplitMix64; normals by Box-Muller in f64.

#[derive(Clone, Debug)]
pub struct Rng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

/// One SplitMix64 step (Steele, Lea and Flood, 2014): the seeding of [`Rng`], and a hash that
/// derives independent seeds.
#[inline]
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The state transition of the xoshiro256 family (Blackman and Vigna, 2018), shared by this
/// generator (the `**` output) and the racecar simulator's (`++`).
#[inline]
pub fn xoshiro256_advance(s: &mut [u64; 4]) {
    let t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = s[3].rotate_left(45);
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut st = seed;
        let s = [splitmix64(&mut st), splitmix64(&mut st), splitmix64(&mut st), splitmix64(&mut st)];
        Rng { s, spare_normal: None }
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
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        xoshiro256_advance(&mut self.s);
        result
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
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
        let mut r = Rng { s: [1, 2, 3, 4], spare_normal: None };
        let got: Vec<u64> = (0..6).map(|_| r.next_u64()).collect();
        assert_eq!(got, [11520, 0, 1509978240, 1215971899390074240, 1216172134540287360, 607988272756665600]);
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
