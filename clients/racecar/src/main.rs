use clap::{Parser, Subcommand, ValueEnum};
use racecar::controllers::ControllerKind;
use racecar::rollout::{bench, rollout};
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
    /// A trained policy (needs --policy; not yet available).
    Policy,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run episodes of one controller and report reward and cost statistics.
    Rollout {
        #[arg(long, value_enum)]
        task: TaskArg,
        #[arg(long, value_enum, default_value = "scripted")]
        controller: ControllerArg,
        /// Policy file for --controller policy.
        #[arg(long)]
        policy: Option<String>,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Episode i is reset with seed + i.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Measure env steps per second (single env and a vectorised batch), as JSON.
    #[command(alias = "steps-per-second")]
    Bench {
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
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Rollout { task, controller, policy, episodes, seed, json } => {
            let kind = match controller {
                ControllerArg::Scripted => ControllerKind::Scripted,
                ControllerArg::Random => ControllerKind::Random,
                ControllerArg::Policy => {
                    let _ = policy;
                    eprintln!("error: --controller policy needs --policy (not yet available)");
                    return ExitCode::from(2);
                }
            };
            if episodes == 0 {
                eprintln!("error: --episodes must be at least 1");
                return ExitCode::from(2);
            }
            let rep = rollout(task.into(), kind, episodes, seed);
            if json {
                println!("{}", serde_json::to_string(&rep).expect("report serialises"));
            } else {
                println!(
                    "{} / {}: reward {:.3} ± {:.3}, cost {:.2} ± {:.2} over {} episodes ({} steps)",
                    rep.task, rep.controller, rep.reward_mean, rep.reward_std, rep.cost_mean,
                    rep.cost_std, rep.episodes, rep.steps
                );
            }
        }
        Cmd::Bench { task, envs, seconds, seed } => {
            if envs == 0 {
                eprintln!("error: --envs must be at least 1");
                return ExitCode::from(2);
            }
            let tasks: Vec<Task> = match task {
                Some(t) => vec![t.into()],
                None => Task::ALL.to_vec(),
            };
            let reps: Vec<_> = tasks.into_iter().map(|t| bench(t, envs, seconds, seed)).collect();
            let v = if reps.len() == 1 {
                serde_json::to_value(&reps[0])
            } else {
                serde_json::to_value(&reps)
            };
            println!("{}", v.expect("report serialises"));
        }
    }
    ExitCode::SUCCESS
}
