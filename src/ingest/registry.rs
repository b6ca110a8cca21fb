//! The in-memory node registry: declared nodes (mirror of the `nodes` table, used to validate
//! reports without a database round trip) and, for a moving node, its latest known position (the
//! committed position with the largest `t`, restored from the database at start-up): `x, y, z`
//! and `position_t` with `moving: true`. Reception statistics (`last_heard_t`, `reports_per_s`,
//! the clock lead) live in one store, `metrics::nodes`, which [`Registry::snapshot`] reads.

use std::collections::BTreeMap;
use std::sync::{Arc, PoisonError, RwLock};

use serde::Serialize;

use crate::metrics::Metrics;
use crate::storage::NodeRecord;

#[derive(Debug)]
struct NodeState {
    record: NodeRecord,
    /// Latest known position of a moving node: (t, [x, y, z]).
    latest_pos: Option<(f64, [f64; 3])>,
}

impl NodeState {
    fn new(record: NodeRecord) -> Self {
        Self { record, latest_pos: None }
    }
}

/// A node as `GET /api/v1/nodes` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
#[schema(as = Node)]
pub struct NodeOut {
    #[schema(schema_with = crate::model::schema::node_id)]
    pub node: String,
    /// East, m; for a moving node its latest known position (null until it sent one).
    pub x: Option<f64>,
    /// North, m.
    pub y: Option<f64>,
    /// Up, m.
    pub z: Option<f64>,
    /// RSS at 1 m as declared, dBm (null: to be estimated).
    pub p0_dbm: Option<f64>,
    /// Path-loss exponent as declared (null: to be estimated).
    pub gamma: Option<f64>,
    /// Declared with x, y, z null: positions come from `POST /api/v1/nodes/{node}/positions`.
    pub moving: bool,
    /// Time of the position in `x, y, z` of a moving node (absent for fixed nodes and for a
    /// moving node that has not sent a position yet).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub position_t: Option<f64>,
    /// Time of the last report heard from this node; null if never.
    pub last_heard_t: Option<f64>,
    /// Reports per second over the last 10 s.
    pub reports_per_s: f64,
    /// How far the node's clock runs ahead of the server's (s; newest report time of a batch
    /// minus its commit time, smoothed): slightly negative when healthy. Absent until heard.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub clock_lead_s: Option<f64>,
    /// The clock leads the server's by more than 0.5 s: its reports carry times later than
    /// they were taken (the scheduler keeps them from delaying the other nodes).
    pub clock_ahead: bool,
    /// The engine's current estimate of the node's P0 and γ with their σ: the prior (declared,
    /// or the documented defaults when not declared) until GPS periods calibrate it.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub channel_estimate: Option<crate::engine::ChannelSummary>,
}

/// The item with the largest `t` of `positions` (the last of equal ones, as the database's
/// newest rowid), if any.
pub(crate) fn newest_position(positions: impl Iterator<Item = (f64, [f64; 3])>) -> Option<(f64, [f64; 3])> {
    positions.fold(None, |best, p| match best {
        Some(b) if b.0 > p.0 => Some(b),
        _ => Some(p),
    })
}

/// The registry (cheap to clone).
#[derive(Debug, Clone)]
pub struct Registry {
    nodes: Arc<RwLock<BTreeMap<String, NodeState>>>,
}

impl Registry {
    pub fn new(records: Vec<NodeRecord>) -> Self {
        let nodes = records.into_iter().map(|r| (r.node.clone(), NodeState::new(r))).collect();
        Self { nodes: Arc::new(RwLock::new(nodes)) }
    }

    /// `None`: unknown; `Some(moving)`.
    pub fn lookup(&self, node: &str) -> Option<bool> {
        self.nodes.read().unwrap_or_else(PoisonError::into_inner).get(node).map(|n| n.record.moving)
    }

    /// A membership test for the registered nodes among `names`, built under one lock (one
    /// allocation per distinct known name, not per report).
    pub fn known_all<'a>(&self, names: impl Iterator<Item = &'a str>) -> impl Fn(&str) -> bool {
        let guard = self.nodes.read().unwrap_or_else(PoisonError::into_inner);
        let mut known: std::collections::HashSet<String> = std::collections::HashSet::new();
        for n in names {
            if !known.contains(n) && guard.contains_key(n) {
                known.insert(n.to_owned());
            }
        }
        move |n: &str| known.contains(n)
    }

    /// The positions of the declared fixed nodes, but `except`'s (for the site's centre).
    pub fn fixed_positions(&self, except: Option<&str>) -> Vec<[f64; 3]> {
        let g = self.nodes.read().unwrap_or_else(PoisonError::into_inner);
        g.values()
            .filter(|s| Some(s.record.node.as_str()) != except)
            .filter_map(|s| match (s.record.moving, s.record.x, s.record.y, s.record.z) {
                (false, Some(x), Some(y), Some(z)) => Some([x, y, z]),
                _ => None,
            })
            .collect()
    }

    pub fn upsert(&self, record: NodeRecord) {
        let mut g = self.nodes.write().unwrap_or_else(PoisonError::into_inner);
        match g.get_mut(&record.node) {
            Some(s) => s.record = record,
            None => {
                g.insert(record.node.clone(), NodeState::new(record));
            }
        }
    }

    /// Record a committed position of moving `node` at time `t`: it becomes the node's latest
    /// known position unless one with a larger `t` is already known.
    pub fn moved(&self, node: &str, t: f64, pos: [f64; 3]) {
        if let Some(s) = self.nodes.write().unwrap_or_else(PoisonError::into_inner).get_mut(node)
            && s.latest_pos.is_none_or(|l| l.0 <= t)
        {
            s.latest_pos = Some((t, pos));
        }
    }

    /// Every declared node with its reception statistics from `metrics`.
    pub fn snapshot(&self, metrics: &Metrics) -> Vec<NodeOut> {
        let g = self.nodes.read().unwrap_or_else(PoisonError::into_inner);
        g.values()
            .map(|s| {
                let stat = metrics.node_stat(&s.record.node);
                let r = &s.record;
                let (pos, position_t) = match (r.moving, s.latest_pos) {
                    (true, Some((t, p))) => ([Some(p[0]), Some(p[1]), Some(p[2])], Some(t)),
                    _ => ([r.x, r.y, r.z], None),
                };
                NodeOut {
                    node: r.node.clone(),
                    x: pos[0],
                    y: pos[1],
                    z: pos[2],
                    p0_dbm: r.p0_dbm,
                    gamma: r.gamma,
                    moving: r.moving,
                    position_t,
                    last_heard_t: stat.as_ref().and_then(|st| st.last_heard_t),
                    reports_per_s: stat.as_ref().map_or(0.0, |st| st.reports_per_s),
                    clock_lead_s: stat.as_ref().and_then(|st| st.clock_lead_s),
                    clock_ahead: stat.as_ref().is_some_and(|st| st.clock_ahead()),
                    channel_estimate: None,
                }
            })
            .collect()
    }
}
