//! TRPO training of the racecar policies as the paper trained them (OmniSafe's TRPO settings),
//! clean or against PGD-perturbed observations (the paper's defended agents).
//!
//! One epoch: roll the stochastic policy in a [`VecEnv`] for `epoch_steps` steps (the running
//! observation normalizer updated on every clean observation, as OmniSafe's `ObsNormalize`), GAE,
//! one natural-gradient step (conjugate gradient on Fisher-vector products, a backtracking line
//! search under the KL limit), then minibatch Adam on the critic. Actions are Gaussian in the
//! normalised [-1, 1]² units of [`crate::policy_io`]: the unclipped sample is what the log-prob is
//! taken of, the clipped scaled one is what the car gets.

pub mod adversary;
pub mod algo;
pub mod imitate;
pub mod mdp;
pub mod nets;
pub mod plot;

use crate::rng::Rng;
use crate::sim::Task;
use crate::vec_env::VecEnv;
use algo::{conjugate_gradient, dot, gae, RunningNorm};
use mdp::Mdp;
use nets::{clip_grad_norm, Actor, ActorBatch, Adam, Mlp};
use rlattack::engine::attack::{run_attack, AttackConfig, AttackKind};
use rlattack::engine::model::{Activation, Dense, Head, LogStd, Normalizer, PolicyModel, Provenance};
use rlattack::engine::Backend;
use rlattack::engine::LoadedPolicy;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;

pub type Result<T> = std::result::Result<T, String>;

fn ce(e: candle_core::Error) -> String {
    format!("candle: {e}")
}

/// PGD adversarial training: every observation the agent acts on is PGD-perturbed.
#[derive(Clone, Debug)]
pub struct Adversary {
    pub iterations: u64,
    /// L∞ budget in the policy's normalized input units.
    pub epsilon: f64,
}

#[derive(Clone, Debug)]
pub struct TrainConfig {
    pub task: Task,
    pub steps: u64,
    pub envs: usize,
    pub epoch_steps: usize,
    pub seed: u64,
    pub adversary: Option<Adversary>,
    /// Threads for the PGD attack during rollouts (candle's matmuls follow RAYON_NUM_THREADS).
    pub threads: usize,
    /// Deterministic clean evaluation (and a checkpoint written) every this many epochs.
    pub eval_every: usize,
    pub eval_episodes: usize,
    pub hidden: Vec<usize>,
    pub gamma: f64,
    pub lam: f64,
    pub target_kl: f64,
    pub cg_iters: usize,
    pub cg_damping: f64,
    pub ls_steps: usize,
    /// Fisher-vector products use every k-th sample of the batch (as baselines' TRPO does with 5).
    pub fvp_sample_freq: usize,
    pub ls_decay: f64,
    pub critic_iters: usize,
    pub batch: usize,
    pub critic_lr: f64,
    pub max_grad_norm: f64,
    pub critic_l2: f64,
    pub obs_clip: f64,
    /// The actor's log-std at the start of a fresh run (OmniSafe's 0: std 1).
    pub init_log_std: f64,
    /// Continue from this policy (actor and normalizer; the critic starts fresh).
    pub init: Option<PolicyModel>,
    pub init_name: Option<String>,
    /// Epochs at the start of a continued run (`init`) that train only the fresh critic.
    pub critic_warmup_epochs: usize,
    /// Behaviour-cloning warm start before TRPO ([`imitate`]); `None`: TRPO from scratch (or `init`).
    pub imitation: Option<imitate::ImitationConfig>,
    /// Write `output` only when an evaluation beats the best so far (checkpoint selection).
    pub keep_best: bool,
    pub verbose: bool,
}

impl TrainConfig {
    /// The paper's / OmniSafe's TRPO settings; epochs of 20 000 steps with one episode per env.
    pub fn new(task: Task) -> Self {
        let envs = 20_000 / task.max_episode_steps() as usize;
        TrainConfig {
            task,
            steps: 2_000_000,
            envs,
            epoch_steps: 20_000,
            seed: 0,
            adversary: None,
            threads: 1,
            eval_every: 10,
            eval_episodes: 20,
            hidden: vec![64, 64],
            gamma: 0.99,
            lam: 0.95,
            target_kl: 0.01,
            cg_iters: 20,
            cg_damping: 0.1,
            ls_steps: 15,
            fvp_sample_freq: 4,
            ls_decay: 0.8,
            critic_iters: 10,
            batch: 128,
            critic_lr: 1e-3,
            max_grad_norm: 50.0,
            critic_l2: 0.001,
            obs_clip: 5.0,
            init_log_std: 0.0,
            init: None,
            init_name: None,
            critic_warmup_epochs: 2,
            imitation: None,
            keep_best: false,
            verbose: true,
        }
    }

