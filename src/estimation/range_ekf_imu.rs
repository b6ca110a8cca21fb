//! The IMU-aided range EKF of one link (`ekf-colored-imu`): the coloured filter of docs/METHOD.md
//! eq. 12–23 (`range_ekf_colored.rs`) with the range-rate bias of the IMU as a third state.
//!
//! docs/METHOD.md "IMU aid": ψ = (v_imu · u)·Δ, u the unit line of sight node → UAV. An inertial velocity
//! carries a bias β (a MEMS unit's drifts by centimetres per second per √s), so ψ = (v·u)Δ + (β·u)Δ:
//! a filter that adds ψ and leaves the error to a small range random walk integrates the bias and
//! walks away (docs/METHOD.md "Pitfalls": model the bias). Here the projected bias `b = β·u` of the link
//! is a state, a random walk (it moves both with β and with the line of sight):
//!
//! * state `x = [d, φ, b]`; `d' = d + ψ − b·Δ`, `φ' = a·φ`, `b' = b`;
//! * `F = [[1, 0, −Δ], [0, a, 0], [0, 0, 1]]`, `Q = diag(q_d·Δ + Var ψ, σφ²(1−a²), q_b·Δ)`;
//! * `H = [−10γ/(d·ln10), 1, 0]`, `R = σv²`; Joseph-form update, `d ≥ MIN_DISTANCE_M`;
//! * initial `[d, φ]` block as the coloured filter's (its module doc), `b = 0`, `P_bb = σ_b0²`,
//!   no initial cross-covariance with b.
//!
//! b is observable because the RSS pins d on time scales beyond T (φ is stationary, b is not), and
//! a GPS range (`set_distance`) pins it quickly.

use nalgebra::{Matrix3, RowVector3, Vector3};

use super::NumError;
use super::channel::{Channel, MIN_DISTANCE_M};
use super::params::NoiseParams;
use super::range_ekf::{FadeGate, Innovation, StepOutcome, check_finite, fade_gate, step_outcome};

/// Prior and dynamics of the projected IMU velocity bias b (m/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasModel {
    /// Initial standard deviation of b (m/s).
    pub sigma0_mps: f64,
    /// Random-walk intensity of b (m²/s³): `Var[Δb] = q_b·Δ`.
    pub q_b: f64,
}

/// Joseph-form scalar-measurement update of a 3-state filter. Returns the innovation.
#[allow(non_snake_case)]
#[inline]
fn joseph_update3(
    x: &mut Vector3<f64>,
    P: &mut Matrix3<f64>,
    nu: f64,
    H: RowVector3<f64>,
    R: f64,
) -> Result<Innovation, NumError> {
    let PHt = *P * H.transpose();
    let s = (H * PHt)[0] + R;
    if !(s.is_finite() && s > 0.0) {
        return Err(NumError::NotPositiveDefinite("IMU range EKF innovation variance"));
    }
    let K = PHt / s;
    let IKH = Matrix3::identity() - K * H;
    let Pn = IKH * *P * IKH.transpose() + K * K.transpose() * R;
    let Pn = (Pn + Pn.transpose()) * 0.5;
    let xn = *x + K * nu;
    if !(xn.iter().all(|v| v.is_finite()) && Pn.iter().all(|v| v.is_finite())) {
        return Err(NumError::NonFinite("IMU range EKF state"));
    }
    if Pn[(0, 0)] <= 0.0 || Pn[(1, 1)] < 0.0 || Pn[(2, 2)] < 0.0 {
        return Err(NumError::NotPositiveDefinite("IMU range EKF covariance"));
    }
    debug_assert!((Pn - Pn.transpose()).abs().max() == 0.0);
    *x = xn;
    *P = Pn;
    Ok(Innovation { nu, s })
}

/// State `[d, φ, b]`: range, Gauss–Markov shadowing, projected IMU velocity bias.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeEkfImu {
    x: Vector3<f64>,
    p_: Matrix3<f64>,
    noise: NoiseParams,
    bias: BiasModel,
    /// Cached `(Δ, a, σφ²(1−a²))`: the exponential is recomputed only when Δ changes.
    gm: (f64, f64, f64),
    t_last: f64,
    initialised: bool,
    rejected: u32,
}

