//! Range methods (`baseline`, `ls`, `ekf-white`, `ekf-colored`, `ekf-colored-imu`): one range
//! filter per link (docs/METHOD.md eq. 12–23, or the LS / moving-mean baselines), then multilateration
//! over the fresh links (`estimation::multilat`), γ fixed or adaptive (eq. 24–29).
//!
//! * A link is indexed by `NodeIx`; the `Vec` of links grows only when a node is first heard.
//! * A fix uses the links whose last report is at most `link_timeout_s` old (EKF σ propagated to
//!   the fix time by `q_d·age`), the node at its position at that report, at most
//!   `multilat::MAX_LINKS` of them (smallest σ first), weights 1/σ², and the barometric altitude
//!   (last IMU `alt` no older than `link_timeout_s`, σ = [`ALT_SIGMA_M`]) for every method.
//!   `baseline` solves *unweighted* (every link the RMS σ): the plain yardstick.
//! * `ekf-colored-imu`: per link a [`RangeEkfImu`] (state `[d, φ, b]`, b the IMU velocity bias
//!   projected on the line of sight, learned instead of integrated) with ψ = (IMU velocity · unit
//!   line of sight node → UAV) × Δ, the UAV's position being the GPS position while fresh, else the
//!   last internal fix extrapolated with the IMU velocity. Without a position or an IMU sample no
//!   older than [`IMU_MAX_AGE_S`], ψ = 0. The filter runs on `min(q_d, IMU_Q_D)`; the
//!   line-of-sight uncertainty (the fix's σ ×[`LOS_SIGMA_SCALE`] over the range, times the velocity
//!   across it) adds its variance to that step's process noise.
//! * **The line of sight does not come from the aided ranges.** Each link of `ekf-colored-imu` also
//!   runs the paper's unaided coloured filter (`ekf-colored`, configured `q_d`), and the internal
//!   fix for the line of sight is the multilateration of *those* ranges. Using the aided fix closed
//!   a loop — IMU bias → range walks → fix → line of sight → ψ — that made the method drift on
//!   some flights (before this change: range p80 13.6–17.6 m on paper seeds 2, 3, 5, worse than
//!   `ls`). The reported fix (`fix()`) uses the aided ranges.
//! * The internal fix (for ψ's line of sight) is refreshed at most every [`NAV_REFRESH_S`] inside
//!   `on_rssi`, so results do not depend on how often a caller asks `fix`; `fix()` changes no state
//!   that later reports see (except the first position guess before any internal fix).
//! * `GammaMode::Adaptive`: per link, a window of `(y, d_ref)` over `window_s`, `d_ref` the true
//!   distance from the GPS position while it is fresh (≤ [`GPS_MAX_AGE_S`]); γ refitted by
//!   `estimation::gamma::fit_gamma` on each report, the previous γ kept when the window is not
//!   identifiable. **Without truth the per-link γ is kept, not refitted**: distances from our own fix
//!   do not identify it. Counting: one fix gives `L` ranges (+1 altitude) for 3 coordinates plus `L`
//!   per-link exponents — never enough; fitting anyway lets each link's γ follow the fix that its
//!   own range produced (measured: on the 4-node test flight of `range_tests.rs`, refitting from
//!   redundant fixes after a 20 s GPS period let γ wander 2.5–3.1 around the true 2.8 and the
//!   position error ramp to 11 m in 20 s, against < 1 m with γ kept).
//! * `on_gps`: every heard EKF link gets the true distance as a linear update (σ = [`GPS_SIGMA_M`]).
//! * A numerical failure of a link filter re-initialises that link from the report (counted in
//!   [`RangeUav::numerical_resets`]); a failed fix is a [`NoFix`] reason, never a position.

use nalgebra::Vector3;