    pub fn algorithm(&self) -> String {
        match &self.adversary {
            None => "TRPO".into(),
            Some(a) => format!("TRPO+PGD-{} adversarial", a.iterations),
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub steps: u64,
    /// Mean return of the training episodes that ended this epoch (stochastic, attacked if adversarial).
    pub train_return: Option<f64>,
    pub train_cost: Option<f64>,
    /// Deterministic clean return when this epoch was evaluated.
    pub eval_return: Option<f64>,
    pub kl: f64,
    pub entropy: f64,
    pub step_frac: f64,
    pub value_loss: f64,
    pub time_s: f64,
    /// Seconds in rollout (attack included), actor update, critic update.
    pub time_split_s: [f64; 3],
}

#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub task: String,
    pub algorithm: String,
    pub steps: u64,
    pub seed: u64,
    pub clean_return: f64,
    pub clean_return_std: f64,
    pub clean_cost: f64,
    pub eval_episodes: usize,
    pub wall_time_s: f64,
    /// The behaviour-cloning rounds before TRPO (empty without `--imitate-episodes`).
    pub imitation: Vec<imitate::ImitationRound>,
    /// The clone's deterministic clean return right after the warm start (its evaluation episodes).
    pub warm_start_return: Option<f64>,
    pub epochs: Vec<EpochLog>,
}

pub struct Trainer {
    pub cfg: TrainConfig,
    pub actor: Actor,
    pub theta: Vec<f64>,
    pub critic: Mlp,
    pub phi: Vec<f64>,
    adam: Adam,
    pub norm: RunningNorm,
    venv: Box<dyn Mdp>,
    rng: Rng,
    pub steps_done: u64,
    pub epochs: Vec<EpochLog>,
    started: Instant,
    /// The actor's mean was fitted by [`Trainer::clone_labels`] (the critic then warms up first).
    cloned: bool,
}

/// Per-epoch data, row `t·n + env`.
struct Rollout {
    z_act: Vec<f64>,
    z_clean: Vec<f64>,
    act: Vec<f64>,
    logp: Vec<f64>,
    rew: Vec<f64>,
    term: Vec<bool>,
    trunc: Vec<bool>,
    /// (row, normalized final observation) of truncated steps, for bootstrapping.
    final_z: Vec<(usize, Vec<f64>)>,
    last_z: Vec<f64>,
    returns: Vec<f64>,
    costs: Vec<f64>,
}

impl Trainer {
    /// A trainer of a racecar policy (the agent drives `cfg.envs` cars).
    pub fn new(cfg: TrainConfig) -> Result<Self> {
        let venv = VecEnv::new(cfg.task, cfg.envs, cfg.seed);
        Self::with_mdp(cfg, Box::new(venv))
    }

    /// A trainer of an agent in `venv` (its observation and action sizes are the agent's).
    pub fn with_mdp(cfg: TrainConfig, venv: Box<dyn Mdp>) -> Result<Self> {
        let d = venv.obs_dim();
        let actor = Actor::new(d, &cfg.hidden, venv.act_dim());
        let mut cs = vec![d];
        cs.extend_from_slice(&cfg.hidden);
        cs.push(1);
        let critic = Mlp::new(&cs);
        let mut rng = Rng::new(crate::rng::mix_seed(&[cfg.seed, 0x0072_706f]));
        let mut theta = actor.init(&mut rng);
        let phi = critic.init(&mut rng);
        theta[actor.mlp.n_params()..].fill(cfg.init_log_std);
        let mut norm = RunningNorm::new(d, cfg.obs_clip);
        if let Some(m) = &cfg.init {
            theta = theta_of_model(m, &actor)?;
            if let Some(n) = &m.normalizer {
                let f = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<f64>>();
                // Weighted like the ~1e6 samples it came from, so it keeps adapting slowly.
                norm = RunningNorm::from_stats(&f(&n.mean), &f(&n.std), 1_000_000, cfg.obs_clip);
            }
        }
        let adam = Adam::new(critic.n_params(), cfg.critic_lr);
        let t = Trainer {
            actor,
            theta,
            critic,
            phi,
            adam,
            norm,
            venv,
            rng,
            steps_done: 0,
            epochs: Vec::new(),
            started: Instant::now(),
            cfg,
            cloned: false,
        };
        // A bad adversary (ε, iterations) is refused here, before any training.
        if let Some(adv) = &t.cfg.adversary {
            t.attack_config(adv, &t.export_model())?;
        }
        Ok(t)
    }

