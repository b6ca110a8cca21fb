//! Tests of `range_ekf.rs`: equality with hand-written Kalman filters, gating, consistency.

use super::*;
use crate::estimation::channel::{Channel, LN10};
use crate::estimation::params::NoiseParams;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn noise() -> NoiseParams {
    NoiseParams { sigma_v_db: 2.0, sigma_phi_db: 4.0, tau_s: 3.0, q_d: 0.5 }
}

/// y samples of a UAV receding 10 → 40 m at 3 m/s, 10 Hz, white + Gauss–Markov noise.
fn series(n: usize, seed: u64, ch: &Channel, nz: &NoiseParams) -> Vec<(f64, f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v = Normal::new(0.0, nz.sigma_v_db).unwrap();
    let (a, q) = nz.gauss_markov_step(0.1);
    let w = Normal::new(0.0, q.sqrt()).unwrap();
    let mut phi = Normal::new(0.0, nz.sigma_phi_db).unwrap().sample(&mut rng);
    (0..n)
        .map(|k| {
            let t = k as f64 * 0.1;
            let d = 10.0 + 3.0 * t;
            phi = a * phi + w.sample(&mut rng);
            (t, d, ch.rssi(d) + phi + v.sample(&mut rng))
        })
        .collect()
}

#[test]
fn log_variant_equals_a_hand_written_linear_kalman_filter() {
    // In ρ = ln d the model is linear: y = P0 − (10γ/ln10)·ρ + φ + v. Without control input the
    // filter must reproduce the textbook KF (standard covariance form, scalar arithmetic).
    let ch = Channel::new(-40.0, 2.3);
    let nz = noise();
    let data = series(200, 1, &ch, &nz);
    let mut f = RangeEkfColored::new(&nz, RangeParam::LogDistance);
    f.init(data[0].0, data[0].2, &ch);
    let (x0, p0) = f.state();
    let (mut r, mut phi) = (x0[0], x0[1]);
    let (mut p11, mut p12, mut p22) = (p0[(0, 0)], p0[(0, 1)], p0[(1, 1)]);
    let g = -10.0 * ch.gamma / LN10;
    let rv = nz.sigma_v_db * nz.sigma_v_db;
    for w in data.windows(2) {
        let (t_prev, t) = (w[0].0, w[1].0);
        let y = w[1].2;
        let dt = t - t_prev;
        // Predict. Var[ln d] of the random walk: q_d·Δ/d² at the (unchanged) predicted d.
        let a = (-dt / nz.tau_s).exp();
        let d = r.exp();
        phi *= a;
        p11 += nz.q_d * dt / (d * d);
        p12 *= a;
        p22 = a * a * p22 + nz.sigma_phi_db * nz.sigma_phi_db * (1.0 - a * a);
        // Update with H = [g, 1].
        let nu = y - (ch.p0_dbm + g * r + phi);
        let ph1 = p11 * g + p12;
        let ph2 = p12 * g + p22;
        let s = g * ph1 + ph2 + rv;
        let (k1, k2) = (ph1 / s, ph2 / s);
        r += k1 * nu;
        phi += k2 * nu;
        let (n11, n12, n22) = (p11 - k1 * ph1, p12 - k1 * ph2, p22 - k2 * ph2);
        (p11, p12, p22) = (n11, n12, n22);
        let out = f.step(t, y, &ch, 0.0, None).unwrap();
        assert!(matches!(out, StepOutcome::Updated(_)));
        let (x, p) = f.state();
        assert!((x[0] - r).abs() < 1e-9 && (x[1] - phi).abs() < 1e-9, "state {x:?} vs [{r}, {phi}]");
        assert!((p[(0, 0)] - p11).abs() < 1e-9 * p11.abs().max(1.0));
        assert!((p[(0, 1)] - p12).abs() < 1e-9 && (p[(1, 1)] - p22).abs() < 1e-9);
    }
}

