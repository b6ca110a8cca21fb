//! The engine: per-UAV and per-link filter state behind one causal streaming API.
//!
//! Inputs are pushed in time order ([`Input`]); outputs are range estimates (per report) and
//! fixes (on demand, [`Engine::fix`]). The server feeds it report by report; `evaluate` is a loop
//! over the very same calls (see `crate::eval`), so the live path and the replay path are one.
//!
//! Ids are interned: nodes get a [`NodeIx`] when the engine is built (or when added), UAVs a
//! [`UavIx`] the first time they are seen. The hot path works on indices only.

pub(crate) mod link_filter;
pub(crate) mod method;
pub(crate) mod node_links;
pub(crate) mod nodes;
pub mod range;
pub mod schedule;
pub(crate) mod tight;

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use method::{GammaMode, MethodKind};
pub use nodes::{ChannelSummary, NodeIx, NodeTable, SiteSummary};

use crate::estimation::channel_est::ChannelPrior;
use crate::estimation::params::NoiseParams;
use crate::estimation::tight::{InnovationStats, TightParams};
use crate::model::NodeSpec;

/// Index of a UAV inside one [`Engine`].
pub type UavIx = u32;

/// Engine configuration: which method, how γ is handled, noise parameters and fix rules.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EngineConfig {
    pub method: MethodKind,
    pub gamma: GammaMode,
    pub noise: NoiseParams,
    /// Window M of the least-squares ranging and of adaptive γ, in seconds of data.
    pub window_s: f64,
    /// A link counts as fresh for a fix when its last report is at most this old (s).
    pub link_timeout_s: f64,
    /// Fewest fresh links for a fix (3 needs an altitude or yields the above-the-nodes solution).
    pub min_links: usize,
    /// P0 (dBm) assumed for a node whose `p0_dbm` is unknown.
    pub default_p0_dbm: f64,
    /// γ assumed for a node whose `gamma` is unknown.
    pub default_gamma: f64,
    /// Tuning of the `tight` filter (motion model, gates, IMU/baro models); documented defaults.
    #[serde(default)]
    pub tight: TightParams,
    /// Priors and drift of the per-node channel estimates (`tight` self-calibration).
    #[serde(default)]
    pub channel: ChannelPrior,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            method: MethodKind::Tight,
            gamma: GammaMode::Fixed,
            noise: NoiseParams::default(),
            window_s: 1.0,
            link_timeout_s: 1.0,
            min_links: 3,
            default_p0_dbm: -40.0,
            default_gamma: 2.0,
            tight: TightParams::default(),
            channel: ChannelPrior::default(),
        }
    }
}

/// One input, in time order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    /// Node `node` heard UAV `uav` at `t` with `rssi_dbm`.
    Rssi { t: f64, uav: UavIx, node: NodeIx, rssi_dbm: f64 },
    /// The UAV's inertial velocity (ENU m/s) and optional barometric altitude (m).
    Imu { t: f64, uav: UavIx, vel: Vector3<f64>, alt: Option<f64> },
    /// A moving reference node's position.
    NodePos { t: f64, node: NodeIx, pos: Vector3<f64> },
    /// A trusted position of the UAV (GPS still working; `evaluate --calibrate-seconds`).
    Gps { t: f64, uav: UavIx, pos: Vector3<f64> },
}

impl Input {
    pub fn t(&self) -> f64 {
        match *self {
            Input::Rssi { t, .. } | Input::Imu { t, .. } | Input::NodePos { t, .. } | Input::Gps { t, .. } => t,
        }
    }
}

/// The range estimate of one link after a report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RangeEstimate {
    pub t: f64,
    pub uav: UavIx,
    pub node: NodeIx,
    pub d_m: f64,
    pub sigma_m: f64,
}

/// A position fix of one UAV.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    pub t: f64,
    pub uav: UavIx,
    /// ENU position (m).
    pub pos: Vector3<f64>,
    /// Position covariance (m²), symmetric positive (semi-)definite.
    pub cov: Matrix3<f64>,
    /// Number of links that contributed.
    pub links: u32,
    /// Geometric dilution of precision of those links (NaN-free; `f64::INFINITY` never stored).
    pub gdop: f64,
    pub method: MethodKind,
    /// ENU velocity (m/s) and its covariance ((m/s)²), for the methods that estimate it
    /// (`tight`); `None` for the range methods.
    pub velocity: Option<(Vector3<f64>, Matrix3<f64>)>,
}

