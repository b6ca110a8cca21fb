//! The simulator produces what it is configured to: determinism per seed, the configured noise
//! statistics of docs/METHOD.md eq. 4–11 (σv white, σφ and T of the Gauss–Markov shadowing), one-sided
//! fades, losses, quantisation, IMU/barometer errors, and the paper preset's geometry.

use swarmloc::trace::simulate::{SimConfig, SimError, simulate};
use swarmloc::trace::{PosRow, Trace, interpolate};

/// A long, clean configuration: no fades, losses, quantisation or γ drift; dense truth.
fn clean(sigma_v: f64, sigma_phi: f64, tau_s: f64) -> SimConfig {
    SimConfig {
        uavs: 2,
        nodes: 4,
        moving_node: true,
        duration_s: 4000.0,
        sigma_v_db: sigma_v,
        sigma_phi_db: sigma_phi,
        tau_s,
        gamma_drift: 0.0,
        fade_prob: 0.0,
        loss_prob: 0.0,
        quantize: false,
        sensitivity_dbm: -300.0,
        truth_rate_hz: 100.0,
        imu: false,
        seed: 11,
        ..SimConfig::default()
    }
}

/// Residual y − (P0 − 10γ·log10 d_true) per link, in time order: `out[uav][node]`.
fn residuals(t: &Trace) -> Vec<Vec<Vec<f64>>> {
    let truth: Vec<Vec<PosRow>> = (0..t.uavs.len() as u32).map(|u| Trace::rows_of(&t.truth, u)).collect();
    let track: Vec<Vec<PosRow>> = (0..t.nodes.len() as u32).map(|j| Trace::rows_of(&t.node_track, j)).collect();
    let mut out = vec![vec![Vec::new(); t.nodes.len()]; t.uavs.len()];
    for r in &t.rssi {
        let node = &t.nodes[r.node as usize];
        let np = node.pos.unwrap_or_else(|| interpolate(&track[r.node as usize], r.t).unwrap());
        let up = interpolate(&truth[r.uav as usize], r.t).unwrap();
        let d = (0..3).map(|k| (up[k] - np[k]).powi(2)).sum::<f64>().sqrt();
        let model = node.p0_dbm.unwrap() - 10.0 * node.gamma.unwrap() * d.log10();
        out[r.uav as usize][r.node as usize].push(r.rssi_dbm - model);
    }
    out
}

fn pooled_var(series: &[Vec<Vec<f64>>]) -> f64 {
    let all: Vec<f64> = series.iter().flatten().flatten().copied().collect();
    all.iter().map(|x| x * x).sum::<f64>() / all.len() as f64
}

/// Pooled autocorrelation at lag `k` (zero-mean processes).
fn autocorr(series: &[Vec<Vec<f64>>], k: usize) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for s in series.iter().flatten() {
        num += s.windows(k + 1).map(|w| w[0] * w[k]).sum::<f64>();
        den += s.iter().map(|x| x * x).sum::<f64>();
    }
    num / den
}

#[test]
fn same_seed_same_trace_other_seed_other_trace() {
    let cfg = SimConfig { duration_s: 30.0, ..SimConfig::default() };
    let (a, b) = (simulate(&cfg).unwrap(), simulate(&cfg).unwrap());
    assert_eq!(a.nodes, b.nodes);
    assert_eq!(a.uavs, b.uavs);
    assert_eq!(a.rssi, b.rssi);
    assert_eq!(a.imu, b.imu);
    assert_eq!(a.truth, b.truth);
    assert_eq!(a.node_track, b.node_track);
    assert_eq!(a.meta, b.meta);
    let c = simulate(&SimConfig { seed: cfg.seed + 1, ..cfg.clone() }).unwrap();
    assert_ne!(a.rssi, c.rssi);
    assert_ne!(a.truth, c.truth);
    assert_ne!(a.nodes, c.nodes);
}

