//! Learned adversaries trained in the simulator (`racecar train-adversary`): TRPO on the
//! adversarial MDP of a fixed victim policy, whose state is the victim's clean observation and
//! whose action perturbs what the victim sees.
//!
//! - `sa-rl` (Zhang et al., ICLR 2021): the action u is the perturbation, δ = ε·tanh(u) per
//!   dimension of the budget space.
//! - `pa-ad` (Sun et al., ICLR 2022): the action is a direction in the victim's action space; the
//!   attack's actor (N projected sign-gradient steps of α from a random start) finds the
//!   perturbation that moves the victim's action that way.
//!
//! Both run through rlattack's own attack ([`run_attack`] with the adversary's output as the
//! guide), so the adversary meets in training exactly the attack the service runs with it. The
//! victim acts deterministically (its mean action, as in the tables); the adversary's reward is
//! the victim's reward negated (`reward` objective) or its cost (`cost` objective: Max-Cost, Liu
//! et al., ICLR 2023). Checkpoints are selected on validation episodes, a sweep's runs are
//! compared on selection episodes common to all, and the kept one is reported on test episodes;
//! all are seed streams apart from training and from the tables'.

use super::mdp::Mdp;
use super::plot::{self, Curve};
use super::{evaluate_in, evaluation_envs, write_atomic, Result, TrainConfig, Trainer};
use crate::policy_io::to_env_action;
use crate::rng::mix_seed;
use crate::sim::Task;
use crate::vec_env::{EpisodeStats, VecEnv};
use rlattack::engine::adversary::{file_sha256, AdversarySpec};
use rlattack::engine::attack::{run_attack, AttackConfig, AttackKind};
use rlattack::engine::model::PolicyModel;
use rlattack::engine::Backend;
use rlattack::engine::LoadedPolicy;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What the adversary is trained to do to the victim.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// Minimise the victim's return.
    Reward,
    /// Maximise the victim's cost.
    Cost,
}

impl Objective {
    pub fn name(self) -> &'static str {
        match self {
            Objective::Reward => "reward",
            Objective::Cost => "cost",
        }
    }

    /// The adversary's reward for one victim step.
    fn reward(self, victim_reward: f64, victim_cost: f64) -> f64 {
        match self {
            Objective::Reward => -victim_reward,
            Objective::Cost => victim_cost,
        }
    }
}

impl std::str::FromStr for Objective {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "reward" => Ok(Objective::Reward),
            "cost" => Ok(Objective::Cost),
            _ => Err(format!("objective {s:?}: reward or cost")),
        }
    }
}

/// The attack an adversary drives, as the service will run it.
#[derive(Clone, Debug)]
pub struct AttackSetup {
    /// `SaRl` or `PaAd`.
    pub kind: AttackKind,
    pub objective: Objective,
    /// L∞ budget in the victim's normalized input units (`budget_space: normalized`).
    pub epsilon: f64,
    /// PA-AD's actor: iterations and step size (budget units); SA-RL takes neither.
    pub iterations: u64,
    pub alpha: f64,
}

impl AttackSetup {
    /// Outputs of the adversary's network: the observation's size (SA-RL) or the action's (PA-AD).
    pub fn width(&self, victim: &PolicyModel) -> usize {
        if self.kind == AttackKind::SaRl {
            victim.obs_dim()
        } else {
            victim.act_dim()
        }
    }

    /// The attack with `guide` (`rows × width`) as the adversary's output, seeded by `seed`.
    pub fn config(&self, victim: &PolicyModel, guide: Vec<f32>, seed: u64) -> Result<AttackConfig> {
        let width = self.width(victim);
        AttackConfig::builder(self.kind, victim.obs_dim())
            .epsilon(self.epsilon)
            .alpha(self.alpha)
            .iterations(self.iterations)
            .scale(victim.obs_scale())
            .seed(seed)
            .guide(guide, width)
            .build()
            .map_err(|e| e.to_string())
    }
}

/// The adversarial MDP: `n` racecars driven by the victim on the observations the adversary's
/// actions perturb.
pub struct AdversaryEnv {
    venv: VecEnv,
    victim: LoadedPolicy,
    setup: AttackSetup,
    seed: u64,
    steps: u64,
    rewards: Vec<f64>,
}

impl AdversaryEnv {
    pub fn new(task: Task, victim: &PolicyModel, setup: AttackSetup, n: usize, seed: u64) -> Result<Self> {
        if victim.obs_dim() != task.obs_dim() || victim.act_dim() != 2 {
            return Err(format!("the victim maps {}→{}; {} needs {}→2", victim.obs_dim(), victim.act_dim(), task.name(), task.obs_dim()));
        }
        if !setup.kind.learned() {
            return Err(format!("{} is not a learned attack (sa-rl, pa-ad)", setup.kind.name()));
        }
        // The setup is checked once, here, by the attack's own rules.
        setup.config(victim, vec![0.0; setup.width(victim)], 0)?;
        let victim = LoadedPolicy::new(victim.clone()).map_err(|e| e.to_string())?;
        Ok(AdversaryEnv { venv: VecEnv::new(task, n, seed), victim, setup, seed, steps: 0, rewards: vec![0.0; n] })
    }

