//! A minimal SVG plotter written by hand (no plotting crate): panels with linear or log axes,
//! "nice" ticks, polylines, markers with error bars, and a legend.

use std::fmt::Write as _;

pub(crate) const PALETTE: [&str; 8] =
    ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"];

const W: f64 = 520.0;
const H: f64 = 380.0;
const ML: f64 = 64.0;
const MR: f64 = 16.0;
const MT: f64 = 32.0;
const MB: f64 = 48.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Scale {
    Linear,
    Log10,
}

#[derive(Debug, Clone)]
pub(crate) struct Axis {
    pub label: String,
    pub min: f64,
    pub max: f64,
    pub scale: Scale,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Style {
    Line { width: f64 },
    Markers,
}

#[derive(Debug, Clone)]
pub(crate) struct Series {
    /// Legend entry (`None`: not listed).
    pub name: Option<String>,
    pub color: String,
    pub style: Style,
    /// Polylines (each a run of points drawn connected).
    pub runs: Vec<Vec<(f64, f64)>>,
    /// Error bars (x, lo, hi).
    pub bars: Vec<(f64, f64, f64)>,
}

impl Series {
    pub(super) fn line(name: Option<String>, color: &str, width: f64, points: Vec<(f64, f64)>) -> Self {
        Series { name, color: color.into(), style: Style::Line { width }, runs: vec![points], bars: Vec::new() }
    }
}

#[derive(Debug, Clone)]
pub(crate) struct Panel {
    pub title: String,
    pub x: Axis,
    pub y: Axis,
    pub series: Vec<Series>,
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn fwd(a: &Axis, v: f64) -> f64 {
    match a.scale {
        Scale::Linear => v,
        Scale::Log10 => v.max(1e-300).log10(),
    }
}

/// Ticks of an axis: multiples of 1, 2 or 5 × 10^k (linear), or decades (log).
pub(crate) fn ticks(a: &Axis) -> Vec<f64> {
    let (lo, hi) = (a.min.min(a.max), a.max.max(a.min));
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    match a.scale {
        Scale::Linear => {
            let raw = (hi - lo) / 6.0;
            let mag = 10f64.powf(raw.log10().floor());
            let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
            let first = (lo / step).ceil() as i64;
            let last = (hi / step).floor() as i64;
            (first..=last).map(|k| k as f64 * step).collect()
        }
        Scale::Log10 => {
            let (a0, a1) = (lo.log10().ceil() as i32, hi.log10().floor() as i32);
            let mut t: Vec<f64> = (a0..=a1).map(|e| 10f64.powi(e)).collect();
            if t.len() < 3 {
                for e in (a0 - 1)..=a1 {
                    for m in [2.0, 5.0] {
                        let v = m * 10f64.powi(e);
                        if v >= lo && v <= hi {
                            t.push(v);
                        }
                    }
                }
                t.sort_by(f64::total_cmp);
            }
            t
        }
    }
}

fn tick_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        return format!("{v:.0e}");
    }
    let s = format!("{v:.4}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// Render panels in a grid of `cols` columns as one SVG document.
pub(crate) fn render(panels: &[Panel], cols: usize) -> String {
    let cols = cols.max(1).min(panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let mut s = String::new();
    let (tw, th) = (W * cols as f64, H * rows as f64);
    writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{tw}" height="{th}" viewBox="0 0 {tw} {th}" font-family="sans-serif" font-size="12">"#
    )
    .ok();
    writeln!(s, r#"<rect width="{tw}" height="{th}" fill="white"/>"#).ok();
    for (i, p) in panels.iter().enumerate() {
        let (ox, oy) = ((i % cols) as f64 * W, (i / cols) as f64 * H);
        panel(&mut s, p, ox, oy);
    }
    s.push_str("</svg>\n");
    s
}

fn panel(s: &mut String, p: &Panel, ox: f64, oy: f64) {
    let (x0, x1) = (fwd(&p.x, p.x.min), fwd(&p.x, p.x.max));
    let (y0, y1) = (fwd(&p.y, p.y.min), fwd(&p.y, p.y.max));
    let (pw, ph) = (W - ML - MR, H - MT - MB);
    let sx = |v: f64| ox + ML + (fwd(&p.x, v) - x0) / (x1 - x0).max(1e-300) * pw;
    let sy = |v: f64| oy + MT + ph - (fwd(&p.y, v) - y0) / (y1 - y0).max(1e-300) * ph;
    let clip = format!("clip{}_{}", ox as i64, oy as i64);
    writeln!(
        s,
        r#"<defs><clipPath id="{clip}"><rect x="{}" y="{}" width="{pw}" height="{ph}"/></clipPath></defs>"#,
        ox + ML,
        oy + MT
    )
    .ok();
    writeln!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle" font-size="14">{}</text>"#,
        ox + W / 2.0,
        oy + 20.0,
        esc(&p.title)
    )
    .ok();
    // Grid and ticks.
    for t in ticks(&p.x) {
        let x = sx(t);
        writeln!(
            s,
            r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="#e0e0e0"/>"##,
            oy + MT,
            oy + MT + ph
        )
        .ok();
        writeln!(s, r#"<text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"#, oy + MT + ph + 16.0, tick_label(t))
            .ok();
    }
    for t in ticks(&p.y) {
        let y = sy(t);
        writeln!(
            s,
            r##"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#e0e0e0"/>"##,
            ox + ML,
            ox + ML + pw
        )
        .ok();
        writeln!(s, r#"<text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#, ox + ML - 6.0, y + 4.0, tick_label(t))
            .ok();
    }
    writeln!(s, r#"<rect x="{}" y="{}" width="{pw}" height="{ph}" fill="none" stroke="black"/>"#, ox + ML, oy + MT)
        .ok();
    writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
        ox + ML + pw / 2.0,
        oy + H - 10.0,
        esc(&p.x.label)
    )
    .ok();
    let (lx, ly) = (ox + 16.0, oy + MT + ph / 2.0);
    writeln!(
        s,
        r#"<text x="{lx:.1}" y="{ly:.1}" text-anchor="middle" transform="rotate(-90 {lx:.1} {ly:.1})">{}</text>"#,
        esc(&p.y.label)
    )
    .ok();
    // Data.
    writeln!(s, r#"<g clip-path="url(#{clip})">"#).ok();
    for se in &p.series {
        for run in &se.runs {
            let pts: Vec<String> = run
                .iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .map(|&(x, y)| format!("{:.1},{:.1}", sx(x), sy(y)))
                .collect();
            match se.style {
                Style::Line { width } if pts.len() >= 2 => {
                    writeln!(
                        s,
                        r#"<polyline fill="none" stroke="{}" stroke-width="{width}" points="{}"/>"#,
                        se.color,
                        pts.join(" ")
                    )
                    .ok();
                }
                _ => {
                    for p in pts {
                        let (x, y) = p.split_once(',').unwrap_or(("0", "0"));
                        writeln!(s, r#"<circle cx="{x}" cy="{y}" r="3" fill="{}"/>"#, se.color).ok();
                    }
                }
            }
        }
        for &(x, lo, hi) in &se.bars {
            if x.is_finite() && lo.is_finite() && hi.is_finite() {
                let (px, plo, phi) = (sx(x), sy(lo.max(p.y.min.min(p.y.max))), sy(hi));
                writeln!(s, r#"<line x1="{px:.1}" y1="{plo:.1}" x2="{px:.1}" y2="{phi:.1}" stroke="{}"/>"#, se.color)
                    .ok();
            }
        }
    }
    s.push_str("</g>\n");
    // Legend in the corner of the plot area that covers the fewest data points.
    let named: Vec<&Series> = p.series.iter().filter(|x| x.name.is_some()).collect();
    if !named.is_empty() {
        // Width from the longest entry (about 6.6 px per character at font-size 12).
        let chars = named.iter().map(|x| x.name.as_deref().map_or(0, |n| n.chars().count())).max().unwrap_or(0);
        let lw = (6.6 * chars as f64 + 40.0).clamp(80.0, pw - 8.0);
        let lh = 16.0 * named.len() as f64 + 6.0;
        let corners = [
            (ox + ML + pw - lw, oy + MT + 10.0),
            (ox + ML + 12.0, oy + MT + 10.0),
            (ox + ML + pw - lw, oy + MT + ph - lh - 4.0),
            (ox + ML + 12.0, oy + MT + ph - lh - 4.0),
        ];
        let covered = |&(cx, cy): &(f64, f64)| {
            let inside = |x: f64, y: f64| x >= cx - 6.0 && x <= cx - 6.0 + lw && y >= cy - 6.0 && y <= cy - 6.0 + lh;
            let points = p.series.iter().flat_map(|se| se.runs.iter().flatten());
            points.filter(|&&(x, y)| x.is_finite() && y.is_finite() && inside(sx(x), sy(y))).count()
        };
        let (lx, mut ly) = corners.iter().copied().min_by_key(covered).unwrap_or(corners[0]);
        writeln!(s, r##"<rect x="{:.1}" y="{:.1}" width="{lw:.1}" height="{lh:.1}" fill="white" fill-opacity="0.85" stroke="#999"/>"##, lx - 6.0, ly - 6.0).ok();
        for se in named {
            // The symbol is the series' own: a line, or a dot for markers.
            match se.style {
                Style::Line { .. } => writeln!(
                    s,
                    r#"<line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="3"/>"#,
                    ly + 4.0,
                    lx + 20.0,
                    ly + 4.0,
                    se.color
                ),
                _ => writeln!(s, r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{}"/>"#, lx + 10.0, ly + 4.0, se.color),
            }
            .ok();
            writeln!(
                s,
                r#"<text x="{:.1}" y="{:.1}">{}</text>"#,
                lx + 26.0,
                ly + 8.0,
                esc(se.name.as_deref().unwrap_or(""))
            )
            .ok();
            ly += 16.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_linear_and_log_ticks() {
        let a = Axis { label: String::new(), min: 0.0, max: 10.0, scale: Scale::Linear };
        assert_eq!(ticks(&a), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let l = Axis { label: String::new(), min: 0.05, max: 200.0, scale: Scale::Log10 };
        assert_eq!(ticks(&l), vec![0.1, 1.0, 10.0, 100.0]);
    }

    #[test]
    fn renders_a_document_with_escaped_text() {
        let p = Panel {
            title: "a<b".into(),
            x: Axis { label: "x".into(), min: 0.0, max: 1.0, scale: Scale::Linear },
            y: Axis { label: "y".into(), min: 0.0, max: 1.0, scale: Scale::Linear },
            series: vec![Series::line(Some("m".into()), PALETTE[0], 1.5, vec![(0.0, 0.0), (1.0, 1.0)])],
        };
        let s = render(&[p], 1);
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"));
        assert!(s.contains("a&lt;b") && s.contains("<polyline"));
    }
}
