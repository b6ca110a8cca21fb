//! The replay: a [`Trace`] turned into the time-ordered stream of [`Input`]s the server would have
//! received, pushed through one [`Engine`] with fixes requested on a fixed time grid.
//!
//! # Stream order
//! All rows of `node_track.csv` (→ [`Input::NodePos`]), `imu.csv` (→ [`Input::Imu`]), the truth
//! rows with `t < t_start + calibrate_seconds` (→ [`Input::Gps`]: GPS worked, then failed), the
//! rows of `gps.csv` (→ [`Input::Gps`], as the server received them) and
//! `rssi.csv` (→ [`Input::Rssi`]) are merged by time with a stable sort. Ties at equal time go
//! node positions first, then IMU, then GPS, then RSSI, and within one kind by row order.
//! `t_start` is the earliest time of any row in those four files.
//!
//! # Fix-time rule
//! The stream is one ordered source of the engine's scheduler (`crate::engine::schedule`), which
//! applies it and requests the fixes: for every UAV of the trace (in UAV index order) at the grid
//! times `g_k = k / fix_rate_hz` (k an integer, `g_k ≥ t_start`), each once the stream passes
//! `g_k` — after every input with `t ≤ g_k` and before the first input with `t > g_k` — and the
//! remaining grid times `≤ t_end` after the last input. So a fix at `g` sees exactly the data
//! with `t ≤ g` — causal — and the live server, which runs the same scheduler, reproduces them.
//! With `FixTimes::Broadcast` the scheduler also requests each UAV's fixes at its broadcasts, by
//! the same rule (`crate::engine::schedule`, "Fix times").

use std::time::Instant;

use nalgebra::Vector3;

use super::EvalError;
use crate::engine::schedule::{ScheduleConfig, ScheduleSink, Scheduler, Source};
use crate::engine::{Engine, EngineConfig, EngineError, Fix, Input, NoFix, RangeEstimate, UavIx};
use crate::trace::Trace;

/// How many inputs pass between two progress callbacks.
pub const PROGRESS_EVERY: usize = 1 << 16;

/// The merged, time-ordered input stream of a trace.
#[derive(Debug, Clone)]
pub struct InputStream {
    pub inputs: Vec<Input>,
    /// Earliest row time (s).
    pub t_start: f64,
    /// Time of the last input (s).
    pub t_end: f64,
    /// `t_start + calibrate_seconds`: truth before it was pushed as GPS, scoring starts at it.
    pub calibrate_until: f64,
    /// Number of RSSI reports in the stream.
    pub reports: usize,
}