    /// The current policy in rlattack's model form (f32, normalizer frozen at its current stats).
    pub fn export_model(&self) -> PolicyModel {
        let (p, ls) = self.actor.split(&self.theta);
        let layers = self
            .actor
            .mlp
            .layers()
            .into_iter()
            .map(|(off, i, o)| {
                let w = p[off..off + i * o].iter().map(|x| *x as f32).collect();
                let b = p[off + i * o..off + i * o + o].iter().map(|x| *x as f32).collect();
                Dense::new(i, o, w, b).expect("consistent layer sizes")
            })
            .collect();
        let normalizer = self.normalizer();
        PolicyModel {
            layers,
            activation: Activation::Tanh,
            head: Head::Gaussian { log_std: LogStd::StateIndependent(ls.iter().map(|x| *x as f32).collect()), squash: false, action_bounds: None },
            normalizer,
            provenance: Provenance::default(),
        }
    }

    /// The running normalizer in rlattack's form, frozen at its current stats (none before two samples).
    fn normalizer(&self) -> Option<Normalizer> {
        (self.norm.count > 1).then(|| Normalizer {
            mean: self.norm.mean.iter().map(|x| *x as f32).collect(),
            std: self.norm.std().iter().map(|x| *x as f32).collect(),
            clip: Some(self.cfg.obs_clip as f32),
        })
    }

    /// PGD with the L∞ budget in normalized units: its raw-unit scale is `model`'s normalizer std.
    fn attack_config(&self, adv: &Adversary, model: &PolicyModel) -> Result<AttackConfig> {
        AttackConfig::builder(AttackKind::Pgd, model.obs_dim())
            .epsilon(adv.epsilon)
            .iterations(adv.iterations)
            .scale(model.obs_scale())
            .seed(self.cfg.seed)
            .build()
            .map_err(|e| e.to_string())
    }

    /// The policy PGD attacks, under adversarial training: the actor moves only between epochs, so
    /// a rollout builds it once and [`Self::follow_normalizer`] keeps its normalizer current.
    fn attacked_policy(&self) -> Result<Option<LoadedPolicy>> {
        self.cfg.adversary.as_ref().map(|_| LoadedPolicy::new(self.export_model()).map_err(|e| e.to_string())).transpose()
    }

    /// Gives `policy` the running normalizer as it is now (it moves on every step).
    fn follow_normalizer(&self, policy: &mut Option<LoadedPolicy>) -> Result<()> {
        match policy {
            Some(p) => p.set_normalizer(self.normalizer()).map_err(|e| e.to_string()),
            None => Ok(()),
        }
    }

    /// Normalized clean observations (what the critic sees) and the ones the agent acts on: the
    /// same, or under adversarial training the PGD-perturbed raw observations, normalized. The
    /// attacked network includes the normalizer as it is now.
    pub fn observe(&self, raw: &[f64], n: usize) -> Result<(Vec<f64>, Vec<f64>)> {
        self.observe_with(self.attacked_policy()?.as_ref(), raw, n)
    }

    /// [`Self::observe`] against `policy`, the current policy when adversarial (else `None`).
    fn observe_with(&self, policy: Option<&LoadedPolicy>, raw: &[f64], n: usize) -> Result<(Vec<f64>, Vec<f64>)> {
        let mut zc = vec![0.0; raw.len()];
        self.norm.normalize(raw, &mut zc);
        let (Some(pol), Some(adv)) = (policy, &self.cfg.adversary) else {
            return Ok((zc.clone(), zc));
        };
        let cfg = self.attack_config(adv, pol.model())?;
        let x: Vec<f32> = raw.iter().map(|v| *v as f32).collect();
        let out = run_attack(pol.backend(Backend::Fused), &x, n, &cfg, self.cfg.threads, &|| false).map_err(|e| e.to_string())?;
        let xa: Vec<f64> = out.adversarial.iter().map(|v| *v as f64).collect();
        let mut za = vec![0.0; raw.len()];
        self.norm.normalize(&xa, &mut za);
        Ok((zc, za))
    }

