//! Two position hypotheses for the `tight` filter: a Gaussian sum of two [`TightModes`] banks
//! (Alspach & Sorenson 1972; docs/METHOD.md "Two places at once: the fold of a high node").
//!
//! The range to a node is the same at a point and at its mirror image in the node's horizontal
//! plane. Nodes on the ground put that mirror under the ground, where the ground constraint
//! removes it. A node high above the others (a relay UAV at 50 m over ground nodes) puts it in
//! the air: a UAV 25 m under the relay and one 25 m over it hear the relay alike, and the ground
//! nodes, 100 m away, tell the two apart by a dB or two. One second of reports leaves the height
//! open across the relay's plane; an extended Kalman filter started there slides to one side,
//! linearises there, and holds that height with a σ of a few metres, right or 45 m wrong.
//!
//! So the initial Gaussian is cut at the plane of the nearest high node it straddles (the
//! engine's `fold_node`, [`TightHypotheses::split`]): one bank starts from its truncated moments
//! above the plane, one from those between the ground and the plane, with prior odds the masses'
//! ratio ([`side_odds`]).
//! Both run on the same measurements, each kept on its side ([`TightHypotheses::keep_sides`],
//! the plane moving with the node), so neither becomes the other. Each measurement multiplies the
//! odds `rival : main` by the ratio of the likelihoods the two banks gave it before their update
//! ([`TightModes::take_evidence`]): `ln odds += ll_rival − ll_main`. The output is the mixture's
//! moments, so while the reports cannot tell the two places apart the covariance spans both, and
//! once the odds pass `TightParams::rival_max_odds` either way the loser is dropped (a rival that
//! wins becomes the main bank). A GPS position decides at once. Pseudo-measurements (the height
//! anchor, each bank at its own height) and the side and ground constraints are not evidence.

use nalgebra::{Matrix2, Matrix3, Vector3};

use super::imm::mixture;
use super::{Gate, InnovationStats, TightModes};
use crate::estimation::NumError;
use crate::estimation::channel::Channel;

/// The rival bank, its odds against the main one and the height its anchor holds.
#[derive(Debug, Clone)]
struct Rival {
    bank: Box<TightModes>,
    /// `ln (P(rival) / P(main))` given the measurements so far.
    log_odds: f64,
    /// Whether the main bank is the part above the node's plane (and the rival the part below).
    main_above: bool,
    /// Height the rival's height anchor holds (its own at the split).
    anchor_z: f64,
}

/// The `tight` filter's banks: the main one and, while the reports leave two places open, a
/// rival (see the module documentation).
#[derive(Debug, Clone)]
pub struct TightHypotheses {
    main: TightModes,
    rival: Option<Rival>,
    /// `ln` of the odds bound (`TightParams::rival_max_odds`).
    log_bound: f64,
    /// The anchor height of a rival that won and is the main bank now, until
    /// [`TightHypotheses::take_swap`] reports it.
    swapped_anchor: Option<f64>,
}

impl TightHypotheses {
    /// One bank, no rival.
    pub fn single(main: TightModes) -> Self {
        Self { main, rival: None, log_bound: f64::INFINITY, swapped_anchor: None }
    }

    /// The main bank and a rival with `ln odds` `log_odds` against it, its anchor at
    /// `rival_anchor_z`, either dropped once the odds pass `max_odds` either way; each keeps to
    /// its side of a node's plane ([`Self::keep_sides`]), the main one above it when `main_above`.
    fn with_rival(
        main: TightModes,
        rival: TightModes,
        log_odds: f64,
        rival_anchor_z: f64,
        max_odds: f64,
        main_above: bool,
    ) -> Self {
        let log_bound = max_odds.ln();
        let rival = (log_bound.is_finite() && log_bound > 0.0 && log_odds.is_finite()).then(|| Rival {
            bank: Box::new(rival),
            log_odds,
            anchor_z: rival_anchor_z,
            main_above,
        });
        Self { main, rival, log_bound, swapped_anchor: None }
    }

