//! Online estimate of one reference node's channel θ = [P0, γ] (NOTES.md eq. 4–5), shared by every
//! UAV that hears the node: a two-state Kalman filter, linear in θ for a given distance.
//!
//! Measurement (one RSS report at distance d): `y = P0 − 10·γ·log10 d + e`, `h = [1, −10·log10 d]`,
//! with `e` the report's error as the caller models it: white noise, the Gauss–Markov shadowing
//! (correlated over T, see [`correlated_variance`]) and the uncertainty of `d` itself projected
//! through the model. Process: a random walk on each parameter (`q_p0`, `q_gamma` per second) whose
//! variance is bounded by the prior's, so a node's channel can follow a real drift, but an estimate
//! with no information left never claims more uncertainty than it started with, and one fed by
//! a wrong stream cannot run away faster than the walk allows.
//!
//! The prior is what the deployment declared (a calibrated node: narrow) or a documented default
//! (an undeclared node: wide, see [`ChannelPrior`]). No silent default: an undeclared node simply
//! starts uncertain, and the filters that use θ carry that uncertainty into their covariance.

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::NumError;
use super::channel::{Channel, MIN_DISTANCE_M};

/// Priors and process noise of the node channel estimates (`EngineConfig::channel`, TOML table
/// `channel`). Every default is argued below, none fitted to a scored trace.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ChannelPrior {
    /// σ of a declared P0 (dB). Default 0.05: a declared value is taken as calibrated and the
    /// filters trust it (the link bias stays the shadowing alone). Measured: carrying 1.5 dB (or
    /// 0.5 dB) of declaration error as bias variance cost a third of the accuracy on flights whose
    /// declarations are exact (a constant offset is a poor fit for the decaying Gauss–Markov
    /// bias that carries it). Leave P0 blank to have it estimated; raise this for a guess.
    pub declared_p0_sigma_db: f64,
    /// σ of a declared γ. Default 0.005 (as for P0).
    pub declared_gamma_sigma: f64,
    /// σ of an undeclared P0 about `EngineConfig::default_p0_dbm` (dB). Default 10: the RSS at 1 m
    /// of Wi-Fi and BLE transmitters spans about −30 to −65 dBm with transmit power and antenna.
    pub unknown_p0_sigma_db: f64,
    /// σ of an undeclared γ about `EngineConfig::default_gamma`. Default 0.6: measured exponents
    /// span about 1.6 (corridors) to 3.5 (cluttered indoor) around free space's 2.
    pub unknown_gamma_sigma: f64,
    /// Random-walk intensity of P0 (dB²/s). Default 0.005: ~0.5 dB drift per minute at most
    /// (temperature, battery, a node turned on its mount).
    pub p0_walk_db2_per_s: f64,
    /// Random-walk intensity of γ (1/s). Default 5e-5: ~0.05 per minute (the paper's section 5.3:
    /// γ changes as the geometry and the ground under the link change).
    pub gamma_walk_per_s: f64,
    /// Estimate the nodes declared without P0 and γ together, as nodes of one site
    /// (`crate::estimation::channel_pool`): the site's channel has the undeclared prior above less
    /// the spread (`σ² − spread²`, so that a node nobody has heard is exactly that prior), each
    /// node's is spread about it by `node_p0_spread_db` / `node_gamma_spread`. Default on:
    /// alone, a node heard over a narrow span of ranges (a GPS period of seconds) cannot separate
    /// P0 from γ, and all of them slide the same way along that ridge, to where the prior's mean
    /// pulls them (README, "Self-calibration").
    pub pool_undeclared: bool,
    /// σ of one node's P0 about its site's (dB). Default 4: nodes of one deployment are mostly one
    /// kind of transmitter and receiver, whose RSS at 1 m differs by a few dB with the antenna,
    /// its mount and the unit; mixed hardware can set more.
    pub node_p0_spread_db: f64,
    /// σ of one node's γ about its site's. Default 0.3: at one site the exponent changes with
    /// the clutter along each node's links by a few tenths (the scenario grid's 2.0–3.0 is ±0.5).
    pub node_gamma_spread: f64,
}

impl Default for ChannelPrior {
    fn default() -> Self {
        Self {
            declared_p0_sigma_db: 0.05,
            declared_gamma_sigma: 0.005,
            unknown_p0_sigma_db: 10.0,
            unknown_gamma_sigma: 0.6,
            p0_walk_db2_per_s: 0.005,
            gamma_walk_per_s: 5e-5,
            pool_undeclared: true,
            node_p0_spread_db: 4.0,
            node_gamma_spread: 0.3,
        }
    }
}

impl ChannelPrior {
    /// Check every value is finite and positive (zero allowed for the walks).
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("declared_p0_sigma_db", self.declared_p0_sigma_db),
            ("declared_gamma_sigma", self.declared_gamma_sigma),
            ("unknown_p0_sigma_db", self.unknown_p0_sigma_db),
            ("unknown_gamma_sigma", self.unknown_gamma_sigma),
            ("node_p0_spread_db", self.node_p0_spread_db),
            ("node_gamma_spread", self.node_gamma_spread),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("channel.{name} must be a positive number, not {v}"));
            }
        }
        for (name, v) in [("p0_walk_db2_per_s", self.p0_walk_db2_per_s), ("gamma_walk_per_s", self.gamma_walk_per_s)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("channel.{name} must be a number ≥ 0, not {v}"));
            }
        }
        Ok(())
    }
}

