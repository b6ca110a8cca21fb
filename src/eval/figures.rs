//! SVG figures: error CDFs of all methods (range and position, like the paper's figures 4–7),
//! tracks against truth in the x–y plane (one panel per method), and the Allan deviation with its
//! χ² intervals and the fitted noise model (docs/METHOD.md eq. 6–11).

use super::noise::{LinkNoise, NoiseAnalysis};
use super::svg::{Axis, PALETTE, Panel, Scale, Series, Style, render};
use super::{Evaluation, TruthTable};
use crate::estimation::allan::fit::model_avar;
use crate::trace::Trace;

/// Most points drawn per CDF curve or track.
const MAX_POINTS: usize = 600;

fn color(i: usize) -> &'static str {
    PALETTE[i % PALETTE.len()]
}

/// Empirical CDF of sorted errors, thinned to at most [`MAX_POINTS`] steps.
fn cdf_points(sorted: &[f64]) -> Vec<(f64, f64)> {
    let n = sorted.len();
    if n == 0 {
        return Vec::new();
    }
    let step = n.div_ceil(MAX_POINTS).max(1);
    let mut v = vec![(0.0, 0.0)];
    let mut i = 0;
    while i < n {
        v.push((sorted[i], (i + 1) as f64 / n as f64));
        i += step;
    }
    v.push((sorted[n - 1], 1.0));
    v
}

fn cdf_panel(title: &str, ev: &Evaluation, pick: impl Fn(&super::MethodResult) -> &Vec<f64>) -> Panel {
    // x up to the largest p95 over methods (×1.5), so the interesting part fills the panel.
    let xmax = ev
        .methods
        .iter()
        .filter_map(|m| super::score::quantile_sorted(pick(m), 0.95))
        .fold(0.0_f64, f64::max)
        .max(1e-3)
        * 1.5;
    // The 80 % line the p80 figures are read at, under the curves and out of the legend.
    let mut series = vec![Series::line(None, "#bbbbbb", 1.0, vec![(0.0, 0.8), (xmax, 0.8)])];
    series.extend(
        ev.methods
            .iter()
            .enumerate()
            .filter(|(_, m)| !pick(m).is_empty())
            .map(|(i, m)| Series::line(Some(m.method.name().into()), color(i), 1.8, cdf_points(pick(m)))),
    );
    Panel {
        title: format!("{title} (grey: 80 %, where p80 is read)"),
        x: Axis { label: "error (m)".into(), min: 0.0, max: xmax, scale: Scale::Linear },
        y: Axis { label: "cumulative probability".into(), min: 0.0, max: 1.0, scale: Scale::Linear },
        series,
    }
}

/// The error CDFs: range (left) and position (right).
pub(crate) fn cdf_svg(ev: &Evaluation) -> String {
    let range = cdf_panel("range error CDF", ev, |m| &m.scores.range_errors);
    let pos = cdf_panel("position error CDF", ev, |m| &m.scores.position_errors);
    render(&[range, pos], 2)
}

/// Split a time-ordered (t, x, y) sequence into runs at gaps longer than `gap` s, thinned.
fn runs(points: &[(f64, f64, f64)], gap: f64) -> Vec<Vec<(f64, f64)>> {
    let step = points.len().div_ceil(MAX_POINTS * 4).max(1);
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut last_t = f64::NEG_INFINITY;
    for p in points.iter().step_by(step) {
        if p.0 - last_t > gap * step as f64 || out.is_empty() {
            out.push(Vec::new());
        }
        if let Some(r) = out.last_mut() {
            r.push((p.1, p.2));
        }
        last_t = p.0;
    }
    out
}

