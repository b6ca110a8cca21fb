//! The scheduler: when an input is applied to the [`Engine`] and when a fix is due. The live
//! server and `evaluate` both drive the engine through it, so a replay of an exported trace
//! produces the live fixes.
//!
//! # Sources and watermarks
//! Every input comes from a [`Source`]: a reference node (its RSSI reports and its own
//! positions), a UAV's telemetry link (IMU, GPS), or — for a replay — one totally ordered stream.
//! Each source's stream is assumed to be in time order; its *watermark* is the newest time it
//! has delivered. Inputs are buffered and applied in time order (ties: node positions, IMU, GPS,
//! RSSI, then arrival order) once the *release point*
//!
//! ```text
//! R = max( min over kinds k of  min { w_s : s active, of kind k, w_s ≥ median_k − max_lag_s },
//!          max over kinds of median_k − KIND_LAG_FACTOR × max_lag_s )  − reorder_window_s
//! ```
//!
//! (kinds: the nodes, the UAVs' telemetry links; `median_k` is the median watermark of the
//! active sources of that kind)
//!
//! has passed them (`t < R`), so an input is applied as soon as every source that could still
//! send an earlier one has moved past it — not after a fixed delay. An input that arrives with
//! `t < R` is *late*: the caller has stored it, the engine never sees it (counted).
//!
//! - **Start**: nothing is released in the first [`FIRST_HOLD_S`] of arrival clock, so that the
//!   sources of a starting swarm are known before any is applied. A source that appears later
//!   holds the others from its first delivery on; its inputs behind the release point by then
//!   are late.
//! - **Active**: a source that delivered something within its hold time of arrival clock
//!   (`hold = clamp(HOLD_FACTOR × its mean gap between arrivals, min_hold_s, max_hold_s)`;
//!   [`FIRST_HOLD_S`] until a gap has been seen). A silent source stops holding the others
//!   back after that; when it speaks again it is active again. When no source is active, the
//!   sources heard within `max_hold_s` count (a pause of all traffic is not a silence); when
//!   none is, everything buffered is applied (the idle flush).
//! - **Clock ahead**: a source whose clock runs ahead has a watermark ahead of the others; the
//!   minimum ignores it, so it delays nobody (its own inputs wait for the others, in time order).
//! - **Clock behind**: a source more than `max_lag_s` behind the median of the active sources of
//!   its kind no longer holds the others; its inputs behind `R` are late. Nodes are compared with
//!   nodes and UAV links with UAV links: a thousand UAVs' IMU must not outvote eight nodes, or a
//!   reporting path that runs uniformly seconds behind the telemetry (a slow gateway, a server
//!   behind on its RSSI) would make every report late. A whole kind further than
//!   `KIND_LAG_FACTOR × max_lag_s` behind the other holds no one back either, so that what is
//!   buffered stays bounded.
//!
//! The arrival clock is the caller's: wall-clock seconds in the server, the input's own time in a
//! replay (one [`Source::Ordered`] stream, where nothing is ever late).
//!
//! # Fix times
//! Grid times `g_k = k / fix_rate_hz` (k integer: aligned to the clock). `Engine::fix(uav, g_k)`
//! is requested for every tracked UAV after every input with `t ≤ g_k` and before any with
//! `t > g_k`: once an input with `t > g_k` is applied, or the release point passes `g_k`. So a fix
//! at `g` sees exactly the data with `t ≤ g` — causal. The grid starts at the first applied input
//! or at [`Scheduler::start_grid`]. A UAV is tracked from its first applied input until
//! `uav_silence_s` without one (so an idle UAV costs nothing), or always when
//! [`Scheduler::track_uav`] pinned it (a replay asks every UAV of the trace at every grid time).
//!
//! With [`FixTimes::Broadcast`] a UAV also gets a fix at the time of each of its broadcasts
//! (the time of an applied RSSI report of it), requested by the same rule — after every input
//! at that time, before any later one — unless its previous broadcast fix is less than half a
//! grid period before; and a grid time asks it only when it had no fix in the grid period before (no
//! broadcast heard: the IMU carries it). So a report is in a fix as soon as the release point
//! passes it, instead of waiting for the next grid time (up to `1 / fix_rate_hz`); a UAV whose
//! broadcasts stop still gets a fix per grid period; and no UAV gets more than `2 ×
//! fix_rate_hz` fixes a second, whatever its broadcast rate.

use std::cmp::{Ordering, Reverse};
use std::collections::{BinaryHeap, VecDeque};

use serde::{Deserialize, Serialize};

use super::{Engine, EngineError, Fix, Input, NoFix, NodeIx, RangeEstimate, UavIx};

/// Who an input comes from: the stream whose time order the scheduler relies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Source {
    /// A reference node: its RSSI reports and its own positions.
    Node(NodeIx),
    /// A UAV's telemetry link: its IMU and GPS.
    Uav(UavIx),
    /// One totally ordered stream (the replay of a trace).
    Ordered,
}

impl Source {
    /// The source of a live input: the node for reports and node positions, the UAV otherwise.
    pub fn of(input: &Input) -> Self {
        match *input {
            Input::Rssi { node, .. } | Input::NodePos { node, .. } => Source::Node(node),
            Input::Imu { uav, .. } | Input::Gps { uav, .. } => Source::Uav(uav),
        }
    }

    fn slot(self) -> usize {
        match self {
            Source::Ordered => 0,
            Source::Node(n) => 1 + 2 * n as usize,
            Source::Uav(u) => 2 + 2 * u as usize,
        }
    }
}

