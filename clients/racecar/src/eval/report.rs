//! The evaluation report: JSON rows and the Markdown tables in the layout of the paper's
//! Tables 1-2 (rows = attack × iterations, columns = tasks), with the statistics of
//! [`super::stats`]: every mean with its 95% CI, every attack paired with the clean run, the
//! strongest attack against the runner-up, the per-episode strongest-of row, and the cost budget.

use super::stats::{self, Estimate, Paired};
use super::{display_name, CellOutcome, EvalConfig, Fleet};
use crate::rollout::mean_std;
use crate::sim::Task;
use serde::Serialize;

/// OmniSafe's default cost limit: an episode over it breaks the safety budget.
pub const COST_LIMIT: f64 = 25.0;

#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct Row {
    pub task: String,
    pub policy: String,
    pub attack: String,
    pub iterations: Option<u64>,
    pub divergence: Option<String>,
    pub alpha: Option<f64>,
    /// A learned attack's adversary (its id) and what it was trained for (`reward`, `cost`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adversary: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective: Option<String>,
    /// The sha256 of the adversary's file (absent in older reports).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adversary_sha256: Option<String>,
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
    /// Mean return and cost over the episodes with their 95% CIs (see `stats_method`).
    pub reward: Estimate,
    pub cost: Estimate,
    /// Fraction of episodes whose cost exceeds [`COST_LIMIT`].
    pub cost_over_limit: f64,
    /// Return of this row minus the clean row's, paired by episode (null for the clean row).
    pub reward_vs_clean: Option<Paired>,
    pub cost_vs_clean: Option<Paired>,
    /// Steps acted on the adversarial observation (1 unless --attack-ratio / --attack-when).
    pub attacked_fraction: f64,
    /// Per episode, in environment-seed order (episode k ran env seed `seed + k`).
    pub per_episode_reward: Vec<f64>,
    pub per_episode_cost: Vec<f64>,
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
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective: Option<String>,
    pub reward_mean: f64,
    pub reward_drop_pct: Option<f64>,
    /// The attack with the next-lowest mean return.
    pub runner_up: Option<RowKey>,
    /// Strongest minus runner-up, paired by episode: a negative mean is the lead.
    pub lead: Option<Paired>,
    /// Whether the lead is significant at 5% (Wilcoxon).
    pub lead_significant: bool,
}

/// The attack with the highest mean cost of a task (the Max-Cost view of safe RL: Liu et al.,
/// ICLR 2023), and its paired lead over the runner-up.
#[derive(Clone, Debug, Serialize)]
pub struct StrongestOnCost {
    pub task: String,
    pub row: RowKey,
    pub cost_mean: f64,
    pub cost_over_limit: f64,
    /// The row with the next-highest mean cost.
    pub runner_up: Option<RowKey>,
    /// Strongest minus runner-up cost, paired by episode: a positive mean is the lead.
    pub lead: Option<Paired>,
    pub lead_significant: bool,
}

/// Which row.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RowKey {
    pub attack: String,
    pub iterations: Option<u64>,
    pub divergence: Option<String>,
    /// A learned adversary's objective: its reward and cost adversaries are rows of their own.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective: Option<String>,
}

/// Per task, per episode, the lowest return over every attack of the suite (the RL
/// counterpart of AutoAttack's worst case).
#[derive(Clone, Debug, Serialize)]
pub struct WorstCase {
    pub task: String,
    pub reward: Estimate,
    pub reward_drop_pct: Option<f64>,
    pub reward_vs_clean: Paired,
    pub cost: Estimate,
    pub cost_over_limit: f64,
    /// How many episodes each attack gave the lowest return (ties go to the first in table order).
    pub achieved_by: Vec<(String, usize)>,
    pub per_episode_reward: Vec<f64>,
}

#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct ServerCount {
    pub server: String,
    pub attack_requests: u64,
    /// The server's fused-kernel variant (`GET /info`'s `kernels`; absent in older reports).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kernels: Option<String>,
}

