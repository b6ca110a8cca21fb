//! The reorder window and the fix grid in front of one [`Engine`]: what makes the live server
//! and a replay of its exported trace produce the same fixes.
//!
//! Inputs are offered in arrival (commit) order and buffered. With `W = newest − window` (the
//! watermark), every buffered input with `t ≤ W` is applied in the order of `crate::eval::replay`:
//! by time, ties node positions first, then IMU, then RSSI, then arrival (= commit = export row)
//! order. An input that arrives with `t < W` is *late*: the caller has stored it, the engine
//! never sees it (counted in `/healthz` as `late_reports`).
//!
//! Fixes follow `eval::replay`'s fix-time rule: grid times `g_k = k / fix_rate_hz` (k integer:
//! aligned to the clock), `Engine::fix(uav, g_k)` requested for every UAV after every input with
//! `t ≤ g_k` and before any with `t > g_k`; the successful ones are emitted. A grid time is
//! requested once `g_k < W` (or `≤` the newest input when the window is flushed at idle or
//! shutdown). So `evaluate` on the exported trace, with the same method, parameters and rate,
//! reproduces the live fixes. Documented differences: inputs that were late live; a UAV is only
//! asked for fixes from its first input on (before it the engine has no filter for it, which
//! gives no fix either way) and not after [`MAX_SILENCE_S`] without input from it (so an idle
//! UAV costs nothing; a replay keeps asking, which only matters after such a gap).

use std::cmp::{Ordering, Reverse};
use std::collections::{BinaryHeap, VecDeque};

use nalgebra::Vector3;

use crate::engine::{Engine, Fix, Input};
use crate::model::{GpsFix, ImuSample, NodePosition, RssiReport};

/// One input of the engine, with names (interned when applied).
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    Rssi(RssiReport),
    Imu(ImuSample),
    Gps(GpsFix),
    NodePos(NodePosition),
}

impl Item {
    pub fn t(&self) -> f64 {
        match self {
            Item::Rssi(r) => r.t,
            Item::Imu(s) => s.t,
            Item::Gps(s) => s.t,
            Item::NodePos(p) => p.t,
        }
    }
}

/// A UAV without input for this long (s) is no longer asked for fixes.
pub const MAX_SILENCE_S: f64 = 60.0;

/// A heap key: 16 bytes (time, then rank and arrival packed as `rank << 56 | seq`); the input
/// itself waits in [`Scheduler::slots`]. Keeping the heap's elements small makes its sift-downs
/// cheap (with the ~100-byte inputs inside, `BinaryHeap::pop` was a tenth of the server's CPU).
#[derive(Clone, Copy)]
struct Pending {
    t: f64,
    key: u64,
}

const SEQ_BITS: u32 = 56;