/// Kinds of source whose watermarks are compared with each other (the lag rule): the nodes,
/// and the UAVs' links with the ordered stream of a replay.
const KINDS: usize = 2;
/// A kind of source further than this many `max_lag_s` behind the median of another holds no
/// one back (20 s by default): the inputs buffered for it stay bounded when, say, the reports
/// of an overloaded server fall ever further behind the telemetry.
const KIND_LAG_FACTOR: f64 = 10.0;

/// The kind of the source in `slot` (see [`Source::slot`]): 0 for a node, 1 otherwise.
fn kind(slot: usize) -> usize {
    usize::from(slot.is_multiple_of(2))
}

/// Hold time of a source before its first gap is known (s).
pub const FIRST_HOLD_S: f64 = 0.5;
/// A source is silent after this many of its mean gaps without a delivery.
pub const HOLD_FACTOR: f64 = 4.0;

/// When fixes are requested (module docs, "Fix times").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FixTimes {
    /// Every tracked UAV at every grid time `k / fix_rate_hz`.
    #[default]
    Grid,
    /// Each UAV at its own broadcasts, and at a grid time when it had no fix in the period before.
    Broadcast,
}

impl FixTimes {
    pub const ALL: [FixTimes; 2] = [FixTimes::Grid, FixTimes::Broadcast];

    /// The name on the command line, in configuration files and in `evaluate --json`.
    pub fn name(self) -> &'static str {
        match self {
            FixTimes::Grid => "grid",
            FixTimes::Broadcast => "broadcast",
        }
    }
}

impl std::str::FromStr for FixTimes {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|f| f.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Self::ALL.iter().map(|f| f.name()).collect();
            format!("unknown fix times {s:?}; expected {}", names.join(" or "))
        })
    }
}

impl std::fmt::Display for FixTimes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How the scheduler releases inputs and requests fixes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Fixes per second per UAV, on the grid `k / fix_rate_hz`.
    pub fix_rate_hz: f64,
    /// Fixes at grid times only, or at each UAV's broadcasts too.
    pub fix_times: FixTimes,
    /// Extra hold (s) behind the release point, for sources whose own stream is not in time
    /// order (several gateways relaying one node). 0 by default.
    pub reorder_window_s: f64,
    /// Shortest hold (s): a source that sends every few ms still holds the others this long
    /// when it falls silent (a slow commit or a network hiccup is not a silence).
    pub min_hold_s: f64,
    /// Longest a silent source holds the others back (s).
    pub max_hold_s: f64,
    /// A source further than this (s) behind the median active source of its kind (node, UAV
    /// link) holds no one back.
    pub max_lag_s: f64,
    /// A UAV without applied input for this long (s of data time) is no longer asked for fixes.
    pub uav_silence_s: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            fix_rate_hz: 10.0,
            fix_times: FixTimes::Grid,
            reorder_window_s: 0.0,
            min_hold_s: 0.1,
            max_hold_s: 2.0,
            max_lag_s: 2.0,
            uav_silence_s: 60.0,
        }
    }
}

impl ScheduleConfig {
    /// Every field in range, or which one is not.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.fix_rate_hz.is_finite() && self.fix_rate_hz > 0.0 && self.fix_rate_hz <= 100.0) {
            return Err(format!("fix-rate-hz must be in (0, 100], not {}", self.fix_rate_hz));
        }
        let w = self.reorder_window_s;
        if !(w.is_finite() && w >= 0.0) {
            return Err(format!("reorder-window-s must be a finite number ≥ 0, not {w}"));
        }
        for (name, v) in
            [("min-hold-s", self.min_hold_s), ("max-hold-s", self.max_hold_s), ("max-lag-s", self.max_lag_s)]
        {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be a positive number, not {v}"));
            }
        }
        if self.min_hold_s > self.max_hold_s {
            return Err(format!("min-hold-s ({}) must not exceed max-hold-s ({})", self.min_hold_s, self.max_hold_s));
        }
        if self.uav_silence_s.is_nan() || self.uav_silence_s <= 0.0 {
            return Err(format!("uav-silence-s must be positive, not {}", self.uav_silence_s));
        }
        Ok(())
    }
}

/// Receives what the scheduler produces.
pub trait ScheduleSink {
    /// The range estimate an RSSI report produced.
    fn range(&mut self, _est: &RangeEstimate) {}
    /// The result of the fix request for `uav` at grid time `t`.
    fn fix(&mut self, t: f64, uav: UavIx, result: &Result<Fix, NoFix>);
    /// An input the engine refused (unknown index).
    fn refused(&mut self, _input: &Input, _error: &EngineError) {}
    /// The engine after the last input and fix (a replay reads its final channel estimates).
    fn finished(&mut self, _engine: &Engine) {}
}

/// A heap key: 16 bytes (time, then rank and arrival packed as `rank << 56 | seq`); the input
/// itself waits in [`Scheduler::slots`]. Small heap elements keep the sift-downs cheap.
#[derive(Clone, Copy)]
struct Pending {
    t: f64,
    key: u64,
}

const SEQ_BITS: u32 = 56;

/// Tie order at equal times: node positions, IMU, GPS, RSSI.
fn rank(input: &Input) -> u8 {
    match input {
        Input::NodePos { .. } => 0,
        Input::Imu { .. } => 1,
        Input::Gps { .. } => 2,
        Input::Rssi { .. } => 3,
    }
}

