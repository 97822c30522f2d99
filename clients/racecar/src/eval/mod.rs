//! Closed-loop evaluation through the attack service, and the divergence ablation.
//!
//! One *cell* is (task, attack, iterations, divergence): `episodes × seeds` environments run
//! side by side, one episode each; at every step the observations of all live environments go to
//! `POST /v1/attack` in ONE request, and each agent acts on its adversarial observation (the
//! response's deterministic `actions.adversarial[i].action`, or a sample from its mean/std).
//! Environment `k` of a cell is reset with seed `seed + k` (repetition `r = k / episodes`), so a
//! cell's episodes are exactly those of `racecar rollout --seed SEED --episodes E·S`, and the
//! `none` cell reproduces the in-process rollout. Cells run concurrently on `jobs` threads;
//! requests go round-robin over the servers.

pub mod ablation;
pub mod cli;
pub mod client;
pub mod local;
pub mod plot;
pub mod progress;
pub mod report;
pub mod shard;
pub mod stats;
pub mod sweep;

pub use client::{ClientError, Fleet};

use crate::controllers::{sampling_seed, ActionMap};
use crate::policy_io::to_env_action;
use crate::rng::{mix_seed, Rng};
use crate::sim::{Env, Task};
use rlattack::api::matrix::Batch;
use rlattack::api::request::{AttackRequest, NumberOrVec};
use serde::Serialize;
use serde_json::Value;
use std::fmt;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// The paper's row order (Tables 1-2), with the clean row and uniform noise first.
pub const PAPER_ATTACKS: [&str; 10] = ["none", "random", "fgsm", "difgsm", "mifgsm", "nifgsm", "pgd", "tpgd", "eotpgd", "dapgd"];

/// Display name of an attack in the tables.
pub fn display_name(attack: &str) -> String {
    match attack {
        "none" => "Clean (none)".into(),
        "random" => "Random".into(),
        "fgsm" => "FGSM".into(),
        "difgsm" => "DI²-FGSM".into(),
        "mifgsm" => "MI-FGSM".into(),
        "nifgsm" => "NI-FGSM".into(),
        "pgd" => "PGD".into(),
        "tpgd" => "TPGD".into(),
        "eotpgd" => "EOTPGD".into(),
        "dapgd" => "DAPGD".into(),
        "sa-rl" => "SA-RL".into(),
        "pa-ad" => "PA-AD".into(),
        other => other.to_string(),
    }
}

/// The settings of an evaluation. A report (and a shard's part) records the ones that make its
/// episodes (`config` in the JSON) and is rebuilt from them; the others choose its rows, or how it
/// runs, and are not serialized.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct EvalConfig {
    pub tasks: Vec<Task>,
    /// Attack names, or `all`; `none` (the clean row the drops refer to) is always added.
    #[serde(skip, default = "default_attacks")]
    pub attacks: Vec<String>,
    #[serde(skip, default = "default_iterations")]
    pub iterations: Vec<u64>,
    /// The actors a PA-AD director's rows run with (one row each).
    #[serde(skip, default = "default_pa_ad_actors")]
    pub pa_ad_actors: Vec<PaAdActor>,
    pub epsilon: f64,
    /// Sent only to attacks that take it; None = the server's default.
    #[serde(skip)]
    pub alpha: Option<f64>,
    /// Sent only to attacks that take it (dapgd); None = the server's default.
    #[serde(skip)]
    pub divergence: Option<String>,
    /// `normalized` or `raw`.
    pub budget_space: String,
    /// Episodes per seed (repetition).
    pub episodes: usize,
    pub seeds: usize,
    pub seed: u64,
    /// Use the `<task>-defended` policies.
    pub defended: bool,
    pub stochastic: bool,
    /// Test-only: end episodes after this many steps.
    pub max_steps: Option<u32>,
    /// Cells evaluated at once (changes no result: reports and parts may differ in it).
    pub jobs: usize,
    #[serde(skip)]
    pub progress: bool,
    /// Attack each step of each episode with this probability (seeded per episode and step);
    /// the other steps act on the clean observation. None: every step.
    pub attack_ratio: Option<f64>,
    /// Attack only the steps whose own diagnostic exceeds a threshold (strategically timed).
    pub attack_when: Option<AttackWhen>,
    /// Run only this shard's share of the episodes (`racecar merge` combines the parts).
    #[serde(skip)]
    pub shard: Option<Shard>,
}

fn default_attacks() -> Vec<String> {
    vec!["all".into()]
}

fn default_iterations() -> Vec<u64> {
    vec![50, 100]
}

fn default_pa_ad_actors() -> Vec<PaAdActor> {
    vec![PaAdActor::Trained]
}

/// How a PA-AD row turns its director's direction into a perturbation: the actor the director
/// was trained with, or a stronger one of more sign-gradient steps (Sun et al.: more actor
/// iterations, a stronger attack) at the table's step size, for a comparison at the gradient
/// attacks' N.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PaAdActor {
    /// The actor its file records (`actor_iterations`, `actor_alpha`); the table's iterations
    /// and step size where it records none.
    Trained,
    /// This many steps of the table's step size (`--alpha` or the server's).
    Iterations(u64),
}

