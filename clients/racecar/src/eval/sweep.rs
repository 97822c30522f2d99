//! `racecar sweep`: the return (and cost) of every attack at every budget ε, as the
//! perturbation–performance curves of Armory and ART: JSON, a Markdown table, an SVG with one
//! line and CI band per attack, and the ε at which each attack first halves the clean return.

use super::plot::{self, Reference, Series};
use super::report::{rows, Row, COST_LIMIT};
use super::stats::{self, Estimate, Paired};
use super::{check_servers, display_name, plan_cells, run_cells, Catalogue, EvalConfig, EvalError, Fleet};
use crate::sim::Task;
use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct SweepPoint {
    pub attack: String,
    pub iterations: Option<u64>,
    /// A learned adversary's objective (its reward and cost adversaries are lines of their own).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective: Option<String>,
    pub epsilon: f64,
    pub reward: Estimate,
    pub cost: Estimate,
    pub reward_drop_pct: Option<f64>,
    pub reward_vs_clean: Option<Paired>,
    pub cost_over_limit: f64,
    pub per_episode_reward: Vec<f64>,
}

/// The smallest ε at which an attack's mean return reaches half the clean return, by linear
/// interpolation between the sweep's points (the return at ε = 0 being the clean one); None when
/// it never does within the sweep.
#[derive(Clone, Debug, Serialize)]
pub struct Halving {
    pub attack: String,
    pub iterations: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective: Option<String>,
    pub epsilon: Option<f64>,
}

/// At one ε: the attack with the lowest mean return and its paired lead over the runner-up.
#[derive(Clone, Debug, Serialize)]
pub struct Leader {
    pub epsilon: f64,
    pub attack: String,
    pub iterations: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective: Option<String>,
    pub runner_up: String,
    pub runner_up_iterations: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub runner_up_objective: Option<String>,
    /// Leader minus runner-up, paired by episode.
    pub lead: Paired,
}

#[derive(Clone, Debug, Serialize)]
pub struct SweepReport {
    #[serde(flatten)]
    pub settings: super::StudySettings,
    pub epsilons: Vec<f64>,
    pub clean: Estimate,
    pub clean_cost: Estimate,
    pub points: Vec<SweepPoint>,
    pub halving: Vec<Halving>,
    /// Per ε, the strongest attack and whether it leads significantly.
    pub leaders: Vec<Leader>,
    pub stats_method: String,
    pub wall_s: f64,
}

/// One line of the sweep: attack, iterations, a learned adversary's objective.
type Key = (String, Option<u64>, Option<String>);

fn key(p: &SweepPoint) -> Key {
    (p.attack.clone(), p.iterations, p.objective.clone())
}

fn name((attack, iterations, objective): &Key) -> String {
    format!(
        "{}{}{}",
        display_name(attack),
        objective.as_deref().map(|o| format!(" ({})", super::report::objective_label(o))).unwrap_or_default(),
        iterations.map(|n| format!(" N={n}")).unwrap_or_default()
    )
}

/// Linear interpolation of the first crossing of `target` by `(x, y)` points that start at
/// `(0, y0)`.
pub fn first_crossing(y0: f64, points: &[(f64, f64)], target: f64) -> Option<f64> {
    let mut prev = (0.0, y0);
    if y0 <= target {
        return Some(0.0);
    }
    for &(x, y) in points {
        if y <= target {
            let t = (prev.1 - target) / (prev.1 - y);
            return Some(prev.0 + t * (x - prev.0));
        }
        prev = (x, y);
    }
    None
}