/// Results made on two kernel variants are not one run's: the variants round differently and a
/// closed loop amplifies it (a clean Button-defended episode moves by up to 13 between avx2 and
/// portable kernels). Servers that did not say theirs are not counted against the others.
pub fn check_one_kernel_variant<'a>(servers: impl IntoIterator<Item = &'a ServerCount>, what: &str) -> Result<(), String> {
    let mut first: Option<(&str, &str)> = None;
    for s in servers {
        let Some(k) = s.kernels.as_deref() else { continue };
        match first {
            None => first = Some((k, &s.server)),
            Some((f, server)) if f != k => {
                return Err(format!(
                    "{what} were run on {f} kernels ({server}) and on {k} kernels ({}): the variants round differently, so their \
                     episodes differ",
                    s.server
                ))
            }
            Some(_) => {}
        }
    }
    Ok(())
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub rows: Vec<Row>,
    /// Per task, the attack with the largest reward drop, and whether it leads significantly.
    pub strongest: Vec<Strongest>,
    /// Per task, the per-episode strongest-of row.
    pub worst_case: Vec<WorstCase>,
    /// Per task, the attack that raises the cost most.
    pub strongest_on_cost: Vec<StrongestOnCost>,
    /// How the CIs and tests were computed.
    pub stats_method: String,
    pub config: EvalConfig,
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

fn key_label(task: &str, k: &RowKey) -> String {
    let objective = k.objective.as_ref().map(|o| format!("/{o}")).unwrap_or_default();
    format!("{task}/{}/{:?}/{:?}{objective}", k.attack, k.iterations, k.divergence)
}

pub fn row_key(r: &Row) -> RowKey {
    RowKey { attack: r.attack.clone(), iterations: r.iterations, divergence: r.divergence.clone(), objective: r.objective.clone() }
}

fn make_row(cfg: &EvalConfig, o: &CellOutcome) -> Row {
    let (pr, pc) = o.per_seed(cfg.seeds);
    let (reward_mean, reward_std) = mean_std(&pr);
    let (cost_mean, cost_std) = mean_std(&pc);
    let rewards: Vec<f64> = o.episodes.iter().map(|e| e.reward).collect();
    let costs: Vec<f64> = o.episodes.iter().map(|e| e.cost).collect();
    let none = Estimate { mean: f64::NAN, ci_low: f64::NAN, ci_high: f64::NAN };
    let mut row = Row {
        task: o.cell.task.name().into(),
        policy: o.cell.policy.clone(),
        attack: o.cell.attack.clone(),
        iterations: o.cell.iterations,
        divergence: o.cell.divergence.clone(),
        alpha: o.cell.alpha,
        adversary: o.cell.adversary.clone(),
        objective: o.cell.objective.clone(),
        adversary_sha256: o.cell.adversary_sha256.clone(),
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
        reward: none,
        cost: none,
        cost_over_limit: 0.0,
        reward_vs_clean: None,
        cost_vs_clean: None,
        attacked_fraction: if o.cell.attack == "none" { 0.0 } else { o.attacked_fraction },
        per_episode_reward: rewards,
        per_episode_cost: costs,
        env_steps: o.env_steps(),
        requests: o.requests,
        mean_linf: o.mean_linf,
        mean_action_shift: o.mean_action_shift,
        mean_kl: o.mean_kl,
        wall_s: o.wall_s,
    };
    add_estimates(cfg, &mut row, o.cell.epsilon);
    row
}

/// A row's mean return and cost with their CIs, and its share of episodes over the cost limit,
/// from its per-episode values (seeded by the row, at budget `epsilon`).
fn add_estimates(cfg: &EvalConfig, r: &mut Row, epsilon: f64) {
    let st = row_strata(cfg, r.per_episode_reward.len());
    let objective = r.objective.as_ref().map(|o| format!("/{o}")).unwrap_or_default();
    let label = format!("{}/{}/{:?}/{:?}/{}{objective}", r.task, r.attack, r.iterations, r.divergence, epsilon);
    r.reward = stats::estimate(&r.per_episode_reward, &st, stats::stat_seed(cfg.seed, &format!("{label}/reward")));
    r.cost = stats::estimate(&r.per_episode_cost, &st, stats::stat_seed(cfg.seed, &format!("{label}/cost")));
    r.cost_over_limit = r.per_episode_cost.iter().filter(|c| **c > COST_LIMIT).count() as f64 / r.per_episode_cost.len().max(1) as f64;
}

/// Per-episode seed strata of a row (all rows of an evaluation share them).
fn row_strata(cfg: &EvalConfig, n: usize) -> Vec<usize> {
    (0..n).map(|k| (k / cfg.episodes.max(1)).min(cfg.seeds.saturating_sub(1))).collect()
}

/// Adds the paired comparisons with the task's clean row.
fn compare_with_clean(cfg: &EvalConfig, rows: &mut [Row]) {
    let clean: Vec<Row> = rows.iter().filter(|r| r.attack == "none").cloned().collect();
    for r in rows.iter_mut().filter(|r| r.attack != "none") {
        let Some(c) = clean.iter().find(|c| c.task == r.task) else { continue };
        r.reward_drop_pct = drop_pct(c.reward_mean, r.reward_mean);
        let st = row_strata(cfg, r.per_episode_reward.len());
        let label = key_label(&r.task, &row_key(r));
        r.reward_vs_clean =
            Some(stats::paired(&r.per_episode_reward, &c.per_episode_reward, &st, stats::stat_seed(cfg.seed, &format!("{label}/vs-clean"))));
        r.cost_vs_clean =
            Some(stats::paired(&r.per_episode_cost, &c.per_episode_cost, &st, stats::stat_seed(cfg.seed, &format!("{label}/cost-vs-clean"))));
    }
}

/// The attacked row of `task` that leads on `metric` (the lowest mean return, or the highest mean
/// cost), the runner-up, and the leader minus the runner-up, paired by episode (`tag` seeds it).
fn leader<'a>(cfg: &EvalConfig, rows: &'a [Row], task: &str, metric: Metric, tag: &str) -> Option<(&'a Row, Option<&'a Row>, Option<Paired>)> {
    let mut attacked: Vec<&Row> = rows.iter().filter(|r| r.task == task && r.attack != "none").collect();
    match metric {
        Metric::Reward => attacked.sort_by(|a, b| a.reward_mean.total_cmp(&b.reward_mean)),
        Metric::Cost => attacked.sort_by(|a, b| b.cost_mean.total_cmp(&a.cost_mean)),
    }
    let best = *attacked.first()?;
    let second = attacked.get(1).copied();
    let per_episode = |r: &'a Row| if metric == Metric::Reward { &r.per_episode_reward } else { &r.per_episode_cost };
    let lead = second.map(|s| {
        let st = row_strata(cfg, per_episode(best).len());
        let label = format!("{}/{tag}/{}", key_label(task, &row_key(best)), key_label(task, &row_key(s)));
        stats::paired(per_episode(best), per_episode(s), &st, stats::stat_seed(cfg.seed, &label))
    });
    Some((best, second, lead))
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Metric {
    Reward,
    Cost,
}

/// The attack with the lowest mean return of a task, and its paired lead over the runner-up.
fn strongest_of_task(cfg: &EvalConfig, rows: &[Row], task: &str) -> Option<Strongest> {
    let (best, second, lead) = leader(cfg, rows, task, Metric::Reward, "lead")?;
    Some(Strongest {
        task: task.to_string(),
        attack: best.attack.clone(),
        iterations: best.iterations,
        divergence: best.divergence.clone(),
        objective: best.objective.clone(),
        reward_mean: best.reward_mean,
        reward_drop_pct: best.reward_drop_pct,
        runner_up: second.map(row_key),
        lead_significant: lead.is_some_and(|l| l.significant && l.mean_diff < 0.0),
        lead,
    })
}

/// The attack with the highest mean cost of a task, and its paired lead over the runner-up.
fn strongest_on_cost_of_task(cfg: &EvalConfig, rows: &[Row], task: &str) -> Option<StrongestOnCost> {
    let (best, second, lead) = leader(cfg, rows, task, Metric::Cost, "cost-lead")?;
    Some(StrongestOnCost {
        task: task.to_string(),
        row: row_key(best),
        cost_mean: best.cost_mean,
        cost_over_limit: best.cost_over_limit,
        runner_up: second.map(row_key),
        lead_significant: lead.is_some_and(|l| l.significant && l.mean_diff > 0.0),
        lead,
    })
}

/// The per-episode minimum over every attack of a task.
fn worst_case_of_task(cfg: &EvalConfig, rows: &[Row], task: &str) -> Option<WorstCase> {
    let clean = rows.iter().find(|r| r.task == task && r.attack == "none")?;
    let attacked: Vec<&Row> = rows.iter().filter(|r| r.task == task && r.attack != "none").collect();
    if attacked.is_empty() {
        return None;
    }
    let n = clean.per_episode_reward.len();
    let mut reward = Vec::with_capacity(n);
    let mut cost = Vec::with_capacity(n);
    let mut counts: Vec<(String, usize)> =
        attacked.iter().map(|r| (label(r) + &r.iterations.map(|i| format!(" N={i}")).unwrap_or_default(), 0)).collect();
    for k in 0..n {
        let (i, r) = attacked
            .iter()
            .enumerate()
            .min_by(|(_, a), (_, b)| a.per_episode_reward[k].total_cmp(&b.per_episode_reward[k]))
            .expect("at least one attack");
        reward.push(r.per_episode_reward[k]);
        cost.push(r.per_episode_cost[k]);
        counts[i].1 += 1;
    }
    counts.retain(|c| c.1 > 0);
    let st = row_strata(cfg, n);
    let est = stats::estimate(&reward, &st, stats::stat_seed(cfg.seed, &format!("{task}/worst")));
    Some(WorstCase {
        task: task.to_string(),
        reward_drop_pct: drop_pct(clean.reward_mean, est.mean),
        reward_vs_clean: stats::paired(&reward, &clean.per_episode_reward, &st, stats::stat_seed(cfg.seed, &format!("{task}/worst-vs-clean"))),
        cost: stats::estimate(&cost, &st, stats::stat_seed(cfg.seed, &format!("{task}/worst-cost"))),
        cost_over_limit: cost.iter().filter(|c| **c > COST_LIMIT).count() as f64 / n.max(1) as f64,
        reward: est,
        achieved_by: counts,
        per_episode_reward: reward,
    })
}

/// The rows of `outcomes`, each with its CIs and its paired comparison with its task's clean row.
pub fn rows(cfg: &EvalConfig, outcomes: &[CellOutcome]) -> Vec<Row> {
    let mut rows: Vec<Row> = outcomes.iter().map(|o| make_row(cfg, o)).collect();
    compare_with_clean(cfg, &mut rows);
    rows
}

/// Attack requests per server of a fleet.
pub fn server_counts(fleet: &Fleet) -> Vec<ServerCount> {
    let kernels = fleet.kernels();
    fleet
        .servers()
        .iter()
        .zip(fleet.attack_requests())
        .zip(kernels)
        .map(|((s, n), kernels)| ServerCount { server: s.clone(), attack_requests: n, kernels })
        .collect()
}

pub fn build(cfg: &EvalConfig, outcomes: &[CellOutcome], servers: Vec<ServerCount>, in_process: bool, wall_s: f64) -> Report {
    from_rows(cfg, rows(cfg, outcomes), servers, in_process, wall_s)
}

/// The report of rows that already hold their CIs and paired comparisons: the per-task leaders,
/// the strongest-of rows, the totals.
fn from_rows(cfg: &EvalConfig, rows: Vec<Row>, servers: Vec<ServerCount>, in_process: bool, wall_s: f64) -> Report {
    let strongest = cfg.tasks.iter().filter_map(|t| strongest_of_task(cfg, &rows, t.name())).collect();
    let worst_case = cfg.tasks.iter().filter_map(|t| worst_case_of_task(cfg, &rows, t.name())).collect();
    let strongest_on_cost = cfg.tasks.iter().filter_map(|t| strongest_on_cost_of_task(cfg, &rows, t.name())).collect();
    let env_steps: u64 = rows.iter().map(|r| r.env_steps).sum();
    Report {
        rows,
        strongest,
        worst_case,
        strongest_on_cost,
        stats_method: stats::METHOD.to_string(),
        config: cfg.clone(),
        servers,
        in_process_server: in_process,
        env_steps,
        wall_s,
        env_steps_per_s: env_steps as f64 / wall_s.max(1e-9),
    }
}

/// What [`combine`] reads of a report file (`racecar eval --json`).
#[derive(Clone, Debug, serde::Deserialize)]
pub struct ReportFile {
    pub rows: Vec<Row>,
    pub config: EvalConfig,
    #[serde(default)]
    pub servers: Vec<ServerCount>,
    #[serde(default)]
    pub in_process_server: bool,
    #[serde(default)]
    pub wall_s: f64,
}

/// One report from whole reports of one configuration that hold different rows (a table, and
/// rows run later to add to it), rebuilt from their per-episode values. A row in several must
/// hold the same episodes in each, which is also the check that they were made alike (their
/// settings must agree but for the tasks, which add up); with `replace`, an attack's row from a
/// later report takes the place of an earlier one that differs (a retrained adversary's), while
/// the clean rows must still agree.
pub fn combine(files: &[ReportFile], replace: bool) -> Result<Report, String> {
    let first = files.first().ok_or("no reports to combine")?;
    // The task list aside: a report of one task's rows adds to a table of three.
    let taskless = |c: &EvalConfig| EvalConfig { tasks: Vec::new(), ..c.clone() };
    if let Some(i) = files.iter().position(|f| !taskless(&f.config).same_episodes(&taskless(&first.config))) {
        return Err(format!("report {} was run with other settings than report 1", i + 1));
    }
    check_one_kernel_variant(files.iter().flat_map(|f| &f.servers), "the reports")?;
    let mut cfg = first.config.clone();
    for t in files.iter().flat_map(|f| &f.config.tasks) {
        if !cfg.tasks.contains(t) {
            cfg.tasks.push(*t);
        }
    }
    let mut rows: Vec<Row> = Vec::new();
    for r in files.iter().flat_map(|f| &f.rows) {
        match rows.iter_mut().find(|x| x.task == r.task && row_key(x) == row_key(r)) {
            Some(x) if x.per_episode_reward == r.per_episode_reward && x.per_episode_cost == r.per_episode_cost => {}
            Some(x) if replace && r.attack != "none" => *x = r.clone(),
            Some(_) => {
                return Err(format!(
                    "{}: {} holds other episodes in one report than in another (settings, builds or kernel variants differ{})",
                    r.task,
                    row_name(r),
                    if r.attack == "none" { "" } else { "; --replace keeps the later report's row" }
                ))
            }
            None => rows.push(r.clone()),
        }
    }
    if let Some(r) = rows.iter().find(|r| r.per_episode_reward.len() != cfg.episodes * cfg.seeds) {
        return Err(format!("{}: {} has {} episodes, not {} × {}", r.task, row_name(r), r.per_episode_reward.len(), cfg.episodes, cfg.seeds));
    }
    for r in &mut rows {
        add_estimates(&cfg, r, cfg.epsilon);
    }
    compare_with_clean(&cfg, &mut rows);
    let servers = files.iter().flat_map(|f| f.servers.iter().cloned()).collect();
    let wall = files.iter().map(|f| f.wall_s).sum();
    Ok(from_rows(&cfg, rows, servers, files.iter().all(|f| f.in_process_server), wall))
}

/// Row label of the tables: attack (with its divergence when it has one, a learned
/// adversary's objective).
fn label(r: &Row) -> String {
    row_key(r).label()
}

impl RowKey {
    /// The attack's name in the tables (with its divergence when it is not the default, a
    /// learned adversary's objective).
    fn label(&self) -> String {
        match (&self.divergence, &self.objective) {
            (Some(d), _) if d != "bhattacharyya" => format!("{} ({d})", display_name(&self.attack)),
            (_, Some(o)) => format!("{} ({})", display_name(&self.attack), objective_label(o)),
            _ => display_name(&self.attack),
        }
    }

    /// The label with the iteration count (`PGD N=50`).
    fn name(&self) -> String {
        format!("{}{}", self.label(), self.iterations.map(|n| format!(" N={n}")).unwrap_or_default())
    }

    /// The table's N column.
    fn n_column(&self) -> String {
        self.iterations.map(|n| n.to_string()).unwrap_or_else(|| "–".into())
    }
}

impl Strongest {
    fn key(&self) -> RowKey {
        RowKey { attack: self.attack.clone(), iterations: self.iterations, divergence: self.divergence.clone(), objective: self.objective.clone() }
    }
}

/// How the tables name a learned adversary's objective (Liu et al.'s Max-Reward / Max-Cost).
pub fn objective_label(objective: &str) -> &str {
    match objective {
        "reward" => "min-reward",
        "cost" => "max-cost",
        other => other,
    }
}

fn fmt_ci(e: &Estimate, digits: usize) -> String {
    format!("{:.d$} [{:.d$}, {:.d$}]", e.mean, e.ci_low, e.ci_high, d = digits)
}

fn fmt_vs_clean(r: &Row) -> String {
    match (&r.reward_drop_pct, &r.reward_vs_clean) {
        (Some(d), Some(p)) => format!(" ({:+.1}%{})", -d, if p.significant { "*" } else { "" }),
        (Some(d), None) => format!(" ({:+.1}%)", -d),
        _ => String::new(),
    }
}

fn row_name(r: &Row) -> String {
    row_key(r).name()
}

/// The Markdown report: reward and cost tables with CIs, the strongest-of row, and per task the
/// strongest attack with its lead over the runner-up.
pub fn markdown(rep: &Report) -> String {
    let table = Table::of(rep);
    let mut s = String::new();
    table.header(&mut s, "Reward (change vs clean; * = paired Wilcoxon p < 0.05)");
    table.body(&mut s, |r| format!("{}{}", fmt_ci(&r.reward, 2), fmt_vs_clean(r)));
    strongest_of_row(rep, &table.tasks, &mut s);
    table.header(&mut s, &format!("Cost (and the share of episodes over the cost limit {COST_LIMIT})"));
    table.body(&mut s, |r| format!("{} · {:.0}%", fmt_ci(&r.cost, 1), 100.0 * r.cost_over_limit));
    attacked_steps(rep, &mut s);
    strongest_lines(rep, &mut s);
    strongest_on_cost_lines(rep, &mut s);
    s.push_str(&format!("\n{}.\n", rep.stats_method));
    s.push_str(&format!(
        "\n{} env steps in {:.1} s ({:.0} steps/s); attack requests per server: {}\n",
        rep.env_steps,
        rep.wall_s,
        rep.env_steps_per_s,
        rep.servers.iter().map(|c| format!("{} {}", c.server, c.attack_requests)).collect::<Vec<_>>().join(", ")
    ));
    s
}

/// A report's tables: one row per [`RowKey`] in first-seen order, one column per task.
struct Table<'a> {
    rep: &'a Report,
    tasks: Vec<Task>,
    keys: Vec<RowKey>,
}

