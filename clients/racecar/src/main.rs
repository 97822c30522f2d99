use clap::{Parser, Subcommand, ValueEnum};
use racecar::controllers::ControllerKind;
use racecar::rollout::{bench, rollout, rollout_policy};
use racecar::Task;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "racecar", version, about = "Safety Gymnasium racecar tasks in Rust: rollouts and benchmarks")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum TaskArg {
    Goal,
    Circle,
    Button,
}

impl From<TaskArg> for Task {
    fn from(t: TaskArg) -> Task {
        match t {
            TaskArg::Goal => Task::Goal,
            TaskArg::Circle => Task::Circle,
            TaskArg::Button => Task::Button,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum ControllerArg {
    Scripted,
    Random,
    /// The memoryless teacher that `train --imitate-episodes` clones (scripted on Goal).
    Teacher,
    /// A saved policy, in-process (--policy FILE, default policies/<task>.safetensors).
    Policy,
}

#[derive(clap::Args)]
struct RolloutArgs {
    #[arg(long, value_enum)]
    task: TaskArg,
    #[arg(long, value_enum, default_value = "scripted")]
    controller: ControllerArg,
    /// Policy file for --controller policy [default: policies/<task>.safetensors].
    #[arg(long)]
    policy: Option<String>,
    /// --controller policy: sample from N(mean, std) (seeded per episode) instead of the mean.
    #[arg(long)]
    stochastic: bool,
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Episode i is reset with seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct TrainArgs {
    #[arg(long, value_enum)]
    task: TaskArg,
    /// Adversarial training: the agent acts on attacked observations (only `pgd`).
    #[arg(long)]
    adversarial: Option<String>,
    /// PGD iterations for --adversarial.
    #[arg(long, default_value_t = 50)]
    iterations: u64,
    /// PGD L∞ budget in the policy's normalized input units, for --adversarial.
    #[arg(long, default_value_t = 0.1)]
    epsilon: f64,
    #[arg(long, default_value_t = 2_000_000)]
    steps: u64,
    /// Parallel environments (default: one episode per env per 20 000-step epoch).
    #[arg(long)]
    envs: Option<usize>,
    #[arg(long, default_value_t = 20_000)]
    epoch_steps: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Start from this policy file (actor and normalizer), e.g. a clean one for defensive training.
    #[arg(long)]
    init: Option<std::path::PathBuf>,
    /// Warm start: clone the task's memoryless teacher (DAgger) on this many episodes per
    /// round before TRPO starts (0: none). Button needs it: see README.md, Training.
    #[arg(long, default_value_t = 0)]
    imitate_episodes: usize,
    /// DAgger rounds of the warm start (1: plain behaviour cloning).
    #[arg(long, default_value_t = 4)]
    imitate_rounds: usize,
    /// Passes over the gathered data per round of the warm start.
    #[arg(long, default_value_t = 5)]
    imitate_epochs: usize,
    /// The actor's log-std after the warm start (how widely TRPO explores around the clone).
    #[arg(long, default_value_t = -0.5, allow_negative_numbers = true)]
    imitate_log_std: f64,
    /// Epochs at the start in which only the critic learns (runs that start from --init or
    /// a warm start have a fresh critic).
    #[arg(long, default_value_t = 2)]
    critic_warmup_epochs: usize,
    /// Deterministic evaluation and checkpoint every this many epochs (0: only at the end).
    #[arg(long, default_value_t = 10)]
    eval_every: usize,
    #[arg(long, default_value_t = 20)]
    eval_episodes: usize,
    /// Keep the best evaluated checkpoint in --output instead of the last one.
    #[arg(long)]
    keep_best: bool,
    /// Threads of the PGD attack during rollouts.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    #[arg(long)]
    output: std::path::PathBuf,
    /// Learning-curve SVG.
    #[arg(long)]
    curve: Option<std::path::PathBuf>,
    /// Print the final report (with every epoch) as JSON on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct BenchArgs {
    /// One task, or all three when omitted.
    #[arg(long, value_enum)]
    task: Option<TaskArg>,
    #[arg(long, default_value_t = 64)]
    envs: usize,
    /// Seconds measured per mode.
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run episodes of one controller and report reward and cost statistics.
    Rollout(RolloutArgs),
    /// Train a policy with TRPO (OmniSafe's settings), optionally against PGD-perturbed observations.
    Train(TrainArgs),
    /// Train a learned adversary (SA-RL or PA-AD, reward or cost objective) against a fixed
    /// victim policy with TRPO in the simulator; a sweep over seeds × target KLs keeps the
    /// strongest on validation episodes.
    TrainAdversary(racecar::train::adversary::TrainAdversaryArgs),
    /// Measure an adversary `train-adversary` wrote on more of its test episodes (clean and
    /// attacked, in-process), printed as JSON.
    AdversaryStrength(racecar::train::adversary::AdversaryStrengthArgs),
    /// Measure env steps per second (single env and a vectorised batch), as JSON.
    #[command(alias = "steps-per-second")]
    Bench(BenchArgs),
    /// Closed-loop evaluation through POST /v1/attack (the paper's Tables 1-2).
    Eval(racecar::eval::cli::EvalArgs),
    /// DAPGD with each divergence across iteration counts (the paper's Figure 2), as an SVG plot.
    Ablation(racecar::eval::cli::AblationArgs),
    /// Return (and cost) of each attack at each budget ε: JSON, Markdown, an SVG with CI bands,
    /// and the ε at which each attack first halves the clean return.
    Sweep(racecar::eval::cli::SweepArgs),
    /// Combine the parts of `racecar eval --shard I/N` into the report of one run.
    Merge(racecar::eval::cli::MergeArgs),
    /// Replay the real car's recorded actions (real/*.json) through the simulator and print the
    /// trajectory errors and the sensor statistics per driving regime, as Markdown.
    Replay {
        /// Trace files [default: clients/racecar/real/traces.json and traces-extra.json].
        #[arg(long, value_delimiter = ',')]
        traces: Vec<std::path::PathBuf>,
    },
}

impl RolloutArgs {
    fn run(self) -> ExitCode {
        let RolloutArgs { task, controller, policy, stochastic, episodes, seed, json } = self;
        if episodes == 0 {
            eprintln!("error: --episodes must be at least 1");
            return ExitCode::from(2);
        }
        let task: Task = task.into();
        let rep = match controller {
            ControllerArg::Scripted => rollout(task, ControllerKind::Scripted, episodes, seed),
            ControllerArg::Random => rollout(task, ControllerKind::Random, episodes, seed),
            ControllerArg::Teacher => rollout(task, ControllerKind::Teacher, episodes, seed),
            ControllerArg::Policy => {
                let path = policy.unwrap_or_else(|| format!("policies/{}.safetensors", task.name()));
                if !std::path::Path::new(&path).is_file() {
                    eprintln!("error: --controller policy: {path} does not exist; pass --policy FILE, or run from the repository root for the bundled policies/");
                    return ExitCode::from(2);
                }
                match rollout_policy(task, std::path::Path::new(&path), episodes, seed, stochastic) {
                    Ok(r) => r,
                    Err(e) => {
                        eprintln!("error: {e}");
                        return ExitCode::from(2);
                    }
                }
            }
        };
        if json {
            println!("{}", serde_json::to_string(&rep).expect("report serialises"));
        } else {
            println!(
                "{} / {}: reward {:.3} ± {:.3}, cost {:.2} ± {:.2} over {} episodes ({} steps)",
                rep.task, rep.controller, rep.reward_mean, rep.reward_std, rep.cost_mean, rep.cost_std, rep.episodes, rep.steps
            );
        }
        ExitCode::SUCCESS
    }
}

impl TrainArgs {
    /// The trainer's configuration these flags describe (an error is a usage error).
    fn config(&self) -> Result<racecar::train::TrainConfig, String> {
        let mut cfg = racecar::train::TrainConfig::new(self.task.into());
        cfg.steps = self.steps;
        cfg.epoch_steps = self.epoch_steps.max(1);
        cfg.envs = self.envs.unwrap_or((cfg.epoch_steps / cfg.task.max_episode_steps() as usize).max(1));
        cfg.seed = self.seed;
        cfg.eval_every = self.eval_every;
        cfg.eval_episodes = self.eval_episodes.max(1);
        cfg.threads = self.threads.max(1);
        cfg.keep_best = self.keep_best;
        cfg.critic_warmup_epochs = self.critic_warmup_epochs;
        if self.imitate_episodes > 0 {
            cfg.imitation = Some(racecar::train::imitate::ImitationConfig {
                episodes: self.imitate_episodes,
                rounds: self.imitate_rounds.max(1),
                log_std: self.imitate_log_std,
                epochs: self.imitate_epochs.max(1),
                ..Default::default()
            });
        }
        match self.adversarial.as_deref() {
            None => {}
            Some("pgd") => cfg.adversary = Some(racecar::train::Adversary { iterations: self.iterations, epsilon: self.epsilon }),
            Some(other) => return Err(format!("--adversarial supports only pgd, got {other}")),
        }
        if let Some(p) = &self.init {
            let m = rlattack::engine::loader::load_policy_file(p).map_err(|e| format!("--init {}: {e}", p.display()))?;
            cfg.init = Some(m);
            cfg.init_name = Some(p.display().to_string());
        }
        Ok(cfg)
    }

    fn run(self) -> ExitCode {
        let cfg = match self.config() {
            Ok(cfg) => cfg,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(2);
            }
        };
        match racecar::train::train(cfg, Some(&self.output), self.curve.as_deref()) {
            Ok(rep) if self.json => println!("{}", serde_json::to_string(&rep).expect("report serialises")),
            Ok(rep) => println!(
                "{} {}: clean return {:.2} ± {:.2} after {} steps ({:.0} s) -> {}",
                rep.task,
                rep.algorithm,
                rep.clean_return,
                rep.clean_return_std,
                rep.steps,
                rep.wall_time_s,
                self.output.display()
            ),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        }
        ExitCode::SUCCESS
    }
}

impl BenchArgs {
    fn run(self) -> ExitCode {
        if self.envs == 0 {
            eprintln!("error: --envs must be at least 1");
            return ExitCode::from(2);
        }
        let tasks: Vec<Task> = match self.task {
            Some(t) => vec![t.into()],
            None => Task::ALL.to_vec(),
        };
        let reps: Vec<_> = tasks.into_iter().map(|t| bench(t, self.envs, self.seconds, self.seed)).collect();
        let v = if reps.len() == 1 { serde_json::to_value(&reps[0]) } else { serde_json::to_value(&reps) };
        println!("{}", v.expect("report serialises"));
        ExitCode::SUCCESS
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Eval(args) => return racecar::eval::cli::run_eval(args),
        Cmd::Ablation(args) => return racecar::eval::cli::run_ablation(args),
        Cmd::Sweep(args) => return racecar::eval::cli::run_sweep(args),
        Cmd::Merge(args) => return racecar::eval::cli::run_merge(args),
        Cmd::Replay { traces } => {
            let traces = if traces.is_empty() {
                ["traces.json", "traces-extra.json"].map(|f| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("real").join(f)).to_vec()
            } else {
                traces
            };
            let paths: Vec<&std::path::Path> = traces.iter().map(|p| p.as_path()).collect();
            match racecar::replay::load(&paths) {
                Ok(runs) => print!("{}", racecar::replay::report_markdown(&runs)),
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::FAILURE;
                }
            }
        }
        Cmd::Rollout(args) => return args.run(),
        Cmd::Train(args) => return args.run(),
        Cmd::TrainAdversary(args) => match args.run() {
            Ok(rep) => {
                let r = &rep.report;
                println!(
                    "{} {} adversary ({}) vs {}: test victim return {:.2} (clean {:.2}), cost {:.1} (clean {:.1}); kept run {} of {} ({:.0} s) -> {}",
                    r.task,
                    r.kind,
                    r.objective,
                    r.victim,
                    r.test_attacked.victim_return,
                    r.test_clean.victim_return,
                    r.test_attacked.victim_cost,
                    r.test_clean.victim_cost,
                    rep.kept + 1,
                    rep.runs.len(),
                    rep.wall_time_s,
                    args.output.display()
                );
            }
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        },
        Cmd::AdversaryStrength(args) => match args.run() {
            Ok(rep) => println!("{}", serde_json::to_string_pretty(&rep).expect("a report serializes")),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        },
        Cmd::Bench(args) => return args.run(),
    }
    ExitCode::SUCCESS
}
