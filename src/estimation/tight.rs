//! The `tight` filter: one extended Kalman filter per UAV on position and velocity plus a coloured
//! bias per link, updated directly with every RSS report (no intermediate range).
//!
//! State (`NX` = 10 + [`MAX_LINKS`]):
//! ```text
//!   x = [ p (3) | v (3) | b_imu (3) | z_off (1) | b_1 … b_MAX_LINKS ]
//! ```
//! - Motion: nearly-constant velocity driven by white acceleration of PSD q (per axis,
//!   `TightParams::accel_psd_h/v`): `p ← p + Δ·v`, `Q_pp = qΔ³/3, Q_pv = qΔ²/2, Q_vv = qΔ`.
//! - Link bias b_j: first-order Gauss–Markov in dB, docs/METHOD.md eq. 8–11: `b ← a·b + w`,
//!   `a = e^{−Δ/T}`, `Var w = σφ²(1 − a²)` (σφ, T from [`NoiseParams`]).
//! - IMU velocity bias b_imu and barometric offset z_off: Gauss–Markov too, with long correlation
//!   times (a slow drift that stays bounded when the sensor is absent).
//! - RSS measurement, docs/METHOD.md eq. 4–5 with φ as a state:
//!   `y = P0_j − 10γ_j·log10 ‖p − r_j‖ + b_j + v`, `H = [−10γ/(ln10·d²)·(p − r_j)ᵀ, 0…, 1 (b_j)]`,
//!   `R = σv² + 1/12` (integer-dBm quantisation).
//! - IMU: `v_imu = v + b_imu + n`; baro: `alt = p_z + z_off + n`; GPS: `pos = p + n`.
//!
//! Every measurement is a scalar update with a sparse row `H` (≤ 4 non-zeros), done as the
//! symmetric rank-1 form `P ← P − (PHᵀ)(PHᵀ)ᵀ/S` (equal to the Joseph form for the optimal gain,
//! and exactly symmetric in floating point); the predict applies the structured `F` as row and
//! column operations. No heap allocation anywhere. After each step the state is checked finite and
//! the covariance diagonal positive; a failure is a [`NumError`], never a NaN.
//!
//! Gating (docs/METHOD.md "pitfalls"): deep fades are one-sided, so only innovations far *below* the
//! prediction are rejected, and never more than `fade_max_consecutive` in a row on one link (then
//! they are used down-weighted to the gate); high innovations are Huber down-weighted, never
//! rejected.

mod hypotheses;
mod imm;
mod init;
mod params;

pub use hypotheses::{TightHypotheses, side_odds};
pub use imm::TightModes;
pub use init::{InitLink, InitSolution, multilaterate};
pub use params::{CONSIDER_MIN_GAMMA_SIGMA, CONSIDER_MIN_P0_SIGMA_DB, TightParams};

use nalgebra::{Matrix2, Matrix3, SMatrix, SVector, Vector2, Vector3};

use super::NumError;
use super::channel::{Channel, LN10};
use super::params::NoiseParams;

/// Number of link-bias slots (≥ 12: the real traces have 12 nodes).
pub const MAX_LINKS: usize = 16;
/// Index of p in the state.
pub const IP: usize = 0;
/// Index of v.
pub const IV: usize = 3;
/// Index of the IMU velocity bias.
pub const IB: usize = 6;
/// Index of the barometric offset.
pub const IZ: usize = 9;
/// Index of the first link bias.
pub const IL: usize = 10;
/// State dimension.
pub const NX: usize = IL + MAX_LINKS;

/// Number of consider parameters: [δP0, δγ] per link slot.
pub const NT: usize = 2 * MAX_LINKS;

pub type StateVec = SVector<f64, NX>;
/// Sensitivity of the state to the consider parameters (see `TightFilter::sens`).
pub type Sensitivity = SMatrix<f64, NX, NT>;
/// Covariance of the consider parameters (see `TightFilter::theta_cov`).
pub type ThetaCov = SMatrix<f64, NT, NT>;
#[allow(non_snake_case)]
pub type StateCov = SMatrix<f64, NX, NX>;

/// Whiteness check of the RSS innovations (Mehra's test): if the filter's noise model is right,
/// its normalised innovations `e = ν/√S` have unit variance and are uncorrelated in time. A
/// positive lag-one correlation `rho1` between consecutive reports of one link means that a
/// slowly varying error (shadowing, a channel error) is not modelled, so the covariance is too
/// small; a negative one that the link biases absorb too much. Rejected fades are left out.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct InnovationStats {
    /// Pairs of consecutive normalised innovations of one link.
    pub pairs: u64,
    sum_lag: f64,
    sum_cur2: f64,
    sum_prev2: f64,
    /// Products `e_k·e_{k−L}` of one link's normalised innovations at the lags [`LONG_LAGS`],
    /// with their counts (the sums of squares are those of lag one).
    long_sum: [f64; N_LONG_LAGS],
    long_pairs: [u64; N_LONG_LAGS],
}

/// Lags (in reports of one link) beyond the first at which the innovations' correlation is kept.
pub const LONG_LAGS: [usize; N_LONG_LAGS] = [2, 4, 8, 16];
pub const N_LONG_LAGS: usize = 4;
/// Length of the per-link history of normalised innovations (the longest lag).
pub const LAG_HISTORY: usize = 16;

impl InnovationStats {
    pub fn add_pair(&mut self, prev: f64, cur: f64) {
        if prev.is_finite() && cur.is_finite() {
            self.pairs += 1;
            self.sum_lag += prev * cur;
            self.sum_cur2 += cur * cur;
            self.sum_prev2 += prev * prev;
        }
    }

    pub fn merge(&mut self, o: &InnovationStats) {
        self.pairs += o.pairs;
        self.sum_lag += o.sum_lag;
        self.sum_cur2 += o.sum_cur2;
        self.sum_prev2 += o.sum_prev2;
        for i in 0..N_LONG_LAGS {
            self.long_sum[i] += o.long_sum[i];
            self.long_pairs[i] += o.long_pairs[i];
        }
    }

    /// Add the product of `cur` and the innovation `LONG_LAGS[i]` reports before it.
    pub fn add_long(&mut self, i: usize, before: f64, cur: f64) {
        if i < N_LONG_LAGS && before.is_finite() && cur.is_finite() {
            self.long_pairs[i] += 1;
            self.long_sum[i] += before * cur;
        }
    }

    /// Correlation at each of [`LONG_LAGS`] (normalised by the lag-one sums of squares).
    pub fn rho_long(&self) -> [Option<f64>; N_LONG_LAGS] {
        let mut out = [None; N_LONG_LAGS];
        if self.pairs == 0 || self.sum_cur2 <= 0.0 {
            return out;
        }
        let var = self.sum_cur2 / self.pairs as f64;
        for ((o, &sum), &n) in out.iter_mut().zip(&self.long_sum).zip(&self.long_pairs) {
            if n > 0 {
                *o = Some(sum / n as f64 / var);
            }
        }
        out
    }

    /// Lag-one correlation of consecutive normalised innovations of a link, or `None` without
    /// pairs.
    pub fn rho1(&self) -> Option<f64> {
        let d = (self.sum_cur2 * self.sum_prev2).sqrt();
        (self.pairs > 0 && d > 0.0).then(|| self.sum_lag / d)
    }

    /// Mean normalised innovation squared (1 when S is right).
    pub fn nis_mean(&self) -> Option<f64> {
        (self.pairs > 0).then(|| self.sum_cur2 / self.pairs as f64)
    }

    /// Half-width of the 95 % interval of `rho1` under whiteness (`1.96/√pairs`).
    pub fn rho1_white_ci95(&self) -> Option<f64> {
        (self.pairs > 0).then(|| 1.96 / (self.pairs as f64).sqrt())
    }

    /// `rho1` when it says the innovations are not white: beyond [`RHO1_WARN`] in size and
    /// beyond the white interval of this many pairs (positive: shadowing not modelled; negative:
    /// the link biases absorb too much).
    pub fn rho1_significant(&self) -> Option<f64> {
        let (rho, ci) = (self.rho1()?, self.rho1_white_ci95()?);
        (rho.abs() > RHO1_WARN.max(ci)).then_some(rho)
    }
}

/// `|rho1|` above which the innovations are called correlated: the simulated flights, whose
/// noise model is right, give 0.00–0.04; a model that misses the shadowing gives 0.1 and more.
pub const RHO1_WARN: f64 = 0.1;

/// What the gate did with a report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gate {
    Accepted,
    /// Used with an inflated R (Huber), so its normalised innovation equals the gate.
    Downweighted,
    /// Treated as a deep fade and not used.
    Rejected,
}

