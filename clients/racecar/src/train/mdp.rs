//! What the TRPO trainer steps: a batch of environments seen through the agent's eyes. The
//! racecar itself is one ([`VecEnv`]: the agent drives); the adversarial MDP of
//! [`super::adversary`] is another (the agent perturbs what a fixed victim sees).

use super::Result;
use crate::policy_io::to_env_action;
use crate::vec_env::{EpisodeStats, VecEnv};

pub trait Mdp {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// Row-major `[len × obs_dim]` observations the agent acts on next.
    fn obs(&self) -> &[f64];
    /// Each environment's observation at the end of the last step, before any auto-reset.
    fn final_obs(&self) -> &[f64];
    /// One step with the agent's actions (`[len × act_dim]`, in the actor's own units).
    fn step(&mut self, actions: &[f64]) -> Result<()>;
    /// The agent's reward in the last step, per environment.
    fn rewards(&self) -> &[f64];
    fn terminated(&self) -> &[bool];
    fn truncated(&self) -> &[bool];
    /// Episodes finished since the last call, with the racecar's own reward and cost.
    fn take_finished(&mut self) -> Vec<EpisodeStats>;
    /// The agent's return in one finished episode (what training maximises).
    fn agent_return(&self, e: &EpisodeStats) -> f64;
}

/// The driving agent: its actions are the normalised [-1, 1]² units of [`crate::policy_io`].
impl Mdp for VecEnv {
    fn len(&self) -> usize {
        VecEnv::len(self)
    }
    fn obs_dim(&self) -> usize {
        VecEnv::obs_dim(self)
    }
    fn act_dim(&self) -> usize {
        2
    }
    fn obs(&self) -> &[f64] {
        &self.obs
    }
    fn final_obs(&self) -> &[f64] {
        &self.final_obs
    }
    fn step(&mut self, actions: &[f64]) -> Result<()> {
        let acts: Vec<[f64; 2]> = actions.chunks_exact(2).map(|a| to_env_action(&[a[0] as f32, a[1] as f32])).collect();
        VecEnv::step(self, &acts);
        Ok(())
    }
    fn rewards(&self) -> &[f64] {
        &self.rewards
    }
    fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    fn truncated(&self) -> &[bool] {
        &self.truncated
    }
    fn take_finished(&mut self) -> Vec<EpisodeStats> {
        VecEnv::take_finished(self)
    }
    fn agent_return(&self, e: &EpisodeStats) -> f64 {
        e.reward
    }
}
