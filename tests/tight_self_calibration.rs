//! Self-calibration of the default filter: nodes declared without P0 and γ, a GPS period at the
//! start of the flight. The shared node estimates must land on the simulated truth within their
//! own stated uncertainty, a `gps.csv` in the trace must do what `--calibrate-seconds` does, and
//! the filter must beat the one that trusts the defaults.

use swarmloc::engine::{EngineConfig, MethodKind};
use swarmloc::estimation::channel::Channel;
use swarmloc::eval::{self, EvalOptions};
use swarmloc::trace::simulate::{SimConfig, simulate};

fn config(seed: u64, calibrated: bool) -> SimConfig {
    SimConfig {
        seed,
        calibrated,
        p0_spread_db: 1.5,
        gamma: 2.5,
        gamma_spread: 0.25,
        duration_s: 90.0,
        ..SimConfig::default()
    }
}

fn tight(calibrate_seconds: f64, engine: EngineConfig) -> EvalOptions {
    EvalOptions {
        methods: vec![MethodKind::Tight],
        engine,
        calibrate_seconds,
        threads: Some(1),
        ..EvalOptions::default()
    }
}

#[test]
fn gps_period_calibrates_every_node_within_its_sigma() {
    let mut misses = 0;
    let mut checked = 0;
    for seed in [3u64, 4] {
        let truth = simulate(&config(seed, true)).unwrap();
        let trace = simulate(&config(seed, false)).unwrap();
        assert!(trace.nodes.iter().all(|n| n.p0_dbm.is_none() && n.gamma.is_none()));
        let ev = eval::evaluate(&trace, &tight(45.0, EngineConfig::default()), &|_| {}).unwrap();
        let channels = &ev.methods[0].scores.channels;
        for (spec, (name, est)) in truth.nodes.iter().zip(channels) {
            assert_eq!(&spec.node, name);
            assert!(est.reports > 100, "{name}: only {} calibration reports", est.reports);
            let true_ch = Channel::new(spec.p0_dbm.unwrap(), spec.gamma.unwrap());
            let got = Channel::new(est.p0_dbm, est.gamma);
            // The prior was −40 dBm / 2.0 with σ 10 dB / 0.6: the GPS period must have taught
            // (P0 and γ trade off along the flown ranges, so each alone stays wide while the
            // mean RSS over those ranges is pinned, below).
            assert!(est.p0_sigma_db < 8.0 && est.gamma_sigma < 0.45, "{est:?}");
            // The mean RSS within 3 of its own σ at every range: the estimate is as good as it
            // says (P0 and γ trade off, so the σ is smallest over the ranges flown).
            for d in [10.0, 20.0, 60.0, 100.0, 150.0] {
                let e = (got.rssi(d) - true_ch.rssi(d)).abs();
                let s = est.rssi_sigma(d);
                assert!(e < 3.0 * s, "{name}: mean RSS at {d} m off by {e:.2} dB, σ {s:.2} ({est:?}, {true_ch:?})");
            }
            // P0 itself within 3 of its own σ (γ and P0 trade off along the flown ranges).
            checked += 1;
            if (est.p0_dbm - true_ch.p0_dbm).abs() > 3.0 * est.p0_sigma_db {
                misses += 1;
            }
        }
    }
    assert!(misses <= 1, "{misses} of {checked} nodes outside 3σ");
}

/// The undeclared nodes are estimated as one site: `evaluate` reports the site's channel, which
/// lands on the simulated site's γ within its own σ and far inside the prior's 0.6.
#[test]
fn the_undeclared_nodes_site_is_estimated_and_reported() {
    for seed in [3u64, 4] {
        let cfg = config(seed, false);
        let trace = simulate(&cfg).unwrap();
        let ev = eval::evaluate(&trace, &tight(45.0, EngineConfig::default()), &|_| {}).unwrap();
        let scores = &ev.methods[0].scores;
        let site = scores.channel_site.expect("a site model for the undeclared nodes");
        assert_eq!(site.nodes, trace.nodes.len());
        assert!(site.gamma_sigma < 0.3, "{site:?}");
        assert!((site.gamma - cfg.gamma).abs() < 3.0 * site.gamma_sigma + 0.1, "{site:?}");
        // Without the site model there is none to report.
        let mut alone = EngineConfig::default();
        alone.channel.pool_undeclared = false;
        let ev = eval::evaluate(&trace, &tight(45.0, alone), &|_| {}).unwrap();
        assert!(ev.methods[0].scores.channel_site.is_none());
    }
}

