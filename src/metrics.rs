//! Prometheus metrics of one server, kept in atomics and rendered by hand in the text exposition
//! format 0.0.4 at `GET /metrics` (issue 5; no `docs/METHOD.md` equations here).
//!
//! | metric | type | source |
//! | --- | --- | --- |
//! | `swarmloc_reports_accepted_total` | counter | [`Metrics::reports_accepted`] |
//! | `swarmloc_reports_rejected_total{reason}` | counter | [`Metrics::reports_rejected`] |
//! | `swarmloc_no_fix_total{reason}` | counter | [`Metrics::no_fix`] |
//! | `swarmloc_reports_duplicate_total` | counter | [`Metrics::reports_duplicate`]: reports already stored (same UAV, node, t), not stored or applied again |
//! | `swarmloc_batch_replays_total` | counter | [`Metrics::batch_replayed`]: retries of a batch id answered with the first answer |
//! | `swarmloc_batch_commit_seconds`, `swarmloc_batch_items` | histogram | [`Metrics::batch_committed`] |
//! | `swarmloc_engine_queue_depth` | gauge (set) | [`Metrics::engine_queue_depth`] |
//! | `swarmloc_cluster_partitions_owned` | gauge (set) | [`Metrics::partitions_owned`]: a cluster worker's partitions |
//! | `swarmloc_fixes_emitted_total` | counter | [`Metrics::fixes_emitted`] |
//! | `swarmloc_live_subscribers` | gauge (add delta) | [`Metrics::live_subscribers`] |
//! | `swarmloc_live_dropped_total` | counter | [`Metrics::live_dropped`] |
//! | `swarmloc_http_connections_refused_total` | counter | [`Metrics::http_connection_refused`]: connections over `--max-connections` |
//! | `swarmloc_ws_clients_dropped_total{endpoint}` | counter | [`Metrics::ws_client_dropped`]: WebSocket clients dropped for not reading (write timeout) |
//! | `swarmloc_node_reports_total{node}`, `swarmloc_node_last_heard_timestamp_seconds{node}`, `swarmloc_node_last_heard_age_seconds{node}`, `swarmloc_node_report_rate{node}` | counter, gauges | [`Metrics::node_heard`] |
//! | `swarmloc_node_clock_lead_seconds{node}`, `swarmloc_node_clock_ahead{node}` | gauges | [`Metrics::node_batch`]: the node's clock against the server's, flagged above 0.5 s |
//! | `swarmloc_node_reports_untracked_total` | counter | reports of nodes beyond the 10 000 tracked |
//! | `swarmloc_uavs_evicted_total` | counter | [`Metrics::uavs_evicted`]: idle UAVs whose filter was evicted (`--uav-idle-s`) |
//! | `swarmloc_database_bytes` | gauge (set) | [`Metrics::database_bytes`] |
//! | `process_resident_memory_bytes` | gauge | `VmRSS` of `/proc/self/status`, read at render |
//! | `swarmloc_sqlite_memory_bytes`, `swarmloc_sqlite_memory_highwater_bytes` | gauges | SQLite's own allocations (page caches, statements, schema), now and at their peak, read at render ([`crate::storage::sqlite_memory`]) |
//!
//! The age is the server's wall clock minus the last report time, clamped at 0; the rate is
//! reports per second over the last 10 whole seconds of server time.

mod histogram;
mod nodes;
mod render;

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex};
use std::time::{SystemTime, UNIX_EPOCH};

use histogram::{BATCH_ITEMS, COMMIT_SECONDS, Histogram};
pub(crate) use nodes::NodeStat;
use render::{escape_label, fmt_f64, header, single};

/// The content type of `GET /metrics`.
pub(crate) const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

#[derive(Debug)]
struct Inner {
    accepted: AtomicU64,
    duplicate: AtomicU64,
    replays: AtomicU64,
    rejected: LabelCounts,
    no_fix: LabelCounts,
    commit_seconds: Histogram,
    batch_items: Histogram,
    queue_depth: AtomicI64,
    partitions: AtomicI64,
    fixes: AtomicU64,
    subscribers: AtomicI64,
    dropped: AtomicU64,
    ws_dropped: LabelCounts,
    http_refused: AtomicU64,
    uavs_evicted: AtomicU64,
    nodes: nodes::Nodes,
    database_bytes: AtomicU64,
    mqtt_connected: AtomicI64,
    mqtt_messages: LabelCounts,
    mavlink_out: LabelCounts,
    mavlink_in: LabelCounts,
}