/// The filter state of one UAV.
#[allow(non_snake_case)]
#[derive(Debug, Clone)]
pub struct TightFilter {
    /// Time of the state (s).
    pub t: f64,
    pub x: StateVec,
    pub P: StateCov,
    params: TightParams,
    noise: NoiseParams,
    /// Consecutive fade rejections per link slot.
    rejects: [u32; MAX_LINKS],
    /// Adaptive white RSS variance (dB²): running mean of `ν² − H P Hᵀ` (covariance matching),
    /// `NaN` until the first report seeds it with the configured value.
    r_adapt: f64,
    /// Per link slot, the variance (dB²) of the mean RSS that the node's channel estimate leaves
    /// open (`ChannelEstimate::rssi_variance`): added to the link bias's stationary variance, so
    /// an uncertain P0/γ is carried as a slowly varying bias of that size, not taken as known.
    link_extra: [f64; MAX_LINKS],
    /// The last [`LAG_HISTORY`] normalised innovations per link slot (ring, `NaN`: none; the
    /// newest is the one before the write position), the next write position of each ring, and
    /// the whiteness check.
    history: [[f64; LAG_HISTORY]; MAX_LINKS],
    history_at: [usize; MAX_LINKS],
    innovations: InnovationStats,
    /// Exponentially weighted (memory [`RECENT_PAIRS`]) sums of `e_k·e_{k−1}`, `e_k²`, `e_{k−1}²`
    /// and the weight: the recent whiteness check, for [`TightFilter::correlation_factor`].
    recent: [f64; 4],
    /// The same for `e_k·e_{k−L}` at [`LONG_LAGS`], with their weights.
    recent_long: [[f64; 2]; N_LONG_LAGS],
    /// Log-likelihood of the measurements applied since the last [`TightFilter::take_loglik`]
    /// (Gaussian, with each update's innovation and its variance; a rejected fade counts at the
    /// gate): the evidence for this filter's motion model in a bank of them (`imm`).
    loglik: f64,
    /// The same log-likelihood since the last [`TightFilter::take_evidence`]: the evidence for
    /// this filter's position hypothesis against a rival's (`hypotheses`), kept apart from the
    /// motion modes' cycle.
    evidence: f64,
    /// Schmidt consider part (docs/METHOD.md "The channel as consider parameters"): the error of
    /// a link's channel estimate, δθ_j = θ̂_j − θ_j = [δP0, δγ], is a constant with covariance
    /// the block (j, j) of `theta_cov` (the node's estimate's), never updated by this filter; the
    /// block (i, j) is the covariance of two links' errors (nodes of one site share the site's
    /// error, `crate::estimation::channel_pool`). `sens` is the
    /// state's sensitivity to it, `A = ∂x̂/∂θ̂` (columns 2j, 2j+1), so that the cross-covariance is
    /// `P_xθ = A·Σθ`; `P` is the full error covariance, the part δθ causes included. Only the
    /// first `sens_cols` columns can be non-zero. On the heap: most filters never use it, and held
    /// inline (a filter twice the size) it made the replay of declared nodes 1.4 × slower
    /// (`evaluate` of 50 UAVs × 8 nodes × 120 s, `--methods tight`, one core: 1.46 s against
    /// 1.07 s; boxed 1.28 s against 1.24 s).
    sens: Box<Sensitivity>,
    theta_cov: Box<ThetaCov>,
    consider: [bool; MAX_LINKS],
    sens_cols: usize,
    /// Per link, beside `history`: the normalised innovation's sensitivity to the link's own
    /// consider parameters, `(H A_j + h_θ)/√S` (zero for other links), so that the recent
    /// whiteness check counts only the correlation the consider parameters do not explain.
    history_g: Box<[[Vector2<f64>; LAG_HISTORY]; MAX_LINKS]>,
}

/// Memory of the recent whiteness check, in innovation pairs.
pub const RECENT_PAIRS: f64 = 2000.0;
/// Fewest (weighted) pairs before the recent check changes anything.
pub const RECENT_MIN_PAIRS: f64 = 200.0;

#[allow(non_snake_case)]
impl TightFilter {
    /// A filter at time `t`, position `pos` with covariance `pos_cov`, velocity zero with
    /// `init_vel_sigma_mps`, every bias at zero with its stationary variance.
    pub fn new(t: f64, pos: Vector3<f64>, pos_cov: Matrix3<f64>, params: TightParams, noise: NoiseParams) -> Self {
        let mut x = StateVec::zeros();
        x.fixed_rows_mut::<3>(IP).copy_from(&pos);
        let mut P = StateCov::zeros();
        P.fixed_view_mut::<3, 3>(IP, IP).copy_from(&(0.5 * (pos_cov + pos_cov.transpose())));
        let sv2 = params.init_vel_sigma_mps.powi(2);
        let sb2 = params.imu_bias_sigma_mps.powi(2);
        for i in 0..3 {
            P[(IV + i, IV + i)] = sv2;
            P[(IB + i, IB + i)] = sb2;
        }
        P[(IZ, IZ)] = params.baro_offset_sigma_m.powi(2);
        for j in 0..MAX_LINKS {
            P[(IL + j, IL + j)] = noise.sigma_phi_db.powi(2);
        }
        Self {
            t,
            x,
            P,
            params,
            noise,
            rejects: [0; MAX_LINKS],
            r_adapt: f64::NAN,
            link_extra: [0.0; MAX_LINKS],
            history: [[f64::NAN; LAG_HISTORY]; MAX_LINKS],
            history_at: [0; MAX_LINKS],
            innovations: InnovationStats::default(),
            recent: [0.0; 4],
            recent_long: [[0.0; 2]; N_LONG_LAGS],
            loglik: 0.0,
            evidence: 0.0,
            sens: Box::new(Sensitivity::zeros()),
            theta_cov: Box::new(ThetaCov::zeros()),
            consider: [false; MAX_LINKS],
            sens_cols: 0,
            history_g: Box::new([[Vector2::zeros(); LAG_HISTORY]; MAX_LINKS]),
        }
    }

    /// The log-likelihood of the measurements since the last call (see `loglik`), reset to 0.
    pub fn take_loglik(&mut self) -> f64 {
        std::mem::take(&mut self.loglik)
    }

    /// The log-likelihood of the measurements since the last [`TightFilter::take_loglik`].
    pub fn loglik_so_far(&self) -> f64 {
        self.loglik
    }

    /// The log-likelihood of the measurements since the last call (see `evidence`), reset to 0.
    pub fn take_evidence(&mut self) -> f64 {
        std::mem::take(&mut self.evidence)
    }

    fn add_loglik(&mut self, ll: f64) {
        self.loglik += ll;
        self.evidence += ll;
    }

    /// Set the channel-uncertainty variance of link `slot` (see `link_extra`); with `reset`, also
    /// give its bias that stationary variance now (a fresh filter or a reassigned slot).
    pub fn set_link_extra_variance(&mut self, slot: usize, var_db2: f64, reset: bool) {
        if slot >= MAX_LINKS || !(var_db2.is_finite() && var_db2 >= 0.0) {
            return;
        }
        self.link_extra[slot] = var_db2;
        if reset {
            self.P[(IL + slot, IL + slot)] = self.noise.sigma_phi_db.powi(2) + var_db2;
        }
    }

    /// Make the channel of link `slot` a consider parameter with covariance `cov` (the node's
    /// estimate's, [P0, γ]), or update that covariance: the part of `P` that the channel error
    /// causes, `A_j Σ A_jᵀ`, follows the new Σ. A slot stays a consider slot until it is reset.
    pub fn set_link_channel_cov(&mut self, slot: usize, cov: &Matrix2<f64>) {
        if slot >= MAX_LINKS || !cov.iter().all(|v| v.is_finite()) || cov[(0, 0)] < 0.0 || cov[(1, 1)] < 0.0 {
            return;
        }
        let cov = 0.5 * (cov + cov.transpose());
        let old = self.theta_block(slot, slot);
        let d = cov - old;
        // A change below 10⁻³ of the variances waits until it adds up to more (the walk of an
        // estimate moves Σ by far less than that per report); the applied Σ is what is stored.
        let small = |i: usize| d[(i, i)].abs() <= 1e-3 * old[(i, i)];
        if self.consider[slot] && small(0) && small(1) && d[(0, 1)].abs() <= 1e-3 * (old[(0, 0)] * old[(1, 1)]).sqrt() {
            return;
        }
        if self.consider[slot] {
            let (c0, c1) = (2 * slot, 2 * slot + 1);
            let a0 = self.sens.column(c0).into_owned();
            let a1 = self.sens.column(c1).into_owned();
            if a0.iter().chain(a1.iter()).any(|v| *v != 0.0) {
                // P += A_j ΔΣ A_jᵀ = d₀₀ a₀a₀ᵀ + d₁₁ a₁a₁ᵀ + d₀₁ (a₀a₁ᵀ + a₁a₀ᵀ), the cross term as
                // ½((a₀+a₁)(a₀+a₁)ᵀ − (a₀−a₁)(a₀−a₁)ᵀ): symmetric outer products keep P symmetric.
                let (sum, diff) = (a0 + a1, a0 - a1);
                self.P.ger(d[(0, 0)], &a0, &a0, 1.0);
                self.P.ger(d[(1, 1)], &a1, &a1, 1.0);
                self.P.ger(0.5 * d[(0, 1)], &sum, &sum, 1.0);
                self.P.ger(-0.5 * d[(0, 1)], &diff, &diff, 1.0);
            }
        }
        self.theta_cov.fixed_view_mut::<2, 2>(2 * slot, 2 * slot).copy_from(&cov);
        self.consider[slot] = true;
        self.sens_cols = self.sens_cols.max(2 * slot + 2);
    }