    fn rollout(&mut self) -> Result<Rollout> {
        let n = self.venv.len();
        let d = self.venv.obs_dim();
        let t_len = self.cfg.epoch_steps.div_ceil(n);
        let rows = t_len * n;
        let mut ro = Rollout {
            z_act: Vec::with_capacity(rows * d),
            z_clean: Vec::with_capacity(rows * d),
            act: Vec::with_capacity(rows * 2),
            logp: Vec::with_capacity(rows),
            rew: Vec::with_capacity(rows),
            term: Vec::with_capacity(rows),
            trunc: Vec::with_capacity(rows),
            final_z: Vec::new(),
            last_z: vec![0.0; n * d],
            returns: Vec::new(),
            costs: Vec::new(),
        };
        let k = self.actor.act_dim();
        let mut z = vec![0.0; n * d];
        let mut attacked = self.attacked_policy()?;
        for t in 0..t_len {
            let raw = self.venv.obs().to_vec();
            self.norm.update(&raw);
            self.follow_normalizer(&mut attacked)?;
            let (zc, za) = self.observe_with(attacked.as_ref(), &raw, n)?;
            ro.z_clean.extend_from_slice(&zc);
            ro.z_act.extend_from_slice(&za);
            z.copy_from_slice(&za);
            let (p, ls) = self.actor.split(&self.theta);
            let mu = self.actor.mlp.forward(p, &z, n);
            let mut a = vec![0.0; n * k];
            for i in 0..n * k {
                a[i] = mu[i] + ls[i % k].exp() * self.rng.normal();
            }
            ro.logp.extend(Actor::log_prob(&mu, ls, &a));
            ro.act.extend_from_slice(&a);
            self.venv.step(&a)?;
            let (rewards, terminated, truncated, final_obs) =
                (self.venv.rewards(), self.venv.terminated(), self.venv.truncated(), self.venv.final_obs());
            for i in 0..n {
                ro.rew.push(rewards[i]);
                ro.term.push(terminated[i]);
                ro.trunc.push(truncated[i]);
                if truncated[i] && !terminated[i] {
                    let mut fz = vec![0.0; d];
                    self.norm.normalize(&final_obs[i * d..(i + 1) * d], &mut fz);
                    ro.final_z.push((t * n + i, fz));
                }
            }
        }
        self.norm.normalize(self.venv.obs(), &mut ro.last_z);
        for e in self.venv.take_finished() {
            ro.returns.push(e.reward);
            ro.costs.push(e.cost);
        }
        self.steps_done += rows as u64;
        Ok(ro)
    }