    /// Without a rival yet: cut the bank at the plane `z = plane` over the ground `floor`, one
    /// bank on each side (its Gaussian truncated to that side, [`TightModes::truncate_height`]),
    /// the likelier the main one, the odds the masses' ratio; either is dropped once the odds
    /// pass `max_odds` either way. Returns the main bank's height at the cut (`None`, no cut,
    /// when a side would hold less than 10⁻³ of the mass); each bank's height anchor holds its
    /// own height at the cut.
    pub fn split(&mut self, plane: f64, floor: f64, max_odds: f64) -> Result<Option<f64>, NumError> {
        if self.rival.is_some() {
            return Ok(None);
        }
        let sigma_z = self.main.position_cov()[(2, 2)].max(0.0).sqrt();
        let Some(ln_below) = side_odds(self.main.position().z, sigma_z, plane, floor) else {
            return Ok(None);
        };
        self.discard_evidence();
        let (mut up, mut down) = (self.main.clone(), self.main.clone());
        up.truncate_height(plane, f64::INFINITY)?;
        down.truncate_height(floor, plane)?;
        let (main, rival, log_odds, main_above) =
            if ln_below <= 0.0 { (up, down, ln_below, true) } else { (down, up, -ln_below, false) };
        let (main_z, anchor_z) = (main.position().z, rival.position().z);
        *self = Self::with_rival(main, rival, log_odds, anchor_z, max_odds, main_above);
        Ok(self.rival.is_some().then_some(main_z))
    }

    /// Whether a rival runs.
    pub fn has_rival(&self) -> bool {
        self.rival.is_some()
    }

    /// The rival's weight in the mixture, `1/(1 + e^{−ln odds})` (0 without one).
    fn rival_weight(&self) -> f64 {
        self.rival.as_ref().map_or(0.0, |r| 1.0 / (1.0 + (-r.log_odds).exp()))
    }

    /// The anchor height of the rival that last won, reported once.
    pub fn take_swap(&mut self) -> Option<f64> {
        self.swapped_anchor.take()
    }

    fn each(&mut self, mut op: impl FnMut(&mut TightModes) -> Result<(), NumError>) -> Result<(), NumError> {
        op(&mut self.main)?;
        if let Some(r) = self.rival.as_mut() {
            op(&mut r.bank)?;
        }
        Ok(())
    }

    /// After a measurement: the odds take its evidence, then the bound decides.
    fn weigh(&mut self) {
        let e_main = self.main.take_evidence();
        let Some(r) = self.rival.as_mut() else { return };
        let e_rival = r.bank.take_evidence();
        let step = e_rival - e_main;
        if step.is_finite() {
            r.log_odds += step;
        }
        self.decide();
    }

    /// After a pseudo-measurement: its likelihood is no evidence.
    fn discard_evidence(&mut self) {
        let _ = self.each(|b| {
            b.take_evidence();
            Ok(())
        });
    }

    fn decide(&mut self) {
        let Some(r) = self.rival.as_ref() else { return };
        if r.log_odds < -self.log_bound {
            self.rival = None;
        } else if r.log_odds > self.log_bound {
            self.promote_rival();
        }
    }

    fn promote_rival(&mut self) {
        if let Some(r) = self.rival.take() {
            self.main = *r.bank;
            self.swapped_anchor = Some(r.anchor_z);
        }
    }

    pub fn predict(&mut self, t: f64) -> Result<(), NumError> {
        self.each(|b| b.predict(t))
    }

    /// The main bank's gate decides what the report was.
    pub fn update_rssi(
        &mut self,
        slot: usize,
        node: &Vector3<f64>,
        ch: &Channel,
        rssi_dbm: f64,
        r_db2: f64,
    ) -> Result<Gate, NumError> {
        let gate = self.main.update_rssi(slot, node, ch, rssi_dbm, r_db2)?;
        if let Some(r) = self.rival.as_mut() {
            r.bank.update_rssi(slot, node, ch, rssi_dbm, r_db2)?;
        }
        self.weigh();
        Ok(gate)
    }

    pub fn update_velocity(&mut self, vel: &Vector3<f64>) -> Result<(), NumError> {
        self.each(|b| b.update_velocity(vel))?;
        self.weigh();
        Ok(())
    }

    pub fn update_altitude(&mut self, alt: f64) -> Result<(), NumError> {
        self.each(|b| b.update_altitude(alt))?;
        self.weigh();
        Ok(())
    }

