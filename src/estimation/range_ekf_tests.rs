//! Tests of `range_ekf.rs`: equality with hand-written Kalman filters, gating, consistency.

use super::*;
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
