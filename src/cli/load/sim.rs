//! The swarm that `load` and `demo` send: the project's flight simulator
//! (`crate::trace::simulate`, docs/METHOD.md eq. 4–11) with the swarm's size and rate from the command
//! line and every other setting at its default (one moving relay node, IMU with barometer,
//! calibrated nodes).

use crate::trace::Trace;
use crate::trace::simulate::{SimConfig, simulate};

/// Options of the simulated swarm.
#[derive(Debug, Clone, PartialEq)]
pub struct SwarmSpec {
    pub uavs: usize,
    pub nodes: usize,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub seed: u64,
}

impl SwarmSpec {
    /// The simulator settings of this swarm.
    pub fn sim_config(&self) -> SimConfig {
        SimConfig {
            uavs: self.uavs,
            nodes: self.nodes,
            rate_hz: self.rate_hz,
            duration_s: self.duration_s,
            seed: self.seed,
            moving_node: true,
            ..SimConfig::default()
        }
    }
}

/// Simulate the swarm of `spec`.
pub fn simulated_trace(spec: &SwarmSpec) -> anyhow::Result<Trace> {
    simulate(&spec.sim_config()).map_err(|e| anyhow::anyhow!("simulating the swarm: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_swarm_has_the_asked_size_and_a_moving_node() {
        let spec = SwarmSpec { uavs: 3, nodes: 5, rate_hz: 5.0, duration_s: 4.0, seed: 9 };
        let t = simulated_trace(&spec).unwrap();
        assert_eq!((t.uavs.len(), t.nodes.len()), (3, 5));
        assert_eq!(t.nodes.iter().filter(|n| n.pos.is_none()).count(), 1);
        assert!(!t.node_track.is_empty() && !t.imu.is_empty());
        // 3 × 5 × 5 Hz × 4 s = 300 reports, less the lost ones.
        assert!((200..=320).contains(&t.rssi.len()), "{}", t.rssi.len());
        let bad = SwarmSpec { uavs: 0, ..spec };
        assert!(simulated_trace(&bad).unwrap_err().to_string().contains("uavs"));
    }
}