impl Fix {
    /// Covariance as docs/API.md's `[sxx, syy, szz, sxy, sxz, syz]`.
    pub fn cov6(&self) -> [f64; 6] {
        cov6(&self.cov)
    }
}

/// A symmetric 3×3 matrix as docs/API.md's `[sxx, syy, szz, sxy, sxz, syz]`.
pub fn cov6(c: &Matrix3<f64>) -> [f64; 6] {
    [c[(0, 0)], c[(1, 1)], c[(2, 2)], c[(0, 1)], c[(0, 2)], c[(1, 2)]]
}

/// Why a UAV has no fix at a given time: a reason, never a made-up position.
#[derive(Debug, Clone, PartialEq, Error, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum NoFix {
    #[error("too few fresh links: {have} of {need}")]
    TooFewLinks { have: usize, need: usize },
    #[error("geometry is singular or degenerate")]
    SingularGeometry,
    #[error("solver did not converge")]
    NotConverged,
    #[error("filter not yet initialised")]
    NotInitialised,
    #[error("numerical failure: {0}")]
    Numerical(String),
    #[error("method {0} is not available")]
    Unavailable(&'static str),
}

/// The schema of a method name: one of [`MethodKind::ALL`]'s names.
pub fn method_schema() -> utoipa::openapi::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    ObjectBuilder::new()
        .schema_type(Type::String)
        .enum_values(Some(MethodKind::ALL.map(MethodKind::name)))
        .description(Some("The positioning method that made the fix."))
        .build()
}

impl NoFix {
    /// Every [`NoFix::code`], in declaration order.
    pub const CODES: [&'static str; 6] =
        ["too_few_links", "singular_geometry", "not_converged", "not_initialised", "numerical", "unavailable"];

    /// The reason as a short label (`too_few_links`, ...), as in the JSON of `evaluate`.
    pub fn code(&self) -> &'static str {
        match self {
            NoFix::TooFewLinks { .. } => "too_few_links",
            NoFix::SingularGeometry => "singular_geometry",
            NoFix::NotConverged => "not_converged",
            NoFix::NotInitialised => "not_initialised",
            NoFix::Numerical(_) => "numerical",
            NoFix::Unavailable(_) => "unavailable",
        }
    }
}

/// Errors in using the engine (as opposed to [`NoFix`], which is a normal outcome).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EngineError {
    #[error("unknown node index {0}")]
    UnknownNode(NodeIx),
    #[error("unknown UAV index {0}")]
    UnknownUav(UavIx),
    #[error("node {node:?}: {problem}")]
    BadNode { node: String, problem: String },
}

/// Per-UAV filter: one implementation per method family. Object-safe; one box per UAV.
pub trait UavFilter: Send {
    /// Apply one RSSI report; return the link's range estimate after it (implied range for
    /// filters without range states), or `None` when the link has none yet.
    fn on_rssi(&mut self, nodes: &NodeTable, t: f64, node: NodeIx, rssi_dbm: f64) -> Option<RangeEstimate>;
    /// Apply an inertial velocity / barometric altitude sample.
    fn on_imu(&mut self, nodes: &NodeTable, t: f64, vel: Vector3<f64>, alt: Option<f64>);
    /// Apply a trusted position (GPS working): used to calibrate links / initialise.
    fn on_gps(&mut self, nodes: &NodeTable, t: f64, pos: Vector3<f64>);
    /// The position at time `t` from everything pushed so far (never from later data).
    fn fix(&mut self, nodes: &NodeTable, t: f64) -> Result<Fix, NoFix>;
    /// What the last input taught about a node's channel, for the engine to apply to the shared
    /// estimate (`NodeEntry::estimate`) of every UAV; `None` for methods that do not calibrate.
    fn take_channel_obs(&mut self) -> Option<ChannelObs> {
        None
    }
    /// The whiteness check of the filter's RSS innovations, for filters that update on RSS
    /// directly (`tight`); `None` for the others.
    fn innovations(&self) -> Option<InnovationStats> {
        None
    }
}

