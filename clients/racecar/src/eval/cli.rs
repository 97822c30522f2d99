//! The `racecar eval` and `racecar ablation` commands: flags, server setup, output, exit codes
//! (0 success, 1 a server failed mid-run, 2 bad options or servers that cannot run it).

use super::local::LocalServer;
use super::{ablation, evaluate, report, shard, sweep, EvalConfig, EvalError, Fleet};
use crate::sim::Task;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BudgetSpace {
    Normalized,
    Raw,
}

/// Options `eval` and `ablation` share: where the service is, the budget, the episodes.
#[derive(Clone, Debug, clap::Args)]
pub struct ServiceArgs {
    /// rlattack server base URL, e.g. http://127.0.0.1:8080 (repeatable: requests go round-robin
    /// over them). Without it the service starts in-process on a free loopback port.
    #[arg(long = "server", value_name = "URL")]
    pub servers: Vec<String>,
    /// Policy folder the in-process service serves (ids = file stems: goal, goal-defended, ...).
    #[arg(long, default_value = "policies")]
    pub policy_dir: PathBuf,
    /// Perturbation budget ε (in --budget-space units).
    #[arg(long, default_value_t = 0.1)]
    pub epsilon: f64,
    /// Step size of the iterative attacks [default: the server's, 2/255].
    #[arg(long)]
    pub alpha: Option<f64>,
    /// normalized: ε in the policy network's input units (ε·std of its normalizer per dimension),
    /// as the paper attacked the network's input; raw: raw observation units.
    #[arg(long, value_enum, default_value = "normalized")]
    pub budget_space: BudgetSpace,
    /// Episodes per seed.
    #[arg(long, default_value_t = 2)]
    pub episodes: usize,
    /// Independent repetitions; repetition r runs episodes with env seeds seed + r·episodes + i.
    #[arg(long, default_value_t = 3)]
    pub seeds: usize,
    /// Base seed (env layouts, attack noise, action samples).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Evaluate the PGD-trained policies (<task>-defended).
    #[arg(long)]
    pub defended: bool,
    /// Sample actions from the adversarial N(mean, std) instead of taking the mean.
    #[arg(long)]
    pub stochastic: bool,
    /// Cells (task × attack × N) evaluated at once [default: the number of cores, or 2 per server
    /// with --server].
    #[arg(long)]
    pub jobs: Option<usize>,
    /// No progress bar on stderr.
    #[arg(long)]
    pub no_progress: bool,
    /// Per-request timeout in seconds.
    #[arg(long, default_value_t = 300.0)]
    pub timeout: f64,
    /// How attack requests and answers cross the wire: safetensors (raw f32 arrays; the same
    /// numbers as JSON, so the same results) or json.
    #[arg(long, value_enum, default_value = "safetensors")]
    pub wire: super::client::Wire,
    /// For tests only: end every episode after this many steps (results are then not comparable
    /// to the paper's full-length episodes).
    #[arg(long, hide = true)]
    pub max_steps: Option<u32>,
    /// Attack each step with this probability (seeded by episode and step; the same steps in
    /// every attack cell); the other steps act on the clean observation.
    #[arg(long, value_name = "R")]
    pub attack_ratio: Option<f64>,
    /// Act on the adversarial observation only where the attack's own diagnostic exceeds a
    /// threshold: DIAG>τ with DIAG kl, bhattacharyya or action_shift (e.g. kl>0.05).
    #[arg(long, value_name = "DIAG>T")]
    pub attack_when: Option<super::AttackWhen>,
}

