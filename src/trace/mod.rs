//! Traces: the CSV folder format of `../shared/TRACE_FORMAT.md` — reading with errors that name
//! file, line and column; writing; and the flight simulator that produces them.
//!
//! Ids are interned while reading: `nodes[i]` is node `i` in every row, and the engine built from
//! `nodes` in this order gives node `i` the same `NodeIx`. `uavs[k]` is UAV `k` (order of first
//! appearance in `rssi.csv`).

pub mod read;
pub mod simulate;
pub mod write;

use std::path::PathBuf;

use crate::model::NodeSpec;

/// One RSSI row with interned ids.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RssiRow {
    pub t: f64,
    pub uav: u32,
    pub node: u32,
    pub rssi_dbm: f64,
}

/// One IMU row with interned ids.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuRow {
    pub t: f64,
    pub uav: u32,
    pub vel: [f64; 3],
    pub alt: Option<f64>,
}

/// One position row (truth of a UAV, or track of a moving node) with an interned id.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosRow {
    pub t: f64,
    /// UAV index for truth rows, node index for node-track rows.
    pub id: u32,
    pub pos: [f64; 3],
}

/// A whole trace in memory.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    /// Folder it was read from (empty for a trace built in memory).
    pub dir: PathBuf,
    pub nodes: Vec<NodeSpec>,
    pub uavs: Vec<String>,
    pub node_track: Vec<PosRow>,
    pub rssi: Vec<RssiRow>,
    pub imu: Vec<ImuRow>,
    pub truth: Vec<PosRow>,
    /// `trace.json`, or `null`.
    pub meta: serde_json::Value,
}

pub use read::{TraceError, load};
pub use write::write;