/// One report as evidence about a node's channel: RSS `rssi_dbm` at distance `d_m` with error
/// variance `r_db2` (white noise, correlated shadowing and the uncertainty of `d_m` together).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelObs {
    pub t: f64,
    pub node: NodeIx,
    pub d_m: f64,
    pub rssi_dbm: f64,
    pub r_db2: f64,
}

/// Owns the node table and one filter per UAV; the causal streaming API.
pub struct Engine {
    config: EngineConfig,
    nodes: NodeTable,
    uav_names: Vec<String>,
    uav_index: HashMap<String, UavIx>,
    uavs: Vec<Box<dyn UavFilter>>,
    /// Channel evidence applied here, kept for other engines when [`Engine::share_channel_obs`]
    /// is on (the server's shards share their node estimates this way).
    shared_obs: Option<Vec<ChannelObs>>,
    /// Per UAV index: the node of that name, when the "UAV" is a reference node heard by others.
    link_tx: Vec<Option<NodeIx>>,
    /// Indices of evicted UAVs ([`Engine::evict_uav`]), given to the next new UAVs: the
    /// engine holds as many filters as UAVs were ever live at once, not as names ever seen.
    free: Vec<UavIx>,
    node_links: node_links::NodeLinks,
}

impl Engine {
    /// Build an engine over the given nodes.
    pub fn new(config: EngineConfig, nodes: &[NodeSpec]) -> Result<Self, EngineError> {
        let table = NodeTable::new(nodes, &config)?;
        Ok(Self {
            config,
            nodes: table,
            uav_names: Vec::new(),
            uav_index: HashMap::new(),
            uavs: Vec::new(),
            shared_obs: None,
            link_tx: Vec::new(),
            free: Vec::new(),
            node_links: node_links::NodeLinks::default(),
        })
    }

    pub fn config(&self) -> &EngineConfig {
        &self.config
    }

    /// Keep every piece of channel evidence this engine applies, for [`Engine::take_shared_obs`]:
    /// several engines over the same nodes (the server's shards) then calibrate one another.
    pub fn share_channel_obs(&mut self) {
        self.shared_obs.get_or_insert_with(Vec::new);
    }

