//! Adaptive path-loss exponent, docs/METHOD.md eq. 24–29: damped Gauss–Newton on a window of
//! `(y_k, d_k)` of one link.
//!
//! `e_k = y_k − (P0 − 10·γ·log10 d_k)`, `ε(γ) = Σ e_k²`, `J_k = ∂e_k/∂γ = 10·log10 d_k`,
//! `γ ← γ − θ·(JᵀJ)⁻¹·Jᵀe` (the print's sign convention takes J = ∂h/∂γ = −J here), θ = 0.5,
//! stopping when `|ε(s) − ε(s−1)| ≤ μ` or after `max_iter` steps.
//!
//! **Identifiability.** With P0 known ([`fit_gamma`]) and the distances known, γ is linear and
//! identifiable from any window whose distances are not all ≈ 1 m; it is refused (`NumError`,
//! the caller keeps its previous γ) when the window has fewer than `min_samples`, when the RMS of
//! `log10 d` is below `min_log_rms` (distances ≈ d0 carry no information on γ), when the standard
//! error of γ exceeds `max_se`, or when the estimate leaves `[gamma_min, gamma_max]`. With P0 also
//! unknown ([`fit_p0_gamma`]) P0 and γ trade off unless `log10 d` *varies* over the window: it is
//! refused when the standard deviation of `log10 d` is below `min_log_spread`.
//!
//! Where the distances come from is the caller's business (engine: the GPS truth during a GPS
//! period, else the latest multilateration fix). Distances from a fix that was itself computed
//! with the current γ are circular on one link: they only carry information when the fix is
//! over-determined by the *other* links' geometry, so the engine uses them only for redundant fixes
//! (see `engine::range`). Coloured shadowing that persists over the window is absorbed into γ: that
//! is what "adaptive" does in the paper, and why it is "most stable" rather than "best".

use super::NumError;

/// Options of the damped Gauss–Newton and of the identifiability tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct GammaOptions {
    /// Damping θ of the step (the paper: 0.5).
    pub theta: f64,
    /// Stop when the cost changes by at most μ (dB²).
    pub mu: f64,
    pub max_iter: usize,
    pub min_samples: usize,
    /// Smallest RMS of log10 d (P0 known).
    pub min_log_rms: f64,
    /// Smallest standard deviation of log10 d (P0 unknown).
    pub min_log_spread: f64,
    /// Largest acceptable standard error of γ.
    pub max_se: f64,
    pub gamma_min: f64,
    pub gamma_max: f64,
}

impl Default for GammaOptions {
    /// θ = 0.5 (paper); μ = 1e-6 dB² (θ = 0.5 halves the error per step, so ~40 steps reach
    /// double precision on the linear problem; max 100); ≥ 5 samples; log10 d RMS ≥ 0.1 (d beyond
    /// 1.26 m); spread ≥ 0.05 decades (a 12 % range change) for the joint fit; SE ≤ 0.3;
    /// γ ∈ [1, 6] (free space is 2; the literature's indoor/obstructed values stay below 6).
    fn default() -> Self {
        Self {
            theta: 0.5,
            mu: 1e-6,
            max_iter: 100,
            min_samples: 5,
            min_log_rms: 0.1,
            min_log_spread: 0.05,
            max_se: 0.3,
            gamma_min: 1.0,
            gamma_max: 6.0,
        }
    }
}

/// Result of a fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct GammaFit {
    pub gamma: f64,
    pub p0_dbm: f64,
    /// Standard error of γ from the residual variance (white-noise assumption: optimistic under
    /// coloured shadowing).
    pub se_gamma: f64,
    pub iterations: usize,
    /// Final cost ε (dB²).
    pub cost: f64,
    pub n: usize,
}

fn check_samples<I: Iterator<Item = (f64, f64)>>(samples: I) -> Result<(usize, f64, f64), NumError> {
    let (mut n, mut s1, mut s2) = (0usize, 0.0, 0.0);
    for (y, d) in samples {
        if !(y.is_finite() && d.is_finite() && d > 0.0) {
            return Err(NumError::NonFinite("gamma window sample"));
        }
        let l = d.log10();
        n += 1;
        s1 += l;
        s2 += l * l;
    }
    Ok((n, s1, s2))
}

