//! The paper's ranging claim (issue 3, evidence 1) on a single synthetic link, before the
//! simulator and `evaluate` exist: range p80 of `ls`, `ekf-white`, `ekf-colored`,
//! `ekf-colored-imu`, and a sweep over σφ and T. Run with
//! `cargo test --release --test range_paper_claim -- --ignored --nocapture`.
//!
//! Series (never tuned to the outcome): node on the ground, UAV range
//! `d(t) = 32.5 + 27.5·sin(2πt/60 s)` (5–60 m, at most 2.9 m/s), 10 Hz, 600 s; channel
//! P0 = −40 dBm, γ = 2 (open field); white σv = 2 dB; Gauss–Markov shadowing σφ, T; RSS rounded to
//! integer dBm; IMU range rate = truth + Gauss–Markov bias (0.2 m/s, 30 s) + white 0.1 m/s, projected
//! on the true line of sight (the engine uses its fix's). Filters are given the true σv, σφ, T (as
//! from `allan`); q_d is the engine's default without IMU; `ekf-colored-imu` is the engine's
//! [`RangeEkfImu`] (state `[d, φ, b]`) with `IMU_Q_D` and the engine's bias prior; fade gate on.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use swarmloc::engine::range::{IMU_BIAS_Q, IMU_BIAS_SIGMA0_MPS, IMU_Q_D};
use swarmloc::estimation::channel::Channel;
use swarmloc::estimation::ls::LsRanging;
use swarmloc::estimation::params::NoiseParams;
use swarmloc::estimation::range_ekf::{BiasModel, FadeGate, RangeEkfColored, RangeEkfImu, RangeEkfWhite, RangeParam};

struct Sample {
    t: f64,
    d: f64,
    y: f64,
    rate_imu: f64,
}