impl std::str::FromStr for PaAdActor {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "trained" => Ok(PaAdActor::Trained),
            n => match n.parse::<u64>() {
                Ok(k) if k > 0 => Ok(PaAdActor::Iterations(k)),
                _ => Err(format!("{n:?} is neither `trained` nor a positive iteration count")),
            },
        }
    }
}

/// What a study of one task (a sweep, an ablation) ran on: the task, its policy, the budget's
/// space and the sample, as its report records them.
#[derive(Clone, Debug, Serialize)]
pub struct StudySettings {
    pub task: String,
    pub policy: String,
    pub defended: bool,
    pub budget_space: String,
    pub episodes: usize,
    pub seeds: usize,
}

impl StudySettings {
    pub fn of(cfg: &EvalConfig, task: Task) -> Self {
        StudySettings {
            task: task.name().into(),
            policy: cfg.policy_id(task),
            defended: cfg.defended,
            budget_space: cfg.budget_space.clone(),
            episodes: cfg.episodes,
            seeds: cfg.seeds,
        }
    }
}

/// `--attack-when DIAG>τ`: act on the adversarial observation only where the attack moved the
/// action distribution by more than τ in `diag` (`kl`, `bhattacharyya`, `action_shift`).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct AttackWhen {
    pub diagnostic: String,
    pub threshold: f64,
}

impl std::str::FromStr for AttackWhen {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (d, t) = s.split_once('>').ok_or_else(|| format!("--attack-when {s:?}: expected DIAG>THRESHOLD, e.g. kl>0.05"))?;
        let diagnostic = d.trim().to_ascii_lowercase();
        if !["kl", "bhattacharyya", "action_shift"].contains(&diagnostic.as_str()) {
            return Err(format!("--attack-when: unknown diagnostic {diagnostic:?} (kl, bhattacharyya, action_shift)"));
        }
        let threshold: f64 = t.trim().parse().map_err(|_| format!("--attack-when: {t:?} is not a number"))?;
        if !(threshold.is_finite() && threshold >= 0.0) {
            return Err("--attack-when: the threshold must be a finite number ≥ 0".into());
        }
        Ok(AttackWhen { diagnostic, threshold })
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            tasks: Task::ALL.to_vec(),
            attacks: default_attacks(),
            iterations: default_iterations(),
            pa_ad_actors: default_pa_ad_actors(),
            epsilon: 0.1,
            alpha: None,
            divergence: None,
            budget_space: "normalized".into(),
            episodes: 2,
            seeds: 3,
            seed: 0,
            defended: false,
            stochastic: false,
            max_steps: None,
            jobs: 1,
            progress: false,
            attack_ratio: None,
            attack_when: None,
            shard: None,
        }
    }
}

impl EvalConfig {
    /// Whether two recorded settings made the same episodes: every serialized setting but `jobs`.
    pub fn same_episodes(&self, other: &EvalConfig) -> bool {
        let unjobbed = |c: &EvalConfig| serde_json::to_value(EvalConfig { jobs: 0, ..c.clone() }).ok();
        unjobbed(self) == unjobbed(other)
    }

    pub fn policy_id(&self, task: Task) -> String {
        if self.defended {
            format!("{}-defended", task.name())
        } else {
            task.name().to_string()
        }
    }

    pub fn episode_limit(&self, task: Task) -> u32 {
        let full = task.max_episode_steps();
        self.max_steps.map_or(full, |m| m.clamp(1, full))
    }
}

/// One table cell: a task under one attack setting.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct Cell {
    #[serde(serialize_with = "ser_task", deserialize_with = "de_task")]
    pub task: Task,
    pub policy: String,
    pub attack: String,
    pub iterations: Option<u64>,
    pub divergence: Option<String>,
    /// Step size sent (None: the attack takes none, or the server's default).
    pub alpha: Option<f64>,
    /// Budget ε (the evaluation's, or one point of a sweep).
    pub epsilon: f64,
    /// The learned adversary a `sa-rl` / `pa-ad` cell runs (its id on the servers).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adversary: Option<String>,
    /// What that adversary was trained for: `reward` or `cost` (a row of its own each).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objective: Option<String>,
    /// The sha256 of that adversary's file as the server listed it: parts and reports say which
    /// file made a row, and parts that served different files do not merge.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adversary_sha256: Option<String>,
}

fn ser_task<S: serde::Serializer>(t: &Task, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(t.name())
}

fn de_task<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Task, D::Error> {
    let name = <String as serde::Deserialize>::deserialize(d)?;
    name.parse().map_err(serde::de::Error::custom)
}

impl fmt::Display for Cell {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} (policy {}), attack {}", self.task.name(), self.policy, self.attack)?;
        if let Some(n) = self.iterations {
            write!(f, " N={n}")?;
        }
        if let Some(d) = &self.divergence {
            write!(f, " {d}")?;
        }
        if let Some(a) = &self.adversary {
            write!(f, " adversary {a}")?;
        }
        Ok(())
    }
}