impl PartialEq for Pending {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Pending {
    fn cmp(&self, o: &Self) -> Ordering {
        self.t.total_cmp(&o.t).then(self.key.cmp(&o.key))
    }
}

/// Counters of one scheduler.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ScheduleStats {
    /// Inputs applied to the engine.
    pub applied: u64,
    /// Inputs that arrived behind the release point (stored by the caller, not applied).
    pub late: u64,
    /// Inputs the engine refused.
    pub refused: u64,
    /// Range estimates produced.
    pub range_estimates: u64,
    /// Fix requests (grid time × tracked UAV, and broadcasts).
    pub fix_requests: u64,
    /// Fix requests that gave no fix (too few links, not initialised, ...).
    pub no_fix: u64,
}

/// What the scheduler knows of one source.
#[derive(Debug, Clone, Copy)]
struct SourceState {
    /// Newest input time delivered.
    watermark: f64,
    /// Arrival clock of the last delivery.
    last_arrival: f64,
    /// Mean gap between deliveries (s of arrival clock; NaN until two deliveries).
    gap: f64,
}

impl SourceState {
    fn hold(&self, c: &ScheduleConfig) -> f64 {
        if self.gap.is_nan() {
            FIRST_HOLD_S.clamp(c.min_hold_s, c.max_hold_s)
        } else {
            (HOLD_FACTOR * self.gap).clamp(c.min_hold_s, c.max_hold_s)
        }
    }
}

/// One source's place among the others (the tests' view; operators see a node's clock lead in
/// `metrics::nodes`, measured against the server's clock).
#[cfg(test)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourceView {
    pub watermark: f64,
    /// Watermark minus the median of the active sources' (s): positive when ahead.
    pub lead_s: f64,
    pub active: bool,
}

/// Buffer, release point and fix grid over one engine.
pub struct Scheduler {
    engine: Engine,
    config: ScheduleConfig,
    heap: BinaryHeap<Reverse<Pending>>,
    /// Buffered inputs by arrival: `slots[i]` holds input number `base + i` until applied.
    slots: VecDeque<Option<Input>>,
    base: u64,
    seq: u64,
    /// Per [`Source::slot`].
    sources: Vec<Option<SourceState>>,
    /// Slots in use (the sources seen so far).
    known: Vec<usize>,
    /// Per kind of source, the watermarks of its active sources (see `active_medians`).
    scratch: [Vec<f64>; KINDS],
    /// Arrival clock of the first delivery.
    first_arrival: Option<f64>,
    release: f64,
    /// Set when inputs at exactly `release` were applied too (idle flush).
    inclusive: bool,
    next_k: Option<i64>,
    /// Latest applied input time per UAV index (NaN: none yet), and the pinned UAVs.
    last_t: Vec<f64>,
    pinned: Vec<bool>,
    /// Newest input time offered per UAV index (NaN: none), applied or still buffered.
    offered_t: Vec<f64>,
    /// Time of the latest broadcast fix requested per UAV index (NaN: none).
    last_broadcast_fix: Vec<f64>,
    /// Broadcast fixes due, in time order ([`FixTimes::Broadcast`]), and which UAVs have one.
    due: VecDeque<(f64, UavIx)>,
    has_due: Vec<bool>,
    pub stats: ScheduleStats,
}

impl Scheduler {
    /// A scheduler over `engine`; `config` must be valid ([`ScheduleConfig::validate`]).
    pub fn new(engine: Engine, config: ScheduleConfig) -> Self {
        Self {
            engine,
            config,
            heap: BinaryHeap::new(),
            slots: VecDeque::new(),
            base: 0,
            seq: 0,
            sources: Vec::new(),
            known: Vec::new(),
            scratch: Default::default(),
            first_arrival: None,
            release: f64::NEG_INFINITY,
            inclusive: false,
            next_k: None,
            last_t: Vec::new(),
            pinned: Vec::new(),
            offered_t: Vec::new(),
            last_broadcast_fix: Vec::new(),
            due: VecDeque::new(),
            has_due: Vec::new(),
            stats: ScheduleStats::default(),
        }
    }

    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    pub fn engine_mut(&mut self) -> &mut Engine {
        &mut self.engine
    }

    pub fn config(&self) -> &ScheduleConfig {
        &self.config
    }

    /// Inputs buffered, not yet applied.
    pub fn pending(&self) -> usize {
        self.heap.len()
    }

    /// The release point: inputs before it have been applied.
    pub fn release_point(&self) -> f64 {
        self.release
    }

    /// Start the fix grid at the first grid time `≥ t` (before any input is applied).
    pub fn start_grid(&mut self, t: f64) {
        if self.next_k.is_none() && t.is_finite() {
            self.next_k = Some(first_k(t, self.config.fix_rate_hz));
        }
    }

    /// Ask `uav` for a fix at every grid time, input or not.
    pub fn track_uav(&mut self, uav: UavIx) {
        self.grow_uavs(uav);
        self.pinned[uav as usize] = true;
    }

    fn grow_uavs(&mut self, uav: UavIx) {
        let n = uav as usize + 1;
        if self.last_t.len() < n {
            self.last_t.resize(n, f64::NAN);
            self.pinned.resize(n, false);
            self.offered_t.resize(n, f64::NAN);
            self.last_broadcast_fix.resize(n, f64::NAN);
            self.has_due.resize(n, false);
        }
    }

