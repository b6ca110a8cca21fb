//! Channel calibration: least squares of the log-distance model docs/METHOD.md eq. 4–5 with φ + v as the
//! residual, `y = P0 − 10·γ·log10 d`, over reports whose true distance is known.
//!
//! The regression is `y = P0 + γ·x` with `x = −10·log10 d`. It is accumulated online (Welford
//! updates of the means and centred sums), so a node with millions of reports needs no storage.
//! Standard errors come from the residual variance `s² = SSR/(n−2)` and `(XᵀX)⁻¹`:
//! `Var γ = s²/Sxx`, `Var P0 = s²·(1/n + x̄²/Sxx)`, `Cov(P0, γ) = −x̄·s²/Sxx`.

use super::NumError;
use super::channel::MIN_DISTANCE_M;

/// Fewest reports a node needs for a fit with a residual variance (two parameters + one).
pub const MIN_REPORTS: usize = 3;

/// Smallest standard deviation of log10 d (decades) that still identifies γ.
pub const MIN_LOG_SPREAD: f64 = 1e-3;

/// The fitted channel of one node.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ChannelFit {
    /// RSS at 1 m (dBm).
    pub p0_dbm: f64,
    /// Path-loss exponent.
    pub gamma: f64,
    /// Standard error of `p0_dbm` (dB).
    pub se_p0_db: f64,
    /// Standard error of `gamma`.
    pub se_gamma: f64,
    /// Covariance of the two estimates (dB).
    pub cov_p0_gamma: f64,
    /// Residual standard deviation (dB): the total of φ and v about the fitted line.
    pub sigma_db: f64,
    /// Number of reports used.
    pub n: usize,
    /// Smallest and largest true distance seen (m).
    pub d_min_m: f64,
    pub d_max_m: f64,
}

/// Online accumulator of `(d, y)` pairs for [`ChannelFit`]; no allocation.
#[derive(Debug, Clone, Copy, Default)]
pub struct ChannelFitter {
    n: usize,
    mean_x: f64,
    mean_y: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    d_min: f64,
    d_max: f64,
}

impl ChannelFitter {
    pub fn new() -> Self {
        Self { d_min: f64::INFINITY, d_max: 0.0, ..Default::default() }
    }

