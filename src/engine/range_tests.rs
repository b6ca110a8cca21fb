//! Tests of `engine/range.rs` through the `UavFilter` interface on small synthetic flights.

use super::*;
use crate::engine::MethodKind;
use crate::estimation::channel::Channel;
use crate::model::NodeSpec;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const NODES: [[f64; 3]; 4] = [[0.0, 0.0, 0.0], [40.0, 0.0, 0.0], [40.0, 40.0, 1.0], [0.0, 40.0, 0.5]];

fn table(config: &EngineConfig, gamma_declared: f64) -> NodeTable {
    let specs: Vec<NodeSpec> = NODES
        .iter()
        .enumerate()
        .map(|(i, p)| NodeSpec {
            node: format!("n{i}"),
            pos: Some(*p),
            p0_dbm: Some(-40.0),
            gamma: Some(gamma_declared),
        })
        .collect();
    NodeTable::new(&specs, config).unwrap()
}

/// The noise assumptions these tests were written against (σv 2, σφ 4 dB, T 5 s, q_d 16), pinned
/// so that the tests do not move with the product defaults of `NoiseParams`.
fn range_method(m: MethodKind) -> crate::engine::method::RangeMethod {
    match m.family() {
        crate::engine::method::Family::Range(r) => r,
        crate::engine::method::Family::Tight => panic!("{m} is not a range method"),
    }
}

fn config(method: MethodKind) -> EngineConfig {
    let noise = crate::estimation::params::NoiseParams { sigma_v_db: 2.0, sigma_phi_db: 4.0, tau_s: 5.0, q_d: 16.0 };
    EngineConfig { method, noise, ..EngineConfig::default() }
}

/// Fly a circle at 15 m height, 10 Hz per link; RSS with true γ `gamma` plus white noise `sv`.
/// Returns every fix error after 5 s (∞ for no fix).
fn fly(f: &mut RangeUav, nodes: &NodeTable, gamma: f64, sv: f64, secs: f64, gps_until: f64) -> Vec<f64> {
    fly_at(f, nodes, gamma, sv, secs, gps_until, 0.1)
}

fn fly_at(f: &mut RangeUav, nodes: &NodeTable, gamma: f64, sv: f64, secs: f64, gps_until: f64, w: f64) -> Vec<f64> {
    let ch = Channel::new(-40.0, gamma);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let nz = Normal::new(0.0, sv.max(1e-12)).unwrap();
    let mut errs = Vec::new();
    let steps = (secs * 10.0) as usize;
    for k in 0..steps {
        let t = k as f64 * 0.1;
        let pos = Vector3::new(20.0 + 10.0 * (w * t).cos(), 20.0 + 10.0 * (w * t).sin(), 15.0);
        let vel = Vector3::new(-w * 10.0 * (w * t).sin(), w * 10.0 * (w * t).cos(), 0.0);
        f.on_imu(nodes, t, vel, Some(15.0));
        if t < gps_until {
            f.on_gps(nodes, t, pos);
        }
        for (j, r) in NODES.iter().enumerate() {
            let tj = t + 0.01 * j as f64;
            let d = (pos - Vector3::from(*r)).norm();
            let est = f.on_rssi(nodes, tj, j as NodeIx, ch.rssi(d) + nz.sample(&mut rng)).unwrap();
            assert!(est.d_m.is_finite() && est.sigma_m > 0.0);
        }
        if t >= 5.0 {
            // A failed fix (a reason, no position) counts as an infinite error.
            errs.push(f.fix(nodes, t + 0.04).map_or(f64::INFINITY, |fix| (fix.pos - pos).norm()));
        }
    }
    errs
}

#[test]
fn every_method_positions_a_noiseless_flight() {
    for m in
        [MethodKind::Baseline, MethodKind::Ls, MethodKind::EkfWhite, MethodKind::EkfColored, MethodKind::EkfColoredImu]
    {
        let c = config(m);
        let nodes = table(&c, 2.0);
        let mut f = RangeUav::new(&c, 0, range_method(m));
        // Hovering (w = 0): noiseless ranges must give the position to solver precision.
        let errs = fly_at(&mut f, &nodes, 2.0, 0.0, 10.0, 0.0, 0.0);
        let worst = errs.iter().cloned().fold(0.0, f64::max);
        assert!(worst < 0.01, "{m}: worst error {worst} m");
        assert_eq!(f.numerical_resets(), 0);
    }
}

