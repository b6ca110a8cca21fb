//! Fit of the noise model to an Allan curve: white noise plus first-order Gauss–Markov shadowing
//! (docs/METHOD.md eq. 8–11), `AVAR(τ) = σv²·Δ/τ + σφ²·g(τ; T)` with
//! `g(τ; T) = (2T/τ)·[1 − (T/(2τ))·(3 − 4e^{−τ/T} + e^{−2τ/T})]` (Δ = 1/f the sample interval).
//!
//! For fixed T the model is linear in (σv², σφ²): a weighted non-negative least squares on two
//! unknowns (the unconstrained solution, or the better one-variable solution on a bound). T comes
//! from a grid search over log T followed by golden-section refinement. Weights are F/AVAR², the
//! inverse of the approximate variance 2·AVAR²/F of each point.

use super::AllanPoint;
use crate::estimation::NumError;

/// The noise parameters read off an Allan curve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub(crate) struct NoiseFit {
    /// White-noise standard deviation σv per sample (units of the series, dB for RSS).
    pub sigma_v: f64,
    /// Stationary standard deviation σφ of the Gauss–Markov process.
    pub sigma_phi: f64,
    /// Correlation time T = 1/β (s).
    pub tau_s: f64,
    /// True when the best T lies on the edge of the searched range [τ_min, 100·τ_max], i.e. T is
    /// not identified: at the low edge φ looks white and the white-only fit is reported (σφ = 0);
    /// at the high edge the curve shows no turn and only the ratio σφ²/T is determined.
    pub t_at_bound: bool,
    /// Root mean square of the weighted relative residual (≈ 1 for a good fit).
    pub rms_weighted_residual: f64,
}

/// `g(τ; T)`, the Allan variance of a unit-variance Gauss–Markov process.
pub(crate) fn gm_unit(tau: f64, t_corr: f64) -> f64 {
    let u = tau / t_corr;
    if u < 1e-3 {
        // Series: 2u/3 − u²/2 + 7u³/30 (the closed form cancels catastrophically here).
        return 2.0 * u / 3.0 - u * u / 2.0 + 7.0 * u * u * u / 30.0;
    }
    let bracket = -4.0 * (-u).exp_m1() + (-2.0 * u).exp_m1();
    (2.0 / u) * (1.0 - bracket / (2.0 * u))
}

/// The model Allan variance at τ for sample interval `dt_s`.
pub(crate) fn model_avar(tau: f64, dt_s: f64, sigma_v2: f64, sigma_phi2: f64, t_corr: f64) -> f64 {
    sigma_v2 * dt_s / tau + sigma_phi2 * gm_unit(tau, t_corr)
}

/// Weighted NNLS of (σv², σφ²) for fixed T: returns (σv², σφ², weighted SSR).
fn solve_fixed_t(points: &[AllanPoint], dt_s: f64, t_corr: f64) -> (f64, f64, f64) {
    let (mut aa, mut ab, mut bb, mut ay, mut by) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for p in points {
        let w = p.dof as f64 / (p.avar * p.avar);
        let a = dt_s / p.tau_s;
        let b = gm_unit(p.tau_s, t_corr);
        aa += w * a * a;
        ab += w * a * b;
        bb += w * b * b;
        ay += w * a * p.avar;
        by += w * b * p.avar;
    }
    let ssr = |sv2: f64, sp2: f64| -> f64 {
        points
            .iter()
            .map(|p| {
                let r = p.avar - model_avar(p.tau_s, dt_s, sv2, sp2, t_corr);
                p.dof as f64 * r * r / (p.avar * p.avar)
            })
            .sum()
    };
    let det = aa * bb - ab * ab;
    let mut best = (0.0, 0.0, f64::INFINITY);
    if det > 1e-12 * aa * bb {
        let sv2 = (ay * bb - by * ab) / det;
        let sp2 = (by * aa - ay * ab) / det;
        if sv2 >= 0.0 && sp2 >= 0.0 {
            best = (sv2, sp2, ssr(sv2, sp2));
        }
    }
    if best.2.is_infinite() {
        // On a bound: the better of "white only" and "Gauss–Markov only".
        let sv2 = if aa > 0.0 { (ay / aa).max(0.0) } else { 0.0 };
        let sp2 = if bb > 0.0 { (by / bb).max(0.0) } else { 0.0 };
        let (s1, s2) = (ssr(sv2, 0.0), ssr(0.0, sp2));
        best = if s1 <= s2 { (sv2, 0.0, s1) } else { (0.0, sp2, s2) };
    }
    best
}