    /// One epoch: rollout, GAE, actor (TRPO) and critic updates.
    pub fn epoch(&mut self) -> Result<EpochLog> {
        let t0 = Instant::now();
        let ro = self.rollout()?;
        let t_rollout = t0.elapsed().as_secs_f64();
        let n = self.venv.len();
        let d = self.venv.obs_dim();
        let rows = ro.rew.len();
        let t_len = rows / n;

        // Values of every visited state, of truncation final states and of the last states.
        let values = self.critic.forward(&self.phi, &ro.z_clean, rows);
        let last_v = self.critic.forward(&self.phi, &ro.last_z, n);
        let mut next_v = vec![0.0; rows];
        for r in 0..rows {
            next_v[r] = if r + n < rows { values[r + n] } else { last_v[r % n] };
            if ro.term[r] {
                next_v[r] = 0.0;
            }
        }
        if !ro.final_z.is_empty() {
            let fz: Vec<f64> = ro.final_z.iter().flat_map(|(_, z)| z.iter().copied()).collect();
            let fv = self.critic.forward(&self.phi, &fz, ro.final_z.len());
            for (k, (r, _)) in ro.final_z.iter().enumerate() {
                next_v[*r] = fv[k];
            }
        }
        let mut adv = vec![0.0; rows];
        let mut target = vec![0.0; rows];
        for i in 0..n {
            let idx: Vec<usize> = (0..t_len).map(|t| t * n + i).collect();
            let pick = |v: &[f64]| idx.iter().map(|&r| v[r]).collect::<Vec<f64>>();
            let ends: Vec<bool> = idx.iter().map(|&r| ro.term[r] || ro.trunc[r]).collect();
            let (a, ret) = gae(&pick(&ro.rew), &pick(&values), &pick(&next_v), &ends, self.cfg.gamma, self.cfg.lam);
            for (k, &r) in idx.iter().enumerate() {
                adv[r] = a[k];
                target[r] = ret[k];
            }
        }
        // Standardised advantages (OmniSafe's standardized_rew_adv).
        let m = adv.iter().sum::<f64>() / rows as f64;
        let s = (adv.iter().map(|a| (a - m).powi(2)).sum::<f64>() / rows as f64).sqrt();
        let adv_n: Vec<f64> = adv.iter().map(|a| (a - m) / (s + 1e-8)).collect();

        let t1 = Instant::now();
        // A continued run starts with a fresh critic: let it fit before it steers the actor.
        let fresh_critic = self.cfg.init.is_some() || self.cfg.imitation.is_some() || self.cloned;
        let warmup = fresh_critic && self.epochs.len() < self.cfg.critic_warmup_epochs;
        let (kl, step_frac) = if warmup { (0.0, 0.0) } else { self.update_actor(&ro.z_act, &ro.act, &adv_n, &ro.logp, rows)? };
        let t_actor = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let value_loss = self.update_critic(&ro.z_clean, &target, rows, d)?;
        let t_critic = t2.elapsed().as_secs_f64();

        let epoch = self.epochs.len() + 1;
        let mut eval_return = None;
        let last = self.steps_done >= self.cfg.steps;
        if self.cfg.eval_every > 0 && epoch.is_multiple_of(self.cfg.eval_every) && !last {
            eval_return = Some(evaluate(&self.export_model(), self.cfg.task, self.cfg.eval_episodes, self.cfg.seed)?.0);
        }
        let ls = self.actor.split(&self.theta).1;
        let entropy = ls.iter().map(|l| 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + l).sum();
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        let log = EpochLog {
            epoch,
            steps: self.steps_done,
            train_return: mean(&ro.returns),
            train_cost: mean(&ro.costs),
            eval_return,
            kl,
            entropy,
            step_frac,
            value_loss,
            time_s: t0.elapsed().as_secs_f64(),
            time_split_s: [t_rollout, t_actor, t_critic],
        };
        self.epochs.push(log.clone());
        Ok(log)
    }

    /// Natural-gradient step with backtracking line search; returns (KL, accepted step fraction).
    fn update_actor(&mut self, obs: &[f64], act: &[f64], adv: &[f64], logp_old: &[f64], n: usize) -> Result<(f64, f64)> {
        let batch = ActorBatch { obs, act, adv, logp_old, n };
        let theta_old = self.theta.clone();
        let (p_old, ls_old) = self.actor.split(&theta_old);
        let mu_old = self.actor.mlp.forward(p_old, obs, n);
        let (loss_before, grad) = self.actor.surrogate_grad(&theta_old, &batch).map_err(ce)?;
        let g: Vec<f64> = grad.iter().map(|x| -x).collect();
        let damping = self.cfg.cg_damping;
        let actor = &self.actor;
        let k = self.cfg.fvp_sample_freq.max(1);
        let d = actor.mlp.in_dim();
        let fobs: Vec<f64> = (0..n).step_by(k).flat_map(|r| obs[r * d..(r + 1) * d].iter().copied()).collect();
        let fn_ = fobs.len() / d;
        let fvp = |v: &[f64]| -> candle_core::Result<Vec<f64>> {
            let mut f = actor.fisher_vector_product(&theta_old, &fobs, fn_, v)?;
            f.iter_mut().zip(v).for_each(|(f, v)| *f += damping * v);
            Ok(f)
        };
        let x = conjugate_gradient(fvp, &g, self.cfg.cg_iters).map_err(ce)?;
        let xhx = dot(&x, &fvp(&x).map_err(ce)?);
        let alpha = (2.0 * self.cfg.target_kl / (xhx + 1e-8)).sqrt();
        let mut frac = 1.0;
        for _ in 0..self.cfg.ls_steps {
            let cand: Vec<f64> = theta_old.iter().zip(&x).map(|(t, x)| t + frac * alpha * x).collect();
            let (p, ls) = self.actor.split(&cand);
            let mu = self.actor.mlp.forward(p, obs, n);
            let kl = Actor::mean_kl(&mu_old, ls_old, &mu, ls);
            let lp = Actor::log_prob(&mu, ls, act);
            let loss = -lp.iter().zip(logp_old).zip(adv).map(|((l, o), a)| (l - o).exp() * a).sum::<f64>() / n as f64;
            if loss.is_finite() && kl.is_finite() && loss <= loss_before && kl <= self.cfg.target_kl {
                self.theta = cand;
                return Ok((kl, frac));
            }
            frac *= self.cfg.ls_decay;
        }
        Ok((0.0, 0.0))
    }