#[test]
fn too_few_and_stale_links_give_a_reason_not_a_position() {
    let c = config(MethodKind::EkfColored);
    let nodes = table(&c, 2.0);
    let mut f = RangeUav::new(&c, 0, range_method(MethodKind::EkfColored));
    assert_eq!(f.fix(&nodes, 0.0), Err(NoFix::TooFewLinks { have: 0, need: 3 }));
    // ≈ 32 m from every node: the point (20, 20, 15).
    f.on_rssi(&nodes, 0.0, 0, -70.0).unwrap();
    f.on_rssi(&nodes, 0.0, 1, -70.0).unwrap();
    assert_eq!(f.fix(&nodes, 0.1), Err(NoFix::TooFewLinks { have: 2, need: 3 }));
    f.on_rssi(&nodes, 0.2, 2, -70.0).unwrap();
    f.on_rssi(&nodes, 0.2, 3, -70.0).unwrap();
    assert!(f.fix(&nodes, 0.3).is_ok());
    // 1 s later links 0 and 1 are stale (timeout 1 s).
    assert_eq!(f.fix(&nodes, 1.15), Err(NoFix::TooFewLinks { have: 2, need: 3 }));
    // An unknown node index yields no estimate, and NaN RSS is refused.
    assert!(f.on_rssi(&nodes, 1.2, 9, -60.0).is_none());
    assert!(f.on_rssi(&nodes, 1.2, 0, f64::NAN).is_none());
}

#[test]
fn deterministic_for_every_method() {
    for m in
        [MethodKind::Baseline, MethodKind::Ls, MethodKind::EkfWhite, MethodKind::EkfColored, MethodKind::EkfColoredImu]
    {
        let c = EngineConfig { gamma: GammaMode::Adaptive, ..config(m) };
        let nodes = table(&c, 2.0);
        let mut a = RangeUav::new(&c, 0, range_method(m));
        let mut b = RangeUav::new(&c, 0, range_method(m));
        let ea = fly(&mut a, &nodes, 2.4, 2.0, 12.0, 4.0);
        let eb = fly(&mut b, &nodes, 2.4, 2.0, 12.0, 4.0);
        assert_eq!(ea, eb, "{m}");
    }
}

#[test]
fn adaptive_gamma_learns_the_true_exponent_during_gps() {
    // Nodes declare γ = 2.0, the channel has 2.8; with GPS for 20 s every link's γ is learnt.
    let c = EngineConfig { gamma: GammaMode::Adaptive, window_s: 2.0, ..config(MethodKind::Ls) };
    let nodes = table(&c, 2.0);
    let mut f = RangeUav::new(&c, 0, range_method(MethodKind::Ls));
    fly(&mut f, &nodes, 2.8, 1.0, 20.0, 20.0);
    for (j, l) in f.links.iter().enumerate() {
        let g = l.gamma.expect("γ fitted");
        assert!((g - 2.8).abs() < 0.1, "link {j}: γ {g}");
    }
    // Fixed γ keeps the declared (wrong) exponent and is clearly worse after GPS is gone.
    let fixed = EngineConfig { gamma: GammaMode::Fixed, ..c.clone() };
    let mut g = RangeUav::new(&fixed, 0, range_method(MethodKind::Ls));
    let e_fixed = fly(&mut g, &nodes, 2.8, 1.0, 40.0, 20.0);
    let mut h = RangeUav::new(&c, 0, range_method(MethodKind::Ls));
    let e_adapt = fly(&mut h, &nodes, 2.8, 1.0, 40.0, 20.0);
    // Median error over the last 15 s (no GPS since 20 s).
    let median = |v: &[f64]| {
        let mut w = v[v.len() - 150..].to_vec();
        w.sort_by(f64::total_cmp);
        w[75]
    };
    let (ma, mf) = (median(&e_adapt), median(&e_fixed));
    assert!(ma < 0.5 * mf, "adaptive {ma} vs fixed {mf}");
}