use super::link_filter::{Aid, LinkSettings, RangeFilter, new_link_filter};
use super::method::RangeMethod;
use super::{EngineConfig, Fix, GammaMode, NoFix, NodeIx, NodeTable, RangeEstimate, UavFilter, UavIx};
use crate::estimation::NumError;
use crate::estimation::channel::Channel;
use crate::estimation::gamma::{GammaOptions, fit_gamma};
use crate::estimation::ls::{Ring, WINDOW_CAPACITY};
use crate::estimation::multilat::{self, AltConstraint, MAX_LINKS, MultilatOptions, RangeObs};
use crate::estimation::params::NoiseParams;
use crate::estimation::range_ekf::{BiasModel, FadeGate, RangeEkfColored, RangeParam};

/// σ of the barometric altitude constraint (m): a barometer's offset after take-off is a metre or two.
pub const ALT_SIGMA_M: f64 = 2.0;
/// σ of a trusted GPS range (m).
pub const GPS_SIGMA_M: f64 = 1.0;
/// An IMU velocity older than this (s) is not used for ψ.
pub const IMU_MAX_AGE_S: f64 = 1.0;
/// A GPS position older than this (s) is not a reference distance for adaptive γ.
pub const GPS_MAX_AGE_S: f64 = 0.5;
/// An internal fix older than this (s) is not used for the line of sight or adaptive γ.
pub const NAV_MAX_AGE_S: f64 = 2.0;
/// Refresh period of the internal fix (s).
pub const NAV_REFRESH_S: f64 = 0.1;
/// Range random-walk intensity (m²/s) left when ψ predicts the motion and the bias state b takes
/// the IMU's slow velocity error (white IMU noise and what b does not follow are left).
pub const IMU_Q_D: f64 = 0.3;
/// Initial σ of the projected IMU velocity bias b of a link (m/s).
pub const IMU_BIAS_SIGMA0_MPS: f64 = 0.05;
/// Random-walk intensity of b (m²/s³).
pub const IMU_BIAS_Q: f64 = 1e-5;
/// The line-of-sight fix's σ is taken this many times its √trace(cov) for ψ's variance.
pub const LOS_SIGMA_SCALE: f64 = 4.0;
// Tuning of the four constants above (and of the line-of-sight source) on `simulate --preset
// paper` seeds 6–8 only, `evaluate --sigma-v-db 3.49 --sigma-phi-db 2.25 --tau-s 20.11`, mean
// (range p80, position p80) of ekf-colored-imu: previous design (no b, line of sight from the
// aided fix, q_d 1) 6.12 / 9.40 m; unaided line of sight, no b, σ×2, q_d 1: 6.29 / 8.15 m; σ×4:
// 5.89 / 7.83 m; σ×8: 6.83 / 9.47 m; with b (σ_b0, q_b) = (0.05, 1e-5), σ×4: q_d 0.3 5.67 / 7.86 m,
// q_d 1 5.86 / 8.11 m; (0.1, 1e-4): 5.98 / 8.70 m; (0.1, 4e-4): 6.65 / 9.53 m. Larger b priors
// lose on these seeds: the per-link projected bias turns with the line of sight, and a loose b
// soaks up range error that φ and the RSS cannot tell apart from it. Seeds 1–5 are held out.

struct Link {
    heard: bool,
    t_last: f64,
    filter: Box<dyn RangeFilter>,
    /// Current γ (adaptive), `None` until first fitted: the node's γ is used.
    gamma: Option<f64>,
    gwin: Ring<(f64, f64, f64), WINDOW_CAPACITY>,
    est: (f64, f64),
    /// `ekf-colored-imu`: the unaided coloured filter of the link, whose fix gives ψ's line of
    /// sight (module doc).
    los: Option<RangeEkfColored>,
}

#[derive(Debug, Clone, Copy)]
struct Nav {
    t: f64,
    pos: Vector3<f64>,
    /// √trace of the fix covariance (m).
    sigma: f64,
}

/// The per-UAV filter of every range method.
pub struct RangeUav {
    uav: UavIx,
    method: RangeMethod,
    gamma_mode: GammaMode,
    noise: NoiseParams,
    settings: LinkSettings,
    window_s: f64,
    link_timeout_s: f64,
    min_links: usize,
    links: Vec<Link>,
    vel: Option<(f64, Vector3<f64>)>,
    alt: Option<(f64, f64)>,
    gps: Option<(f64, Vector3<f64>)>,
    nav: Option<Nav>,
    last_pos: Option<Vector3<f64>>,
    gate: FadeGate,
    gamma_opt: GammaOptions,
    ml_opt: MultilatOptions,
    resets: u64,
}

