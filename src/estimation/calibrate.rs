//! Channel calibration: least squares of the log-distance model docs/METHOD.md eq. 4–5 with φ + v as the
//! residual, `y = P0 − 10·γ·log10 d`, over reports whose true distance is known.
//!
//! The regression is `y = P0 + γ·x` with `x = −10·log10 d`. It is accumulated online (Welford
//! updates of the means and centred sums), so a node with millions of reports needs no storage.
//! Standard errors come from the residual variance `s² = SSR/(n−2)` and `(XᵀX)⁻¹`:
//! `Var γ = s²/Sxx`, `Var P0 = s²·(1/n + x̄²/Sxx)`, `Cov(P0, γ) = −x̄·s²/Sxx` — valid only for
//! independent reports. Reports are not independent: shadowing is a property of the place (and
//! of the hour), so thousands of reports from a few static points carry a few points' worth of
//! evidence about P0 and γ. Reports pushed with a cluster key (`push_in`: the caller's cell of
//! the true position) also give cluster-robust standard errors (the Liang–Zeger sandwich
//! `A⁻¹(Σ_c g_c g_cᵀ)A⁻¹·G/(G−1)`, `A = XᵀX`, `g_c` the score of cluster c), and the fit
//! reports the larger of the two.

use std::collections::HashMap;

use super::NumError;
use super::channel::MIN_DISTANCE_M;

/// Fewest reports a node needs for a fit with a residual variance (two parameters + one).
pub(crate) const MIN_REPORTS: usize = 3;

/// Smallest standard deviation of log10 d (decades) that still identifies γ.
pub(crate) const MIN_LOG_SPREAD: f64 = 1e-3;

/// The fitted channel of one node.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub(crate) struct ChannelFit {
    /// RSS at 1 m (dBm).
    pub p0_dbm: f64,
    /// Path-loss exponent.
    pub gamma: f64,
    /// Standard error of `p0_dbm` (dB): the larger of the independent-report and the
    /// cluster-robust one (module docs).
    pub se_p0_db: f64,
    /// Standard error of `gamma` (as for P0).
    pub se_gamma: f64,
    /// Covariance of the two estimates (dB), from the same estimate as the standard errors.
    pub cov_p0_gamma: f64,
    /// The standard errors as if every report were independent (what `se_*` were before the
    /// clustering; much smaller than the truth when reports come from a few places).
    pub se_p0_iid_db: f64,
    pub se_gamma_iid: f64,
    /// Number of clusters (places) the reports came from; 0 when none were given.
    pub clusters: usize,
    /// Residual standard deviation (dB): the total of φ and v about the fitted line.
    pub sigma_db: f64,
    /// Number of reports used.
    pub n: usize,
    /// Smallest and largest true distance seen (m).
    pub d_min_m: f64,
    pub d_max_m: f64,
}

/// Raw sums of one cluster's reports (x = −10·log10 d, y = RSS).
#[derive(Debug, Clone, Copy, Default)]
struct ClusterSums {
    n: f64,
    x: f64,
    y: f64,
    xx: f64,
    xy: f64,
}

/// Online accumulator of `(d, y)` pairs for [`ChannelFit`]: constant memory per cluster.
#[derive(Debug, Clone, Default)]
pub(crate) struct ChannelFitter {
    n: usize,
    mean_x: f64,
    mean_y: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    d_min: f64,
    d_max: f64,
    clusters: HashMap<[i64; 3], ClusterSums>,
}

/// Fewest clusters for a cluster-robust standard error (with fewer, the sandwich says nothing).
pub(crate) const MIN_CLUSTERS: usize = 3;

impl ChannelFitter {
    pub(crate) fn new() -> Self {
        Self { d_min: f64::INFINITY, d_max: 0.0, ..Default::default() }
    }

    /// Add one report: true distance `d_m` (clamped to [`MIN_DISTANCE_M`]) and RSS `rssi_dbm`.
    /// Non-finite pairs are ignored and do not count.
    #[cfg(test)]
    pub fn push(&mut self, d_m: f64, rssi_dbm: f64) {
        self.push_in(d_m, rssi_dbm, None);
    }

