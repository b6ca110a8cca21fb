//! The log-distance channel model, docs/METHOD.md eq. 4–5:
//! `y = P0 − 10·γ·log10(d/d0) + φ + v`, d0 = 1 m.

/// Smallest distance the model is evaluated at (m); keeps `log10 d` finite and `d` positive.
pub const MIN_DISTANCE_M: f64 = 0.1;

/// ln(10), for derivatives of `10·γ·log10 d`.
pub const LN10: f64 = std::f64::consts::LN_10;

/// Mean received power as a function of distance for one link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Channel {
    /// RSS at 1 m (dBm).
    pub p0_dbm: f64,
    /// Path-loss exponent γ.
    pub gamma: f64,
}

impl Channel {
    pub const fn new(p0_dbm: f64, gamma: f64) -> Self {
        Self { p0_dbm, gamma }
    }

    /// Mean RSS at distance `d` (m), without φ and v.
    #[inline]
    pub fn rssi(&self, d: f64) -> f64 {
        self.p0_dbm - 10.0 * self.gamma * d.max(MIN_DISTANCE_M).log10()
    }

    /// The distance whose mean RSS is `rssi_dbm` (the model inverted), clamped to `MIN_DISTANCE_M`.
    #[inline]
    pub fn distance(&self, rssi_dbm: f64) -> f64 {
        10f64.powf((self.p0_dbm - rssi_dbm) / (10.0 * self.gamma)).max(MIN_DISTANCE_M)
    }

    /// ∂y/∂d = −10γ/(d·ln10): the `H` entry of docs/METHOD.md eq. 12–23.
    #[inline]
    pub fn d_rssi_d_distance(&self, d: f64) -> f64 {
        -10.0 * self.gamma / (d.max(MIN_DISTANCE_M) * LN10)
    }

    /// Standard deviation of the distance implied by an RSS standard deviation `sigma_db` at `d`
    /// (first-order propagation through the inverse model).
    #[inline]
    pub fn distance_sigma(&self, d: f64, sigma_db: f64) -> f64 {
        sigma_db / self.d_rssi_d_distance(d).abs()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn inverse_round_trips() {
        let ch = Channel::new(-45.0, 2.2);
        for d in [0.5, 1.0, 3.7, 25.0, 59.0] {
            assert_relative_eq!(ch.distance(ch.rssi(d)), d, max_relative = 1e-12);
        }
        assert_relative_eq!(ch.rssi(1.0), -45.0);
    }

    #[test]
    fn derivative_matches_finite_difference() {
        let ch = Channel::new(-40.0, 3.0);
        let d = 12.0;
        let h = 1e-6;
        let fd = (ch.rssi(d + h) - ch.rssi(d - h)) / (2.0 * h);
        assert_relative_eq!(ch.d_rssi_d_distance(d), fd, max_relative = 1e-6);
    }
}
