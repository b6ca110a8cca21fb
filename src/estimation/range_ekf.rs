//! Range EKFs of one link, NOTES.md eq. 12–23.
//!
//! * [`RangeEkfWhite`] — the paper's "white-noise model": state `[d]`, the coloured shadowing φ
//!   folded into `R = σv² + σφ²`.
//! * [`RangeEkfColored`] — state `[d, φ]`, φ first-order Gauss–Markov (eq. 8–11):
//!   `A = [[1,0],[0,a]]`, `a = e^{−Δ/T}`, `Q = diag(q_d·Δ, σφ²(1−a²))`,
//!   `H = [−10γ/(d·ln10), 1]`, `R = σv²`, optional control input ψ (the range change the IMU
//!   predicts), Joseph-form update, `d ≥ MIN_DISTANCE_M`. With [`RangeParam::LogDistance`] the same
//!   filter runs on `ρ = ln d` (NOTES.md's remark: y is linear in ln d, so that filter is exactly a
//!   linear Kalman filter in its measurement) — an extra option; the paper's form is the default.
//!
//! Δ is the difference of report timestamps on the link (a repeated or out-of-order timestamp
//! gives Δ = 0: no prediction).
//!
//! **Initial covariance.** The print's `P(0) = 1` is in m²: it claims ±1 m after one RSS sample.
//! One sample at 30 m with γ = 2 and 4.5 dB of total noise only pins the distance to about ±15 m,
//! so with `P(0) = 1` the gain is tiny and a cold filter needs tens of seconds to walk off a bad
//! first inversion. We initialise instead with the linearised posterior of the first sample under a
//! flat prior on d and φ ~ N(0, σφ²): `d̂ = h⁻¹(y)`, `e_d = (φ+v)/H_d`, hence
//! `P_dd = (σφ²+σv²)/H_d²`, `P_dφ = −σφ²/H_d`, `P_φφ = σφ²` (positive definite whenever σv > 0).
//!
//! **Fade gate.** Deep fades are one-sided (RSS far *below* the prediction). With a [`FadeGate`],
//! an innovation `ν < −k·√S` is not applied, at most `max_consecutive` times in a row: after that
//! the filter accepts again, so a filter that truly lags a receding UAV is not locked out.

use nalgebra::{Matrix2, RowVector2, Vector2};

use super::NumError;
use super::channel::{Channel, LN10, MIN_DISTANCE_M};
use super::params::NoiseParams;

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
const GATED: &str = "gated";

fn check_finite(v: f64, what: &'static str) -> Result<f64, NumError> {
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

/// The paper's white-noise model: state `[d]`, `R = σv² + σφ²`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeEkfWhite {
    d: f64,
    p: f64,
    r: f64,
    q_d: f64,
    t_last: f64,
    initialised: bool,
    rejected: u32,
}

impl RangeEkfWhite {
    pub fn new(noise: &NoiseParams) -> Self {
        Self {
            d: 0.0,
            p: 0.0,
            r: noise.folded_variance_db2(),
            q_d: noise.q_d,
            t_last: 0.0,
            initialised: false,
            rejected: 0,
        }
    }

    pub fn is_initialised(&self) -> bool {
        self.initialised
    }

    /// Time of the last report applied (or gated).
    pub fn t_last(&self) -> f64 {
        self.t_last
    }

    /// Initialise from one sample inverted through the channel (`P = R/H_d²`).
    pub fn init(&mut self, t: f64, y: f64, ch: &Channel) {
        self.d = ch.distance(y);
        let h = ch.d_rssi_d_distance(self.d);
        self.p = self.r / (h * h);
        self.t_last = t;
        self.initialised = true;
        self.rejected = 0;
    }

    /// Predict by Δ with control input ψ (m): `d += ψ`, `P += q_d·Δ`.
    pub fn predict(&mut self, dt: f64, psi: f64) {
        self.d = (self.d + psi).max(MIN_DISTANCE_M);
        self.p += self.q_d * dt.max(0.0);
    }

    /// Innovation of `y` against the current state.
    pub fn innovation(&self, y: f64, ch: &Channel) -> Innovation {
        let h = ch.d_rssi_d_distance(self.d);
        Innovation { nu: y - ch.rssi(self.d), s: h * h * self.p + self.r }
    }