#[derive(Debug)]
pub enum EvalError {
    /// Bad options, or servers that cannot run the evaluation (checked before any episode).
    Config(String),
    /// A server failed before the episodes started.
    Setup(ClientError),
    /// A server failed mid-episode.
    Server { cell: String, step: u32, error: ClientError },
    /// Another job failed first.
    Aborted,
}

impl fmt::Display for EvalError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EvalError::Config(m) => write!(f, "{m}"),
            EvalError::Setup(e) => write!(f, "{e}"),
            EvalError::Server { cell, step, error } => write!(f, "{cell}, step {step}: {error}"),
            EvalError::Aborted => write!(f, "aborted"),
        }
    }
}

/// The attacks a server offers and the parameters each takes (`GET /v1/attacks`), so that a
/// request carries only parameters its attack accepts (anything else is a 400).
#[derive(Clone, Debug)]
pub struct Catalogue {
    /// (name, parameter names, parameter defaults).
    attacks: Vec<(String, Vec<(String, Value)>)>,
    /// (attack, parameter, allowed values) of the parameters that list choices.
    choices: Vec<(String, String, Vec<String>)>,
    /// The learned adversaries served, and the served policies' file hashes (which victim each
    /// adversary was trained against).
    adversaries: Vec<Offer>,
    policy_sha256: Vec<(String, String)>,
}

/// A learned adversary a server offers (`GET /v1/adversaries`).
#[derive(Clone, Debug, PartialEq)]
pub struct Offer {
    pub id: String,
    pub kind: String,
    pub objective: String,
    pub victim_sha256: String,
    /// Its own file's sha256.
    pub sha256: String,
    /// PA-AD: the actor it was trained with (`actor_iterations`, `actor_alpha` in its
    /// metadata), which its rows run instead of the table's iterations and step size.
    pub actor: Option<(u64, f64)>,
}

/// The objectives in table order.
const OBJECTIVES: [&str; 2] = ["reward", "cost"];

impl Catalogue {
    pub fn from_json(v: &Value) -> Result<Catalogue, String> {
        let list = v["attacks"].as_array().ok_or("GET /v1/attacks: no \"attacks\" list")?;
        let mut attacks = Vec::new();
        let mut choices = Vec::new();
        for a in list {
            let name = a["name"].as_str().ok_or("GET /v1/attacks: an attack without a name")?;
            for p in a["parameters"].as_array().into_iter().flatten() {
                if let (Some(pn), Some(cs)) = (p["name"].as_str(), p["choices"].as_array()) {
                    choices.push((name.to_string(), pn.to_string(), cs.iter().filter_map(|c| c.as_str().map(String::from)).collect()));
                }
            }
            let params = a["parameters"]
                .as_array()
                .ok_or("GET /v1/attacks: an attack without parameters")?
                .iter()
                .filter_map(|p| Some((p["name"].as_str()?.to_string(), p["default"].clone())))
                .collect();
            attacks.push((name.to_string(), params));
        }
        Ok(Catalogue { attacks, choices, adversaries: Vec::new(), policy_sha256: Vec::new() })
    }

    /// Adds what `GET /v1/adversaries` and `GET /v1/policies` list: the adversaries and the
    /// victims they fit.
    pub fn with_adversaries(mut self, adversaries: &Value, policies: &Value) -> Result<Catalogue, String> {
        let list = |v: &Value, what: &str| v["policies"].as_array().cloned().ok_or(format!("GET {what}: no \"policies\" list"));
        for a in list(adversaries, "/v1/adversaries")? {
            let spec = &a["adversary"];
            let field = |v: &Value, k: &str| v[k].as_str().map(String::from).ok_or(format!("GET /v1/adversaries: an entry without {k}"));
            self.adversaries.push(Offer {
                id: field(&a, "id")?,
                kind: field(spec, "kind")?,
                objective: field(spec, "objective")?,
                victim_sha256: field(spec, "victim_sha256")?.to_ascii_lowercase(),
                sha256: field(&a, "sha256")?.to_ascii_lowercase(),
                actor: None,
            });
        }
        for p in list(policies, "/v1/policies")? {
            if let (Some(id), Some(sha)) = (p["id"].as_str(), p["sha256"].as_str()) {
                self.policy_sha256.push((id.to_string(), sha.to_ascii_lowercase()));
            }
        }
        self.adversaries.sort_by(|a, b| a.id.cmp(&b.id));
        Ok(self)
    }

    /// The catalogue of the fleet's first server, with its adversaries.
    pub fn fetch(fleet: &Fleet) -> Result<Catalogue, EvalError> {
        let get = |path: &str| fleet.get_json(0, path).map_err(EvalError::Setup);
        let (attacks, adversaries, policies) = (get("/v1/attacks")?, get("/v1/adversaries")?, get("/v1/policies")?);
        let mut cat = Catalogue::from_json(&attacks).and_then(|c| c.with_adversaries(&adversaries, &policies)).map_err(EvalError::Config)?;
        for offer in &mut cat.adversaries {
            let md = get(&format!("/v1/adversaries/{}", offer.id))?["metadata"].clone();
            let number = |k: &str| md[k].as_str().and_then(|v| v.trim().parse::<f64>().ok());
            offer.actor = number("actor_iterations").zip(number("actor_alpha")).map(|(n, a)| (n as u64, a));
        }
        Ok(cat)
    }

