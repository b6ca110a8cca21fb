//! Links between reference nodes: a report whose `uav` is the name of a declared node with a known
//! position is a node hearing another node, at a distance both positions give. Such a report
//! calibrates the receiving node's channel (`NodeEntry::estimate`) and feeds no UAV filter.
//!
//! Honesty about correlation: between two nodes that do not move, the shadowing φ is one draw
//! (the same geometry for every report), so a thousand reports of the pair say little more than
//! one. Each pair therefore contributes one observation — the mean of its first
//! [`PAIR_REPORTS`] reports, with variance `(σv² + 1/12)/n + σφ²` — and again only when its
//! distance has changed by more than [`PAIR_MOVE_SHARE`] (a moving relay node reaches new
//! geometry, a new draw of φ).

use std::collections::HashMap;

use super::{ChannelObs, NodeIx, NodeTable};
use crate::estimation::params::NoiseParams;

/// Reports of a node pair averaged into one calibration observation.
pub(crate) const PAIR_REPORTS: u32 = 20;
/// Relative change of a pair's distance after which it counts as a new observation.
pub(crate) const PAIR_MOVE_SHARE: f64 = 0.2;

#[derive(Debug, Clone, Copy, Default)]
struct Pair {
    sum: f64,
    n: u32,
    /// Distance of the observation being accumulated, and of the last one applied.
    d: f64,
    applied_d: Option<f64>,
}

/// The node-to-node reports seen by one engine.
#[derive(Debug, Clone, Default)]
pub(crate) struct NodeLinks {
    pairs: HashMap<(NodeIx, NodeIx), Pair>,
}

impl NodeLinks {
    /// A report of node `tx` heard by node `rx` at `t`: the calibration observation it completes,
    /// if any. Reports where either position is unknown are ignored (nothing to calibrate with).
    pub(crate) fn on_report(
        &mut self,
        nodes: &NodeTable,
        noise: &NoiseParams,
        t: f64,
        tx: NodeIx,
        rx: NodeIx,
        rssi_dbm: f64,
    ) -> Option<ChannelObs> {
        if tx == rx || !(t.is_finite() && rssi_dbm.is_finite()) {
            return None;
        }
        let d = (nodes.position_at(tx, t)? - nodes.position_at(rx, t)?).norm();
        if !(d.is_finite() && d > 0.0) {
            return None;
        }
        let p = self.pairs.entry((tx, rx)).or_default();
        if let Some(a) = p.applied_d
            && (d - a).abs() <= PAIR_MOVE_SHARE * a
        {
            return None; // the same geometry: nothing new
        }
        if p.n > 0 && (d - p.d).abs() > PAIR_MOVE_SHARE * p.d {
            *p = Pair { applied_d: p.applied_d, ..Pair::default() };
        }
        if p.n == 0 {
            p.d = d;
        }
        p.sum += rssi_dbm;
        p.n += 1;
        if p.n < PAIR_REPORTS {
            return None;
        }
        let n = f64::from(p.n);
        let obs = ChannelObs {
            t,
            node: rx,
            d_m: p.d,
            rssi_dbm: p.sum / n,
            r_db2: (noise.sigma_v_db.powi(2) + 1.0 / 12.0) / n + noise.sigma_phi_db.powi(2),
        };
        *p = Pair { applied_d: Some(p.d), ..Pair::default() };
        Some(obs)
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use crate::engine::{Engine, EngineConfig, Input, NoFix};
    use crate::estimation::channel::Channel;
    use crate::model::NodeSpec;

    fn node(name: &str, pos: [f64; 3]) -> NodeSpec {
        NodeSpec { node: name.into(), pos: Some(pos), p0_dbm: None, gamma: None }
    }

    #[test]
    fn a_static_pair_is_one_observation_and_calibrates_the_receiver() {
        let nodes = [node("a", [0.0, 0.0, 1.0]), node("b", [30.0, 0.0, 1.0]), node("c", [0.0, 8.0, 1.0])];
        let mut e = Engine::new(EngineConfig::default(), &nodes).unwrap();
        let truth = Channel::new(-50.0, 2.5);
        let (a, b, c) = (e.uav_ix("a"), e.node_ix("b").unwrap(), e.node_ix("c").unwrap());
        let mut k = 0u32;
        for step in 0..1000 {
            let t = f64::from(step) * 0.1;
            for (rx, d) in [(b, 30.0), (c, 8.0)] {
                // Deterministic ±1 dB pattern in place of white noise.
                k = k.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                let y = truth.rssi(d) + if k & 1 == 0 { 1.0 } else { -1.0 };
                assert_eq!(e.push(&Input::Rssi { t, uav: a, node: rx, rssi_dbm: y }).unwrap(), None);
            }
        }
        for (rx, d) in [(b, 30.0), (c, 8.0)] {
            let est = &e.nodes().get(rx).unwrap().estimate;
            // 1000 reports of one static geometry: one observation, not a thousand.
            assert_eq!(est.updates, 1, "{est:?}");
            // Its mean RSS at the pair's distance is pinned to about σφ (2 dB), not to 0.06 dB.
            let s = est.rssi_variance(d).sqrt();
            assert!((1.9..3.0).contains(&s), "σ at {d} m: {s}");
            let err = (est.channel().rssi(d) - truth.rssi(d)).abs();
            assert!(err < 3.0 * s, "mean RSS off by {err} dB, σ {s}");
        }
        // The node "a" is no UAV: it gets no fix, with the reason.
        assert!(matches!(e.fix(a, 50.0), Err(NoFix::Unavailable(_))));
    }

    #[test]
    fn a_moving_relay_gives_a_new_observation_per_new_geometry() {
        let relay = NodeSpec { node: "relay".into(), pos: None, p0_dbm: None, gamma: None };
        let mut e = Engine::new(EngineConfig::default(), &[node("g", [0.0, 0.0, 0.0]), relay]).unwrap();
        let (g, r) = (e.node_ix("g").unwrap(), e.uav_ix("relay"));
        let ch = Channel::new(-45.0, 2.2);
        for step in 0..600 {
            let t = f64::from(step) * 0.1;
            let pos = Vector3::new(10.0 + t, 0.0, 20.0); // 22 m … 73 m from g
            e.push(&Input::NodePos { t, node: e.node_ix("relay").unwrap(), pos }).unwrap();
            e.push(&Input::Rssi { t, uav: r, node: g, rssi_dbm: ch.rssi(pos.norm()) }).unwrap();
        }
        let n = e.nodes().get(g).unwrap().estimate.updates;
        // The distance grows by 20 % every few seconds: several observations, far fewer than 600.
        assert!((3..=20).contains(&n), "{n} observations");
    }
}
