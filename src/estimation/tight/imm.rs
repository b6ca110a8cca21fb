//! Two motion models for the `tight` filter, mixed by the interacting multiple model (IMM)
//! estimator (Blom & Bar-Shalom 1988; docs/METHOD.md "Motion modes").
//!
//! Without an inertial velocity the motion model is the filter's only idea of how the target
//! moves, and one white-acceleration PSD cannot fit both a steady walk or cruise (velocity
//! changing by a few tenths of a m/s per second) and a turn or a climb (a m/s per second and
//! more). A filter tuned for the second is noisy along the track of the first; one tuned for the
//! first lags in the second and is overconfident while it lags. The bank runs one
//! [`TightFilter`] per model on the same measurements and weighs them by how well each predicted
//! them (the Gaussian likelihood of their innovations, [`TightFilter::take_loglik`]):
//!
//! - every [`MIX_INTERVAL_S`] the mode probabilities μ are updated from the likelihoods of the
//!   cycle, `μ_j ∝ Λ_j·c̄_j`, and the filters are restarted from their mixtures
//!   `x₀ⱼ = Σᵢ μ_{i|j} xᵢ`, `P₀ⱼ = Σᵢ μ_{i|j} (Pᵢ + (xᵢ − x₀ⱼ)(xᵢ − x₀ⱼ)ᵀ)`, with
//!   `μ_{i|j} = p_{ij} μᵢ / c̄ⱼ` and `c̄ⱼ = Σᵢ p_{ij} μᵢ`;
//! - the transition probabilities come from a mean time in a mode `T_m`
//!   (`TightParams::mode_sojourn_s`) and the long-run share π of each mode ([`STEADY_SHARE`]):
//!   `p_ij = πⱼ(1 − e^{−Δ/T_m}) + δ_ij e^{−Δ/T_m}`;
//! - the output is the mixture's moments, `x = Σ μⱼ xⱼ`, `P = Σ μⱼ (Pⱼ + (xⱼ − x)(xⱼ − x)ᵀ)`.
//!
//! Once an inertial velocity is applied, the IMU is the motion model (its velocity is measured
//! to 0.1 m/s) and the bank collapses into one filter, the nominal one, started from the
//! mixture: the filter with an IMU is the single-model filter it always was.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use super::{Gate, InnovationStats, StateCov, StateVec, TightFilter, TightParams};
use crate::estimation::NumError;
use crate::estimation::channel::Channel;
use crate::estimation::params::NoiseParams;

/// Length of an IMM cycle (s): the likelihoods of the measurements within it decide the mode
/// probabilities at its end, where the filters are mixed. A tenth of a second (the fix grid at
/// 10 Hz) is short against the time a motion lasts and long enough that the mixing, an
/// `NX × NX` operation, costs less than the reports of the cycle.
pub(super) const MIX_INTERVAL_S: f64 = 0.1;

/// Long-run share of the steady model in the transition matrix: the probability a mode change
/// lands in it. Below one half, so that the nominal model is the belief while the reports cannot
/// tell the models apart (far nodes, a noisy channel) and the steady one must be earned by
/// evidence: a steady model taken on no evidence lags behind a target that manoeuvres.
pub(super) const STEADY_SHARE: f64 = 0.2;

/// Smallest mode probability kept: a mode whose probability falls below stays at this, so it can
/// win back within a few cycles when the motion changes.
pub(super) const MU_FLOOR: f64 = 1e-4;

/// The `tight` filter with its motion modes (or one mode, see the module documentation).
#[derive(Debug, Clone)]
pub struct TightModes {
    /// The nominal model (`TightParams::accel_psd_h/v`).
    nominal: TightFilter,
    /// The steady model (both PSDs × `TightParams::steady_accel_scale`), when it runs.
    steady: Option<Box<TightFilter>>,
    /// Mode probabilities [nominal, steady] at the last mixing.
    mu: [f64; 2],
    /// Predicted mode probabilities c̄ of the current cycle.
    c_bar: [f64; 2],
    /// Time of the last mixing.
    mixed_t: f64,
    /// Mode probabilities at the last [`TightModes::take_evidence`].
    ev_mu: [f64; 2],
}