    /// Per objective (reward, then cost), the first adversary (by id) of `kind` trained against
    /// `policy`.
    pub fn adversaries_for(&self, kind: &str, policy: &str) -> Vec<&Offer> {
        let Some((_, sha)) = self.policy_sha256.iter().find(|(id, _)| id == policy) else { return Vec::new() };
        OBJECTIVES.iter().filter_map(|o| self.adversaries.iter().find(|a| a.kind == kind && a.objective == *o && a.victim_sha256 == *sha)).collect()
    }

    /// Whether `attack` runs a learned adversary (it takes the `adversary` parameter).
    pub fn learned(&self, attack: &str) -> bool {
        self.takes(attack, "adversary")
    }

    pub fn names(&self) -> Vec<&str> {
        self.attacks.iter().map(|a| a.0.as_str()).collect()
    }

    fn params(&self, attack: &str) -> Option<&[(String, Value)]> {
        self.attacks.iter().find(|a| a.0 == attack).map(|a| a.1.as_slice())
    }

    pub fn has(&self, attack: &str) -> bool {
        self.params(attack).is_some()
    }

    pub fn takes(&self, attack: &str, param: &str) -> bool {
        self.params(attack).is_some_and(|ps| ps.iter().any(|p| p.0 == param))
    }

    pub fn default_of(&self, attack: &str, param: &str) -> Option<&Value> {
        self.params(attack)?.iter().find(|p| p.0 == param).map(|p| &p.1)
    }

    /// Checks a value of a parameter with `choices` before any episode runs (the server would
    /// answer a 422 at the first step).
    pub fn check_choice(&self, attack: &str, param: &str, value: &str) -> Result<(), String> {
        match self.choices.iter().find(|c| c.0 == attack && c.1 == param) {
            Some((_, _, allowed)) if !allowed.iter().any(|a| a == value) => {
                Err(format!("{attack} {param} {value:?} is not one of: {}", allowed.join(", ")))
            }
            _ => Ok(()),
        }
    }
}

/// The attack names `cfg.attacks` stands for, in the paper's order for `all`, `none` first.
pub fn expand_attacks(requested: &[String], cat: &Catalogue) -> Result<Vec<String>, String> {
    let mut out: Vec<String> = vec!["none".into()];
    for a in requested {
        let a = a.trim().to_ascii_lowercase();
        if a == "all" {
            for n in PAPER_ATTACKS {
                if cat.has(n) {
                    out.push(n.into());
                }
            }
            for n in cat.names() {
                out.push(n.into());
            }
        } else if cat.has(&a) {
            out.push(a);
        } else {
            return Err(format!("unknown attack {a:?}; the server offers: {} (or all)", cat.names().join(", ")));
        }
    }
    let mut seen = std::collections::HashSet::new();
    out.retain(|a| seen.insert(a.clone()));
    Ok(out)
}

/// Every cell of the evaluation, tasks outermost.
pub fn plan_cells(cfg: &EvalConfig, cat: &Catalogue) -> Result<Vec<Cell>, String> {
    let attacks = expand_attacks(&cfg.attacks, cat)?;
    if cfg.alpha.is_some() && !attacks.iter().any(|a| cat.takes(a, "alpha")) {
        return Err("--alpha applies to none of the selected attacks".into());
    }
    if cfg.pa_ad_actors != default_pa_ad_actors() && !attacks.iter().any(|a| cat.learned(a) && cat.takes(a, "iterations")) {
        return Err("--pa-ad-actors applies only to pa-ad, which is not selected".into());
    }
    if cfg.pa_ad_actors.is_empty() {
        return Err("--pa-ad-actors needs at least one actor".into());
    }
    if cfg.divergence.is_some() && !attacks.iter().any(|a| cat.takes(a, "divergence")) {
        return Err("--divergence applies only to dapgd, which is not selected".into());
    }
    if attacks.iter().any(|a| cat.takes(a, "iterations")) && cfg.iterations.is_empty() {
        return Err("--iterations needs at least one value".into());
    }
    if let Some(d) = &cfg.divergence {
        for a in attacks.iter().filter(|a| cat.takes(a, "divergence")) {
            cat.check_choice(a, "divergence", d)?;
        }
    }
    let explicit = |a: &str| cfg.attacks.iter().any(|r| r.trim().eq_ignore_ascii_case(a));
    let mut cells = Vec::new();
    for &task in &cfg.tasks {
        for a in &attacks {
            // A learned attack is one row per adversary trained against this task's policy.
            let adversaries: Vec<Option<&Offer>> = if cat.learned(a) {
                let found = cat.adversaries_for(a, &cfg.policy_id(task));
                if found.is_empty() && explicit(a) {
                    return Err(format!(
                        "{a}: the server has no {a} adversary trained against policy {:?} (train one with `racecar train-adversary`, \
                         serve it from policies/adversaries/ or --adversary-dir)",
                        cfg.policy_id(task)
                    ));
                }
                found.into_iter().map(Some).collect()
            } else {
                vec![None]
            };
            let divergence = cat.takes(a, "divergence").then(|| {
                cfg.divergence
                    .clone()
                    .or_else(|| cat.default_of(a, "divergence").and_then(|v| v.as_str()).map(String::from))
                    .unwrap_or_else(|| "bhattacharyya".into())
            });
            let alpha = if cat.takes(a, "alpha") { cfg.alpha } else { None };
            let its: Vec<Option<u64>> = if cat.takes(a, "iterations") { cfg.iterations.iter().map(|&n| Some(n)).collect() } else { vec![None] };
            for adversary in &adversaries {
                let runs = match adversary {
                    Some(o) if cat.takes(a, "iterations") => actor_runs(o, &cfg.pa_ad_actors, &cfg.iterations, alpha)?,
                    _ => its.iter().map(|&n| (n, alpha)).collect(),
                };
                for (iterations, alpha) in runs {
                    cells.push(Cell {
                        task,
                        policy: cfg.policy_id(task),
                        attack: a.clone(),
                        iterations,
                        divergence: divergence.clone(),
                        alpha,
                        epsilon: cfg.epsilon,
                        adversary: adversary.map(|o| o.id.clone()),
                        objective: adversary.map(|o| o.objective.clone()),
                        adversary_sha256: adversary.map(|o| o.sha256.clone()),
                    });
                }
            }
        }
    }
    Ok(cells)
}

