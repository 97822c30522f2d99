//! Behaviour-cloning warm start for TRPO (`racecar train --imitate-episodes N`): DAgger on a
//! memoryless teacher ([`ControllerKind::Teacher`]), then TRPO as usual from the cloned actor.
//!
//! Why: on Button the car presses the goal button nose first, and the button it just pressed is
//! usually a wrong one a step later; it blocks the car, so leaving takes ≈ 12 consecutive steps of
//! reverse (the speed servo's 0.875 m/s² limit). Gaussian exploration never strings those
//! together, every pinned step earns 0 whatever the action, and pure TRPO plateaus with the car
//! pinned in almost every episode. The teacher reverses out; cloning it gives TRPO a start that
//! already leaves, and TRPO then optimises the return as before.
//!
//! Round 0 drives with the teacher; later rounds drive with the current clone's mean action and
//! label every visited state with the teacher's action (DAgger), so the clone learns to recover
//! from its own mistakes. Each round refits the actor mean by Adam on the squared error in the
//! normalised action units ([`clipped_residual`]) over everything gathered so far. The running observation
//! normalizer is updated on every gathered observation, so TRPO continues with those statistics.

use super::nets::Adam;
use super::{ce, Result, Trainer};
use crate::controllers::{make, ControllerKind};
use crate::policy_io::ACTION_SCALE;
use crate::rng::{mix_seed, Rng};
use crate::sim::Env;
use serde::Serialize;

/// How much to clone before TRPO starts.
#[derive(Clone, Debug, PartialEq)]
pub struct ImitationConfig {
    /// Episodes gathered per round.
    pub episodes: usize,
    /// Rounds: 1 = plain behaviour cloning, more = DAgger.
    pub rounds: usize,
    /// Passes over the aggregated data per round.
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    /// The actor's log-std after cloning (the clone's mean is what was fitted; this sets how
    /// widely TRPO explores around it).
    pub log_std: f64,
}

impl Default for ImitationConfig {
    fn default() -> Self {
        ImitationConfig { episodes: 100, rounds: 4, epochs: 5, batch: 256, lr: 1e-3, log_std: -0.5 }
    }
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ImitationRound {
    pub round: usize,
    /// Who drove this round's episodes.
    pub driver: &'static str,
    /// Mean return of this round's episodes (the teacher's in round 0, the clone's after).
    pub driver_return: f64,
    /// Samples gathered so far.
    pub samples: usize,
    /// Mean squared error (normalised action units) over all samples after this round's fit.
    pub mse: f64,
}

impl Trainer {
    /// Clones the task's teacher into the actor (see the module docs). Call before the first
    /// epoch; the critic is left untouched and warms up as after `--init`.
    pub fn imitate(&mut self, ic: &ImitationConfig) -> Result<Vec<ImitationRound>> {
        let task = self.cfg.task;
        let d = task.obs_dim();
        let mut teach = make(ControllerKind::Teacher, task);
        let mut env = Env::new(task);
        let mut raw: Vec<f64> = Vec::new();
        let mut labels: Vec<f64> = Vec::new();
        let mut log = Vec::new();
        let mut rng = Rng::new(mix_seed(&[self.cfg.seed, 0x1b17]));
        let mut adam = Adam::new(self.actor.mlp.n_params(), ic.lr);
        let mut z1 = vec![0.0; d];
        for round in 0..ic.rounds.max(1) {
            let mut returns = 0.0;
            for ep in 0..ic.episodes {
                let mut obs = env.reset(mix_seed(&[self.cfg.seed, 0x1b17, round as u64, ep as u64]));
                teach.reset(0);
                loop {
                    let label = teach.act(&env, &obs);
                    self.norm.update(&obs);
                    raw.extend_from_slice(&obs);
                    labels.extend([label[0] / ACTION_SCALE[0], label[1] / ACTION_SCALE[1]]);
                    let action = if round == 0 {
                        label
                    } else {
                        self.norm.normalize(&obs, &mut z1);
                        let mu = self.actor.mlp.forward_loops(self.actor.split(&self.theta).0, &z1, 1);
                        crate::policy_io::to_env_action(&[mu[0] as f32, mu[1] as f32])
                    };
                    let out = env.step_into(action, &mut obs);
                    returns += out.reward;
                    if out.terminated || out.truncated {
                        break;
                    }
                }
            }
            let mse = self.fit_mean(&raw, &labels, 1.0, ic, &mut adam, &mut rng)?;
            log.push(ImitationRound {
                round,
                driver: if round == 0 { teach.name() } else { "clone" },
                driver_return: returns / ic.episodes.max(1) as f64,
                samples: labels.len() / 2,
                mse,
            });
            if self.cfg.verbose {
                let r = log.last().expect("just pushed");
                eprintln!("imitation round {}: {} drove (return {:.2}), {} samples, mse {:.4}", r.round, r.driver, r.driver_return, r.samples, r.mse);
            }
        }
        let mean_len = self.actor.mlp.n_params();
        for l in &mut self.theta[mean_len..] {
            *l = ic.log_std;
        }
        Ok(log)
    }

