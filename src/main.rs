//! The `rlattack` binary: offline commands over policy files.

use clap::{Parser, Subcommand, ValueEnum};
use rlattack::api::{self, catalogue, request};
use rlattack::engine::{self, attack, init, loader, model::Activation, LoadedPolicy};
use rlattack::Error;
use serde_json::json;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(name = "rlattack", version, about = "Adversarial observation attacks (DAPGD and baselines) on RL policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum BackendArg {
    Fused,
    Candle,
}

/// How a policy file is read: the activation and VecNormalize statistics given with it.
#[derive(clap::Args, Clone)]
struct PolicyArgs {
    /// Activation for formats that do not record it (a bare SB3 policy.pth, an OmniSafe .pt
    /// without its run's config.json): tanh or relu.
    #[arg(long)]
    activation: Option<String>,
    /// SB3 VecNormalize.save() statistics to use as the observation normalizer [default:
    /// <stem>.vecnormalize.pkl beside the policy file, when present].
    #[arg(long)]
    normalizer: Option<PathBuf>,
}

impl PolicyArgs {
    fn file(&self, path: &std::path::Path) -> Result<loader::PolicyFile, Error> {
        let activation = self.activation.as_deref().map(|a| loader::parse_activation("--activation", a)).transpose()?;
        Ok(loader::PolicyFile {
            path: path.to_path_buf(),
            activation,
            normalizer: self.normalizer.clone(),
            owns_folder: loader::alone_in_folder(path),
        })
    }

    fn load(&self, path: &std::path::Path) -> Result<(engine::model::PolicyModel, Vec<u8>), Error> {
        self.file(path)?.load(&loader::LoadLimits::default())
    }
}

#[derive(Subcommand)]
enum Command {
    /// Attack a batch of observations: the input is the HTTP request body, the output its answer.
    Attack {
        #[arg(long)]
        policy: PathBuf,
        /// JSON request file, or - for stdin.
        #[arg(long, default_value = "-")]
        input: String,
        /// JSON answer file, or - for stdout.
        #[arg(long, default_value = "-")]
        output: String,
        /// Worker threads for large batches (default: the number of cores).
        #[arg(long)]
        threads: Option<usize>,
        /// A learned adversary file for `sa-rl` / `pa-ad` (the request's `adversary` names it;
        /// it must have been trained against --policy's file).
        #[arg(long)]
        adversary: Option<PathBuf>,
        #[command(flatten)]
        read: PolicyArgs,
    },
    /// The attack catalogue: parameters, defaults, ranges.
    Attacks {
        #[arg(long)]
        json: bool,
    },
    /// What a policy file holds.
    Inspect {
        file: PathBuf,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        read: PolicyArgs,
    },
    /// Attack throughput in observation-iterations per second.
    Bench {
        #[arg(long)]
        policy: PathBuf,
        #[arg(long, default_value = "dapgd")]
        attack: String,
        #[arg(long, default_value_t = 100)]
        iterations: u64,
        /// Comma-separated batch sizes.
        #[arg(long, default_value = "1,64,1024", value_delimiter = ',')]
        batch: Vec<usize>,
        #[arg(long, value_enum, default_value = "fused")]
        backend: BackendArg,
        #[arg(long)]
        threads: Option<usize>,
        /// Keep calling the attack for at least this long per batch size.
        #[arg(long, default_value_t = 2.0)]
        min_seconds: f64,
        /// Compute every step of every row, also of rows that have settled (their iterates
        /// repeating; the answer is the same either way): the kernels' speed per step, as a
        /// peer's loop of N steps runs.
        #[arg(long)]
        every_step: bool,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        read: PolicyArgs,
    },
    /// Serve the HTTP/JSON API (every flag is also an RLATTACK_* environment variable).
    #[cfg(feature = "openapi")]
    Serve(Box<rlattack::http::ServeConfig>),
    /// Print the OpenAPI 3.1 document of the HTTP API (what openapi/openapi.json holds).
    #[cfg(feature = "openapi")]
    Openapi,
    /// Write a freshly initialised MLP policy (PyTorch's default Linear init).
    InitPolicy {
        #[arg(long)]
        obs: usize,
        #[arg(long, value_delimiter = ',', default_value = "64,64")]
        hidden: Vec<usize>,
        #[arg(long)]
        act: usize,
        #[arg(long, default_value = "tanh")]
        activation: String,
        #[arg(long)]
        categorical: bool,
        #[arg(long, default_value_t = -0.5, allow_hyphen_values = true)]
        log_std: f32,
        #[arg(long)]
        state_dependent_std: bool,
        #[arg(long)]
        squash: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        output: PathBuf,
    },
}