    /// Measurement update with `y` (Joseph form).
    pub fn update(&mut self, y: f64, ch: &Channel) -> Result<Innovation, NumError> {
        self.update_gated(y, ch, None)
    }

    /// The update unless `gate` rejects it (`Err(Singular(GATED))`); `h`, `H` evaluated once.
    #[allow(non_snake_case)]
    fn update_gated(&mut self, y: f64, ch: &Channel, gate: Option<FadeGate>) -> Result<Innovation, NumError> {
        let H = ch.d_rssi_d_distance(self.d);
        let inn = Innovation { nu: y - ch.rssi(self.d), s: H * H * self.p + self.r };
        if !(inn.s.is_finite() && inn.s > 0.0) {
            return Err(NumError::NotPositiveDefinite("range EKF innovation variance"));
        }
        if let Some(g) = gate {
            if inn.nu < -g.k_sigma * inn.s.sqrt() && self.rejected < g.max_consecutive {
                self.rejected += 1;
                return Err(NumError::Singular(GATED));
            }
            self.rejected = 0;
        }
        let K = self.p * H / inn.s;
        let ikh = 1.0 - K * H;
        let p = ikh * ikh * self.p + K * K * self.r;
        let d = check_finite(self.d + K * inn.nu, "range EKF state")?;
        self.p = check_finite(p, "range EKF covariance")?;
        self.d = d.max(MIN_DISTANCE_M);
        Ok(inn)
    }

    /// One report at `t`: initialise, or predict by the link's Δ then (gated) update.
    pub fn step(
        &mut self,
        t: f64,
        y: f64,
        ch: &Channel,
        psi: f64,
        gate: Option<FadeGate>,
    ) -> Result<StepOutcome, NumError> {
        check_finite(y, "RSS sample")?;
        check_finite(psi, "control input ψ")?;
        if !self.initialised {
            self.init(t, y, ch);
            return Ok(StepOutcome::Initialised);
        }
        let dt = (t - self.t_last).max(0.0);
        self.predict(dt, psi);
        self.t_last = self.t_last.max(t);
        match self.update_gated(y, ch, gate) {
            Ok(inn) => Ok(StepOutcome::Updated(inn)),
            Err(NumError::Singular(GATED)) => Ok(StepOutcome::Gated(self.innovation(y, ch))),
            Err(e) => Err(e),
        }
    }

    /// Replace the range by a trusted one (GPS): a linear update `z = d`, variance `var`.
    pub fn set_distance(&mut self, t: f64, d: f64, var: f64) {
        if !self.initialised {
            self.d = d.max(MIN_DISTANCE_M);
            self.p = var;
            self.t_last = t;
            self.initialised = true;
            return;
        }
        self.predict((t - self.t_last).max(0.0), 0.0);
        self.t_last = self.t_last.max(t);
        let k = self.p / (self.p + var);
        self.d = (self.d + k * (d - self.d)).max(MIN_DISTANCE_M);
        self.p = (1.0 - k) * (1.0 - k) * self.p + k * k * var;
    }

    /// Range estimate `(d, σ_d)` at the last report.
    pub fn range(&self) -> (f64, f64) {
        (self.d, self.p.sqrt())
    }

    /// Range variance propagated to `t ≥ t_last` (no measurement): `P + q_d·(t − t_last)`.
    pub fn variance_at(&self, t: f64) -> f64 {
        self.p + self.q_d * (t - self.t_last).max(0.0)
    }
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

/// State `[d, φ]` (or `[ln d, φ]`), φ first-order Gauss–Markov.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeEkfColored {
    x: Vector2<f64>,
    p_: Matrix2<f64>,
    noise: NoiseParams,
    /// Cached `(Δ, a, σφ²(1−a²))`: the exponential is recomputed only when Δ changes.
    gm: (f64, f64, f64),
    param: RangeParam,
    t_last: f64,
    initialised: bool,
    rejected: u32,
}

impl RangeEkfColored {
    pub fn new(noise: &NoiseParams, param: RangeParam) -> Self {
        Self {
            x: Vector2::zeros(),
            p_: Matrix2::zeros(),
            noise: *noise,
            gm: (0.0, 1.0, 0.0),
            param,
            t_last: 0.0,
            initialised: false,
            rejected: 0,
        }
    }

    pub fn is_initialised(&self) -> bool {
        self.initialised
    }

    pub fn t_last(&self) -> f64 {
        self.t_last
    }