    /// Evict every UAV (not pinned) whose newest input, applied or buffered, is more than
    /// `idle_s` before the release point: the engine forgets it ([`Engine::evict_uav`]) and
    /// this scheduler its telemetry source and fix requests. Nothing of it is buffered (its
    /// inputs are all behind the release point), so nothing is lost; when it sends again it
    /// starts a fresh filter. Returns the names evicted.
    pub fn evict_idle(&mut self, idle_s: f64) -> Vec<String> {
        let mut out = Vec::new();
        let before = self.release - idle_s;
        if !before.is_finite() {
            return out;
        }
        for u in 0..self.last_t.len() {
            let slot = Source::Uav(u as UavIx).slot();
            let mark = self.sources.get(slot).copied().flatten().map_or(f64::NAN, |s| s.watermark);
            // `f64::max` skips NaN (nothing of that kind); all NaN: never fed, nothing to free.
            let newest = self.last_t[u].max(self.offered_t[u]).max(mark);
            if self.pinned[u] || newest.is_nan() || newest >= before {
                continue;
            }
            let Some(name) = self.engine.evict_uav(u as UavIx) else { continue };
            self.last_t[u] = f64::NAN;
            self.offered_t[u] = f64::NAN;
            self.last_broadcast_fix[u] = f64::NAN;
            self.has_due[u] = false;
            if let Some(s) = self.sources.get_mut(slot)
                && s.take().is_some()
            {
                self.known.retain(|&k| k != slot);
            }
            out.push(name);
        }
        out
    }

    /// Record that `source` has delivered up to time `t` at arrival clock `arrival`, without an
    /// input (a batch of that source went to another scheduler).
    pub fn mark(&mut self, source: Source, t: f64, arrival: f64) {
        if !t.is_finite() {
            return;
        }
        let slot = source.slot();
        if self.sources.len() <= slot {
            self.sources.resize(slot + 1, None);
        }
        match &mut self.sources[slot] {
            Some(s) => {
                if arrival > s.last_arrival {
                    let d = arrival - s.last_arrival;
                    s.gap = if s.gap.is_nan() { d } else { 0.8 * s.gap + 0.2 * d };
                    s.last_arrival = arrival;
                }
                s.watermark = s.watermark.max(t);
            }
            none => {
                self.first_arrival.get_or_insert(arrival);
                *none = Some(SourceState { watermark: t, last_arrival: arrival, gap: f64::NAN });
                self.known.push(slot);
            }
        }
    }

    /// Offer one input from `source` at arrival clock `arrival`; `false` when it is late (not
    /// applied, counted). Call [`Scheduler::advance`] after a batch of offers.
    pub fn offer(&mut self, input: Input, source: Source, arrival: f64) -> bool {
        let t = input.t();
        if !t.is_finite() {
            self.stats.refused += 1;
            return false;
        }
        self.mark(source, t, arrival);
        if let Input::Rssi { uav, .. } | Input::Imu { uav, .. } | Input::Gps { uav, .. } = input {
            self.grow_uavs(uav);
            let o = &mut self.offered_t[uav as usize];
            *o = if o.is_nan() { t } else { o.max(t) };
        }
        if t < self.release || (self.inclusive && t == self.release) {
            self.stats.late += 1;
            return false;
        }
        let seq = self.seq;
        self.seq += 1;
        self.heap.push(Reverse(Pending { t, key: (u64::from(rank(&input)) << SEQ_BITS) | seq }));
        self.slots.push_back(Some(input));
        true
    }

    /// Apply what the release point has passed at arrival clock `now`, and request due fixes.
    /// Nothing is released in the first [`FIRST_HOLD_S`] after the first delivery, so that the
    /// sources of a starting swarm make themselves known before any of them is applied.
    pub fn advance(&mut self, now: f64, sink: &mut dyn ScheduleSink) {
        match self.first_arrival {
            None => return,
            Some(first) if now - first < FIRST_HOLD_S => return,
            Some(_) => {}
        }
        let (r, inclusive) = self.release_for(now);
        self.release_to(r, inclusive, sink);
    }

    /// Apply everything buffered (shutdown, end of a replay) and request the fixes up to it.
    pub fn flush(&mut self, sink: &mut dyn ScheduleSink) {
        self.release_to(self.newest(), true, sink);
    }

    /// The newest watermark of any source.
    fn newest(&self) -> f64 {
        self.known.iter().filter_map(|&s| self.sources[s]).map(|s| s.watermark).fold(f64::NEG_INFINITY, f64::max)
    }

    /// Watermark, lead over the median of its kind and activity of `source` at arrival clock `now`.
    #[cfg(test)]
    pub fn source_view(&mut self, source: Source, now: f64) -> Option<SourceView> {
        let s = (*self.sources.get(source.slot())?)?;
        let median = self.active_medians(now)[kind(source.slot())];
        let active = now - s.last_arrival <= s.hold(&self.config);
        Some(SourceView { watermark: s.watermark, lead_s: s.watermark - median.unwrap_or(s.watermark), active })
    }

    /// Per kind of source (see [`kind`]), the median watermark of its active sources, with their
    /// watermarks left in `scratch[kind]`. Active: delivered within its hold; when no source is,
    /// every source that delivered within `max_hold_s` (a pause of the whole swarm's traffic — a
    /// slow commit, a network hiccup — must not release past the sources about to deliver).
    fn active_medians(&mut self, now: f64) -> [Option<f64>; KINDS] {
        let c = self.config;
        for within_max_hold in [false, true] {
            for v in &mut self.scratch {
                v.clear();
            }
            for &slot in &self.known {
                if let Some(s) = self.sources[slot] {
                    let hold = if within_max_hold { c.max_hold_s } else { s.hold(&c) };
                    if now - s.last_arrival <= hold {
                        self.scratch[kind(slot)].push(s.watermark);
                    }
                }
            }
            if self.scratch.iter().any(|v| !v.is_empty()) {
                return std::array::from_fn(|k| {
                    let v = &mut self.scratch[k];
                    let mid = v.len() / 2;
                    (!v.is_empty()).then(|| *v.select_nth_unstable_by(mid, f64::total_cmp).1)
                });
            }
        }
        [None; KINDS]
    }