    /// Block (a, b) of the consider parameters' covariance.
    fn theta_block(&self, a: usize, b: usize) -> Matrix2<f64> {
        self.theta_cov.fixed_view::<2, 2>(2 * a, 2 * b).into_owned()
    }

    /// Set the covariances of the channel errors between consider slots: each `(a, b, cov)`
    /// with `a` ≠ `b` sets `E[δθ_a δθ_bᵀ] = cov` (and its transpose). The part of `P` they cause
    /// follows, `P += A ΔΣθ Aᵀ`, in one product for all of them. A block whose change is below
    /// 10⁻³ of its variances, or of a slot that is not a consider slot, is left as it was.
    pub fn set_link_channel_crosses(&mut self, blocks: &[(usize, usize, Matrix2<f64>)]) {
        let n = self.sens_cols;
        let mut delta = ThetaCov::zeros();
        let mut any = false;
        for &(a, b, cov) in blocks {
            if a >= MAX_LINKS || b >= MAX_LINKS || a == b || !self.consider[a] || !self.consider[b] {
                continue;
            }
            if !cov.iter().all(|v| v.is_finite()) {
                continue;
            }
            let d = cov - self.theta_block(a, b);
            let (va, vb) = (self.theta_block(a, a), self.theta_block(b, b));
            if (0..2).all(|p| (0..2).all(|q| d[(p, q)].abs() <= 1e-3 * (va[(p, p)] * vb[(q, q)]).sqrt())) {
                continue;
            }
            delta.fixed_view_mut::<2, 2>(2 * a, 2 * b).copy_from(&d);
            delta.fixed_view_mut::<2, 2>(2 * b, 2 * a).copy_from(&d.transpose());
            self.theta_cov.fixed_view_mut::<2, 2>(2 * a, 2 * b).copy_from(&cov);
            self.theta_cov.fixed_view_mut::<2, 2>(2 * b, 2 * a).copy_from(&cov.transpose());
            any = true;
        }
        if !any {
            return;
        }
        let a = self.sens.columns(0, n);
        let m = a * delta.view((0, 0), (n, n));
        self.P += m * a.transpose();
        self.P = 0.5 * (self.P + self.P.transpose());
    }

    /// The mixture `w₀ A_a + w₁ A_b` of two filters' sensitivities (their consider parameters
    /// are the same, so the cross-covariances mix like means).
    pub(super) fn mixed_sensitivity(a: &TightFilter, b: &TightFilter, w: [f64; 2]) -> Sensitivity {
        *a.sens * w[0] + *b.sens * w[1]
    }

    pub(super) fn set_sensitivity(&mut self, sens: Sensitivity) {
        *self.sens = sens;
    }

    /// The node's channel estimate of link `slot` moved from `old` to `new`, seen at
    /// `lg = log10 d`. A consider slot's state error due to it was `A_j δθ`, so the state becomes
    /// the one the filter would have with the new estimate, `x ← x + A_j Δθ` (first order);
    /// another link's bias keeps only what the new estimate leaves of the predicted mean RSS,
    /// `b_j ← b_j − (ΔP0 − 10 Δγ lg)`.
    pub fn channel_moved(&mut self, slot: usize, old: &Channel, new: &Channel, lg: f64) {
        if slot >= MAX_LINKS {
            return;
        }
        let (dp, dg) = (new.p0_dbm - old.p0_dbm, new.gamma - old.gamma);
        if self.consider[slot] {
            if dp.is_finite() && dg.is_finite() {
                let (c0, c1) = (2 * slot, 2 * slot + 1);
                let a0 = self.sens.column(c0).into_owned();
                let a1 = self.sens.column(c1).into_owned();
                self.x.axpy(dp, &a0, 1.0);
                self.x.axpy(dg, &a1, 1.0);
            }
        } else {
            let delta_db = dp - 10.0 * dg * lg;
            if delta_db.is_finite() {
                self.x[IL + slot] -= delta_db;
            }
        }
    }

    /// The part of the position covariance at `t` (see [`Self::position_at`]) that the consider
    /// parameters cause: `A_p Σθ A_pᵀ` with the sensitivity propagated, `A_p + Δ·A_v`.
    pub fn consider_position_cov_at(&self, t: f64) -> Matrix3<f64> {
        let mut c = Matrix3::zeros();
        if self.sens_cols == 0 {
            return c;
        }
        let dt = if t.is_finite() { (t - self.t).max(0.0) } else { 0.0 };
        let n = self.sens_cols;
        let a = self.sens.view((IP, 0), (3, n)) + self.sens.view((IV, 0), (3, n)) * dt;
        c += &a * self.theta_cov.view((0, 0), (n, n)) * a.transpose();
        0.5 * (c + c.transpose())
    }

    /// Whether the channel of link `slot` is a consider parameter.
    pub fn is_consider_slot(&self, slot: usize) -> bool {
        slot < MAX_LINKS && self.consider[slot]
    }

    /// The whiteness check of the RSS innovations so far.
    pub fn innovations(&self) -> &InnovationStats {
        &self.innovations
    }

    /// The factor by which the information of the reports is overstated when their innovations
    /// are positively correlated: a filter that takes a correlated series as independent credits
    /// it with `1 + 2·Σ_L ρ_L` times the information it carries (the inverse of the effective
    /// sample size; `(1+ρ)/(1−ρ)` for AR(1)), so the covariance it reports is that much too
    /// small. The sum runs over lags 1–[`LAG_HISTORY`] of one link's reports with Bartlett
    /// weights ([`integrated_correlation_factor`]), from the recent whiteness check (memory
    /// [`RECENT_PAIRS`]); 1 while it rests on fewer than [`RECENT_MIN_PAIRS`] pairs or when the
    /// sum is within what a white sequence gives.
    pub fn correlation_factor(&self) -> f64 {
        let [lag, cur2, prev2, w] = self.recent;
        if w < RECENT_MIN_PAIRS || cur2 <= 0.0 || prev2 <= 0.0 {
            return 1.0;
        }
        let var = cur2 / w;
        let mut rho = [0.0; N_LONG_LAGS + 1];
        rho[0] = lag / (cur2 * prev2).sqrt();
        for (r, [sum, wl]) in rho[1..].iter_mut().zip(self.recent_long) {
            *r = if wl > 0.0 { sum / wl / var } else { 0.0 };
        }
        integrated_correlation_factor(&rho, w)
    }

    /// The position block of the covariance.
    pub fn position_cov(&self) -> Matrix3<f64> {
        self.P.fixed_view::<3, 3>(IP, IP).into_owned()
    }

    pub fn params(&self) -> &TightParams {
        &self.params
    }

    pub fn position(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(IP).into_owned()
    }

    pub fn velocity(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(IV).into_owned()
    }