/// Tracks in the x–y plane: truth (grey) and each method's fixes, a panel per method, for at
/// most `max_uavs` UAVs.
pub(crate) fn tracks_svg(trace: &Trace, ev: &Evaluation, max_uavs: usize) -> String {
    let truth = TruthTable::new(trace);
    let n_uavs = trace.uavs.len().min(max_uavs);
    let mut per_uav_truth: Vec<Vec<(f64, f64, f64)>> = vec![Vec::new(); n_uavs];
    for r in &trace.truth {
        if let Some(v) = per_uav_truth.get_mut(r.id as usize) {
            v.push((r.t, r.pos[0], r.pos[1]));
        }
    }
    for v in &mut per_uav_truth {
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    // Common, equal-aspect bounds from truth and node positions.
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    let mut grow = |x: f64, y: f64| {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    };
    for v in &per_uav_truth {
        for p in v {
            grow(p.1, p.2);
        }
    }
    for n in 0..trace.nodes.len() as u32 {
        if let Some(p) = truth.node_at(n, ev.t_start) {
            grow(p.x, p.y);
        }
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let pad = 0.08 * (x1 - x0).max(y1 - y0).max(1.0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    // Plot area is 440 × 300: keep metres per pixel equal on both axes.
    let half_w = ((x1 - x0) / 2.0 + pad).max(((y1 - y0) / 2.0 + pad) * 440.0 / 300.0);
    let half_h = half_w * 300.0 / 440.0;
    let nodes: Vec<(f64, f64)> =
        (0..trace.nodes.len() as u32).filter_map(|n| truth.node_at(n, ev.t_start)).map(|p| (p.x, p.y)).collect();
    let panels: Vec<Panel> = ev
        .methods
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let mut series = Vec::new();
            for (u, v) in per_uav_truth.iter().enumerate() {
                let name = (u == 0).then(|| "truth".to_string());
                series.push(Series {
                    name,
                    color: "#888888".into(),
                    style: Style::Line { width: 1.2 },
                    runs: runs(v, 1.0),
                    bars: Vec::new(),
                });
            }
            for u in 0..n_uavs as u32 {
                let fixes: Vec<(f64, f64, f64)> =
                    m.fixes.iter().filter(|f| f.uav == u).map(|f| (f.t, f.pos.x, f.pos.y)).collect();
                let name = (u == 0).then(|| m.method.name().to_string());
                let gap = 1.5 / ev.fix_rate_hz.max(1e-9);
                series.push(Series {
                    name,
                    color: color(i).into(),
                    style: Style::Line { width: 1.0 },
                    runs: runs(&fixes, gap),
                    bars: Vec::new(),
                });
            }
            series.push(Series {
                name: Some("nodes".into()),
                color: "#000000".into(),
                style: Style::Markers,
                runs: vec![nodes.clone()],
                bars: Vec::new(),
            });
            Panel {
                title: format!("{} (x–y)", m.method.name()),
                x: Axis { label: "x (m)".into(), min: cx - half_w, max: cx + half_w, scale: Scale::Linear },
                y: Axis { label: "y (m)".into(), min: cy - half_h, max: cy + half_h, scale: Scale::Linear },
                series,
            }
        })
        .collect();
    render(&panels, 2)
}

fn allan_series(l: &LinkNoise, col: &str, name: Option<String>, bars: bool) -> Vec<Series> {
    let pts: Vec<(f64, f64)> = l.points.iter().map(|p| (p.tau_s, p.adev())).collect();
    let mut out = vec![Series {
        name,
        color: col.into(),
        style: if bars { Style::Markers } else { Style::Line { width: 0.8 } },
        runs: vec![pts],
        bars: if bars { l.points.iter().map(|p| (p.tau_s, p.lo.sqrt(), p.hi.sqrt())).collect() } else { Vec::new() },
    }];
    if let (true, Ok(f)) = (bars, &l.fit) {
        let (t0, t1) = (l.points.first().map_or(1.0, |p| p.tau_s), l.points.last().map_or(1.0, |p| p.tau_s));
        let curve: Vec<(f64, f64)> = (0..=100)
            .map(|k| {
                let tau = t0 * (t1 / t0).powf(k as f64 / 100.0);
                (tau, model_avar(tau, l.dt_s, f.sigma_v * f.sigma_v, f.sigma_phi * f.sigma_phi, f.tau_s).sqrt())
            })
            .collect();
        out.push(Series::line(
            Some(format!("fit σv={:.2} σφ={:.2} T={:.3}s", f.sigma_v, f.sigma_phi, f.tau_s)),
            "#d62728",
            1.8,
            curve,
        ));
    }
    out
}

/// Allan deviation: pooled with its intervals and fit (left), every link (right).
pub(crate) fn allan_svg(a: &NoiseAnalysis) -> String {
    let all = std::iter::once(&a.pooled).chain(&a.links);
    let (mut t0, mut t1, mut d0, mut d1) = (f64::INFINITY, 0.0_f64, f64::INFINITY, 0.0_f64);
    for l in all {
        for p in &l.points {
            t0 = t0.min(p.tau_s);
            t1 = t1.max(p.tau_s);
            d0 = d0.min(p.lo.sqrt().max(p.adev() / 10.0));
            d1 = d1.max(p.hi.sqrt().min(p.adev() * 10.0));
        }
    }
    if !(t0.is_finite() && d0.is_finite() && t1 > 0.0 && d1 > 0.0) {
        (t0, t1, d0, d1) = (0.1, 10.0, 0.1, 10.0);
    }
    let axes = |title: &str, series: Vec<Series>| Panel {
        title: title.into(),
        x: Axis { label: "τ (s)".into(), min: t0 / 1.3, max: t1 * 1.3, scale: Scale::Log10 },
        y: Axis { label: "Allan deviation (dB)".into(), min: d0 / 1.3, max: d1 * 1.3, scale: Scale::Log10 },
        series,
    };
    let pct = (a.confidence * 100.0).round();
    let pooled = axes(
        &format!("pooled residual, {pct}% χ² intervals"),
        allan_series(&a.pooled, "#1f77b4", Some("pooled".into()), true),
    );
    let mut links = Vec::new();
    for (i, l) in a.links.iter().enumerate() {
        links.extend(allan_series(l, color(i), None, false));
    }
    render(&[pooled, axes(&format!("{} links", a.links.len()), links)], 2)
}
