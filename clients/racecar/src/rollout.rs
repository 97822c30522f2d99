//! Episode rollouts of a controller and throughput measurement.

use crate::controllers::{make, sampling_seed, Controller, ControllerKind, PolicyController, RandomController};
use crate::sim::{Env, Task};
use crate::vec_env::VecEnv;
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct RolloutReport {
    pub task: String,
    pub controller: String,
    pub episodes: usize,
    /// Total env steps over all episodes.
    pub steps: u64,
    pub reward_mean: f64,
    /// Population standard deviation (ddof = 0) over episodes.
    pub reward_std: f64,
    pub cost_mean: f64,
    pub cost_std: f64,
    pub seed: u64,
}

/// Mean and population standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
    (m, v.sqrt())
}

/// Runs one episode from `seed`; returns (return, cost, steps).
pub fn run_episode(env: &mut Env, ctrl: &mut dyn Controller, seed: u64) -> (f64, f64, u32) {
    let mut obs = env.reset(seed);
    // Controller randomness is its own stream, separate from the layout's.
    ctrl.reset(sampling_seed(seed));
    let (mut r, mut c) = (0.0, 0.0);
    loop {
        let a = ctrl.act(env, &obs);
        let out = env.step_into(a, &mut obs);
        r += out.reward;
        c += out.cost;
        if out.terminated || out.truncated {
            return (r, c, env.steps);
        }
    }
}

/// Episode `i` uses seed `seed + i` (as `env.reset(seed=s)` with consecutive seeds in Python).
pub fn rollout_with(task: Task, ctrl: &mut dyn Controller, episodes: usize, seed: u64) -> (RolloutReport, Vec<(f64, f64)>) {
    let mut env = Env::new(task);
    let mut per = Vec::with_capacity(episodes);
    let mut steps = 0u64;
    for i in 0..episodes {
        let (r, c, n) = run_episode(&mut env, ctrl, seed.wrapping_add(i as u64));
        per.push((r, c));
        steps += n as u64;
    }
    let rs: Vec<f64> = per.iter().map(|p| p.0).collect();
    let cs: Vec<f64> = per.iter().map(|p| p.1).collect();
    let (reward_mean, reward_std) = mean_std(&rs);
    let (cost_mean, cost_std) = mean_std(&cs);
    let rep = RolloutReport {
        task: task.name().to_string(),
        controller: ctrl.name().to_string(),
        episodes,
        steps,
        reward_mean,
        reward_std,
        cost_mean,
        cost_std,
        seed,
    };
    (rep, per)
}

pub fn rollout(task: Task, kind: ControllerKind, episodes: usize, seed: u64) -> RolloutReport {
    let mut ctrl = make(kind, task);
    rollout_with(task, ctrl.as_mut(), episodes, seed).0
}

/// Episodes of a saved policy (deterministic mean action, or sampled with `stochastic`), in-process.
pub fn rollout_policy(task: Task, policy: &std::path::Path, episodes: usize, seed: u64, stochastic: bool) -> Result<RolloutReport, String> {
    let mut ctrl = PolicyController::from_file(policy, task, stochastic)?;
    Ok(rollout_with(task, &mut ctrl, episodes, seed).0)
}

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub task: String,
    /// Env steps per second of one `Env` (random actions, auto-reset), single thread.
    pub single_env_steps_per_s: f64,
    pub single_env_steps: u64,
    pub vec_envs: usize,
    /// Env steps per second summed over the `VecEnv` batch, single thread.
    pub vec_env_steps_per_s: f64,
    pub vec_env_steps: u64,
    pub resets_included: bool,
    pub profile: &'static str,
}

/// Measures throughput for about `secs` seconds per mode. Actions are random (drawn outside
/// the timed loop's env code but inside the loop, as a policy would be).
pub fn bench(task: Task, n_envs: usize, secs: f64, seed: u64) -> BenchReport {
    let mut env = Env::new(task);
    let mut obs = env.reset(seed);
    let mut ctrl = RandomController::new(seed ^ 0xBE);
    let mut steps = 0u64;
    let mut ep = 0u64;
    let t0 = Instant::now();
    loop {
        for _ in 0..1000 {
            let a = ctrl.act(&env, &obs);
            let o = env.step_into(a, &mut obs);
            if o.terminated || o.truncated {
                ep += 1;
                env.reset_into(seed.wrapping_add(ep), &mut obs);
            }
        }
        steps += 1000;
        if t0.elapsed().as_secs_f64() >= secs {
            break;
        }
    }
    let single = steps as f64 / t0.elapsed().as_secs_f64();

    let mut venv = VecEnv::new(task, n_envs, seed);
    let mut actions = vec![[0.0; 2]; n_envs];
    let mut vsteps = 0u64;
    let t1 = Instant::now();
    loop {
        for _ in 0..50 {
            for (i, a) in actions.iter_mut().enumerate() {
                *a = ctrl.act(&venv.envs[i], &[]);
            }
            venv.step(&actions);
            venv.finished.clear();
        }
        vsteps += 50 * n_envs as u64;
        if t1.elapsed().as_secs_f64() >= secs {
            break;
        }
    }
    let vec_rate = vsteps as f64 / t1.elapsed().as_secs_f64();
    BenchReport {
        task: task.name().to_string(),
        single_env_steps_per_s: single,
        single_env_steps: steps,
        vec_envs: n_envs,
        vec_env_steps_per_s: vec_rate,
        vec_env_steps: vsteps,
        resets_included: true,
        profile: if cfg!(debug_assertions) { "debug" } else { "release" },
    }
}
