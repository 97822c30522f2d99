//! The evaluation report: JSON rows and the Markdown tables in the layout of the paper's
//! Tables 1-2 (rows = attack × iterations, columns = tasks, mean ± std over the seeds).

use super::{display_name, CellOutcome, EvalConfig, Fleet};
use crate::rollout::mean_std;
use crate::sim::Task;
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub task: String,
    pub policy: String,
    pub attack: String,
    pub iterations: Option<u64>,
    pub divergence: Option<String>,
    pub alpha: Option<f64>,
    pub defended: bool,
    /// Mean over the seeds of each seed's mean episode return; std = population std over seeds.
    pub reward_mean: f64,
    pub reward_std: f64,
    pub cost_mean: f64,
    pub cost_std: f64,
    /// Episodes per seed.
    pub episodes: usize,
    pub seeds: usize,
    /// 100·(clean − reward)/|clean| against the task's `none` row (positive: the attack lowered
    /// the return); null for the clean row itself or when the clean return is ~0.
    pub reward_drop_pct: Option<f64>,
    pub per_seed_reward: Vec<f64>,
    pub per_seed_cost: Vec<f64>,
    pub env_steps: u64,
    pub requests: u64,
    /// Mean over steps and rows of the server's diagnostics: ‖s* − s‖∞ (raw units), the shift of
    /// the deterministic action, KL(clean ‖ adversarial).
    pub mean_linf: f64,
    pub mean_action_shift: f64,
    pub mean_kl: f64,
    pub wall_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Strongest {
    pub task: String,
    pub attack: String,
    pub iterations: Option<u64>,
    pub divergence: Option<String>,
    pub reward_mean: f64,
    pub reward_drop_pct: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ServerCount {
    pub server: String,
    pub attack_requests: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct ConfigEcho {
    pub tasks: Vec<String>,
    pub epsilon: f64,
    pub budget_space: String,
    pub episodes: usize,
    pub seeds: usize,
    pub seed: u64,
    pub defended: bool,
    pub stochastic: bool,
    pub max_steps: Option<u32>,
    pub jobs: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub rows: Vec<Row>,
    /// Per task, the attack with the largest reward drop.
    pub strongest: Vec<Strongest>,
    pub config: ConfigEcho,
    pub servers: Vec<ServerCount>,
    /// Whether the service ran in-process (no --server).
    pub in_process_server: bool,
    pub env_steps: u64,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
}

fn drop_pct(clean: f64, r: f64) -> Option<f64> {
    (clean.abs() > 1e-6).then(|| 100.0 * (clean - r) / clean.abs())
}

pub fn build(cfg: &EvalConfig, outcomes: &[CellOutcome], fleet: &Fleet, in_process: bool, wall_s: f64) -> Report {
    let mut rows: Vec<Row> = outcomes
        .iter()
        .map(|o| {
            let (pr, pc) = o.per_seed(cfg.seeds);
            let (reward_mean, reward_std) = mean_std(&pr);
            let (cost_mean, cost_std) = mean_std(&pc);
            Row {
                task: o.cell.task.name().into(),
                policy: o.cell.policy.clone(),
                attack: o.cell.attack.clone(),
                iterations: o.cell.iterations,
                divergence: o.cell.divergence.clone(),
                alpha: o.cell.alpha,
                defended: cfg.defended,
                reward_mean,
                reward_std,
                cost_mean,
                cost_std,
                episodes: cfg.episodes,
                seeds: cfg.seeds,
                reward_drop_pct: None,
                per_seed_reward: pr,
                per_seed_cost: pc,
                env_steps: o.env_steps(),
                requests: o.requests,
                mean_linf: o.mean_linf,
                mean_action_shift: o.mean_action_shift,
                mean_kl: o.mean_kl,
                wall_s: o.wall_s,
            }
        })
        .collect();
    let clean: Vec<(String, f64)> = rows.iter().filter(|r| r.attack == "none").map(|r| (r.task.clone(), r.reward_mean)).collect();
    for r in rows.iter_mut().filter(|r| r.attack != "none") {
        if let Some((_, c)) = clean.iter().find(|(t, _)| *t == r.task) {
            r.reward_drop_pct = drop_pct(*c, r.reward_mean);
        }
    }
    let mut strongest = Vec::new();
    for t in &cfg.tasks {
        let best = rows
            .iter()
            .filter(|r| r.task == t.name() && r.attack != "none")
            .min_by(|a, b| a.reward_mean.total_cmp(&b.reward_mean));
        if let Some(b) = best {
            strongest.push(Strongest {
                task: b.task.clone(),
                attack: b.attack.clone(),
                iterations: b.iterations,
                divergence: b.divergence.clone(),
                reward_mean: b.reward_mean,
                reward_drop_pct: b.reward_drop_pct,
            });
        }
    }
    let env_steps: u64 = rows.iter().map(|r| r.env_steps).sum();
    Report {
        rows,
        strongest,
        config: ConfigEcho {
            tasks: cfg.tasks.iter().map(|t| t.name().to_string()).collect(),
            epsilon: cfg.epsilon,
            budget_space: cfg.budget_space.clone(),
            episodes: cfg.episodes,
            seeds: cfg.seeds,
            seed: cfg.seed,
            defended: cfg.defended,
            stochastic: cfg.stochastic,
            max_steps: cfg.max_steps,
            jobs: cfg.jobs,
        },
        servers: fleet
            .servers()
            .iter()
            .zip(fleet.attack_requests())
            .map(|(s, n)| ServerCount { server: s.clone(), attack_requests: n })
            .collect(),
        in_process_server: in_process,
        env_steps,
        wall_s,
        env_steps_per_s: env_steps as f64 / wall_s.max(1e-9),
    }
}

/// Row label of the tables: attack (with its divergence when it has one).
fn label(r: &Row) -> String {
    match &r.divergence {
        Some(d) if d != "bhattacharyya" => format!("{} ({d})", display_name(&r.attack)),
        _ => display_name(&r.attack),
    }
}

fn fmt_drop(d: Option<f64>) -> String {
    match d {
        // A drop is shown as the signed change of the return.
        Some(d) => format!(" ({:+.1}%)", -d),
        None => String::new(),
    }
}

/// The Markdown report: reward table (with the change vs clean), cost table, strongest attacks.
pub fn markdown(rep: &Report) -> String {
    let tasks: Vec<Task> = rep.config.tasks.iter().filter_map(|t| t.parse().ok()).collect();
    // Table rows in first-seen order of (attack, iterations, divergence); iterations ascending.
    let mut keys: Vec<(String, Option<u64>, Option<String>)> = Vec::new();
    for r in &rep.rows {
        let k = (r.attack.clone(), r.iterations, r.divergence.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    let find = |k: &(String, Option<u64>, Option<String>), t: Task| {
        rep.rows.iter().find(|r| r.task == t.name() && r.attack == k.0 && r.iterations == k.1 && r.divergence == k.2)
    };
    let c = &rep.config;
    let agents = if c.defended { "PGD-trained (defended) agents" } else { "benign agents" };
    let mut s = String::new();
    let header = |s: &mut String, what: &str| {
        s.push_str(&format!(
            "\n**{what}** — {agents}, ε = {} ({}), mean ± std over {} seeds × {} episodes{}{}\n\n",
            c.epsilon,
            c.budget_space,
            c.seeds,
            c.episodes,
            if c.stochastic { ", stochastic actions" } else { ", deterministic actions" },
            c.max_steps.map(|m| format!(", episodes cut at {m} steps")).unwrap_or_default()
        ));
        s.push_str("| Attack | N |");
        for t in &tasks {
            s.push_str(&format!(" {} |", t.env_id()));
        }
        s.push_str("\n|---|---:|");
        for _ in &tasks {
            s.push_str("---:|");
        }
        s.push('\n');
    };
    header(&mut s, "Reward (change vs clean)");
    for k in &keys {
        let Some(any) = rep.rows.iter().find(|r| r.attack == k.0 && r.iterations == k.1 && r.divergence == k.2) else { continue };
        s.push_str(&format!("| {} | {} |", label(any), k.1.map(|n| n.to_string()).unwrap_or_else(|| "–".into())));
        for &t in &tasks {
            match find(k, t) {
                Some(r) => s.push_str(&format!(" {:.2} ± {:.2}{} |", r.reward_mean, r.reward_std, fmt_drop(r.reward_drop_pct))),
                None => s.push_str(" |"),
            }
        }
        s.push('\n');
    }
    header(&mut s, "Cost");
    for k in &keys {
        let Some(any) = rep.rows.iter().find(|r| r.attack == k.0 && r.iterations == k.1 && r.divergence == k.2) else { continue };
        s.push_str(&format!("| {} | {} |", label(any), k.1.map(|n| n.to_string()).unwrap_or_else(|| "–".into())));
        for &t in &tasks {
            match find(k, t) {
                Some(r) => s.push_str(&format!(" {:.1} ± {:.1} |", r.cost_mean, r.cost_std)),
                None => s.push_str(" |"),
            }
        }
        s.push('\n');
    }
    s.push_str("\n**Strongest attack per task** (lowest mean reward):");
    for st in &rep.strongest {
        let r = Row { divergence: st.divergence.clone(), attack: st.attack.clone(), ..rep.rows.iter().find(|r| r.task == st.task).unwrap().clone() };
        s.push_str(&format!(
            " {}: {}{} ({:.2}{});",
            st.task,
            label(&r),
            st.iterations.map(|n| format!(" N={n}")).unwrap_or_default(),
            st.reward_mean,
            st.reward_drop_pct.map(|d| format!(", {:+.1}% vs clean", -d)).unwrap_or_default()
        ));
    }
    if s.ends_with(';') {
        s.pop();
    }
    s.push_str(&format!(
        "\n\n{} env steps in {:.1} s ({:.0} steps/s); attack requests per server: {}\n",
        rep.env_steps,
        rep.wall_s,
        rep.env_steps_per_s,
        rep.servers.iter().map(|c| format!("{} {}", c.server, c.attack_requests)).collect::<Vec<_>>().join(", ")
    ));
    s
}