/// Build the stream of `trace` (see the module documentation for the order).
pub fn input_stream(trace: &Trace, calibrate_seconds: f64) -> Result<InputStream, EvalError> {
    if !(calibrate_seconds.is_finite() && calibrate_seconds >= 0.0) {
        return Err(EvalError::Option(format!(
            "calibrate-seconds must be a finite number ≥ 0, not {calibrate_seconds}"
        )));
    }
    let (n_nodes, n_uavs) = (trace.nodes.len() as u32, trace.uavs.len() as u32);
    let bad = |file: &str, k: usize, what: &str| EvalError::BadTrace(format!("{file} row {k}: {what}"));
    let check_t =
        |file: &str, k: usize, t: f64| if t.is_finite() { Ok(()) } else { Err(bad(file, k, "time is not finite")) };

    let mut t_start = f64::INFINITY;
    for t in trace.rssi.iter().map(|r| r.t).chain(trace.imu.iter().map(|r| r.t)) {
        t_start = t_start.min(t);
    }
    for r in trace.node_track.iter().chain(&trace.truth).chain(&trace.gps) {
        t_start = t_start.min(r.t);
    }
    if !t_start.is_finite() {
        return Err(EvalError::BadTrace("the trace has no rows with a finite time".into()));
    }
    let calibrate_until = t_start + calibrate_seconds;

    let mut inputs = Vec::with_capacity(trace.node_track.len() + trace.imu.len() + trace.rssi.len());
    for (k, r) in trace.node_track.iter().enumerate() {
        check_t("node_track", k, r.t)?;
        if r.id >= n_nodes {
            return Err(bad("node_track", k, "unknown node index"));
        }
        inputs.push(Input::NodePos { t: r.t, node: r.id, pos: Vector3::from(r.pos) });
    }
    for (k, r) in trace.imu.iter().enumerate() {
        check_t("imu", k, r.t)?;
        if r.uav >= n_uavs {
            return Err(bad("imu", k, "unknown UAV index"));
        }
        inputs.push(Input::Imu { t: r.t, uav: r.uav, vel: Vector3::from(r.vel), alt: r.alt });
    }
    for (k, r) in trace.truth.iter().enumerate() {
        check_t("truth", k, r.t)?;
        if r.id >= n_uavs {
            return Err(bad("truth", k, "unknown UAV index"));
        }
        if r.t < calibrate_until {
            inputs.push(Input::Gps { t: r.t, uav: r.id, pos: Vector3::from(r.pos) });
        }
    }
    for (k, r) in trace.gps.iter().enumerate() {
        check_t("gps", k, r.t)?;
        if r.id >= n_uavs {
            return Err(bad("gps", k, "unknown UAV index"));
        }
        inputs.push(Input::Gps { t: r.t, uav: r.id, pos: Vector3::from(r.pos) });
    }
    for (k, r) in trace.rssi.iter().enumerate() {
        check_t("rssi", k, r.t)?;
        if r.uav >= n_uavs || r.node >= n_nodes {
            return Err(bad("rssi", k, "unknown UAV or node index"));
        }
        inputs.push(Input::Rssi { t: r.t, uav: r.uav, node: r.node, rssi_dbm: r.rssi_dbm });
    }
    // Stable: equal times keep the kind order of the pushes above, then row order.
    inputs.sort_by(|a, b| a.t().total_cmp(&b.t()));
    let t_end = inputs.last().map_or(t_start, Input::t);
    Ok(InputStream { inputs, t_start, t_end, calibrate_until, reports: trace.rssi.len() })
}

/// Counters of one replay.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ReplayStats {
    pub inputs: usize,
    pub reports: usize,
    pub range_estimates: usize,
    pub fix_requests: usize,
    /// Wall time of the replay loop (s), engine construction included, stream building not.
    pub wall_s: f64,
}