impl RangeUav {
    pub fn new(config: &EngineConfig, uav: UavIx, method: RangeMethod) -> Self {
        let noise = config.noise;
        Self {
            uav,
            method,
            gamma_mode: config.gamma,
            noise,
            settings: LinkSettings {
                window_s: config.window_s,
                noise,
                noise_imu: NoiseParams { q_d: noise.q_d.min(IMU_Q_D), ..noise },
                bias: BiasModel { sigma0_mps: IMU_BIAS_SIGMA0_MPS, q_b: IMU_BIAS_Q },
            },
            window_s: config.window_s,
            link_timeout_s: config.link_timeout_s,
            min_links: config.min_links.max(1),
            links: Vec::new(),
            vel: None,
            alt: None,
            gps: None,
            nav: None,
            last_pos: None,
            gate: FadeGate::default(),
            gamma_opt: GammaOptions::default(),
            ml_opt: MultilatOptions::default(),
            resets: 0,
        }
    }

    /// How many times a link filter failed numerically and was re-initialised.
    pub fn numerical_resets(&self) -> u64 {
        self.resets
    }

    fn link_mut(&mut self, node: NodeIx) -> &mut Link {
        let i = node as usize;
        while i >= self.links.len() {
            let filter = new_link_filter(self.method, &self.settings);
            let los = (self.method == RangeMethod::EkfColoredImu)
                .then(|| RangeEkfColored::new(&self.noise, RangeParam::Distance));
            self.links.push(Link {
                heard: false,
                t_last: 0.0,
                filter,
                gamma: None,
                gwin: Ring::default(),
                est: (0.0, 0.0),
                los,
            });
        }
        &mut self.links[i]
    }

    /// The UAV position used for the line of sight at `t`, with its σ (m).
    fn position_at(&self, t: f64) -> Option<(Vector3<f64>, f64)> {
        if let Some((tg, p)) = self.gps
            && (t - tg).abs() <= GPS_MAX_AGE_S
        {
            return Some((p, GPS_SIGMA_M));
        }
        let nav = self.nav.filter(|n| (t - n.t).abs() <= NAV_MAX_AGE_S)?;
        match self.vel.filter(|(tv, _)| (t - tv).abs() <= IMU_MAX_AGE_S) {
            Some((_, v)) => Some((nav.pos + v * (t - nav.t), nav.sigma)),
            None => Some((nav.pos, nav.sigma)),
        }
    }

    fn refresh_nav(&mut self, nodes: &NodeTable, t: f64) {
        if self.nav.is_some_and(|n| t - n.t < NAV_REFRESH_S) {
            return;
        }
        if let Ok((fix, _)) = self.solve(nodes, t, true) {
            self.nav = Some(Nav { t, pos: fix.pos, sigma: fix.cov.trace().max(0.0).sqrt() });
            self.last_pos = Some(fix.pos);
        }
    }

    /// Reference distance of a link for adaptive γ: the true one while GPS is fresh, else none
    /// (module doc: a fix's distances do not identify a per-link γ).
    fn reference_distance(&self, node_pos: Vector3<f64>, t: f64) -> Option<f64> {
        let (tg, p) = self.gps?;
        ((t - tg).abs() <= GPS_MAX_AGE_S).then(|| (p - node_pos).norm())
    }

