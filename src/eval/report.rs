//! Output of `evaluate`: the JSON document (shape fixed by issue 3, more fields allowed), the
//! readable table, and the `ranges.csv` / `positions.csv` / SVG files of `--out DIR`.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use crate::estimation::tight::InnovationStats;
use serde_json::{Map, Value, json};

use std::collections::HashMap;

use super::score::{self, ErrorStats};
use super::truth::TruthTable;
use super::{EvalError, Evaluation, figures};
use crate::trace::Trace;

fn stats_json(s: &ErrorStats) -> Map<String, Value> {
    let mut m = Map::new();
    m.insert("p50_m".into(), json!(s.p50_m));
    m.insert("p80_m".into(), json!(s.p80_m));
    m.insert("p95_m".into(), json!(s.p95_m));
    m.insert("rmse_m".into(), json!(s.rmse_m));
    m.insert("n".into(), json!(s.n));
    m
}

/// `{"trace": .., "methods": {"<name>": {"range": {..}, "position": {.., "availability": ..},
/// "reports_per_s": ..}}}` plus extra fields (NEES, reasons for missing fixes, counters).
pub fn to_json(ev: &Evaluation) -> Value {
    let mut methods = Map::new();
    for m in &ev.methods {
        let range = stats_json(&m.scores.range);
        let mut position = stats_json(&m.scores.position);
        position.insert("availability".into(), json!(m.scores.availability));
        position.insert("nees_mean".into(), json!(m.scores.nees_mean));
        position.insert("nees_ci95".into(), json!(m.scores.nees_ci95));
        position.insert("coverage95".into(), json!(m.scores.coverage95));
        position.insert("nees_failed".into(), json!(m.scores.nees_failed));
        methods.insert(
            m.method.name().into(),
            json!({
                "range": range,
                "position": position,
                "reports_per_s": m.reports_per_s,
                "no_fix": m.scores.no_fix,
                "reports": m.stats.reports,
                "fix_requests": m.stats.fix_requests,
                "wall_s": m.stats.wall_s,
                "innovations": m.scores.innovations.map(|i| json!({
                    "pairs": i.pairs,
                    "rho1": i.rho1(),
                    "rho1_white_ci95": i.rho1_white_ci95(),
                    "nis_mean": i.nis_mean(),
                    "rho_lags": crate::estimation::tight::LONG_LAGS.iter().zip(i.rho_long())
                        .map(|(l, r)| (l.to_string(), json!(r))).collect::<Map<String, Value>>(),
                })),
                "channels": if m.method == crate::engine::MethodKind::Tight {
                    Value::Object(m.scores.channels.iter().map(|(node, c)| (node.clone(), json!(c))).collect())
                } else {
                    Value::Null
                },
                "channel_site": if m.method == crate::engine::MethodKind::Tight {
                    json!(m.scores.channel_site)
                } else {
                    Value::Null
                },
            }),
        );
    }
    json!({
        "trace": ev.trace,
        "default_method": crate::engine::EngineConfig::default().method.name(),
        "methods": methods,
        "t_start": ev.t_start,
        "calibrate_until": ev.calibrate_until,
        "fix_rate_hz": ev.fix_rate_hz,
        "fix_times": ev.fix_times.to_string(),
    })
}