/// Fit σv, σφ and T to an Allan curve of a series sampled every `dt_s` seconds.
pub(crate) fn fit_noise(points: &[AllanPoint], dt_s: f64) -> Result<NoiseFit, NumError> {
    let pts: Vec<AllanPoint> =
        points.iter().copied().filter(|p| p.avar > 0.0 && p.avar.is_finite() && p.dof > 0).collect();
    if pts.len() < 3 {
        return Err(NumError::TooFew { have: pts.len(), need: 3 });
    }
    if !(dt_s > 0.0 && dt_s.is_finite()) {
        return Err(NumError::NonFinite("sample interval"));
    }
    let tau_min = pts.iter().map(|p| p.tau_s).fold(f64::INFINITY, f64::min);
    let tau_max = pts.iter().map(|p| p.tau_s).fold(0.0, f64::max);
    // T below the shortest τ makes φ indistinguishable from white noise (see the end).
    let (lo, hi) = (tau_min.ln(), (tau_max * 100.0).ln());
    const GRID: usize = 240;
    let cost = |ln_t: f64| solve_fixed_t(&pts, dt_s, ln_t.exp()).2;
    let mut best_i = 0;
    let mut best_c = f64::INFINITY;
    for i in 0..=GRID {
        let c = cost(lo + (hi - lo) * i as f64 / GRID as f64);
        if c < best_c {
            best_c = c;
            best_i = i;
        }
    }
    let step = (hi - lo) / GRID as f64;
    let (mut a, mut b) = ((lo + step * (best_i as f64 - 1.0)).max(lo), (lo + step * (best_i as f64 + 1.0)).min(hi));
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut x1, mut x2) = (b - g * (b - a), a + g * (b - a));
    let (mut f1, mut f2) = (cost(x1), cost(x2));
    for _ in 0..60 {
        if f1 < f2 {
            b = x2;
            x2 = x1;
            f2 = f1;
            x1 = b - g * (b - a);
            f1 = cost(x1);
        } else {
            a = x1;
            x1 = x2;
            f1 = f2;
            x2 = a + g * (b - a);
            f2 = cost(x2);
        }
    }
    let ln_t = 0.5 * (a + b);
    let t_corr = ln_t.exp();
    let (mut sv2, mut sp2, mut ssr) = solve_fixed_t(&pts, dt_s, t_corr);
    if best_i == 0 {
        // The best T is at or below the shortest τ: the coloured part looks white on this curve,
        // so report the white-only fit (σφ = 0) rather than an arbitrary split.
        let (mut aa, mut ay) = (0.0, 0.0);
        for p in &pts {
            let (w, a) = (p.dof as f64 / (p.avar * p.avar), dt_s / p.tau_s);
            aa += w * a * a;
            ay += w * a * p.avar;
        }
        sv2 = (ay / aa).max(0.0);
        sp2 = 0.0;
        ssr = pts.iter().map(|p| p.dof as f64 * (p.avar - sv2 * dt_s / p.tau_s).powi(2) / (p.avar * p.avar)).sum();
    }
    let fit = NoiseFit {
        sigma_v: sv2.sqrt(),
        sigma_phi: sp2.sqrt(),
        tau_s: t_corr,
        t_at_bound: best_i == 0 || best_i == GRID,
        rms_weighted_residual: (ssr / pts.len() as f64).sqrt(),
    };
    if [fit.sigma_v, fit.sigma_phi, fit.tau_s, fit.rms_weighted_residual].iter().all(|v| v.is_finite()) {
        Ok(fit)
    } else {
        Err(NumError::NonFinite("Allan fit"))
    }
}

#[cfg(test)]
mod tests {
    use super::super::{AllanAccumulator, allan_variance};
    use super::*;
    use approx::assert_relative_eq;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn gm_curve_has_the_textbook_limits() {
        // τ ≪ T: slope +1 (≈ 2τ/(3T)); τ ≫ T: ≈ 2T/τ; series and closed form agree at the seam.
        assert_relative_eq!(gm_unit(1e-4, 1.0), 2e-4 / 3.0, max_relative = 1e-3);
        assert_relative_eq!(gm_unit(1e4, 1.0), 2e-4, max_relative = 1e-3);
        let u: f64 = 1e-3;
        let closed = (2.0 / u) * (1.0 - (3.0 - 4.0 * (-u).exp() + (-2.0 * u).exp()) / (2.0 * u));
        assert_relative_eq!(gm_unit(u * 1.000001, 1.0), closed, max_relative = 1e-3);
    }

    /// White noise σv plus Gauss–Markov φ (σφ, T), sampled every dt: docs/METHOD.md eq. 9.
    fn series(n: usize, dt: f64, sv: f64, sp: f64, t: f64, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let a = (-dt / t).exp();
        let drive = Normal::new(0.0, sp * (1.0 - a * a).sqrt()).unwrap();
        let white = Normal::new(0.0, sv).unwrap();
        let mut phi = Normal::new(0.0, sp).unwrap().sample(&mut rng);
        (0..n)
            .map(|_| {
                phi = a * phi + drive.sample(&mut rng);
                phi + white.sample(&mut rng)
            })
            .collect()
    }

    #[test]
    fn recovers_gauss_markov_and_white_parameters() {
        let (dt, sv, sp, t) = (0.1, 2.0, 4.0, 5.0);
        let y = series(2_000_000, dt, sv, sp, t, 11);
        let pts = allan_variance(&y, dt, 0.95).unwrap();
        let fit = fit_noise(&pts, dt).unwrap();
        assert!(!fit.t_at_bound, "{fit:?}");
        assert!((fit.sigma_phi / sp - 1.0).abs() < 0.15, "σφ {fit:?}");
        assert!((fit.tau_s / t - 1.0).abs() < 0.15, "T {fit:?}");
        assert!((fit.sigma_v / sv - 1.0).abs() < 0.15, "σv {fit:?}");
    }

    #[test]
    fn white_only_series_gives_no_gauss_markov_power() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let d = Normal::new(0.0, 2.0).unwrap();
        let y: Vec<f64> = (0..200_000).map(|_| d.sample(&mut rng)).collect();
        let mut acc = AllanAccumulator::new();
        acc.add_segment(&y);
        let fit = fit_noise(&acc.points(0.1, 0.95, 10).unwrap(), 0.1).unwrap();
        assert!((fit.sigma_v - 2.0).abs() < 0.1, "{fit:?}");
        assert!(fit.sigma_phi < 0.3, "{fit:?}");
    }

    #[test]
    fn too_few_points_is_an_error() {
        let pts = allan_variance(&[1.0, 2.0, 3.0, 4.0], 1.0, 0.95).unwrap();
        assert!(matches!(fit_noise(&pts, 1.0), Err(NumError::TooFew { .. })));
    }
}
