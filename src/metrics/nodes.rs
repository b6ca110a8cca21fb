//! Per-node statistics on the hot path: reports heard, the last report time and the report rate.
//!
//! `heard` runs once per accepted report (≥ 100 000/s), so a known node costs one read lock of an
//! `RwLock<HashMap>` looked up by `&str` (no allocation) and three atomic updates; only the first
//! report of a node takes the write lock. The rate uses a ring of one-second slots, each one
//! `AtomicU64` packing (second, count), so concurrent updates are exact without a lock.

use std::collections::HashMap;
use std::sync::RwLock;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

/// Whole seconds the report rate is averaged over (the seconds before the current one).
pub(super) const RATE_WINDOW_S: u64 = 10;
const SLOTS: usize = RATE_WINDOW_S as usize + 2;
/// Most nodes tracked; reports of further nodes are counted in `overflow` instead.
pub(super) const MAX_NODES: usize = 10_000;

/// A snapshot of one node's statistics (for `/metrics` and for `GET /api/v1/nodes`).
#[derive(Debug, Clone, PartialEq)]
pub struct NodeStat {
    pub node: String,
    /// Reports heard since the server started.
    pub reports: u64,
    /// The largest report time `t` heard (Unix seconds on the nodes' clock); `None` until a
    /// finite time is heard.
    pub last_heard_t: Option<f64>,
    /// Reports per second over the last [`RATE_WINDOW_S`] whole seconds of server time (fewer
    /// if the node was first heard more recently; 0 within its first second).
    pub reports_per_s: f64,
    /// How far the node's clock runs ahead of the server's (s): the newest report time of each
    /// committed batch minus the server clock at commit, smoothed over batches. A healthy node is
    /// slightly negative (its batching and the network); `None` until a batch is timed.
    pub clock_lead_s: Option<f64>,
}

/// A node whose clock leads the server's by more than this (s) is flagged `clock_ahead`.
pub(super) const CLOCK_AHEAD_FLAG_S: f64 = 0.5;

impl NodeStat {
    /// The node's clock runs ahead of the server's by more than [`CLOCK_AHEAD_FLAG_S`].
    pub fn clock_ahead(&self) -> bool {
        self.clock_lead_s.is_some_and(|l| l > CLOCK_AHEAD_FLAG_S)
    }
}

#[derive(Debug)]
struct NodeStats {
    reports: AtomicU64,
    last_t_bits: AtomicU64,
    /// Smoothed clock lead (f64 bits; NaN until timed).
    lead_bits: AtomicU64,
    first_sec: u64,
    /// `(second << 32) | count`, indexed by `second % SLOTS`.
    slots: [AtomicU64; SLOTS],
}

impl NodeStats {
    fn new(now_s: u64) -> Self {
        NodeStats {
            reports: AtomicU64::new(0),
            last_t_bits: AtomicU64::new(f64::NEG_INFINITY.to_bits()),
            lead_bits: AtomicU64::new(f64::NAN.to_bits()),
            first_sec: now_s,
            slots: std::array::from_fn(|_| AtomicU64::new(0)),
        }
    }

    fn lead(&self, lead: f64) {
        if lead.is_finite() {
            let _ = self.lead_bits.fetch_update(Relaxed, Relaxed, |bits| {
                let old = f64::from_bits(bits);
                Some((if old.is_nan() { lead } else { 0.8 * old + 0.2 * lead }).to_bits())
            });
        }
    }

    fn clock_lead(&self) -> Option<f64> {
        Some(f64::from_bits(self.lead_bits.load(Relaxed))).filter(|l| l.is_finite())
    }

    fn stat(&self, node: &str, now_s: u64) -> NodeStat {
        NodeStat {
            node: node.to_string(),
            reports: self.reports.load(Relaxed),
            last_heard_t: self.last_t(),
            reports_per_s: self.rate(now_s),
            clock_lead_s: self.clock_lead(),
        }
    }

    fn record(&self, n: u64, t: f64, now_s: u64) {
        self.reports.fetch_add(n, Relaxed);
        if t.is_finite() {
            let _ = self
                .last_t_bits
                .fetch_update(Relaxed, Relaxed, |bits| (t > f64::from_bits(bits)).then_some(t.to_bits()));
        }
        let sec = now_s & 0xFFFF_FFFF;
        let slot = &self.slots[(now_s % SLOTS as u64) as usize];
        let n = n.min(0xFFFF_FFFF);
        let _ = slot.fetch_update(Relaxed, Relaxed, |packed| {
            let count = if packed >> 32 == sec { (packed & 0xFFFF_FFFF).saturating_add(n).min(0xFFFF_FFFF) } else { n };
            Some((sec << 32) | count)
        });
    }

    fn rate(&self, now_s: u64) -> f64 {
        let seconds = now_s.saturating_sub(self.first_sec).min(RATE_WINDOW_S);
        if seconds == 0 {
            return 0.0;
        }
        let total: u64 = (1..=seconds)
            .map(|back| {
                let s = now_s - back;
                let packed = self.slots[(s % SLOTS as u64) as usize].load(Relaxed);
                if packed >> 32 == s & 0xFFFF_FFFF { packed & 0xFFFF_FFFF } else { 0 }
            })
            .sum();
        total as f64 / seconds as f64
    }

    fn last_t(&self) -> Option<f64> {
        Some(f64::from_bits(self.last_t_bits.load(Relaxed))).filter(|t| t.is_finite())
    }
}

/// Every node heard, by name.
#[derive(Debug, Default)]
pub(super) struct Nodes {
    map: RwLock<HashMap<Box<str>, NodeStats>>,
    pub(super) overflow: AtomicU64,
}