    /// Multilateration at `t`; also returns the number of constraints used.
    fn solve(&self, nodes: &NodeTable, t: f64, los: bool) -> Result<(Fix, usize), NoFix> {
        let mut obs = [RangeObs::default(); MAX_LINKS];
        let mut n = 0usize;
        let mut fresh = 0usize;
        for (i, l) in self.links.iter().enumerate() {
            if !l.heard || t - l.t_last > self.link_timeout_s {
                continue;
            }
            let Some(node) = nodes.position_at(i as NodeIx, l.t_last) else { continue };
            let (d, sigma) = match l.los.as_ref().filter(|_| los) {
                Some(f) => (f.range().0, f.variance_at(t).sqrt()),
                None => l.filter.at(t, l.est),
            };
            fresh += 1;
            let o = RangeObs { node, d, sigma };
            if n < MAX_LINKS {
                obs[n] = o;
                n += 1;
            } else if let Some(worst) = (0..n).max_by(|&a, &b| obs[a].sigma.total_cmp(&obs[b].sigma))
                && obs[worst].sigma > sigma
            {
                obs[worst] = o;
            }
        }
        if fresh < self.min_links {
            return Err(NoFix::TooFewLinks { have: fresh, need: self.min_links });
        }
        let obs = &mut obs[..n];
        if self.method == RangeMethod::Baseline {
            let rms = (obs.iter().map(|o| o.sigma * o.sigma).sum::<f64>() / n as f64).sqrt();
            obs.iter_mut().for_each(|o| o.sigma = rms);
        }
        let alt = self
            .alt
            .filter(|(ta, _)| (t - ta).abs() <= self.link_timeout_s)
            .map(|(_, a)| AltConstraint { alt: a, sigma: ALT_SIGMA_M });
        let guess = self.nav.map(|n| n.pos).or(self.last_pos);
        let sol = multilat::solve(obs, alt, guess, &self.ml_opt).map_err(|e| match e {
            NumError::Singular(_) => NoFix::SingularGeometry,
            NumError::NotConverged(_) => NoFix::NotConverged,
            NumError::TooFew { have, need } => NoFix::TooFewLinks { have, need },
            other => NoFix::Numerical(other.to_string()),
        })?;
        let fix = Fix {
            t,
            uav: self.uav,
            pos: sol.pos,
            cov: sol.cov,
            links: n as u32,
            gdop: sol.gdop,
            method: self.method.kind(),
            velocity: None,
        };
        Ok((fix, n + usize::from(alt.is_some())))
    }

    /// ψ of `ekf-colored-imu` for a link to `node_pos` over `dt`, and its variance from the
    /// line-of-sight uncertainty: `(|v⊥|·σ_pos/|los|·Δ)²`, σ_pos the fix's √trace(cov) (capped at
    /// the range: an angle error of at most a radian). `(0, 0)` without velocity or position.
    fn control_input(&self, node_pos: Option<Vector3<f64>>, t: f64, dt: f64) -> (f64, f64) {
        if self.method != RangeMethod::EkfColoredImu {
            return (0.0, 0.0);
        }
        let Some((_, v)) = self.vel.filter(|(tv, _)| (t - tv).abs() <= IMU_MAX_AGE_S) else { return (0.0, 0.0) };
        let (Some((p, sigma_pos)), Some(r)) = (self.position_at(t), node_pos) else { return (0.0, 0.0) };
        let los = p - r;
        let norm = los.norm();
        if norm < 1e-6 {
            return (0.0, 0.0);
        }
        let u = los / norm;
        let radial = v.dot(&u);
        let v_perp = (v - u * radial).norm();
        let angle = (LOS_SIGMA_SCALE * sigma_pos / norm).min(1.0);
        (radial * dt, (v_perp * angle * dt).powi(2))
    }

    fn adapt_gamma(&mut self, node: NodeIx, ch: &Channel, node_pos: Option<Vector3<f64>>, t: f64, y: f64) {
        let d_ref = node_pos.and_then(|r| self.reference_distance(r, t));
        let window_s = self.window_s;
        let opt = self.gamma_opt;
        let l = self.link_mut(node);
        if let Some(d) = d_ref {
            l.gwin.drop_while(|&(tk, _, _)| tk <= t - window_s);
            l.gwin.push((t, y, d));
        }
        let g0 = l.gamma.unwrap_or(ch.gamma);
        if let Ok(fit) = fit_gamma(l.gwin.iter().map(|&(_, y, d)| (y, d)), ch.p0_dbm, g0, &opt) {
            l.gamma = Some(fit.gamma);
        }
    }
}