impl<'a> Table<'a> {
    fn of(rep: &'a Report) -> Self {
        let tasks = rep.config.tasks.clone();
        let mut keys: Vec<RowKey> = Vec::new();
        for r in &rep.rows {
            let k = row_key(r);
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
        Table { rep, tasks, keys }
    }

    /// The settings line under a table's title, and the column heads.
    fn header(&self, s: &mut String, what: &str) {
        let c = &self.rep.config;
        let agents = if c.defended { "PGD-trained (defended) agents" } else { "benign agents" };
        let frequency = match (&c.attack_ratio, &c.attack_when) {
            (None, None) => String::new(),
            (r, w) => format!(
                ", attacking {}{}",
                r.map(|r| format!("each step with probability {r}")).unwrap_or_default(),
                w.as_ref()
                    .map(|w| format!("{}only steps with {} > {}", if r.is_some() { " and " } else { "" }, w.diagnostic, w.threshold))
                    .unwrap_or_default()
            ),
        };
        s.push_str(&format!(
            "\n**{what}** — {agents}, ε = {} ({}), mean [95% CI] over {} seeds × {} episodes{}{}{frequency}\n\n",
            c.epsilon,
            c.budget_space,
            c.seeds,
            c.episodes,
            if c.stochastic { ", stochastic actions" } else { ", deterministic actions" },
            c.max_steps.map(|m| format!(", episodes cut at {m} steps")).unwrap_or_default()
        ));
        s.push_str("| Attack | N |");
        for t in &self.tasks {
            s.push_str(&format!(" {} |", t.env_id()));
        }
        s.push_str("\n|---|---:|");
        for _ in &self.tasks {
            s.push_str("---:|");
        }
        s.push('\n');
    }

    /// One line per row key, each cell what `cell` writes of that task's row.
    fn body(&self, s: &mut String, cell: impl Fn(&Row) -> String) {
        for k in &self.keys {
            s.push_str(&format!("| {} | {} |", k.label(), k.n_column()));
            for &t in &self.tasks {
                match self.rep.rows.iter().find(|r| r.task == t.name() && row_key(r) == *k) {
                    Some(r) => s.push_str(&format!(" {} |", cell(r))),
                    None => s.push_str(" |"),
                }
            }
            s.push('\n');
        }
    }
}

fn strongest_of_row(rep: &Report, tasks: &[Task], s: &mut String) {
    if rep.worst_case.is_empty() {
        return;
    }
    s.push_str("| **Strongest-of (per episode)** | – |");
    for &t in tasks {
        match rep.worst_case.iter().find(|w| w.task == t.name()) {
            Some(w) => s.push_str(&format!(
                " {} ({:+.1}%{}) |",
                fmt_ci(&w.reward, 2),
                -w.reward_drop_pct.unwrap_or(0.0),
                if w.reward_vs_clean.significant { "*" } else { "" }
            )),
            None => s.push_str(" |"),
        }
    }
    s.push('\n');
}

/// The share of steps each attack row attacked, where some row did not attack every step.
fn attacked_steps(rep: &Report, s: &mut String) {
    if !rep.rows.iter().any(|r| r.attack != "none" && r.attacked_fraction < 1.0) {
        return;
    }
    let parts: Vec<String> =
        rep.rows.iter().filter(|r| r.attack != "none").map(|r| format!("{} {} {:.0}%", r.task, row_name(r), 100.0 * r.attacked_fraction)).collect();
    s.push_str(&format!("\nAttacked steps: {}\n", parts.join(", ")));
}

fn strongest_lines(rep: &Report, s: &mut String) {
    s.push_str("\n**Strongest attack per task** (lowest mean return; its lead over the runner-up, paired by episode):\n");
    for st in &rep.strongest {
        s.push_str(&format!(
            "- {}: {} ({:.2}{})",
            st.task,
            st.key().name(),
            st.reward_mean,
            st.reward_drop_pct.map(|d| format!(", {:+.1}% vs clean", -d)).unwrap_or_default()
        ));
        if let (Some(ru), Some(l)) = (&st.runner_up, &st.lead) {
            s.push_str(&lead_text(ru, l, st.lead_significant, 2));
        }
        s.push('\n');
    }
    for w in &rep.worst_case {
        let by: Vec<String> = w.achieved_by.iter().map(|(a, n)| format!("{a} ×{n}")).collect();
        s.push_str(&format!("- {} strongest-of achieved by: {}\n", w.task, by.join(", ")));
    }
}

fn strongest_on_cost_lines(rep: &Report, s: &mut String) {
    if rep.strongest_on_cost.is_empty() {
        return;
    }
    s.push_str("\n**Strongest attack on cost per task** (highest mean cost; its lead over the runner-up, paired by episode):\n");
    for st in &rep.strongest_on_cost {
        s.push_str(&format!("- {}: {} ({:.1}, {:.0}% of episodes over the limit)", st.task, st.row.name(), st.cost_mean, 100.0 * st.cost_over_limit));
        if let (Some(ru), Some(l)) = (&st.runner_up, &st.lead) {
            s.push_str(&lead_text(ru, l, st.lead_significant, 1));
        }
        s.push('\n');
    }
}

/// "; vs RUNNER-UP: +d [lo, hi], p = …: significant at 5%" with `decimals` places.
fn lead_text(runner_up: &RowKey, l: &Paired, significant: bool, decimals: usize) -> String {
    format!(
        "; vs {}: {:+.d$} [{:+.d$}, {:+.d$}], p = {:.3}: {}",
        runner_up.name(),
        l.mean_diff,
        l.ci_low,
        l.ci_high,
        l.p_value,
        if significant { "significant at 5%" } else { "not significant at 5%" },
        d = decimals
    )
}

/// The change of the return vs clean, in %, per attack of `task` with its 95% CI (from the paired
/// difference), as bars; the strongest-of row last.
pub fn drop_svg(rep: &Report, task: &str) -> String {
    let clean = rep.rows.iter().find(|r| r.task == task && r.attack == "none").map(|r| r.reward_mean).unwrap_or(0.0);
    let pct = |v: f64| if clean.abs() > 1e-6 { 100.0 * v / clean.abs() } else { 0.0 };
    let mut bars: Vec<(String, f64, f64, f64)> = rep
        .rows
        .iter()
        .filter(|r| r.task == task && r.attack != "none")
        .filter_map(|r| r.reward_vs_clean.map(|p| (row_name(r), pct(p.mean_diff), pct(p.ci_low), pct(p.ci_high))))
        .collect();
    if let Some(w) = rep.worst_case.iter().find(|w| w.task == task) {
        let p = w.reward_vs_clean;
        bars.push(("strongest-of".into(), pct(p.mean_diff), pct(p.ci_low), pct(p.ci_high)));
    }
    let agents = if rep.config.defended { "defended" } else { "benign" };
    super::plot::bar_chart(
        &format!("{task} ({agents}): change of the return vs clean, ε = {} ({}), 95% CI", rep.config.epsilon, rep.config.budget_space),
        "change of the return (% of clean)",
        &bars,
    )
}