impl TightModes {
    /// A bank at time `t`, position `pos` with covariance `pos_cov` (see [`TightFilter::new`]).
    /// With `imu`, or when `TightParams::steady_accel_scale` is `None`, one model only.
    pub fn new(
        t: f64,
        pos: Vector3<f64>,
        pos_cov: Matrix3<f64>,
        params: TightParams,
        noise: NoiseParams,
        imu: bool,
    ) -> Self {
        let nominal = TightFilter::new(t, pos, pos_cov, params, noise);
        let steady = match params.steady_accel_scale {
            Some(k) if !imu && k.is_finite() && k > 0.0 => {
                let mut p = params;
                p.accel_psd_h *= k;
                p.accel_psd_v *= k;
                Some(Box::new(TightFilter::new(t, pos, pos_cov, p, noise)))
            }
            _ => None,
        };
        Self {
            nominal,
            steady,
            mu: [1.0 - STEADY_SHARE, STEADY_SHARE],
            c_bar: [1.0 - STEADY_SHARE, STEADY_SHARE],
            mixed_t: t,
            ev_mu: [1.0 - STEADY_SHARE, STEADY_SHARE],
        }
    }

    /// Whether both motion models run.
    pub fn is_multi(&self) -> bool {
        self.steady.is_some()
    }

    /// Probability of the steady model (0 when it does not run).
    pub fn steady_probability(&self) -> f64 {
        if self.steady.is_some() { self.mu[1] } else { 0.0 }
    }

    fn each(&mut self, mut op: impl FnMut(&mut TightFilter) -> Result<(), NumError>) -> Result<(), NumError> {
        op(&mut self.nominal)?;
        if let Some(s) = self.steady.as_deref_mut() {
            op(s)?;
        }
        Ok(())
    }

    /// Propagate to `t`; at the end of a cycle, first update the mode probabilities and mix.
    pub fn predict(&mut self, t: f64) -> Result<(), NumError> {
        if self.steady.is_some() && t.is_finite() && t - self.mixed_t >= MIX_INTERVAL_S {
            self.mix(t);
        }
        self.each(|f| f.predict(t))
    }

    /// End the cycle at `t`: mode probabilities from the cycle's likelihoods, then mixing.
    fn mix(&mut self, t: f64) {
        let Some(steady) = self.steady.as_deref_mut() else { return };
        self.mu = posterior([self.nominal.take_loglik(), steady.take_loglik()], self.c_bar, self.mu);
        // Transition over the cycle that starts now, then the mixing weights μ_{i|j}.
        let dt = (t - self.mixed_t).max(0.0);
        let stay = (-dt / self.nominal.params().mode_sojourn_s.max(1e-9)).exp();
        let pi = [1.0 - STEADY_SHARE, STEADY_SHARE];
        let p = |i: usize, j: usize| pi[j] * (1.0 - stay) + if i == j { stay } else { 0.0 };
        let mut c_bar = [0.0; 2];
        for (j, c) in c_bar.iter_mut().enumerate() {
            *c = p(0, j) * self.mu[0] + p(1, j) * self.mu[1];
        }
        let w = |i: usize, j: usize| p(i, j) * self.mu[i] / c_bar[j];
        let (xa, pa) = mixture(&self.nominal.x, &self.nominal.P, &steady.x, &steady.P, [w(0, 0), w(1, 0)]);
        let (xb, pb) = mixture(&self.nominal.x, &self.nominal.P, &steady.x, &steady.P, [w(0, 1), w(1, 1)]);
        let sa = TightFilter::mixed_sensitivity(&self.nominal, steady, [w(0, 0), w(1, 0)]);
        let sb = TightFilter::mixed_sensitivity(&self.nominal, steady, [w(0, 1), w(1, 1)]);
        self.nominal.x = xa;
        self.nominal.P = pa;
        self.nominal.set_sensitivity(sa);
        steady.x = xb;
        steady.P = pb;
        steady.set_sensitivity(sb);
        self.c_bar = c_bar;
        self.mixed_t = t;
    }

    /// The mixture's full state and covariance (the nominal filter's alone with one model).
    fn moments(&self) -> (StateVec, StateCov) {
        let Some(s) = self.steady.as_deref() else { return (self.nominal.x, self.nominal.P) };
        // Between mixings, weigh by the probabilities the cycle's likelihoods give so far.
        mixture(&self.nominal.x, &self.nominal.P, &s.x, &s.P, self.current_mu(s))
    }