#[test]
fn a_gps_file_calibrates_as_the_gps_period_does() {
    let mut trace = simulate(&config(5, false)).unwrap();
    // The first 45 s of truth as gps.csv rows (what `export` writes for POST /api/v1/gps).
    // The stream starts at the earliest row of any file (as `--calibrate-seconds` counts).
    let t0 = eval::input_stream(&trace, 0.0).unwrap().t_start;
    trace.gps = trace.truth.iter().filter(|r| r.t < t0 + 45.0).copied().collect();
    let ev = eval::evaluate(&trace, &tight(0.0, EngineConfig::default()), &|_| {}).unwrap();
    let from_file = &ev.methods[0].scores.channels;
    trace.gps.clear();
    let ev = eval::evaluate(&trace, &tight(45.0, EngineConfig::default()), &|_| {}).unwrap();
    let from_truth = &ev.methods[0].scores.channels;
    assert_eq!(from_file, from_truth);
    assert!(from_file.iter().all(|(_, c)| c.reports > 100));
}

#[test]
fn self_calibration_beats_trusting_the_defaults() {
    let mut better = 0;
    for seed in [6u64, 7] {
        let trace = simulate(&config(seed, false)).unwrap();
        let p80 = |engine: EngineConfig| {
            let ev = eval::evaluate(&trace, &tight(45.0, engine), &|_| {}).unwrap();
            ev.methods[0].scores.position.p80_m.unwrap()
        };
        let on = p80(EngineConfig::default());
        // The old behaviour: the defaults taken as exact, nothing learned.
        let mut off = EngineConfig::default();
        off.tight.self_calibrate = false;
        off.channel.unknown_p0_sigma_db = 1e-3;
        off.channel.unknown_gamma_sigma = 1e-4;
        off.channel.pool_undeclared = false;
        let off = p80(off);
        eprintln!("seed {seed}: self-calibrated p80 {on:.2} m, defaults trusted {off:.2} m");
        if on < 0.8 * off {
            better += 1;
        }
    }
    assert_eq!(better, 2, "self-calibration must beat trusted defaults by 20 % on both seeds");
}

#[test]
fn nodes_hearing_each_other_calibrate_without_gps() {
    let cfg = SimConfig { node_links_hz: 1.0, ..config(8, false) };
    let with = simulate(&cfg).unwrap();
    let without = simulate(&SimConfig { node_links_hz: 0.0, ..cfg.clone() }).unwrap();
    let truth = simulate(&SimConfig { calibrated: true, ..cfg }).unwrap();
    let ev = |tr| eval::evaluate(tr, &tight(0.0, EngineConfig::default()), &|_| {}).unwrap();
    let (a, b) = (ev(&with), ev(&without));
    for (spec, (name, est)) in truth.nodes.iter().zip(&a.methods[0].scores.channels) {
        let Some(pos) = spec.pos else {
            assert_eq!(est.reports, 0, "the relay hears no node links here");
            continue;
        };
        // Four other ground nodes: at most one observation per pair (static geometry; far pairs
        // can fall below the receivers' sensitivity), and at least one.
        assert!((1..=4).contains(&est.reports), "{name}: {est:?}");
        let true_ch = Channel::new(spec.p0_dbm.unwrap(), spec.gamma.unwrap());
        let got = Channel::new(est.p0_dbm, est.gamma);
        for other in truth.nodes.iter().filter_map(|n| n.pos).filter(|p| *p != pos) {
            let d = (0..3).map(|i| (other[i] - pos[i]).powi(2)).sum::<f64>().sqrt();
            let e = (got.rssi(d) - true_ch.rssi(d)).abs();
            assert!(e < 3.0 * est.rssi_sigma(d), "{name}: {e:.2} dB off at {d:.0} m ({est:?})");
        }
    }
    let (pa, pb) = (a.methods[0].scores.position.p80_m.unwrap(), b.methods[0].scores.position.p80_m.unwrap());
    eprintln!("undeclared channel, no GPS: p80 {pb:.2} m without node links, {pa:.2} m with");
    assert!(pa < pb, "node links must help: {pa} vs {pb}");
}