impl Default for Inner {
    fn default() -> Self {
        Inner {
            accepted: AtomicU64::new(0),
            duplicate: AtomicU64::new(0),
            replays: AtomicU64::new(0),
            rejected: LabelCounts::default(),
            no_fix: LabelCounts::default(),
            commit_seconds: Histogram::new(COMMIT_SECONDS),
            batch_items: Histogram::new(BATCH_ITEMS),
            queue_depth: AtomicI64::new(0),
            partitions: AtomicI64::new(0),
            fixes: AtomicU64::new(0),
            subscribers: AtomicI64::new(0),
            dropped: AtomicU64::new(0),
            ws_dropped: LabelCounts::default(),
            http_refused: AtomicU64::new(0),
            uavs_evicted: AtomicU64::new(0),
            nodes: nodes::Nodes::default(),
            database_bytes: AtomicU64::new(0),
            mqtt_connected: AtomicI64::new(0),
            mqtt_messages: LabelCounts::default(),
            mavlink_out: LabelCounts::default(),
            mavlink_in: LabelCounts::default(),
        }
    }
}

/// Counters, gauges and histograms of one server (cheap to clone).
#[derive(Debug, Clone, Default)]
pub struct Metrics {
    inner: Arc<Inner>,
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

impl Metrics {
    /// `n` reports (or IMU samples, node positions) committed.
    pub fn reports_accepted(&self, n: u64) {
        self.inner.accepted.fetch_add(n, Relaxed);
    }
    /// `n` reports of accepted batches were already stored (same UAV, node, t).
    pub fn reports_duplicate(&self, n: u64) {
        self.inner.duplicate.fetch_add(n, Relaxed);
    }
    /// A retry of a batch id was answered with its first answer, storing nothing.
    pub fn batch_replayed(&self) {
        self.inner.replays.fetch_add(1, Relaxed);
    }
    /// `n` items refused for `reason` (a short fixed word such as `validation`, `too_late`).
    pub fn reports_rejected(&self, reason: &'static str, n: u64) {
        self.inner.rejected.add(reason, n);
    }
    /// One transaction of `items` items committed in `seconds`.
    pub fn batch_committed(&self, items: u64, seconds: f64) {
        self.inner.commit_seconds.observe(seconds);
        self.inner.batch_items.observe(items as f64);
    }
    /// Sets the number of reports waiting for the engine.
    pub fn engine_queue_depth(&self, depth: i64) {
        self.inner.queue_depth.store(depth, Relaxed);
    }
    /// Partitions of the ingest stream this cluster worker owns now (`server::cluster`).
    pub fn partitions_owned(&self, n: usize) {
        self.inner.partitions.store(n as i64, Relaxed);
    }
    /// A fix was due for a UAV and none could be given, for `reason` (`NoFix::code`).
    pub fn no_fix(&self, reason: &'static str, n: u64) {
        self.inner.no_fix.add(reason, n);
    }
    pub fn fixes_emitted(&self, n: u64) {
        self.inner.fixes.fetch_add(n, Relaxed);
    }
    /// Adds `delta` (+1 on connect, −1 on disconnect) to the live subscriber count.
    pub fn live_subscribers(&self, delta: i64) {
        self.inner.subscribers.fetch_add(delta, Relaxed);
    }
    /// `n` live messages dropped for a lagging subscriber (or one dropped for not reading).
    pub fn live_dropped(&self, n: u64) {
        self.inner.dropped.fetch_add(n, Relaxed);
    }
    /// One connection refused: `--max-connections` were open.
    pub fn http_connection_refused(&self) {
        self.inner.http_refused.fetch_add(1, Relaxed);
    }
    /// One WebSocket client of `endpoint` (`live`, `ingest`) dropped: it did not read within the
    /// write timeout.
    /// `n` idle UAVs' filters evicted.
    pub fn uavs_evicted(&self, n: u64) {
        self.inner.uavs_evicted.fetch_add(n, Relaxed);
    }

