//! Shared helpers of the integration tests: a small synthetic trace built in memory (log-distance
//! channel, Gauss–Markov shadowing, white noise, IMU velocity and altitude, truth).
#![allow(dead_code)]

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use swarmloc::model::NodeSpec;
use swarmloc::trace::{ImuRow, PosRow, RssiRow, Trace};

/// A synthetic swarm: `uavs` UAVs circling over `nodes` ground nodes, reports at `rate_hz` per
/// link for `duration_s`, deterministic for `seed`.
pub fn synth_trace(uavs: usize, nodes: usize, rate_hz: f64, duration_s: f64, seed: u64) -> Trace {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let white = Normal::new(0.0, 2.0).unwrap();
    let (sigma_phi, t_corr) = (3.0, 5.0);
    let dt = 1.0 / rate_hz;
    let a = (-dt / t_corr).exp();
    let drive = Normal::new(0.0, sigma_phi * (1.0f64 - a * a).sqrt()).unwrap();
    let node_specs: Vec<NodeSpec> = (0..nodes)
        .map(|j| {
            let ang = j as f64 / nodes as f64 * std::f64::consts::TAU;
            NodeSpec {
                node: format!("n{j}"),
                pos: Some([40.0 * ang.cos(), 40.0 * ang.sin(), if j % 2 == 0 { 0.0 } else { 6.0 }]),
                p0_dbm: Some(-40.0 - j as f64),
                gamma: Some(2.2),
            }
        })
        .collect();
    let mut tr =
        Trace { nodes: node_specs.clone(), uavs: (0..uavs).map(|i| format!("uav{i}")).collect(), ..Default::default() };
    let steps = (duration_s * rate_hz) as usize;
    let mut phi = vec![0.0f64; uavs * nodes];
    let pos = |i: usize, t: f64| {
        let w = 0.05 + 0.01 * i as f64;
        let r = 15.0 + 3.0 * i as f64;
        [r * (w * t).cos(), r * (w * t).sin(), 20.0 + 2.0 * (0.1 * t).sin()]
    };
    let vel = |i: usize, t: f64| {
        let w = 0.05 + 0.01 * i as f64;
        let r = 15.0 + 3.0 * i as f64;
        [-r * w * (w * t).sin(), r * w * (w * t).cos(), 0.2 * (0.1 * t).cos()]
    };
    for k in 0..steps {
        let t = k as f64 * dt;
        for i in 0..uavs {
            let p = pos(i, t);
            tr.truth.push(PosRow { t, id: i as u32, pos: p });
            tr.imu.push(ImuRow { t, uav: i as u32, vel: vel(i, t), alt: Some(p[2] + 0.5) });
            for (j, n) in node_specs.iter().enumerate() {
                // Links report a little after the truth time, staggered per node.
                let tj = t + 0.001 * (j + 1) as f64;
                let np = n.pos.unwrap();
                let d = ((p[0] - np[0]).powi(2) + (p[1] - np[1]).powi(2) + (p[2] - np[2]).powi(2)).sqrt();
                let f = &mut phi[i * nodes + j];
                *f = a * *f + drive.sample(&mut rng);
                let y = n.p0_dbm.unwrap() - 10.0 * 2.2 * d.log10() + *f + white.sample(&mut rng);
                tr.rssi.push(RssiRow { t: tj, uav: i as u32, node: j as u32, rssi_dbm: y.round() });
            }
        }
    }
    tr
}

/// The rows of `trace` with `t ≤ cut` (same nodes and UAVs).
pub fn truncate(trace: &Trace, cut: f64) -> Trace {
    Trace {
        rssi: trace.rssi.iter().filter(|r| r.t <= cut).copied().collect(),
        imu: trace.imu.iter().filter(|r| r.t <= cut).copied().collect(),
        truth: trace.truth.iter().filter(|r| r.t <= cut).copied().collect(),
        node_track: trace.node_track.iter().filter(|r| r.t <= cut).copied().collect(),
        ..trace.clone()
    }
}

/// Path of a test data trace.
pub fn data(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

/// Checks the JSON shape of issue 3 exactly: names, nesting and value types.
pub fn assert_shape(v: &serde_json::Value, methods: &[swarmloc::engine::MethodKind]) {
    assert!(v["trace"].is_string(), "trace: {v}");
    let ms = v["methods"].as_object().expect("methods object");
    assert_eq!(ms.len(), methods.len());
    let num_or_null = |x: &serde_json::Value| x.is_number() || x.is_null();
    for m in methods {
        let e = &ms[m.name()];
        for k in ["p50_m", "p80_m", "p95_m", "rmse_m"] {
            assert!(num_or_null(&e["range"][k]), "{m} range.{k}: {e}");
            assert!(num_or_null(&e["position"][k]), "{m} position.{k}: {e}");
        }
        assert!(e["range"]["n"].is_u64() && e["position"]["n"].is_u64(), "{m}: {e}");
        assert!(num_or_null(&e["position"]["availability"]), "{m}: {e}");
        assert!(e["reports_per_s"].as_f64().is_some_and(|r| r > 0.0), "{m}: {e}");
    }
}