fn cell(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

/// A readable table of every method.
pub fn table(ev: &Evaluation) -> String {
    let mut s = String::new();
    let times = match ev.fix_times {
        crate::engine::schedule::FixTimes::Grid => format!("fixes at {} Hz", ev.fix_rate_hz),
        crate::engine::schedule::FixTimes::Broadcast => format!("fixes at broadcasts, grid {} Hz", ev.fix_rate_hz),
    };
    writeln!(s, "trace {}  (scored from t = {:.3} s, {times})", ev.trace, ev.calibrate_until).ok();
    writeln!(
        s,
        "{:<16} {:>7} {:>7} {:>7} {:>7} {:>8} | {:>7} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6} {:>6} | {:>10}",
        "method",
        "rng p50",
        "p80",
        "p95",
        "rmse",
        "n",
        "pos p50",
        "p80",
        "p95",
        "rmse",
        "n",
        "avail",
        "NEES",
        "cov95",
        "reports/s"
    )
    .ok();
    for m in &ev.methods {
        let (r, p) = (&m.scores.range, &m.scores.position);
        writeln!(
            s,
            "{:<16} {:>7} {:>7} {:>7} {:>7} {:>8} | {:>7} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6} {:>6} | {:>10.0}",
            m.method.name(),
            cell(r.p50_m),
            cell(r.p80_m),
            cell(r.p95_m),
            cell(r.rmse_m),
            r.n,
            cell(p.p50_m),
            cell(p.p80_m),
            cell(p.p95_m),
            cell(p.rmse_m),
            p.n,
            m.scores.availability.map_or("-".into(), |a| format!("{:.1}%", 100.0 * a)),
            cell(m.scores.nees_mean),
            cell(m.scores.coverage95),
            m.reports_per_s
        )
        .ok();
    }
    s.push_str("errors in metres; avail = share of truth time with a fix ≤ 1 s old; NEES ≈ 3 and cov95 (share of fixes inside their 95 % ellipsoid) ≈ 0.95 when the covariance is consistent\n");
    for m in &ev.methods {
        if let Some(w) = m.scores.innovations.as_ref().and_then(whiteness_warning) {
            writeln!(s, "warning: {}: {w}", m.method.name()).ok();
        }
    }
    s
}

/// A sentence for the user when the whiteness check fails (see [`InnovationStats`]).
pub fn whiteness_warning(i: &InnovationStats) -> Option<String> {
    let rho = i.rho1_significant()?;
    let ci = i.rho1_white_ci95().unwrap_or(0.0);
    Some(if rho > 0.0 {
        format!(
            "consecutive RSS innovations of a link are correlated (rho1 = {rho:.2}, white: within ±{ci:.2}): \
             slowly varying shadowing is not modelled, so the covariance is likely too small; fit \
             --sigma-phi-db/--tau-s with `swarmloc allan` on a calibration trace that moves like this one"
        )
    } else {
        format!(
            "consecutive RSS innovations of a link are anti-correlated (rho1 = {rho:.2}, white: within ±{ci:.2}): \
             the link biases absorb more than the shadowing there is (--sigma-phi-db too large or --tau-s too long)"
        )
    })
}

fn create(dir: &Path, name: &str) -> Result<std::io::BufWriter<std::fs::File>, EvalError> {
    let p = dir.join(name);
    Ok(std::io::BufWriter::new(std::fs::File::create(&p).map_err(|e| EvalError::io(&p, e))?))
}

/// One output file (or pair of figures) of `evaluate --out`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum OutFile {
    /// ranges.csv: every range estimate, with the true distance and its error.
    Ranges,
    /// positions.csv: every fix with its covariance, the true position, the error and the NEES.
    Positions,
    /// cdf.svg and tracks.svg.
    Figures,
}

impl OutFile {
    pub const ALL: [OutFile; 3] = [OutFile::Ranges, OutFile::Positions, OutFile::Figures];
}

/// What `write_out` writes.
#[derive(Debug, Clone)]
pub struct OutOptions {
    pub files: Vec<OutFile>,
    /// Write every `every`-th row of each link (ranges) and of each UAV (positions); ≥ 1.
    pub every: usize,
}

impl Default for OutOptions {
    fn default() -> Self {
        Self { files: OutFile::ALL.to_vec(), every: 1 }
    }
}

impl OutOptions {
    /// The names of the files it writes.
    pub fn file_names(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        for f in OutFile::ALL.into_iter().filter(|f| self.files.contains(f)) {
            match f {
                OutFile::Ranges => v.push("ranges.csv"),
                OutFile::Positions => v.push("positions.csv"),
                OutFile::Figures => v.extend(["cdf.svg", "tracks.svg"]),
            }
        }
        v
    }

    /// How many CSV rows `write_out` will write for `ev` (for a progress bar).
    pub fn rows(&self, ev: &Evaluation) -> u64 {
        let every = self.every.max(1) as u64;
        let mut n = 0;
        for m in &ev.methods {
            if self.files.contains(&OutFile::Ranges) {
                n += m.ranges.len() as u64 / every;
            }
            if self.files.contains(&OutFile::Positions) {
                n += m.fixes.len() as u64 / every;
            }
        }
        n
    }
}

/// Header of ranges.csv: the estimate, then the truth (blank where the truth does not cover the
/// time), and whether the row is among the scored ones (after `--calibrate-seconds`).
pub const RANGES_HEADER: &str = "t,uav,node,method,d_m,sigma_m,true_d_m,err_m,scored";
/// Header of positions.csv (as for ranges.csv; `nees` blank when the covariance is singular).
pub const POSITIONS_HEADER: &str = "t,uav,method,x,y,z,sxx,syy,szz,sxy,sxz,syz,true_x,true_y,true_z,err_m,nees,scored";

/// A float for a CSV cell: blank when absent or not finite.
fn csv_cell(v: Option<f64>) -> String {
    v.filter(|v| v.is_finite()).map_or_else(String::new, |v| v.to_string())
}

/// Every `every`-th row of each key (a link, or a UAV), and the progress of the rows written
/// (reported in steps of [`Thinning::TICK`], the rest when dropped).
struct Thinning<'a> {
    every: usize,
    seen: HashMap<(u32, u32), usize>,
    unreported: u64,
    progress: &'a dyn Fn(u64),
}