    /// The state vector (`[d, φ]` or `[ln d, φ]`) and its covariance.
    #[allow(non_snake_case)]
    pub fn state(&self) -> (Vector2<f64>, Matrix2<f64>) {
        (self.x, self.p_)
    }

    fn min_state(&self) -> f64 {
        match self.param {
            RangeParam::Distance => MIN_DISTANCE_M,
            RangeParam::LogDistance => MIN_DISTANCE_M.ln(),
        }
    }

    /// `h(x)` and `H` at the state `x`.
    #[allow(non_snake_case)]
    #[inline]
    fn measurement(&self, x: &Vector2<f64>, ch: &Channel) -> (f64, RowVector2<f64>) {
        match self.param {
            RangeParam::Distance => (ch.rssi(x[0]) + x[1], RowVector2::new(ch.d_rssi_d_distance(x[0]), 1.0)),
            RangeParam::LogDistance => {
                let g = -10.0 * ch.gamma / LN10;
                (ch.p0_dbm + g * x[0] + x[1], RowVector2::new(g, 1.0))
            }
        }
    }

    /// Initialise from one sample (module doc: linearised posterior, not the print's P(0) = 1).
    pub fn init(&mut self, t: f64, y: f64, ch: &Channel) {
        let d0 = ch.distance(y);
        let (r0, h) = match self.param {
            RangeParam::Distance => (d0, ch.d_rssi_d_distance(d0)),
            RangeParam::LogDistance => (d0.ln(), -10.0 * ch.gamma / LN10),
        };
        let sp2 = self.noise.sigma_phi_db * self.noise.sigma_phi_db;
        let sv2 = self.noise.sigma_v_db * self.noise.sigma_v_db;
        self.x = Vector2::new(r0, 0.0);
        self.p_ = Matrix2::new((sp2 + sv2) / (h * h), -sp2 / h, -sp2 / h, sp2);
        self.t_last = t;
        self.initialised = true;
        self.rejected = 0;
    }

    /// Predict by Δ with control input ψ (a range change in metres).
    #[allow(non_snake_case)]
    pub fn predict(&mut self, dt: f64, psi: f64) {
        let dt = dt.max(0.0);
        if (dt - self.gm.0).abs() > 1e-9 * dt {
            let (a, q) = self.noise.gauss_markov_step(dt);
            self.gm = (dt, a, q);
        }
        let (_, a, q_phi) = self.gm;
        let q_r = match self.param {
            RangeParam::Distance => {
                self.x[0] = (self.x[0] + psi).max(MIN_DISTANCE_M);
                self.noise.q_d * dt
            }
            RangeParam::LogDistance => {
                let d = self.x[0].exp();
                let dn = (d + psi).max(MIN_DISTANCE_M);
                self.x[0] = dn.ln();
                // Var[ln d] ≈ Var[d]/d², and ∂ρ'/∂ρ = d/(d+ψ) ≈ 1 (kept at 1 for simplicity).
                self.noise.q_d * dt / (dn * dn)
            }
        };
        self.x[1] *= a;
        let A = Matrix2::new(1.0, 0.0, 0.0, a);
        self.p_ = A * self.p_ * A.transpose() + Matrix2::new(q_r, 0.0, 0.0, q_phi);
    }

    /// Innovation of `y` against the current state.
    #[allow(non_snake_case)]
    pub fn innovation(&self, y: f64, ch: &Channel) -> Innovation {
        let (h, H) = self.measurement(&self.x, ch);
        let r = self.noise.sigma_v_db * self.noise.sigma_v_db;
        Innovation { nu: y - h, s: (H * self.p_ * H.transpose())[0] + r }
    }

    /// Measurement update with `y` (Joseph form); the range stays ≥ `MIN_DISTANCE_M`.
    pub fn update(&mut self, y: f64, ch: &Channel) -> Result<Innovation, NumError> {
        self.update_gated(y, ch, None)
    }