#[test]
fn gauss_markov_shadowing_has_configured_sigma_and_correlation() {
    let (sigma, tau) = (2.0, 2.0);
    let t = simulate(&clean(0.0, sigma, tau)).unwrap();
    let res = residuals(&t);
    // 8 links × 4000 s / (2T) ≈ 8000 independent samples: relative s.e. of the variance ≈ 1.6 %.
    let var = pooled_var(&res);
    assert!((var / (sigma * sigma) - 1.0).abs() < 0.06, "variance {var}, want {}", sigma * sigma);
    let dt = 1.0 / t.meta["config"]["rate_hz"].as_f64().unwrap();
    for k in [1, 10, 20] {
        let want = (-(k as f64) * dt / tau).exp();
        let got = autocorr(&res, k);
        assert!((got - want).abs() < 0.02, "lag {k}: autocorrelation {got}, want e^(-kΔ/T) = {want}");
    }
}

#[test]
fn white_noise_has_configured_sigma_and_no_correlation() {
    let t = simulate(&clean(3.0, 0.0, 5.0)).unwrap();
    let res = residuals(&t);
    let var = pooled_var(&res);
    assert!((var / 9.0 - 1.0).abs() < 0.02, "variance {var}, want 9");
    let r1 = autocorr(&res, 1);
    assert!(r1.abs() < 0.01, "lag-1 autocorrelation of white noise {r1}");
}

#[test]
fn fades_are_one_sided_losses_and_quantisation_as_configured() {
    let cfg = SimConfig { duration_s: 1000.0, fade_prob: 0.05, ..clean(0.0, 0.0, 5.0) };
    let t = simulate(&cfg).unwrap();
    let res: Vec<f64> = residuals(&t).into_iter().flatten().flatten().collect();
    // Without noise the residual is 0 (up to truth interpolation, < 0.01 dB) or a fade of 10–25 dB.
    let eps = 0.01;
    let faded = res.iter().filter(|r| **r < -eps).count() as f64 / res.len() as f64;
    for r in &res {
        assert!(r.abs() < eps || (-25.0 - eps..=-10.0 + eps).contains(r), "residual {r}");
    }
    assert!((faded - 0.05).abs() < 0.005, "fade share {faded}");

    let lossy = SimConfig { loss_prob: 0.1, quantize: true, ..cfg.clone() };
    let t = simulate(&lossy).unwrap();
    let broadcasts = lossy.duration_s * lossy.rate_hz * (lossy.uavs * lossy.nodes) as f64;
    let kept = t.rssi.len() as f64 / broadcasts;
    assert!((kept - 0.9).abs() < 0.005, "kept share {kept}");
    assert!(t.rssi.iter().all(|r| r.rssi_dbm.fract() == 0.0), "reports must be whole dBm");

    let floor = SimConfig { sensitivity_dbm: -70.0, ..lossy };
    let t = simulate(&floor).unwrap();
    assert!(t.rssi.iter().all(|r| r.rssi_dbm >= -70.0));
}

