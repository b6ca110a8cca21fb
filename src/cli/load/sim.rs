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

/// The flight played forward, then backward in time, so that a loop over it ends where it
/// started (the demo loops its flight; a plain loop would jump every UAV and the relay back to
/// the start). A row at `t` is repeated at `2·t_end − t + gap` (`gap` one mean report interval),
/// with IMU velocities negated; truth and node tracks are mirrored alike.
pub fn palindrome(trace: &Trace) -> Trace {
    let times = trace.rssi.iter().map(|r| r.t).chain(trace.imu.iter().map(|r| r.t));
    let times = times.chain(trace.node_track.iter().map(|r| r.t)).chain(trace.truth.iter().map(|r| r.t));
    let (t0, t1) = times.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), t| (a.min(t), b.max(t)));
    if !(t0.is_finite() && t1.is_finite()) {
        return trace.clone();
    }
    let gap = ((t1 - t0) / trace.rssi.len().max(1) as f64).clamp(1e-3, 1.0);
    let back = |t: f64| 2.0 * t1 - t + gap;
    let mut out = trace.clone();
    out.rssi.extend(trace.rssi.iter().rev().map(|r| crate::trace::RssiRow { t: back(r.t), ..*r }));
    out.imu.extend(trace.imu.iter().rev().map(|r| crate::trace::ImuRow {
        t: back(r.t),
        vel: [-r.vel[0], -r.vel[1], -r.vel[2]],
        ..*r
    }));
    for (dst, src) in [(&mut out.node_track, &trace.node_track), (&mut out.truth, &trace.truth)] {
        dst.extend(src.iter().rev().map(|r| crate::trace::PosRow { t: back(r.t), ..*r }));
    }
    for v in [&mut out.node_track, &mut out.truth] {
        v.sort_by(|a, b| a.t.total_cmp(&b.t));
    }
    out.rssi.sort_by(|a, b| a.t.total_cmp(&b.t));
    out.imu.sort_by(|a, b| a.t.total_cmp(&b.t));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The palindrome ends where it started: each UAV's last truth row and the relay's last
    /// position are the first ones, the second half is the first reversed, velocities negated.
    #[test]
    fn the_palindrome_ends_where_it_started() {
        let spec = SwarmSpec { uavs: 2, nodes: 4, rate_hz: 5.0, duration_s: 6.0, seed: 3 };
        let t = simulated_trace(&spec).unwrap();
        let p = palindrome(&t);
        assert_eq!(p.rssi.len(), 2 * t.rssi.len());
        assert_eq!(p.imu.len(), 2 * t.imu.len());
        assert!(p.rssi.windows(2).all(|w| w[0].t <= w[1].t));
        for u in 0..2u32 {
            let rows: Vec<_> = p.truth.iter().filter(|r| r.id == u).collect();
            assert_eq!(rows.first().unwrap().pos, rows.last().unwrap().pos, "UAV {u}");
        }
        let relay: Vec<_> = p.node_track.iter().collect();
        assert_eq!(relay.first().unwrap().pos, relay.last().unwrap().pos);
        let (first, last) = (t.imu[0], *p.imu.last().unwrap());
        assert_eq!(last.vel, [-first.vel[0], -first.vel[1], -first.vel[2]]);
        assert!(last.t > t.imu.last().unwrap().t);
    }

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