    /// A GPS position: its evidence decides between the banks at once.
    pub fn update_position(&mut self, pos: &Vector3<f64>) -> Result<(), NumError> {
        self.each(|b| b.update_position(pos))?;
        self.weigh();
        if let Some(r) = self.rival.as_ref() {
            if r.log_odds > 0.0 {
                self.promote_rival();
            } else {
                self.rival = None;
            }
        }
        Ok(())
    }

    /// The height anchor: the main bank at `z_ref`, the rival at its own height.
    pub fn update_height_anchor(&mut self, z_ref: f64, sigma_m: f64) -> Result<(), NumError> {
        self.main.update_height_anchor(z_ref, sigma_m)?;
        if let Some(r) = self.rival.as_mut() {
            r.bank.update_height_anchor(r.anchor_z, sigma_m)?;
        }
        self.discard_evidence();
        Ok(())
    }

    pub fn constrain_above(&mut self, floor: f64) -> Result<(), NumError> {
        self.each(|b| b.constrain_above(floor))?;
        self.discard_evidence();
        Ok(())
    }

    /// Keep each bank on its side of the plane `z = plane` (the current height of the node the
    /// two were cut at), while both run: a hypothesis is a side, and one that drifted across
    /// would become the other. Not evidence.
    pub fn keep_sides(&mut self, plane: f64) -> Result<(), NumError> {
        let Some(r) = self.rival.as_mut() else { return Ok(()) };
        let (up, down) = if r.main_above { (&mut self.main, &mut *r.bank) } else { (&mut *r.bank, &mut self.main) };
        up.constrain_above(plane)?;
        down.constrain_below(plane)?;
        self.discard_evidence();
        Ok(())
    }

    pub fn inflate(&mut self, add: &Matrix3<f64>, vel_var: f64) -> Result<(), NumError> {
        self.each(|b| b.inflate(add, vel_var))
    }

    pub fn reset_link(&mut self, slot: usize) {
        let _ = self.each(|b| {
            b.reset_link(slot);
            Ok(())
        });
    }

    pub fn set_link_extra_variance(&mut self, slot: usize, var_db2: f64, reset: bool) {
        let _ = self.each(|b| {
            b.set_link_extra_variance(slot, var_db2, reset);
            Ok(())
        });
    }

    pub fn set_link_channel_cov(&mut self, slot: usize, cov: &Matrix2<f64>) {
        let _ = self.each(|b| {
            b.set_link_channel_cov(slot, cov);
            Ok(())
        });
    }

    pub fn set_link_channel_crosses(&mut self, blocks: &[(usize, usize, Matrix2<f64>)]) {
        let _ = self.each(|b| {
            b.set_link_channel_crosses(blocks);
            Ok(())
        });
    }

    pub fn channel_moved(&mut self, slot: usize, old: &Channel, new: &Channel, lg: f64) {
        let _ = self.each(|b| {
            b.channel_moved(slot, old, new, lg);
            Ok(())
        });
    }

    pub fn is_consider_slot(&self, slot: usize) -> bool {
        self.main.is_consider_slot(slot)
    }

    /// The consider parameters' part of [`Self::position_at`]'s covariance (the banks' mean).
    pub fn consider_position_cov_at(&self, t: f64) -> Matrix3<f64> {
        let a = self.main.consider_position_cov_at(t);
        let Some(r) = self.rival.as_ref() else { return a };
        let w = self.rival_weight();
        a * (1.0 - w) + r.bank.consider_position_cov_at(t) * w
    }

    fn mixture_of(&self, g: impl Fn(&TightModes) -> (Vector3<f64>, Matrix3<f64>)) -> (Vector3<f64>, Matrix3<f64>) {
        let (a, ca) = g(&self.main);
        let Some(r) = self.rival.as_ref() else { return (a, ca) };
        let (b, cb) = g(&r.bank);
        let w = self.rival_weight();
        mixture(&a, &ca, &b, &cb, [1.0 - w, w])
    }

    pub fn position(&self) -> Vector3<f64> {
        self.mixture_of(|b| (b.position(), b.position_cov())).0
    }

    pub fn position_cov(&self) -> Matrix3<f64> {
        self.mixture_of(|b| (b.position(), b.position_cov())).1
    }