fn cost<I: Iterator<Item = (f64, f64)>>(samples: I, p0: f64, gamma: f64) -> f64 {
    samples.map(|(y, d)| y - (p0 - 10.0 * gamma * d.log10())).map(|e| e * e).sum()
}

/// γ with P0 known, by the paper's damped Gauss–Newton from `gamma0`. Samples are `(y_k, d_k)`.
pub(crate) fn fit_gamma<I>(samples: I, p0_dbm: f64, gamma0: f64, opt: &GammaOptions) -> Result<GammaFit, NumError>
where
    I: Iterator<Item = (f64, f64)> + Clone,
{
    let (n, _s1, s2) = check_samples(samples.clone())?;
    if n < opt.min_samples.max(2) {
        return Err(NumError::TooFew { have: n, need: opt.min_samples.max(2) });
    }
    if (s2 / n as f64).sqrt() < opt.min_log_rms {
        return Err(NumError::Singular("gamma: distances too close to d0 = 1 m"));
    }
    let jtj = 100.0 * s2;
    let mut gamma = gamma0;
    let mut eps = cost(samples.clone(), p0_dbm, gamma);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < opt.max_iter {
        iterations += 1;
        let jte: f64 = samples.clone().map(|(y, d)| 10.0 * d.log10() * (y - (p0_dbm - 10.0 * gamma * d.log10()))).sum();
        gamma -= opt.theta * jte / jtj;
        let eps_new = cost(samples.clone(), p0_dbm, gamma);
        let change = (eps_new - eps).abs();
        eps = eps_new;
        if change <= opt.mu {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(NumError::NotConverged(iterations));
    }
    let se = (eps / (n - 1) as f64 / jtj).sqrt();
    finish(GammaFit { gamma, p0_dbm, se_gamma: se, iterations, cost: eps, n }, opt)
}

fn finish(fit: GammaFit, opt: &GammaOptions) -> Result<GammaFit, NumError> {
    if !(fit.gamma.is_finite() && fit.se_gamma.is_finite() && fit.p0_dbm.is_finite()) {
        return Err(NumError::NonFinite("gamma estimate"));
    }
    if fit.se_gamma > opt.max_se {
        return Err(NumError::Singular("gamma: standard error too large"));
    }
    if !(opt.gamma_min..=opt.gamma_max).contains(&fit.gamma) {
        return Err(NumError::Singular("gamma: estimate outside the plausible range"));
    }
    Ok(fit)
}

/// P0 and γ jointly (P0 unknown), damped Gauss–Newton on `[P0, γ]` from `(p0_0, gamma0)`.
#[cfg(test)]
pub fn fit_p0_gamma<I>(samples: I, p0_0: f64, gamma0: f64, opt: &GammaOptions) -> Result<GammaFit, NumError>
where
    I: Iterator<Item = (f64, f64)> + Clone,
{
    let (n, s1, s2) = check_samples(samples.clone())?;
    if n < opt.min_samples.max(3) {
        return Err(NumError::TooFew { have: n, need: opt.min_samples.max(3) });
    }
    let nf = n as f64;
    let var_l = (s2 / nf - (s1 / nf) * (s1 / nf)).max(0.0);
    if var_l.sqrt() < opt.min_log_spread {
        return Err(NumError::Singular("gamma: too little spread in log-distance to separate P0 and γ"));
    }
    // e_k = y − P0 + 10γ·L_k; J_k = [−1, 10·L_k]; JᵀJ = [[n, −10·s1], [−10·s1, 100·s2]].
    let (a, b, c) = (nf, -10.0 * s1, 100.0 * s2);
    let det = a * c - b * b;
    if !(det.is_finite() && det > 0.0) {
        return Err(NumError::Singular("gamma: normal matrix"));
    }
    let (mut p0, mut gamma) = (p0_0, gamma0);
    let mut eps = cost(samples.clone(), p0, gamma);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < opt.max_iter {
        iterations += 1;
        let (mut g0, mut g1) = (0.0, 0.0);
        for (y, d) in samples.clone() {
            let l = d.log10();
            let e = y - p0 + 10.0 * gamma * l;
            g0 -= e;
            g1 += 10.0 * l * e;
        }
        // δ = −(JᵀJ)⁻¹·Jᵀe.
        let d0 = (c * g0 - b * g1) / det;
        let d1 = (-b * g0 + a * g1) / det;
        p0 -= opt.theta * d0;
        gamma -= opt.theta * d1;
        let eps_new = cost(samples.clone(), p0, gamma);
        let change = (eps_new - eps).abs();
        eps = eps_new;
        if change <= opt.mu {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(NumError::NotConverged(iterations));
    }
    let s2res = eps / (nf - 2.0).max(1.0);
    let se = (s2res * a / det).sqrt();
    finish(GammaFit { gamma, p0_dbm: p0, se_gamma: se, iterations, cost: eps, n }, opt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn series(gamma: f64, p0: f64, sigma: f64, n: usize, d_of: impl Fn(usize) -> f64) -> Vec<(f64, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let nz = Normal::new(0.0, sigma).unwrap();
        (0..n)
            .map(|k| {
                let d = d_of(k);
                (p0 - 10.0 * gamma * d.log10() + nz.sample(&mut rng), d)
            })
            .collect()
    }

    #[test]
    fn converges_to_true_gamma_with_known_distances() {
        let opt = GammaOptions::default();
        for &g in &[1.8, 2.7, 3.5] {
            let s = series(g, -42.0, 2.0, 40, |k| 5.0 + 1.2 * k as f64);
            let fit = fit_gamma(s.iter().copied(), -42.0, 2.0, &opt).unwrap();
            assert!((fit.gamma - g).abs() < 0.1, "γ {} vs {}", fit.gamma, g);
            assert!(fit.iterations > 1);
            let fit2 = fit_p0_gamma(s.iter().copied(), -35.0, 2.0, &opt).unwrap();
            assert!((fit2.gamma - g).abs() < 0.1, "joint γ {} vs {}", fit2.gamma, g);
            assert!((fit2.p0_dbm + 42.0).abs() < 2.0, "P0 {}", fit2.p0_dbm);
        }
    }

    #[test]
    fn reports_non_identifiable_windows() {
        let opt = GammaOptions::default();
        let few = series(2.5, -40.0, 1.0, 3, |_| 20.0);
        assert_eq!(fit_gamma(few.iter().copied(), -40.0, 2.0, &opt), Err(NumError::TooFew { have: 3, need: 5 }));
        let at_d0 = series(2.5, -40.0, 1.0, 20, |_| 1.0);
        assert!(matches!(fit_gamma(at_d0.iter().copied(), -40.0, 2.0, &opt), Err(NumError::Singular(_))));
        // Constant distance: γ alone is fine, P0 and γ jointly are not separable.
        let flat = series(2.5, -40.0, 1.0, 20, |_| 20.0);
        assert!(fit_gamma(flat.iter().copied(), -40.0, 2.0, &opt).is_ok());
        assert!(matches!(fit_p0_gamma(flat.iter().copied(), -40.0, 2.0, &opt), Err(NumError::Singular(_))));
        let bad = [(f64::NAN, 3.0); 6];
        assert!(matches!(fit_gamma(bad.iter().copied(), -40.0, 2.0, &opt), Err(NumError::NonFinite(_))));
    }

    #[test]
    fn damped_steps_halve_the_error() {
        // Noiseless: after one step of θ = 0.5 the error in γ is exactly halved.
        let s = series(3.0, -40.0, 0.0, 10, |k| 2.0 + k as f64);
        let opt = GammaOptions { max_iter: 1, mu: f64::INFINITY, ..GammaOptions::default() };
        let fit = fit_gamma(s.iter().copied(), -40.0, 2.0, &opt).unwrap();
        assert!((fit.gamma - 2.5).abs() < 1e-12, "{}", fit.gamma);
    }
}