#[test]
fn paper_form_equals_a_hand_written_scalar_ekf() {
    let ch = Channel::new(-45.0, 2.0);
    let nz = noise();
    let data = series(150, 2, &ch, &nz);
    let mut f = RangeEkfColored::new(&nz, RangeParam::Distance);
    let mut w = RangeEkfWhite::new(&nz);
    f.init(0.0, data[0].2, &ch);
    w.init(0.0, data[0].2, &ch);
    let (x0, p0) = f.state();
    let (mut d, mut phi, mut p11, mut p12, mut p22) = (x0[0], x0[1], p0[(0, 0)], p0[(0, 1)], p0[(1, 1)]);
    let (mut dw, mut pw) = w.range();
    pw *= pw;
    let rv = nz.sigma_v_db * nz.sigma_v_db;
    let rw = rv + nz.sigma_phi_db * nz.sigma_phi_db;
    for k in 1..data.len() {
        let (t, _, y) = data[k];
        let dt = t - data[k - 1].0;
        let psi = 0.3; // a constant control input
        let a = (-dt / nz.tau_s).exp();
        d += psi;
        phi *= a;
        p11 += nz.q_d * dt;
        p12 *= a;
        p22 = a * a * p22 + nz.sigma_phi_db * nz.sigma_phi_db * (1.0 - a * a);
        let h = -10.0 * ch.gamma / (d * LN10);
        let nu = y - (ch.p0_dbm - 10.0 * ch.gamma * d.log10() + phi);
        let (ph1, ph2) = (p11 * h + p12, p12 * h + p22);
        let s = h * ph1 + ph2 + rv;
        let (k1, k2) = (ph1 / s, ph2 / s);
        d += k1 * nu;
        phi += k2 * nu;
        (p11, p12, p22) = (p11 - k1 * ph1, p12 - k1 * ph2, p22 - k2 * ph2);
        f.step(t, y, &ch, psi, None).unwrap();
        let (x, p) = f.state();
        assert!((x[0] - d).abs() < 1e-8 && (x[1] - phi).abs() < 1e-8, "{x:?} vs [{d}, {phi}]");
        assert!((p[(0, 0)] - p11).abs() < 1e-8 * p11.max(1.0) && (p[(1, 1)] - p22).abs() < 1e-8);
        // White model, scalar.
        dw += psi;
        pw += nz.q_d * dt;
        let hw = -10.0 * ch.gamma / (dw * LN10);
        let sw = hw * hw * pw + rw;
        let kw = pw * hw / sw;
        dw += kw * (y - ch.rssi(dw));
        pw *= 1.0 - kw * hw;
        w.step(t, y, &ch, psi, None).unwrap();
        let (dd, sd) = w.range();
        assert!((dd - dw).abs() < 1e-8 && (sd * sd - pw).abs() < 1e-8 * pw.max(1.0), "{dd} vs {dw}");
    }
}

#[test]
fn initial_covariance_is_the_linearised_single_sample_posterior() {
    let ch = Channel::new(-40.0, 2.0);
    let nz = noise();
    let mut f = RangeEkfColored::new(&nz, RangeParam::Distance);
    f.init(0.0, ch.rssi(30.0), &ch);
    let (x, p) = f.state();
    assert!((x[0] - 30.0).abs() < 1e-9);
    let h = ch.d_rssi_d_distance(30.0);
    assert!((p[(0, 0)] - 20.0 / (h * h)).abs() < 1e-9);
    assert!(p.cholesky().is_some(), "P0 must be positive definite");
    // ≈ ±15 m at 30 m: the print's P(0) = 1 m² would claim ±1 m.
    assert!(p[(0, 0)].sqrt() > 10.0);
}