    /// Propagate the state to `t` (no-op when `t` is not after the state's time).
    pub fn predict(&mut self, t: f64) -> Result<(), NumError> {
        if !t.is_finite() {
            return Err(NumError::NonFinite("prediction time"));
        }
        let dt = t - self.t;
        if dt <= 0.0 {
            return Ok(());
        }
        // x ← F x
        let v = self.velocity();
        self.x.fixed_rows_mut::<3>(IP).axpy(dt, &v, 1.0);
        let (a_l, q_l) = self.noise.gauss_markov_step(dt);
        let (a_b, q_b) = gm_step(dt, self.params.imu_bias_tau_s, self.params.imu_bias_sigma_mps);
        let (a_z, q_z) = gm_step(dt, self.params.baro_offset_tau_s, self.params.baro_offset_sigma_m);
        let mut s = StateVec::repeat(1.0);
        s.fixed_rows_mut::<3>(IB).fill(a_b);
        s[IZ] = a_z;
        s.fixed_rows_mut::<MAX_LINKS>(IL).fill(a_l);
        self.x.component_mul_assign(&s);
        // P ← F P Fᵀ, F = S·(I + Δ·E_pv): rows then columns of p get Δ× those of v, then scale.
        for j in 0..NX {
            for i in 0..3 {
                let pv = self.P[(IV + i, j)];
                self.P[(IP + i, j)] += dt * pv;
            }
        }
        for j in 0..3 {
            for i in 0..NX {
                let pv = self.P[(i, IV + j)];
                self.P[(i, IP + j)] += dt * pv;
            }
        }
        // Only rows/columns from IB on are scaled (s = 1 on p and v).
        for j in 0..NX {
            let sj = s[j];
            let start = if j < IB { IB } else { 0 };
            for i in start..NX {
                self.P[(i, j)] *= s[i] * sj;
            }
        }
        // Re-symmetrise what the row/column operations touched (the p rows and columns).
        for i in 0..3 {
            for j in 0..NX {
                let m = 0.5 * (self.P[(IP + i, j)] + self.P[(j, IP + i)]);
                self.P[(IP + i, j)] = m;
                self.P[(j, IP + i)] = m;
            }
        }
        // A ← F A (the consider parameters are constant).
        for c in 0..self.sens_cols {
            let mut col = self.sens.column_mut(c);
            for i in 0..3 {
                col[IP + i] += dt * col[IV + i];
            }
            for i in IB..NX {
                col[i] *= s[i];
            }
        }
        // + Q
        let (q_h, q_v) = (self.params.accel_psd_h, self.params.accel_psd_v);
        for (i, q) in [(0, q_h), (1, q_h), (2, q_v)] {
            self.P[(IP + i, IP + i)] += q * dt * dt * dt / 3.0;
            self.P[(IP + i, IV + i)] += q * dt * dt / 2.0;
            self.P[(IV + i, IP + i)] += q * dt * dt / 2.0;
            self.P[(IV + i, IV + i)] += q * dt;
            self.P[(IB + i, IB + i)] += q_b;
        }
        self.P[(IZ, IZ)] += q_z;
        let decay = 1.0 - a_l * a_l;
        for j in 0..MAX_LINKS {
            self.P[(IL + j, IL + j)] += q_l + self.link_extra[j] * decay;
        }
        self.t = t;
        self.check("predict")
    }

    /// Position and its covariance propagated to `t` (held at the state's time for an earlier
    /// `t`), without changing the filter.
    pub fn position_at(&self, t: f64) -> (Vector3<f64>, Matrix3<f64>) {
        let dt = if t.is_finite() { (t - self.t).max(0.0) } else { 0.0 };
        let p = self.position() + self.velocity() * dt;
        let ppp = self.P.fixed_view::<3, 3>(IP, IP);
        let ppv = self.P.fixed_view::<3, 3>(IP, IV);
        let pvv = self.P.fixed_view::<3, 3>(IV, IV);
        let mut c = ppp + (ppv + ppv.transpose()) * dt + pvv * (dt * dt);
        for (i, q) in [(0, self.params.accel_psd_h), (1, self.params.accel_psd_h), (2, self.params.accel_psd_v)] {
            c[(i, i)] += q * dt * dt * dt / 3.0;
        }
        (p, 0.5 * (c + c.transpose()))
    }

    /// The velocity at `t` (not before the state's time) and its covariance: constant under the
    /// model (white acceleration), its covariance grown by the acceleration PSD × Δ.
    pub fn velocity_at(&self, t: f64) -> (Vector3<f64>, Matrix3<f64>) {
        let dt = if t.is_finite() { (t - self.t).max(0.0) } else { 0.0 };
        let mut c: Matrix3<f64> = self.P.fixed_view::<3, 3>(IV, IV).into_owned();
        for (i, q) in [(0, self.params.accel_psd_h), (1, self.params.accel_psd_h), (2, self.params.accel_psd_v)] {
            c[(i, i)] += q * dt;
        }
        (self.velocity(), 0.5 * (c + c.transpose()))
    }

    /// Expected RSS of link `slot` to a node at `node`, and the gradient of the mean RSS with
    /// respect to p. `d` is floored at `min_distance_m`.
    fn rssi_model(&self, slot: usize, node: &Vector3<f64>, ch: &Channel) -> (f64, Vector3<f64>) {
        let diff = self.position() - node;
        let d = diff.norm().max(self.params.min_distance_m);
        let pred = ch.p0_dbm - 10.0 * ch.gamma * d.log10() + self.x[IL + slot];
        let grad = diff * (-10.0 * ch.gamma / (LN10 * d * d));
        (pred, grad)
    }

    /// The white RSS variance in use (dB²): the configured one, or its adaptive estimate.
    pub fn rssi_variance(&self, configured: f64) -> f64 {
        if self.params.adaptive_r && self.r_adapt.is_finite() { self.r_adapt } else { configured }
    }