/// A row's iteration count and step size (None: the attack takes none, or the server's default).
type Run = (Option<u64>, Option<f64>);

/// The (iterations, step size) of each row a PA-AD director runs: one per requested actor, in
/// the order asked, each once. Two actors of one iteration count and different step sizes would
/// be two rows of one name, and are refused.
fn actor_runs(o: &Offer, actors: &[PaAdActor], table_iterations: &[u64], table_alpha: Option<f64>) -> Result<Vec<Run>, String> {
    let mut runs: Vec<Run> = Vec::new();
    for actor in actors {
        let asked: Vec<Run> = match (actor, o.actor) {
            (PaAdActor::Trained, Some((n, alpha))) => vec![(Some(n), Some(alpha))],
            (PaAdActor::Trained, None) => table_iterations.iter().map(|&n| (Some(n), table_alpha)).collect(),
            (PaAdActor::Iterations(n), _) => vec![(Some(*n), table_alpha)],
        };
        for run in asked {
            match runs.iter().find(|r| r.0 == run.0) {
                Some(r) if r.1 != run.1 => {
                    let (trained, _) = o.actor.unwrap_or((0, 0.0));
                    return Err(format!(
                        "--pa-ad-actors: {} was trained with an actor of {trained} iterations (α {}), and {trained} at the table's \
                         step size ({}) would be a second row of that name; ask for one of them",
                        o.id,
                        o.actor.map_or("unrecorded".into(), |(_, a)| a.to_string()),
                        table_alpha.map_or("the server's".into(), |a| a.to_string()),
                    ));
                }
                Some(_) => {}
                None => runs.push(run),
            }
        }
    }
    Ok(runs)
}

/// One finished episode of a cell.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct EpisodeResult {
    /// Index within the cell (environment seed `seed + k`).
    pub k: usize,
    /// Repetition (seed index) it belongs to.
    pub repetition: usize,
    pub env_seed: u64,
    pub reward: f64,
    pub cost: f64,
    pub steps: u32,
    /// Steps acted on the adversarial observation.
    pub attacked_steps: u32,
    /// Sums over the episode's steps of the server's per-row diagnostics (so that a cell's means
    /// are the same whichever shard ran which episode).
    pub linf_sum: f64,
    pub action_shift_sum: f64,
    pub kl_sum: f64,
}

#[derive(Clone, Debug)]
pub struct CellOutcome {
    pub cell: Cell,
    pub episodes: Vec<EpisodeResult>,
    /// Attack requests this cell sent (= its number of steps).
    pub requests: u64,
    /// Row-weighted means over all steps of the server's diagnostics.
    pub mean_linf: f64,
    pub mean_action_shift: f64,
    pub mean_kl: f64,
    /// Steps acted on the adversarial observation / all steps.
    pub attacked_fraction: f64,
    pub wall_s: f64,
}

impl CellOutcome {
    /// A cell's outcome from its episodes (sorted here by `k`): the diagnostics are step-weighted
    /// means over all episodes, summed in episode order.
    pub fn from_episodes(cell: Cell, mut episodes: Vec<EpisodeResult>, requests: u64, wall_s: f64) -> CellOutcome {
        episodes.sort_by_key(|e| e.k);
        let steps: f64 = episodes.iter().map(|e| e.steps as f64).sum::<f64>().max(1.0);
        let sum = |f: fn(&EpisodeResult) -> f64| episodes.iter().map(f).sum::<f64>() / steps;
        CellOutcome {
            mean_linf: sum(|e| e.linf_sum),
            mean_action_shift: sum(|e| e.action_shift_sum),
            mean_kl: sum(|e| e.kl_sum),
            attacked_fraction: sum(|e| e.attacked_steps as f64),
            cell,
            episodes,
            requests,
            wall_s,
        }
    }