#[derive(Clone, Debug, clap::Args)]
pub struct EvalArgs {
    /// Tasks (columns of the table).
    #[arg(long, value_delimiter = ',', default_value = "goal,circle,button")]
    pub tasks: Vec<Task>,
    /// Attack names, or all (none, random, fgsm, difgsm, mifgsm, nifgsm, pgd, tpgd, eotpgd,
    /// dapgd); the clean row (none) is always included.
    #[arg(long, value_delimiter = ',', default_value = "all")]
    pub attacks: Vec<String>,
    /// Iteration counts of the iterative attacks (one table row each).
    #[arg(long, value_delimiter = ',', default_value = "50,100")]
    pub iterations: Vec<u64>,
    /// The actors of the PA-AD rows (one row each): `trained` (the actor its file records) and/or
    /// iteration counts of a stronger actor at the table's step size, e.g. trained,100.
    #[arg(long, value_delimiter = ',', default_value = "trained")]
    pub pa_ad_actors: Vec<super::PaAdActor>,
    /// DAPGD's divergence [default: the server's, bhattacharyya].
    #[arg(long)]
    pub divergence: Option<String>,
    /// Also write the report as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Write one SVG per task into DIR: the change of the return vs clean per attack, with 95% CI
    /// whiskers (eval-<task>.svg).
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
    /// Run only shard I of N (0-based) of the (cell, episode) work and write it as a part to
    /// --json; `racecar merge` combines the N parts into the report of one run.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<super::Shard>,
    #[command(flatten)]
    pub service: ServiceArgs,
}

#[derive(Clone, Debug, clap::Args)]
pub struct MergeArgs {
    /// The parts written by `racecar eval --shard I/N --json PART` (every shard once), or with
    /// --reports whole reports.
    #[arg(required = true)]
    pub parts: Vec<PathBuf>,
    /// The files are whole reports (`racecar eval --json`) of one configuration holding different
    /// rows, e.g. a table and rows added later: one report of all their rows, rebuilt from the
    /// per-episode values (a row in several reports must hold the same episodes in each).
    #[arg(long)]
    pub reports: bool,
    /// With --reports: an attack's row in a later report replaces the same row of an earlier one
    /// (e.g. a retrained adversary's); the clean rows must still hold the same episodes.
    #[arg(long, requires = "reports")]
    pub replace: bool,
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
}