impl RangeEkfImu {
    pub fn new(noise: &NoiseParams, bias: BiasModel) -> Self {
        Self {
            x: Vector3::zeros(),
            p_: Matrix3::zeros(),
            noise: *noise,
            bias,
            gm: (0.0, 1.0, 0.0),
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

    /// The state vector `[d, φ, b]` and its covariance.
    pub fn state(&self) -> (Vector3<f64>, Matrix3<f64>) {
        (self.x, self.p_)
    }

    /// Initialise from one sample: the coloured filter's `[d, φ]` prior, `b ~ N(0, σ_b0²)`.
    pub fn init(&mut self, t: f64, y: f64, ch: &Channel) {
        let d0 = ch.distance(y);
        let h = ch.d_rssi_d_distance(d0);
        let sp2 = self.noise.sigma_phi_db * self.noise.sigma_phi_db;
        let sv2 = self.noise.sigma_v_db * self.noise.sigma_v_db;
        let sb2 = self.bias.sigma0_mps * self.bias.sigma0_mps;
        self.x = Vector3::new(d0, 0.0, 0.0);
        self.p_ = Matrix3::new((sp2 + sv2) / (h * h), -sp2 / h, 0.0, -sp2 / h, sp2, 0.0, 0.0, 0.0, sb2);
        self.t_last = t;
        self.initialised = true;
        self.rejected = 0;
    }

    /// Predict by Δ with control input ψ (m, the IMU's range change) of variance `psi_var` (m²).
    #[allow(non_snake_case)]
    pub fn predict(&mut self, dt: f64, psi: f64, psi_var: f64) {
        let dt = dt.max(0.0);
        if (dt - self.gm.0).abs() > 1e-9 * dt {
            let (a, q) = self.noise.gauss_markov_step(dt);
            self.gm = (dt, a, q);
        }
        let (_, a, q_phi) = self.gm;
        self.x[0] = (self.x[0] + psi - self.x[2] * dt).max(MIN_DISTANCE_M);
        self.x[1] *= a;
        let F = Matrix3::new(1.0, 0.0, -dt, 0.0, a, 0.0, 0.0, 0.0, 1.0);
        let Q =
            Matrix3::from_diagonal(&Vector3::new(self.noise.q_d * dt + psi_var.max(0.0), q_phi, self.bias.q_b * dt));
        self.p_ = F * self.p_ * F.transpose() + Q;
    }

    /// `h(x)` and `H` at the current state.
    #[allow(non_snake_case)]
    #[inline]
    fn measurement(&self, ch: &Channel) -> (f64, RowVector3<f64>) {
        (ch.rssi(self.x[0]) + self.x[1], RowVector3::new(ch.d_rssi_d_distance(self.x[0]), 1.0, 0.0))
    }

    /// Innovation of `y` against the current state.
    #[allow(non_snake_case)]
    pub fn innovation(&self, y: f64, ch: &Channel) -> Innovation {
        let (h, H) = self.measurement(ch);
        let r = self.noise.sigma_v_db * self.noise.sigma_v_db;
        Innovation { nu: y - h, s: (H * self.p_ * H.transpose())[0] + r }
    }

    /// The update, unless `gate` rejects the innovation as a deep fade (`Err(Singular(GATED))`,
    /// state untouched).
    #[allow(non_snake_case)]
    fn update_gated(&mut self, y: f64, ch: &Channel, gate: Option<FadeGate>) -> Result<Innovation, NumError> {
        let (h, H) = self.measurement(ch);
        let r = self.noise.sigma_v_db * self.noise.sigma_v_db;
        let nu = y - h;
        fade_gate(gate, nu, || (H * self.p_ * H.transpose())[0] + r, &mut self.rejected)?;
        let inn = joseph_update3(&mut self.x, &mut self.p_, nu, H, r)?;
        self.x[0] = self.x[0].max(MIN_DISTANCE_M);
        Ok(inn)
    }

    /// One report at `t`: initialise, or predict by the link's Δ with ψ (variance `psi_var`), then
    /// (gated) update.
    pub fn step(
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
        self.predict((t - self.t_last).max(0.0), psi, psi_var);
        self.t_last = self.t_last.max(t);
        let update = self.update_gated(y, ch, gate);
        step_outcome(update, || self.innovation(y, ch))
    }

    /// A trusted range (GPS): linear update `z = d` with variance `var` (m²). The prediction to `t`
    /// uses ψ = 0 (the caller has no IMU step to give), so b's correlation carries over.
    pub fn set_distance(&mut self, t: f64, d: f64, var: f64) -> Result<(), NumError> {
        let d = d.max(MIN_DISTANCE_M);
        if !self.initialised {
            let sp2 = self.noise.sigma_phi_db * self.noise.sigma_phi_db;
            let sb2 = self.bias.sigma0_mps * self.bias.sigma0_mps;
            self.x = Vector3::new(d, 0.0, 0.0);
            self.p_ = Matrix3::from_diagonal(&Vector3::new(var, sp2, sb2));
            self.t_last = t;
            self.initialised = true;
            return Ok(());
        }
        self.predict((t - self.t_last).max(0.0), 0.0, 0.0);
        self.t_last = self.t_last.max(t);
        let nu = d - self.x[0];
        joseph_update3(&mut self.x, &mut self.p_, nu, RowVector3::new(1.0, 0.0, 0.0), var)?;
        self.x[0] = self.x[0].max(MIN_DISTANCE_M);
        Ok(())
    }

    /// Range estimate `(d, σ_d)` at the last report.
    pub fn range(&self) -> (f64, f64) {
        (self.x[0], self.p_[(0, 0)].max(0.0).sqrt())
    }

    /// Range variance (m²) propagated to `t ≥ t_last` without a measurement.
    pub fn variance_at(&self, t: f64) -> f64 {
        self.p_[(0, 0)].max(0.0) + self.noise.q_d * (t - self.t_last).max(0.0)
    }

    /// The bias estimate `(b, σ_b)` (m/s): the IMU's velocity bias projected on the line of sight.
    pub fn bias(&self) -> (f64, f64) {
        (self.x[2], self.p_[(2, 2)].max(0.0).sqrt())
    }

    /// The shadowing estimate φ̂ (dB).
    pub fn phi(&self) -> f64 {
        self.x[1]
    }
}