    /// Mode probabilities with the current cycle's evidence so far.
    fn current_mu(&self, s: &TightFilter) -> [f64; 2] {
        posterior([self.nominal.loglik_so_far(), s.loglik_so_far()], self.c_bar, self.mu)
    }

    /// Collapse into the nominal model, started from the mixture (an IMU has become the motion
    /// model).
    fn collapse(&mut self) {
        if self.steady.is_none() {
            return;
        }
        let (x, p) = self.moments();
        if let Some(s) = self.steady.as_deref() {
            let sens = TightFilter::mixed_sensitivity(&self.nominal, s, self.current_mu(s));
            self.nominal.set_sensitivity(sens);
        }
        self.nominal.x = x;
        self.nominal.P = p;
        self.nominal.take_loglik();
        self.steady = None;
        self.mu = [1.0, 0.0];
        self.ev_mu = [1.0, 0.0];
    }

    /// The log-likelihood of the measurements since the last call under the bank: each model's,
    /// weighed by the model's probability when they began, `ln Σⱼ μⱼ e^{llⱼ}` (with one model,
    /// its own). The evidence for this bank's position hypothesis against a rival's
    /// (`super::TightHypotheses`).
    pub fn take_evidence(&mut self) -> f64 {
        let e0 = self.nominal.take_evidence();
        let Some(e1) = self.steady.as_deref_mut().map(TightFilter::take_evidence) else { return e0 };
        let top = e0.max(e1);
        let w = self.ev_mu;
        let sum = w[0] * (e0 - top).exp() + w[1] * (e1 - top).exp();
        if let Some(s) = self.steady.as_deref() {
            self.ev_mu = self.current_mu(s);
        }
        if top.is_finite() && sum > 0.0 { top + sum.ln() } else { e0 }
    }

    pub fn update_rssi(
        &mut self,
        slot: usize,
        node: &Vector3<f64>,
        ch: &Channel,
        rssi_dbm: f64,
        r_db2: f64,
    ) -> Result<Gate, NumError> {
        let gate = self.nominal.update_rssi(slot, node, ch, rssi_dbm, r_db2)?;
        if let Some(s) = self.steady.as_deref_mut() {
            s.update_rssi(slot, node, ch, rssi_dbm, r_db2)?;
        }
        Ok(gate)
    }

    /// Apply an IMU velocity (see [`TightFilter::update_velocity`]); the bank becomes one model.
    pub fn update_velocity(&mut self, vel: &Vector3<f64>) -> Result<(), NumError> {
        self.collapse();
        self.nominal.update_velocity(vel)
    }

    pub fn update_altitude(&mut self, alt: f64) -> Result<(), NumError> {
        self.each(|f| f.update_altitude(alt))
    }

    pub fn update_height_anchor(&mut self, z_ref: f64, sigma_m: f64) -> Result<(), NumError> {
        self.each(|f| f.update_height_anchor(z_ref, sigma_m))
    }

    pub fn update_position(&mut self, pos: &Vector3<f64>) -> Result<(), NumError> {
        self.each(|f| f.update_position(pos))
    }

    pub fn constrain_above(&mut self, floor: f64) -> Result<(), NumError> {
        self.each(|f| f.constrain_above(floor))
    }

    pub fn constrain_below(&mut self, ceiling: f64) -> Result<(), NumError> {
        self.each(|f| f.constrain_below(ceiling))
    }

    /// Truncate each model's Gaussian to heights in `[lo, hi]` (see
    /// [`TightFilter::truncate_height`]).
    pub fn truncate_height(&mut self, lo: f64, hi: f64) -> Result<(), NumError> {
        self.each(|f| f.truncate_height(lo, hi))
    }

    pub fn inflate(&mut self, add: &Matrix3<f64>, vel_var: f64) -> Result<(), NumError> {
        self.each(|f| f.inflate(add, vel_var))
    }

    pub fn reset_link(&mut self, slot: usize) {
        let _ = self.each(|f| {
            f.reset_link(slot);
            Ok(())
        });
    }

    pub fn set_link_extra_variance(&mut self, slot: usize, var_db2: f64, reset: bool) {
        let _ = self.each(|f| {
            f.set_link_extra_variance(slot, var_db2, reset);
            Ok(())
        });
    }