fn threads_default() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

fn read_input(path: &str) -> Result<Vec<u8>, Error> {
    let mut buf = Vec::new();
    if path == "-" {
        std::io::stdin().read_to_end(&mut buf).map_err(|e| Error::internal(format!("reading stdin: {e}")))?;
    } else {
        buf = std::fs::read(path).map_err(|e| Error::invalid("--input", format!("cannot read {path}: {}", e.kind())))?;
    }
    Ok(buf)
}

fn write_output(path: &str, text: &str) -> Result<(), Error> {
    if path == "-" {
        let mut out = std::io::stdout().lock();
        match out.write_all(text.as_bytes()).and_then(|_| out.write_all(b"\n")) {
            // A reader that stopped early (`| head`) is not an error of ours.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
            r => r.map_err(|e| Error::internal(format!("writing stdout: {e}"))),
        }
    } else {
        std::fs::write(path, format!("{text}\n")).map_err(|e| Error::invalid("--output", format!("cannot write {path}: {}", e.kind())))
    }
}

fn inspect_json(path: &std::path::Path, read: &PolicyArgs) -> Result<serde_json::Value, Error> {
    let (mut model, bytes) = read.load(path)?;
    engine::adversary::declare(&mut model, &engine::adversary::spec_beside(path)?)?;
    let mut v = describe(&model);
    v["file_size"] = json!(bytes.len());
    v["sha256"] = json!(rlattack::engine::adversary::file_sha256(&bytes));
    Ok(v)
}

/// A policy's structure as JSON (shared by `inspect`).
fn describe(m: &engine::model::PolicyModel) -> serde_json::Value {
    use engine::model::{Head, LogStd};
    let (log_std, squash, bounds) = match &m.head {
        Head::Gaussian { log_std, squash, action_bounds } => (
            Some(match log_std {
                LogStd::StateIndependent(_) => "state_independent",
                LogStd::StateDependent { .. } => "state_dependent",
            }),
            *squash,
            action_bounds.clone(),
        ),
        Head::Categorical => (None, false, None),
    };
    json!({
        "source_format": m.provenance.source_format,
        "obs_dim": m.obs_dim(),
        "act_dim": m.act_dim(),
        "hidden": m.hidden_sizes(),
        "activation": m.activation.name(),
        "activation_source": m.provenance.activation_source,
        "distribution": m.kind(),
        "log_std": log_std,
        "log_std_clamp": m.log_std_clamp().map(|c| [c.min, c.max]),
        "squash": squash,
        "action_low": bounds.as_ref().map(|b| b.0.clone()),
        "action_high": bounds.as_ref().map(|b| b.1.clone()),
        "normalizer": m.normalizer.as_ref().map(|n| json!({"clip": n.clip, "mean": n.mean, "std": n.std})),
        "adversary": engine::adversary::AdversarySpec::from_metadata(&m.provenance.metadata).ok().flatten(),
        "metadata": m.provenance.metadata,
    })
}

/// How `rlattack bench` runs each batch size.
struct BenchTiming {
    threads: usize,
    min_seconds: f64,
    /// Every row's every step computed (no settling).
    every_step: bool,
}