#[test]
fn barometer_offset_and_noise_and_imu_bias() {
    let cfg = SimConfig {
        duration_s: 600.0,
        imu: true,
        imu_rate_hz: 20.0,
        imu_noise_mps: 0.0,
        imu_bias_mps: 0.0,
        imu_bias_walk: 0.0,
        ..clean(3.0, 2.0, 20.0)
    };
    let t = simulate(&cfg).unwrap();
    for u in 0..t.uavs.len() as u32 {
        let truth = Trace::rows_of(&t.truth, u);
        let errs: Vec<f64> = t
            .imu
            .iter()
            .filter(|r| r.uav == u)
            .map(|r| r.alt.unwrap() - interpolate(&truth, r.t).unwrap()[2])
            .collect();
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        let sd = (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / errs.len() as f64).sqrt();
        assert!((sd / cfg.baro_noise_m - 1.0).abs() < 0.05, "baro noise {sd}");
        assert!(mean.abs() < 4.0 * cfg.baro_offset_m, "baro offset {mean}");
        // Noise-free IMU velocity equals the truth's central difference (smooth flight).
        for r in t.imu.iter().filter(|r| r.uav == u && r.t > 1.0 && r.t < 599.0) {
            let (a, b) = (interpolate(&truth, r.t - 0.01).unwrap(), interpolate(&truth, r.t + 0.01).unwrap());
            for k in 0..3 {
                let v = (b[k] - a[k]) / 0.02;
                assert!((r.vel[k] - v).abs() < 0.02, "t {} axis {k}: imu {} vs truth {v}", r.t, r.vel[k]);
            }
        }
    }
    // With a bias random walk, the velocity error grows like √t.
    let drifting = SimConfig { imu_bias_walk: 0.05, uavs: 8, ..cfg };
    let t = simulate(&drifting).unwrap();
    let mut late = Vec::new();
    for u in 0..8u32 {
        let truth = Trace::rows_of(&t.truth, u);
        let r = t.imu.iter().rev().find(|r| r.uav == u).unwrap();
        let (a, b) = (interpolate(&truth, r.t - 0.02).unwrap(), interpolate(&truth, r.t).unwrap());
        late.push(r.vel[0] - (b[0] - a[0]) / 0.02);
    }
    let rms = (late.iter().map(|e| e * e).sum::<f64>() / late.len() as f64).sqrt();
    let want = 0.05 * 600f64.sqrt();
    assert!(rms > 0.4 * want && rms < 2.0 * want, "bias after 600 s: rms {rms}, expected ≈ {want}");
}

#[test]
fn paper_preset_matches_the_papers_setup() {
    let cfg = SimConfig::paper();
    assert_eq!((cfg.uavs, cfg.rate_hz), (1, 10.0));
    assert!((cfg.p0_dbm - (5.0 - 40.27)).abs() < 0.01, "P0 {}", cfg.p0_dbm);
    let t = simulate(&cfg).unwrap();
    let res = residuals(&t);
    assert!(t.node_track.is_empty() && t.nodes.iter().all(|n| n.pos.is_some()));
    let mut max_d: f64 = 0.0;
    let mut speeds = Vec::new();
    for w in t.truth.windows(2) {
        let p = t.nodes.iter().map(|n| n.pos.unwrap());
        for np in p {
            max_d = max_d.max((0..3).map(|k| (w[1].pos[k] - np[k]).powi(2)).sum::<f64>().sqrt());
        }
        speeds.push((0..3).map(|k| (w[1].pos[k] - w[0].pos[k]).powi(2)).sum::<f64>().sqrt() / (w[1].t - w[0].t));
    }
    assert!(max_d < 60.0, "the paper's range is < 60 m; got {max_d}");
    let mean_speed = speeds.iter().sum::<f64>() / speeds.len() as f64;
    assert!((2.0..6.0).contains(&mean_speed), "mean speed {mean_speed}");
    // The residual is dominated by σv² + σφ² (+ quantisation, γ drift, 1 % fades).
    let var = pooled_var(&res);
    assert!(var > 13.0 && var < 25.0, "residual variance {var}");
}

#[test]
fn invalid_settings_are_errors() {
    let bad = [
        SimConfig { uavs: 0, ..SimConfig::default() },
        SimConfig { nodes: 1, moving_node: true, ..SimConfig::default() },
        SimConfig { duration_s: f64::NAN, ..SimConfig::default() },
        SimConfig { tau_s: 0.0, ..SimConfig::default() },
        SimConfig { loss_prob: 1.0, ..SimConfig::default() },
        SimConfig { sigma_phi_db: -1.0, ..SimConfig::default() },
        SimConfig { alt_min_m: 50.0, alt_max_m: 10.0, ..SimConfig::default() },
    ];
    for cfg in bad {
        assert!(matches!(simulate(&cfg), Err(SimError::Invalid { .. })), "{cfg:?}");
    }
    let unheard = SimConfig { sensitivity_dbm: 10.0, ..SimConfig::default() };
    assert!(matches!(simulate(&unheard), Err(SimError::Unheard { .. })));
}