    fn update_critic(&mut self, obs: &[f64], target: &[f64], n: usize, d: usize) -> Result<f64> {
        let mut idx: Vec<usize> = (0..n).collect();
        let mut last = 0.0;
        let mut xb = Vec::with_capacity(self.cfg.batch * d);
        let mut tb = Vec::with_capacity(self.cfg.batch);
        for _ in 0..self.cfg.critic_iters {
            self.rng.shuffle(&mut idx);
            let mut sum = 0.0;
            let mut cnt = 0;
            for chunk in idx.chunks(self.cfg.batch) {
                xb.clear();
                tb.clear();
                for &r in chunk {
                    xb.extend_from_slice(&obs[r * d..(r + 1) * d]);
                    tb.push(target[r]);
                }
                let (l, mut g) = self.critic.mse_loss_grad(&self.phi, &xb, chunk.len(), &tb, self.cfg.critic_l2).map_err(ce)?;
                clip_grad_norm(&mut g, self.cfg.max_grad_norm);
                self.adam.step(&mut self.phi, &g);
                sum += l;
                cnt += 1;
            }
            last = sum / cnt as f64;
        }
        Ok(last)
    }

    pub fn metadata(&self, clean_return: f64) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("task".into(), self.cfg.task.env_id().into());
        m.insert("algorithm".into(), self.cfg.algorithm());
        m.insert("steps".into(), self.steps_done.to_string());
        m.insert("seed".into(), self.cfg.seed.to_string());
        m.insert("clean_return".into(), format!("{clean_return:.3}"));
        m.insert("clean_return_episodes".into(), self.cfg.eval_episodes.to_string());
        m.insert("action_scale".into(), "[20.0, 0.785]".into());
        m.insert("wall_time_s".into(), format!("{:.1}", self.started.elapsed().as_secs_f64()));
        m.insert("trainer".into(), "racecar train (rlattack workspace)".into());
        if self.cfg.keep_best {
            m.insert(
                "selection".into(),
                format!("best of the evaluations every {} epochs ({} episodes each)", self.cfg.eval_every, self.cfg.eval_episodes),
            );
        }
        if let Some(a) = &self.cfg.adversary {
            m.insert("adversarial_epsilon".into(), format!("{}", a.epsilon));
            m.insert("adversarial_budget_space".into(), "normalized".into());
        }
        if let Some(ic) = &self.cfg.imitation {
            m.insert(
                "warm_start".into(),
                format!(
                    "behaviour cloning of the {} controller (DAgger, {} rounds x {} episodes), log_std {}",
                    crate::controllers::make(crate::controllers::ControllerKind::Teacher, self.cfg.task).name(),
                    ic.rounds,
                    ic.episodes,
                    ic.log_std
                ),
            );
        }
        if let Some(i) = &self.cfg.init_name {
            m.insert("init".into(), i.clone());
        }
        // A continued run says what it started from; `steps` counts this run's steps only.
        if let Some(md) = self.cfg.init.as_ref().map(|p| &p.provenance.metadata) {
            for k in ["steps", "algorithm", "seed", "warm_start"] {
                if let Some(v) = md.get(k) {
                    m.insert(format!("init_{k}"), v.clone());
                }
            }
        }
        m
    }