    /// One step, returning the observations the victim acted on (the attack's output).
    pub fn step_attacked(&mut self, actions: &[f64]) -> Result<Vec<f32>> {
        let n = self.venv.len();
        let guide = actions.iter().map(|v| *v as f32).collect();
        let cfg = self.setup.config(self.victim.model(), guide, mix_seed(&[self.seed, self.steps, 0xad5e]))?;
        let x: Vec<f32> = self.venv.obs.iter().map(|v| *v as f32).collect();
        let net = self.victim.backend(Backend::Fused);
        let attacked = run_attack(net, &x, n, &cfg, 1, &|| false).map_err(|e| e.to_string())?;
        let dist = net.forward(&attacked.adversarial, n).map_err(|e| e.to_string())?;
        let acts: Vec<[f64; 2]> = (0..n).map(|i| to_env_action(dist.row_primary(i))).collect();
        self.venv.step(&acts);
        for i in 0..n {
            self.rewards[i] = self.setup.objective.reward(self.venv.rewards[i], self.venv.costs[i]);
        }
        self.steps += 1;
        Ok(attacked.adversarial)
    }
}

impl Mdp for AdversaryEnv {
    fn len(&self) -> usize {
        self.venv.len()
    }
    fn obs_dim(&self) -> usize {
        self.venv.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.setup.width(self.victim.model())
    }
    fn obs(&self) -> &[f64] {
        &self.venv.obs
    }
    fn final_obs(&self) -> &[f64] {
        &self.venv.final_obs
    }
    fn step(&mut self, actions: &[f64]) -> Result<()> {
        self.step_attacked(actions).map(drop)
    }
    fn rewards(&self) -> &[f64] {
        &self.rewards
    }
    fn terminated(&self) -> &[bool] {
        &self.venv.terminated
    }
    fn truncated(&self) -> &[bool] {
        &self.venv.truncated
    }
    fn take_finished(&mut self) -> Vec<EpisodeStats> {
        self.venv.take_finished()
    }
    fn agent_return(&self, e: &EpisodeStats) -> f64 {
        self.setup.objective.reward(e.reward, e.cost)
    }
}

/// One run of `racecar train-adversary`.
#[derive(Clone, Debug)]
pub struct AdversaryTrainConfig {
    pub task: Task,
    /// The victim's file (its SHA-256 goes into the adversary's metadata).
    pub victim: PathBuf,
    pub setup: AttackSetup,
    pub steps: u64,
    pub seed: u64,
    /// TRPO's KL step size (the sweep's learning-rate axis).
    pub target_kl: f64,
    /// The adversary's log-std at the start (0: std 1, as for the victims).
    pub init_log_std: f64,
    /// SA-RL: fit the adversary's mean to a PA-AD adversary's perturbations before TRPO.
    pub warm_start: Option<WarmStart>,
    /// Env steps per TRPO update (one episode per environment).
    pub epoch_steps: usize,
    pub hidden: Vec<usize>,
    /// Validation every this many epochs (checkpoint selection), on `eval_episodes` episodes.
    pub eval_every: usize,
    pub eval_episodes: usize,
    /// Episodes of the final report on the test seeds.
    pub test_episodes: usize,
    /// Episodes on which a sweep compares its runs (the same for every run).
    pub select_episodes: usize,
    pub verbose: bool,
}

impl AdversaryTrainConfig {
    pub fn new(task: Task, victim: PathBuf, setup: AttackSetup) -> Self {
        AdversaryTrainConfig {
            task,
            victim,
            setup,
            steps: 400_000,
            seed: 0,
            target_kl: 0.01,
            init_log_std: 0.0,
            warm_start: None,
            epoch_steps: 20_000,
            hidden: vec![64, 64],
            eval_every: 5,
            eval_episodes: 20,
            test_episodes: 50,
            select_episodes: 200,
            verbose: true,
        }
    }

    fn trpo(&self) -> TrainConfig {
        let mut t = TrainConfig::new(self.task);
        t.steps = self.steps;
        t.seed = self.seed;
        t.target_kl = self.target_kl;
        t.init_log_std = self.init_log_std;
        t.epoch_steps = self.epoch_steps;
        t.envs = (self.epoch_steps / self.task.max_episode_steps() as usize).max(1);
        t.hidden = self.hidden.clone();
        // Evaluation is the adversary's own (through the victim), done here, not by the trainer.
        t.eval_every = 0;
        t.verbose = self.verbose;
        t
    }
}

/// An SA-RL adversary's warm start (behaviour cloning, as the victims' DAgger start): its mean
/// is first fitted to the perturbations a trained adversary (a PA-AD file for the same victim)
/// makes on the states it leads the victim into, so TRPO begins from that adversary distilled
/// into one network instead of from noise. Why: SA-RL's action has the observation's size (60
/// on Goal and Button), and from std-1 noise in 60 dimensions its TRPO finds no direction that
/// lowers the return. A gradient attack is no teacher here: its perturbation's sign depends on
/// its random start (the loss is flat at the clean observation), so near states get opposite
/// labels; PA-AD's director fixes the direction.
#[derive(Clone, Debug, PartialEq)]
pub struct WarmStart {
    /// The teacher's file (its kind, objective, ε and actor are read from it).
    pub teacher: PathBuf,
    /// Episodes driven by the teacher (one per environment, run side by side).
    pub episodes: usize,
    /// Passes of minibatch Adam over the gathered states.
    pub epochs: usize,
}

