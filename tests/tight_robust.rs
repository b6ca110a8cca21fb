//! Determinism, causality, silence, slot recycling and degenerate input of the `tight` method.

mod tight_support;

use nalgebra::Vector3;
use swarmloc::engine::{Engine, Fix, Input, NoFix};
use swarmloc::model::NodeSpec;
use tight_support::*;

/// (time, position and API covariance of the fix, if any).
type Track = Vec<(f64, Option<(Vector3<f64>, [f64; 6])>)>;

fn all_fixes(sim: &Sim, inputs: &[Input]) -> Track {
    let mut e = Engine::new(config(&sim.cfg), &sim.specs).unwrap();
    e.uav_ix("u0");
    let mut out = Vec::new();
    let mut i = 0;
    for k in 1..=(sim.cfg.duration_s * 10.0) as usize {
        let tq = k as f64 * 0.1;
        while i < inputs.len() && inputs[i].t() <= tq {
            e.push(&inputs[i]).unwrap();
            i += 1;
        }
        out.push((tq, e.fix(0, tq).ok().map(|f| (f.pos, f.cov6()))));
    }
    out
}

#[test]
fn deterministic() {
    let sim = simulate(SimCfg {
        duration_s: 40.0,
        fade_prob: 0.02,
        imu_hz: 10.0,
        baro_offset: Some(0.5),
        ..SimCfg::default()
    });
    let a = all_fixes(&sim, &sim.inputs);
    let b = all_fixes(&sim, &sim.inputs);
    assert!(a.iter().filter(|(_, f)| f.is_some()).count() > 300);
    assert_eq!(a, b);
}

#[test]
fn causal_fixes_do_not_depend_on_later_data() {
    let sim = simulate(SimCfg { duration_s: 40.0, fade_prob: 0.02, ..SimCfg::default() });
    let full = all_fixes(&sim, &sim.inputs);
    for cut in [5.05, 17.3, 33.0] {
        let part: Vec<Input> = sim.inputs.iter().copied().filter(|i| i.t() <= cut).collect();
        let trunc = all_fixes(&sim, &part);
        let n = full.iter().filter(|(t, _)| *t <= cut).count();
        assert!(n > 10);
        assert_eq!(full[..n], trunc[..n], "fixes up to {cut} s changed when later data were removed");
    }
}

#[test]
fn fix_does_not_change_the_state() {
    // Asking fixes at odd times (and ahead of the data) must not change what later reports see.
    let sim = simulate(SimCfg { duration_s: 30.0, ..SimCfg::default() });
    let mut a = Engine::new(config(&sim.cfg), &sim.specs).unwrap();
    let mut b = Engine::new(config(&sim.cfg), &sim.specs).unwrap();
    a.uav_ix("u0");
    b.uav_ix("u0");
    for (k, inp) in sim.inputs.iter().enumerate() {
        a.push(inp).unwrap();
        b.push(inp).unwrap();
        if k % 7 == 0 {
            let _ = b.fix(0, inp.t() + 0.37);
            let _ = b.fix(0, inp.t() - 1.0);
        }
    }
    assert_eq!(a.fix(0, 30.0).map(|f| (f.pos, f.cov)), b.fix(0, 30.0).map(|f| (f.pos, f.cov)));
}

#[test]
fn silence_gives_no_fix_then_reinitialises() {
    let sim = simulate(SimCfg { duration_s: 60.0, ..SimCfg::default() });
    let gapped: Vec<Input> = sim.inputs.iter().copied().filter(|i| !(20.0..30.0).contains(&i.t())).collect();
    let fixes = all_fixes(&sim, &gapped);
    let at = |t: f64| fixes.iter().find(|(tq, _)| (tq - t).abs() < 1e-9).unwrap().1;
    assert!(at(19.9).is_some());
    assert!(at(21.0).is_some(), "a short gap coasts");
    assert!(at(25.0).is_none(), "a long silence must give no fix, not a stale extrapolation");
    assert!(at(35.0).is_some(), "the filter re-initialises after the gap");
    let mut e = Engine::new(config(&sim.cfg), &sim.specs).unwrap();
    e.uav_ix("u0");
    assert!(matches!(e.fix(0, 1.0), Err(NoFix::TooFewLinks { have: 0, .. })));
}