    /// The channel evidence applied since the last call (empty unless sharing is on).
    pub fn take_shared_obs(&mut self) -> Vec<ChannelObs> {
        self.shared_obs.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// Apply channel evidence produced here, keeping it for the other engines when sharing.
    fn record_channel_obs(&mut self, obs: ChannelObs) {
        self.nodes.apply_channel_obs(&obs);
        if let Some(v) = self.shared_obs.as_mut() {
            v.push(obs);
        }
    }

    /// Apply channel evidence that another engine's UAVs produced.
    pub fn apply_foreign_obs(&mut self, obs: &[ChannelObs]) {
        for o in obs {
            self.nodes.apply_channel_obs(o);
        }
    }

    /// The whiteness check of UAV `uav`'s RSS innovations, or `None` when its method has none.
    pub fn uav_innovations(&self, uav: UavIx) -> Option<InnovationStats> {
        self.uavs.get(uav as usize)?.innovations()
    }

    /// Number of UAVs the engine has seen (indices `0..n`).
    pub fn uavs_seen(&self) -> usize {
        self.uavs.len()
    }

    /// The whiteness check of the RSS innovations pooled over every UAV, or `None` when the
    /// method has none.
    pub fn innovations(&self) -> Option<InnovationStats> {
        let mut out: Option<InnovationStats> = None;
        for u in &self.uavs {
            if let Some(s) = u.innovations() {
                out.get_or_insert_with(InnovationStats::default).merge(&s);
            }
        }
        out
    }

    pub fn nodes(&self) -> &NodeTable {
        &self.nodes
    }

    /// Add or replace a node (server: `PUT /api/v1/nodes/{node}`); returns its index.
    pub fn upsert_node(&mut self, spec: &NodeSpec) -> Result<NodeIx, EngineError> {
        let ix = self.nodes.upsert(spec, &self.config)?;
        if let Some(&u) = self.uav_index.get(&spec.node) {
            self.link_tx[u as usize] = Some(ix);
        }
        Ok(ix)
    }

    pub fn node_ix(&self, name: &str) -> Option<NodeIx> {
        self.nodes.index(name)
    }

    /// The index of UAV `name`, registering it (with a fresh filter) on first sight.
    pub fn uav_ix(&mut self, name: &str) -> UavIx {
        if let Some(&ix) = self.uav_index.get(name) {
            return ix;
        }
        if let Some(ix) = self.free.pop() {
            let i = ix as usize;
            self.uav_names[i] = name.to_owned();
            self.uav_index.insert(name.to_owned(), ix);
            self.uavs[i] = method::new_filter(&self.config, ix);
            self.link_tx[i] = self.nodes.index(name);
            return ix;
        }
        let ix = self.uavs.len() as UavIx;
        self.uav_names.push(name.to_owned());
        self.uav_index.insert(name.to_owned(), ix);
        self.uavs.push(method::new_filter(&self.config, ix));
        self.link_tx.push(self.nodes.index(name));
        ix
    }

    /// Forget UAV `ix` (its name, its filter's state); its index goes to the next new UAV, and
    /// the name, when it comes back, starts a fresh filter. The caller (the scheduler) must hold
    /// no input of it. Returns the name, `None` when `ix` is not a UAV in use.
    pub fn evict_uav(&mut self, ix: UavIx) -> Option<String> {
        let i = ix as usize;
        let name = std::mem::take(self.uav_names.get_mut(i)?);
        if self.uav_index.remove(&name).is_none() {
            self.uav_names[i] = name;
            return None;
        }
        // The smallest filter there is until the index is given again.
        self.uavs[i] = method::new_filter(&self.config, ix);
        self.link_tx[i] = None;
        self.free.push(ix);
        Some(name)
    }

    /// UAVs in use (seen and not evicted).
    pub fn uavs_live(&self) -> usize {
        self.uav_index.len()
    }

    pub fn uav_name(&self, ix: UavIx) -> Option<&str> {
        self.uav_names.get(ix as usize).map(String::as_str).filter(|n| !n.is_empty())
    }

    /// Push one input (in time order). Returns the range estimate an RSSI report produced.
    pub fn push(&mut self, input: &Input) -> Result<Option<RangeEstimate>, EngineError> {
        match *input {
            Input::Rssi { t, uav, node, rssi_dbm } => {
                if node as usize >= self.nodes.len() {
                    return Err(EngineError::UnknownNode(node));
                }
                let f = self.uavs.get_mut(uav as usize).ok_or(EngineError::UnknownUav(uav))?;
                if let Some(tx) = self.link_tx[uav as usize] {
                    // A node heard by a node: channel evidence only (`node_links`).
                    let noise = self.config.noise;
                    if let Some(obs) = self.node_links.on_report(&self.nodes, &noise, t, tx, node, rssi_dbm) {
                        self.record_channel_obs(obs);
                    }
                    return Ok(None);
                }
                let est = f.on_rssi(&self.nodes, t, node, rssi_dbm);
                if let Some(obs) = f.take_channel_obs() {
                    self.record_channel_obs(obs);
                }
                Ok(est)
            }
            Input::Imu { t, uav, vel, alt } => {
                let f = self.uavs.get_mut(uav as usize).ok_or(EngineError::UnknownUav(uav))?;
                f.on_imu(&self.nodes, t, vel, alt);
                Ok(None)
            }
            Input::NodePos { t, node, pos } => {
                self.nodes.push_position(node, t, pos)?;
                Ok(None)
            }
            Input::Gps { t, uav, pos } => {
                let f = self.uavs.get_mut(uav as usize).ok_or(EngineError::UnknownUav(uav))?;
                f.on_gps(&self.nodes, t, pos);
                Ok(None)
            }
        }
    }

    /// The fix of `uav` at time `t` from everything pushed so far.
    pub fn fix(&mut self, uav: UavIx, t: f64) -> Result<Fix, NoFix> {
        if self.link_tx.get(uav as usize).is_some_and(Option::is_some) {
            return Err(NoFix::Unavailable("a reference node: its reports calibrate the channel"));
        }
        match self.uavs.get_mut(uav as usize) {
            Some(f) => f.fix(&self.nodes, t),
            None => Err(NoFix::NotInitialised),
        }
    }
}