    /// Position and covariance at `t` of the mixture.
    pub fn position_at(&self, t: f64) -> (Vector3<f64>, Matrix3<f64>) {
        self.mixture_of(|b| b.position_at(t))
    }

    /// Velocity and covariance at `t` of the mixture.
    pub fn velocity_at(&self, t: f64) -> (Vector3<f64>, Matrix3<f64>) {
        self.mixture_of(|b| b.velocity_at(t))
    }

    /// The range to `node` implied by the mixture and its σ.
    pub fn implied_range(&self, node: &Vector3<f64>) -> (f64, f64) {
        let (x, ppp) = self.mixture_of(|b| (b.position(), b.position_cov()));
        super::implied_range(&x, &ppp, node)
    }

    /// The main bank's white RSS variance in use.
    pub fn rssi_variance(&self, configured: f64) -> f64 {
        self.main.rssi_variance(configured)
    }

    /// The main bank's whiteness check.
    pub fn innovations(&self) -> &InnovationStats {
        self.main.innovations()
    }

    /// The larger of the banks' correlation factors.
    pub fn correlation_factor(&self) -> f64 {
        let k = self.main.correlation_factor();
        self.rival.as_ref().map_or(k, |r| k.max(r.bank.correlation_factor()))
    }
}

/// `ln (mass below / mass above)` of the height `N(z, σz²)` cut by the plane `plane` over the
/// ground `floor` (`-∞` for none): the part below is the one between the ground and the plane,
/// the mass under the ground being the ground constraint's. `None` when either part holds less
/// than 10⁻³ of the mass, or σz is not positive.
pub fn side_odds(z: f64, sigma_z: f64, plane: f64, floor: f64) -> Option<f64> {
    if !(sigma_z.is_finite() && sigma_z > 0.0 && plane.is_finite() && floor < plane) {
        return None;
    }
    let alpha = (plane - z) / sigma_z;
    let ground = if floor.is_finite() { (floor - z) / sigma_z } else { f64::NEG_INFINITY };
    let (above, _, _) = truncated_normal(alpha, f64::INFINITY);
    let (below, _, _) = truncated_normal(ground, alpha);
    if above.is_nan() || below.is_nan() || above.min(below) < 1e-3 {
        return None;
    }
    Some((below / above).ln())
}

/// The standard normal truncated to `[a, b]`: its mass `Z = Φ(b) − Φ(a)`, mean
/// `(φ(a) − φ(b))/Z` and variance `1 + (aφ(a) − bφ(b))/Z − mean²` (within [0, 1]).
pub(super) fn truncated_normal(a: f64, b: f64) -> (f64, f64, f64) {
    let z = 0.5 * (erfc(a / std::f64::consts::SQRT_2) - erfc(b / std::f64::consts::SQRT_2));
    let (fa, fb) = (pdf(a), pdf(b));
    let (afa, bfb) = (if a.is_finite() { a * fa } else { 0.0 }, if b.is_finite() { b * fb } else { 0.0 });
    let mean = (fa - fb) / z;
    let var = (1.0 + (afa - bfb) / z - mean * mean).clamp(0.0, 1.0);
    (z, mean, var)
}

/// The standard normal density (0 at ±∞).
fn pdf(x: f64) -> f64 {
    if x.is_finite() { (-0.5 * x * x).exp() / std::f64::consts::TAU.sqrt() } else { 0.0 }
}