    pub fn set_link_channel_cov(&mut self, slot: usize, cov: &nalgebra::Matrix2<f64>) {
        let _ = self.each(|f| {
            f.set_link_channel_cov(slot, cov);
            Ok(())
        });
    }

    pub fn set_link_channel_crosses(&mut self, blocks: &[(usize, usize, nalgebra::Matrix2<f64>)]) {
        let _ = self.each(|f| {
            f.set_link_channel_crosses(blocks);
            Ok(())
        });
    }

    /// The consider parameters' part of [`Self::position_at`]'s covariance (the modes' mean).
    pub fn consider_position_cov_at(&self, t: f64) -> Matrix3<f64> {
        let a = self.nominal.consider_position_cov_at(t);
        let Some(s) = self.steady.as_deref() else { return a };
        let mu = self.current_mu(s);
        a * mu[0] + s.consider_position_cov_at(t) * mu[1]
    }

    pub fn channel_moved(&mut self, slot: usize, old: &Channel, new: &Channel, lg: f64) {
        let _ = self.each(|f| {
            f.channel_moved(slot, old, new, lg);
            Ok(())
        });
    }

    pub fn is_consider_slot(&self, slot: usize) -> bool {
        self.nominal.is_consider_slot(slot)
    }

    pub fn position(&self) -> Vector3<f64> {
        self.mixture_of(|f| (f.position(), f.position_cov())).0
    }

    pub fn position_cov(&self) -> Matrix3<f64> {
        self.mixture_of(|f| (f.position(), f.position_cov())).1
    }

    /// Position and covariance at `t` (see [`TightFilter::position_at`]), of the mixture.
    pub fn position_at(&self, t: f64) -> (Vector3<f64>, Matrix3<f64>) {
        self.mixture_of(|f| f.position_at(t))
    }

    /// Velocity and covariance at `t` (see [`TightFilter::velocity_at`]), of the mixture.
    pub fn velocity_at(&self, t: f64) -> (Vector3<f64>, Matrix3<f64>) {
        self.mixture_of(|f| f.velocity_at(t))
    }

    fn mixture_of(&self, g: impl Fn(&TightFilter) -> (Vector3<f64>, Matrix3<f64>)) -> (Vector3<f64>, Matrix3<f64>) {
        let (a, ca) = g(&self.nominal);
        let Some(s) = self.steady.as_deref() else { return (a, ca) };
        let (b, cb) = g(s);
        mixture(&a, &ca, &b, &cb, self.current_mu(s))
    }

    /// The range to `node` implied by the mixture and its σ (see [`TightFilter::implied_range`]).
    pub fn implied_range(&self, node: &Vector3<f64>) -> (f64, f64) {
        let (x, ppp) = self.mixture_of(|f| (f.position(), f.position_cov()));
        super::implied_range(&x, &ppp, node)
    }

    /// The white RSS variance in use (the nominal filter's adaptive estimate).
    pub fn rssi_variance(&self, configured: f64) -> f64 {
        self.nominal.rssi_variance(configured)
    }

    /// The whiteness check of the nominal filter's innovations.
    pub fn innovations(&self) -> &InnovationStats {
        self.nominal.innovations()
    }

    /// The larger of the models' correlation factors (see [`TightFilter::correlation_factor`]).
    pub fn correlation_factor(&self) -> f64 {
        let k = self.nominal.correlation_factor();
        self.steady.as_deref().map_or(k, |s| k.max(s.correlation_factor()))
    }
}

/// Mode probabilities `μⱼ ∝ e^{llⱼ}·priorⱼ` from log-likelihoods `ll` (computed relative to the
/// larger, so that neither underflows), each kept within [`MU_FLOOR`, 1 − `MU_FLOOR`];
/// `fallback` when the likelihoods say nothing usable.
fn posterior(ll: [f64; 2], prior: [f64; 2], fallback: [f64; 2]) -> [f64; 2] {
    let top = ll[0].max(ll[1]);
    let w = [(ll[0] - top).exp() * prior[0], (ll[1] - top).exp() * prior[1]];
    let sum = w[0] + w[1];
    if !(top.is_finite() && sum.is_finite() && sum > 0.0) {
        return fallback;
    }
    let m1 = (w[1] / sum).clamp(MU_FLOOR, 1.0 - MU_FLOOR);
    [1.0 - m1, m1]
}