    /// Add one report: true distance `d_m` (clamped to [`MIN_DISTANCE_M`]) and RSS `rssi_dbm`.
    /// Non-finite pairs are ignored and do not count.
    pub fn push(&mut self, d_m: f64, rssi_dbm: f64) {
        if !(d_m.is_finite() && rssi_dbm.is_finite()) {
            return;
        }
        let d = d_m.max(MIN_DISTANCE_M);
        self.d_min = self.d_min.min(d);
        self.d_max = self.d_max.max(d);
        let x = -10.0 * d.log10();
        self.n += 1;
        let n = self.n as f64;
        let dx = x - self.mean_x;
        let dy = rssi_dbm - self.mean_y;
        self.mean_x += dx / n;
        self.mean_y += dy / n;
        // Welford: the product of the old and the new deviation.
        self.sxx += dx * (x - self.mean_x);
        self.sxy += dx * (rssi_dbm - self.mean_y);
        self.syy += dy * (rssi_dbm - self.mean_y);
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The least-squares fit, or why there is none (too few reports, no spread in log d).
    pub fn fit(&self) -> Result<ChannelFit, NumError> {
        if self.n < MIN_REPORTS {
            return Err(NumError::TooFew { have: self.n, need: MIN_REPORTS });
        }
        let n = self.n as f64;
        // x = −10·log10 d, so the spread of log10 d is sqrt(Sxx/n)/10.
        if (self.sxx / n).sqrt() / 10.0 < MIN_LOG_SPREAD {
            return Err(NumError::Singular("no spread in log distance: γ is not identifiable"));
        }
        let gamma = self.sxy / self.sxx;
        let p0 = self.mean_y - gamma * self.mean_x;
        let ssr = (self.syy - gamma * self.sxy).max(0.0);
        let s2 = ssr / (n - 2.0);
        let var_gamma = s2 / self.sxx;
        let var_p0 = s2 * (1.0 / n + self.mean_x * self.mean_x / self.sxx);
        let fit = ChannelFit {
            p0_dbm: p0,
            gamma,
            se_p0_db: var_p0.sqrt(),
            se_gamma: var_gamma.sqrt(),
            cov_p0_gamma: -self.mean_x * s2 / self.sxx,
            sigma_db: s2.sqrt(),
            n: self.n,
            d_min_m: self.d_min,
            d_max_m: self.d_max,
        };
        if [fit.p0_dbm, fit.gamma, fit.se_p0_db, fit.se_gamma, fit.sigma_db].iter().all(|v| v.is_finite()) {
            Ok(fit)
        } else {
            Err(NumError::NonFinite("channel fit"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn synthetic(seed: u64, n: usize, p0: f64, gamma: f64, sigma: f64) -> ChannelFitter {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        let mut f = ChannelFitter::new();
        for _ in 0..n {
            let d: f64 = rng.random_range(1.0..40.0);
            f.push(d, p0 - 10.0 * gamma * d.log10() + noise.sample(&mut rng));
        }
        f
    }

    #[test]
    fn noiseless_fit_is_exact() {
        let mut f = ChannelFitter::new();
        for d in [1.5, 2.0, 5.0, 9.0, 30.0] {
            f.push(d, -42.0 - 10.0 * 2.3 * f64::log10(d));
        }
        let fit = f.fit().unwrap();
        assert_relative_eq!(fit.p0_dbm, -42.0, epsilon = 1e-9);
        assert_relative_eq!(fit.gamma, 2.3, epsilon = 1e-9);
        assert!(fit.sigma_db < 1e-6);
    }

    #[test]
    fn recovers_parameters_and_standard_errors_match_monte_carlo() {
        let (p0, gamma, sigma) = (-50.0, 2.1, 4.0);
        let runs = 400;
        let fits: Vec<ChannelFit> = (0..runs).map(|s| synthetic(s, 200, p0, gamma, sigma).fit().unwrap()).collect();
        let mean = |v: &dyn Fn(&ChannelFit) -> f64| fits.iter().map(v).sum::<f64>() / runs as f64;
        let sd = |v: &dyn Fn(&ChannelFit) -> f64| {
            let m = mean(v);
            (fits.iter().map(|f| (v(f) - m).powi(2)).sum::<f64>() / (runs as f64 - 1.0)).sqrt()
        };
        assert!((mean(&|f| f.p0_dbm) - p0).abs() < 0.2, "P0 mean {}", mean(&|f| f.p0_dbm));
        assert!((mean(&|f| f.gamma) - gamma).abs() < 0.02, "γ mean {}", mean(&|f| f.gamma));
        // The reported standard errors agree with the spread over repetitions (within 15 %).
        let ratio_p0 = mean(&|f| f.se_p0_db) / sd(&|f| f.p0_dbm);
        let ratio_g = mean(&|f| f.se_gamma) / sd(&|f| f.gamma);
        assert!((0.85..1.15).contains(&ratio_p0), "P0 se/sd = {ratio_p0}");
        assert!((0.85..1.15).contains(&ratio_g), "γ se/sd = {ratio_g}");
        assert_relative_eq!(mean(&|f| f.sigma_db), sigma, max_relative = 0.02);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let mut f = ChannelFitter::new();
        f.push(3.0, -60.0);
        f.push(3.0, -61.0);
        assert_eq!(f.fit(), Err(NumError::TooFew { have: 2, need: 3 }));
        f.push(3.0, -62.0);
        f.push(f64::NAN, -62.0);
        assert_eq!(f.len(), 3);
        assert!(matches!(f.fit(), Err(NumError::Singular(_))));
    }
}