    /// The update, unless `gate` rejects the innovation as a deep fade (then `Ok(Err(innovation))`
    /// with the state untouched). `h` and `H` are evaluated once.
    #[allow(non_snake_case)]
    fn update_gated(&mut self, y: f64, ch: &Channel, gate: Option<FadeGate>) -> Result<Innovation, NumError> {
        let (h, H) = self.measurement(&self.x, ch);
        let r = self.noise.sigma_v_db * self.noise.sigma_v_db;
        let nu = y - h;
        if let Some(g) = gate {
            let s = (H * self.p_ * H.transpose())[0] + r;
            if nu < -g.k_sigma * s.sqrt() && self.rejected < g.max_consecutive {
                self.rejected += 1;
                return Err(NumError::Singular(GATED));
            }
            self.rejected = 0;
        }
        let inn = joseph_update2(&mut self.x, &mut self.p_, nu, H, r)?;
        self.x[0] = self.x[0].max(self.min_state());
        Ok(inn)
    }

    /// One report at `t`: initialise, or predict by the link's Δ with ψ, then (gated) update.
    pub fn step(
        &mut self,
        t: f64,
        y: f64,
        ch: &Channel,
        psi: f64,
        gate: Option<FadeGate>,
    ) -> Result<StepOutcome, NumError> {
        self.step_aided(t, y, ch, psi, 0.0, gate)
    }

    /// [`Self::step`] with the variance `psi_var` (m²) of the control input added to the range's
    /// process noise (an uncertain line of sight makes ψ uncertain).
    pub fn step_aided(
        &mut self,
        t: f64,
        y: f64,
        ch: &Channel,
        psi: f64,
        psi_var: f64,
        gate: Option<FadeGate>,
    ) -> Result<StepOutcome, NumError> {
        check_finite(y, "RSS sample")?;
        check_finite(psi, "control input ψ")?;
        check_finite(psi_var, "control input variance")?;
        if !self.initialised {
            self.init(t, y, ch);
            return Ok(StepOutcome::Initialised);
        }
        let dt = (t - self.t_last).max(0.0);
        self.predict(dt, psi);
        let extra = match self.param {
            RangeParam::Distance => psi_var.max(0.0),
            RangeParam::LogDistance => psi_var.max(0.0) / self.x[0].exp().powi(2),
        };
        self.p_[(0, 0)] += extra;
        self.t_last = self.t_last.max(t);
        match self.update_gated(y, ch, gate) {
            Ok(inn) => Ok(StepOutcome::Updated(inn)),
            Err(NumError::Singular(GATED)) => Ok(StepOutcome::Gated(self.innovation(y, ch))),
            Err(e) => Err(e),
        }
    }

    /// A trusted range (GPS): linear update `z = d` (or `ln d`) with variance `var` (m²). The
    /// cross-covariance carries the information to φ.
    pub fn set_distance(&mut self, t: f64, d: f64, var: f64) -> Result<(), NumError> {
        let d = d.max(MIN_DISTANCE_M);
        let (z, r) = match self.param {
            RangeParam::Distance => (d, var),
            RangeParam::LogDistance => (d.ln(), var / (d * d)),
        };
        if !self.initialised {
            let sp2 = self.noise.sigma_phi_db * self.noise.sigma_phi_db;
            self.x = Vector2::new(z, 0.0);
            self.p_ = Matrix2::new(r, 0.0, 0.0, sp2);
            self.t_last = t;
            self.initialised = true;
            return Ok(());
        }
        self.predict((t - self.t_last).max(0.0), 0.0);
        self.t_last = self.t_last.max(t);
        let nu = z - self.x[0];
        joseph_update2(&mut self.x, &mut self.p_, nu, RowVector2::new(1.0, 0.0), r)?;
        self.x[0] = self.x[0].max(self.min_state());
        Ok(())
    }

    /// Range estimate `(d, σ_d)` at the last report (for ρ = ln d: `d = e^ρ`, `σ_d = d·σ_ρ`).
    pub fn range(&self) -> (f64, f64) {
        let s = self.p_[(0, 0)].max(0.0).sqrt();
        match self.param {
            RangeParam::Distance => (self.x[0], s),
            RangeParam::LogDistance => {
                let d = self.x[0].exp();
                (d, d * s)
            }
        }
    }

    /// Range variance (m²) propagated to `t ≥ t_last` without a measurement.
    pub fn variance_at(&self, t: f64) -> f64 {
        let (_, s) = self.range();
        s * s + self.noise.q_d * (t - self.t_last).max(0.0)
    }

    /// The shadowing estimate φ̂ (dB).
    pub fn phi(&self) -> f64 {
        self.x[1]
    }
}

#[cfg(test)]
#[path = "range_ekf_tests.rs"]
mod tests;
