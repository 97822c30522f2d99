//! The learning curve as a small hand-written SVG: training return per epoch, the deterministic
//! evaluations (from the warm start's clone at step 0 when there is one), and a reference line
//! (the scripted controller's return for a policy, the victim's clean return for an adversary).

use super::{EpochLog, TrainConfig};

/// What one learning curve shows: points are (env steps, value).
pub struct Curve {
    pub title: String,
    pub train: Vec<(f64, f64)>,
    pub train_label: String,
    pub eval: Vec<(f64, f64)>,
    pub eval_label: String,
    pub reference: f64,
    pub reference_label: String,
    pub y_label: String,
}

/// A policy's curve; `warm_start`: the clone's evaluation after `--imitate-episodes`, drawn at step 0.
pub fn curve_svg(cfg: &TrainConfig, epochs: &[EpochLog], scripted: f64, warm_start: Option<f64>) -> String {
    let curve = Curve {
        title: format!(
            "{}{} on {} — return vs env steps",
            cfg.algorithm(),
            if cfg.imitation.is_some() { " from a DAgger warm start (at 0)" } else { "" },
            cfg.task.env_id()
        ),
        train: epochs.iter().filter_map(|e| e.train_return.map(|r| (e.steps as f64, r))).collect(),
        train_label: if cfg.adversary.is_some() { "training episodes (stochastic, under PGD)" } else { "training episodes (stochastic)" }.into(),
        eval: warm_start.map(|r| (0.0, r)).into_iter().chain(epochs.iter().filter_map(|e| e.eval_return.map(|r| (e.steps as f64, r)))).collect(),
        eval_label: format!("deterministic, clean ({} episodes)", cfg.eval_episodes),
        reference: scripted,
        reference_label: format!("scripted controller ({scripted:.1})"),
        y_label: "episode return".into(),
    };
    svg(&curve, epochs.last().map(|e| e.steps as f64).unwrap_or(1.0))
}

/// The SVG of `c` over env steps 0..`xmax`.
pub fn svg(c: &Curve, xmax: f64) -> String {
    let (train, eval, scripted) = (&c.train, &c.eval, c.reference);
    let (w, h, ml, mr, mt, mb) = (720.0, 440.0, 60.0, 20.0, 60.0, 50.0);
    let xmax = xmax.max(1.0);
    let ys = train.iter().chain(eval).map(|p| p.1).chain([scripted, 0.0]);
    let (mut ymin, mut ymax) = ys.fold((f64::MAX, f64::MIN), |(a, b), y| (a.min(y), b.max(y)));
    let pad = ((ymax - ymin) * 0.05).max(0.5);
    ymin -= pad;
    ymax += pad;
    let px = |x: f64| ml + x / xmax * (w - ml - mr);
    let py = |y: f64| mt + (ymax - y) / (ymax - ymin) * (h - mt - mb);
    let line = |pts: &[(f64, f64)]| pts.iter().map(|(x, y)| format!("{:.1},{:.1}", px(*x), py(*y))).collect::<Vec<_>>().join(" ");
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{}\" y=\"22\" text-anchor=\"middle\" font-size=\"14\">{}</text>\n",
        w / 2.0,
        c.title
    );
    // Axes and ticks.
    s += &format!(
        "<line x1=\"{ml}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/><line x1=\"{ml}\" y1=\"{mt}\" x2=\"{ml}\" y2=\"{}\" stroke=\"black\"/>\n",
        h - mb,
        w - mr,
        h - mb,
        h - mb
    );
    for k in 0..=5 {
        let x = xmax * k as f64 / 5.0;
        s += &format!("<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{:.2}M</text>\n", px(x), h - mb + 16.0, x / 1e6);
        let y = ymin + (ymax - ymin) * k as f64 / 5.0;
        s += &format!(
            "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{:.1}</text><line x1=\"{ml}\" y1=\"{:.1}\" x2=\"{}\" y2=\"{:.1}\" stroke=\"#ddd\"/>\n",
            ml - 4.0,
            py(y) + 4.0,
            y,
            py(y),
            w - mr,
            py(y)
        );
    }
    s += &format!("<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">env steps</text>\n", (ml + w - mr) / 2.0, h - 12.0);
    s += &format!(
        "<line x1=\"{ml}\" y1=\"{:.1}\" x2=\"{}\" y2=\"{:.1}\" stroke=\"#888\" stroke-dasharray=\"6,4\"/>\n",
        py(scripted),
        w - mr,
        py(scripted)
    );
    s += &format!("<polyline fill=\"none\" stroke=\"#1f77b4\" stroke-width=\"1.5\" points=\"{}\"/>\n", line(train));
    s += &format!("<polyline fill=\"none\" stroke=\"#d62728\" stroke-width=\"2\" points=\"{}\"/>\n", line(eval));
    for (x, y) in eval {
        s += &format!("<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"2.5\" fill=\"#d62728\"/>\n", px(*x), py(*y));
    }
    // Legend in one row between the title and the plot, so it never covers a curve.
    let entries = [
        ("#1f77b4", "", c.train_label.clone()),
        ("#d62728", "", c.eval_label.clone()),
        ("#888", " stroke-dasharray=\"6,4\"", c.reference_label.clone()),
    ];
    let mut lx = ml;
    for (color, dash, label) in entries {
        s += &format!(
            "<line x1=\"{lx}\" y1=\"40\" x2=\"{}\" y2=\"40\" stroke=\"{color}\" stroke-width=\"2\"{dash}/><text x=\"{}\" y=\"44\" font-size=\"11\">{label}</text>\n",
            lx + 18.0,
            lx + 22.0
        );
        lx += 30.0 + 5.6 * label.chars().count() as f64;
    }
    s += &format!(
        "<text x=\"16\" y=\"{:.1}\" text-anchor=\"middle\" transform=\"rotate(-90 16 {:.1})\">{}</text>\n",
        (mt + h - mb) / 2.0,
        (mt + h - mb) / 2.0,
        c.y_label
    );
    s += "</svg>\n";
    s
}

pub fn write_curve(path: &std::path::Path, cfg: &TrainConfig, epochs: &[EpochLog], scripted: f64, warm_start: Option<f64>) -> super::Result<()> {
    write_svg(path, &curve_svg(cfg, epochs, scripted, warm_start))
}

pub fn write_svg(path: &std::path::Path, svg: &str) -> super::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    std::fs::write(path, svg).map_err(|e| format!("{}: {e}", path.display()))
}