    /// Apply one RSS report `rssi_dbm` of the link in bias slot `slot` (node at `node`, channel
    /// `ch`) with configured white variance `r_db2`. The filter must already be predicted to the
    /// report. With `adaptive_r`, the white variance used is a running covariance-matching
    /// estimate `mean(ν² − H P Hᵀ)` over about `adaptive_r_reports` reports (rejected fades left
    /// out, the others clipped to the Huber corners), kept within `[r_db2, 25·r_db2]`: the filter's own check that σv is
    /// right, which keeps it honest when the configured σv is too small. It never goes below the
    /// configured variance (see `TightParams::adaptive_r`).
    pub fn update_rssi(
        &mut self,
        slot: usize,
        node: &Vector3<f64>,
        ch: &Channel,
        rssi_dbm: f64,
        r_db2: f64,
    ) -> Result<Gate, NumError> {
        if slot >= MAX_LINKS {
            return Err(NumError::Singular("link slot out of range"));
        }
        if !(rssi_dbm.is_finite() && node.iter().all(|v| v.is_finite())) {
            return Err(NumError::NonFinite("RSSI report"));
        }
        let (pred, g) = self.rssi_model(slot, node, ch);
        let b = IL + slot;
        let ppp = self.P.fixed_view::<3, 3>(IP, IP).into_owned();
        let ppb = self.P.fixed_view::<3, 1>(IP, b);
        let r_cfg = r_db2;
        let r_white = self.rssi_variance(r_cfg);
        let g = self
            .params
            .slope_spread
            .and_then(|cap| {
                statistical_slope(&ppp, &(self.position() - node), ch.gamma, self.params.min_distance_m, cap)
            })
            .unwrap_or(g);
        let r_db2 = if self.params.second_order {
            // Capped at the white variance: uncapped, a large P inflates R until the reports no
            // longer correct anything and P grows further (measured on short indoor ranges).
            let r2 = second_order_variance(&ppp, &(self.position() - node), ch.gamma, self.params.min_distance_m);
            r_white + r2.min(r_white)
        } else {
            r_white
        };
        let mut hph = (g.transpose() * ppp * g)[0] + 2.0 * g.dot(&ppb) + self.P[(b, b)];
        // The channel's part (a consider slot): 2·H P_xθ H_θᵀ + H_θ Σθ H_θᵀ.
        let theta = self.consider[slot].then(|| {
            let lg = (self.position() - node).norm().max(self.params.min_distance_m).log10();
            Vector2::new(1.0, -10.0 * lg)
        });
        let cross = theta.map(|ht| self.consider_cross(slot, &ht));
        if let (Some(ht), Some(w)) = (theta, &cross) {
            hph +=
                2.0 * (g.dot(&w.fixed_rows::<3>(IP)) + w[b]) + (ht.transpose() * self.theta_block(slot, slot) * ht)[0];
        }
        let s = hph + r_db2;
        let nu = rssi_dbm - pred;
        let e = nu / s.sqrt();
        // Rejected fades never feed the estimate (they would inflate R, widen the gate and let
        // the next fades through); the rest enter clipped to the Huber corners.
        if self.params.adaptive_r && e >= -self.params.fade_gate_sigma {
            let nu_c = nu.clamp(-self.params.fade_huber_sigma * s.sqrt(), self.params.huber_high_sigma * s.sqrt());
            let sample = nu_c * nu_c - (s - r_white);
            let prev = if self.r_adapt.is_finite() { self.r_adapt } else { r_cfg };
            let w = 1.0 / self.params.adaptive_r_reports.max(1.0);
            self.r_adapt = ((1.0 - w) * prev + w * sample).clamp(r_cfg, 25.0 * r_cfg);
        }
        if e >= -self.params.fade_gate_sigma {
            // The correlation a Schmidt filter's innovations have by design (the consider
            // parameters' error persists): E[e_k e_{k−L}] = g_{k−L}ᵀ Σθ g_k, counted for the
            // link's own two parameters (`history_g`).
            let gn = match theta {
                Some(ht) => {
                    let (c0, c1) = (2 * slot, 2 * slot + 1);
                    let ha = |c: usize| g.dot(&self.sens.fixed_view::<3, 1>(IP, c)) + self.sens[(b, c)];
                    Vector2::new(ha(c0) + ht.x, ha(c1) + ht.y) / s.sqrt()
                }
                None => Vector2::zeros(),
            };
            let sig = self.theta_block(slot, slot);
            let expected = |before: &Vector2<f64>| (before.transpose() * sig * gn)[0];
            let at = self.history_at[slot];
            let prev_at = (at + LAG_HISTORY - 1) % LAG_HISTORY;
            let prev = self.history[slot][prev_at];
            self.innovations.add_pair(prev, e);
            if prev.is_finite() {
                let k = 1.0 - 1.0 / RECENT_PAIRS;
                let lag = prev * e - expected(&self.history_g[slot][prev_at]);
                for (acc, v) in self.recent.iter_mut().zip([lag, e * e, prev * prev, 1.0]) {
                    *acc = k * *acc + v;
                }
            }
            for (i, lag) in LONG_LAGS.into_iter().enumerate() {
                let before_at = (at + LAG_HISTORY - lag) % LAG_HISTORY;
                let before = self.history[slot][before_at];
                self.innovations.add_long(i, before, e);
                if before.is_finite() {
                    let k = 1.0 - 1.0 / RECENT_PAIRS;
                    let prod = before * e - expected(&self.history_g[slot][before_at]);
                    let r = &mut self.recent_long[i];
                    r[0] = k * r[0] + prod;
                    r[1] = k * r[1] + 1.0;
                }
            }
            self.history[slot][at] = e;
            self.history_g[slot][at] = gn;
            self.history_at[slot] = (at + 1) % LAG_HISTORY;
        }
        let mut gate = Gate::Accepted;
        let mut r = r_db2;
        let low = self.params.fade_gate_sigma;
        let high = self.params.huber_high_sigma;
        if e < -low {
            if self.rejects[slot] < self.params.fade_max_consecutive {
                self.rejects[slot] += 1;
                self.add_loglik(-0.5 * (low * low + (std::f64::consts::TAU * s).ln()));
                return Ok(Gate::Rejected);
            }
            r = nu * nu / (low * low) - hph;
            gate = Gate::Downweighted;
        } else if e < -self.params.fade_huber_sigma {
            let k = self.params.fade_huber_sigma;
            r = nu * nu / (k * k) - hph;
            gate = Gate::Downweighted;
        } else if e > high {
            r = nu * nu / (high * high) - hph;
            gate = Gate::Downweighted;
        }
        self.rejects[slot] = 0;
        let (idx, h) = ([IP, IP + 1, IP + 2, b], [g.x, g.y, g.z, 1.0]);
        match (theta, cross) {
            (Some(ht), Some(w)) => self.update_with(idx, h, nu, r.max(r_db2), (slot, ht, &w))?,
            _ => self.update_sparse(idx, h, nu, r.max(r_db2))?,
        }
        Ok(gate)
    }

    /// Apply an IMU velocity `vel` (ENU m/s): `vel = v + b_imu + n`, n ~ N(0, imu_sigma²).
    pub fn update_velocity(&mut self, vel: &Vector3<f64>) -> Result<(), NumError> {
        if !vel.iter().all(|v| v.is_finite()) {
            return Err(NumError::NonFinite("IMU velocity"));
        }
        let r = self.params.imu_sigma_mps.powi(2);
        for i in 0..3 {
            let nu = vel[i] - self.x[IV + i] - self.x[IB + i];
            self.update_sparse([IV + i, IB + i], [1.0, 1.0], nu, r)?;
        }
        Ok(())
    }

    /// Apply a barometric altitude (m): `alt = p_z + z_off + n`, n ~ N(0, baro_sigma²).
    pub fn update_altitude(&mut self, alt: f64) -> Result<(), NumError> {
        if !alt.is_finite() {
            return Err(NumError::NonFinite("barometric altitude"));
        }
        let nu = alt - self.x[IP + 2] - self.x[IZ];
        self.update_sparse([IP + 2, IZ], [1.0, 1.0], nu, self.params.baro_sigma_m.powi(2))
    }

    /// Apply a height pseudo-measurement `z = z_ref + n`, n ~ N(0, σ²) (see
    /// `TightParams::height_anchor_sigma_m`).
    pub fn update_height_anchor(&mut self, z_ref: f64, sigma_m: f64) -> Result<(), NumError> {
        if !(z_ref.is_finite() && sigma_m.is_finite() && sigma_m > 0.0) {
            return Err(NumError::NonFinite("height anchor"));
        }
        let nu = z_ref - self.x[IP + 2];
        self.update_sparse([IP + 2], [1.0], nu, sigma_m * sigma_m)
    }

    /// Apply a trusted position (GPS) with σ `gps_sigma_m` per axis.
    pub fn update_position(&mut self, pos: &Vector3<f64>) -> Result<(), NumError> {
        if !pos.iter().all(|v| v.is_finite()) {
            return Err(NumError::NonFinite("GPS position"));
        }
        let r = self.params.gps_sigma_m.powi(2);
        for i in 0..3 {
            let nu = pos[i] - self.x[IP + i];
            self.update_sparse([IP + i], [1.0], nu, r)?;
        }
        Ok(())
    }

    /// Keep the UAV above the ground plane `z = floor` (removes the mirror solution below the
    /// nodes when no barometer is present): when the estimate is below it, the state is projected
    /// onto the constraint along its covariance (`x ← x + P_{·z}·(floor − z)/P_zz`, the update with
    /// R = 0 applied to the mean only); P is kept, which is the conservative choice.
    pub fn constrain_above(&mut self, floor: f64) -> Result<(), NumError> {
        let z = self.x[IP + 2];
        if !(floor.is_finite() && z < floor) {
            return Ok(());
        }
        self.move_height_to(floor, "ground constraint")
    }

    /// Keep the height at or below `ceiling` (see [`Self::constrain_above`]): one side of a
    /// node's plane for a position hypothesis (`TightHypotheses`).
    pub fn constrain_below(&mut self, ceiling: f64) -> Result<(), NumError> {
        let z = self.x[IP + 2];
        if !(ceiling.is_finite() && z > ceiling) {
            return Ok(());
        }
        self.move_height_to(ceiling, "ceiling constraint")
    }

    /// Set the height to `z`, the other states moved along through the covariance (the
    /// projection of the constraints above and below).
    fn move_height_to(&mut self, z: f64, what: &'static str) -> Result<(), NumError> {
        let pzz = self.P[(IP + 2, IP + 2)];
        let u = self.P.column(IP + 2).into_owned();
        self.x.axpy((z - self.x[IP + 2]) / pzz, &u, 1.0);
        self.x[IP + 2] = z;
        self.check(what)
    }

    /// Replace the state by the moments of its Gaussian truncated to heights in `[lo, hi]`, the
    /// other states following the height through the covariance: one side of a node's plane for
    /// a position hypothesis (`TightHypotheses::split`).
    pub fn truncate_height(&mut self, lo: f64, hi: f64) -> Result<(), NumError> {
        let pzz = self.P[(IP + 2, IP + 2)];
        if !(pzz.is_finite() && pzz > 0.0) {
            return Err(NumError::NotPositiveDefinite("height variance"));
        }
        let sz = pzz.sqrt();
        let z = self.x[IP + 2];
        let (mass, mean, var) = hypotheses::truncated_normal((lo - z) / sz, (hi - z) / sz);
        if !(mass.is_finite() && mass > 0.0) {
            return Err(NumError::NonFinite("height truncation"));
        }
        let gain = self.P.column(IP + 2).into_owned() / pzz;
        self.x.axpy(sz * mean, &gain, 1.0);
        self.P.ger(-pzz * (1.0 - var), &gain, &gain, 1.0);
        self.check("height truncation")
    }