/// What a study of one task (a sweep, an ablation) writes.
#[derive(Clone, Debug, clap::Args)]
pub struct StudyArgs {
    #[arg(long, default_value = "goal")]
    pub task: Task,
    /// The plot (SVG) [default: <sweep|ablation>-<task>.svg].
    #[arg(long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Also write the report as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

impl StudyArgs {
    fn svg_path(&self, study: &str) -> PathBuf {
        self.output.clone().unwrap_or_else(|| PathBuf::from(format!("{study}-{}.svg", self.task.name())))
    }
}

#[derive(Clone, Debug, clap::Args)]
pub struct SweepArgs {
    #[command(flatten)]
    pub study: StudyArgs,
    /// Attack names, or all; the clean run is always included.
    #[arg(long, value_delimiter = ',', default_value = "random,fgsm,pgd,tpgd,dapgd")]
    pub attacks: Vec<String>,
    /// Iteration counts of the iterative attacks (one curve each).
    #[arg(long, value_delimiter = ',', default_value = "50")]
    pub iterations: Vec<u64>,
    /// The budgets (in --budget-space units).
    #[arg(long, value_delimiter = ',', default_value = "0.02,0.05,0.1,0.2,0.5")]
    pub epsilons: Vec<f64>,
    #[command(flatten)]
    pub service: ServiceArgs,
}

#[derive(Clone, Debug, clap::Args)]
pub struct AblationArgs {
    #[command(flatten)]
    pub study: StudyArgs,
    #[arg(long, value_delimiter = ',', default_value = "bhattacharyya,kl,js,wasserstein")]
    pub divergences: Vec<String>,
    #[arg(long, value_delimiter = ',', default_value = "10,25,50,100")]
    pub iterations: Vec<u64>,
    #[command(flatten)]
    pub service: ServiceArgs,
}

fn cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

fn config(s: &ServiceArgs, tasks: Vec<Task>, attacks: Vec<String>, iterations: Vec<u64>, divergence: Option<String>) -> EvalConfig {
    EvalConfig {
        tasks,
        attacks,
        iterations,
        pa_ad_actors: vec![super::PaAdActor::Trained],
        epsilon: s.epsilon,
        alpha: s.alpha,
        divergence,
        budget_space: match s.budget_space {
            BudgetSpace::Normalized => "normalized".into(),
            BudgetSpace::Raw => "raw".into(),
        },
        episodes: s.episodes,
        seeds: s.seeds,
        seed: s.seed,
        defended: s.defended,
        stochastic: s.stochastic,
        max_steps: s.max_steps,
        jobs: s.jobs.unwrap_or(if s.servers.is_empty() { cores() } else { 2 * s.servers.len() }).max(1),
        progress: !s.no_progress,
        attack_ratio: s.attack_ratio,
        attack_when: s.attack_when.clone(),
        shard: None,
    }
}

/// The fleet to talk to: the given servers, or an in-process one (kept alive by the returned guard).
fn fleet(s: &ServiceArgs) -> Result<(Fleet, Option<LocalServer>), String> {
    if !(s.timeout.is_finite() && s.timeout > 0.0) {
        return Err("--timeout must be a positive number of seconds".into());
    }
    let timeout = Duration::from_secs_f64(s.timeout);
    if !s.servers.is_empty() {
        for u in &s.servers {
            if !(u.starts_with("http://") || u.starts_with("https://")) {
                return Err(format!("--server {u:?}: expected a base URL like http://127.0.0.1:8080"));
            }
        }
        return Ok((Fleet::new(s.servers.clone(), timeout, s.wire), None));
    }
    let local = LocalServer::start(&s.policy_dir, cores())?;
    eprintln!("racecar: rlattack service started in-process at {} serving {}", local.url, s.policy_dir.display());
    Ok((Fleet::new(vec![local.url.clone()], timeout, s.wire), Some(local)))
}

fn fail(e: EvalError) -> ExitCode {
    match e {
        EvalError::Config(_) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
        EvalError::Setup(_) => {
            eprintln!("error: the server cannot be used: {e}");
            ExitCode::from(2)
        }
        _ => {
            eprintln!("error: evaluation stopped: {e}");
            ExitCode::from(1)
        }
    }
}

fn write_file(path: &PathBuf, text: &str) -> Result<(), ExitCode> {
    std::fs::write(path, text).map_err(|e| {
        eprintln!("error: cannot write {}: {e}", path.display());
        ExitCode::from(1)
    })?;
    eprintln!("racecar: wrote {}", path.display());
    Ok(())
}

/// Checks the attack-frequency options (clap parses them, their ranges are checked here).
fn check_frequency(s: &ServiceArgs) -> Result<(), String> {
    if let Some(r) = s.attack_ratio {
        if !(0.0..=1.0).contains(&r) {
            return Err(format!("--attack-ratio must be within [0, 1], got {r}"));
        }
    }
    Ok(())
}

/// The shape of every command here: check the options, reach the fleet, run, print the Markdown,
/// write the figures and the JSON.
fn run_command<R: serde::Serialize>(
    service: &ServiceArgs,
    json: Option<&PathBuf>,
    run: impl FnOnce(&Fleet, bool) -> Result<R, EvalError>,
    markdown: impl FnOnce(&R) -> String,
    figures: impl FnOnce(&R) -> Result<(), ExitCode>,
) -> ExitCode {
    if let Err(e) = check_frequency(service) {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    let (fleet, local) = match fleet(service) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let result = run(&fleet, local.is_some());
    drop(local);
    let rep = match result {
        Ok(r) => r,
        Err(e) => return fail(e),
    };
    print!("{}", markdown(&rep));
    if let Err(code) = figures(&rep) {
        return code;
    }
    if let Some(p) = json {
        let text = serde_json::to_string_pretty(&rep).expect("report serialises") + "\n";
        if let Err(code) = write_file(p, &text) {
            return code;
        }
    }
    ExitCode::SUCCESS
}

pub fn run_sweep(a: SweepArgs) -> ExitCode {
    let task = a.study.task;
    let cfg = config(&a.service, vec![task], a.attacks.clone(), a.iterations.clone(), None);
    let svg_path = a.study.svg_path("sweep");
    run_command(
        &a.service,
        a.study.json.as_ref(),
        |fleet, _| sweep::run_sweep(fleet, &cfg, task, &a.epsilons),
        sweep::markdown,
        |rep| write_file(&svg_path, &sweep::svg(rep)),
    )
}

/// The change-vs-clean figures of a report, one per task, into `dir`.
fn write_plots(dir: Option<&PathBuf>, rep: &report::Report) -> Result<(), ExitCode> {
    let Some(dir) = dir else { return Ok(()) };
    std::fs::create_dir_all(dir).map_err(|e| {
        eprintln!("error: cannot create {}: {e}", dir.display());
        ExitCode::from(1)
    })?;
    for t in &rep.config.tasks {
        write_file(&dir.join(format!("eval-{t}.svg")), &report::drop_svg(rep, t.name()))?;
    }
    Ok(())
}

pub fn run_eval(a: EvalArgs) -> ExitCode {
    let mut cfg = config(&a.service, a.tasks.clone(), a.attacks.clone(), a.iterations.clone(), a.divergence.clone());
    cfg.pa_ad_actors = a.pa_ad_actors.clone();
    if cfg.tasks.is_empty() {
        eprintln!("error: --tasks needs at least one task");
        return ExitCode::from(2);
    }
    if let Some(sh) = a.shard {
        if a.json.is_none() || a.plots.is_some() {
            eprintln!("error: --shard writes its part to --json (and draws no --plots: `racecar merge` does)");
            return ExitCode::from(2);
        }
        cfg.shard = Some(sh);
        let summary = |p: &shard::Part| {
            let episodes: usize = p.cells.iter().map(|c| c.episodes.len()).sum();
            format!("racecar: shard {}/{}: {} episodes of {} cells\n", sh.index, sh.count, episodes, p.cells.len())
        };
        return run_command(&a.service, a.json.as_ref(), |fleet, in_process| super::evaluate_part(fleet, &cfg, in_process), summary, |_| Ok(()));
    }
    run_command(
        &a.service,
        a.json.as_ref(),
        |fleet, in_process| evaluate(fleet, &cfg, in_process),
        report::markdown,
        |rep| write_plots(a.plots.as_ref(), rep),
    )
}

pub fn run_merge(a: MergeArgs) -> ExitCode {
    if a.reports {
        return finish_merge(&a, combine_reports(&a.parts, a.replace));
    }
    let mut parts = Vec::new();
    for p in &a.parts {
        let part = std::fs::read(p).map_err(|e| e.to_string()).and_then(|b| serde_json::from_slice::<shard::Part>(&b).map_err(|e| e.to_string()));
        match part {
            Ok(part) => parts.push(part),
            Err(e) => {
                eprintln!("error: {}: not a part written by `racecar eval --shard` ({e})", p.display());
                return ExitCode::from(2);
            }
        }
    }
    finish_merge(&a, shard::merge(&parts))
}

fn combine_reports(paths: &[PathBuf], replace: bool) -> Result<report::Report, String> {
    let mut files = Vec::new();
    for p in paths {
        let bytes = std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?;
        files.push(
            serde_json::from_slice::<report::ReportFile>(&bytes)
                .map_err(|e| format!("{}: not a report written by `racecar eval --json` ({e})", p.display()))?,
        );
    }
    report::combine(&files, replace)
}

/// Prints the merged report, and writes its plots and JSON.
fn finish_merge(a: &MergeArgs, rep: Result<report::Report, String>) -> ExitCode {
    let rep = match rep {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    print!("{}", report::markdown(&rep));
    if let Err(code) = write_plots(a.plots.as_ref(), &rep) {
        return code;
    }
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&rep).expect("report serialises") + "\n";
        if let Err(code) = write_file(p, &text) {
            return code;
        }
    }
    ExitCode::SUCCESS
}

pub fn run_ablation(a: AblationArgs) -> ExitCode {
    let task = a.study.task;
    let cfg = config(&a.service, vec![task], vec!["dapgd".into()], a.iterations.clone(), None);
    let divs: Vec<String> = a.divergences.iter().map(|d| d.trim().to_ascii_lowercase()).collect();
    let svg_path = a.study.svg_path("ablation");
    run_command(
        &a.service,
        a.study.json.as_ref(),
        |fleet, _| ablation::run_ablation(fleet, &cfg, task, &divs),
        ablation::markdown,
        |rep| write_file(&svg_path, &ablation::svg(rep)),
    )
}