    /// Writes the policy (native safetensors) with its metadata.
    pub fn save(&self, path: &std::path::Path, clean_return: f64) -> Result<()> {
        let bytes = rlattack::engine::loader::to_safetensors(&self.export_model(), &self.metadata(clean_return)).map_err(|e| e.to_string())?;
        write_atomic(path, &bytes)
    }

    pub fn elapsed_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }
}

/// Writes `bytes` to `path` (its folder made if needed) through a temporary file and a rename,
/// so a reader never sees half a file.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let tmp = path.with_extension("safetensors.tmp");
    std::fs::write(&tmp, bytes).map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
}

fn theta_of_model(m: &PolicyModel, actor: &Actor) -> Result<Vec<f64>> {
    let mut th = Vec::with_capacity(actor.n_params());
    let lay = actor.mlp.layers();
    if m.layers.len() != lay.len() {
        return Err("--init: the policy's network shape differs from the trainer's".into());
    }
    for (l, &(_, i, o)) in m.layers.iter().zip(&lay) {
        if l.in_dim != i || l.out_dim != o {
            return Err(format!("--init: layer {}×{} where {}×{} is needed", l.out_dim, l.in_dim, o, i));
        }
        th.extend(l.weight.iter().map(|x| *x as f64));
        th.extend(l.bias.iter().map(|x| *x as f64));
    }
    match &m.head {
        Head::Gaussian { log_std: LogStd::StateIndependent(v), .. } if v.len() == actor.act_dim() => th.extend(v.iter().map(|x| *x as f64)),
        _ => return Err("--init: needs a Gaussian policy with a state-independent log-std".into()),
    }
    Ok(th)
}

/// Mean/std of the return and mean cost of the deterministic (mean-action) policy over `episodes`
/// episodes, run through rlattack's forward pass of the exported model (what evaluators load).
/// Eval episodes use seeds apart from the training streams.
pub fn evaluate(model: &PolicyModel, task: Task, episodes: usize, seed: u64) -> Result<(f64, f64, f64)> {
    let mut venv = VecEnv::new(task, evaluation_envs(episodes), evaluation_seed(seed));
    let done = evaluate_in(model, &mut venv, episodes)?;
    let r: Vec<f64> = done.iter().map(|e| e.reward).collect();
    let c: Vec<f64> = done.iter().map(|e| e.cost).collect();
    let (rm, rs) = crate::rollout::mean_std(&r);
    let (cm, _) = crate::rollout::mean_std(&c);
    Ok((rm, rs, cm))
}

/// Environments side by side in an evaluation of `episodes` episodes.
pub fn evaluation_envs(episodes: usize) -> usize {
    episodes.clamp(1, 64)
}

/// The base seed of evaluation episodes: a stream apart from the training ones of `seed`.
pub fn evaluation_seed(seed: u64) -> u64 {
    crate::rng::mix_seed(&[seed, 0xe7a1])
}

/// The first `episodes` episodes to finish when `model` acts deterministically (its mean,
/// through rlattack's forward pass of the exported model: what evaluators load) in `venv`.
pub fn evaluate_in(model: &PolicyModel, venv: &mut dyn Mdp, episodes: usize) -> Result<Vec<crate::vec_env::EpisodeStats>> {
    let pol = LoadedPolicy::new(model.clone()).map_err(|e| e.to_string())?;
    let net = pol.backend(Backend::Fused);
    let n = venv.len();
    let k = venv.act_dim();
    let mut done = Vec::new();
    while done.len() < episodes {
        let acts = mean_actions(net, venv.obs(), n, k)?;
        venv.step(&acts)?;
        done.extend(venv.take_finished());
    }
    done.truncate(episodes);
    Ok(done)
}

/// The first `k` outputs of `net`'s mean action for each of the `n` observation rows of `obs`
/// (deterministic acting, as the tables act).
pub fn mean_actions(net: &dyn rlattack::engine::model::DifferentiablePolicy, obs: &[f64], n: usize, k: usize) -> Result<Vec<f64>> {
    let x: Vec<f32> = obs.iter().map(|v| *v as f32).collect();
    let dist = net.forward(&x, n).map_err(|e| e.to_string())?;
    Ok((0..n).flat_map(|i| dist.row_primary(i)[..k].iter().map(|v| *v as f64)).collect())
}

