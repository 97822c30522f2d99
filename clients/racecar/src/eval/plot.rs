//! The evaluation's figures as plain SVG (no plotting dependency): ε-sweep curves with CI bands
//! and reward-drop bars with CI whiskers, drawn like the ablation and learning-curve figures.

use std::fmt::Write;

pub const COLORS: [&str; 10] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];

pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// A "nice" tick step for a range.
pub fn tick_step(span: f64) -> f64 {
    let raw = (span / 6.0).max(1e-9);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    mag * if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    }
}

pub fn trim_num(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

/// One point: x, mean, CI low, CI high.
pub type Point = (f64, f64, f64, f64);

pub struct Series {
    pub name: String,
    pub points: Vec<Point>,
}

/// A horizontal reference line (label, y, dash pattern).
pub struct Reference {
    pub label: String,
    pub y: f64,
    pub dash: &'static str,
}

/// The y range covering every value, padded and rounded to ticks.
fn y_range(values: impl Iterator<Item = f64>) -> (f64, f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !(hi - lo).is_finite() || hi - lo < 1e-9 {
        lo = if lo.is_finite() { lo - 1.0 } else { -1.0 };
        hi = if hi.is_finite() { hi + 1.0 } else { 1.0 };
    }
    let pad = 0.05 * (hi - lo);
    let step = tick_step(hi - lo + 2.0 * pad);
    (((lo - pad) / step).floor() * step, ((hi + pad) / step).ceil() * step, step)
}

struct Frame {
    w: f64,
    h: f64,
    l: f64,
    t: f64,
    pw: f64,
    ph: f64,
    ylo: f64,
    yhi: f64,
}

impl Frame {
    fn sy(&self, y: f64) -> f64 {
        self.t + (self.yhi - y) / (self.yhi - self.ylo) * self.ph
    }
}

/// The canvas, title, plot box, horizontal grid with y ticks, and the y label.
/// `legend`: leave room on the right for a legend.
fn open(s: &mut String, title: &str, ylabel: &str, ylo: f64, yhi: f64, step: f64, legend: bool) -> Frame {
    let (w, h) = (780.0, 460.0);
    let (l, r, t, b) = (70.0, if legend { 210.0 } else { 40.0 }, 50.0, 70.0);
    let f = Frame { w, h, l, t, pw: w - l - r, ph: h - t - b, ylo, yhi };
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = writeln!(s, r#"<text x="{}" y="24" text-anchor="middle" font-size="14">{}</text>"#, l + f.pw / 2.0, esc(title));
    let _ = writeln!(s, r##"<rect x="{l}" y="{t}" width="{}" height="{}" fill="none" stroke="#333"/>"##, f.pw, f.ph);
    let mut y = ylo;
    while y <= yhi + step * 1e-6 {
        let py = f.sy(y);
        let _ = writeln!(s, r##"<line x1="{l}" y1="{py:.1}" x2="{}" y2="{py:.1}" stroke="#ddd"/>"##, l + f.pw);
        let _ = writeln!(s, r#"<text x="{}" y="{:.1}" text-anchor="end">{}</text>"#, l - 6.0, py + 4.0, trim_num(y));
        y += step;
    }
    let _ = writeln!(s, r#"<text transform="translate(18 {}) rotate(-90)" text-anchor="middle">{}</text>"#, t + f.ph / 2.0, esc(ylabel));
    f
}

fn legend(s: &mut String, f: &Frame, i: usize, color: &str, dash: &str, text: &str) {
    let ly = f.t + 14.0 + 20.0 * i as f64;
    let x0 = f.l + f.pw + 14.0;
    let _ = writeln!(s, r#"<line x1="{x0}" y1="{ly}" x2="{}" y2="{ly}" stroke="{color}" stroke-width="2" stroke-dasharray="{dash}"/>"#, x0 + 26.0);
    let _ = writeln!(s, r#"<text x="{}" y="{}">{}</text>"#, x0 + 32.0, ly + 4.0, esc(text));
}

/// Mean curves with shaded CI bands against x (log-scaled when `log_x`), with reference lines.
pub fn line_chart(title: &str, xlabel: &str, ylabel: &str, log_x: bool, series: &[Series], refs: &[Reference]) -> String {
    let mut xs: Vec<f64> = series.iter().flat_map(|s| s.points.iter().map(|p| p.0)).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let tx = |x: f64| if log_x { x.max(1e-12).ln() } else { x };
    let (x0, x1) = match (xs.first(), xs.last()) {
        (Some(a), Some(b)) if tx(*b) > tx(*a) => (tx(*a), tx(*b)),
        (Some(a), _) => (tx(*a) - 1.0, tx(*a) + 1.0),
        _ => (0.0, 1.0),
    };
    let values = series.iter().flat_map(|s| s.points.iter().flat_map(|p| [p.2, p.3])).chain(refs.iter().map(|r| r.y));
    let (ylo, yhi, step) = y_range(values);
    let mut s = String::new();
    let f = open(&mut s, title, ylabel, ylo, yhi, step, true);
    let sx = |x: f64| f.l + (tx(x) - x0) / (x1 - x0) * f.pw;
    for &x in &xs {
        let px = sx(x);
        let _ = writeln!(s, r##"<line x1="{px:.1}" y1="{}" x2="{px:.1}" y2="{}" stroke="#eee"/>"##, f.t, f.t + f.ph);
        let _ = writeln!(s, r#"<text x="{px:.1}" y="{}" text-anchor="middle">{}</text>"#, f.t + f.ph + 18.0, trim_num(x));
    }
    let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#, f.l + f.pw / 2.0, f.h - 24.0, esc(xlabel));
    for (i, r) in refs.iter().enumerate() {
        let y = f.sy(r.y);
        let _ = writeln!(s, r##"<line x1="{}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#555" stroke-dasharray="{}"/>"##, f.l, f.l + f.pw, r.dash);
        legend(&mut s, &f, series.len() + i, "#555", r.dash, &r.label);
    }
    for (i, se) in series.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        let mut pts = se.points.clone();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let upper: Vec<String> = pts.iter().map(|p| format!("{:.1},{:.1}", sx(p.0), f.sy(p.3))).collect();
        let lower: Vec<String> = pts.iter().rev().map(|p| format!("{:.1},{:.1}", sx(p.0), f.sy(p.2))).collect();
        let _ = writeln!(s, r#"<polygon points="{} {}" fill="{c}" fill-opacity="0.12" stroke="none"/>"#, upper.join(" "), lower.join(" "));
        let line: Vec<String> = pts.iter().map(|p| format!("{:.1},{:.1}", sx(p.0), f.sy(p.1))).collect();
        let _ = writeln!(s, r#"<polyline points="{}" fill="none" stroke="{c}" stroke-width="2"/>"#, line.join(" "));
        for p in &pts {
            let _ = writeln!(
                s,
                r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{c}"><title>{} at {}: {:.3} [{:.3}, {:.3}]</title></circle>"#,
                sx(p.0),
                f.sy(p.1),
                esc(&se.name),
                trim_num(p.0),
                p.1,
                p.2,
                p.3
            );
        }
        legend(&mut s, &f, i, c, "none", &se.name);
    }
    s.push_str("</svg>\n");
    s
}

/// One bar per label (value with CI whiskers), e.g. the change of the return vs clean in %.
pub fn bar_chart(title: &str, ylabel: &str, bars: &[(String, f64, f64, f64)]) -> String {
    let values = bars.iter().flat_map(|b| [b.2, b.3, 0.0]);
    let (ylo, yhi, step) = y_range(values);
    let mut s = String::new();
    let f = open(&mut s, title, ylabel, ylo, yhi, step, false);
    let n = bars.len().max(1) as f64;
    let slot = f.pw / n;
    let zero = f.sy(0.0);
    let _ = writeln!(s, r##"<line x1="{}" y1="{zero:.1}" x2="{}" y2="{zero:.1}" stroke="#333"/>"##, f.l, f.l + f.pw);
    for (i, (label, v, lo, hi)) in bars.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        let cx = f.l + slot * (i as f64 + 0.5);
        let (top, bottom) = if *v >= 0.0 { (f.sy(*v), zero) } else { (zero, f.sy(*v)) };
        let _ = writeln!(
            s,
            r#"<rect x="{:.1}" y="{top:.1}" width="{:.1}" height="{:.1}" fill="{c}" fill-opacity="0.75"><title>{}: {:.2} [{:.2}, {:.2}]</title></rect>"#,
            cx - slot * 0.3,
            slot * 0.6,
            (bottom - top).max(0.5),
            esc(label),
            v,
            lo,
            hi
        );
        let (y0, y1) = (f.sy(*lo), f.sy(*hi));
        let _ = writeln!(s, r##"<line x1="{cx:.1}" y1="{y0:.1}" x2="{cx:.1}" y2="{y1:.1}" stroke="#222" stroke-width="1.5"/>"##);
        for y in [y0, y1] {
            let _ = writeln!(s, r##"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#222" stroke-width="1.5"/>"##, cx - 5.0, cx + 5.0);
        }
        let _ = writeln!(s, r#"<text transform="translate({cx:.1} {}) rotate(35)" text-anchor="start">{}</text>"#, f.t + f.ph + 14.0, esc(label));
    }
    let _ = f.w;
    s.push_str("</svg>\n");
    s
}