/// Smallest γ an estimate may take (a value below is a filter gone wrong, not a channel).
pub(crate) const GAMMA_MIN: f64 = 1.0;
/// Largest γ an estimate may take.
pub(crate) const GAMMA_MAX: f64 = 6.0;

/// The estimate of one node's channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelEstimate {
    /// [P0 (dBm), γ].
    pub theta: Vector2<f64>,
    /// Covariance of θ.
    pub cov: Matrix2<f64>,
    /// Time of the estimate (s); `None` before the first update or prediction.
    pub t: Option<f64>,
    /// Prior covariance: the bound of the random walk.
    cap: Matrix2<f64>,
    q: Vector2<f64>,
    /// Reports used so far.
    pub updates: u64,
}

impl ChannelEstimate {
    /// An estimate starting at `mean` with independent σ `p0_sigma`, `gamma_sigma`, walking with
    /// `q_p0`, `q_gamma` per second.
    pub fn new(mean: Channel, p0_sigma: f64, gamma_sigma: f64, q_p0: f64, q_gamma: f64) -> Self {
        let cov = Matrix2::new(p0_sigma * p0_sigma, 0.0, 0.0, gamma_sigma * gamma_sigma);
        Self {
            theta: Vector2::new(mean.p0_dbm, mean.gamma),
            cov,
            t: None,
            cap: cov,
            q: Vector2::new(q_p0, q_gamma),
            updates: 0,
        }
    }

    /// The prior of a node: declared values (narrow) or the defaults (wide), per parameter.
    pub fn from_prior(
        p0: Option<f64>,
        gamma: Option<f64>,
        default_p0: f64,
        default_gamma: f64,
        prior: &ChannelPrior,
    ) -> Self {
        let (p0_mean, p0_sigma) = match p0 {
            Some(p) => (p, prior.declared_p0_sigma_db),
            None => (default_p0, prior.unknown_p0_sigma_db),
        };
        let (g_mean, g_sigma) = match gamma {
            Some(g) => (g, prior.declared_gamma_sigma),
            None => (default_gamma, prior.unknown_gamma_sigma),
        };
        Self::new(Channel::new(p0_mean, g_mean), p0_sigma, g_sigma, prior.p0_walk_db2_per_s, prior.gamma_walk_per_s)
    }

    pub fn channel(&self) -> Channel {
        Channel::new(self.theta.x, self.theta.y)
    }

    pub fn p0_sigma(&self) -> f64 {
        self.cov[(0, 0)].max(0.0).sqrt()
    }

    pub fn gamma_sigma(&self) -> f64 {
        self.cov[(1, 1)].max(0.0).sqrt()
    }

    /// Variance of the mean RSS at distance `d` due to the uncertainty of θ: `h Σ hᵀ`.
    pub fn rssi_variance(&self, d: f64) -> f64 {
        self.rssi_variance_at_log(d.max(MIN_DISTANCE_M).log10())
    }

    /// [`Self::rssi_variance`] at `lg = log10 d` (the caller's logarithm, on the hot path).
    pub fn rssi_variance_at_log(&self, lg: f64) -> f64 {
        mean_rssi_variance(&self.cov, lg)
    }

    /// Walk to time `t` (no-op for an earlier `t`): `Σ += q·Δ` per parameter, each variance capped
    /// at its prior.
    pub fn predict(&mut self, t: f64) {
        if !t.is_finite() {
            return;
        }
        let Some(t0) = self.t else {
            self.t = Some(t);
            return;
        };
        let dt = t - t0;
        if dt <= 0.0 {
            return;
        }
        for i in 0..2 {
            let v = self.cov[(i, i)];
            let next = (v + self.q[i] * dt).min(self.cap[(i, i)].max(v));
            self.cov[(i, i)] = next;
        }
        self.t = Some(t);
    }

    /// Innovation of a report `y` at distance `d` and its variance with measurement variance `r`.
    pub fn innovation(&self, d: f64, y: f64, r: f64) -> (f64, f64) {
        let pred = self.channel().rssi(d);
        (y - pred, self.rssi_variance(d) + r)
    }

    /// Replace the estimate by `mean` (γ kept within its bounds) with covariance `cov`, computed
    /// elsewhere (`crate::estimation::channel_pool`); a non-finite or non-positive one is ignored.
    pub fn set(&mut self, mean: Vector2<f64>, cov: Matrix2<f64>) {
        if mean.iter().chain(cov.iter()).all(|v| v.is_finite()) && cov[(0, 0)] > 0.0 && cov[(1, 1)] > 0.0 {
            self.theta = Vector2::new(mean.x, mean.y.clamp(GAMMA_MIN, GAMMA_MAX));
            self.cov = 0.5 * (cov + cov.transpose());
        }
    }