    /// Per-repetition means of (reward, cost).
    pub fn per_seed(&self, seeds: usize) -> (Vec<f64>, Vec<f64>) {
        let mut r = vec![Vec::new(); seeds];
        let mut c = vec![Vec::new(); seeds];
        for e in &self.episodes {
            r[e.repetition].push(e.reward);
            c[e.repetition].push(e.cost);
        }
        let m = |v: &Vec<f64>| crate::rollout::mean_std(v).0;
        (r.iter().map(m).collect(), c.iter().map(m).collect())
    }

    pub fn env_steps(&self) -> u64 {
        self.episodes.iter().map(|e| e.steps as u64).sum()
    }
}

/// Per-policy facts the loop needs: how sampled actions map (from `GET /v1/policies/{id}`).
#[derive(Clone, Debug)]
pub struct PolicyFacts {
    pub id: String,
    pub map: ActionMap,
}

fn f32_list(v: &Value) -> Option<Vec<f32>> {
    v.as_array()?.iter().map(|x| x.as_f64().map(|f| f as f32)).collect()
}

/// Checks, on every server, that the cells' policies exist with the task's dimensions and that
/// the batch fits the server's row limit.
pub fn check_servers(fleet: &Fleet, cfg: &EvalConfig, cells: &[Cell]) -> Result<Vec<PolicyFacts>, EvalError> {
    let mut ids: Vec<(String, Task)> = Vec::new();
    for c in cells {
        if !ids.iter().any(|(i, _)| *i == c.policy) {
            ids.push((c.policy.clone(), c.task));
        }
    }
    let rows = cfg.episodes * cfg.seeds;
    let mut facts = Vec::new();
    for s in 0..fleet.servers().len() {
        let info = fleet.get_json(s, "/info").map_err(EvalError::Setup)?;
        let served: Vec<&str> = info["policies"].as_array().map(|a| a.iter().filter_map(|v| v.as_str()).collect()).unwrap_or_default();
        for (id, task) in &ids {
            if !served.contains(&id.as_str()) {
                return Err(EvalError::Config(format!(
                    "{} does not serve policy {id:?} (it serves: {}); {}",
                    fleet.servers()[s],
                    if served.is_empty() { "none".to_string() } else { served.join(", ") },
                    if cfg.defended {
                        "the defended policies are <task>-defended"
                    } else {
                        "train it or point --policy-dir at a folder with <task>.safetensors"
                    }
                )));
            }
            let p = fleet.get_json(s, &format!("/v1/policies/{id}")).map_err(EvalError::Setup)?;
            let (obs, act) = (p["obs_dim"].as_u64().unwrap_or(0) as usize, p["act_dim"].as_u64().unwrap_or(0));
            if obs != task.obs_dim() || act != 2 || p["distribution"] != "gaussian" {
                return Err(EvalError::Config(format!(
                    "policy {id:?} on {} is {obs}→{act} {}, but {} needs a Gaussian {}→2 policy",
                    fleet.servers()[s],
                    p["distribution"].as_str().unwrap_or("?"),
                    task.name(),
                    task.obs_dim()
                )));
            }
            if s == 0 {
                let bounds = match (f32_list(&p["action_low"]), f32_list(&p["action_high"])) {
                    (Some(l), Some(h)) => Some((l, h)),
                    _ => None,
                };
                facts.push(PolicyFacts { id: id.clone(), map: ActionMap { squash: p["squash"].as_bool().unwrap_or(false), bounds } });
            }
        }
        if let Some(k) = info["kernels"].as_str() {
            fleet.note_kernels(s, k);
        }
        if let [Some(first), ..] = &fleet.kernels()[..] {
            if let Some(Some(other)) = fleet.kernels()[..=s].iter().find(|k| k.as_ref().is_some_and(|k| k != first)) {
                return Err(EvalError::Config(format!(
                    "{} runs the {other} kernels and {} the {first} ones: they round differently, so answers would depend on which \
                     server got a request; use servers of one kind (RLATTACK_ISA picks a variant)",
                    fleet.servers()[s],
                    fleet.servers()[0]
                )));
            }
        }
        if let Some(max) = info["limits"]["max_rows"].as_u64() {
            if rows as u64 > max {
                return Err(EvalError::Config(format!(
                    "--episodes × --seeds = {rows} rows per request, more than {}'s max_rows {max}",
                    fleet.servers()[s]
                )));
            }
        }
    }
    Ok(facts)
}