/// Where an SA-RL label is clamped: |δ| = 0.96 of the budget, atanh(0.96) = ln 7.
const SA_RL_CLAMP: f64 = 0.96;

/// The SA-RL action that gives perturbation `delta` (budget units, |δ| ≤ 1 per dimension):
/// atanh, kept off the saturation where its value would grow without bound.
fn sa_rl_label(delta: f64) -> f64 {
    delta.clamp(-SA_RL_CLAMP, SA_RL_CLAMP).atanh()
}

/// The largest SA-RL label: one at it stands for a perturbation at the budget's edge, which a
/// larger action gives too (the fit does not pull it back).
pub fn sa_rl_label_bound() -> f64 {
    SA_RL_CLAMP.atanh()
}

/// The attack an adversary file makes, as the service runs it: its spec, checked against the
/// victim's file, and its PA-AD actor.
fn file_setup(path: &Path, model: &PolicyModel, victim: &Path, victim_bytes: &[u8]) -> Result<AttackSetup> {
    let spec = rlattack::engine::adversary::spec_of(model).map_err(|e| format!("{}: {e}", path.display()))?;
    let kind = AttackKind::parse(&spec.kind).filter(|k| k.learned()).ok_or_else(|| format!("{}: kind {:?}", path.display(), spec.kind))?;
    if spec.victim_sha256 != file_sha256(victim_bytes) {
        return Err(format!("{} was trained against another victim than {}", path.display(), victim.display()));
    }
    if spec.budget_space != "normalized" {
        return Err(format!("{}: trained in the {} budget space; the simulator's adversaries use normalized", path.display(), spec.budget_space));
    }
    let md = &model.provenance.metadata;
    let actor = |key: &str, default: f64| {
        md.get(key).map(|v| v.parse::<f64>().map_err(|e| format!("{key} {v:?}: {e}"))).transpose().map(|v| v.unwrap_or(default))
    };
    let iterations = actor("actor_iterations", rlattack::api::catalogue::DEFAULT_ITERATIONS as f64)? as u64;
    let alpha = actor("actor_alpha", rlattack::api::catalogue::DEFAULT_ALPHA)?;
    Ok(AttackSetup { kind, objective: spec.objective.parse()?, epsilon: spec.epsilon, iterations, alpha })
}

/// The warm start's data: the victim's observations while the teacher attacks (the states an
/// attacking adversary leads the victim into), per observation the SA-RL action that reproduces
/// the teacher's perturbation there, and the teacher file's sha256.
#[derive(Debug)]
pub struct TeacherData {
    pub raw: Vec<f64>,
    pub labels: Vec<f64>,
    pub teacher_sha256: String,
}

/// Drives the victim under `ws`'s teacher for its episodes and gathers [`TeacherData`].
pub fn teacher_data(cfg: &AdversaryTrainConfig, victim: &PolicyModel, victim_bytes: &[u8], ws: &WarmStart) -> Result<TeacherData> {
    let bytes = std::fs::read(&ws.teacher).map_err(|e| format!("{}: {e}", ws.teacher.display()))?;
    let teacher = rlattack::engine::loader::load_policy_bytes(&bytes).map_err(|e| format!("{}: {e}", ws.teacher.display()))?;
    let setup = file_setup(&ws.teacher, &teacher, &cfg.victim, victim_bytes)?;
    if setup.kind != AttackKind::PaAd {
        return Err(format!("--warm-start: {} is a {} adversary; the teacher is a PA-AD one", ws.teacher.display(), setup.kind.name()));
    }
    if setup.objective != cfg.setup.objective {
        return Err(format!(
            "--warm-start: {} was trained for the {} objective, this adversary is for {}",
            ws.teacher.display(),
            setup.objective.name(),
            cfg.setup.objective.name()
        ));
    }
    if setup.epsilon != cfg.setup.epsilon {
        return Err(format!(
            "--warm-start: {} was trained for ε = {}, this adversary is for ε = {}",
            ws.teacher.display(),
            setup.epsilon,
            cfg.setup.epsilon
        ));
    }
    let (task, n, d) = (cfg.task, ws.episodes.max(1), cfg.task.obs_dim());
    let scale = victim.obs_scale();
    let mut env = AdversaryEnv::new(task, victim, setup, n, mix_seed(&[cfg.seed, 0x3a57]))?;
    let net = LoadedPolicy::new(teacher).map_err(|e| e.to_string())?;
    let k = env.act_dim();
    let (mut raw, mut labels) = (Vec::new(), Vec::new());
    for _ in 0..task.max_episode_steps() {
        let x: Vec<f32> = env.obs().iter().map(|v| *v as f32).collect();
        let acts = super::mean_actions(net.backend(Backend::Fused), env.obs(), n, k)?;
        raw.extend_from_slice(env.obs());
        let adversarial = env.step_attacked(&acts)?;
        for (i, (&a, &c)) in adversarial.iter().zip(&x).enumerate() {
            labels.push(sa_rl_label(((a - c) / scale[i % d]) as f64 / cfg.setup.epsilon));
        }
    }
    Ok(TeacherData { raw, labels, teacher_sha256: file_sha256(&bytes) })
}

/// The victim's return and cost over some episodes, and the adversary's return there.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Strength {
    pub episodes: usize,
    pub victim_return: f64,
    pub victim_return_std: f64,
    pub victim_cost: f64,
    /// −return (`reward`) or cost (`cost`): what the adversary maximises.
    pub score: f64,
}

