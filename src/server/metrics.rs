//! Prometheus metrics. (Skeleton: the interface the server relies on; to be written.)

use axum::Router;

/// Counters, gauges and histograms of one server (cheap to clone).
#[derive(Debug, Clone, Default)]
pub struct Metrics {}

impl Metrics {
    pub fn reports_accepted(&self, _n: u64) {}
    pub fn reports_rejected(&self, _reason: &'static str, _n: u64) {}
    pub fn batch_committed(&self, _items: u64, _seconds: f64) {}
    pub fn engine_queue_depth(&self, _depth: i64) {}
    pub fn fixes_emitted(&self, _n: u64) {}
    pub fn live_subscribers(&self, _delta: i64) {}
    pub fn live_dropped(&self, _n: u64) {}
    pub fn node_heard(&self, _node: &str, _t: f64) {}
    pub fn database_bytes(&self, _bytes: u64) {}

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        String::new()
    }
}

/// `GET /metrics`.
pub fn router(_metrics: Metrics) -> Router {
    Router::new()
}