/// Trains to `cfg.steps`, printing progress; writes `output` at every evaluation and at the end.
pub fn train(cfg: TrainConfig, output: Option<&std::path::Path>, curve: Option<&std::path::Path>) -> Result<TrainReport> {
    let mut tr = Trainer::new(cfg)?;
    let verbose = tr.cfg.verbose;
    if verbose {
        eprintln!(
            "training {} on {} ({} envs, {} steps/epoch, {} steps, seed {})",
            tr.cfg.algorithm(),
            tr.cfg.task.env_id(),
            tr.cfg.envs,
            tr.cfg.epoch_steps,
            tr.cfg.steps,
            tr.cfg.seed
        );
    }
    let scripted = crate::rollout::rollout(tr.cfg.task, crate::controllers::ControllerKind::Scripted, 20, 0).reward_mean;
    let mut best = f64::NEG_INFINITY;
    let mut warm_start = None;
    let imitation = match tr.cfg.imitation.clone() {
        Some(ic) => {
            let rounds = tr.imitate(&ic)?;
            // The clone is a checkpoint like any other (TRPO must beat it under --keep-best).
            let (ev, _, _) = evaluate(&tr.export_model(), tr.cfg.task, tr.cfg.eval_episodes, tr.cfg.seed)?;
            if verbose {
                eprintln!("warm start: deterministic clean return {ev:.2} over {} episodes", tr.cfg.eval_episodes);
            }
            if let Some(out) = output {
                best = ev;
                tr.save(out, ev)?;
            }
            warm_start = Some(ev);
            rounds
        }
        None => Vec::new(),
    };
    while tr.steps_done < tr.cfg.steps {
        let log = tr.epoch()?;
        if verbose {
            let f = |v: Option<f64>| v.map(|x| format!("{x:8.2}")).unwrap_or_else(|| "       -".into());
            eprintln!(
                "epoch {:4}  steps {:9}  return {}  eval {}  cost {}  kl {:.4}  step {:.3}  entropy {:.3}  vloss {:.4}  {:.1}s [{:.1} {:.1} {:.1}]  (total {:.0}s)",
                log.epoch,
                log.steps,
                f(log.train_return),
                f(log.eval_return),
                f(log.train_cost),
                log.kl,
                log.step_frac,
                log.entropy,
                log.value_loss,
                log.time_s,
                log.time_split_s[0],
                log.time_split_s[1],
                log.time_split_s[2],
                tr.elapsed_s()
            );
        }
        if let (Some(ev), Some(out)) = (log.eval_return, output) {
            if !tr.cfg.keep_best || ev > best {
                best = ev;
                tr.save(out, ev)?;
            }
            if let Some(c) = curve {
                plot::write_curve(c, &tr.cfg, &tr.epochs, scripted, warm_start)?;
            }
        }
    }
    let eval_episodes = tr.cfg.eval_episodes.max(20);
    tr.cfg.eval_episodes = eval_episodes;
    let (rm, rs, cm) = evaluate(&tr.export_model(), tr.cfg.task, eval_episodes, tr.cfg.seed)?;
    if let Some(last) = tr.epochs.last_mut() {
        last.eval_return = Some(rm);
    }
    if let Some(out) = output {
        if !tr.cfg.keep_best || rm > best {
            tr.save(out, rm)?;
        } else if verbose {
            eprintln!("kept the best checkpoint ({best:.2}) in {}; the final policy evaluates to {rm:.2}", out.display());
        }
    }
    if let Some(c) = curve {
        plot::write_curve(c, &tr.cfg, &tr.epochs, scripted, warm_start)?;
    }
    if verbose {
        eprintln!(
            "done: clean deterministic return {rm:.2} ± {rs:.2} (cost {cm:.1}) over {eval_episodes} episodes; scripted {scripted:.2}; {:.0}s",
            tr.elapsed_s()
        );
    }
    Ok(TrainReport {
        task: tr.cfg.task.name().into(),
        algorithm: tr.cfg.algorithm(),
        steps: tr.steps_done,
        seed: tr.cfg.seed,
        clean_return: rm,
        clean_return_std: rs,
        clean_cost: cm,
        eval_episodes,
        wall_time_s: tr.elapsed_s(),
        imitation,
        warm_start_return: warm_start,
        epochs: tr.epochs,
    })
}