    /// Widen the position covariance by `add` (symmetric PSD) and the velocity variance by
    /// `vel_var` per axis: the response to a detected inconsistency (see the adapter's check),
    /// which lets the next reports move the estimate instead of being absorbed by the biases.
    /// Adding a PSD block-diagonal keeps P positive definite.
    pub fn inflate(&mut self, add: &Matrix3<f64>, vel_var: f64) -> Result<(), NumError> {
        let sym = 0.5 * (add + add.transpose());
        let mut block = self.P.fixed_view_mut::<3, 3>(IP, IP);
        block += sym;
        for i in 0..3 {
            self.P[(IV + i, IV + i)] += vel_var.max(0.0);
        }
        self.check("inflate")
    }

    /// Forget link slot `slot` (it is reassigned to another node): bias zero with its stationary
    /// variance, no correlation with the rest.
    pub fn reset_link(&mut self, slot: usize) {
        if slot >= MAX_LINKS {
            return;
        }
        let b = IL + slot;
        self.x[b] = 0.0;
        self.P.row_mut(b).fill(0.0);
        self.P.column_mut(b).fill(0.0);
        self.P[(b, b)] = self.noise.sigma_phi_db.powi(2) + self.link_extra[slot];
        // The old node's channel error stays in P (conservative); its sensitivity is forgotten.
        self.sens.column_mut(2 * slot).fill(0.0);
        self.sens.column_mut(2 * slot + 1).fill(0.0);
        self.sens.row_mut(b).fill(0.0);
        self.theta_cov.rows_mut(2 * slot, 2).fill(0.0);
        self.theta_cov.columns_mut(2 * slot, 2).fill(0.0);
        self.consider[slot] = false;
        self.rejects[slot] = 0;
        self.history[slot] = [f64::NAN; LAG_HISTORY];
        self.history_g[slot] = [Vector2::zeros(); LAG_HISTORY];
    }

    /// The range implied by the state to a node at `node` and its σ (the position covariance
    /// projected on the line of sight).
    pub fn implied_range(&self, node: &Vector3<f64>) -> (f64, f64) {
        implied_range(&self.position(), &self.position_cov(), node)
    }

    /// Scalar update with a sparse measurement row: `H[idx[k]] = h[k]`, innovation `nu`, noise `r`.
    /// Symmetric rank-1 form `P ← P − u uᵀ / S`, `u = P Hᵀ`.
    fn update_sparse<const M: usize>(&mut self, idx: [usize; M], h: [f64; M], nu: f64, r: f64) -> Result<(), NumError> {
        let (u, s) = self.gain_terms(&idx, &h, r);
        if !(s.is_finite() && s > 0.0 && nu.is_finite()) {
            return Err(NumError::NotPositiveDefinite("innovation variance"));
        }
        self.x.axpy(nu / s, &u, 1.0);
        self.P.ger(-1.0 / s, &u, &u, 1.0);
        if self.sens_cols > 0 {
            self.update_sensitivity(&idx, &h, &u, s, None);
        }
        self.add_loglik(-0.5 * (nu * nu / s + (std::f64::consts::TAU * s).ln()));
        self.check("update")
    }

    /// `u = P Hᵀ` and `S = H u + r` for a sparse row `H[idx[k]] = h[k]`.
    fn gain_terms<const M: usize>(&self, idx: &[usize; M], h: &[f64; M], r: f64) -> (StateVec, f64) {
        let mut u = StateVec::zeros();
        for k in 0..M {
            u.axpy(h[k], &self.P.column(idx[k]), 1.0);
        }
        let mut s = r;
        for k in 0..M {
            s += h[k] * u[idx[k]];
        }
        (u, s)
    }

    /// `A ← A − K (H A + H_θ)` with `K = u/s` (see [`Self::update_with`]).
    #[inline(never)]
    fn update_sensitivity<const M: usize>(
        &mut self,
        idx: &[usize; M],
        h: &[f64; M],
        u: &StateVec,
        s: f64,
        theta: Option<(usize, Vector2<f64>)>,
    ) {
        for c in 0..self.sens_cols {
            let mut ha = 0.0;
            for k in 0..M {
                ha += h[k] * self.sens[(idx[k], c)];
            }
            if let Some((slot, ht)) = theta {
                if c == 2 * slot {
                    ha += ht.x;
                } else if c == 2 * slot + 1 {
                    ha += ht.y;
                }
            }
            if ha != 0.0 {
                self.sens.column_mut(c).axpy(-ha / s, u, 1.0);
            }
        }
    }

    /// `P_xθ H_θᵀ = A Σθ[:, j] h_θ` for a report of consider slot `j = slot` with `H_θ = h_θ`
    /// (every link whose channel error is correlated with slot j's contributes).
    fn consider_cross(&self, slot: usize, ht: &Vector2<f64>) -> StateVec {
        let n = self.sens_cols;
        let sh = self.theta_cov.view((0, 2 * slot), (n, 2)) * ht;
        self.sens.columns(0, n) * sh
    }

    /// [`Self::update_sparse`] for a measurement that also depends on the consider parameters of
    /// `channel = (slot, h_θ, w)`: slot `slot` through `H_θ = h_θ`, with `w = P_xθ H_θᵀ`
    /// ([`Self::consider_cross`])
    /// (the Schmidt–Kalman update): the gain
    /// `K = (P Hᵀ + P_xθ H_θᵀ)/S` with `S = H P Hᵀ + 2 H P_xθ H_θᵀ + H_θ Σθ H_θᵀ + R`,
    /// `P ← P − K S Kᵀ`, and the sensitivity `A ← A − K (H A + H_θ)`; θ itself is not updated.
    fn update_with<const M: usize>(
        &mut self,
        idx: [usize; M],
        h: [f64; M],
        nu: f64,
        r: f64,
        channel: (usize, Vector2<f64>, &StateVec),
    ) -> Result<(), NumError> {
        let (slot, ht, w) = channel;
        let (mut u, mut s) = self.gain_terms(&idx, &h, r);
        for k in 0..M {
            s += 2.0 * h[k] * w[idx[k]];
        }
        s += (ht.transpose() * self.theta_block(slot, slot) * ht)[0];
        u += w;
        if !(s.is_finite() && s > 0.0 && nu.is_finite()) {
            return Err(NumError::NotPositiveDefinite("innovation variance"));
        }
        self.x.axpy(nu / s, &u, 1.0);
        self.P.ger(-1.0 / s, &u, &u, 1.0);
        self.update_sensitivity(&idx, &h, &u, s, Some((slot, ht)));
        self.add_loglik(-0.5 * (nu * nu / s + (std::f64::consts::TAU * s).ln()));
        self.check("update")
    }

    /// State finite, covariance diagonal positive.
    fn check(&self, what: &'static str) -> Result<(), NumError> {
        if !self.x.iter().all(|v| v.is_finite()) {
            return Err(NumError::NonFinite(what));
        }
        for i in 0..NX {
            let d = self.P[(i, i)];
            if !(d.is_finite() && d > 0.0) {
                return Err(NumError::NotPositiveDefinite(what));
            }
        }
        Ok(())
    }
}

/// Gauss–Markov step of correlation time `tau` and stationary σ `sigma`: (a, σ²(1 − a²)).
/// Largest [`TightFilter::correlation_factor`].
pub const MAX_CORRELATION_FACTOR: f64 = 9.0;

/// The range from a position `pos` (covariance `cov`) to a node at `node`, and its σ: the
/// covariance projected on the line of sight (its mean diagonal when they coincide).
pub fn implied_range(pos: &Vector3<f64>, cov: &Matrix3<f64>, node: &Vector3<f64>) -> (f64, f64) {
    let diff = pos - node;
    let d = diff.norm();
    if d < 1e-9 {
        return (d, (cov.trace() / 3.0).max(0.0).sqrt());
    }
    let u = diff / d;
    (d, (u.transpose() * cov * u)[0].max(0.0).sqrt())
}

/// `1 + 2·Σ_{L=1}^{16} (1 − L/17)·ρ_L` from the correlations `rho` at lags 1, 2, 4, 8 and 16
/// (a lag between two kept ones takes the next kept one's ρ), when that sum is beyond 1.96 σ of
/// what a white sequence of `pairs` pairs gives; else 1. Capped at [`MAX_CORRELATION_FACTOR`].
/// Bartlett's weights keep the noisy long lags from dominating; lags beyond 16 reports are not
/// counted, so a very slow error is still under-counted.
pub fn integrated_correlation_factor(rho: &[f64; N_LONG_LAGS + 1], pairs: f64) -> f64 {
    let lags = [1usize, 2, 4, 8, 16];
    let (mut s, mut var_s, mut prev) = (0.0, 0.0, 0usize);
    for (&l, &r) in lags.iter().zip(rho) {
        let weight: f64 = ((prev + 1)..=l).map(|m| 1.0 - m as f64 / (LAG_HISTORY as f64 + 1.0)).sum();
        s += weight * r;
        var_s += weight * weight;
        prev = l;
    }
    if !(s.is_finite() && pairs > 0.0 && s > 1.96 * (var_s / pairs).sqrt()) {
        return 1.0;
    }
    (1.0 + 2.0 * s).min(MAX_CORRELATION_FACTOR)
}