    pub fn ws_client_dropped(&self, endpoint: &'static str) {
        self.inner.ws_dropped.add(endpoint, 1);
    }
    /// One report of `node` at time `t` accepted (hot path; see `metrics/nodes.rs`).
    pub fn node_heard(&self, node: &str, t: f64) {
        self.node_heard_n(node, 1, t);
    }
    /// `n` reports of `node`, the latest at time `t`: one call per node per batch.
    pub fn node_heard_n(&self, node: &str, n: u64, t: f64) {
        self.inner.nodes.heard(node, n, t, now() as u64);
    }
    /// A committed batch: `n` reports of `node`, the newest at time `t`; also times the node's
    /// clock against the server's (`clock_lead_s`).
    pub fn node_batch(&self, node: &str, n: u64, t: f64) {
        self.inner.nodes.batch(node, n, t, now());
    }
    /// The MQTT connection is up (`true`) or down.
    pub fn mqtt_connected(&self, up: bool) {
        self.inner.mqtt_connected.store(i64::from(up), Relaxed);
    }
    /// One MQTT message handled: `accepted`, `rejected` (published on the errors topic) or
    /// `retried` (not acknowledged: the broker delivers it again).
    pub fn mqtt_message(&self, outcome: &'static str) {
        self.inner.mqtt_messages.add(outcome, 1);
    }
    /// `n` MAVLink frames handed to the endpoints (`message`: `heartbeat`, `gps_input`,
    /// `odometry`), or lost because an endpoint's queue was full (`dropped`).
    pub fn mavlink_out(&self, message: &'static str, n: u64) {
        self.inner.mavlink_out.add(message, n);
    }
    /// MAVLink in: `n` samples `accepted` or `rejected`, or messages of an `unmapped` system id.
    pub fn mavlink_in(&self, outcome: &'static str, n: u64) {
        self.inner.mavlink_in.add(outcome, n);
    }
    /// Sets the size of the database files in bytes.
    pub fn database_bytes(&self, bytes: u64) {
        self.inner.database_bytes.store(bytes, Relaxed);
    }

    /// Statistics of every node heard, sorted by name (for `GET /api/v1/nodes`).
    pub fn node_stats(&self) -> Vec<NodeStat> {
        self.inner.nodes.snapshot(now() as u64)
    }
    /// Statistics of one node, if it has been heard.
    pub fn node_stat(&self, node: &str) -> Option<NodeStat> {
        self.inner.nodes.get(node, now() as u64)
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        self.render_at(now())
    }