fn bench(
    policy: &LoadedPolicy,
    attack_name: &str,
    iterations: u64,
    batches: &[usize],
    backend: engine::Backend,
    timing: &BenchTiming,
) -> Result<serde_json::Value, Error> {
    let BenchTiming { threads, min_seconds, every_step } = *timing;
    let d = policy.model().obs_dim();
    let mut results = Vec::new();
    for &b in batches {
        let mut rng = engine::Rng::new(b as u64);
        let scale = policy.model().obs_scale();
        let mean = policy.model().normalizer.as_ref().map(|n| n.mean.clone()).unwrap_or(vec![0.0; d]);
        let obs: Vec<Vec<f64>> = (0..b).map(|_| (0..d).map(|i| mean[i] as f64 + scale[i] as f64 * rng.normal()).collect()).collect();
        let kind = attack::AttackKind::parse(attack_name).ok_or_else(|| Error::unknown("attack", attack_name, &attack::AttackKind::NAMES))?;
        let req = request::AttackRequest {
            observations: rlattack::api::matrix::Batch::from_rows(&obs).expect("rows of one length"),
            attack: attack_name.to_string(),
            iterations: kind.iterative().then_some(iterations),
            ..Default::default()
        };
        let limits = request::Limits { max_rows: usize::MAX, max_iterations: u64::MAX, max_work: u64::MAX };
        let mut resolved = req.resolve(policy.model(), &limits)?;
        resolved.config.settle = !every_step;
        let net = policy.backend(backend);
        let never = || false;
        // Warm-up (page faults, thread-local scratch).
        attack::run_attack(net, &resolved.observations, b, &resolved.config, threads, &never)?;
        let start = Instant::now();
        let (mut calls, mut row_steps) = (0u64, 0u64);
        while calls == 0 || start.elapsed().as_secs_f64() < min_seconds {
            row_steps += attack::run_attack(net, &resolved.observations, b, &resolved.config, threads, &never)?.row_steps;
            calls += 1;
        }
        let secs = start.elapsed().as_secs_f64();
        let steps = if kind.iterative() { iterations } else { 1 };
        results.push(json!({
            "batch": b,
            "iterations": steps,
            "calls": calls,
            "ms_per_call": secs * 1e3 / calls as f64,
            "obs_iters_per_s": (b as u64 * steps * calls) as f64 / secs,
            // The share of the b × N row-steps a call computed (below 1 where rows settled).
            "steps_computed": if kind.iterative() { row_steps as f64 / (b as u64 * steps * calls) as f64 } else { 1.0 },
        }));
    }
    Ok(json!({
        "attack": attack_name,
        "backend": match backend { engine::Backend::Fused => "fused", engine::Backend::Candle => "candle" },
        "threads": threads,
        "every_step": every_step,
        "rayon_num_threads": std::env::var("RAYON_NUM_THREADS").ok(),
        "obs_dim": d,
        "hidden": policy.model().hidden_sizes(),
        "act_dim": policy.model().act_dim(),
        "results": results,
    }))
}