#[test]
fn fade_gate_is_one_sided_and_releases() {
    let ch = Channel::new(-40.0, 2.0);
    let nz = noise();
    let gate = FadeGate { k_sigma: 3.0, max_consecutive: 3 };
    let mut f = RangeEkfColored::new(&nz, RangeParam::Distance);
    let y20 = ch.rssi(20.0);
    for k in 0..50 {
        f.step(k as f64 * 0.1, y20, &ch, 0.0, Some(gate)).unwrap();
    }
    // A 25 dB deep fade is gated three times, then accepted.
    for k in 0..3 {
        let out = f.step(5.0 + k as f64 * 0.1, y20 - 25.0, &ch, 0.0, Some(gate)).unwrap();
        assert!(matches!(out, StepOutcome::Gated(i) if i.normalised() < -3.0), "{out:?}");
    }
    assert!(matches!(f.step(5.3, y20 - 25.0, &ch, 0.0, Some(gate)).unwrap(), StepOutcome::Updated(_)));
    // A 25 dB rise (RSS above prediction) is never gated.
    let mut g = RangeEkfWhite::new(&nz);
    for k in 0..50 {
        g.step(k as f64 * 0.1, y20, &ch, 0.0, Some(gate)).unwrap();
    }
    assert!(matches!(g.step(5.0, y20 + 25.0, &ch, 0.0, Some(gate)).unwrap(), StepOutcome::Updated(_)));
    assert!(matches!(g.step(5.1, f64::NAN, &ch, 0.0, Some(gate)), Err(NumError::NonFinite(_))));
}

#[test]
fn colored_filter_is_consistent_on_its_own_model() {
    // With ψ = the true range change and the model's own noise, the normalised estimation error
    // squared of d must average ≈ 1 (here 20 runs × 600 steps, after a 10 s burn-in).
    let ch = Channel::new(-40.0, 2.0);
    let nz = NoiseParams { q_d: 0.01, ..noise() };
    let mut nees = 0.0;
    let mut n = 0usize;
    for seed in 0..20 {
        let data = series(700, 100 + seed, &ch, &nz);
        let mut f = RangeEkfColored::new(&nz, RangeParam::Distance);
        for (k, &(t, d, y)) in data.iter().enumerate() {
            let psi = if k == 0 { 0.0 } else { d - data[k - 1].1 };
            f.step(t, y, &ch, psi, None).unwrap();
            if t >= 10.0 {
                let (de, sd) = f.range();
                nees += (de - d) * (de - d) / (sd * sd);
                n += 1;
            }
        }
    }
    let m = nees / n as f64;
    assert!((0.6..1.5).contains(&m), "mean NEES {m}");
}

#[test]
fn deterministic() {
    let ch = Channel::new(-40.0, 2.0);
    let nz = noise();
    let data = series(100, 5, &ch, &nz);
    let run = || {
        let mut f = RangeEkfColored::new(&nz, RangeParam::Distance);
        for &(t, _, y) in &data {
            f.step(t, y, &ch, 0.1, Some(FadeGate::default())).unwrap();
        }
        f.state()
    };
    assert_eq!(run(), run());
}

/// `(t, d, y, true range rate)` of a UAV at `d = 32.5 + 27.5·sin(2πt/60)`, 10 Hz, with
/// white + Gauss–Markov noise of `nz`.
fn swing(n: usize, seed: u64, ch: &Channel, nz: &NoiseParams) -> Vec<(f64, f64, f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v = Normal::new(0.0, nz.sigma_v_db).unwrap();
    let (a, q) = nz.gauss_markov_step(0.1);
    let wn = Normal::new(0.0, q.sqrt()).unwrap();
    let mut phi = Normal::new(0.0, nz.sigma_phi_db).unwrap().sample(&mut rng);
    let w = 2.0 * std::f64::consts::PI / 60.0;
    (0..n)
        .map(|k| {
            let t = k as f64 * 0.1;
            let d = 32.5 + 27.5 * (w * t).sin();
            phi = a * phi + wn.sample(&mut rng);
            (t, d, ch.rssi(d) + phi + v.sample(&mut rng), 27.5 * w * (w * t).cos())
        })
        .collect()
}