/// Replay `stream` (built from `trace`) through one fresh engine with `config`, requesting fixes
/// by the fix-time rule of `schedule`. `progress(n)` is called with the number of
/// inputs pushed since its last call. Deterministic: the same inputs give the same outputs.
pub fn replay(
    trace: &Trace,
    stream: &InputStream,
    config: &EngineConfig,
    schedule: &ScheduleConfig,
    sink: &mut dyn ScheduleSink,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<ReplayStats, EvalError> {
    let started = Instant::now();
    schedule.validate().map_err(EvalError::Option)?;
    let mut engine = Engine::new(config.clone(), &trace.nodes)?;
    for (k, name) in trace.uavs.iter().enumerate() {
        if engine.uav_ix(name) as usize != k {
            return Err(EvalError::BadTrace(format!("UAV {name:?} appears twice in the UAV list")));
        }
    }
    let mut sched = Scheduler::new(engine, *schedule);
    for uav in 0..trace.uavs.len() {
        sched.track_uav(uav as UavIx);
    }
    sched.start_grid(stream.t_start);
    let mut sink = Refusals { inner: sink, first: None };
    for (i, input) in stream.inputs.iter().enumerate() {
        let t = input.t();
        sched.offer(*input, Source::Ordered, t);
        sched.advance(t, &mut sink);
        if let Some(e) = sink.first.take() {
            return Err(e.into());
        }
        if (i + 1) % PROGRESS_EVERY == 0 {
            progress(PROGRESS_EVERY as u64);
        }
    }
    sched.flush(&mut sink);
    if let Some(e) = sink.first.take() {
        return Err(e.into());
    }
    sink.inner.finished(sched.engine());
    progress((stream.inputs.len() % PROGRESS_EVERY) as u64);
    let s = sched.stats;
    Ok(ReplayStats {
        inputs: stream.inputs.len(),
        reports: stream.reports,
        range_estimates: s.range_estimates as usize,
        fix_requests: s.fix_requests as usize,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Passes everything on, keeping the first refusal: a replay stops at an input its engine
/// refuses (the stream's indices were checked, so that is a bug worth reporting).
struct Refusals<'a> {
    inner: &'a mut dyn ScheduleSink,
    first: Option<EngineError>,
}

impl ScheduleSink for Refusals<'_> {
    fn range(&mut self, est: &RangeEstimate) {
        self.inner.range(est);
    }
    fn fix(&mut self, t: f64, uav: UavIx, result: &Result<Fix, NoFix>) {
        self.inner.fix(t, uav, result);
    }
    fn refused(&mut self, _input: &Input, error: &EngineError) {
        self.first.get_or_insert_with(|| error.clone());
    }
}

/// A sink that keeps everything (tests, `--out`).
#[derive(Debug, Clone, Default)]
pub struct Recorder {
    pub ranges: Vec<RangeEstimate>,
    /// (grid time, UAV, result) of every fix request.
    pub fixes: Vec<(f64, UavIx, Result<Fix, NoFix>)>,
}

impl ScheduleSink for Recorder {
    fn range(&mut self, est: &RangeEstimate) {
        self.ranges.push(*est);
    }
    fn fix(&mut self, t: f64, uav: UavIx, result: &Result<Fix, NoFix>) {
        self.fixes.push((t, uav, result.clone()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::NodeSpec;
    use crate::trace::{ImuRow, PosRow, RssiRow};

    fn trace() -> Trace {
        Trace {
            nodes: vec![NodeSpec { node: "a".into(), pos: Some([0.0; 3]), p0_dbm: Some(-40.0), gamma: Some(2.0) }],
            uavs: vec!["u".into()],
            rssi: vec![
                RssiRow { t: 0.25, uav: 0, node: 0, rssi_dbm: -60.0 },
                RssiRow { t: 0.1, uav: 0, node: 0, rssi_dbm: -61.0 },
                RssiRow { t: 0.2, uav: 0, node: 0, rssi_dbm: -62.0 },
            ],
            imu: vec![ImuRow { t: 0.2, uav: 0, vel: [0.0; 3], alt: None }],
            truth: vec![PosRow { t: 0.2, id: 0, pos: [1.0, 0.0, 0.0] }, PosRow { t: 5.0, id: 0, pos: [1.0, 0.0, 0.0] }],
            ..Default::default()
        }
    }

    #[test]
    fn stream_is_merged_by_time_with_kind_ties() {
        let s = input_stream(&trace(), 1.0).unwrap();
        let kinds: Vec<(f64, &str)> = s
            .inputs
            .iter()
            .map(|i| {
                let k = match i {
                    Input::Rssi { .. } => "rssi",
                    Input::Imu { .. } => "imu",
                    Input::Gps { .. } => "gps",
                    Input::NodePos { .. } => "node",
                };
                (i.t(), k)
            })
            .collect();
        // The truth row at 5.0 is after calibration and is not an input.
        assert_eq!(kinds, vec![(0.1, "rssi"), (0.2, "imu"), (0.2, "gps"), (0.2, "rssi"), (0.25, "rssi")]);
        assert_eq!(s.t_start, 0.1);
        assert_eq!(s.calibrate_until, 1.1);
        assert_eq!(s.reports, 3);
    }

    #[test]
    fn replay_requests_fixes_on_the_grid() {
        let tr = trace();
        let s = input_stream(&tr, 0.0).unwrap();
        let mut rec = Recorder::default();
        let sc = ScheduleConfig { fix_rate_hz: 10.0, ..ScheduleConfig::default() };
        let stats = replay(&tr, &s, &EngineConfig::default(), &sc, &mut rec, &|_| {}).unwrap();
        assert_eq!(stats.reports, 3);
        // Stream spans 0.1 ..= 5.0 (the last truth row is not an input: 0.25 is the end).
        let times: Vec<f64> = rec.fixes.iter().map(|f| f.0).collect();
        assert_eq!(times, vec![0.1, 0.2]);
    }

    #[test]
    fn bad_indices_are_errors_not_panics() {
        let mut tr = trace();
        tr.rssi[1].node = 7;
        assert!(matches!(input_stream(&tr, 0.0), Err(EvalError::BadTrace(_))));
    }
}