fn series(sigma_v: f64, sigma_phi: f64, tau: f64, seed: u64) -> Vec<Sample> {
    let ch = Channel::new(-40.0, 2.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n01 = Normal::new(0.0, 1.0).unwrap();
    let dt = 0.1;
    let a = (-dt / tau).exp();
    let ab = (-dt / 30.0f64).exp();
    let mut phi = sigma_phi * n01.sample(&mut rng);
    let mut bias = 0.2 * n01.sample(&mut rng);
    (0..6000)
        .map(|k| {
            let t = k as f64 * dt;
            let w = 2.0 * std::f64::consts::PI / 60.0;
            let d = 32.5 + 27.5 * (w * t).sin();
            let rate = 27.5 * w * (w * t).cos();
            phi = a * phi + sigma_phi * (1.0 - a * a).sqrt() * n01.sample(&mut rng);
            bias = ab * bias + 0.2 * (1.0 - ab * ab).sqrt() * n01.sample(&mut rng);
            let y = (ch.rssi(d) + phi + sigma_v * n01.sample(&mut rng)).round();
            Sample { t, d, y, rate_imu: rate + bias + 0.1 * n01.sample(&mut rng) }
        })
        .collect()
}

fn p80(mut e: Vec<f64>) -> f64 {
    e.sort_by(f64::total_cmp);
    e[(0.8 * (e.len() - 1) as f64).round() as usize]
}

/// p80 of |d̂ − d| for ls, ekf-white, ekf-colored, ekf-colored-imu and the extra log-range
/// coloured EKF (after a 10 s warm-up).
fn run(noise: &NoiseParams, data: &[Sample]) -> [f64; 5] {
    run_q(noise, data, noise.q_d.min(IMU_Q_D))
}

/// As [`run`], with `q_imu` the q_d of `ekf-colored-imu`.
fn run_q(noise: &NoiseParams, data: &[Sample], q_imu: f64) -> [f64; 5] {
    let ch = Channel::new(-40.0, 2.0);
    let gate = Some(FadeGate::default());
    let mut ls = LsRanging::new(1.0);
    let mut white = RangeEkfWhite::new(noise);
    let mut col = RangeEkfColored::new(noise, RangeParam::Distance);
    let imu_noise = NoiseParams { q_d: q_imu, ..*noise };
    let bias = BiasModel { sigma0_mps: IMU_BIAS_SIGMA0_MPS, q_b: IMU_BIAS_Q };
    let mut imu = RangeEkfImu::new(&imu_noise, bias);
    let mut logr = RangeEkfColored::new(noise, RangeParam::LogDistance);
    let mut errs: [Vec<f64>; 5] = Default::default();
    for (k, s) in data.iter().enumerate() {
        let psi = if k == 0 { 0.0 } else { data[k - 1].rate_imu * (s.t - data[k - 1].t) };
        ls.push(s.t, s.y).unwrap();
        let d_ls = ls.estimate(&ch, noise).unwrap().0;
        white.step(s.t, s.y, &ch, 0.0, gate).unwrap();
        col.step(s.t, s.y, &ch, 0.0, gate).unwrap();
        imu.step(s.t, s.y, &ch, psi, 0.0, gate).unwrap();
        logr.step(s.t, s.y, &ch, 0.0, gate).unwrap();
        if s.t >= 10.0 {
            for (e, d) in errs.iter_mut().zip([d_ls, white.range().0, col.range().0, imu.range().0, logr.range().0]) {
                e.push((d - s.d).abs());
            }
        }
    }
    errs.map(p80)
}

/// Mean p80 over 5 seeds.
fn measure(sigma_v: f64, sigma_phi: f64, tau: f64) -> [f64; 5] {
    let q_d = std::env::var("RANGE_QD").ok().and_then(|v| v.parse().ok()).unwrap_or(NoiseParams::default().q_d);
    let noise = NoiseParams { sigma_v_db: sigma_v, sigma_phi_db: sigma_phi, tau_s: tau, q_d };
    let mut acc = [0.0; 5];
    for seed in 1..=5 {
        let r = run(&noise, &series(sigma_v, sigma_phi, tau, seed));
        for i in 0..5 {
            acc[i] += r[i] / 5.0;
        }
    }
    acc
}

#[test]
#[ignore = "measurement; run with --ignored --nocapture"]
fn paper_claim_single_link() {
    let r = measure(2.0, 4.0, 5.0);
    println!("q_d {:?}", std::env::var("RANGE_QD"));
    println!(
        "σv 2 dB, σφ 4 dB, T 5 s: p80 ls {:.2} white {:.2} colored {:.2} colored-imu {:.2} m",
        r[0], r[1], r[2], r[3]
    );
    println!("ratios to ls: white {:.2} colored {:.2} colored-imu {:.2}", r[1] / r[0], r[2] / r[0], r[3] / r[0]);
    println!("extra: log-range coloured EKF p80 {:.2} m", r[4]);
}

#[test]
#[ignore = "measurement; run with --ignored --nocapture"]
fn sweep_sigma_phi_and_tau() {
    println!(
        "| σφ dB | T s | ls p80 | white p80 | colored p80 | colored-imu p80 | colored/ls | imu/ls | log-colored p80 |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for sp in [1.0, 2.0, 4.0, 6.0] {
        for tau in [0.5, 2.0, 5.0, 20.0] {
            let r = measure(2.0, sp, tau);
            println!(
                "| {sp} | {tau} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
                r[0],
                r[1],
                r[2],
                r[3],
                r[2] / r[0],
                r[3] / r[0]
            );
        }
    }
}

#[test]
#[ignore = "measurement; run with --ignored --nocapture"]
fn sweep_q_d() {
    println!("| q_d m²/s | ls | white | colored | colored-imu (q_d as given) | log-colored |");
    for q in [0.05, 0.25, 1.0, 4.0, 16.0, 64.0] {
        let noise = NoiseParams { sigma_v_db: 2.0, sigma_phi_db: 4.0, tau_s: 5.0, q_d: q };
        let mut acc = [0.0; 5];
        for seed in 11..=15 {
            let r = run_q(&noise, &series(2.0, 4.0, 5.0, seed), q);
            for i in 0..5 {
                acc[i] += r[i] / 5.0;
            }
        }
        println!("| {q} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |", acc[0], acc[1], acc[2], acc[3], acc[4]);
    }
}