fn gm_step(dt: f64, tau: f64, sigma: f64) -> (f64, f64) {
    let a = (-dt.max(0.0) / tau.max(1e-9)).exp();
    (a, sigma * sigma * (1.0 - a * a))
}

/// The slope of the RSS model in the position by statistical linear regression (the unscented
/// transform's six points `±√3·Lᵢ`, `L Lᵀ` the position covariance), instead of the gradient at
/// the estimate; `None` (use the gradient) when the position's spread `√tr P` is under a tenth of
/// the range `d`, where the two agree. The points' covariance is the position's, shrunk as a
/// whole to a spread of at most `cap·d`, so that no point comes nearer the node than
/// `(1 − √3·cap)·d`: uncapped, in a small room the points reached the nodes, the averaged slope
/// flattened, the reports corrected less, the covariance grew further (README "The scenario
/// grid"). Far from the nodes with the height uncertain, the gradient at a wrong height takes the
/// height for observed; the regression slope is the one the covariance's spread sees.
fn statistical_slope(
    ppp: &Matrix3<f64>,
    diff: &Vector3<f64>,
    gamma: f64,
    min_d: f64,
    cap: f64,
) -> Option<Vector3<f64>> {
    let d = diff.norm().max(min_d);
    let spread = ppp.trace().sqrt();
    if spread < 0.1 * d {
        return None;
    }
    let scale = (cap * d / spread).min(1.0);
    let chol = (ppp * (scale * scale)).cholesky()?;
    let h = |p: Vector3<f64>| -10.0 * gamma * p.norm().max(min_d).log10();
    // The points come in pairs ±c about the estimate, so Σ wᵢ(Xᵢ − p̂) = 0 and the mean ȳ drops
    // out of P_xy = Σ wᵢ (Xᵢ − p̂)(h(Xᵢ) − ȳ).
    let l = chol.l();
    let mut pxy = Vector3::zeros();
    for i in 0..3 {
        let c = l.column(i) * 3f64.sqrt();
        pxy += c * ((h(diff + c) - h(diff - c)) / 6.0);
    }
    Some(chol.solve(&pxy))
}

/// Second-order variance of the RSS model in p (the variance term of the Gaussian second-order
/// filter): with `h = −k·ln d`, `k = 10γ/ln10`, the Hessian is `−k·(I − 2uuᵀ)/d²` and the
/// predicted RSS has the extra variance `½ tr(∇²h·P·∇²h·P)`. It matters when the position σ is not
/// small against the distance (near a node, a fresh filter) and keeps the EKF from taking the
/// curvature of the log-distance law for information. (The matching mean shift `½ tr(∇²h·P)` is
/// left out: on the in-test simulator it made the errors larger, see the `tight` report.)
fn second_order_variance(ppp: &Matrix3<f64>, diff: &Vector3<f64>, gamma: f64, min_d: f64) -> f64 {
    let d = diff.norm().max(min_d);
    let u = diff / d;
    let k = 10.0 * gamma / LN10;
    let hess = (Matrix3::identity() - 2.0 * u * u.transpose()) * (-k / (d * d));
    let hp = hess * ppp;
    0.5 * (hp * hp).trace()
}

#[cfg(test)]
mod tests {
    use super::InnovationStats;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// A target 40 m too high in its estimate, 100 m from a node, with σz 27 m: the gradient at
    /// the estimate sees the height through a steep line of sight; the regression over the
    /// covariance sees the flatter slope the heights it spans give. Near agreement when the
    /// position is well known, and the plain gradient below a spread of d/10.
    #[test]
    fn statistical_slope_follows_the_spread_not_the_estimate() {
        use super::statistical_slope;
        use nalgebra::{Matrix3, Vector3};
        let k = 10.0 * 2.0 / std::f64::consts::LN_10;
        let grad = |diff: Vector3<f64>| diff * (-k / diff.norm_squared());
        let diff = Vector3::new(100.0, 0.0, 53.0);
        let p = Matrix3::from_diagonal(&Vector3::new(18.0f64.powi(2), 14.0f64.powi(2), 27.0f64.powi(2)));
        let s = statistical_slope(&p, &diff, 2.0, 0.5, 0.3).unwrap();
        let g = grad(diff);
        assert!(s.z.abs() < 0.9 * g.z.abs(), "slope z {} against gradient z {}", s.z, g.z);
        assert!((s.x - g.x).abs() < 0.2 * g.x.abs(), "slope x {} against gradient x {}", s.x, g.x);
        // A spread of 5 % of the range: the gradient itself.
        assert!(statistical_slope(&(p * 0.001), &diff, 2.0, 0.5, 0.3).is_none());
        // Capped: a spread larger than the range is shrunk, and the slope stays finite and of the
        // gradient's sign along the line of sight.
        let s = statistical_slope(&(p * 100.0), &diff, 2.0, 0.5, 0.3).unwrap();
        assert!(s.iter().all(|v| v.is_finite()) && s.dot(&diff) < 0.0, "slope {s}");
    }

    /// An AR(1) sequence of coefficient a has lag-one correlation a; white noise has none.
    #[test]
    fn rho1_measures_the_lag_one_correlation() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = Normal::new(0.0, 1.0).unwrap();
        for a in [0.0, 0.3, 0.8] {
            let mut s = InnovationStats::default();
            let (mut prev, mut x) = (f64::NAN, 0.0);
            for _ in 0..50_000 {
                x = a * x + (1.0f64 - a * a).sqrt() * n.sample(&mut rng);
                s.add_pair(prev, x);
                prev = x;
            }
            let rho = s.rho1().unwrap();
            assert!((rho - a).abs() < 3.0 * s.rho1_white_ci95().unwrap(), "a = {a}: rho1 = {rho}");
            assert!((s.nis_mean().unwrap() - 1.0).abs() < 0.05);
            assert_eq!(s.pairs, 49_999, "the first value has no predecessor");
        }
        assert_eq!(InnovationStats::default().rho1(), None);
    }

    /// The integrated correlation factor: 1 for white innovations; about (1+a)/(1−a) for an AR(1)
    /// of coefficient a (Bartlett-weighted and truncated at 16 lags, a little below); several
    /// times the lag-one AR(1) figure for a slow error whose lag-one correlation is small.
    #[test]
    fn integrated_correlation_factor_counts_slow_errors() {
        use super::integrated_correlation_factor as f;
        let at = |g: &dyn Fn(f64) -> f64| [1.0, 2.0, 4.0, 8.0, 16.0].map(g);
        assert_eq!(f(&[0.0; 5], 2000.0), 1.0);
        // Within a white sequence's spread of 2000 pairs: no correction.
        assert_eq!(f(&at(&|_| 0.01), 2000.0), 1.0);
        let a: f64 = 0.5;
        let ar1 = f(&at(&|l| a.powf(l)), 2000.0);
        assert!(ar1 > 2.0 && ar1 < (1.0 + a) / (1.0 - a), "{ar1}");
        // A slow error: lag one 0.15, decaying by 5 % a report.
        let slow = f(&at(&|l| 0.15 * 0.95f64.powf(l - 1.0)), 2000.0);
        let lag_one_ar1 = (1.0 + 0.15) / (1.0 - 0.15);
        assert!(slow > 2.0 * lag_one_ar1, "{slow} vs {lag_one_ar1}");
        assert_eq!(f(&at(&|_| 0.9), 2000.0), super::MAX_CORRELATION_FACTOR);
    }

    /// The adaptive white variance raises a configured σv that is too small, and never lowers one
    /// that is too large: the configured σv is a calibrated floor (`TightParams::adaptive_r`).
    #[test]
    fn adaptive_r_raises_but_never_lowers_the_configured_variance() {
        use super::{TightFilter, TightParams};
        use crate::estimation::channel::Channel;
        use crate::estimation::params::NoiseParams;
        use nalgebra::{Matrix3, Vector3};
        let node = Vector3::new(10.0, 0.0, 0.0);
        let ch = Channel::new(-40.0, 2.0);
        let pos = Vector3::new(0.0, 0.0, 0.0);
        let mean = ch.p0_dbm - 10.0 * ch.gamma * 10f64.log10();
        let params = TightParams { second_order: false, ..TightParams::default() };
        let noise = NoiseParams::default();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (true_sigma, configured, expect_raised) in [(0.5, 9.0, false), (6.0, 1.0, true)] {
            let n = Normal::new(0.0, true_sigma).unwrap();
            let mut f = TightFilter::new(0.0, pos, Matrix3::identity() * 0.01, params, noise);
            for k in 1..=2000 {
                f.predict(f64::from(k) * 0.1).unwrap();
                // Keep the position known, so that the innovations are the report noise.
                f.update_position(&pos).unwrap();
                f.update_rssi(0, &node, &ch, mean + n.sample(&mut rng), configured).unwrap();
            }
            let r = f.rssi_variance(configured);
            if expect_raised {
                assert!(r > 10.0 * configured, "σ {true_sigma} dB configured as {configured} dB²: R = {r}");
            } else {
                assert!(r >= configured, "σ {true_sigma} dB configured as {configured} dB²: R = {r} fell below it");
            }
        }
    }
}