#[test]
fn imu_filter_learns_a_constant_velocity_bias_and_does_not_walk_away() {
    // ψ = (true rate + 0.3 m/s)·Δ for 600 s: a constant IMU bias projected on the line of sight.
    // References on the same data: the coloured filter (q_d = 1) fed the biased ψ integrates it;
    // the bias-state filter fed the *unbiased* ψ is what it could reach if it knew b.
    let ch = Channel::new(-40.0, 2.0);
    let nz = NoiseParams { sigma_v_db: 2.0, sigma_phi_db: 2.0, tau_s: 5.0, q_d: 1.0 };
    let bias = BiasModel { sigma0_mps: 0.3, q_b: 1e-3 };
    let b_true = 0.3;
    let p80 = |mut e: Vec<f64>| {
        e.sort_by(f64::total_cmp);
        e[(0.8 * (e.len() - 1) as f64) as usize]
    };
    let (mut worst, mut worst_col, mut worst_ref, mut b_err, mut n_b) = (0.0f64, 0.0f64, 0.0f64, 0.0, 0usize);
    for seed in 0..5 {
        let data = swing(6000, 300 + seed, &ch, &nz);
        let gate = Some(FadeGate::default());
        let (mut imu, mut known) = (RangeEkfImu::new(&nz, bias), RangeEkfImu::new(&nz, bias));
        let mut col = RangeEkfColored::new(&nz, RangeParam::Distance);
        let (mut e, mut e_col, mut e_ref) = (Vec::new(), Vec::new(), Vec::new());
        for (k, &(t, d, y, _)) in data.iter().enumerate() {
            let rate = if k == 0 { 0.0 } else { data[k - 1].3 };
            let dt = if k == 0 { 0.0 } else { t - data[k - 1].0 };
            let psi = (rate + b_true) * dt;
            imu.step(t, y, &ch, psi, 0.0, gate).unwrap();
            col.step(t, y, &ch, psi, gate).unwrap();
            known.step(t, y, &ch, rate * dt, 0.0, gate).unwrap();
            if t >= 60.0 {
                e.push((imu.range().0 - d).abs());
                e_col.push((col.range().0 - d).abs());
                e_ref.push((known.range().0 - d).abs());
            }
            if t >= 300.0 {
                b_err += (imu.bias().0 - b_true).abs();
                n_b += 1;
            }
        }
        worst = worst.max(p80(e));
        worst_col = worst_col.max(p80(e_col));
        worst_ref = worst_ref.max(p80(e_ref));
    }
    let b_err = b_err / n_b as f64;
    println!(
        "range p80 worst seed: biased ψ {worst:.2} m, coloured {worst_col:.2} m, unbiased ψ {worst_ref:.2} m; \
         mean |b̂ − b| {b_err:.3} m/s"
    );
    assert!(b_err < 0.1, "bias not learned: mean |b̂ − b| = {b_err} m/s");
    assert!(worst < 0.7 * worst_col, "bias state {worst} m vs coloured {worst_col} m");
    assert!(worst < 1.3 * worst_ref, "biased ψ {worst} m vs unbiased ψ {worst_ref} m");
}

#[test]
fn imu_filter_with_a_certain_zero_bias_is_the_coloured_filter() {
    // σ_b0 = 0 and q_b = 0: b stays exactly 0 and the filter must equal the coloured one.
    let ch = Channel::new(-45.0, 2.0);
    let nz = noise();
    let data = series(300, 7, &ch, &nz);
    let mut imu = RangeEkfImu::new(&nz, BiasModel { sigma0_mps: 0.0, q_b: 0.0 });
    let mut col = RangeEkfColored::new(&nz, RangeParam::Distance);
    for &(t, _, y) in &data {
        let a = imu.step(t, y, &ch, 0.2, 0.01, Some(FadeGate::default())).unwrap();
        let b = col.step_aided(t, y, &ch, 0.2, 0.01, Some(FadeGate::default())).unwrap();
        assert_eq!(std::mem::discriminant(&a), std::mem::discriminant(&b));
        let (x, p) = imu.state();
        let (xc, pc) = col.state();
        assert!((x[0] - xc[0]).abs() < 1e-9 && (x[1] - xc[1]).abs() < 1e-9 && x[2] == 0.0);
        assert!((p[(0, 0)] - pc[(0, 0)]).abs() < 1e-9 && (p[(0, 1)] - pc[(0, 1)]).abs() < 1e-9);
    }
    imu.set_distance(31.0, 30.0, 1.0).unwrap();
    col.set_distance(31.0, 30.0, 1.0).unwrap();
    assert!((imu.range().0 - col.range().0).abs() < 1e-9);
}