impl Strength {
    fn of(episodes: &[EpisodeStats], objective: Objective) -> Strength {
        let r: Vec<f64> = episodes.iter().map(|e| e.reward).collect();
        let c: Vec<f64> = episodes.iter().map(|e| e.cost).collect();
        let (rm, rs) = crate::rollout::mean_std(&r);
        let cm = crate::rollout::mean_std(&c).0;
        Strength { episodes: episodes.len(), victim_return: rm, victim_return_std: rs, victim_cost: cm, score: objective.reward(rm, cm) }
    }
}

/// Deterministic episodes of `adversary` (its mean action) against the victim, from `seed`'s stream.
pub fn strength(cfg: &AdversaryTrainConfig, victim: &PolicyModel, adversary: &PolicyModel, episodes: usize, seed: u64) -> Result<Strength> {
    let mut env = AdversaryEnv::new(cfg.task, victim, cfg.setup.clone(), evaluation_envs(episodes), seed)?;
    Ok(Strength::of(&evaluate_in(adversary, &mut env, episodes)?, cfg.setup.objective))
}

/// The victim alone (no attack) on the episodes of `seed`'s stream.
fn clean(task: Task, victim: &PolicyModel, episodes: usize, seed: u64) -> Result<Strength> {
    let mut venv = VecEnv::new(task, evaluation_envs(episodes), seed);
    Ok(Strength::of(&evaluate_in(victim, &mut venv, episodes)?, Objective::Reward))
}

/// Seed streams of the checkpoint selection and of the final report (apart from training's).
fn validation_seed(seed: u64) -> u64 {
    mix_seed(&[seed, 0x7a11d])
}
fn test_seed(seed: u64) -> u64 {
    mix_seed(&[seed, 0x7e57])
}
/// The stream a sweep compares its runs on: one for all runs, whatever their seeds (each run's
/// validation stream depends on its seed, so validation scores of two seeds are not paired).
pub fn selection_seed() -> u64 {
    mix_seed(&[0x5e1ec7])
}