#[cfg(test)]
mod consider_tests {
    use super::{TightFilter, TightParams};
    use crate::estimation::channel::Channel;
    use crate::estimation::params::NoiseParams;
    use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    const NODES: [[f64; 3]; 4] = [[0.0, 0.0, 2.0], [40.0, 0.0, 1.0], [0.0, 40.0, 3.0], [40.0, 40.0, 1.5]];

    fn filter(pos: Vector3<f64>) -> TightFilter {
        let params = TightParams { second_order: false, adaptive_r: false, ..TightParams::default() };
        let noise = NoiseParams { sigma_v_db: 2.0, sigma_phi_db: 0.5, tau_s: 5.0, q_d: 16.0 };
        TightFilter::new(0.0, pos, Matrix3::identity() * 0.25, params, noise)
    }

    /// Where the flights of the tests below start, and their known velocity.
    const START: Vector3<f64> = Vector3::new(20.0, 10.0, 2.0);
    const VEL: Vector3<f64> = Vector3::new(0.0, 1.5, 0.0);

    /// Fly `f` 20 s from [`START`] at [`VEL`] (the velocity given), each node's report made with
    /// the `truth` channel plus `noise` and applied with the estimate `est`; the final fix's NEES.
    fn fly(f: &mut TightFilter, truth: &Channel, est: &[Channel], noise: &[f64]) -> f64 {
        for k in 1..=200 {
            let t = f64::from(k) * 0.1;
            let p = START + VEL * t;
            f.predict(t).unwrap();
            f.update_velocity(&VEL).unwrap();
            for (j, n) in NODES.iter().enumerate() {
                let node = Vector3::from(*n);
                let y = truth.rssi((p - node).norm()) + noise[(k as usize - 1) * 4 + j];
                f.update_rssi(j, &node, &est[j], y, 4.0).unwrap();
            }
        }
        let e = f.position() - (START + VEL * 20.0);
        (e.transpose() * f.position_cov().try_inverse().unwrap() * e)[0]
    }

    /// With a zero channel covariance, the Schmidt update is the plain EKF update.
    #[test]
    fn a_consider_slot_with_a_known_channel_is_the_plain_filter() {
        let ch = Channel::new(-45.0, 2.2);
        let start = Vector3::new(10.0, 12.0, 5.0);
        let (mut a, mut b) = (filter(start), filter(start));
        for j in 0..4 {
            a.set_link_channel_cov(j, &Matrix2::zeros());
        }
        assert!(a.is_consider_slot(0) && !b.is_consider_slot(0));
        for k in 1..=50 {
            let t = f64::from(k) * 0.1;
            for f in [&mut a, &mut b] {
                f.predict(t).unwrap();
                for (j, n) in NODES.iter().enumerate() {
                    let node = Vector3::from(*n);
                    let y = ch.rssi((start - node).norm()) + if k % 2 == 0 { 1.5 } else { -1.0 };
                    f.update_rssi(j, &node, &ch, y, 4.0).unwrap();
                }
            }
        }
        assert!((a.x - b.x).norm() < 1e-9 && (a.P - b.P).norm() < 1e-9);
        assert_eq!(a.consider_position_cov_at(5.0), Matrix3::zeros());
    }

    /// Every node's channel estimate is off by a draw from its covariance (the ridge of a short
    /// calibration: the RSS near 10 m known, P0 and γ apart not). The target starts at a known
    /// position 10 m from the nodes' centre and moves off with a known velocity, so its
    /// position comes from the radio alone. Taking the channel error as a constant (consider
    /// parameters) gives an honest covariance: mean NEES near 3 over 200 flights.
    #[test]
    fn consider_parameters_keep_the_covariance_honest_under_a_channel_error() {
        let truth = Channel::new(-45.0, 2.2);
        let (s_p0, s_g, rho) = (5.0, 0.5, 0.9);
        let cov = Matrix2::new(s_p0 * s_p0, rho * s_p0 * s_g, rho * s_p0 * s_g, s_g * s_g);
        let chol = cov.cholesky().unwrap().l();
        let n01 = Normal::new(0.0, 1.0).unwrap();
        let mut nees_consider = 0.0;
        let runs = 200;
        for seed in 0..runs {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let est: Vec<Channel> = (0..4)
                .map(|_| {
                    let d = chol * Vector2::new(n01.sample(&mut rng), n01.sample(&mut rng));
                    Channel::new(truth.p0_dbm + d.x, truth.gamma + d.y)
                })
                .collect();
            let noise: Vec<f64> = (0..4 * 200).map(|_| 2.0 * n01.sample(&mut rng)).collect();
            {
                let mut f = filter(START);
                for j in 0..4 {
                    f.set_link_channel_cov(j, &cov);
                }
                let nees = fly(&mut f, &truth, &est, &noise);
                nees_consider += nees;
            }
        }
        let c = nees_consider / runs as f64;
        assert!((2.0..=4.5).contains(&c), "mean NEES with the channel as consider parameters: {c}");
    }

    /// Nodes of one site share most of their channel error (`channel_pool`): the links' errors
    /// are drawn jointly, correlated 0.7 across nodes (100 flights). Given the whole covariance (the blocks
    /// between links with `set_link_channel_crosses`), the filter stays honest; taking the links'
    /// errors as independent, it is conservative.
    #[test]
    fn correlated_channel_errors_of_one_site_keep_the_covariance_honest() {
        let truth = Channel::new(-45.0, 2.2);
        let (s_p0, s_g, rho, share) = (5.0, 0.5, 0.9, 0.7);
        let c = Matrix2::new(s_p0 * s_p0, rho * s_p0 * s_g, rho * s_p0 * s_g, s_g * s_g);
        let mut joint = nalgebra::SMatrix::<f64, 8, 8>::zeros();
        for a in 0..4 {
            for b in 0..4 {
                let blk = if a == b { c } else { c * share };
                joint.fixed_view_mut::<2, 2>(2 * a, 2 * b).copy_from(&blk);
            }
        }
        let chol = joint.cholesky().unwrap().l();
        let n01 = Normal::new(0.0, 1.0).unwrap();
        let runs = 100;
        let (mut nees_joint, mut nees_independent) = (0.0, 0.0);
        for seed in 0..runs {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
            let d = chol * nalgebra::SVector::<f64, 8>::from_fn(|_, _| n01.sample(&mut rng));
            let est: Vec<Channel> =
                (0..4).map(|j| Channel::new(truth.p0_dbm + d[2 * j], truth.gamma + d[2 * j + 1])).collect();
            let noise: Vec<f64> = (0..4 * 200).map(|_| 2.0 * n01.sample(&mut rng)).collect();
            for cross in [true, false] {
                let mut f = filter(START);
                for j in 0..4 {
                    f.set_link_channel_cov(j, &c);
                }
                if cross {
                    let blocks: Vec<_> =
                        (0..4).flat_map(|a| (0..4).filter(move |&b| b != a).map(move |b| (a, b, c * share))).collect();
                    f.set_link_channel_crosses(&blocks);
                }
                let nees = fly(&mut f, &truth, &est, &noise);
                *(if cross { &mut nees_joint } else { &mut nees_independent }) += nees / runs as f64;
            }
        }
        eprintln!("mean NEES: joint {nees_joint:.2}, links taken as independent {nees_independent:.2}");
        assert!((2.0..=4.5).contains(&nees_joint), "mean NEES with the joint channel covariance: {nees_joint}");
        // A shared error partly cancels in the position (every link off the same way moves the
        // fix less than independent errors would): assuming independence books the spread of
        // independent errors, too wide.
        assert!(nees_independent < 2.0, "mean NEES with independent channel errors: {nees_independent}");
    }
}
