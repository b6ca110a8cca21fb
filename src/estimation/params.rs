//! Noise parameters of the channel and motion models (docs/METHOD.md eq. 8–13), with documented defaults.
//!
//! They come from configuration or from `swarmloc allan`'s fit of docs/METHOD.md eq. 6–11.

use serde::{Deserialize, Serialize};

/// Noise parameters shared by the range filters and the tight filter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct NoiseParams {
    /// White RSS noise standard deviation σv (dB), per sample.
    pub sigma_v_db: f64,
    /// Stationary standard deviation σφ (dB) of the Gauss–Markov shadowing φ.
    pub sigma_phi_db: f64,
    /// Correlation time T = 1/β (s) of φ.
    pub tau_s: f64,
    /// Range random-walk intensity q_d (m²/s): `Var[w] = q_d·Δ` (docs/METHOD.md eq. 12). Default 16: a
    /// UAV at a few m/s whose radial speed (≈ 2 m/s rms) persists for seconds moves its range by
    /// ≈ 4 m in 1 s; on the single-link series of `tests/range_paper_claim.rs` (tuning seeds 11–15,
    /// σφ 4 dB, T 5 s) the q_d sweep 0.05…64 gave the lowest `ekf-colored` range p80 at 16 (white:
    /// 4, within 10 % of 16). The IMU-aided filter uses `engine::range::IMU_Q_D` instead.
    pub q_d: f64,
}

impl Default for NoiseParams {
    /// Defaults for the paper's set-up (open field, 2.4 GHz, 10 Hz; README "Noise parameters"):
    /// σφ = 2 dB and T = 20 s as read off the paper's Allan figure (the curve leaves slope −1 and
    /// turns positive near lg τ = 1; the derivation is in `trace::sim_config`), and σv = 3.5 dB, what
    /// `swarmloc allan` fits on simulated paper flights (3 dB white noise plus integer-dBm
    /// quantisation and deep fades; 3.49 and 3.50 dB on seeds 1 and 100). For other radios and
    /// sites, fit them with `swarmloc allan` on a calibration trace (`--out` writes a config file).
    fn default() -> Self {
        Self { sigma_v_db: 3.5, sigma_phi_db: 2.0, tau_s: 20.0, q_d: 16.0 }
    }
}

impl NoiseParams {
    /// Total RSS variance when φ is folded into the white noise (the paper's "white-noise model").
    pub fn folded_variance_db2(&self) -> f64 {
        self.sigma_v_db * self.sigma_v_db + self.sigma_phi_db * self.sigma_phi_db
    }

    /// Gauss–Markov coefficient a = e^{−Δ/T} and driving-noise variance σφ²(1 − a²) for step Δ.
    pub fn gauss_markov_step(&self, dt: f64) -> (f64, f64) {
        let a = (-dt.max(0.0) / self.tau_s.max(1e-9)).exp();
        (a, self.sigma_phi_db * self.sigma_phi_db * (1.0 - a * a))
    }
}