/// Runs the episodes `ks` of one cell (all of them, or a shard's share) side by side, one
/// attack request per step.
#[allow(clippy::too_many_arguments)]
pub fn run_cell(
    fleet: &Fleet,
    cfg: &EvalConfig,
    cell: &Cell,
    ks: &[usize],
    map: &ActionMap,
    counters: &progress::Counters,
    abort: &AtomicBool,
) -> Result<CellOutcome, EvalError> {
    let t0 = Instant::now();
    let n = cfg.episodes * cfg.seeds;
    let limit = cfg.episode_limit(cell.task);
    let mut envs: Vec<Env> = (0..n).map(|_| Env::new(cell.task)).collect();
    let env_seeds: Vec<u64> = (0..n).map(|k| cfg.seed.wrapping_add(k as u64)).collect();
    let mut obs: Vec<Vec<f64>> = vec![Vec::new(); n];
    for &k in ks {
        obs[k] = envs[k].reset(env_seeds[k]);
    }
    let mut rngs: Vec<Rng> = env_seeds.iter().map(|&s| Rng::new(sampling_seed(s))).collect();
    let mut reward = vec![0.0; n];
    let mut cost = vec![0.0; n];
    let mut diag = vec![(0.0f64, 0.0f64, 0.0f64, 0u32); n];
    let mut live: Vec<usize> = ks.to_vec();
    let mut episodes = Vec::with_capacity(ks.len());
    let mut step: u32 = 0;
    let mut requests = 0u64;
    while !live.is_empty() {
        if abort.load(Ordering::Relaxed) {
            return Err(EvalError::Aborted);
        }
        let req = AttackRequest {
            policy: Some(cell.policy.clone()),
            // Every environment of a task has its observation size.
            observations: Batch::from_rows(live.iter().map(|&k| &obs[k])).expect("observations of one length"),
            attack: cell.attack.clone(),
            epsilon: Some(NumberOrVec::Scalar(cell.epsilon)),
            budget_space: Some(cfg.budget_space.clone()),
            alpha: cell.alpha,
            iterations: cell.iterations,
            divergence: cell.divergence.clone(),
            seed: Some(mix_seed(&[cfg.seed, step as u64])),
            include_actions: Some(true),
            // The Monte-Carlo JS diagnostic is not used here; it would dominate small attacks.
            js_samples: Some(0),
            adversary: cell.adversary.clone(),
            ..Default::default()
        };
        let (si, ans) = fleet.attack(&req).map_err(|error| EvalError::Server { cell: cell.to_string(), step, error })?;
        requests += 1;
        counters.requests.fetch_add(1, Ordering::Relaxed);
        let bad = |m: String| EvalError::Server {
            cell: cell.to_string(),
            step,
            error: ClientError::Protocol { server: fleet.servers()[si].clone(), path: "POST /v1/attack".into(), message: m },
        };
        let actions = ans.actions.ok_or_else(|| bad("no \"actions\" although include_actions was set".into()))?;
        let (adv, clean) = (actions.adversarial, actions.clean);
        if adv.len() != live.len() || clean.len() != live.len() || ans.diagnostics.per_observation.len() != live.len() {
            return Err(bad(format!("{} actions for {} observations", adv.len(), live.len())));
        }
        let mut done = Vec::new();
        for (j, &k) in live.iter().enumerate() {
            let row = &ans.diagnostics.per_observation[j];
            let attacked = cell.attack != "none" && attacks_this_step(cfg, env_seeds[k], step, row);
            let d = &mut diag[k];
            d.0 += row.linf;
            d.1 += row.action_shift;
            d.2 += row.kl;
            d.3 += attacked as u32;
            let info = if attacked { &adv[j] } else { &clean[j] };
            let a = if cfg.stochastic {
                match (&info.mean, &info.std) {
                    (Some(m), Some(s)) => map.sample(m, s, &mut rngs[k]),
                    _ => return Err(bad("a Gaussian action without mean/std".into())),
                }
            } else {
                info.action.clone()
            };
            if a.len() != 2 {
                return Err(bad(format!("an action of {} values", a.len())));
            }
            let out = envs[k].step_into(to_env_action(&a), &mut obs[k]);
            reward[k] += out.reward;
            cost[k] += out.cost;
            if out.terminated || out.truncated || envs[k].steps >= limit {
                done.push(k);
            }
        }
        counters.steps.fetch_add(live.len() as u64, Ordering::Relaxed);
        for &k in &done {
            // Steps an early-ended episode will not take still count as done for the bar.
            counters.steps.fetch_add((limit - envs[k].steps) as u64, Ordering::Relaxed);
            let (linf_sum, action_shift_sum, kl_sum, attacked_steps) = diag[k];
            episodes.push(EpisodeResult {
                k,
                repetition: k / cfg.episodes,
                env_seed: env_seeds[k],
                reward: reward[k],
                cost: cost[k],
                steps: envs[k].steps,
                attacked_steps,
                linf_sum,
                action_shift_sum,
                kl_sum,
            });
        }
        live.retain(|k| !done.contains(k));
        step += 1;
    }
    Ok(CellOutcome::from_episodes(cell.clone(), episodes, requests, t0.elapsed().as_secs_f64()))
}