#[test]
fn more_nodes_than_slots_are_recycled() {
    let sim = simulate(SimCfg { nodes: 24, duration_s: 40.0, ..SimCfg::default() });
    let fixes = all_fixes(&sim, &sim.inputs);
    let ok: Vec<_> = fixes.iter().filter_map(|(t, f)| f.map(|f| (*t, f))).collect();
    assert!(ok.len() > 300);
    for (t, (p, c)) in &ok {
        assert!(p.iter().chain(c.iter()).all(|v| v.is_finite()));
        if *t > 10.0 {
            assert!((p - truth(*t, 1.0)).norm() < 30.0, "lost at {t}: {p:?}");
        }
    }
}

/// Push arbitrary reports and check every fix is finite (or a reason).
fn no_nan(specs: &[NodeSpec], reports: &[(f64, u32, f64)]) -> usize {
    let sim = simulate(SimCfg { duration_s: 1.0, ..SimCfg::default() });
    let mut e = Engine::new(config(&sim.cfg), specs).unwrap();
    e.uav_ix("u0");
    let mut fixes = 0;
    for &(t, node, rssi_dbm) in reports {
        let r = e.push(&Input::Rssi { t, uav: 0, node, rssi_dbm }).unwrap();
        if let Some(r) = r {
            assert!(r.d_m.is_finite() && r.sigma_m.is_finite() && r.sigma_m >= 0.0, "{r:?}");
        }
        match e.fix(0, t) {
            Ok(f) => {
                assert!(f.pos.iter().chain(f.cov.iter()).all(|v| v.is_finite()) && f.gdop.is_finite(), "{f:?}");
                assert!(f.cov[(0, 0)] > 0.0 && f.cov[(1, 1)] > 0.0 && f.cov[(2, 2)] > 0.0);
                fixes += 1;
            }
            Err(NoFix::Numerical(_) | NoFix::TooFewLinks { .. } | NoFix::NotInitialised) => {}
            Err(other) => panic!("unexpected {other:?}"),
        }
    }
    fixes
}

fn node(name: &str, pos: [f64; 3]) -> NodeSpec {
    NodeSpec { node: name.into(), pos: Some(pos), p0_dbm: Some(-40.0), gamma: Some(2.0) }
}

#[test]
fn degenerate_input_never_gives_nan() {
    let collinear: Vec<NodeSpec> = (0..5).map(|j| node(&format!("c{j}"), [10.0 * j as f64, 0.0, 0.0])).collect();
    let rep: Vec<(f64, u32, f64)> =
        (0..400).map(|k| (k as f64 * 0.02, (k % 5) as u32, -60.0 - (k % 3) as f64)).collect();
    assert!(no_nan(&collinear, &rep) > 0, "collinear nodes still give a (poor) fix");

    let one = vec![node("only", [0.0, 0.0, 1.0])];
    let rep: Vec<(f64, u32, f64)> = (0..200).map(|k| (k as f64 * 0.1, 0, -55.0)).collect();
    assert_eq!(no_nan(&one, &rep), 0, "one node never gives a fix with min_links = 3");

    let four: Vec<NodeSpec> = [[0.0, 0.0, 0.0], [30.0, 0.0, 1.0], [0.0, 30.0, 2.0], [30.0, 30.0, 0.5]]
        .iter()
        .enumerate()
        .map(|(j, p)| node(&format!("n{j}"), *p))
        .collect();
    // Huge jumps: −200 dBm, +50 dBm, alternating, and coincident timestamps.
    let rep: Vec<(f64, u32, f64)> = (0..800)
        .map(|k| {
            let y = match k % 7 {
                0 => -200.0,
                3 => 50.0,
                5 => 1e6,
                _ => -65.0,
            };
            ((k / 4) as f64 * 0.05, (k % 4) as u32, y)
        })
        .collect();
    no_nan(&four, &rep);

    // A UAV sitting exactly on a node.
    let rep: Vec<(f64, u32, f64)> =
        (0..400).map(|k| (k as f64 * 0.05, (k % 4) as u32, if k % 4 == 0 { -40.0 } else { -69.5 })).collect();
    assert!(no_nan(&four, &rep) > 0);
}