/// Complementary error function (Abramowitz & Stegun 7.1.26, absolute error below 1.5·10⁻⁷).
fn erfc(x: f64) -> f64 {
    if x.is_infinite() {
        return if x > 0.0 { 0.0 } else { 2.0 };
    }
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly =
        t * (0.254_829_592 + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let e = poly * (-z * z).exp();
    if x >= 0.0 { e } else { 2.0 - e }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::params::NoiseParams;
    use crate::estimation::tight::TightParams;

    #[test]
    fn erfc_matches_tabulated_values() {
        for (x, want) in
            [(0.0, 1.0), (0.5, 0.479_500_122), (1.0, 0.157_299_207), (2.0, 0.004_677_735), (-1.0, 1.842_700_793)]
        {
            assert!((erfc(x) - want).abs() < 2e-7, "erfc({x}) = {} against {want}", erfc(x));
        }
        assert_eq!(erfc(f64::INFINITY), 0.0);
        assert_eq!(erfc(f64::NEG_INFINITY), 2.0);
    }

    fn bank(z: f64) -> TightModes {
        let cov = Matrix3::from_diagonal(&Vector3::new(4.0, 4.0, 100.0));
        TightModes::new(0.0, Vector3::new(0.0, 0.0, z), cov, TightParams::default(), NoiseParams::default(), true)
    }

    /// Without a ground, the two halves of a split weighed by their odds are the Gaussian again:
    /// same mean, same covariance (position and velocity, the velocity correlated with the height).
    #[test]
    fn the_two_halves_of_a_split_make_up_the_gaussian() {
        let mut one = bank(45.0);
        one.update_velocity(&Vector3::new(0.0, 0.0, 1.0)).unwrap();
        one.predict(2.0).unwrap();
        let (pos, cov) = (one.position(), one.position_cov());
        let (vel, vel_cov) = one.velocity_at(2.0);
        let mut h = TightHypotheses::single(one);
        assert!(h.split(50.0, f64::NEG_INFINITY, 1000.0).unwrap().is_some_and(|z| z < 50.0));
        // The plane is above the mean: the lower half is the likelier one, and the main one.
        let (down, up) = (h.main.position(), h.rival.as_ref().unwrap().bank.position());
        assert!(up.z > 50.0 && down.z < 50.0, "each half on its side: {} / {}", up.z, down.z);
        assert!(h.rival_weight() < 0.5);
        assert!((h.position() - pos).norm() < 1e-5, "mean {} against {pos}", h.position());
        assert!((h.position_cov() - cov).norm() < 1e-3 * cov.norm(), "covariance {} against {cov}", h.position_cov());
        let (v, vc) = h.velocity_at(2.0);
        assert!((v - vel).norm() < 1e-5 && (vc - vel_cov).norm() < 1e-3 * vel_cov.norm(), "velocity {v} against {vel}");
    }

    #[test]
    fn side_odds_count_the_ground_and_a_thin_side_is_no_cut() {
        // Half a σ below the plane and no ground: P(below) = Φ(0.5) = 0.691.
        let ln = side_odds(45.0, 10.0, 50.0, f64::NEG_INFINITY).unwrap();
        assert!((1.0 / (1.0 + (-ln).exp()) - 0.691_462).abs() < 1e-5);
        // A ground 4.5 σ under the mean takes almost nothing; one at the mean takes half the rest.
        let with_ground = side_odds(45.0, 10.0, 50.0, 0.0).unwrap();
        assert!((with_ground - ln).abs() < 1e-3);
        let half = side_odds(45.0, 10.0, 50.0, 45.0).unwrap();
        assert!(((half.exp()) - (0.691_462 - 0.5) / (1.0 - 0.691_462)).abs() < 1e-4);
        assert!(side_odds(30.0, 30.0, 200.0, 0.0).is_none(), "a plane 5.7 σ away leaves nothing above");
        assert!(side_odds(30.0, 0.0, 50.0, 0.0).is_none());
    }

    #[test]
    fn each_keeps_its_side_and_a_gps_position_decides() {
        let mut h = TightHypotheses::with_rival(bank(60.0), bank(40.0), 0.0, 40.0, 1000.0, true);
        assert!((h.rival_weight() - 0.5).abs() < 1e-12);
        assert!((h.position().z - 50.0).abs() < 1e-9, "the mixture of two equal halves is between them");
        h.predict(1.0).unwrap();
        // A height far below the plane pulls both down; the upper one stops at the plane.
        h.update_altitude(20.0).unwrap();
        h.keep_sides(50.0).unwrap();
        assert!(h.has_rival());
        assert!(h.main.position().z >= 50.0 - 1e-9, "main above: {}", h.main.position().z);
        assert!(h.rival_weight() > 0.5, "the altitude is evidence for the lower one");
        h.update_position(&Vector3::new(0.0, 0.0, 35.0)).unwrap();
        assert!(!h.has_rival(), "a GPS position leaves one");
        assert_eq!(h.take_swap(), Some(40.0));
        assert!((h.position().z - 35.0).abs() < 2.0);
    }
}
