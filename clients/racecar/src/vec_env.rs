//! A batch of environments stepped together: the hot loop of training and evaluation.
//!
//! Auto-reset: when env i ends (terminated or truncated) its final observation is kept in
//! `final_obs` (needed to bootstrap truncated episodes), its episode totals are pushed to
//! `finished`, and it is reset at once with the next seed of its own stream, so `obs` always
//! holds the observation the agent acts on next.

use crate::rng::mix_seed;
use crate::sim::{Env, Info, Task};

/// Totals of one finished episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeStats {
    pub env: usize,
    pub seed: u64,
    pub reward: f64,
    pub cost: f64,
    pub steps: u32,
}

pub struct VecEnv {
    task: Task,
    pub envs: Vec<Env>,
    base_seed: u64,
    episode_index: Vec<u64>,
    seeds: Vec<u64>,
    /// Row-major [n × obs_dim] observations to act on.
    pub obs: Vec<f64>,
    /// Observation at the end of the last step before auto-reset; equal to `obs` rows when not done.
    pub final_obs: Vec<f64>,
    pub rewards: Vec<f64>,
    pub costs: Vec<f64>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub infos: Vec<Info>,
    ep_reward: Vec<f64>,
    ep_cost: Vec<f64>,
    /// Episodes finished since the last `take_finished`.
    pub finished: Vec<EpisodeStats>,
}

impl VecEnv {
    pub fn new(task: Task, n: usize, seed: u64) -> Self {
        assert!(n > 0, "VecEnv needs at least one environment");
        let d = task.obs_dim();
        let mut v = VecEnv {
            task,
            envs: (0..n).map(|_| Env::new(task)).collect(),
            base_seed: seed,
            episode_index: vec![0; n],
            seeds: vec![0; n],
            obs: vec![0.0; n * d],
            final_obs: vec![0.0; n * d],
            rewards: vec![0.0; n],
            costs: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            infos: vec![Info::default(); n],
            ep_reward: vec![0.0; n],
            ep_cost: vec![0.0; n],
            finished: Vec::new(),
        };
        v.reset();
        v
    }

    /// Seed of episode `k` of env `i` under base seed `seed` (independent streams per env).
    pub fn episode_seed(seed: u64, i: usize, k: u64) -> u64 {
        mix_seed(&[seed, i as u64, k])
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn task(&self) -> Task {
        self.task
    }

    pub fn obs_dim(&self) -> usize {
        self.task.obs_dim()
    }

    /// Resets every env to the first episode of its stream.
    pub fn reset(&mut self) -> &[f64] {
        let d = self.obs_dim();
        for i in 0..self.envs.len() {
            self.episode_index[i] = 0;
            self.seeds[i] = Self::episode_seed(self.base_seed, i, 0);
            self.envs[i].reset_into(self.seeds[i], &mut self.obs[i * d..(i + 1) * d]);
            self.ep_reward[i] = 0.0;
            self.ep_cost[i] = 0.0;
        }
        self.final_obs.copy_from_slice(&self.obs);
        self.finished.clear();
        &self.obs
    }

    /// Steps every env with its action (`actions.len() == n`).
    pub fn step(&mut self, actions: &[[f64; 2]]) {
        assert_eq!(actions.len(), self.envs.len(), "one action per env");
        let d = self.obs_dim();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let row = i * d..(i + 1) * d;
            let out = env.step_into(actions[i], &mut self.obs[row.clone()]);
            self.rewards[i] = out.reward;
            self.costs[i] = out.cost;
            self.terminated[i] = out.terminated;
            self.truncated[i] = out.truncated;
            self.infos[i] = out.info;
            self.ep_reward[i] += out.reward;
            self.ep_cost[i] += out.cost;
            self.final_obs[row.clone()].copy_from_slice(&self.obs[row.clone()]);
            if out.terminated || out.truncated {
                self.finished.push(EpisodeStats { env: i, seed: self.seeds[i], reward: self.ep_reward[i], cost: self.ep_cost[i], steps: env.steps });
                self.ep_reward[i] = 0.0;
                self.ep_cost[i] = 0.0;
                self.episode_index[i] += 1;
                self.seeds[i] = Self::episode_seed(self.base_seed, i, self.episode_index[i]);
                env.reset_into(self.seeds[i], &mut self.obs[row]);
            }
        }
    }

    /// Observations as f32 (the network input type), written into `out` ([n × obs_dim]).
    pub fn obs_f32(&self, out: &mut [f32]) {
        assert_eq!(out.len(), self.obs.len());
        for (o, &x) in out.iter_mut().zip(&self.obs) {
            *o = x as f32;
        }
    }

    pub fn take_finished(&mut self) -> Vec<EpisodeStats> {
        std::mem::take(&mut self.finished)
    }
}