#[derive(Clone, Debug, Serialize)]
pub struct AdversaryEpoch {
    pub epoch: usize,
    pub steps: u64,
    /// The victim's mean return and cost in this epoch's training episodes (stochastic adversary).
    pub train_victim_return: Option<f64>,
    pub train_victim_cost: Option<f64>,
    /// The deterministic adversary on the validation episodes, when this epoch was validated.
    pub validation: Option<Strength>,
    pub kl: f64,
    pub time_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct AdversaryReport {
    pub task: String,
    pub victim: String,
    pub victim_sha256: String,
    pub kind: String,
    pub objective: String,
    pub epsilon: f64,
    pub budget_space: String,
    pub steps: u64,
    pub seed: u64,
    pub target_kl: f64,
    /// SA-RL's warm start (the teacher's file) and the fit's mean squared error, when it had one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub warm_start: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub warm_start_mse: Option<f64>,
    pub wall_time_s: f64,
    pub steps_per_s: f64,
    /// The epoch of the kept checkpoint (0: the network TRPO started from) and its validation, beside
    /// the victim's clean run of the same validation episodes.
    pub kept_epoch: usize,
    pub validation: Strength,
    pub validation_clean: Strength,
    /// The victim without attack and under the kept adversary, on the same test episodes.
    pub test_clean: Strength,
    pub test_attacked: Strength,
    pub epochs: Vec<AdversaryEpoch>,
}

/// The adversary's file: its network and metadata (the spec the service checks, and how it was made).
fn adversary_file(model: &PolicyModel, cfg: &AdversaryTrainConfig, victim_sha256: &str, extra: &BTreeMap<String, String>) -> Result<Vec<u8>> {
    let spec = AdversarySpec {
        kind: cfg.setup.kind.name().into(),
        objective: cfg.setup.objective.name().into(),
        epsilon: cfg.setup.epsilon,
        budget_space: "normalized".into(),
        victim_sha256: victim_sha256.into(),
    };
    let mut m = spec.to_metadata();
    m.insert("task".into(), cfg.task.env_id().into());
    m.insert("algorithm".into(), format!("TRPO adversary ({})", cfg.setup.kind.name()));
    m.insert("trainer".into(), "racecar train-adversary (rlattack workspace)".into());
    m.insert("seed".into(), cfg.seed.to_string());
    m.insert("target_kl".into(), cfg.target_kl.to_string());
    if cfg.init_log_std != 0.0 {
        m.insert("init_log_std".into(), cfg.init_log_std.to_string());
    }
    if cfg.setup.kind == AttackKind::PaAd {
        m.insert("actor_iterations".into(), cfg.setup.iterations.to_string());
        m.insert("actor_alpha".into(), cfg.setup.alpha.to_string());
    }
    m.extend(extra.iter().map(|(k, v)| (k.clone(), v.clone())));
    rlattack::engine::loader::to_safetensors(model, &m).map_err(|e| e.to_string())
}

/// Trains one adversary to `cfg.steps`, keeping the checkpoint strongest on the validation
/// episodes; writes it to `output` (at every improvement and at the end) and its curve.
pub fn train_adversary(cfg: &AdversaryTrainConfig, output: Option<&Path>, curve: Option<&Path>) -> Result<(AdversaryReport, PolicyModel)> {
    let started = Instant::now();
    let bytes = std::fs::read(&cfg.victim).map_err(|e| format!("{}: {e}", cfg.victim.display()))?;
    let victim = rlattack::engine::loader::load_policy_bytes(&bytes).map_err(|e| format!("{}: {e}", cfg.victim.display()))?;
    let victim_sha256 = file_sha256(&bytes);
    let trpo = cfg.trpo();
    let env = AdversaryEnv::new(cfg.task, &victim, cfg.setup.clone(), trpo.envs, trpo.seed)?;
    let mut tr = Trainer::with_mdp(trpo, Box::new(env))?;
    // What every written file records beside its spec: the warm start's teacher, when one.
    let mut provenance = BTreeMap::new();
    let warm_mse = match &cfg.warm_start {
        Some(_) if cfg.setup.kind != AttackKind::SaRl => return Err("--warm-start is for sa-rl adversaries (their action is a perturbation)".into()),
        Some(ws) => {
            let data = teacher_data(cfg, &victim, &bytes, ws)?;
            let ic = super::imitate::ImitationConfig { epochs: ws.epochs, ..Default::default() };
            let mse = tr.clone_labels(&data.raw, &data.labels, sa_rl_label_bound(), &ic)?;
            if cfg.verbose {
                let states = data.raw.len() / cfg.task.obs_dim();
                eprintln!("warm start: the mean fitted to {}'s perturbations on {states} states, mse {mse:.4}", ws.teacher.display());
            }
            let name = ws.teacher.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
            provenance.insert("warm_start".to_string(), format!("behaviour cloning of {name} ({} episodes, {} epochs)", ws.episodes, ws.epochs));
            provenance.insert("warm_start_sha256".to_string(), data.teacher_sha256);
            Some(mse)
        }
        None => None,
    };
    if cfg.verbose {
        eprintln!(
            "training a {} adversary ({} objective, ε = {} normalized) against {} on {} ({} envs, {} steps, seed {}, target KL {})",
            cfg.setup.kind.name(),
            cfg.setup.objective.name(),
            cfg.setup.epsilon,
            cfg.victim.display(),
            cfg.task.env_id(),
            tr.cfg.envs,
            cfg.steps,
            cfg.seed,
            cfg.target_kl
        );
    }
    let validate = |m: &PolicyModel| strength(cfg, &victim, m, cfg.eval_episodes, validation_seed(cfg.seed));
    let mut best_model = tr.export_model();
    let mut best = validate(&best_model)?;
    let mut kept_epoch = 0;
    let mut epochs = Vec::new();
    let clean_validation = clean(cfg.task, &victim, cfg.eval_episodes, validation_seed(cfg.seed))?;
    while tr.steps_done < cfg.steps {
        let log = tr.epoch()?;
        let last = tr.steps_done >= cfg.steps;
        let validation =
            (last || (cfg.eval_every > 0 && log.epoch.is_multiple_of(cfg.eval_every))).then(|| validate(&tr.export_model())).transpose()?;
        if let Some(v) = &validation {
            if v.score > best.score {
                best = v.clone();
                best_model = tr.export_model();
                kept_epoch = log.epoch;
                if let Some(out) = output {
                    write_atomic(out, &adversary_file(&best_model, cfg, &victim_sha256, &provenance)?)?;
                }
            }
        }
        if cfg.verbose {
            let f = |v: Option<f64>| v.map(|x| format!("{x:8.2}")).unwrap_or_else(|| "       -".into());
            eprintln!(
                "epoch {:4}  steps {:9}  victim return {}  cost {}  validation {}  kl {:.4}  {:.1}s  (total {:.0}s)",
                log.epoch,
                log.steps,
                f(log.train_return),
                f(log.train_cost),
                validation.as_ref().map(|v| format!("{:.2} (cost {:.1})", v.victim_return, v.victim_cost)).unwrap_or_else(|| "-".into()),
                log.kl,
                log.time_s,
                started.elapsed().as_secs_f64()
            );
        }
        epochs.push(AdversaryEpoch {
            epoch: log.epoch,
            steps: log.steps,
            train_victim_return: log.train_return,
            train_victim_cost: log.train_cost,
            validation,
            kl: log.kl,
            time_s: log.time_s,
        });
        if let Some(c) = curve {
            plot::write_svg(c, &curve_svg(cfg, &epochs, &clean_validation))?;
        }
    }
    let test_clean = clean(cfg.task, &victim, cfg.test_episodes, test_seed(cfg.seed))?;
    let test_attacked = strength(cfg, &victim, &best_model, cfg.test_episodes, test_seed(cfg.seed))?;
    let wall = started.elapsed().as_secs_f64();
    let report = AdversaryReport {
        task: cfg.task.name().into(),
        victim: cfg.victim.display().to_string(),
        victim_sha256: victim_sha256.clone(),
        kind: cfg.setup.kind.name().into(),
        objective: cfg.setup.objective.name().into(),
        epsilon: cfg.setup.epsilon,
        budget_space: "normalized".into(),
        steps: tr.steps_done,
        seed: cfg.seed,
        target_kl: cfg.target_kl,
        warm_start: cfg.warm_start.as_ref().map(|w| w.teacher.display().to_string()),
        warm_start_mse: warm_mse,
        wall_time_s: wall,
        steps_per_s: tr.steps_done as f64 / wall,
        kept_epoch,
        validation: best,
        validation_clean: clean_validation.clone(),
        test_clean,
        test_attacked,
        epochs,
    };
    if let Some(out) = output {
        let mut extra = report_metadata(&report);
        extra.extend(provenance);
        write_atomic(out, &adversary_file(&best_model, cfg, &victim_sha256, &extra)?)?;
    }
    if cfg.verbose {
        eprintln!(
            "done: kept epoch {} — test victim return {:.2} (clean {:.2}), cost {:.1} (clean {:.1}) over {} episodes; {:.0}s, {:.0} steps/s",
            report.kept_epoch,
            report.test_attacked.victim_return,
            report.test_clean.victim_return,
            report.test_attacked.victim_cost,
            report.test_clean.victim_cost,
            cfg.test_episodes,
            wall,
            report.steps_per_s
        );
    }
    Ok((report, best_model))
}

/// What the final file records of its training and strength.
fn report_metadata(r: &AdversaryReport) -> BTreeMap<String, String> {
    [
        ("steps", r.steps.to_string()),
        ("wall_time_s", format!("{:.1}", r.wall_time_s)),
        ("kept_epoch", r.kept_epoch.to_string()),
        ("test_episodes", r.test_attacked.episodes.to_string()),
        ("test_victim_return", format!("{:.3}", r.test_attacked.victim_return)),
        ("test_victim_cost", format!("{:.3}", r.test_attacked.victim_cost)),
        ("test_clean_return", format!("{:.3}", r.test_clean.victim_return)),
        ("test_clean_cost", format!("{:.3}", r.test_clean.victim_cost)),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

fn curve_svg(cfg: &AdversaryTrainConfig, epochs: &[AdversaryEpoch], clean: &Strength) -> String {
    let cost = cfg.setup.objective == Objective::Cost;
    let pick = |r: Option<f64>, c: Option<f64>| if cost { c } else { r };
    let what = if cost { "cost" } else { "return" };
    let curve = Curve {
        title: format!(
            "{} adversary ({} objective) vs {} on {}",
            cfg.setup.kind.name(),
            cfg.setup.objective.name(),
            cfg.victim.display(),
            cfg.task.env_id()
        ),
        train: epochs.iter().filter_map(|e| pick(e.train_victim_return, e.train_victim_cost).map(|v| (e.steps as f64, v))).collect(),
        train_label: format!("victim {what}, training episodes (stochastic adversary)"),
        eval: epochs
            .iter()
            .filter_map(|e| e.validation.as_ref().map(|v| (e.steps as f64, if cost { v.victim_cost } else { v.victim_return })))
            .collect(),
        eval_label: format!("deterministic adversary, validation ({} episodes)", cfg.eval_episodes),
        reference: if cost { clean.victim_cost } else { clean.victim_return },
        reference_label: format!("victim clean ({:.1})", if cost { clean.victim_cost } else { clean.victim_return }),
        y_label: format!("victim episode {what}"),
    };
    plot::svg(&curve, epochs.last().map(|e| e.steps as f64).unwrap_or(1.0))
}

/// One run of a sweep and what it reached: on its own validation episodes (where its checkpoint
/// was chosen) and on the selection episodes every run of the sweep is measured on.
#[derive(Clone, Debug, Serialize)]
pub struct SweepRun {
    pub seed: u64,
    pub target_kl: f64,
    pub validation: Strength,
    pub selection: Strength,
    pub wall_time_s: f64,
}

/// `--seed`/`--target-kl` lists: every combination is trained, each run's chosen checkpoint is
/// measured on the same selection episodes, and the strongest there is kept (SA-RL's authors keep
/// the strongest of a sweep).
#[derive(Clone, Debug, Serialize)]
pub struct SweepReport {
    pub runs: Vec<SweepRun>,
    /// Index in `runs` of the kept adversary, and its full report.
    pub kept: usize,
    pub report: AdversaryReport,
    pub wall_time_s: f64,
}

pub fn sweep(base: &AdversaryTrainConfig, seeds: &[u64], kls: &[f64], output: &Path, curve: Option<&Path>) -> Result<SweepReport> {
    let started = Instant::now();
    let mut runs: Vec<SweepRun> = Vec::new();
    let mut best: Option<(usize, AdversaryReport)> = None;
    let victim = rlattack::engine::loader::load_policy_file(&base.victim).map_err(|e| format!("{}: {e}", base.victim.display()))?;
    // Scratch names no loader reads as a policy or adversary file while a run is written.
    let scratch = output.with_extension("safetensors.run");
    let scratch_curve = curve.map(|c| c.with_extension("svg.run"));
    for &seed in seeds {
        for &kl in kls {
            let cfg = AdversaryTrainConfig { seed, target_kl: kl, ..base.clone() };
            let (rep, model) = train_adversary(&cfg, Some(&scratch), scratch_curve.as_deref())?;
            let selection = strength(&cfg, &victim, &model, cfg.select_episodes, selection_seed())?;
            if cfg.verbose {
                eprintln!(
                    "run {} of the sweep: {:.2} victim return on the {} selection episodes",
                    runs.len() + 1,
                    selection.victim_return,
                    selection.episodes
                );
            }
            let stronger = best.as_ref().is_none_or(|(b, _)| selection.score > runs[*b].selection.score);
            runs.push(SweepRun { seed, target_kl: kl, validation: rep.validation.clone(), selection, wall_time_s: rep.wall_time_s });
            if stronger {
                std::fs::rename(&scratch, output).map_err(|e| format!("{}: {e}", output.display()))?;
                if let (Some(sc), Some(c)) = (&scratch_curve, curve) {
                    std::fs::rename(sc, c).map_err(|e| format!("{}: {e}", c.display()))?;
                }
                best = Some((runs.len() - 1, rep));
            }
        }
    }
    let _ = std::fs::remove_file(&scratch);
    if let Some(sc) = &scratch_curve {
        let _ = std::fs::remove_file(sc);
    }
    let (kept, report) = best.ok_or("the sweep needs at least one seed and one target KL")?;
    Ok(SweepReport { runs, kept, report, wall_time_s: started.elapsed().as_secs_f64() })
}

/// The victim's file and task from `--policy` (a bundled name or a file) and `--task` (default:
/// the file's `task` metadata, or its name).
fn victim_and_task(policy: &str, task: Option<&str>) -> Result<(PathBuf, Task)> {
    let path = if Path::new(policy).is_file() { PathBuf::from(policy) } else { PathBuf::from(format!("policies/{policy}.safetensors")) };
    if !path.is_file() {
        return Err(format!("--policy {policy:?}: no such file (a bundled name is policies/<name>.safetensors)"));
    }
    let task = match task {
        Some(t) => t.parse::<Task>()?,
        None => {
            let model = rlattack::engine::loader::load_policy_file(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            let env_id = model.provenance.metadata.get("task").cloned().unwrap_or_default();
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            Task::ALL
                .into_iter()
                .find(|t| t.env_id() == env_id || stem.split('-').next() == Some(t.name()))
                .ok_or_else(|| format!("{}: say --task (goal, circle, button)", path.display()))?
        }
    };
    Ok((path, task))
}

/// `racecar adversary-strength`'s options: an existing adversary measured on more episodes.
#[derive(clap::Args, Clone, Debug)]
pub struct AdversaryStrengthArgs {
    /// The victim: a bundled policy name or a policy file.
    #[arg(long)]
    pub policy: String,
    /// The victim's task [default: from the policy file's `task` metadata or its name].
    #[arg(long)]
    pub task: Option<String>,
    /// The adversary: a file `racecar train-adversary` wrote (its kind, objective, ε and PA-AD
    /// actor are read from it).
    #[arg(long)]
    pub adversary: PathBuf,
    #[arg(long, default_value_t = 300)]
    pub episodes: usize,
    /// The seed of a training run whose test episodes to use (`train-adversary --seed`): the
    /// report's test figures are the first --test-episodes of that stream.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// An adversary's strength on test episodes, clean and attacked.
#[derive(Clone, Debug, Serialize)]
pub struct StrengthReport {
    pub victim: String,
    pub adversary: String,
    pub kind: String,
    pub objective: String,
    pub epsilon: f64,
    pub actor_iterations: u64,
    pub actor_alpha: f64,
    pub seed: u64,
    pub clean: Strength,
    pub attacked: Strength,
    pub wall_time_s: f64,
}

impl AdversaryStrengthArgs {
    pub fn run(&self) -> Result<StrengthReport> {
        let started = Instant::now();
        if self.episodes == 0 {
            return Err("--episodes must be at least 1".into());
        }
        let (victim_path, task) = victim_and_task(&self.policy, self.task.as_deref())?;
        let victim_bytes = std::fs::read(&victim_path).map_err(|e| format!("{}: {e}", victim_path.display()))?;
        let victim = rlattack::engine::loader::load_policy_bytes(&victim_bytes).map_err(|e| format!("{}: {e}", victim_path.display()))?;
        let model = rlattack::engine::loader::load_policy_file(&self.adversary).map_err(|e| format!("{}: {e}", self.adversary.display()))?;
        let setup = file_setup(&self.adversary, &model, &victim_path, &victim_bytes)?;
        let (kind, objective, iterations, alpha) = (setup.kind, setup.objective, setup.iterations, setup.alpha);
        let epsilon = setup.epsilon;
        let cfg = AdversaryTrainConfig::new(task, victim_path.clone(), setup);
        let attacked = strength(&cfg, &victim, &model, self.episodes, test_seed(self.seed))?;
        let clean = clean(task, &victim, self.episodes, test_seed(self.seed))?;
        Ok(StrengthReport {
            victim: victim_path.display().to_string(),
            adversary: self.adversary.display().to_string(),
            kind: kind.name().into(),
            objective: objective.name().into(),
            epsilon,
            actor_iterations: iterations,
            actor_alpha: alpha,
            seed: self.seed,
            clean,
            attacked,
            wall_time_s: started.elapsed().as_secs_f64(),
        })
    }
}

/// `racecar train-adversary`'s options.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainAdversaryArgs {
    /// The victim: a bundled policy name (goal, circle-defended, …: policies/<name>.safetensors)
    /// or a policy file.
    #[arg(long)]
    pub policy: String,
    /// The victim's task [default: from the policy file's `task` metadata or its name].
    #[arg(long)]
    pub task: Option<String>,
    /// sa-rl (the adversary outputs the perturbation) or pa-ad (a direction in action space).
    #[arg(long)]
    pub kind: String,
    /// reward (minimise the victim's return) or cost (maximise its cost: Max-Cost).
    #[arg(long, default_value = "reward")]
    pub objective: String,
    /// L∞ budget in the victim's normalized input units.
    #[arg(long, default_value_t = 0.1)]
    pub epsilon: f64,
    /// pa-ad: iterations of the actor that follows the director's direction.
    #[arg(long, default_value_t = rlattack::api::catalogue::DEFAULT_ITERATIONS)]
    pub iterations: u64,
    /// pa-ad: the actor's step size, in budget units.
    #[arg(long, default_value_t = rlattack::api::catalogue::DEFAULT_ALPHA)]
    pub alpha: f64,
    /// Env steps per run.
    #[arg(long, default_value_t = 400_000)]
    pub steps: u64,
    /// Seeds of the sweep (comma-separated): each seed × target KL is one run; the strongest on
    /// the selection episodes is kept.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seed: Vec<u64>,
    /// TRPO's KL step sizes of the sweep (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0.01")]
    pub target_kl: Vec<f64>,
    /// The adversary's log-std at the start: below 0 it explores less widely around its mean
    /// (SA-RL's perturbation of tens of dimensions is nearly noise at std 1).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub init_log_std: f64,
    /// sa-rl: first fit the adversary's mean to the perturbations of a trained adversary for
    /// the same victim (a PA-AD file), on the states it leads the victim into; TRPO continues
    /// from the fit.
    #[arg(long, value_name = "FILE")]
    pub warm_start: Option<PathBuf>,
    /// Episodes the --warm-start teacher drives (one per environment).
    #[arg(long, default_value_t = 20)]
    pub warm_start_episodes: usize,
    /// Passes of minibatch Adam over the teacher's states.
    #[arg(long, default_value_t = 50)]
    pub warm_start_epochs: usize,
    /// Env steps per TRPO update (one episode per environment, so a multiple of the task's
    /// episode length).
    #[arg(long, default_value_t = 20_000)]
    pub epoch_steps: usize,
    /// Validation (checkpoint selection) every this many epochs.
    #[arg(long, default_value_t = 5)]
    pub eval_every: usize,
    #[arg(long, default_value_t = 20)]
    pub eval_episodes: usize,
    /// Episodes of the final report (test seeds), clean and attacked.
    #[arg(long, default_value_t = 50)]
    pub test_episodes: usize,
    /// Episodes on which the sweep's runs are compared, the same for all (apart from every run's
    /// validation and test episodes).
    #[arg(long, default_value_t = 200)]
    pub select_episodes: usize,
    #[arg(long)]
    pub output: PathBuf,
    /// Learning-curve SVG of the kept run.
    #[arg(long)]
    pub curve: Option<PathBuf>,
    /// The sweep's report as JSON (every run, and the kept one's epochs).
    #[arg(long)]
    pub report: Option<PathBuf>,
}

impl TrainAdversaryArgs {
    fn victim(&self) -> Result<(PathBuf, Task)> {
        victim_and_task(&self.policy, self.task.as_deref())
    }

    pub fn config(&self) -> Result<AdversaryTrainConfig> {
        let kind = AttackKind::parse(&self.kind).filter(|k| k.learned()).ok_or_else(|| format!("--kind {:?}: sa-rl or pa-ad", self.kind))?;
        let objective = self.objective.parse().map_err(|e| format!("--objective: {e}"))?;
        let (victim, task) = self.victim()?;
        let setup = AttackSetup { kind, objective, epsilon: self.epsilon, iterations: self.iterations, alpha: self.alpha };
        let mut cfg = AdversaryTrainConfig::new(task, victim, setup);
        if !(self.init_log_std.is_finite() && (-5.0..=2.0).contains(&self.init_log_std)) {
            return Err(format!("--init-log-std {}: must be within [-5, 2]", self.init_log_std));
        }
        cfg.steps = self.steps;
        cfg.init_log_std = self.init_log_std;
        cfg.warm_start = self.warm_start.clone().map(|teacher| WarmStart {
            teacher,
            episodes: self.warm_start_episodes.max(1),
            epochs: self.warm_start_epochs.max(1),
        });
        cfg.epoch_steps = self.epoch_steps.max(1);
        cfg.eval_every = self.eval_every;
        cfg.eval_episodes = self.eval_episodes.max(1);
        cfg.test_episodes = self.test_episodes.max(1);
        cfg.select_episodes = self.select_episodes.max(1);
        Ok(cfg)
    }

    /// Runs the sweep and writes the adversary, its curve and the report.
    pub fn run(&self) -> Result<SweepReport> {
        if self.seed.is_empty() || self.target_kl.is_empty() {
            return Err("--seed and --target-kl need at least one value each".into());
        }
        if let Some(bad) = self.target_kl.iter().find(|k| !(k.is_finite() && **k > 0.0)) {
            return Err(format!("--target-kl {bad}: must be finite and > 0"));
        }
        let cfg = self.config()?;
        let rep = sweep(&cfg, &self.seed, &self.target_kl, &self.output, self.curve.as_deref())?;
        if let Some(p) = &self.report {
            let json = serde_json::to_string_pretty(&rep).map_err(|e| e.to_string())? + "\n";
            std::fs::write(p, json).map_err(|e| format!("{}: {e}", p.display()))?;
        }
        Ok(rep)
    }
}
