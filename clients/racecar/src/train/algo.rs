//! The pieces of TRPO that are plain numerics: OmniSafe's running observation normalizer,
//! generalised advantage estimation and the conjugate-gradient solver.

/// OmniSafe's `Normalizer` (Chan et al. parallel update, std floored at 0.01, clip 5).
#[derive(Clone, Debug)]
pub struct RunningNorm {
    pub mean: Vec<f64>,
    pub sumsq: Vec<f64>,
    pub count: u64,
    pub clip: f64,
}

impl RunningNorm {
    pub fn new(dim: usize, clip: f64) -> Self {
        RunningNorm { mean: vec![0.0; dim], sumsq: vec![0.0; dim], count: 0, clip }
    }

    /// Starts from a saved mean/std as if they came from `count` samples.
    pub fn from_stats(mean: &[f64], std: &[f64], count: u64, clip: f64) -> Self {
        let sumsq = std.iter().map(|s| s * s * (count.max(2) - 1) as f64).collect();
        RunningNorm { mean: mean.to_vec(), sumsq, count, clip }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Pushes a batch (row-major, `dim` columns).
    pub fn update(&mut self, x: &[f64]) {
        let d = self.dim();
        let nb = (x.len() / d) as u64;
        if nb == 0 {
            return;
        }
        let mut bm = vec![0.0; d];
        for r in x.chunks(d) {
            for (m, v) in bm.iter_mut().zip(r) {
                *m += v;
            }
        }
        bm.iter_mut().for_each(|m| *m /= nb as f64);
        let mut bs = vec![0.0; d];
        for r in x.chunks(d) {
            for i in 0..d {
                bs[i] += (r[i] - bm[i]).powi(2);
            }
        }
        if self.count == 0 {
            self.mean = bm;
            self.sumsq = bs;
            self.count = nb;
            return;
        }
        let n = self.count + nb;
        for i in 0..d {
            let delta = bm[i] - self.mean[i];
            self.mean[i] += delta * nb as f64 / n as f64;
            self.sumsq[i] += bs[i] + delta * delta * (self.count as f64) * (nb as f64) / n as f64;
        }
        self.count = n;
    }

    pub fn std(&self) -> Vec<f64> {
        if self.count < 2 {
            return vec![1.0; self.dim()];
        }
        self.sumsq.iter().map(|s| (s / (self.count - 1) as f64).sqrt().max(0.01)).collect()
    }

    /// `clamp((x − mean)/std, ±clip)`; identity while fewer than two samples were seen (as OmniSafe).
    pub fn normalize(&self, x: &[f64], out: &mut [f64]) {
        if self.count <= 1 {
            out.copy_from_slice(x);
            return;
        }
        let std = self.std();
        let d = self.dim();
        for (i, (o, v)) in out.iter_mut().zip(x).enumerate() {
            let j = i % d;
            *o = ((v - self.mean[j]) / std[j]).clamp(-self.clip, self.clip);
        }
    }
}

/// GAE(γ, λ) over one env's consecutive steps. `next_values[t]` is the value of the state after
/// step t: 0 after a termination, V(final observation) after a truncation, V(s_{t+1}) otherwise
/// (and the bootstrap at the end of the buffer); `ends[t]` marks a step that ended its episode,
/// where the recursion restarts. Returns (advantages, value targets = advantages + values).
pub fn gae(rewards: &[f64], values: &[f64], next_values: &[f64], ends: &[bool], gamma: f64, lam: f64) -> (Vec<f64>, Vec<f64>) {
    let t = rewards.len();
    let mut adv = vec![0.0; t];
    let mut run = 0.0;
    for i in (0..t).rev() {
        if ends[i] {
            run = 0.0;
        }
        let delta = rewards[i] + gamma * next_values[i] - values[i];
        run = delta + gamma * lam * run;
        adv[i] = run;
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Conjugate gradient for `A x = b` with `A` symmetric positive definite, given as a product;
/// at most `iters` iterations, stopping when the residual norm is below 1e-10 (OmniSafe's loop).
pub fn conjugate_gradient<E>(mut a: impl FnMut(&[f64]) -> Result<Vec<f64>, E>, b: &[f64], iters: usize) -> Result<Vec<f64>, E> {
    let mut x = vec![0.0; b.len()];
    let mut r = b.to_vec();
    let mut p = b.to_vec();
    let mut rr = dot(&r, &r);
    for _ in 0..iters {
        if rr.sqrt() < 1e-10 {
            break;
        }
        let ap = a(&p)?;
        let alpha = rr / (dot(&p, &ap) + 1e-12);
        for i in 0..x.len() {
            x[i] += alpha * p[i];
            r[i] -= alpha * ap[i];
        }
        let rr_new = dot(&r, &r);
        let mu = rr_new / rr;
        for i in 0..p.len() {
            p[i] = r[i] + mu * p[i];
        }
        rr = rr_new;
    }
    Ok(x)
}