    /// Update with a report `y` (dBm) at distance `d` (m) whose error variance is `r` (dB²).
    pub fn update(&mut self, d: f64, y: f64, r: f64) -> Result<(), NumError> {
        if !(d.is_finite() && y.is_finite() && r.is_finite() && r > 0.0) {
            return Err(NumError::NonFinite("channel calibration report"));
        }
        let h = Vector2::new(1.0, -10.0 * d.max(MIN_DISTANCE_M).log10());
        let (nu, s) = self.innovation(d, y, r);
        let u = self.cov * h;
        let k = u / s;
        let theta = self.theta + k * nu;
        // Joseph form: (I − khᵀ) Σ (I − khᵀ)ᵀ + k r kᵀ.
        let a = Matrix2::identity() - k * h.transpose();
        let cov = a * self.cov * a.transpose() + k * k.transpose() * r;
        if !(theta.iter().all(|v| v.is_finite()) && cov[(0, 0)] > 0.0 && cov[(1, 1)] > 0.0) {
            return Err(NumError::NotPositiveDefinite("channel calibration"));
        }
        self.theta = theta;
        self.theta.y = self.theta.y.clamp(GAMMA_MIN, GAMMA_MAX);
        self.cov = 0.5 * (cov + cov.transpose());
        self.updates += 1;
        Ok(())
    }
}

/// Variance of the mean RSS `P0 − 10·γ·lg` at `lg = log10 d` for a covariance `cov` of [P0, γ].
pub(crate) fn mean_rssi_variance(cov: &Matrix2<f64>, lg: f64) -> f64 {
    let l = -10.0 * lg;
    (cov[(0, 0)] + 2.0 * l * cov[(0, 1)] + l * l * cov[(1, 1)]).max(0.0)
}

/// Variance to give one report of a link when its errors include a Gauss–Markov shadowing of
/// stationary variance `sigma_phi2` and correlation time `tau_s`, and the link reports every
/// `interval_s`: `σφ²·max(1, 2T/Δ)`. Processing n such reports in sequence gives the posterior
/// variance `≈ 2σφ²T/(nΔ)`, the variance of the mean of a Gauss–Markov process over a window
/// `nΔ ≫ T` — the filter does not take n correlated reports for n independent ones.
pub(crate) fn correlated_variance(sigma_phi2: f64, tau_s: f64, interval_s: f64) -> f64 {
    let ratio = if interval_s > 0.0 { 2.0 * tau_s / interval_s } else { 1.0 };
    sigma_phi2 * ratio.max(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    #[test]
    fn recovers_p0_and_gamma_from_known_distances_within_its_sigma() {
        let truth = Channel::new(-47.0, 2.6);
        let prior = ChannelPrior::default();
        let mut misses = 0;
        for seed in 0..40u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut est = ChannelEstimate::from_prior(None, None, -40.0, 2.0, &prior);
            for k in 0..400 {
                let d = rng.random_range(2.0..80.0);
                let y = truth.rssi(d) + 3.0 * rng.sample::<f64, _>(StandardNormal);
                est.predict(k as f64 * 0.1);
                est.update(d, y, 9.0).unwrap();
            }
            // Joint 2-D NEES below χ²₂(0.99) = 9.21 in all but a few seeds.
            let e = est.theta - Vector2::new(truth.p0_dbm, truth.gamma);
            let nees = (e.transpose() * est.cov.try_inverse().unwrap() * e)[0];
            if nees > 9.21 {
                misses += 1;
            }
            // 400 reports of 3 dB over 2–80 m: P0 to about a dB, γ to about 0.05.
            assert!(est.p0_sigma() < 1.5 && est.gamma_sigma() < 0.1, "{} {}", est.p0_sigma(), est.gamma_sigma());
        }
        assert!(misses <= 3, "{misses} of 40 seeds outside the 99 % region");
    }

    #[test]
    fn walk_is_bounded_by_the_prior() {
        let mut est = ChannelEstimate::new(Channel::new(-40.0, 2.0), 2.0, 0.2, 1.0, 1.0);
        est.predict(0.0);
        est.predict(1e6);
        assert_eq!(est.cov[(0, 0)], 4.0);
        assert!((est.cov[(1, 1)] - 0.04).abs() < 1e-15);
    }

    #[test]
    fn bad_reports_are_errors_not_nans() {
        let mut est = ChannelEstimate::new(Channel::new(-40.0, 2.0), 2.0, 0.2, 0.0, 0.0);
        assert!(est.update(f64::NAN, -60.0, 9.0).is_err());
        assert!(est.update(10.0, -60.0, 0.0).is_err());
        assert_eq!(est.updates, 0);
    }

    #[test]
    fn correlated_reports_are_not_counted_as_independent() {
        // 20 s correlation, 10 Hz: each report carries 1/400 of the information of an
        // independent one about the shadowing mean.
        assert_eq!(correlated_variance(4.0, 20.0, 0.1), 1600.0);
        assert_eq!(correlated_variance(4.0, 0.01, 0.1), 4.0);
    }
}
