//! Range methods (`baseline`, `ls`, `ekf-white`, `ekf-colored`, `ekf-colored-imu`): one range
//! filter per link, then weighted multilateration. (Skeleton: to be written.)

use nalgebra::Vector3;

use super::{EngineConfig, Fix, MethodKind, NoFix, NodeIx, NodeTable, RangeEstimate, UavFilter, UavIx};

pub struct RangeUav {
    _uav: UavIx,
    _method: MethodKind,
}

impl RangeUav {
    pub fn new(_config: &EngineConfig, uav: UavIx, method: MethodKind) -> Self {
        Self { _uav: uav, _method: method }
    }
}

impl UavFilter for RangeUav {
    fn on_rssi(&mut self, _nodes: &NodeTable, _t: f64, _node: NodeIx, _rssi_dbm: f64) -> Option<RangeEstimate> {
        None
    }
    fn on_imu(&mut self, _nodes: &NodeTable, _t: f64, _vel: Vector3<f64>, _alt: Option<f64>) {}
    fn on_gps(&mut self, _nodes: &NodeTable, _t: f64, _pos: Vector3<f64>) {}
    fn fix(&mut self, _nodes: &NodeTable, _t: f64) -> Result<Fix, NoFix> {
        Err(NoFix::Unavailable("range methods"))
    }
}
