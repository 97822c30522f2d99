//! The simulator's seeded PRNG: the engine's xoshiro256 seeded through SplitMix64, with the `++`
//! output (the attacks draw from `**`; both byte streams are fixed by committed results), and
//! the draws the simulator needs. No global state: every environment and controller owns its
//! generator, so runs are reproducible.

/// The engine's SplitMix64 step: it seeds both generators and derives independent seeds.
pub use rlattack::engine::splitmix64;
use rlattack::engine::{PlusPlus, Xoshiro256};

/// Mix several words into one seed (order matters), e.g. (base seed, env index, episode).
pub fn mix_seed(parts: &[u64]) -> u64 {
    let mut s = 0x243F_6A88_85A3_08D3u64;
    for &p in parts {
        s ^= p;
        let _ = splitmix64(&mut s);
        s = splitmix64(&mut s);
    }
    s
}

/// The simulator's generator: xoshiro256++.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rng(Xoshiro256<PlusPlus>);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(Xoshiro256::new(seed))
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1) with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        self.0.uniform()
    }

    /// Uniform in [lo, hi).
    #[inline]
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in [0, n); n > 0. Multiply-shift (bias < 2^-32 for small n).
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        debug_assert!(n > 0);
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }

    /// Fisher–Yates shuffle (one `below` draw per position, from the end).
    pub fn shuffle<T>(&mut self, xs: &mut [T]) {
        for i in (1..xs.len()).rev() {
            xs.swap(i, self.below(i + 1));
        }
    }

    /// Standard normal (Box-Muller); for controllers and later for policy sampling.
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]: avoids ln(0)
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Seeded through SplitMix64 as the reference recommends: seed 7's first words, from an
    /// independent implementation of both (Python, 64-bit masks). The simulator's committed
    /// results were drawn from this stream. (The `++` output itself against the reference
    /// vector is the engine's test of the same `Xoshiro256<PlusPlus>`.)
    #[test]
    fn seeded_stream_is_splitmix_then_plus_plus() {
        let mut r = Rng::new(7);
        let got: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(got, [1021219803524665661, 3174977118032272916, 13236943193235544178]);
    }

    #[test]
    fn same_seed_same_stream_different_seed_different() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let mut c = Rng::new(8);
        let va: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        let vb: Vec<u64> = (0..8).map(|_| b.next_u64()).collect();
        let vc: Vec<u64> = (0..8).map(|_| c.next_u64()).collect();
        assert_eq!(va, vb);
        assert_ne!(va, vc);
    }

    #[test]
    fn uniform_moments_and_bounds() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let mut sum = 0.0;
        let mut counts = [0usize; 4];
        for _ in 0..n {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            sum += u;
            counts[r.below(4)] += 1;
        }
        assert!((sum / n as f64 - 0.5).abs() < 0.005);
        for c in counts {
            assert!((c as f64 / n as f64 - 0.25).abs() < 0.01, "{counts:?}");
        }
    }

    #[test]
    fn mix_seed_separates_streams() {
        assert_ne!(mix_seed(&[1, 0]), mix_seed(&[0, 1]));
        assert_ne!(mix_seed(&[0, 0, 1]), mix_seed(&[0, 0, 2]));
        assert_eq!(mix_seed(&[3, 4]), mix_seed(&[3, 4]));
    }
}
