//! Plain data records shared by every layer: the fields of `docs/TRACE_FORMAT.md`, which are also the
//! JSON fields of the ingestion API (`docs/API.md`). No behaviour lives here.

use serde::{Deserialize, Serialize};

/// A reference node as declared in `nodes.csv` or `PUT /api/v1/nodes/{node}`.
///
/// `pos` is `None` for a node that moves (its positions arrive as [`NodePosition`]s).
/// `p0_dbm` (RSS at 1 m) and `gamma` (path-loss exponent) are `None` when not calibrated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeSpec {
    pub node: String,
    pub pos: Option<[f64; 3]>,
    pub p0_dbm: Option<f64>,
    pub gamma: Option<f64>,
}

/// One received message: node `node` heard UAV `uav` at time `t` with strength `rssi_dbm`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RssiReport {
    pub t: f64,
    pub uav: String,
    pub node: String,
    pub rssi_dbm: f64,
}

/// The UAV's own inertial estimate: ENU velocity (m/s) and optional barometric altitude (m, ENU z).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImuSample {
    pub t: f64,
    pub uav: String,
    pub vx: f64,
    pub vy: f64,
    pub vz: f64,
    pub alt: Option<f64>,
}

/// A trusted position of a UAV (its GPS still works), ENU metres: what the `tight` filter
/// calibrates the nodes' channels against.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GpsFix {
    pub t: f64,
    pub uav: String,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// A position of a moving reference node at time `t` (ENU metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodePosition {
    pub t: f64,
    pub node: String,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// WGS84 origin of the local ENU frame, from `trace.json` or the server configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Origin {
    pub lat: f64,
    pub lon: f64,
    pub alt: f64,
}
