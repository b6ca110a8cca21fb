//! Accuracy and consistency of the `tight` filter on the in-test simulator (tests/tight_support):
//! convergence on a noiseless flight, NEES on noisy ones, deep fades, IMU bias, and the plain
//! baseline as the bar to beat.

mod tight_support;

use nalgebra::Vector3;
use tight_support::*;

/// The paper-like setting of `swarmloc simulate --preset paper` (σv 3 dB, σφ 2 dB, T 20 s, 1 %
/// deep fades of 10–25 dB, 2 % loss), with IMU (bias 0.05 m/s + walk 0.02 m/s/√s) and a baro
/// (offset 1 m) when `imu`.
fn paper_like(seed: u64, nodes: usize, imu: bool) -> SimCfg {
    SimCfg {
        seed,
        nodes,
        fade_prob: 0.01,
        imu_hz: if imu { 10.0 } else { 0.0 },
        imu_bias0: Vector3::new(0.05, -0.05, 0.02),
        imu_bias_walk: if imu { 0.02 } else { 0.0 },
        baro_offset: if imu { Some(1.0) } else { None },
        ..SimCfg::default()
    }
}

#[test]
fn converges_on_a_noiseless_flight() {
    let sim = simulate(SimCfg { nodes: 8, ..SimCfg::default() }.noiseless());
    let fixes = run(&sim, config(&sim.cfg), &sim.inputs);
    let mut errs: Vec<f64> = fixes.iter().filter(|(t, _)| *t >= 20.0).map(|(_, s)| s.unwrap().err).collect();
    let p95 = quantile(&mut errs, 0.95);
    println!("noiseless p95 error {p95:.3} m");
    assert!(p95 < 1.0, "noiseless flight: p95 error {p95} m");
}

/// Mean over seeds 1–3 of the position NEES of the flights `cfg(seed)` (scored after 10 s), each
/// with every fix available; asserted within a factor 2 of 3 (consistent) either way.
fn assert_mean_nees_sane(what: &str, cfg: impl Fn(u64) -> SimCfg) {
    let mut sum = 0.0;
    for seed in 1..=3 {
        let sim = simulate(cfg(seed));
        let (p80, nees, avail) = score(&run(&sim, config(&sim.cfg), &sim.inputs), 10.0);
        println!("{what} seed {seed}: p80 {p80:.2} m, mean NEES {nees:.2}, availability {avail:.3}");
        assert!(avail > 0.99);
        sum += nees;
    }
    let mean = sum / 3.0;
    assert!((1.0..=6.0).contains(&mean), "{what}: mean position NEES {mean} (3 = consistent)");
}

#[test]
fn nees_is_sane_on_noisy_flights() {
    for imu in [false, true] {
        assert_mean_nees_sane(&format!("imu {imu}"), |seed| paper_like(seed, 6, imu));
    }
}

#[test]
fn beats_the_plain_baseline() {
    for (seed, nodes, imu) in [(1, 6, false), (2, 6, false), (3, 8, false), (4, 4, true), (5, 8, true)] {
        let sim = simulate(paper_like(seed, nodes, imu));
        let (p80, _, _) = score(&run(&sim, config(&sim.cfg), &sim.inputs), 10.0);
        let base = baseline_p80(&sim, 10.0);
        println!("seed {seed} nodes {nodes} imu {imu}: tight p80 {p80:.2} m, baseline p80 {base:.2} m");
        assert!(p80 < 0.8 * base, "seed {seed}: tight {p80} vs baseline {base}");
    }
}

#[test]
fn deep_fades_do_not_drag_the_estimate() {
    for seed in 1..=2 {
        let clean = simulate(SimCfg { fade_prob: 0.0, ..paper_like(seed, 6, true) });
        let faded = simulate(SimCfg { fade_prob: 0.08, fade_extra_db: 20.0, ..paper_like(seed, 6, true) });
        let (p_clean, _, _) = score(&run(&clean, config(&clean.cfg), &clean.inputs), 10.0);
        let (p_faded, nees, _) = score(&run(&faded, config(&faded.cfg), &faded.inputs), 10.0);
        let mut ungated = config(&faded.cfg);
        ungated.tight.fade_gate_sigma = 1e9;
        let (p_ungated, _, _) = score(&run(&faded, ungated, &faded.inputs), 10.0);
        println!(
            "seed {seed}: p80 clean {p_clean:.2}, 8 % fades {p_faded:.2} (NEES {nees:.2}), without the gate {p_ungated:.2}"
        );
        assert!(p_faded < 1.3 * p_clean + 0.5, "fades drag: {p_faded} vs {p_clean}");
        assert!(p_faded < p_ungated, "the one-sided gate should help: {p_faded} vs {p_ungated}");
    }
}

