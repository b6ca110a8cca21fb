//! Traces: the CSV folder format of `docs/TRACE_FORMAT.md` — reading with errors that name
//! file, line and column; writing; and the flight simulator that produces them.
//!
//! Ids are interned while reading: `nodes[i]` is node `i` in every row, and the engine built from
//! `nodes` in this order gives node `i` the same `NodeIx`. `uavs[k]` is UAV `k` (order of first
//! appearance in `rssi.csv`).
//!
//! Rows keep their file order: `load` checks time order within each link (rssi), UAV (imu,
//! truth) and node (node_track) only. `simulate` emits every table in global time order.

mod csv;
mod flight;
pub mod read;
mod sim_config;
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
    /// `gps.csv`: trusted positions of UAVs while their GPS worked (same columns as truth.csv),
    /// pushed to the filters as GPS; what `export` writes for `POST /api/v1/gps`.
    pub gps: Vec<PosRow>,
    /// `trace.json`, or `null`.
    pub meta: serde_json::Value,
}

impl Trace {
    /// Index of the node named `name`.
    pub fn node_index(&self, name: &str) -> Option<u32> {
        self.nodes.iter().position(|n| n.node == name).map(|i| i as u32)
    }

    /// Index of the UAV named `name`.
    pub fn uav_index(&self, name: &str) -> Option<u32> {
        self.uavs.iter().position(|u| u == name).map(|i| i as u32)
    }

    /// The rows of `rows` (truth or node track) that belong to `id`, in their (time) order.
    pub fn rows_of(rows: &[PosRow], id: u32) -> Vec<PosRow> {
        rows.iter().filter(|r| r.id == id).copied().collect()
    }

    /// Position of node `node` at time `t`: its fixed position, or its track interpolated
    /// linearly in time (held constant before the first and after the last row). `None` for an
    /// unknown node or a moving node without track rows. Scans the whole track: for tests and
    /// one-off look-ups; hot loops should use [`interpolate`] on [`Trace::rows_of`].
    pub fn node_position_at(&self, node: u32, t: f64) -> Option<[f64; 3]> {
        let spec = self.nodes.get(node as usize)?;
        if let Some(p) = spec.pos {
            return Some(p);
        }
        interpolate(&Self::rows_of(&self.node_track, node), t)
    }
}

/// Linear interpolation in time of one id's rows (sorted by time, as `load` guarantees), held
/// constant outside their time span; `None` when `track` is empty.
pub fn interpolate(track: &[PosRow], t: f64) -> Option<[f64; 3]> {
    let first = track.first()?;
    let i = track.partition_point(|r| r.t <= t);
    if i == 0 {
        return Some(first.pos);
    }
    if i == track.len() {
        return Some(track[i - 1].pos);
    }
    let (a, b) = (&track[i - 1], &track[i]);
    let w = if b.t > a.t { (t - a.t) / (b.t - a.t) } else { 1.0 };
    Some(std::array::from_fn(|k| a.pos[k] + (b.pos[k] - a.pos[k]) * w))
}

pub use read::{TraceError, load};
pub use write::write;
