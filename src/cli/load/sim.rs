//! The swarm that `load` and `demo` send: a [`Trace`] of `uavs` UAVs and `nodes` reference nodes
//! (one of them moving) reporting at `rate_hz`.
//!
//! INTERIM: until `crate::trace::simulate::simulate` lands on main this builds a plain trace
//! itself — UAVs on circles over a ring of nodes, RSSI from the log-distance model of NOTES.md
//! eq. 1 (P0 = −40 dBm, γ = 2, σ = 2 dB white), IMU velocity with 0.05 m/s noise and barometric
//! altitude with 0.3 m noise. It is replaced by a call to the project's simulator.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::model::NodeSpec;
use crate::trace::{ImuRow, PosRow, RssiRow, Trace};

/// Options of the simulated swarm.
#[derive(Debug, Clone, PartialEq)]
pub struct SwarmSpec {
    pub uavs: usize,
    pub nodes: usize,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub seed: u64,
}

/// Build the trace of `spec`.
pub fn simulated_trace(spec: &SwarmSpec) -> anyhow::Result<Trace> {
    if spec.uavs == 0 || spec.nodes < 3 {
        anyhow::bail!("a swarm needs at least 1 UAV and 3 nodes (got {} UAVs, {} nodes)", spec.uavs, spec.nodes);
    }
    if !(spec.rate_hz.is_finite() && spec.rate_hz > 0.0 && spec.duration_s.is_finite() && spec.duration_s > 0.0) {
        anyhow::bail!(
            "--rate and the simulated duration must be positive (got {} Hz, {} s)",
            spec.rate_hz,
            spec.duration_s
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let noise = Normal::new(0.0, 2.0)?;
    let vel_noise = Normal::new(0.0, 0.05)?;
    let alt_noise = Normal::new(0.0, 0.3)?;
    let ring = 60.0 + 10.0 * spec.nodes as f64;
    let moving = spec.nodes - 1;
    let nodes: Vec<NodeSpec> = (0..spec.nodes)
        .map(|j| {
            let a = j as f64 / spec.nodes as f64 * std::f64::consts::TAU;
            NodeSpec {
                node: format!("gs-{}", j + 1),
                pos: (j != moving).then(|| [ring * a.cos(), ring * a.sin(), 2.0 + (j % 3) as f64]),
                p0_dbm: Some(-40.0),
                gamma: Some(2.0),
            }
        })
        .collect();
    // Each UAV: circle centre, radius, angular speed, phase, altitude.
    let flights: Vec<[f64; 6]> = (0..spec.uavs)
        .map(|_| {
            let r = rng.random_range(0.2..0.7) * ring;
            let speed = rng.random_range(3.0..8.0); // m/s
            let dir = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            [
                rng.random_range(-0.2..0.2) * ring,
                rng.random_range(-0.2..0.2) * ring,
                r,
                dir * speed / r,
                rng.random_range(0.0..std::f64::consts::TAU),
                rng.random_range(10.0..40.0),
            ]
        })
        .collect();
    let pos_of = |f: &[f64; 6], t: f64| {
        let a = f[4] + f[3] * t;
        ([f[0] + f[2] * a.cos(), f[1] + f[2] * a.sin(), f[5] + 3.0 * (0.2 * t + f[4]).sin()], a)
    };
    let node_at = |j: usize, t: f64| -> [f64; 3] {
        match nodes[j].pos {
            Some(p) => p,
            None => [ring * (0.9 + 0.1 * (0.05 * t).cos()), 30.0 * (0.05 * t).sin(), 2.0],
        }
    };
    let steps = (spec.duration_s * spec.rate_hz).round().max(1.0) as usize;
    let dt = 1.0 / spec.rate_hz;
    let mut trace =
        Trace { nodes: nodes.clone(), uavs: (1..=spec.uavs).map(|k| format!("uav-{k}")).collect(), ..Trace::default() };
    trace.rssi.reserve(steps * spec.uavs * spec.nodes);
    for s in 0..steps {
        let t = s as f64 * dt;
        trace.node_track.push(PosRow { t, id: moving as u32, pos: node_at(moving, t) });
        for (k, f) in flights.iter().enumerate() {
            // Reports of one UAV spread over the step, node by node.
            let (p, a) = pos_of(f, t);
            for j in 0..spec.nodes {
                let tj = t + dt * (k * spec.nodes + j) as f64 / (spec.uavs * spec.nodes) as f64;
                let q = node_at(j, tj);
                let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt().max(0.5);
                let rssi = -40.0 - 20.0 * d.log10() + noise.sample(&mut rng);
                trace.rssi.push(RssiRow { t: tj, uav: k as u32, node: j as u32, rssi_dbm: rssi.clamp(-129.0, 19.0) });
            }
            let v = f[2] * f[3];
            let vel = [
                -v * a.sin() + vel_noise.sample(&mut rng),
                v * a.cos() + vel_noise.sample(&mut rng),
                0.6 * (0.2 * t + f[4]).cos() + vel_noise.sample(&mut rng),
            ];
            trace.imu.push(ImuRow { t, uav: k as u32, vel, alt: Some(p[2] + alt_noise.sample(&mut rng)) });
            trace.truth.push(PosRow { t, id: k as u32, pos: p });
        }
    }
    trace.rssi.sort_by(|a, b| a.t.total_cmp(&b.t));
    Ok(trace)
}