    fn render_at(&self, now: f64) -> String {
        let m = &*self.inner;
        let mut out = String::with_capacity(4096);
        single(
            &mut out,
            "swarmloc_reports_accepted_total",
            "Items accepted and committed.",
            "counter",
            m.accepted.load(Relaxed),
        );
        single(
            &mut out,
            "swarmloc_reports_duplicate_total",
            "Reports of accepted batches already stored (same UAV, node and t): not stored or applied again.",
            "counter",
            m.duplicate.load(Relaxed),
        );
        single(
            &mut out,
            "swarmloc_batch_replays_total",
            "Retries of a batch id answered with the first answer, storing nothing.",
            "counter",
            m.replays.load(Relaxed),
        );
        m.rejected.render(&mut out, "swarmloc_reports_rejected_total", "Items refused, by reason.", "reason");
        m.no_fix.render(&mut out, "swarmloc_no_fix_total", "Fixes due that could not be given, by reason.", "reason");
        m.commit_seconds.render(&mut out, "swarmloc_batch_commit_seconds", "Time to commit one batch transaction.");
        m.batch_items.render(&mut out, "swarmloc_batch_items", "Items per committed batch transaction.");
        single(
            &mut out,
            "swarmloc_engine_queue_depth",
            "Reports waiting for the engine.",
            "gauge",
            m.queue_depth.load(Relaxed),
        );
        single(
            &mut out,
            "swarmloc_cluster_partitions_owned",
            "Partitions of the cluster's ingest stream this worker owns.",
            "gauge",
            m.partitions.load(Relaxed),
        );
        single(&mut out, "swarmloc_fixes_emitted_total", "Position fixes emitted.", "counter", m.fixes.load(Relaxed));
        single(
            &mut out,
            "swarmloc_live_subscribers",
            "Connected live WebSocket subscribers.",
            "gauge",
            m.subscribers.load(Relaxed),
        );
        single(
            &mut out,
            "swarmloc_live_dropped_total",
            "Live messages dropped for lagging subscribers.",
            "counter",
            m.dropped.load(Relaxed),
        );
        single(
            &mut out,
            "swarmloc_http_connections_refused_total",
            "HTTP connections refused because --max-connections were open.",
            "counter",
            m.http_refused.load(Relaxed),
        );
        single(
            &mut out,
            "swarmloc_uavs_evicted_total",
            "Idle UAVs whose filter state was evicted (--uav-idle-s).",
            "counter",
            m.uavs_evicted.load(Relaxed),
        );
        m.ws_dropped.render(
            &mut out,
            "swarmloc_ws_clients_dropped_total",
            "WebSocket clients dropped for not reading within the write timeout, by endpoint.",
            "endpoint",
        );

        let stats = m.nodes.snapshot(now as u64);
        // A node whose value is `None` (no finite report time yet) has no sample in that family.
        let labelled =
            |out: &mut String, name: &str, help: &str, kind: &str, value: &dyn Fn(&NodeStat) -> Option<String>| {
                header(out, name, help, kind);
                for s in &stats {
                    if let Some(v) = value(s) {
                        let _ = writeln!(out, "{name}{{node=\"{}\"}} {v}", escape_label(&s.node));
                    }
                }
            };
        labelled(&mut out, "swarmloc_node_reports_total", "Reports heard from each node.", "counter", &|s| {
            Some(s.reports.to_string())
        });
        labelled(
            &mut out,
            "swarmloc_node_last_heard_timestamp_seconds",
            "Time of the last report of each node (Unix seconds).",
            "gauge",
            &|s| s.last_heard_t.map(fmt_f64),
        );
        labelled(
            &mut out,
            "swarmloc_node_last_heard_age_seconds",
            "Seconds since the last report of each node.",
            "gauge",
            &|s| s.last_heard_t.map(|t| fmt_f64((now - t).max(0.0))),
        );
        labelled(
            &mut out,
            "swarmloc_node_report_rate",
            "Reports per second of each node over the last 10 s.",
            "gauge",
            &|s| Some(fmt_f64(s.reports_per_s)),
        );
        labelled(
            &mut out,
            "swarmloc_node_clock_lead_seconds",
            "How far each node's clock runs ahead of the server's (newest report time minus commit time, smoothed).",
            "gauge",
            &|s| s.clock_lead_s.map(fmt_f64),
        );
        labelled(
            &mut out,
            "swarmloc_node_clock_ahead",
            "1 when a node's clock leads the server's by more than 0.5 s.",
            "gauge",
            &|s| s.clock_lead_s.map(|_| u8::from(s.clock_ahead()).to_string()),
        );
        single(
            &mut out,
            "swarmloc_node_reports_untracked_total",
            "Reports of nodes beyond the tracked maximum.",
            "counter",
            m.nodes.overflow.load(Relaxed),
        );
        single(
            &mut out,
            "swarmloc_mqtt_connected",
            "1 while the MQTT ingestion is connected to its broker.",
            "gauge",
            m.mqtt_connected.load(Relaxed),
        );
        m.mqtt_messages.render(
            &mut out,
            "swarmloc_mqtt_messages_total",
            "MQTT messages handled, by outcome.",
            "outcome",
        );
        m.mavlink_out.render(
            &mut out,
            "swarmloc_mavlink_out_total",
            "MAVLink frames sent to the --mavlink-out endpoints by message (dropped: an endpoint's queue was full).",
            "message",
        );
        m.mavlink_in.render(
            &mut out,
            "swarmloc_mavlink_in_total",
            "MAVLink in: IMU samples accepted or rejected, and messages of unmapped system ids.",
            "outcome",
        );
        single(
            &mut out,
            "swarmloc_database_bytes",
            "Size of the database files.",
            "gauge",
            m.database_bytes.load(Relaxed),
        );
        if let Some(rss) = render::resident_memory_bytes() {
            single(&mut out, "process_resident_memory_bytes", "Resident memory of the server process.", "gauge", rss);
        }
        let sqlite = crate::storage::sqlite_memory();
        let help = "Memory held by SQLite's own allocator (page caches, prepared statements, schema).";
        single(&mut out, "swarmloc_sqlite_memory_bytes", help, "gauge", sqlite.used);
        let help = "The most memory SQLite's allocator has held since the start.";
        single(&mut out, "swarmloc_sqlite_memory_highwater_bytes", help, "gauge", sqlite.highwater);
        out
    }
}

/// A counter family with one label: a count per label value.
#[derive(Debug, Default)]
struct LabelCounts(Mutex<BTreeMap<&'static str, u64>>);

impl LabelCounts {
    fn add(&self, label: &'static str, n: u64) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()).entry(label).or_default() += n;
    }

    fn render(&self, out: &mut String, name: &str, help: &str, label: &str) {
        header(out, name, help, "counter");
        for (value, n) in self.0.lock().unwrap_or_else(|e| e.into_inner()).iter() {
            let _ = writeln!(out, "{name}{{{label}=\"{}\"}} {n}", escape_label(value));
        }
    }
}

#[cfg(test)]
mod tests;