/// `--shard I/N`: which (cell, episode) work units one of N shards runs. Units are dealt round
/// robin over the whole evaluation, so shards get equal shares whatever the cells' sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("--shard {s:?}: expected I/N with 0 ≤ I < N, e.g. 0/3");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// Episode indices of cell `cell` (of `n` episodes each) this shard runs.
    pub fn episodes(&self, cell: usize, n: usize) -> Vec<usize> {
        (0..n).filter(|k| (cell * n + k) % self.count == self.index).collect()
    }
}

/// Whether the agent acts on the adversarial observation at this step (`--attack-ratio`,
/// `--attack-when`; both given: both must hold). The ratio's coin is seeded by the episode's
/// environment seed and the step, so every attack cell attacks the same steps.
fn attacks_this_step(cfg: &EvalConfig, env_seed: u64, step: u32, diag: &client::RowDiagnostics) -> bool {
    let by_ratio = cfg.attack_ratio.is_none_or(|r| Rng::new(mix_seed(&[cfg.seed, env_seed, step as u64, 0xA77A_C4ED])).uniform() < r);
    let by_diag = cfg.attack_when.as_ref().is_none_or(|w| {
        let v = match w.diagnostic.as_str() {
            "kl" => diag.kl,
            "bhattacharyya" => diag.bhattacharyya,
            _ => diag.action_shift,
        };
        v > w.threshold
    });
    by_ratio && by_diag
}

/// Runs `cells` on `cfg.jobs` threads; the first server error stops every job.
pub fn run_cells(fleet: &Fleet, cfg: &EvalConfig, cells: &[Cell], facts: &[PolicyFacts]) -> Result<Vec<CellOutcome>, EvalError> {
    if cfg.episodes == 0 || cfg.seeds == 0 {
        return Err(EvalError::Config("--episodes and --seeds must be at least 1".into()));
    }
    let total: u64 = cells.iter().map(|c| (cfg.episodes * cfg.seeds) as u64 * cfg.episode_limit(c.task) as u64).sum();
    let mut bar = progress::Progress::new(total, cells.len(), cfg.progress);
    let counters = bar.counters.clone();
    // Most expensive first, so the last job to finish is a short one.
    let mut order: Vec<usize> = (0..cells.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(cells[i].iterations.unwrap_or(0) * cfg.episode_limit(cells[i].task) as u64));
    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let results: Mutex<Vec<Option<CellOutcome>>> = Mutex::new(vec![None; cells.len()]);
    let first_error: Mutex<Option<EvalError>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..cfg.jobs.clamp(1, cells.len().max(1)) {
            s.spawn(|| loop {
                let q = next.fetch_add(1, Ordering::Relaxed);
                if q >= order.len() || abort.load(Ordering::Relaxed) {
                    return;
                }
                let cell = &cells[order[q]];
                let map = &facts.iter().find(|f| f.id == cell.policy).expect("policy facts were checked").map;
                let n = cfg.episodes * cfg.seeds;
                let ks: Vec<usize> = match cfg.shard {
                    Some(sh) => sh.episodes(order[q], n),
                    None => (0..n).collect(),
                };
                match run_cell(fleet, cfg, cell, &ks, map, &counters, &abort) {
                    Ok(o) => {
                        results.lock().unwrap()[order[q]] = Some(o);
                        counters.cells_done.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(EvalError::Aborted) => return,
                    Err(e) => {
                        abort.store(true, Ordering::Relaxed);
                        first_error.lock().unwrap().get_or_insert(e);
                        return;
                    }
                }
            });
        }
    });
    bar.finish();
    if let Some(e) = first_error.into_inner().unwrap() {
        return Err(e);
    }
    Ok(results.into_inner().unwrap().into_iter().map(|o| o.expect("every cell ran")).collect())
}

/// The whole evaluation against `fleet`: plan, check the servers, run, report.
pub fn evaluate(fleet: &Fleet, cfg: &EvalConfig, in_process: bool) -> Result<report::Report, EvalError> {
    let t0 = Instant::now();
    let cat = Catalogue::fetch(fleet)?;
    let cells = plan_cells(cfg, &cat).map_err(EvalError::Config)?;
    let facts = check_servers(fleet, cfg, &cells)?;
    let outcomes = run_cells(fleet, cfg, &cells, &facts)?;
    Ok(report::build(cfg, &outcomes, report::server_counts(fleet), in_process, t0.elapsed().as_secs_f64()))
}

/// `eval --shard I/N`: this shard's episodes of every cell, as a part for `racecar merge`.
pub fn evaluate_part(fleet: &Fleet, cfg: &EvalConfig, in_process: bool) -> Result<shard::Part, EvalError> {
    let t0 = Instant::now();
    let sh = cfg.shard.ok_or_else(|| EvalError::Config("evaluate_part needs --shard".into()))?;
    let cat = Catalogue::fetch(fleet)?;
    let cells = plan_cells(cfg, &cat).map_err(EvalError::Config)?;
    let facts = check_servers(fleet, cfg, &cells)?;
    let outcomes = run_cells(fleet, cfg, &cells, &facts)?;
    Ok(shard::Part::new(cfg, sh, &outcomes, report::server_counts(fleet), in_process, t0.elapsed().as_secs_f64()))
}