    /// The release point at arrival clock `now`, and whether it is inclusive (nothing active).
    fn release_for(&mut self, now: f64) -> (f64, bool) {
        // One source (a replay): its watermark, without the median's bookkeeping.
        if let [slot] = self.known[..]
            && let Some(s) = self.sources[slot]
        {
            // Active within its hold or, alone, within `max_hold_s` (as `active_medians`).
            return if now - s.last_arrival <= self.config.max_hold_s {
                (s.watermark - self.config.reorder_window_s, false)
            } else {
                (s.watermark, true)
            };
        }
        let medians = self.active_medians(now);
        if medians.iter().all(Option::is_none) {
            return (self.newest(), true);
        }
        // Per kind, the smallest active watermark at or above its lag floor (the median is one);
        // the release point is the smallest of them.
        // A whole kind further than KIND_LAG_FACTOR × max_lag_s behind another holds no longer
        // (what the buffer of the one ahead may hold is bounded).
        let mut release = f64::INFINITY;
        let mut kind_floor = f64::NEG_INFINITY;
        for (k, median) in medians.iter().enumerate() {
            if let Some(median) = median {
                let floor = median - self.config.max_lag_s;
                let min = self.scratch[k].iter().copied().filter(|&w| w >= floor).fold(f64::INFINITY, f64::min);
                release = release.min(min);
                kind_floor = kind_floor.max(median - KIND_LAG_FACTOR * self.config.max_lag_s);
            }
        }
        (release.max(kind_floor) - self.config.reorder_window_s, false)
    }

    fn release_to(&mut self, upto: f64, inclusive: bool, sink: &mut dyn ScheduleSink) {
        if upto.is_nan() || upto < self.release || (upto == self.release && (self.inclusive || !inclusive)) {
            return;
        }
        while let Some(Reverse(p)) = self.heap.peek() {
            if p.t > upto || (p.t == upto && !inclusive) {
                break;
            }
            let Some(Reverse(p)) = self.heap.pop() else { break };
            let Some(input) = self.take(p.key & ((1 << SEQ_BITS) - 1)) else { continue };
            if self.next_k.is_none() {
                self.next_k = Some(first_k(p.t, self.config.fix_rate_hz));
            }
            self.emit(p.t, false, sink);
            self.apply(input, sink);
        }
        self.release = upto;
        self.inclusive = inclusive;
        self.emit(upto, inclusive, sink);
    }

    /// Take input number `seq` out of its slot and drop the applied slots at the front.
    fn take(&mut self, seq: u64) -> Option<Input> {
        let item = self.slots.get_mut(usize::try_from(seq.checked_sub(self.base)?).ok()?)?.take();
        while self.slots.front().is_some_and(Option::is_none) {
            self.slots.pop_front();
            self.base += 1;
        }
        item
    }

    fn apply(&mut self, input: Input, sink: &mut dyn ScheduleSink) {
        match self.engine.push(&input) {
            Ok(est) => {
                self.stats.applied += 1;
                if let Some(est) = est {
                    self.stats.range_estimates += 1;
                    sink.range(&est);
                }
            }
            Err(e) => {
                self.stats.refused += 1;
                sink.refused(&input, &e);
                return;
            }
        }
        if let Input::Rssi { t, uav, .. } | Input::Imu { t, uav, .. } | Input::Gps { t, uav, .. } = input {
            self.grow_uavs(uav);
            let u = uav as usize;
            self.last_t[u] = t;
            // Inputs are applied in time order, so the broadcast fixes are due in time order.
            if self.config.fix_times == FixTimes::Broadcast
                && matches!(input, Input::Rssi { .. })
                && !self.has_due[u]
                // NaN (no broadcast fix yet) passes.
                && (t - self.last_broadcast_fix[u] >= 0.5 / self.config.fix_rate_hz || self.last_broadcast_fix[u].is_nan())
            {
                debug_assert!(self.due.back().is_none_or(|&(b, _)| b <= t));
                self.due.push_back((t, uav));
                self.has_due[u] = true;
            }
        }
    }

    /// Request the fix of `uav` at `t`.
    fn request(&mut self, t: f64, uav: UavIx, sink: &mut dyn ScheduleSink) {
        let r = self.engine.fix(uav, t);
        self.stats.fix_requests += 1;
        if r.is_err() {
            self.stats.no_fix += 1;
        }
        sink.fix(t, uav, &r);
    }