/// A target at `target` among five nodes around it at the heights `node_z(j)`, hearing them in
/// turn every 50 ms for 80 s with reports `offset_db` off the declared channel (P0 −40 dBm,
/// γ 2), its GPS position given for the first 5 s: its fix at the end.
fn fix_after_a_gps_period(target: Vector3<f64>, node_z: impl Fn(usize) -> f64, offset_db: f64) -> Fix {
    let plane: Vec<NodeSpec> = [[0.0, 0.0], [30.0, 0.0], [0.0, 30.0], [30.0, 30.0], [15.0, -10.0]]
        .iter()
        .enumerate()
        .map(|(j, p)| node(&format!("p{j}"), [p[0], p[1], node_z(j)]))
        .collect();
    let sim = simulate(SimCfg { duration_s: 1.0, ..SimCfg::default() });
    let mut e = Engine::new(config(&sim.cfg), &plane).unwrap();
    e.uav_ix("u0");
    let rssi = |j: usize| {
        let n = plane[j].pos.unwrap();
        let d = (target - Vector3::from(n)).norm();
        -40.0 - 20.0 * d.log10() + offset_db
    };
    let mut t = 0.0;
    while t < 80.0 {
        t += 0.05;
        if t <= 5.0 {
            e.push(&Input::Gps { t, uav: 0, pos: target }).unwrap();
        }
        let j = ((t / 0.05).round() as usize) % plane.len();
        e.push(&Input::Rssi { t, uav: 0, node: j as u32, rssi_dbm: rssi(j) }).unwrap();
    }
    e.fix(0, t).unwrap()
}

/// A target in the plane of its nodes has no height information from RSS: after a GPS period,
/// the height anchor holds the GPS height, so the height variance stays bounded instead of
/// growing with the vertical process noise (before, a filter started from GPS had no anchor).
#[test]
fn height_anchor_holds_the_gps_height_in_the_nodes_plane() {
    let f = fix_after_a_gps_period(Vector3::new(12.0, 14.0, 1.5), |_| 1.5, 0.0);
    assert!((f.pos.z - 1.5).abs() < 1.0, "height {}", f.pos.z);
    // 75 s of the vertical random walk alone (q_v = 0.25 m²/s³) gives σz ≈ 100 m; the anchor
    // (σ 3 m, once a second) keeps it to metres.
    assert!(f.cov[(2, 2)].sqrt() < 10.0, "σz {}", f.cov[(2, 2)].sqrt());
}

/// A target between nodes at 1.2 and 2.3 m with every report 4 dB weaker than the declared
/// channel says (ranges 1.6 × too long, as in a shadowed room): the radio alone pushes the
/// estimate out of the nodes' layer, where the nodes are seen at steep angles and the filter
/// would take its height for observed. The GPS-given anchor judges the geometry at the GPS
/// height, so it stays on and holds the height (before, the drift itself turned the anchor off:
/// 25 m up here; online danis-straight-01 went 4–6 m up with σz 1.5 m).
#[test]
fn height_anchor_stays_on_when_the_radio_pushes_the_estimate_out_of_the_plane() {
    let f = fix_after_a_gps_period(Vector3::new(12.0, 14.0, 1.8), |j| if j % 2 == 0 { 1.2 } else { 2.3 }, -4.0);
    let (dz, sz) = (f.pos.z - 1.8, f.cov[(2, 2)].sqrt());
    assert!(dz.abs() < 3.0, "height off by {dz:.2} m (σz {sz:.2})");
    assert!(dz.abs() < 2.0 * sz.max(1.0), "height off by {dz:.2} m, outside 2σz = {:.2}", 2.0 * sz);
}