impl Nodes {
    /// `n` reports of `node`, the latest at time `t`, received at server second `now_s`.
    pub(super) fn heard(&self, node: &str, n: u64, t: f64, now_s: u64) {
        self.with(node, n, now_s, |s| s.record(n, t, now_s));
    }

    /// A committed batch of `n` reports of `node` whose newest has time `t`, committed at
    /// server time `now` (Unix s): counts them and times the node's clock.
    pub(super) fn batch(&self, node: &str, n: u64, t: f64, now: f64) {
        let now_s = now as u64;
        self.with(node, n, now_s, |s| {
            s.record(n, t, now_s);
            s.lead(t - now);
        });
    }

    fn with(&self, node: &str, n: u64, now_s: u64, f: impl Fn(&NodeStats)) {
        {
            let map = self.map.read().unwrap_or_else(|e| e.into_inner());
            if let Some(stats) = map.get(node) {
                f(stats);
                return;
            }
        }
        let mut map = self.map.write().unwrap_or_else(|e| e.into_inner());
        if !map.contains_key(node) && map.len() >= MAX_NODES {
            self.overflow.fetch_add(n, Relaxed);
            return;
        }
        f(map.entry(node.into()).or_insert_with(|| NodeStats::new(now_s)));
    }

    /// Snapshots of every node, sorted by name, at server second `now_s`.
    pub(super) fn snapshot(&self, now_s: u64) -> Vec<NodeStat> {
        let map = self.map.read().unwrap_or_else(|e| e.into_inner());
        let mut out: Vec<NodeStat> = map.iter().map(|(node, s)| s.stat(node, now_s)).collect();
        out.sort_by(|a, b| a.node.cmp(&b.node));
        out
    }

    /// One node's snapshot.
    pub(super) fn get(&self, node: &str, now_s: u64) -> Option<NodeStat> {
        let map = self.map.read().unwrap_or_else(|e| e.into_inner());
        map.get(node).map(|s| s.stat(node, now_s))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_last_heard_and_rate_over_whole_seconds() {
        let nodes = Nodes::default();
        let t0 = 1_765_620_000;
        // 5 reports/s for 20 s, one call per report, with times out of order inside a second
        for s in 0..20u64 {
            for k in 0..5u64 {
                let t = (t0 + s) as f64 + [0.4, 0.0, 0.8, 0.2, 0.6][k as usize];
                nodes.heard("gs-a", 1, t, t0 + s);
            }
        }
        let snap = nodes.get("gs-a", t0 + 20).unwrap();
        assert_eq!(snap.reports, 100);
        assert_eq!(snap.last_heard_t, Some((t0 + 19) as f64 + 0.8));
        assert_eq!(snap.reports_per_s, 5.0);
        // half a second into the next second, the current partial second is not counted
        nodes.heard("gs-a", 3, (t0 + 20) as f64, t0 + 20);
        assert_eq!(nodes.get("gs-a", t0 + 20).unwrap().reports_per_s, 5.0);
        assert_eq!(nodes.get("gs-a", t0 + 21).unwrap().reports_per_s, 4.8, "(9·5 + 3) / 10");
        // silent for a while: the rate decays to 0, stale slots are not counted again
        assert_eq!(nodes.get("gs-a", t0 + 40).unwrap().reports_per_s, 0.0);
        assert_eq!(nodes.get("gs-a", t0 + 40 + SLOTS as u64).unwrap().reports_per_s, 0.0);
    }

    #[test]
    fn a_new_node_is_averaged_over_the_seconds_it_has_been_heard() {
        let nodes = Nodes::default();
        nodes.heard("b", 10, 1.0, 100);
        assert_eq!(nodes.get("b", 100).unwrap().reports_per_s, 0.0, "no whole second yet");
        nodes.heard("b", 10, 2.0, 101);
        assert_eq!(nodes.get("b", 102).unwrap().reports_per_s, 10.0);
        assert!(nodes.get("nope", 102).is_none());
        nodes.heard("b", 1, f64::NAN, 102);
        assert_eq!(nodes.get("b", 102).unwrap().last_heard_t, Some(2.0), "a NaN time is not a last-heard time");
        nodes.heard("c", 1, f64::NAN, 102);
        assert_eq!(nodes.get("c", 102).unwrap().last_heard_t, None);
    }

    #[test]
    fn a_clock_running_ahead_is_seen_and_flagged() {
        let nodes = Nodes::default();
        let now = 1_765_620_000.0;
        for k in 0..20 {
            let at = now + f64::from(k) * 0.1;
            nodes.batch("ok", 5, at - 0.03, at);
            nodes.batch("fast", 5, at + 4.9 - 0.03, at);
        }
        let ok = nodes.get("ok", now as u64 + 2).unwrap();
        let fast = nodes.get("fast", now as u64 + 2).unwrap();
        assert!((ok.clock_lead_s.unwrap() + 0.03).abs() < 1e-6 && !ok.clock_ahead(), "{ok:?}");
        assert!((fast.clock_lead_s.unwrap() - 4.87).abs() < 1e-6 && fast.clock_ahead(), "{fast:?}");
        assert_eq!(fast.reports, 100);
        nodes.heard("untimed", 1, now, now as u64);
        assert_eq!(nodes.get("untimed", now as u64).unwrap().clock_lead_s, None);
    }

    #[test]
    fn node_count_is_bounded() {
        let nodes = Nodes::default();
        for i in 0..MAX_NODES + 5 {
            nodes.heard(&format!("n{i}"), 2, 1.0, 1);
        }
        assert_eq!(nodes.snapshot(2).len(), MAX_NODES);
        assert_eq!(nodes.overflow.load(Relaxed), 10);
        nodes.heard("n0", 1, 1.0, 1);
        assert_eq!(nodes.get("n0", 2).unwrap().reports, 3, "known nodes still count");
    }
}