/// The moments of the mixture `w[0]·N(a, pa) + w[1]·N(b, pb)` (weights summing to 1): mean
/// `m = Σ wᵢ xᵢ`, covariance `Σ wᵢ (Pᵢ + (xᵢ − m)(xᵢ − m)ᵀ)`, symmetrised.
pub(super) fn mixture<const N: usize>(
    a: &SVector<f64, N>,
    pa: &SMatrix<f64, N, N>,
    b: &SVector<f64, N>,
    pb: &SMatrix<f64, N, N>,
    w: [f64; 2],
) -> (SVector<f64, N>, SMatrix<f64, N, N>) {
    let m = a * w[0] + b * w[1];
    let (da, db) = (a - m, b - m);
    let mut p = (pa + da * da.transpose()) * w[0];
    p += (pb + db * db.transpose()) * w[1];
    (m, 0.5 * (p + p.transpose()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bank(imu: bool) -> TightModes {
        let params = TightParams::default();
        TightModes::new(
            0.0,
            Vector3::new(5.0, 5.0, 1.0),
            Matrix3::identity() * 4.0,
            params,
            NoiseParams::default(),
            imu,
        )
    }

    #[test]
    fn an_imu_makes_one_model_and_without_one_both_run() {
        assert!(!bank(true).is_multi());
        let mut b = bank(false);
        assert!(b.is_multi());
        b.update_velocity(&Vector3::new(0.5, 0.0, 0.0)).unwrap();
        assert!(!b.is_multi(), "an inertial velocity collapses the bank");
    }

    /// Mean probability of the steady model over the second half of a 60 s flight without an IMU
    /// along `track(t)`, heard by 8 nodes on a 12 m ring at 10 Hz each with 1 dB of white noise.
    fn steady_share(track: impl Fn(f64) -> Vector3<f64>, seed: u64) -> f64 {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let ch = Channel::new(-40.0, 2.0);
        let nodes: Vec<Vector3<f64>> = (0..8)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 8.0;
                Vector3::new(12.0 * a.cos(), 12.0 * a.sin(), if k % 2 == 0 { 0.0 } else { 3.0 })
            })
            .collect();
        let params = TightParams { height_anchor_sigma_m: None, ..TightParams::default() };
        let noise_p = NoiseParams { sigma_v_db: 1.0, ..NoiseParams::default() };
        let mut b = TightModes::new(0.0, track(0.0), Matrix3::identity() * 4.0, params, noise_p, false);
        let (dt, mut sum, mut n) = (0.0125, 0.0, 0);
        for k in 1..4800 {
            let t = k as f64 * dt;
            let j = k % 8;
            let y = ch.rssi((track(t) - nodes[j]).norm()) + noise.sample(&mut rng);
            b.predict(t).unwrap();
            b.update_rssi(j, &nodes[j], &ch, y, 1.0 + 1.0 / 12.0).unwrap();
            if t > 30.0 {
                sum += b.steady_probability();
                n += 1;
            }
        }
        sum / n as f64
    }

    #[test]
    fn a_steady_walk_is_taken_for_steady_and_hard_manoeuvres_for_the_nominal_model() {
        for seed in 1..4 {
            // A walk across the ring at 0.3 m/s.
            let steady = steady_share(|t| Vector3::new(-9.0 + 0.3 * t, 1.0, 1.5), seed);
            // Swinging 5 m either way every 3 s: up to 10 m/s and 20 m/s².
            let manoeuvring = steady_share(|t| Vector3::new(5.0 * (2.0 * t).sin(), 1.0, 1.5), seed);
            assert!(steady > 0.6, "seed {seed}: steady walk, steady model at {steady:.2}");
            assert!(manoeuvring < 0.4, "seed {seed}: manoeuvres, steady model at {manoeuvring:.2}");
        }
    }

    #[test]
    fn mixture_moments_of_two_equal_filters_are_theirs() {
        let b = bank(false);
        let (p, c) = b.position_at(0.0);
        let (p1, c1) = b.nominal.position_at(0.0);
        assert!((p - p1).norm() < 1e-12 && (c - c1).norm() < 1e-12);
    }
}