#[test]
fn imu_control_input_follows_the_line_of_sight() {
    let c = config(MethodKind::EkfColoredImu);
    let nodes = table(&c, 2.0);
    let mut f = RangeUav::new(&c, 0, range_method(MethodKind::EkfColoredImu));
    // No velocity, no position: ψ = 0.
    assert_eq!(f.control_input(Some(Vector3::zeros()), 0.0, 0.1), (0.0, 0.0));
    let pos = Vector3::new(30.0, 0.0, 0.0);
    f.on_gps(&nodes, 0.0, pos);
    f.on_imu(&nodes, 0.0, Vector3::new(2.0, 1.0, 0.0), None);
    // Node 0 at the origin: line of sight +x, so ψ = 2 m/s × 0.5 s.
    // Variance from the GPS σ (1 m, taken ×LOS_SIGMA_SCALE) over 30 m: (|v⊥| = 1 m/s · k/30 · 0.5 s)².
    let (psi, var) = f.control_input(Some(Vector3::zeros()), 0.0, 0.5);
    assert!((psi - 1.0).abs() < 1e-12);
    assert!((var - (LOS_SIGMA_SCALE * 0.5 / 30.0).powi(2)).abs() < 1e-15, "{var}");
    // Other methods never use ψ.
    let g = RangeUav::new(&config(MethodKind::EkfColored), 0, range_method(MethodKind::EkfColored));
    assert_eq!(g.control_input(Some(Vector3::zeros()), 0.0, 0.5), (0.0, 0.0));
}

/// Circle flight as [`fly_at`] (w = 0.3 rad/s, 3 m/s) with RSS noise `sv` and the IMU velocity
/// carrying the constant bias `bias`; GPS for the first `gps_until` s. Fix errors after 30 s.
fn fly_biased(f: &mut RangeUav, nodes: &NodeTable, sv: f64, secs: f64, gps_until: f64, bias: Vector3<f64>) -> Vec<f64> {
    let ch = Channel::new(-40.0, 2.0);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let nz = Normal::new(0.0, sv).unwrap();
    let w = 0.3;
    let mut errs = Vec::new();
    for k in 0..(secs * 10.0) as usize {
        let t = k as f64 * 0.1;
        let pos = Vector3::new(20.0 + 10.0 * (w * t).cos(), 20.0 + 10.0 * (w * t).sin(), 15.0);
        let vel = Vector3::new(-w * 10.0 * (w * t).sin(), w * 10.0 * (w * t).cos(), 0.0);
        f.on_imu(nodes, t, vel + bias, Some(15.0));
        if t < gps_until {
            f.on_gps(nodes, t, pos);
        }
        for (j, r) in NODES.iter().enumerate() {
            let d = (pos - Vector3::from(*r)).norm();
            f.on_rssi(nodes, t + 0.01 * j as f64, j as NodeIx, ch.rssi(d) + nz.sample(&mut rng)).unwrap();
        }
        if t >= 30.0 {
            errs.push(f.fix(nodes, t + 0.04).map_or(f64::INFINITY, |fix| (fix.pos - pos).norm()));
        }
    }
    errs
}

#[test]
fn imu_method_does_not_walk_away_with_a_biased_imu() {
    // 0.5 m/s of IMU velocity bias along x for 180 s without GPS (after 10 s with it): the
    // IMU-aided method must stay at least as good as the unaided coloured filter, and its error
    // must not grow over the flight (last minute vs the first minute after 30 s).
    let bias = Vector3::new(0.5, 0.0, 0.0);
    let run = |m: MethodKind| {
        let c = config(m);
        let nodes = table(&c, 2.0);
        let mut f = RangeUav::new(&c, 0, range_method(m));
        fly_biased(&mut f, &nodes, 2.0, 180.0, 10.0, bias)
    };
    let median = |v: &[f64]| {
        let mut w = v.to_vec();
        w.sort_by(f64::total_cmp);
        w[w.len() / 2]
    };
    let imu = run(MethodKind::EkfColoredImu);
    let col = run(MethodKind::EkfColored);
    let (first, last) = (median(&imu[..600]), median(&imu[imu.len() - 600..]));
    let (mi, mc) = (median(&imu), median(&col));
    println!("median error: imu {mi:.2} m (first minute {first:.2}, last {last:.2}), coloured {mc:.2} m");
    assert!(mi <= mc, "imu {mi} m vs coloured {mc} m");
    assert!(last < 2.0 * first.max(0.5), "imu error grows: {first} → {last} m");
}
