//! The `tight` method: one filter per UAV on position and velocity plus a coloured bias per link,
//! updated directly by every RSSI report. (Skeleton: to be written.)

use nalgebra::Vector3;

use super::{EngineConfig, Fix, NoFix, NodeIx, NodeTable, RangeEstimate, UavFilter, UavIx};

pub struct TightUav {
    _uav: UavIx,
}

impl TightUav {
    pub fn new(_config: &EngineConfig, uav: UavIx) -> Self {
        Self { _uav: uav }
    }
}

impl UavFilter for TightUav {
    fn on_rssi(&mut self, _nodes: &NodeTable, _t: f64, _node: NodeIx, _rssi_dbm: f64) -> Option<RangeEstimate> {
        None
    }
    fn on_imu(&mut self, _nodes: &NodeTable, _t: f64, _vel: Vector3<f64>, _alt: Option<f64>) {}
    fn on_gps(&mut self, _nodes: &NodeTable, _t: f64, _pos: Vector3<f64>) {}
    fn fix(&mut self, _nodes: &NodeTable, _t: f64) -> Result<Fix, NoFix> {
        Err(NoFix::Unavailable("tight"))
    }
}