/// Tie order at equal times, as in `eval::replay`: node positions, IMU, GPS, RSSI.
fn rank(item: &Item) -> u8 {
    match item {
        Item::NodePos(_) => 0,
        Item::Imu(_) => 1,
        Item::Gps(_) => 2,
        Item::Rssi(_) => 3,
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
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ScheduleStats {
    /// Inputs that arrived behind the watermark (stored, not applied).
    pub late: u64,
    /// Inputs the engine refused (unknown node in this engine, ...).
    pub refused: u64,
    /// Grid times where an active UAV had no fix (too few links, not initialised, ...).
    pub no_fix: u64,
}

/// Reorder window + fix grid over one engine.
pub struct Scheduler {
    engine: Engine,
    heap: BinaryHeap<Reverse<Pending>>,
    /// Buffered inputs by arrival: `slots[i]` holds input number `base + i` until applied.
    slots: VecDeque<Option<Item>>,
    base: u64,
    seq: u64,
    newest: f64,
    watermark: f64,
    window_s: f64,
    rate_hz: f64,
    next_k: Option<i64>,
    /// Set when grid times up to and including `watermark` were requested (flush).
    inclusive: bool,
    /// Latest applied input time per UAV index (NaN: none yet).
    last_t: Vec<f64>,
    pub stats: ScheduleStats,
}

impl Scheduler {
    /// `window_s ≥ 0`, `rate_hz > 0` (checked by the configuration).
    pub fn new(engine: Engine, window_s: f64, rate_hz: f64) -> Self {
        Self {
            engine,
            heap: BinaryHeap::new(),
            slots: VecDeque::new(),
            base: 0,
            seq: 0,
            newest: f64::NEG_INFINITY,
            watermark: f64::NEG_INFINITY,
            window_s,
            rate_hz,
            next_k: None,
            inclusive: false,
            last_t: Vec::new(),
            stats: ScheduleStats::default(),
        }
    }

    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    pub fn engine_mut(&mut self) -> &mut Engine {
        &mut self.engine
    }

    /// Inputs buffered in the window.
    pub fn pending(&self) -> usize {
        self.heap.len()
    }

    /// Offer one input; `false` when it is late (not applied, counted).
    pub fn offer(&mut self, item: Item) -> bool {
        let t = item.t();
        if t < self.watermark || (self.inclusive && t == self.watermark) {
            self.stats.late += 1;
            return false;
        }
        self.newest = self.newest.max(t);
        let seq = self.seq;
        self.seq += 1;
        self.heap.push(Reverse(Pending { t, key: (u64::from(rank(&item)) << SEQ_BITS) | seq }));
        self.slots.push_back(Some(item));
        true
    }

    /// Apply what the window has passed (`newest − window`), emitting grid fixes into `out`.
    pub fn advance(&mut self, out: &mut Vec<Fix>) {
        self.release(self.newest - self.window_s, false, out);
    }

    /// Apply everything buffered (idle or shutdown), emitting grid fixes into `out`.
    pub fn flush(&mut self, out: &mut Vec<Fix>) {
        self.release(self.newest, true, out);
    }

    fn release(&mut self, upto: f64, inclusive: bool, out: &mut Vec<Fix>) {
        if upto < self.watermark || upto.is_nan() || (upto == self.watermark && (self.inclusive || !inclusive)) {
            return;
        }
        while let Some(Reverse(p)) = self.heap.peek() {
            if p.t > upto {
                break;
            }
            let Some(Reverse(p)) = self.heap.pop() else { break };
            let Some(item) = self.take(p.key & ((1 << SEQ_BITS) - 1)) else { continue };
            if self.next_k.is_none() {
                let mut k = (p.t * self.rate_hz).ceil() as i64;
                while (k as f64) / self.rate_hz < p.t {
                    k += 1;
                }
                self.next_k = Some(k);
            }
            self.emit(p.t, false, out);
            self.apply(item);
        }
        self.watermark = upto;
        self.inclusive = inclusive;
        self.emit(upto, inclusive, out);
    }

    /// Take input number `seq` out of its slot and drop the applied slots at the front.
    fn take(&mut self, seq: u64) -> Option<Item> {
        let item = self.slots.get_mut(usize::try_from(seq.checked_sub(self.base)?).ok()?)?.take();
        while self.slots.front().is_some_and(Option::is_none) {
            self.slots.pop_front();
            self.base += 1;
        }
        item
    }

    fn apply(&mut self, item: Item) {
        let e = &mut self.engine;
        let input = match item {
            Item::Rssi(r) => {
                let Some(node) = e.node_ix(&r.node) else {
                    self.stats.refused += 1;
                    return;
                };
                let uav = e.uav_ix(&r.uav);
                Input::Rssi { t: r.t, uav, node, rssi_dbm: r.rssi_dbm }
            }
            Item::Imu(s) => {
                let uav = e.uav_ix(&s.uav);
                Input::Imu { t: s.t, uav, vel: Vector3::new(s.vx, s.vy, s.vz), alt: s.alt }
            }
            Item::Gps(s) => {
                let uav = e.uav_ix(&s.uav);
                Input::Gps { t: s.t, uav, pos: Vector3::new(s.x, s.y, s.z) }
            }
            Item::NodePos(p) => {
                let Some(node) = e.node_ix(&p.node) else {
                    self.stats.refused += 1;
                    return;
                };
                Input::NodePos { t: p.t, node, pos: Vector3::new(p.x, p.y, p.z) }
            }
        };
        if e.push(&input).is_err() {
            self.stats.refused += 1;
            return;
        }
        if let Input::Rssi { t, uav, .. } | Input::Imu { t, uav, .. } = input {
            let u = uav as usize;
            if self.last_t.len() <= u {
                self.last_t.resize(u + 1, f64::NAN);
            }
            self.last_t[u] = t;
        }
    }

    /// Request every grid time `g_k < limit` (`≤` when `inclusive`) not yet requested.
    fn emit(&mut self, limit: f64, inclusive: bool, out: &mut Vec<Fix>) {
        let Some(mut k) = self.next_k else { return };
        loop {
            let g = k as f64 / self.rate_hz;
            if g > limit || (g == limit && !inclusive) || limit.is_nan() {
                break;
            }
            let mut any = false;
            for u in 0..self.last_t.len() {
                if g - self.last_t[u] <= MAX_SILENCE_S {
                    any = true;
                    match self.engine.fix(u as u32, g) {
                        Ok(f) => out.push(f),
                        Err(_) => self.stats.no_fix += 1,
                    }
                }
            }
            k += 1;
            if !any {
                // No UAV is listened to now, and none is before the next input: skip to `limit`.
                k = k.max((limit * self.rate_hz).floor() as i64);
            }
        }
        self.next_k = Some(k);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::EngineConfig;

    fn rep(t: f64) -> Item {
        Item::Rssi(RssiReport { t, uav: "u".into(), node: "a".into(), rssi_dbm: -60.0 })
    }

    fn sched(window: f64) -> Scheduler {
        let nodes = [crate::model::NodeSpec { node: "a".into(), pos: Some([0.0; 3]), p0_dbm: None, gamma: None }];
        Scheduler::new(Engine::new(EngineConfig::default(), &nodes).unwrap(), window, 2.0)
    }

    #[test]
    fn window_reorders_and_counts_late_inputs() {
        let mut s = sched(0.5);
        let mut out = Vec::new();
        for t in [10.0, 10.3, 10.1, 10.9] {
            assert!(s.offer(rep(t)));
            s.advance(&mut out);
        }
        // Watermark is 10.4: 10.0, 10.1, 10.3 applied, 10.9 pending.
        assert_eq!(s.pending(), 1);
        assert!(!s.offer(rep(10.2)), "behind the watermark");
        assert!(s.offer(rep(10.45)));
        assert_eq!(s.stats.late, 1);
        s.flush(&mut out);
        assert_eq!(s.pending(), 0);
        assert_eq!(s.last_t[0], 10.9);
        // The stub filters give no fix yet; each active grid time (10.0, 10.5) was asked once.
        assert_eq!(s.stats.no_fix + out.len() as u64, 2);
    }
}