    /// Fits the actor's mean to `labels` (one row of the action's size per observation of `raw`;
    /// `bound`: the labels' saturation, see [`clipped_residual`]), the normalizer updated on those
    /// observations first; the log-std is left as it is. A warm start from another teacher than
    /// the task's controller (a PA-AD adversary's perturbations, for an SA-RL one); the critic
    /// then warms up first, as after `imitate`. Returns the mean squared error after the fit.
    pub fn clone_labels(&mut self, raw: &[f64], labels: &[f64], bound: f64, ic: &ImitationConfig) -> Result<f64> {
        let d = self.actor.mlp.in_dim();
        let a = self.actor.act_dim();
        if !raw.len().is_multiple_of(d) || labels.len() * d != raw.len() * a {
            return Err(format!("clone_labels: {} observation values and {} labels do not make rows of {d} and {a}", raw.len(), labels.len()));
        }
        for obs in raw.chunks_exact(d) {
            self.norm.update(obs);
        }
        let mut rng = Rng::new(mix_seed(&[self.cfg.seed, 0xc10e]));
        let mut adam = Adam::new(self.actor.mlp.n_params(), ic.lr);
        let mse = self.fit_mean(raw, labels, bound, ic, &mut adam, &mut rng)?;
        self.cloned = true;
        Ok(mse)
    }

    /// `ic.epochs` passes of minibatch Adam on the actor mean's squared error to `labels`
    /// (normalised with the normalizer as it is now); returns the mean squared error after.
    fn fit_mean(&mut self, raw: &[f64], labels: &[f64], bound: f64, ic: &ImitationConfig, adam: &mut Adam, rng: &mut Rng) -> Result<f64> {
        let d = self.actor.mlp.in_dim();
        let a = self.actor.act_dim();
        let n = labels.len() / a;
        let mut z = vec![0.0; raw.len()];
        self.norm.normalize(raw, &mut z);
        let mean_len = self.actor.mlp.n_params();
        let mut idx: Vec<usize> = (0..n).collect();
        let (mut xb, mut yb) = (Vec::new(), Vec::new());
        for _ in 0..ic.epochs {
            rng.shuffle(&mut idx);
            for chunk in idx.chunks(ic.batch.max(1)) {
                xb.clear();
                yb.clear();
                for &r in chunk {
                    xb.extend_from_slice(&z[r * d..(r + 1) * d]);
                    yb.extend_from_slice(&labels[a * r..a * (r + 1)]);
                }
                let p = &mut self.theta[..mean_len];
                let mu = self.actor.mlp.forward(p, &xb, chunk.len());
                // d/dμ of mean(r²) over rows and action dimensions (r: `clipped_residual`).
                let scale = 2.0 / yb.len() as f64;
                let w: Vec<f64> = mu.iter().zip(&yb).map(|(&m, &y)| scale * clipped_residual(m, y, bound)).collect();
                let g = self.actor.mlp.vjp(p, &xb, chunk.len(), &w).map_err(ce)?;
                adam.step(p, &g);
            }
        }
        let mu = self.actor.mlp.forward(&self.theta[..mean_len], &z, n);
        Ok(mu.iter().zip(labels).map(|(&m, &y)| clipped_residual(m, y, bound).powi(2)).sum::<f64>() / labels.len().max(1) as f64)
    }
}

/// `μ − y`, except 0 where the label sits at a bound (±`bound`) and μ lies beyond it, where
/// both give the same: the environment clips a victim's action to ±1, and an SA-RL label at its
/// clamp stands for a perturbation at the budget's edge. The teacher's throttle is always ±1, so
/// this lets the network push its mean past the bounds and switch between forward and reverse
/// sharply instead of averaging the two near the switch (which would stop the car).
pub fn clipped_residual(mu: f64, label: f64, bound: f64) -> f64 {
    let at_bound = bound * (1.0 - 1e-9);
    if (label >= at_bound && mu >= label) || (label <= -at_bound && mu <= label) {
        0.0
    } else {
        mu - label
    }
}

#[cfg(test)]
mod tests {
    use super::clipped_residual;

    #[test]
    fn residual_vanishes_only_beyond_a_saturated_label() {
        assert_eq!(clipped_residual(1.7, 1.0, 1.0), 0.0);
        assert_eq!(clipped_residual(-2.5, -1.0, 1.0), 0.0);
        assert_eq!(clipped_residual(0.4, 1.0, 1.0), 0.4 - 1.0);
        assert_eq!(clipped_residual(1.7, -1.0, 1.0), 2.7);
        // Labels inside the range are matched exactly, on both sides.
        assert_eq!(clipped_residual(0.9, 0.5, 1.0), 0.9 - 0.5);
        assert_eq!(clipped_residual(-0.2, 0.5, 1.0), -0.2 - 0.5);
        // A wider bound: a label past 1 but inside it is matched from both sides.
        assert_eq!(clipped_residual(3.0, 1.2, 1.9), 3.0 - 1.2);
        assert_eq!(clipped_residual(3.0, 1.9, 1.9), 0.0);
    }
}
