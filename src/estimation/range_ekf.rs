//! Range EKFs of one link, docs/METHOD.md eq. 12–23: the types they share (innovation, fade gate, step
//! outcome, Joseph update, parametrisation) and the re-export of the three filters:
//!
//! * [`RangeEkfWhite`] (`range_ekf_white.rs`) — the paper's "white-noise model": state `[d]`, the
//!   coloured shadowing φ folded into `R = σv² + σφ²`.
//! * [`RangeEkfColored`] (`range_ekf_colored.rs`) — state `[d, φ]`, φ first-order Gauss–Markov
//!   (eq. 8–11), optional control input ψ (the range change the IMU predicts).
//! * [`RangeEkfImu`] (`range_ekf_imu.rs`) — state `[d, φ, b]`: the coloured filter plus the
//!   projected IMU velocity bias b on the link, so that ψ's bias is learned, not integrated
//!   (docs/METHOD.md "IMU aid" and "Pitfalls").
//!
//! Δ is the difference of report timestamps on the link (a repeated or out-of-order timestamp
//! gives Δ = 0: no prediction).
//!
//! **Fade gate.** Deep fades are one-sided (RSS far *below* the prediction). With a [`FadeGate`],
//! an innovation `ν < −k·√S` is not applied, at most `max_consecutive` times in a row: after that
//! the filter accepts again, so a filter that truly lags a receding UAV is not locked out.

use nalgebra::{Matrix2, RowVector2, Vector2};

use super::NumError;

pub use super::range_ekf_colored::RangeEkfColored;
pub use super::range_ekf_imu::{BiasModel, RangeEkfImu};
pub use super::range_ekf_white::RangeEkfWhite;

/// Innovation of one RSS report against the filter's prediction: `ν = y − h(x̃)`, `S = HP̃Hᵀ + R`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation {
    /// y − h(x̃) (dB).
    pub nu: f64,
    /// Innovation variance (dB²).
    pub s: f64,
}

impl Innovation {
    /// ν/√S: the normalised innovation (dimensionless).
    pub fn normalised(&self) -> f64 {
        self.nu / self.s.sqrt()
    }
}

/// One-sided deep-fade gate (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FadeGate {
    /// Reject when ν < −k·√S.
    pub k_sigma: f64,
    /// Accept anyway after this many consecutive rejections on the link.
    pub max_consecutive: u32,
}

impl Default for FadeGate {
    /// k = 3 (a 3σ drop has probability 0.13 % under the model) and 10 rejections (1 s at 10 Hz).
    fn default() -> Self {
        Self { k_sigma: 3.0, max_consecutive: 10 }
    }
}

/// What one report did to a range filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepOutcome {
    /// First report: the filter was initialised from it.
    Initialised,
    /// The report was applied.
    Updated(Innovation),
    /// The report was rejected as a deep fade (the prediction was kept).
    Gated(Innovation),
}

/// Internal marker of a gated update (never returned to callers).
pub(crate) const GATED: &str = "gated";

/// The fade gate's decision on innovation `nu` (its variance `s()` is computed only with a gate):
/// `Err(Singular(GATED))` on a rejection, counted in `rejected`; an acceptance resets the count.
pub(crate) fn fade_gate(
    gate: Option<FadeGate>,
    nu: f64,
    s: impl FnOnce() -> f64,
    rejected: &mut u32,
) -> Result<(), NumError> {
    if let Some(g) = gate {
        if nu < -g.k_sigma * s().sqrt() && *rejected < g.max_consecutive {
            *rejected += 1;
            return Err(NumError::Singular(GATED));
        }
        *rejected = 0;
    }
    Ok(())
}

/// A gated update's result as a [`StepOutcome`]: a gated report gives `gated()` (the innovation
/// against the kept prediction).
pub(crate) fn step_outcome(
    update: Result<Innovation, NumError>,
    gated: impl FnOnce() -> Innovation,
) -> Result<StepOutcome, NumError> {
    match update {
        Ok(inn) => Ok(StepOutcome::Updated(inn)),
        Err(NumError::Singular(GATED)) => Ok(StepOutcome::Gated(gated())),
        Err(e) => Err(e),
    }
}

pub(crate) fn check_finite(v: f64, what: &'static str) -> Result<f64, NumError> {
    if v.is_finite() { Ok(v) } else { Err(NumError::NonFinite(what)) }
}

/// Joseph-form scalar-measurement update of a 2-state filter. Returns the innovation.
#[allow(non_snake_case)]
#[inline]
pub(crate) fn joseph_update2(
    x: &mut Vector2<f64>,
    P: &mut Matrix2<f64>,
    nu: f64,
    H: RowVector2<f64>,
    R: f64,
) -> Result<Innovation, NumError> {
    let PHt = *P * H.transpose();
    let s = (H * PHt)[0] + R;
    if !(s.is_finite() && s > 0.0) {
        return Err(NumError::NotPositiveDefinite("range EKF innovation variance"));
    }
    let K = PHt / s;
    let IKH = Matrix2::identity() - K * H;
    let mut Pn = IKH * *P * IKH.transpose() + K * K.transpose() * R;
    let off = 0.5 * (Pn[(0, 1)] + Pn[(1, 0)]);
    Pn[(0, 1)] = off;
    Pn[(1, 0)] = off;
    let xn = *x + K * nu;
    if !(xn.iter().all(|v| v.is_finite()) && Pn.iter().all(|v| v.is_finite())) {
        return Err(NumError::NonFinite("range EKF state"));
    }
    if Pn[(0, 0)] <= 0.0 || Pn[(1, 1)] < 0.0 {
        return Err(NumError::NotPositiveDefinite("range EKF covariance"));
    }
    *x = xn;
    *P = Pn;
    Ok(Innovation { nu, s })
}

/// Parametrisation of the range state of [`RangeEkfColored`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RangeParam {
    /// The paper's form: state d (m).
    #[default]
    Distance,
    /// State ρ = ln d: the measurement is linear in ρ.
    LogDistance,
}

#[cfg(test)]
#[path = "range_ekf_tests.rs"]
mod tests;