impl UavFilter for RangeUav {
    fn on_rssi(&mut self, nodes: &NodeTable, t: f64, node: NodeIx, rssi_dbm: f64) -> Option<RangeEstimate> {
        let mut ch = nodes.get(node)?.channel;
        let node_pos = nodes.position_at(node, t);
        if self.method == RangeMethod::EkfColoredImu {
            self.refresh_nav(nodes, t);
        }
        if self.gamma_mode == GammaMode::Adaptive {
            self.adapt_gamma(node, &ch, node_pos, t, rssi_dbm);
        }
        let l = self.link_mut(node);
        if let Some(g) = l.gamma {
            ch.gamma = g;
        }
        let dt = if l.heard { (t - l.t_last).max(0.0) } else { 0.0 };
        let (psi, psi_var) = self.control_input(node_pos, t, dt);
        let (noise, gate) = (self.noise, self.gate);
        let l = self.link_mut(node);
        let result = l.filter.report(t, rssi_dbm, &ch, Aid { psi, psi_var, gate: Some(gate) }, &noise);
        let (d, sigma) = match result {
            Ok(e) => e,
            Err(NumError::NonFinite("RSS sample")) => return None,
            Err(_) => {
                // Re-initialise the link from this report.
                let mut fresh = new_link_filter(self.method, &self.settings);
                let e = fresh.report(t, rssi_dbm, &ch, Aid { psi: 0.0, psi_var: 0.0, gate: None }, &noise);
                self.resets += 1;
                let l = self.link_mut(node);
                l.filter = fresh;
                e.ok()?
            }
        };
        let l = self.link_mut(node);
        if let Some(f) = &mut l.los
            && f.step(t, rssi_dbm, &ch, 0.0, Some(gate)).is_err()
        {
            *f = RangeEkfColored::new(&noise, RangeParam::Distance);
            f.init(t, rssi_dbm, &ch);
            self.resets += 1;
        }
        let l = self.link_mut(node);
        l.heard = true;
        l.t_last = l.t_last.max(t);
        l.est = (d, sigma);
        Some(RangeEstimate { t, uav: self.uav, node, d_m: d, sigma_m: sigma })
    }

    fn on_imu(&mut self, _nodes: &NodeTable, t: f64, vel: Vector3<f64>, alt: Option<f64>) {
        if vel.iter().all(|v| v.is_finite()) {
            self.vel = Some((t, vel));
        }
        if let Some(a) = alt.filter(|a| a.is_finite()) {
            self.alt = Some((t, a));
        }
    }

    fn on_gps(&mut self, nodes: &NodeTable, t: f64, pos: Vector3<f64>) {
        if !pos.iter().all(|v| v.is_finite()) {
            return;
        }
        self.gps = Some((t, pos));
        self.nav = Some(Nav { t, pos, sigma: GPS_SIGMA_M });
        self.last_pos = Some(pos);
        let var = GPS_SIGMA_M * GPS_SIGMA_M;
        for (i, l) in self.links.iter_mut().enumerate() {
            if !l.heard {
                continue;
            }
            let Some(r) = nodes.position_at(i as NodeIx, t) else { continue };
            let d = (pos - r).norm();
            if let Some(f) = &mut l.los
                && f.set_distance(t, d, var).is_err()
            {
                self.resets += 1;
            }
            if let Some((outcome, est)) = l.filter.set_distance(t, d, var) {
                if outcome.is_err() {
                    self.resets += 1;
                }
                l.est = est;
            }
        }
    }

    fn fix(&mut self, nodes: &NodeTable, t: f64) -> Result<Fix, NoFix> {
        let (fix, _) = self.solve(nodes, t, false)?;
        // The IMU method's internal fix must not depend on when callers ask: leave its guess alone.
        if self.nav.is_none() && self.method != RangeMethod::EkfColoredImu {
            self.last_pos = Some(fix.pos);
        }
        Ok(fix)
    }
}

#[cfg(test)]
#[path = "range_tests.rs"]
mod tests;
