//! Measurement helper (ignored by default): prints p80 / NEES of `tight` and of the in-test
//! baseline over a grid of simulator settings. `cargo test --release --test tight_probe -- --ignored --nocapture`

mod tight_support;

use tight_support::*;

fn env_f(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|s| s.parse().ok()).unwrap_or(default)
}

#[test]
#[ignore]
fn probe_grid() {
    let imu = env_f("IMU", 0.0) > 0.0;
    let nodes = env_f("NODES", 6.0) as usize;
    let sphi = env_f("SPHI", 2.0);
    let tau = env_f("TAU", 20.0);
    for seed in 1..=env_f("SEEDS", 3.0) as u64 {
        let sim = simulate(SimCfg {
            seed,
            nodes,
            sigma_phi_db: sphi,
            tau_s: tau,
            fade_prob: env_f("FADE", 0.01),
            imu_hz: if imu { 10.0 } else { 0.0 },
            imu_bias0: nalgebra::Vector3::new(0.05, -0.05, 0.0),
            imu_bias_walk: if imu { 0.02 } else { 0.0 },
            baro_offset: if imu { Some(1.0) } else { None },
            ..SimCfg::default()
        });
        let mut c = config(&sim.cfg);
        c.tight.accel_psd_h = env_f("QH", c.tight.accel_psd_h);
        c.tight.accel_psd_v = env_f("QV", c.tight.accel_psd_v);
        c.tight.second_order = env_f("SO", 1.0) > 0.0;
        c.tight.consistency_check_s = env_f("CHK", c.tight.consistency_check_s);
        c.tight.fade_gate_sigma = env_f("GATE", c.tight.fade_gate_sigma);
        let fixes = run(&sim, c, &sim.inputs);
        let mut n: Vec<f64> = fixes.iter().filter(|(t, _)| *t > 10.0).filter_map(|(_, s)| s.map(|s| s.nees)).collect();
        let (p80, nees, avail) = score(&fixes, 10.0);
        let mut h: Vec<f64> = fixes
            .iter()
            .filter(|(t, _)| *t > 10.0)
            .filter_map(|(t, s)| s.map(|s| (s.pos - truth(*t, 1.0)).xy().norm()))
            .collect();
        let mut v: Vec<f64> = fixes
            .iter()
            .filter(|(t, _)| *t > 10.0)
            .filter_map(|(t, s)| s.map(|s| (s.pos - truth(*t, 1.0)).z))
            .collect();
        println!(
            "   horizontal p80 {:.2}, vertical error p10 {:.2} p50 {:.2} p90 {:.2}",
            quantile(&mut h, 0.8),
            quantile(&mut v, 0.1),
            quantile(&mut v, 0.5),
            quantile(&mut v, 0.9)
        );
        println!(
            "seed {seed}: tight p80 {p80:.2} m  NEES mean {nees:.2} median {:.2}  avail {avail:.3}  baseline p80 {:.2} m",
            quantile(&mut n, 0.5),
            baseline_p80(&sim, 10.0)
        );
    }
}