fn run(cli: Cli) -> Result<(), Error> {
    match cli.command {
        #[cfg(feature = "openapi")]
        Command::Serve(config) => {
            // One thread per gemm call unless told otherwise: small matmuls lose to rayon's
            // overhead (set before any engine call starts a pool).
            if std::env::var_os("RAYON_NUM_THREADS").is_none() {
                std::env::set_var("RAYON_NUM_THREADS", "1");
            }
            rlattack::http::init_logging(config.log_format);
            rlattack::http::serve_blocking(*config)
        }
        #[cfg(feature = "openapi")]
        Command::Openapi => {
            print!("{}", rlattack::http::openapi_json());
            Ok(())
        }
        Command::Attack { policy, input, output, threads, adversary, read } => {
            let (model, bytes) = read.load(&policy)?;
            let victim_sha256 = rlattack::engine::adversary::file_sha256(&bytes);
            let policy = LoadedPolicy::new(model)?;
            let req = request::parse_attack_request(&read_input(&input)?)?;
            let adversary = adversary
                .map(|p| {
                    // An SB3 zip says what adversary it is in `<stem>.adversary.json` beside it.
                    let mut m = engine::loader::load_policy_file(&p)?;
                    engine::adversary::declare(&mut m, &engine::adversary::spec_beside(&p)?)?;
                    engine::adversary::LoadedAdversary::new(m)
                })
                .transpose()
                .map_err(|e| Error::invalid("--adversary", e.to_string()))?;
            let learned = engine::attack::AttackKind::parse(&req.attack).is_some_and(|k| k.learned());
            if adversary.is_some() && !learned {
                return Err(Error::invalid("--adversary", format!("applies to the sa-rl and pa-ad attacks, not `{}`", req.attack)));
            }
            let id = req.adversary.clone().unwrap_or_default();
            let used = adversary.as_ref().map(|a| a.as_ref(&id, &victim_sha256));
            let never = || false;
            let resp =
                api::run_attack_request_with(&policy, used, &req, &request::Limits::default(), threads.unwrap_or_else(threads_default), &never)?;
            write_output(&output, &serde_json::to_string(&resp).map_err(|e| Error::internal(e.to_string()))?)
        }
        Command::Attacks { json } => {
            if json {
                // Through a `Value`, whose keys are sorted (as `GET /v1/attacks` sends them).
                println!("{}", serde_json::to_string_pretty(&json!(catalogue::Catalogue::full())).unwrap());
            } else {
                for a in catalogue::catalogue() {
                    println!("{:<8} {}", a.name, a.description);
                    for p in a.parameters {
                        let range = match (p.minimum, p.maximum) {
                            (Some(lo), Some(hi)) => format!(" [{}{lo}, {hi}]", if p.exclusive_minimum { ">" } else { "" }),
                            _ => p.choices.map(|c| format!(" {{{}}}", c.join("|"))).unwrap_or_default(),
                        };
                        println!("         --{:<15} default {}{range}", p.name, p.default);
                    }
                }
            }
            Ok(())
        }
        Command::Inspect { file, json, read } => {
            let v = inspect_json(&file, &read)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&v).unwrap());
            } else {
                for key in [
                    "source_format",
                    "distribution",
                    "obs_dim",
                    "hidden",
                    "act_dim",
                    "activation",
                    "log_std",
                    "squash",
                    "action_low",
                    "action_high",
                    "file_size",
                    "sha256",
                ] {
                    println!("{key:<14} {}", v[key]);
                }
                // An assumed activation is the one thing here that may be wrong: say so plainly.
                println!("{:<14} {}", "  (source)", v["activation_source"].as_str().unwrap_or(""));
                match &v["normalizer"] {
                    serde_json::Value::Null => println!("{:<14} none", "normalizer"),
                    n => println!("{:<14} clip {}", "normalizer", n["clip"]),
                }
                println!("{:<14} {}", "metadata", v["metadata"]);
            }
            Ok(())
        }
        Command::Bench { policy, attack, iterations, batch, backend, threads, min_seconds, every_step, json, read } => {
            let policy = LoadedPolicy::new(read.load(&policy)?.0)?;
            let backend = match backend {
                BackendArg::Fused => engine::Backend::Fused,
                BackendArg::Candle => engine::Backend::Candle,
            };
            let timing = BenchTiming { threads: threads.unwrap_or_else(threads_default), min_seconds, every_step };
            let v = bench(&policy, &attack, iterations, &batch, backend, &timing)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&v).unwrap());
            } else {
                let hidden: Vec<String> = policy.model().hidden_sizes().iter().map(|h| h.to_string()).collect();
                println!(
                    "{attack} on {}→{}→{} ({} backend, {} threads)",
                    policy.model().obs_dim(),
                    hidden.join("→"),
                    policy.model().act_dim(),
                    v["backend"].as_str().unwrap_or(""),
                    v["threads"]
                );
                println!("{:>6} {:>12} {:>16}", "batch", "ms/call", "obs-iter/s");
                for r in v["results"].as_array().unwrap() {
                    println!("{:>6} {:>12.3} {:>16.0}", r["batch"], r["ms_per_call"].as_f64().unwrap(), r["obs_iters_per_s"].as_f64().unwrap());
                }
            }
            Ok(())
        }
        Command::InitPolicy { obs, hidden, act, activation, categorical, log_std, state_dependent_std, squash, seed, output } => {
            let activation = match activation.as_str() {
                "tanh" => Activation::Tanh,
                "relu" => Activation::Relu,
                other => return Err(Error::unknown("--activation", other, &["tanh", "relu"])),
            };
            if obs == 0 || act == 0 || hidden.contains(&0) {
                return Err(Error::invalid("--obs/--hidden/--act", "dimensions must be ≥ 1"));
            }
            let spec = init::InitSpec {
                obs_dim: obs,
                hidden,
                act_dim: act,
                activation,
                categorical,
                log_std,
                state_dependent_std,
                squash,
                action_bounds: None,
                normalizer: None,
                seed,
            };
            let model = init::init_policy(&spec);
            let mut meta = std::collections::BTreeMap::new();
            meta.insert("algorithm".to_string(), "untrained (rlattack init-policy)".to_string());
            meta.insert("seed".to_string(), seed.to_string());
            let bytes = loader::to_safetensors(&model, &meta)?;
            std::fs::write(&output, bytes).map_err(|e| Error::invalid("--output", format!("cannot write: {}", e.kind())))
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let body = json!({"error": e.to_string(), "error_type": e.error_type(), "field": e.field()});
            eprintln!("rlattack: {e}");
            eprintln!("{body}");
            ExitCode::from(2)
        }
    }
}
