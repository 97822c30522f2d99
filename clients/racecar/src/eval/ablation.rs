//! The paper's Figure 2: DAPGD with each divergence across iteration counts on one task, as
//! reward per (divergence, N), written as a hand-made SVG plot and JSON.

use super::plot::{esc, tick_step, trim_num, COLORS};
use super::{check_servers, run_cells, Catalogue, Cell, EvalConfig, EvalError, Fleet};
use crate::rollout::mean_std;
use crate::sim::Task;
use serde::Serialize;
use std::fmt::Write;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct Point {
    pub divergence: String,
    pub iterations: u64,
    pub reward_mean: f64,
    pub reward_std: f64,
    pub cost_mean: f64,
    pub cost_std: f64,
    pub per_seed_reward: Vec<f64>,
    /// Mean return with its 95% CI, and its paired difference to the clean run.
    pub reward: super::stats::Estimate,
    pub reward_vs_clean: Option<super::stats::Paired>,
    pub mean_kl: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct AblationReport {
    #[serde(flatten)]
    pub settings: super::StudySettings,
    pub epsilon: f64,
    pub max_steps: Option<u32>,
    /// The `none` row: what the attacks are measured against.
    pub clean_reward_mean: f64,
    pub clean_reward_std: f64,
    pub clean_reward: super::stats::Estimate,
    pub points: Vec<Point>,
    pub stats_method: String,
    pub wall_s: f64,
}

pub fn run_ablation(fleet: &Fleet, cfg: &EvalConfig, task: Task, divergences: &[String]) -> Result<AblationReport, EvalError> {
    let t0 = Instant::now();
    let cat = fleet.get_json(0, "/v1/attacks").map_err(EvalError::Setup)?;
    let cat = Catalogue::from_json(&cat).map_err(EvalError::Config)?;
    if !cat.takes("dapgd", "divergence") {
        return Err(EvalError::Config("the server's dapgd takes no divergence parameter".into()));
    }
    if divergences.is_empty() || cfg.iterations.is_empty() {
        return Err(EvalError::Config("--divergences and --iterations need at least one value each".into()));
    }
    for d in divergences {
        cat.check_choice("dapgd", "divergence", d).map_err(EvalError::Config)?;
    }
    let policy = cfg.policy_id(task);
    let mut cells = vec![Cell {
        task,
        policy: policy.clone(),
        attack: "none".into(),
        iterations: None,
        divergence: None,
        alpha: None,
        epsilon: cfg.epsilon,
        adversary: None,
        objective: None,
        adversary_sha256: None,
    }];
    for d in divergences {
        for &n in &cfg.iterations {
            cells.push(Cell {
                task,
                policy: policy.clone(),
                attack: "dapgd".into(),
                iterations: Some(n),
                divergence: Some(d.clone()),
                epsilon: cfg.epsilon,
                alpha: cfg.alpha,
                adversary: None,
                objective: None,
                adversary_sha256: None,
            });
        }
    }
    let facts = check_servers(fleet, cfg, &cells)?;
    let outcomes = run_cells(fleet, cfg, &cells, &facts)?;
    let (clean, _) = outcomes[0].per_seed(cfg.seeds);
    let (clean_reward_mean, clean_reward_std) = mean_std(&clean);
    let rows = super::report::rows(cfg, &outcomes);
    let points = outcomes[1..]
        .iter()
        .zip(&rows[1..])
        .map(|(o, row)| {
            let (r, c) = o.per_seed(cfg.seeds);
            let (rm, rs) = mean_std(&r);
            let (cm, cs) = mean_std(&c);
            Point {
                divergence: o.cell.divergence.clone().unwrap_or_default(),
                iterations: o.cell.iterations.unwrap_or(0),
                reward_mean: rm,
                reward_std: rs,
                cost_mean: cm,
                cost_std: cs,
                per_seed_reward: r,
                reward: row.reward,
                reward_vs_clean: row.reward_vs_clean,
                mean_kl: o.mean_kl,
            }
        })
        .collect();
    Ok(AblationReport {
        settings: super::StudySettings::of(cfg, task),
        epsilon: cfg.epsilon,
        max_steps: cfg.max_steps,
        clean_reward_mean,
        clean_reward_std,
        clean_reward: rows[0].reward,
        points,
        stats_method: super::stats::METHOD.to_string(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Reward against iterations (log axis), one line with ±std bars per divergence, the clean
/// reward as a dashed line.
pub fn svg(rep: &AblationReport) -> String {
    let (w, h) = (760.0, 460.0);
    let (l, r, t, b) = (70.0, 190.0, 50.0, 60.0);
    let (pw, ph) = (w - l - r, h - t - b);
    let mut its: Vec<u64> = rep.points.iter().map(|p| p.iterations).collect();
    its.sort_unstable();
    its.dedup();
    let (xmin, xmax) = ((*its.first().unwrap_or(&1)).max(1) as f64, (*its.last().unwrap_or(&1)).max(1) as f64);
    let (lx0, lx1) = (xmin.ln(), if xmax > xmin { xmax.ln() } else { xmin.ln() + 1.0 });
    let mut ylo = rep.clean_reward_mean - rep.clean_reward_std;
    let mut yhi = rep.clean_reward_mean + rep.clean_reward_std;
    for p in &rep.points {
        ylo = ylo.min(p.reward_mean - p.reward_std);
        yhi = yhi.max(p.reward_mean + p.reward_std);
    }
    if !(yhi - ylo).is_finite() || yhi - ylo < 1e-9 {
        ylo -= 1.0;
        yhi += 1.0;
    }
    let pad = 0.05 * (yhi - ylo);
    let step = tick_step(yhi - ylo + 2.0 * pad);
    let (ylo, yhi) = (((ylo - pad) / step).floor() * step, ((yhi + pad) / step).ceil() * step);
    let sx = |x: f64| l + if its.len() > 1 { (x.max(1.0).ln() - lx0) / (lx1 - lx0) * pw } else { pw / 2.0 };
    let sy = |y: f64| t + (yhi - y) / (yhi - ylo) * ph;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="24" text-anchor="middle" font-size="15">{}</text>"#,
        l + pw / 2.0,
        esc(&format!(
            "DAPGD divergence ablation: {} ({}), ε = {} {}, {} seeds × {} episodes",
            rep.settings.task, rep.settings.policy, rep.epsilon, rep.settings.budget_space, rep.settings.seeds, rep.settings.episodes
        ))
    );
    // Axes, grid and ticks.
    let _ = writeln!(s, r##"<rect x="{l}" y="{t}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>"##);
    let mut y = ylo;
    while y <= yhi + step * 1e-6 {
        let py = sy(y);
        let _ = writeln!(s, r##"<line x1="{l}" y1="{py:.1}" x2="{}" y2="{py:.1}" stroke="#ddd"/>"##, l + pw);
        let _ = writeln!(s, r#"<text x="{}" y="{:.1}" text-anchor="end">{}</text>"#, l - 6.0, py + 4.0, trim_num(y));
        y += step;
    }
    for &n in &its {
        let px = sx(n as f64);
        let _ = writeln!(s, r##"<line x1="{px:.1}" y1="{t}" x2="{px:.1}" y2="{}" stroke="#eee"/>"##, t + ph);
        let _ = writeln!(s, r#"<text x="{px:.1}" y="{}" text-anchor="middle">{n}</text>"#, t + ph + 18.0);
    }
    let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="middle">iterations N (log scale)</text>"#, l + pw / 2.0, h - 18.0);
    let _ = writeln!(
        s,
        r#"<text transform="translate(18 {}) rotate(-90)" text-anchor="middle">episode reward (mean ± std over seeds)</text>"#,
        t + ph / 2.0
    );
    // Clean reference.
    let cy = sy(rep.clean_reward_mean);
    let _ = writeln!(s, r##"<line x1="{l}" y1="{cy:.1}" x2="{}" y2="{cy:.1}" stroke="#555" stroke-dasharray="6 4"/>"##, l + pw);
    // One series per divergence, in first-seen order.
    let mut divs: Vec<&str> = Vec::new();
    for p in &rep.points {
        if !divs.contains(&p.divergence.as_str()) {
            divs.push(&p.divergence);
        }
    }
    for (i, d) in divs.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        // Series are dodged sideways a few pixels so that identical ones (Bhattacharyya and KL
        // coincide for a state-independent std) stay visible.
        let dx = (i as f64 - (divs.len() as f64 - 1.0) / 2.0) * 4.0;
        let sx = |x: f64| sx(x) + dx;
        let mut pts: Vec<&Point> = rep.points.iter().filter(|p| p.divergence == *d).collect();
        pts.sort_by_key(|p| p.iterations);
        let path: Vec<String> = pts.iter().map(|p| format!("{:.1},{:.1}", sx(p.iterations as f64), sy(p.reward_mean))).collect();
        let _ = writeln!(s, r#"<polyline points="{}" fill="none" stroke="{c}" stroke-width="2"/>"#, path.join(" "));
        for p in &pts {
            let (px, py) = (sx(p.iterations as f64), sy(p.reward_mean));
            let (y0, y1) = (sy(p.reward_mean - p.reward_std), sy(p.reward_mean + p.reward_std));
            let _ = writeln!(s, r#"<line x1="{px:.1}" y1="{y0:.1}" x2="{px:.1}" y2="{y1:.1}" stroke="{c}"/>"#);
            let _ = writeln!(
                s,
                r#"<circle cx="{px:.1}" cy="{py:.1}" r="3.5" fill="{c}"><title>{} N={}: {:.3} ± {:.3}</title></circle>"#,
                esc(d),
                p.iterations,
                p.reward_mean,
                p.reward_std
            );
        }
        let ly = t + 14.0 + 20.0 * i as f64;
        let _ = writeln!(s, r#"<line x1="{}" y1="{ly}" x2="{}" y2="{ly}" stroke="{c}" stroke-width="2"/>"#, l + pw + 14.0, l + pw + 40.0);
        let _ = writeln!(s, r#"<text x="{}" y="{}">{}</text>"#, l + pw + 46.0, ly + 4.0, esc(d));
    }
    let ly = t + 14.0 + 20.0 * divs.len() as f64;
    let _ = writeln!(s, r##"<line x1="{}" y1="{ly}" x2="{}" y2="{ly}" stroke="#555" stroke-dasharray="6 4"/>"##, l + pw + 14.0, l + pw + 40.0);
    let _ = writeln!(s, r#"<text x="{}" y="{}">clean ({:.2})</text>"#, l + pw + 46.0, ly + 4.0, rep.clean_reward_mean);
    s.push_str("</svg>\n");
    s
}

/// A short Markdown table of the points (stdout of `racecar ablation`).
pub fn markdown(rep: &AblationReport) -> String {
    let mut its: Vec<u64> = rep.points.iter().map(|p| p.iterations).collect();
    its.sort_unstable();
    its.dedup();
    let mut s = format!(
        "DAPGD ablation on {} ({}): clean reward {:.2} [{:.2}, {:.2}]; mean [95% CI], * = differs from clean (paired Wilcoxon p < 0.05)\n\n| divergence |",
        rep.settings.task, rep.settings.policy, rep.clean_reward.mean, rep.clean_reward.ci_low, rep.clean_reward.ci_high
    );
    for n in &its {
        let _ = write!(s, " N={n} |");
    }
    s.push_str("\n|---|");
    for _ in &its {
        s.push_str("---:|");
    }
    s.push('\n');
    let mut divs: Vec<&str> = Vec::new();
    for p in &rep.points {
        if !divs.contains(&p.divergence.as_str()) {
            divs.push(&p.divergence);
        }
    }
    for d in divs {
        let _ = write!(s, "| {d} |");
        for n in &its {
            match rep.points.iter().find(|p| p.divergence == d && p.iterations == *n) {
                Some(p) => {
                    let sig = if p.reward_vs_clean.is_some_and(|v| v.significant) { "*" } else { "" };
                    let _ = write!(s, " {:.2} [{:.2}, {:.2}]{sig} |", p.reward.mean, p.reward.ci_low, p.reward.ci_high);
                }
                None => s.push_str(" |"),
            }
        }
        s.push('\n');
    }
    s
}
