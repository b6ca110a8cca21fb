//! The paper's coloured range EKF of one link, docs/METHOD.md eq. 12–23: state `[d, φ]`, φ first-order
//! Gauss–Markov (eq. 8–11): `A = [[1,0],[0,a]]`, `a = e^{−Δ/T}`, `Q = diag(q_d·Δ, σφ²(1−a²))`,
//! `H = [−10γ/(d·ln10), 1]`, `R = σv²`, optional control input ψ (the range change the IMU
//! predicts), Joseph-form update, `d ≥ MIN_DISTANCE_M`. With [`RangeParam::LogDistance`] the same
//! filter runs on `ρ = ln d` (docs/METHOD.md's remark: y is linear in ln d, so that filter is exactly a
//! linear Kalman filter in its measurement) — an extra option; the paper's form is the default.
//!
//! **Initial covariance.** The print's `P(0) = 1` is in m²: it claims ±1 m after one RSS sample.
//! One sample at 30 m with γ = 2 and 4.5 dB of total noise only pins the distance to about ±15 m,
//! so with `P(0) = 1` the gain is tiny and a cold filter needs tens of seconds to walk off a bad
//! first inversion. We initialise instead with the linearised posterior of the first sample under a
//! flat prior on d and φ ~ N(0, σφ²): `d̂ = h⁻¹(y)`, `e_d = (φ+v)/H_d`, hence
//! `P_dd = (σφ²+σv²)/H_d²`, `P_dφ = −σφ²/H_d`, `P_φφ = σφ²` (positive definite whenever σv > 0).

use nalgebra::{Matrix2, RowVector2, Vector2};

use super::NumError;
use super::channel::{Channel, LN10, MIN_DISTANCE_M};
use super::params::NoiseParams;
use super::range_ekf::{
    FadeGate, Innovation, RangeParam, StepOutcome, check_finite, fade_gate, joseph_update2, step_outcome,
};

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
        fade_gate(gate, nu, || (H * self.p_ * H.transpose())[0] + r, &mut self.rejected)?;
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
        let update = self.update_gated(y, ch, gate);
        step_outcome(update, || self.innovation(y, ch))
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
