//! The per-link filters of the range methods behind one trait, [`RangeFilter`], and the one
//! factory that picks a method's filter ([`new_link_filter`]). `engine::range` (the per-UAV
//! multilateration around them) only talks to the trait.
//!
//! Adding a range method: a `RangeMethod` variant (and its `MethodKind`), a type implementing
//! [`RangeFilter`] in a file of its own, and its arm in [`new_link_filter`] — the matches on
//! `RangeMethod` and `MethodKind` are exhaustive, so a method without its filter does not
//! compile.

use super::method::RangeMethod;
use crate::estimation::NumError;
use crate::estimation::channel::Channel;
use crate::estimation::ls::{BaselineMean, LsRanging};
use crate::estimation::params::NoiseParams;
use crate::estimation::range_ekf::{BiasModel, FadeGate, RangeEkfColored, RangeEkfImu, RangeEkfWhite, RangeParam};

/// What a report step may use besides the report: the IMU control input ψ over the step and its
/// variance (0 without IMU), and the fade gate (`None` when re-initialising a link).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Aid {
    pub psi: f64,
    pub psi_var: f64,
    pub gate: Option<FadeGate>,
}

/// One link's range filter.
pub(crate) trait RangeFilter: Send {
    /// Apply one report; the link's range and σ (m) after it.
    fn report(
        &mut self,
        t: f64,
        rssi_dbm: f64,
        ch: &Channel,
        aid: Aid,
        noise: &NoiseParams,
    ) -> Result<(f64, f64), NumError>;
    /// Range and σ for a fix at `t`; `last` is what the last report gave. A filter without a
    /// range state (a window) answers it unchanged; the EKFs propagate σ to `t`.
    fn at(&self, _t: f64, last: (f64, f64)) -> (f64, f64) {
        last
    }
    /// A trusted distance `d` (m) with variance `var` at `t` (GPS): whether the update worked
    /// and the range and σ after it, or `None` for a filter without a range state (it keeps its
    /// window).
    fn set_distance(&mut self, _t: f64, _d: f64, _var: f64) -> Option<(Result<(), NumError>, (f64, f64))> {
        None
    }
}

/// The settings a link filter is built from.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LinkSettings {
    pub window_s: f64,
    pub noise: NoiseParams,
    /// The noise of `ekf-colored-imu` (its smaller range random walk).
    pub noise_imu: NoiseParams,
    pub bias: BiasModel,
}

/// A fresh link filter of `method`: the one factory.
pub(crate) fn new_link_filter(method: RangeMethod, s: &LinkSettings) -> Box<dyn RangeFilter> {
    match method {
        RangeMethod::Baseline => Box::new(BaselineMean::new(s.window_s)),
        RangeMethod::Ls => Box::new(LsRanging::new(s.window_s)),
        RangeMethod::EkfWhite => Box::new(RangeEkfWhite::new(&s.noise)),
        RangeMethod::EkfColored => Box::new(RangeEkfColored::new(&s.noise, RangeParam::Distance)),
        RangeMethod::EkfColoredImu => Box::new(RangeEkfImu::new(&s.noise_imu, s.bias)),
    }
}

impl RangeFilter for BaselineMean {
    fn report(&mut self, t: f64, y: f64, ch: &Channel, _: Aid, noise: &NoiseParams) -> Result<(f64, f64), NumError> {
        self.push(t, y, ch)?;
        self.estimate(ch, noise)
    }
}

impl RangeFilter for LsRanging {
    fn report(&mut self, t: f64, y: f64, ch: &Channel, _: Aid, noise: &NoiseParams) -> Result<(f64, f64), NumError> {
        self.push(t, y)?;
        self.estimate(ch, noise)
    }
}

impl RangeFilter for RangeEkfWhite {
    fn report(&mut self, t: f64, y: f64, ch: &Channel, aid: Aid, _: &NoiseParams) -> Result<(f64, f64), NumError> {
        self.step(t, y, ch, aid.psi, aid.gate)?;
        Ok(self.range())
    }
    fn at(&self, t: f64, last: (f64, f64)) -> (f64, f64) {
        (last.0, self.variance_at(t).sqrt())
    }
    fn set_distance(&mut self, t: f64, d: f64, var: f64) -> Option<(Result<(), NumError>, (f64, f64))> {
        RangeEkfWhite::set_distance(self, t, d, var);
        Some((Ok(()), self.range()))
    }
}

impl RangeFilter for RangeEkfColored {
    fn report(&mut self, t: f64, y: f64, ch: &Channel, aid: Aid, _: &NoiseParams) -> Result<(f64, f64), NumError> {
        self.step_aided(t, y, ch, aid.psi, aid.psi_var, aid.gate)?;
        Ok(self.range())
    }
    fn at(&self, t: f64, last: (f64, f64)) -> (f64, f64) {
        (last.0, self.variance_at(t).sqrt())
    }
    fn set_distance(&mut self, t: f64, d: f64, var: f64) -> Option<(Result<(), NumError>, (f64, f64))> {
        let r = RangeEkfColored::set_distance(self, t, d, var);
        Some((r, self.range()))
    }
}

impl RangeFilter for RangeEkfImu {
    fn report(&mut self, t: f64, y: f64, ch: &Channel, aid: Aid, _: &NoiseParams) -> Result<(f64, f64), NumError> {
        self.step(t, y, ch, aid.psi, aid.psi_var, aid.gate)?;
        Ok(self.range())
    }
    fn at(&self, t: f64, last: (f64, f64)) -> (f64, f64) {
        (last.0, self.variance_at(t).sqrt())
    }
    fn set_distance(&mut self, t: f64, d: f64, var: f64) -> Option<(Result<(), NumError>, (f64, f64))> {
        let r = RangeEkfImu::set_distance(self, t, d, var);
        Some((r, self.range()))
    }
}