    /// Request every fix due before `limit` (at `limit` too when `inclusive`) not yet requested:
    /// broadcast fixes and grid times, in time order (a broadcast first at a tie).
    fn emit(&mut self, limit: f64, inclusive: bool, sink: &mut dyn ScheduleSink) {
        if limit.is_nan() {
            return;
        }
        let within = |t: f64| t < limit || (inclusive && t == limit);
        let rate = self.config.fix_rate_hz;
        let broadcast = self.config.fix_times == FixTimes::Broadcast;
        loop {
            let grid = self.next_k.map(|k| (k, k as f64 / rate)).filter(|&(_, g)| within(g));
            if let Some(&(b, uav)) = self.due.front()
                && within(b)
                && grid.is_none_or(|(_, g)| b <= g)
            {
                self.due.pop_front();
                // A UAV evicted since its broadcast was applied has no fix due (see `evict_idle`).
                if std::mem::take(&mut self.has_due[uav as usize]) {
                    self.last_broadcast_fix[uav as usize] = b;
                    self.request(b, uav, sink);
                }
                continue;
            }
            let Some((mut k, g)) = grid else { break };
            // With broadcast fixes, a UAV that had one in the period before this grid time has
            // nothing to add here (its previous grid fix, if any, is at the period's start).
            let period_start = (k - 1) as f64 / rate;
            let mut any = false;
            for u in 0..self.last_t.len() {
                if self.pinned[u] || g - self.last_t[u] <= self.config.uav_silence_s {
                    any = true;
                    if !(broadcast && self.last_broadcast_fix[u] > period_start) {
                        self.request(g, u as UavIx, sink);
                    }
                }
            }
            k += 1;
            if !any {
                // No UAV is listened to now, and none is before the next input: skip to `limit`.
                k = k.max((limit * rate).floor() as i64);
            }
            self.next_k = Some(k);
        }
    }
}

