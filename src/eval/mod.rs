//! Replay a trace causally through the engine and score every method against truth
//! (`docs/TRACE_FORMAT.md`, "Scoring"); channel calibration and noise analysis of traces.
//!
//! `evaluate` is a loop over the engine's streaming API ([`replay`]), one engine per method, the
//! methods in parallel across cores (`std::thread::scope`), each deterministic. Submodules:
//! [`replay`] (input stream and the fix-time rule), [`truth`] (interpolated truth), [`score`]
//! (errors, quantiles, availability, NEES; sorted by `radix`), [`report`] (JSON, table, CSV),
//! [`figures`] (SVG),
//! [`calibration`] (P0/γ per node, docs/METHOD.md eq. 4–5), [`noise`] (Allan analysis, eq. 6–11) and
//! [`nodes_file`] (a `nodes.csv` on its own, for `--nodes FILE`).

pub(crate) mod calibration;
pub(crate) mod figures;
pub mod nodes_file;
pub(crate) mod noise;
mod radix;
pub mod replay;
pub mod report;
pub mod score;
mod svg;
pub(crate) mod truth;

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use thiserror::Error;

use crate::engine::schedule::ScheduleConfig;
use crate::engine::{EngineConfig, EngineError, Fix, MethodKind, RangeEstimate};
use crate::estimation::NumError;
use crate::trace::{Trace, TraceError};
pub use replay::{InputStream, Recorder, ReplayStats, input_stream, replay};
pub use score::{ErrorStats, Scorer, Scores};
pub use truth::TruthTable;

/// Errors of the evaluation layer.
#[derive(Debug, Error)]
pub enum EvalError {
    #[error(transparent)]
    Trace(#[from] TraceError),
    #[error("engine: {0}")]
    Engine(#[from] EngineError),
    #[error("bad trace: {0}")]
    BadTrace(String),
    #[error("{0}")]
    Option(String),
    #[error("{file}:{line}:{col} ({column}): {problem}")]
    NodesFile { file: String, line: u64, col: usize, column: String, problem: String },
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{0}")]
    Num(#[from] NumError),
}

impl EvalError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        EvalError::Io { path: path.display().to_string(), source }
    }
}

/// What to evaluate and how.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Methods to run (each gets its own engine); default all.
    pub methods: Vec<MethodKind>,
    /// Engine configuration; its `method` is replaced by each method in turn.
    pub engine: EngineConfig,
    /// Truth is pushed as GPS for the first N s, and scoring starts after them.
    pub calibrate_seconds: f64,
    /// The scheduler's settings (fix grid rate, ...), see [`replay`]'s fix-time rule.
    pub schedule: ScheduleConfig,
    /// Keep every range estimate and fix (for `--out`).
    pub record: bool,
    /// Worker threads (default: the available cores, at most one per method).
    pub threads: Option<usize>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            methods: MethodKind::ALL.to_vec(),
            engine: EngineConfig::default(),
            calibrate_seconds: 0.0,
            schedule: ScheduleConfig::default(),
            record: false,
            threads: None,
        }
    }
}

/// The outcome of one method.
#[derive(Debug, Clone)]
pub struct MethodResult {
    pub method: MethodKind,
    pub scores: Scores,
    pub stats: ReplayStats,
    /// Reports pushed per second of this method's replay wall time.
    pub reports_per_s: f64,
    /// Every range estimate and successful fix, when `record` was set.
    pub ranges: Vec<RangeEstimate>,
    pub fixes: Vec<Fix>,
}

/// The outcome of `evaluate` on one trace.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The trace folder as given.
    pub trace: String,
    pub t_start: f64,
    pub calibrate_until: f64,
    pub fix_rate_hz: f64,
    pub fix_times: crate::engine::schedule::FixTimes,
    /// In the order of `EvalOptions::methods`.
    pub methods: Vec<MethodResult>,
}

/// Evaluate `trace`: build its input stream, then [`evaluate_stream`].
pub fn evaluate(trace: &Trace, opts: &EvalOptions, progress: &(dyn Fn(u64) + Sync)) -> Result<Evaluation, EvalError> {
    let stream = input_stream(trace, opts.calibrate_seconds)?;
    evaluate_stream(trace, &stream, opts, progress)
}

/// Replay the prepared `stream` of `trace` through every method of `opts`, in parallel, and
/// score each. `progress(n)` receives input counts (summed over methods).
pub fn evaluate_stream(
    trace: &Trace,
    stream: &InputStream,
    opts: &EvalOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Evaluation, EvalError> {
    if opts.methods.is_empty() {
        return Err(EvalError::Option("no methods to evaluate".into()));
    }
    let truth = TruthTable::new(trace);
    if !truth.has_truth() {
        return Err(no_truth(trace, "evaluate scores every method against the true positions"));
    }
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let threads = opts.threads.unwrap_or(cores).clamp(1, opts.methods.len());
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<MethodResult, EvalError>>>> =
        Mutex::new((0..opts.methods.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&method) = opts.methods.get(i) else { break };
                    let r = run_method(trace, stream, &truth, opts, method, progress);
                    if let Ok(mut v) = results.lock() {
                        v[i] = Some(r);
                    }
                }
            });
        }
    });
    let results = results.into_inner().map_err(|_| EvalError::Option("a method's worker panicked".into()))?;
    let mut methods = Vec::with_capacity(results.len());
    for (r, m) in results.into_iter().zip(&opts.methods) {
        match r {
            Some(r) => methods.push(r?),
            None => return Err(EvalError::Option(format!("method {m} did not run (its worker panicked)"))),
        }
    }
    Ok(Evaluation {
        trace: trace.dir.display().to_string(),
        t_start: stream.t_start,
        calibrate_until: stream.calibrate_until,
        fix_rate_hz: opts.schedule.fix_rate_hz,
        fix_times: opts.schedule.fix_times,
        methods,
    })
}

fn run_method(
    trace: &Trace,
    stream: &InputStream,
    truth: &TruthTable,
    opts: &EvalOptions,
    method: MethodKind,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<MethodResult, EvalError> {
    let config = EngineConfig { method, ..opts.engine.clone() };
    let mut scorer = Scorer::new(truth, trace.uavs.len(), stream.calibrate_until, opts.record);
    // Upper bounds: one range per report; one fix per UAV and grid time (when the rate is sane).
    let grid = ((stream.t_end - stream.calibrate_until).max(0.0) * opts.schedule.fix_rate_hz).min(1e8) as usize + 1;
    scorer.reserve(stream.reports, grid.saturating_mul(trace.uavs.len()).min(stream.inputs.len()));
    let stats = replay(trace, stream, &config, &opts.schedule, &mut scorer, progress)?;
    let (scores, ranges, fixes) = scorer.finish();
    let reports_per_s = if stats.wall_s > 0.0 { stats.reports as f64 / stats.wall_s } else { 0.0 };
    Ok(MethodResult { method, scores, stats, reports_per_s, ranges, fixes })
}

/// The error for a trace without true positions: whether `truth.csv` is missing or empty, and
/// why the command needed it (`need`).
pub(crate) fn no_truth(trace: &Trace, need: &str) -> EvalError {
    let file = trace.dir.join("truth.csv");
    let what = if file.exists() { "has no rows" } else { "is missing" };
    EvalError::BadTrace(format!("{}: {what}: {need} (docs/TRACE_FORMAT.md, truth.csv)", file.display()))
}