    /// [`push`](Self::push) with the report's cluster: reports with the same key share their
    /// shadowing (e.g. the same cell of the true position).
    pub(crate) fn push_in(&mut self, d_m: f64, rssi_dbm: f64, cluster: Option<[i64; 3]>) {
        if !(d_m.is_finite() && rssi_dbm.is_finite()) {
            return;
        }
        if let Some(key) = cluster {
            let x = -10.0 * d_m.max(MIN_DISTANCE_M).log10();
            let c = self.clusters.entry(key).or_default();
            c.n += 1.0;
            c.x += x;
            c.y += rssi_dbm;
            c.xx += x * x;
            c.xy += x * rssi_dbm;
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

    /// The least-squares fit, or why there is none (too few reports, no spread in log d).
    pub(crate) fn fit(&self) -> Result<ChannelFit, NumError> {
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
        let cov = -self.mean_x * s2 / self.sxx;
        let (se_p0, se_gamma, cov) = match self.cluster_covariance(p0, gamma) {
            Some((vp, vg, c)) if vp > var_p0 || vg > var_gamma => (vp.max(var_p0), vg.max(var_gamma), c),
            _ => (var_p0, var_gamma, cov),
        };
        let fit = ChannelFit {
            p0_dbm: p0,
            gamma,
            se_p0_db: se_p0.sqrt(),
            se_gamma: se_gamma.sqrt(),
            cov_p0_gamma: cov,
            se_p0_iid_db: var_p0.sqrt(),
            se_gamma_iid: var_gamma.sqrt(),
            clusters: self.clusters.len(),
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

    /// Cluster-robust (Var P0, Var γ, Cov) at the fitted `(p0, gamma)`, or `None` with fewer
    /// than [`MIN_CLUSTERS`] clusters or a singular design.
    fn cluster_covariance(&self, p0: f64, gamma: f64) -> Option<(f64, f64, f64)> {
        let g = self.clusters.len();
        if g < MIN_CLUSTERS {
            return None;
        }
        // Bread A = XᵀX with rows [1, x], from the clusters' raw sums (the same reports).
        let (mut a00, mut a01, mut a11) = (0.0, 0.0, 0.0);
        let (mut m00, mut m01, mut m11) = (0.0, 0.0, 0.0);
        for c in self.clusters.values() {
            a00 += c.n;
            a01 += c.x;
            a11 += c.xx;
            // Score of the cluster: Σ [1, x]·e, e = y − p0 − γ·x.
            let ge = c.y - p0 * c.n - gamma * c.x;
            let gx = c.xy - p0 * c.x - gamma * c.xx;
            m00 += ge * ge;
            m01 += ge * gx;
            m11 += gx * gx;
        }
        let det = a00 * a11 - a01 * a01;
        if !(det.is_finite() && det > 0.0) {
            return None;
        }
        let (i00, i01, i11) = (a11 / det, -a01 / det, a00 / det);
        // V = A⁻¹ M A⁻¹ (symmetric 2×2), with the small-sample factor G/(G−1).
        let k = g as f64 / (g as f64 - 1.0);
        let b00 = i00 * m00 + i01 * m01;
        let b01 = i00 * m01 + i01 * m11;
        let b10 = i01 * m00 + i11 * m01;
        let b11 = i01 * m01 + i11 * m11;
        let v00 = k * (b00 * i00 + b01 * i01);
        let v01 = k * (b00 * i01 + b01 * i11);
        let v11 = k * (b10 * i01 + b11 * i11);
        [v00, v01, v11].iter().all(|v| v.is_finite()).then_some((v00, v11, v01))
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

    /// Reports from a few places, each with its own shadowing offset: the independent-report
    /// standard errors are far too small; the cluster-robust ones match the spread of the
    /// estimates over repetitions.
    #[test]
    fn clustered_standard_errors_match_monte_carlo_with_shadowed_places() {
        let (p0, gamma, white, place_sigma) = (-50.0, 2.1, 3.0, 3.0);
        let (places, per_place, runs) = (30, 200, 300);
        let mut fits = Vec::new();
        for seed in 0..runs {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
            let w = Normal::new(0.0, white).unwrap();
            let sh = Normal::new(0.0, place_sigma).unwrap();
            let mut f = ChannelFitter::new();
            for k in 0..places {
                let d: f64 = rng.random_range(1.5..30.0);
                let offset = sh.sample(&mut rng);
                for _ in 0..per_place {
                    f.push_in(d, p0 - 10.0 * gamma * d.log10() + offset + w.sample(&mut rng), Some([k, 0, 0]));
                }
            }
            fits.push(f.fit().unwrap());
        }
        let n = runs as f64;
        let mean = |v: &dyn Fn(&ChannelFit) -> f64| fits.iter().map(v).sum::<f64>() / n;
        let sd = |v: &dyn Fn(&ChannelFit) -> f64| {
            let m = mean(v);
            (fits.iter().map(|f| (v(f) - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        };
        assert_eq!(fits[0].clusters, places as usize);
        let (sd_p0, sd_g) = (sd(&|f| f.p0_dbm), sd(&|f| f.gamma));
        let iid_g = mean(&|f| f.se_gamma_iid) / sd_g;
        assert!(iid_g < 0.3, "independent-report se/sd of γ = {iid_g}: expected far too small");
        let ratio_p0 = mean(&|f| f.se_p0_db) / sd_p0;
        let ratio_g = mean(&|f| f.se_gamma) / sd_g;
        assert!((0.8..1.2).contains(&ratio_p0), "clustered P0 se/sd = {ratio_p0}");
        assert!((0.8..1.2).contains(&ratio_g), "clustered γ se/sd = {ratio_g}");
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let mut f = ChannelFitter::new();
        f.push(3.0, -60.0);
        f.push(3.0, -61.0);
        assert_eq!(f.fit(), Err(NumError::TooFew { have: 2, need: 3 }));
        f.push(3.0, -62.0);
        f.push(f64::NAN, -62.0);
        assert_eq!(f.n, 3, "the NaN pair does not count");
        assert!(matches!(f.fit(), Err(NumError::Singular(_))));
    }
}
