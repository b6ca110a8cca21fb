//! The paper's "white-noise model" range EKF of one link (docs/METHOD.md eq. 12–23 with state `[d]`):
//! the coloured shadowing φ folded into `R = σv² + σφ²`, optional control input ψ, one-sided fade
//! gate (`range_ekf.rs`).

use super::NumError;
use super::channel::{Channel, MIN_DISTANCE_M};
use super::params::NoiseParams;
use super::range_ekf::{FadeGate, Innovation, StepOutcome, check_finite, fade_gate, step_outcome};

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
        fade_gate(gate, inn.nu, || inn.s, &mut self.rejected)?;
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
        let update = self.update_gated(y, ch, gate);
        step_outcome(update, || self.innovation(y, ch))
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