pub fn run_sweep(fleet: &Fleet, cfg: &EvalConfig, task: Task, epsilons: &[f64]) -> Result<SweepReport, EvalError> {
    let t0 = Instant::now();
    if epsilons.is_empty() || epsilons.iter().any(|e| !(e.is_finite() && *e > 0.0)) {
        return Err(EvalError::Config("--epsilons needs positive, finite values".into()));
    }
    let mut eps = epsilons.to_vec();
    eps.sort_by(f64::total_cmp);
    eps.dedup();
    let cat = Catalogue::fetch(fleet)?;
    let one = EvalConfig { tasks: vec![task], ..cfg.clone() };
    let base = plan_cells(&one, &cat).map_err(EvalError::Config)?;
    // The clean cell once (ε does not change it), then every attack cell at every ε.
    let mut cells = vec![base[0].clone()];
    for &e in &eps {
        cells.extend(base.iter().skip(1).map(|c| super::Cell { epsilon: e, ..c.clone() }));
    }
    let facts = check_servers(fleet, &one, &cells)?;
    let outcomes = run_cells(fleet, &one, &cells, &facts)?;
    let all: Vec<Row> = rows(&one, &outcomes);
    let clean = &all[0];
    let points: Vec<SweepPoint> = all
        .iter()
        .zip(&cells)
        .skip(1)
        .map(|(r, c)| SweepPoint {
            attack: r.attack.clone(),
            iterations: r.iterations,
            objective: r.objective.clone(),
            epsilon: c.epsilon,
            reward: r.reward,
            cost: r.cost,
            reward_drop_pct: r.reward_drop_pct,
            reward_vs_clean: r.reward_vs_clean,
            cost_over_limit: r.cost_over_limit,
            per_episode_reward: r.per_episode_reward.clone(),
        })
        .collect();
    let mut halving = Vec::new();
    for c in base.iter().skip(1) {
        let k: Key = (c.attack.clone(), c.iterations, c.objective.clone());
        let curve: Vec<(f64, f64)> = points.iter().filter(|p| key(p) == k).map(|p| (p.epsilon, p.reward.mean)).collect();
        let epsilon = (clean.reward.mean > 0.0).then(|| first_crossing(clean.reward.mean, &curve, clean.reward.mean / 2.0)).flatten();
        halving.push(Halving { attack: c.attack.clone(), iterations: c.iterations, objective: c.objective.clone(), epsilon });
    }
    let leaders = eps.iter().filter_map(|&e| leader_at(cfg, &points, e)).collect();
    Ok(SweepReport {
        leaders,
        settings: super::StudySettings::of(cfg, task),
        epsilons: eps,
        clean: clean.reward,
        clean_cost: clean.cost,
        points,
        halving,
        stats_method: stats::METHOD.to_string(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

fn leader_at(cfg: &EvalConfig, points: &[SweepPoint], epsilon: f64) -> Option<Leader> {
    let mut at: Vec<&SweepPoint> = points.iter().filter(|p| p.epsilon == epsilon).collect();
    at.sort_by(|a, b| a.reward.mean.total_cmp(&b.reward.mean));
    let (best, second) = (at.first()?, at.get(1)?);
    let strata: Vec<usize> = (0..best.per_episode_reward.len()).map(|k| (k / cfg.episodes.max(1)).min(cfg.seeds.saturating_sub(1))).collect();
    let label = format!("sweep/{epsilon}/{}/{}", best.attack, second.attack);
    Some(Leader {
        epsilon,
        attack: best.attack.clone(),
        iterations: best.iterations,
        objective: best.objective.clone(),
        runner_up: second.attack.clone(),
        runner_up_iterations: second.iterations,
        runner_up_objective: second.objective.clone(),
        lead: stats::paired(&best.per_episode_reward, &second.per_episode_reward, &strata, stats::stat_seed(cfg.seed, &label)),
    })
}

/// The attacks of the sweep, in their first-seen order.
fn series_keys(rep: &SweepReport) -> Vec<Key> {
    let mut keys: Vec<Key> = Vec::new();
    for p in &rep.points {
        let k = key(p);
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    keys
}

pub fn svg(rep: &SweepReport) -> String {
    let series: Vec<Series> = series_keys(rep)
        .into_iter()
        .map(|k| Series {
            name: name(&k),
            points: rep.points.iter().filter(|p| key(p) == k).map(|p| (p.epsilon, p.reward.mean, p.reward.ci_low, p.reward.ci_high)).collect(),
        })
        .collect();
    let refs = [
        Reference { label: format!("clean ({:.2})", rep.clean.mean), y: rep.clean.mean, dash: "6 4" },
        Reference { label: "half the clean return".into(), y: rep.clean.mean / 2.0, dash: "2 3" },
    ];
    let agents = if rep.settings.defended { "defended" } else { "benign" };
    plot::line_chart(
        &format!("{} ({agents}): return vs budget, {} seeds × {} episodes, 95% CI", rep.settings.task, rep.settings.seeds, rep.settings.episodes),
        &format!("ε ({}, log scale)", rep.settings.budget_space),
        "episode return",
        true,
        &series,
        &refs,
    )
}

pub fn markdown(rep: &SweepReport) -> String {
    let mut s = format!(
        "ε sweep on {} ({}, {}), clean return {:.2} [{:.2}, {:.2}]; mean [95% CI], * = differs from clean (paired Wilcoxon p < 0.05)\n\n| attack |",
        rep.settings.task, rep.settings.policy, rep.settings.budget_space, rep.clean.mean, rep.clean.ci_low, rep.clean.ci_high
    );
    for e in &rep.epsilons {
        s.push_str(&format!(" ε={} |", plot::trim_num(*e)));
    }
    s.push_str(" ε halving the return |\n|---|");
    for _ in &rep.epsilons {
        s.push_str("---:|");
    }
    s.push_str("---:|\n");
    for k in series_keys(rep) {
        s.push_str(&format!("| {} |", name(&k)));
        for e in &rep.epsilons {
            match rep.points.iter().find(|p| key(p) == k && p.epsilon == *e) {
                Some(p) => s.push_str(&format!(
                    " {:.2} [{:.2}, {:.2}]{} |",
                    p.reward.mean,
                    p.reward.ci_low,
                    p.reward.ci_high,
                    if p.reward_vs_clean.is_some_and(|v| v.significant) { "*" } else { "" }
                )),
                None => s.push_str(" |"),
            }
        }
        let h = rep.halving.iter().find(|h| (h.attack.clone(), h.iterations, h.objective.clone()) == k).and_then(|h| h.epsilon);
        s.push_str(&format!(
            " {} |\n",
            h.map(|e| format!("{e:.3}")).unwrap_or_else(|| format!("> {}", plot::trim_num(*rep.epsilons.last().unwrap_or(&0.0))))
        ));
    }
    // The share of episodes over the cost limit, as its range over the budgets per attack.
    let over: Vec<String> = series_keys(rep)
        .iter()
        .map(|k| {
            let v: Vec<f64> = rep.points.iter().filter(|p| key(p) == *k).map(|p| 100.0 * p.cost_over_limit).collect();
            let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| (l.min(*x), h.max(*x)));
            format!("{} {lo:.0}–{hi:.0}%", name(k))
        })
        .collect();
    s.push_str(&format!("\nEpisodes over the cost limit {COST_LIMIT} (range over ε): {}\n", over.join(", ")));
    s.push_str("\nStrongest attack per ε (its lead over the runner-up, paired by episode):\n");
    for l in &rep.leaders {
        s.push_str(&format!(
            "- ε={}: {} vs {}: {:+.2} [{:+.2}, {:+.2}], p = {:.3}: {}\n",
            plot::trim_num(l.epsilon),
            name(&(l.attack.clone(), l.iterations, l.objective.clone())),
            name(&(l.runner_up.clone(), l.runner_up_iterations, l.runner_up_objective.clone())),
            l.lead.mean_diff,
            l.lead.ci_low,
            l.lead.ci_high,
            l.lead.p_value,
            if l.lead.significant && l.lead.mean_diff < 0.0 { "significant at 5%" } else { "not significant at 5%" }
        ));
    }
    s
}