#[test]
fn deep_fades_compared_with_the_same_reports_lost() {
    for seed in 1..=3 {
        // 5 % of the reports in deep fades of 15–30 dB; the same reports removed instead (the
        // best a fade detector can do is to lose them); and no fades at all.
        let base = paper_like(seed, 6, true);
        let clean = simulate(SimCfg { fade_prob: 0.0, ..base.clone() });
        let faded = simulate(SimCfg { fade_prob: 0.05, fade_min_db: 15.0, fade_extra_db: 15.0, ..base.clone() });
        let mut lost = simulate(SimCfg { fade_prob: 0.05, fade_min_db: 1000.0, fade_extra_db: 0.0, ..base });
        lost.inputs.retain(|i| !matches!(i, swarmloc::engine::Input::Rssi { rssi_dbm, .. } if *rssi_dbm < -500.0));
        let p80 = |sim: &Sim, c| score(&run(sim, c, &sim.inputs), 10.0).0;
        let p_clean = p80(&clean, config(&clean.cfg));
        let p_lost = p80(&lost, config(&lost.cfg));
        let p_faded = p80(&faded, config(&faded.cfg));
        let mut ungated = config(&faded.cfg);
        ungated.tight.fade_gate_sigma = 1e9;
        ungated.tight.fade_huber_sigma = 1e9;
        let p_ungated = p80(&faded, ungated);
        println!(
            "seed {seed}: p80 no fades {p_clean:.2}, fading reports removed {p_lost:.2}, 5 % deep fades {p_faded:.2}, same without the gate {p_ungated:.2}"
        );
        // Measured (release): the gate removes most, not all, of the damage; see the report.
        assert!(p_faded < 1.5 * p_lost, "fades drag: {p_faded} vs {p_lost} with those reports removed");
        assert!(
            p_faded - p_lost < 0.5 * (p_ungated - p_lost),
            "the one-sided gate should remove most of the damage: {p_faded} vs {p_ungated} ungated, {p_lost} removed"
        );
    }
}

#[test]
fn imu_bias_does_not_make_it_walk_away() {
    // A large, drifting IMU bias (0.4 m/s, walking 0.05 m/s/√s) and 3 % fades.
    for seed in 1..=2 {
        let cfg = SimCfg {
            imu_bias0: Vector3::new(0.4, -0.3, 0.1),
            imu_bias_walk: 0.05,
            fade_prob: 0.03,
            duration_s: 180.0,
            ..paper_like(seed, 6, true)
        };
        let sim = simulate(cfg);
        let fixes = run(&sim, config(&sim.cfg), &sim.inputs);
        let (p80, nees, _) = score(&fixes, 10.0);
        let mut late: Vec<f64> = fixes.iter().filter(|(t, _)| *t >= 120.0).map(|(_, s)| s.unwrap().err).collect();
        let late_p95 = quantile(&mut late, 0.95);
        // The same filter told the IMU is unbiased: the pitfall of docs/METHOD.md.
        let mut naive = config(&sim.cfg);
        naive.tight.imu_bias_sigma_mps = 1e-4;
        let (p80_naive, nees_naive, _) = score(&run(&sim, naive, &sim.inputs), 10.0);
        println!(
            "seed {seed}: p80 {p80:.2} m (NEES {nees:.2}), last minute p95 {late_p95:.2} m; bias not modelled: p80 {p80_naive:.2} (NEES {nees_naive:.2})"
        );
        assert!(nees < 8.0, "NEES {nees}");
        assert!(late_p95 < 2.5 * p80 + 1.0, "walks away: late p95 {late_p95} vs p80 {p80}");
        assert!(p80 < p80_naive, "modelling the bias should help: {p80} vs {p80_naive}");
    }
}

/// An IMU without a barometer (a UAV whose autopilot sends its velocity but no altitude), 10–20 m
/// above a ring of nodes 100 m out, so that it sees them at elevations under 13° (the nodes'
/// layer, where the height anchor would apply): the IMU's vertical velocity carries the height,
/// so the anchor stays off. Anchored to the height of its initialisation (1 s of reports, which
/// say little about the height), the UAV was held near it while it climbed and descended, and its
/// covariance was far too small.
#[test]
fn an_imu_without_a_barometer_keeps_the_height_honest() {
    assert_mean_nees_sane("imu, no baro", |seed| SimCfg {
        baro_offset: None,
        ring_m: 100.0,
        ..paper_like(seed, 6, true)
    });
}

/// An IMU without a barometer, 10–20 m above a ring of nodes 100 m out and 30–40 m under a node
/// at 50 m over the ring's centre (a relay): the high node hears the UAV alike from its mirror
/// image 30–40 m above it, and the first second of reports leaves the height open across the
/// relay's plane. One filter that slid to the wrong side held a wrong height as known; the two
/// hypotheses on either side of the plane stay honest until the reports decide.
#[test]
fn a_uav_under_a_high_node_keeps_the_height_honest() {
    assert_mean_nees_sane("imu, no baro, relay at 50 m", |seed| SimCfg {
        baro_offset: None,
        ring_m: 100.0,
        relay_z: Some(50.0),
        ..paper_like(seed, 6, true)
    });
}

/// Neither IMU nor barometer, 10–20 m above a ring of nodes 100 m out (the nodes' layer): one
/// report of the nearest node resolves the range to about 40 m there, so the height anchor pulls
/// no tighter than that. Held by a 3 m anchor to the height of its initialisation instead, the
/// filter took a height it never measured for known.
#[test]
fn a_far_uav_without_imu_or_barometer_keeps_the_height_honest() {
    assert_mean_nees_sane("no imu, no baro", |seed| SimCfg { ring_m: 100.0, ..paper_like(seed, 6, false) });
}