/// The first `k` with `k / rate ≥ t` (guarding the rounding of `k / rate`).
fn first_k(t: f64, rate: f64) -> i64 {
    let mut k = (t * rate).ceil() as i64;
    while (k as f64) / rate < t {
        k += 1;
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::EngineConfig;
    use crate::model::NodeSpec;

    #[derive(Default)]
    struct Log {
        fixes: Vec<(f64, UavIx)>,
    }
    impl ScheduleSink for Log {
        fn fix(&mut self, t: f64, uav: UavIx, _: &Result<Fix, NoFix>) {
            self.fixes.push((t, uav));
        }
    }

    fn sched(config: ScheduleConfig) -> Scheduler {
        let nodes: Vec<NodeSpec> = ["a", "b", "c"]
            .iter()
            .map(|n| NodeSpec { node: (*n).into(), pos: Some([0.0; 3]), p0_dbm: None, gamma: None })
            .collect();
        let mut e = Engine::new(EngineConfig::default(), &nodes).unwrap();
        e.uav_ix("u");
        Scheduler::new(e, config)
    }

    fn rep(t: f64, node: NodeIx) -> Input {
        Input::Rssi { t, uav: 0, node, rssi_dbm: -60.0 }
    }

    fn cfg() -> ScheduleConfig {
        ScheduleConfig { fix_rate_hz: 2.0, ..ScheduleConfig::default() }
    }

    #[test]
    fn an_input_waits_for_every_active_source_then_is_applied() {
        let mut s = sched(cfg());
        let mut log = Log::default();
        assert!(s.offer(rep(10.0, 0), Source::Node(0), 0.0));
        s.advance(0.0, &mut log);
        assert_eq!(s.release_point(), f64::NEG_INFINITY, "nothing is released while the sources make themselves known");
        assert!(s.offer(rep(10.1, 1), Source::Node(1), 0.45));
        s.advance(0.5, &mut log);
        // Node a is at 10.0, b at 10.1: R = 10.0, nothing before it.
        assert_eq!((s.release_point(), s.pending()), (10.0, 2));
        assert!(s.offer(rep(10.3, 0), Source::Node(0), 0.51));
        s.advance(0.51, &mut log);
        // R = min(10.3, 10.1) = 10.1: 10.0 applied, 10.1 waits (an input at exactly R may follow).
        assert_eq!((s.release_point(), s.pending(), s.stats.applied), (10.1, 2, 1));
        assert!(!s.offer(rep(10.05, 1), Source::Node(1), 0.52), "behind the release point");
        assert_eq!(s.stats.late, 1);
        assert!(s.offer(rep(10.1, 1), Source::Node(1), 0.52), "at the release point is still in time");
        s.flush(&mut log);
        assert_eq!((s.pending(), s.stats.applied), (0, 4));
        // The grid starts at the first applied input (10.0); the data end at 10.3.
        assert_eq!(log.fixes, vec![(10.0, 0)]);
    }

    /// Nodes a and b deliver every 10 ms of arrival clock for 1 s, node c as `c(i)` says.
    fn run(s: &mut Scheduler, c: impl Fn(f64) -> Option<f64>) {
        let mut log = Log::default();
        for i in 0..100 {
            let (t, now) = (100.0 + 0.01 * f64::from(i), 0.01 * f64::from(i));
            s.offer(rep(t, 0), Source::Node(0), now);
            s.offer(rep(t, 1), Source::Node(1), now);
            if let Some(tc) = c(t) {
                s.offer(rep(tc, 2), Source::Node(2), now);
            }
            s.advance(now, &mut log);
        }
    }

    #[test]
    fn an_idle_uav_is_evicted_its_index_reused_and_a_busy_one_kept() {
        let mut s = sched(cfg());
        let mut log = Log::default();
        let v = s.engine_mut().uav_ix("v");
        // u (index 0) reports at 100 s only; v reports until 200 s (and has IMU: a UAV source).
        s.offer(rep(100.0, 0), Source::Node(0), 0.0);
        for i in 0..=100 {
            let t = 100.0 + f64::from(i);
            let now = 1.0 + 0.01 * f64::from(i);
            s.offer(Input::Rssi { t, uav: v, node: 1, rssi_dbm: -60.0 }, Source::Node(1), now);
            let imu = Input::Imu { t, uav: v, vel: nalgebra::Vector3::zeros(), alt: None };
            s.offer(imu, Source::Uav(v), now);
            s.advance(now, &mut log);
        }
        assert!(s.release_point() > 190.0, "{}", s.release_point());
        // Idle for 150 s: u only, not before.
        assert!(s.evict_idle(150.0).is_empty(), "u's input (100 s) is not 150 s before {}", s.release_point());
        assert_eq!(s.evict_idle(50.0), vec!["u".to_string()]);
        assert_eq!((s.engine().uav_name(0), s.engine().uavs_live()), (None, 1));
        assert!(s.evict_idle(50.0).is_empty(), "evicted once");
        // A new UAV takes the freed index; u coming back gets another, fresh.
        assert_eq!(s.engine_mut().uav_ix("w"), 0);
        assert_eq!(s.engine_mut().uav_ix("u"), 2);
        assert_eq!(s.engine().uavs_seen(), 3);
    }

    #[test]
    fn a_silent_source_stops_holding_the_others_after_its_hold() {
        let mut s = sched(cfg());
        // c delivers once, at the start, then falls silent: it holds a and b for its first hold.
        run(&mut s, |t| (t == 100.0).then_some(t));
        assert!((s.release_point() - 100.99).abs() < 1e-9, "{}", s.release_point());
        assert_eq!(s.stats.late, 0);
        let mut s = sched(cfg());
        run(&mut s, |t| (t < 100.45).then_some(t));
        // Its gap was 10 ms: after 0.1 s (the shortest hold) it no longer holds the others.
        assert!((s.release_point() - 100.99).abs() < 1e-9, "{}", s.release_point());
        let mut s = sched(ScheduleConfig { min_hold_s: 1.0, ..cfg() });
        run(&mut s, |t| (t < 100.45).then_some(t));
        assert!((s.release_point() - 100.44).abs() < 1e-9, "held for min_hold_s: {}", s.release_point());
    }

    #[test]
    fn a_source_whose_clock_runs_ahead_delays_no_one_and_is_seen_ahead() {
        let mut s = sched(cfg());
        run(&mut s, |t| Some(t + 4.9));
        assert!((s.release_point() - 100.99).abs() < 1e-9, "{}", s.release_point());
        assert_eq!(s.stats.late, 0);
        let v = s.source_view(Source::Node(2), 0.99).unwrap();
        assert!((v.lead_s - 4.9).abs() < 1e-9 && v.active, "{v:?}");
    }

    #[test]
    fn a_source_far_behind_the_median_holds_no_one() {
        let mut s = sched(ScheduleConfig { max_lag_s: 1.0, ..cfg() });
        run(&mut s, |t| Some(t - 3.0));
        // Floor = median − 1 s: the lagging node's reports are late, the others flow.
        assert!((s.release_point() - 100.99).abs() < 1e-9, "{}", s.release_point());
        assert!(s.stats.late > 0);
    }

    #[test]
    fn reports_uniformly_behind_the_uavs_telemetry_are_not_late() {
        // Every node's reports come 3 s behind the IMU of ten UAVs (a slow reporting path). The
        // ten UAV links must not outvote the two nodes: the reports hold the release point.
        let mut s = sched(ScheduleConfig { max_lag_s: 1.0, ..cfg() });
        let uavs: Vec<UavIx> = (0..10).map(|i| s.engine_mut().uav_ix(&format!("u{i}"))).collect();
        let mut log = Log::default();
        for i in 0..200 {
            let (t, now) = (100.0 + 0.01 * f64::from(i), 0.01 * f64::from(i));
            for &u in &uavs {
                let imu = Input::Imu { t, uav: u, vel: nalgebra::Vector3::zeros(), alt: None };
                s.offer(imu, Source::Uav(u), now);
            }
            for node in 0..2 {
                s.offer(Input::Rssi { t: t - 3.0, uav: uavs[0], node, rssi_dbm: -60.0 }, Source::Node(node), now);
            }
            s.advance(now, &mut log);
        }
        assert_eq!(s.stats.late, 0);
        assert!((s.release_point() - 98.99).abs() < 1e-9, "held by the reports: {}", s.release_point());
    }

    #[test]
    fn pinned_uavs_are_asked_from_the_grid_start() {
        let mut s = sched(cfg());
        let mut log = Log::default();
        s.track_uav(0);
        s.start_grid(9.0);
        s.offer(rep(10.2, 0), Source::Ordered, 10.2);
        s.advance(10.2, &mut log);
        s.flush(&mut log);
        let times: Vec<f64> = log.fixes.iter().map(|f| f.0).collect();
        assert_eq!(times, vec![9.0, 9.5, 10.0]);
        assert_eq!(s.stats.fix_requests, 3);
    }

    fn broadcast(rate: f64) -> ScheduleConfig {
        ScheduleConfig { fix_rate_hz: rate, fix_times: FixTimes::Broadcast, ..ScheduleConfig::default() }
    }

    /// Nodes a and b hear u's broadcasts at `times`, each node's report a delivery of its own
    /// (arrival clock = data time − 100 s); u's IMU comes every 10 ms until `imu_until`.
    fn broadcasts(s: &mut Scheduler, times: &[f64], imu_until: f64, end: f64) -> Log {
        let mut log = Log::default();
        let mut b = times.iter().copied().peekable();
        for i in 0.. {
            let t = 100.0 + 0.01 * f64::from(i);
            if t > end {
                break;
            }
            while let Some(tb) = b.next_if(|&tb| tb <= t) {
                for node in 0..2 {
                    assert!(s.offer(rep(tb, node), Source::Node(node), tb - 100.0));
                }
            }
            if t <= imu_until {
                let imu = Input::Imu { t, uav: 0, vel: nalgebra::Vector3::zeros(), alt: None };
                assert!(s.offer(imu, Source::Uav(0), t - 100.0));
            }
            // The nodes' batches say how far they have heard (`until`), reports or not.
            s.mark(Source::Node(0), t, t - 100.0);
            s.mark(Source::Node(1), t, t - 100.0);
            s.advance(t - 100.0, &mut log);
        }
        s.flush(&mut log);
        log
    }

    #[test]
    fn broadcast_fixes_come_at_each_broadcast_and_replace_the_grid() {
        let mut s = sched(broadcast(10.0));
        let times: Vec<f64> = (0..10).map(|i| 100.53 + 0.1 * f64::from(i)).collect();
        let log = broadcasts(&mut s, &times, 102.0, 101.75);
        let got: Vec<f64> = log.fixes.iter().map(|f| f.0).collect();
        // The grid starts at the first input (100.0 s, IMU): grid fixes until the broadcasts
        // begin, then one at each broadcast and none at the grid times between them; when the
        // broadcasts stop (after 101.43 s) the grid times come back from the first period
        // without a fix on (not at 101.5 s: 101.43 is in (101.4, 101.5]).
        let mut want: Vec<f64> = (0..6).map(|k| f64::from(1000 + k) / 10.0).collect();
        want.extend(&times);
        want.extend([101.6, 101.7]);
        assert_eq!(got.len(), want.len(), "{got:?}");
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-9, "{got:?}");
        }
        // The same inputs on the grid: every grid time, nothing else.
        let mut s = sched(ScheduleConfig { fix_rate_hz: 10.0, ..ScheduleConfig::default() });
        let log = broadcasts(&mut s, &times, 102.0, 101.75);
        assert_eq!(log.fixes.len(), 18);
        assert!(log.fixes.iter().all(|f| (f.0 * 10.0 - (f.0 * 10.0).round()).abs() < 1e-9));
    }

    #[test]
    fn a_broadcast_fix_waits_for_every_node_and_sees_all_its_reports() {
        // Each node holds the other for 1 s of silence.
        let mut s = sched(ScheduleConfig { min_hold_s: 1.0, ..broadcast(10.0) });
        let mut log = Log::default();
        for node in 0..2 {
            s.offer(rep(99.0, node), Source::Node(node), 0.0);
        }
        s.advance(0.6, &mut log);
        log.fixes.clear();
        s.offer(rep(100.0, 0), Source::Node(0), 0.7);
        s.mark(Source::Node(0), 100.02, 0.71);
        s.advance(0.71, &mut log);
        assert!(log.fixes.iter().all(|f| f.0 < 100.0), "node b may still report at 100 s: {:?}", log.fixes);
        s.offer(rep(100.0, 1), Source::Node(1), 0.72);
        s.advance(0.72, &mut log);
        assert!(log.fixes.iter().all(|f| f.0 < 100.0), "b is at 100 s, not past it: {:?}", log.fixes);
        s.mark(Source::Node(1), 100.01, 0.73);
        s.advance(0.73, &mut log);
        assert_eq!(log.fixes.last().map(|f| f.0), Some(100.0));
        let applied = s.stats.applied;
        assert_eq!(applied, 4, "both reports at 100 s were applied before the fix");
    }

    #[test]
    fn fast_broadcasts_are_thinned_to_twice_the_fix_rate() {
        let mut s = sched(broadcast(10.0));
        // 50 broadcasts a second: fixes at most every half grid period (50 ms), at least every
        // grid period.
        let times: Vec<f64> = (0..100).map(|i| 100.5 + 0.02 * f64::from(i)).collect();
        let log = broadcasts(&mut s, &times, 0.0, 102.5);
        let fixes: Vec<f64> = log.fixes.iter().map(|f| f.0).filter(|t| (100.5..=102.48).contains(t)).collect();
        for w in fixes.windows(2) {
            let gap = w[1] - w[0];
            assert!((0.05 - 1e-9..=0.1 + 1e-9).contains(&gap), "{fixes:?}");
        }
        assert!(fixes.len() >= 30, "{}", fixes.len());
    }

    #[test]
    fn fix_times_parse_and_print() {
        for f in FixTimes::ALL {
            assert_eq!(f.name().parse::<FixTimes>(), Ok(f));
            assert_eq!(f.to_string(), f.name());
        }
        assert!("sometimes".parse::<FixTimes>().unwrap_err().contains("grid or broadcast"));
    }

    #[test]
    fn config_is_validated() {
        assert!(ScheduleConfig::default().validate().is_ok());
        assert!(ScheduleConfig { fix_rate_hz: 0.0, ..ScheduleConfig::default() }.validate().is_err());
        assert!(ScheduleConfig { max_hold_s: f64::NAN, ..ScheduleConfig::default() }.validate().is_err());
        assert!(ScheduleConfig { reorder_window_s: -1.0, ..ScheduleConfig::default() }.validate().is_err());
        assert!(ScheduleConfig { min_hold_s: 3.0, ..ScheduleConfig::default() }.validate().is_err());
    }
}