impl<'a> Thinning<'a> {
    const TICK: u64 = 4096;

    fn new(every: usize, progress: &'a dyn Fn(u64)) -> Self {
        Self { every: every.max(1), seen: HashMap::new(), unreported: 0, progress }
    }

    /// Whether this row of `key` is kept (the first, then every `every`-th).
    fn keep(&mut self, key: (u32, u32)) -> bool {
        let k = self.seen.entry(key).or_insert(0);
        *k += 1;
        (*k - 1).is_multiple_of(self.every)
    }

    fn written(&mut self) {
        self.unreported += 1;
        if self.unreported == Self::TICK {
            (self.progress)(Self::TICK);
            self.unreported = 0;
        }
    }
}

impl Drop for Thinning<'_> {
    fn drop(&mut self) {
        (self.progress)(self.unreported);
    }
}

/// Write the files of `opts` (`ranges.csv`, `positions.csv`, `cdf.svg`, `tracks.svg`) into `dir`
/// (created). Needs an evaluation run with `record`. `progress(n)` receives CSV rows written.
pub fn write_out(
    dir: &Path,
    trace: &Trace,
    ev: &Evaluation,
    opts: &OutOptions,
    progress: &dyn Fn(u64),
) -> Result<(), EvalError> {
    std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
    let io = |name: &str| {
        let p = dir.join(name);
        move |e: std::io::Error| EvalError::io(&p, e)
    };
    let uav = |i: u32| trace.uavs.get(i as usize).map_or("?", String::as_str);
    let node = |i: u32| trace.nodes.get(i as usize).map_or("?", |n| n.node.as_str());
    let truth = TruthTable::new(trace);
    let every = opts.every.max(1);

    if opts.files.contains(&OutFile::Ranges) {
        let mut w = create(dir, "ranges.csv")?;
        writeln!(w, "{RANGES_HEADER}").map_err(io("ranges.csv"))?;
        for m in &ev.methods {
            let mut cursor = truth.cursor();
            let mut rows = Thinning::new(every, progress);
            for r in &m.ranges {
                if !rows.keep((r.uav, r.node)) {
                    continue;
                }
                let d = truth.distance_cursor(r.uav, r.node, r.t, &mut cursor);
                let err = d.map(|d| r.d_m - d);
                let scored = u8::from(r.t >= ev.calibrate_until && err.is_some_and(f64::is_finite));
                writeln!(
                    w,
                    "{},{},{},{},{},{},{},{},{scored}",
                    r.t,
                    uav(r.uav),
                    node(r.node),
                    m.method.name(),
                    r.d_m,
                    r.sigma_m,
                    csv_cell(d),
                    csv_cell(err)
                )
                .map_err(io("ranges.csv"))?;
                rows.written();
            }
        }
        w.flush().map_err(io("ranges.csv"))?;
    }

    if opts.files.contains(&OutFile::Positions) {
        let mut w = create(dir, "positions.csv")?;
        writeln!(w, "{POSITIONS_HEADER}").map_err(io("positions.csv"))?;
        for m in &ev.methods {
            let mut cursor = truth.cursor();
            let mut rows = Thinning::new(every, progress);
            for f in &m.fixes {
                if !rows.keep((f.uav, u32::MAX)) {
                    continue;
                }
                let c = f.cov6();
                let tp = truth.uav_at_cursor(f.uav, f.t, &mut cursor);
                let e = tp.map(|p| f.pos - p);
                let nees = e.and_then(|e| score::nees(&e, &f.cov));
                let err = e.map(|e| e.norm());
                let scored = u8::from(f.t >= ev.calibrate_until && err.is_some_and(f64::is_finite));
                writeln!(
                    w,
                    "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{scored}",
                    f.t,
                    uav(f.uav),
                    m.method.name(),
                    f.pos.x,
                    f.pos.y,
                    f.pos.z,
                    c[0],
                    c[1],
                    c[2],
                    c[3],
                    c[4],
                    c[5],
                    csv_cell(tp.map(|p| p.x)),
                    csv_cell(tp.map(|p| p.y)),
                    csv_cell(tp.map(|p| p.z)),
                    csv_cell(err),
                    csv_cell(nees)
                )
                .map_err(io("positions.csv"))?;
                rows.written();
            }
        }
        w.flush().map_err(io("positions.csv"))?;
    }

    if opts.files.contains(&OutFile::Figures) {
        let cdf = dir.join("cdf.svg");
        std::fs::write(&cdf, figures::cdf_svg(ev)).map_err(|e| EvalError::io(&cdf, e))?;
        let tracks = dir.join("tracks.svg");
        std::fs::write(&tracks, figures::tracks_svg(trace, ev, 4)).map_err(|e| EvalError::io(&tracks, e))?;
    }
    Ok(())
}
