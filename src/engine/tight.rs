//! The `tight` method's adapter: owns one [`TightModes`] filter per UAV, assigns link-bias slots to
//! nodes, initialises the filter from the first reports, applies the silence rule and answers
//! fixes (propagated to the requested time without touching the state). The math is in
//! `crate::estimation::tight` (docs/METHOD.md eq. 4–5, 8–11 in one position filter).
//!
//! Slots: a node gets a bias slot on first sight. When more than [`MAX_LINKS`] nodes are heard,
//! the slot unheard for longest is recycled: its bias restarts at zero with the stationary
//! variance (so a UAV hearing more than `MAX_LINKS` nodes keeps the most recent ones).

use nalgebra::{Matrix3, Vector3};

use super::{ChannelObs, EngineConfig, Fix, MethodKind, NoFix, NodeIx, NodeTable, RangeEstimate, UavFilter, UavIx};
use crate::estimation::channel::{Channel, LN10};
use crate::estimation::channel_est::correlated_variance;
use crate::estimation::params::NoiseParams;
use crate::estimation::tight::{
    CONSIDER_MIN_GAMMA_SIGMA, CONSIDER_MIN_P0_SIGMA_DB, Gate, InitLink, InnovationStats, MAX_LINKS, TightHypotheses,
    TightModes, TightParams, multilaterate,
};

/// GDOP reported when the fresh links do not span 3-D (`Fix::gdop` is never infinite).
pub(crate) const GDOP_CAP: f64 = 1e6;

/// The height anchor (`TightParams::height_anchor_sigma_m`) is applied only while the mean
/// squared vertical line-of-sight component is below this (elevation angles under ~13°): the target
/// is in the nodes' layer and the reports say almost nothing about its height. A UAV above the
/// nodes sees them at larger elevations and keeps its height from the reports alone.
pub(crate) const VERTICAL_SHARE_WEAK: f64 = 0.05;

/// Height above the ground (m) from which a node's plane can cut the initial position in two
/// hypotheses (see `TightUav::fold_node`): twice a ground node's height in the simulator and the
/// real traces (≤ 3 m), well under a relay UAV's.
pub(crate) const FOLD_MIN_HEIGHT_M: f64 = 6.0;

#[derive(Debug, Clone, Copy)]
struct Slot {
    node: Option<NodeIx>,
    last_t: f64,
    /// Initialisation accumulator: sum of RSS and count since the window began.
    sum: f64,
    n: u32,
    /// The node channel estimate the link's bias was last relative to (see `on_rssi`).
    used: Option<Channel>,
    /// Running mean of the interval between the link's reports (s); 0 before the second report.
    interval_s: f64,
}

const BLANK_LINK: InitLink =
    InitLink { node: Vector3::new(0.0, 0.0, 0.0), channel: Channel::new(0.0, 2.0), rssi_dbm: 0.0, sigma_db: 1.0 };

const EMPTY: Slot = Slot { node: None, last_t: f64::NEG_INFINITY, sum: 0.0, n: 0, used: None, interval_s: 0.0 };

/// A GPS position at most this old (s) makes a report a calibration report (its distance is
/// known to the GPS's accuracy).
pub(crate) const GPS_CALIBRATION_AGE_S: f64 = 1.0;

pub(crate) struct TightUav {
    uav: UavIx,
    params: TightParams,
    noise: NoiseParams,
    link_timeout_s: f64,
    min_links: usize,
    filter: Option<Box<TightHypotheses>>,
    /// Whether an inertial velocity has been seen: from then on the filter has one motion model.
    imu_seen: bool,
    slots: [Slot; MAX_LINKS],
    /// Start of the initialisation window.
    window_start: Option<f64>,
    /// Time of the last RSSI report or GPS position.
    last_obs_t: f64,
    /// Last barometric altitude (t, alt).
    baro: Option<(f64, f64)>,
    /// Why the last filter was dropped, until a new one is initialised.
    failure: Option<String>,
    /// Time of the last consistency check, and how many of them widened the covariance.
    last_check_t: f64,
    inflations: u64,
    /// Height the anchor holds (the last GPS fix's, else the last initialisation's) and time of
    /// the last height anchor.
    anchor_z: Option<f64>,
    last_anchor_t: f64,
    /// Whether `anchor_z` is a GPS fix's (trusted) rather than the initialisation's.
    anchor_from_gps: bool,
    /// Time of the last GPS position.
    last_gps_t: f64,
    /// The node whose plane the two position hypotheses keep to either side of, while both run.
    fold: Option<NodeIx>,
    /// Evidence about a node's channel from the last report, for the engine to apply.
    pending: Option<ChannelObs>,
    /// The site epoch (`NodeTable::site_epoch`) at which the covariances between the links'
    /// channel errors were last set; `None` after a slot changed node or the filter restarted.
    cross_epoch: Option<u64>,
    /// Whiteness check of the innovations of the filters already dropped (the live one keeps
    /// its own).
    innovations_done: InnovationStats,
}

impl TightUav {
    pub(crate) fn new(config: &EngineConfig, uav: UavIx) -> Self {
        Self {
            uav,
            params: config.tight,
            noise: config.noise,
            link_timeout_s: config.link_timeout_s,
            min_links: config.min_links.max(1),
            filter: None,
            imu_seen: false,
            slots: [EMPTY; MAX_LINKS],
            window_start: None,
            last_obs_t: f64::NEG_INFINITY,
            baro: None,
            failure: None,
            last_check_t: f64::NEG_INFINITY,
            inflations: 0,
            anchor_z: None,
            last_anchor_t: f64::NEG_INFINITY,
            anchor_from_gps: false,
            last_gps_t: f64::NEG_INFINITY,
            fold: None,
            pending: None,
            cross_epoch: None,
            innovations_done: InnovationStats::default(),
        }
    }

    /// The mean RSS per link since the last check/initialisation, as multilateration input.
    fn window_links(&self, nodes: &NodeTable, t: f64, buf: &mut [InitLink; MAX_LINKS]) -> usize {
        let mut m = 0;
        for s in &self.slots {
            let (Some(node), true) = (s.node, s.n > 0) else { continue };
            let (Some(pos), Some(entry)) = (nodes.position_at(node, t), nodes.get(node)) else { continue };
            let channel = entry.estimate.channel();
            let rssi_dbm = s.sum / s.n as f64;
            let sigma_db = (self.noise.sigma_v_db.powi(2) / s.n as f64
                + self.noise.sigma_phi_db.powi(2)
                + 1.0 / 12.0
                + entry.estimate.rssi_variance(channel.distance(rssi_dbm)))
            .sqrt();
            buf[m] = InitLink { node: pos, channel, rssi_dbm, sigma_db };
            m += 1;
        }
        m
    }

    fn clear_window(&mut self) {
        for s in &mut self.slots {
            s.sum = 0.0;
            s.n = 0;
        }
    }

    /// The consistency check of `TightParams::consistency_check_s`.
    fn check_consistency(&mut self, nodes: &NodeTable, t: f64) {
        let mut buf = [BLANK_LINK; MAX_LINKS];
        let m = self.window_links(nodes, t, &mut buf);
        self.clear_window();
        self.last_check_t = t;
        let baro = self.fresh_baro(t);
        if m < self.min_links.max(if baro.is_some() { 3 } else { 4 }) {
            return;
        }
        let alt =
            baro.map(|a| (a, (self.params.baro_sigma_m.powi(2) + self.params.baro_offset_sigma_m.powi(2)).sqrt()));
        let Some(f) = self.filter.as_mut() else { return };
        let Ok(sol) = multilaterate(&buf[..m], alt, 300.0, self.params.min_distance_m, self.params.ground_z_m) else {
            return;
        };
        let (p, c) = f.position_at(t);
        let d = p - sol.pos;
        let Some(inv) = (c + sol.cov).try_inverse() else { return };
        let m2 = (d.transpose() * inv * d)[0];
        if m2.is_finite() && m2 > self.params.consistency_chi2 {
            self.inflations += 1;
            if let Err(e) = f.inflate(&(d * d.transpose()), self.params.init_vel_sigma_mps.powi(2)) {
                self.drop_filter(Some(e.to_string()));
            }
        }
    }

    /// White RSS variance per report: σv² plus integer-dBm quantisation (1/12 dB²).
    fn r_db2(&self) -> f64 {
        self.noise.sigma_v_db.powi(2) + 1.0 / 12.0
    }

    /// The slot of `node`, assigning (or recycling the longest-unheard) one on first sight.
    fn slot_for(&mut self, node: NodeIx) -> usize {
        if let Some(i) = self.slots.iter().position(|s| s.node == Some(node)) {
            return i;
        }
        let i = match self.slots.iter().position(|s| s.node.is_none()) {
            Some(i) => i,
            None => {
                let mut oldest = 0;
                for (i, s) in self.slots.iter().enumerate() {
                    if s.last_t < self.slots[oldest].last_t {
                        oldest = i;
                    }
                }
                if let Some(f) = self.filter.as_mut() {
                    f.reset_link(oldest);
                }
                oldest
            }
        };
        self.slots[i] = Slot { node: Some(node), ..EMPTY };
        self.cross_epoch = None;
        i
    }

    fn drop_filter(&mut self, why: Option<String>) {
        if let Some(f) = self.filter.take() {
            self.innovations_done.merge(f.innovations());
        }
        self.window_start = None;
        for s in &mut self.slots {
            s.sum = 0.0;
            s.n = 0;
            s.used = None;
        }
        self.cross_epoch = None;
        if why.is_some() {
            self.failure = why;
        }
    }

    fn fresh_baro(&self, t: f64) -> Option<f64> {
        self.baro.filter(|(tb, _)| t - tb <= self.params.silence_s).map(|(_, a)| a)
    }

    /// Initialise from the accumulated window when it is long enough and has enough links.
    fn try_init(&mut self, nodes: &NodeTable, t: f64) {
        let Some(start) = self.window_start else { return };
        let mut buf = [BLANK_LINK; MAX_LINKS];
        let m = self.window_links(nodes, t, &mut buf);
        if m < self.min_links || t - start < self.params.init_window_s {
            // A window that has run far too long without enough links starts over.
            if t - start > 2.0 * self.params.init_window_s + self.link_timeout_s {
                self.drop_filter(None);
            }
            return;
        }
        let baro = self.fresh_baro(t);
        let alt =
            baro.map(|a| (a, (self.params.baro_sigma_m.powi(2) + self.params.baro_offset_sigma_m.powi(2)).sqrt()));
        // Weak prior: anywhere within a few hundred metres of the nodes.
        let prior = 300.0;
        match multilaterate(&buf[..m], alt, prior, self.params.min_distance_m, self.params.ground_z_m) {
            Ok(sol) => {
                let floor = self.params.init_pos_sigma_floor_m.powi(2);
                let mut cov = sol.cov * 2.0;
                for i in 0..3 {
                    cov[(i, i)] = cov[(i, i)].max(floor);
                }
                let mut bank = TightModes::new(t, sol.pos, cov, self.params, self.noise, self.imu_seen);
                if let Some(a) = baro
                    && let Err(e) = bank.update_altitude(a)
                {
                    self.drop_filter(Some(e.to_string()));
                    return;
                }
                let f = TightHypotheses::single(bank);
                self.filter = Some(Box::new(f));
                self.failure = None;
                self.clear_window();
                self.last_check_t = t;
                self.anchor_z = Some(sol.pos.z);
                self.anchor_from_gps = false;
                self.last_anchor_t = t;
                self.try_split(nodes, t);
            }
            Err(e) => self.drop_filter(Some(format!("initialisation: {e}"))),
        }
    }

    /// Cut the new filter in two hypotheses at the plane of the fold node ([`Self::fold_node`]),
    /// if there is one (`TightParams::rival_max_odds`). At the initialisation only: tried once a
    /// second after it as well, a split late in a flight was decided the wrong way by reports
    /// that looked decisive (README "The fold of a high node").
    fn try_split(&mut self, nodes: &NodeTable, t: f64) {
        let Some(k) = self.params.rival_max_odds else { return };
        let Some(f) = self.filter.as_ref().filter(|f| !f.has_rival()) else { return };
        let Some((node, plane)) = self.fold_node(nodes, t, &f.position(), &f.position_cov()) else { return };
        let ground = self.params.ground_z_m.unwrap_or(f64::NEG_INFINITY);
        let Some(f) = self.filter.as_mut() else { return };
        match f.split(plane, ground, k) {
            Ok(Some(main_z)) => {
                self.fold = Some(node);
                // The height anchor holds each hypothesis on its own side.
                if !self.anchor_from_gps {
                    self.anchor_z = Some(main_z);
                }
            }
            Ok(None) => {}
            Err(e) => self.drop_filter(Some(e.to_string())),
        }
    }

    /// The node whose horizontal plane cuts the position `N(pos, cov)` in two (`TightHypotheses`,
    /// docs/METHOD.md "Two places at once"), with that plane's height: a fresh node at least
    /// [`FOLD_MIN_HEIGHT_M`] above the ground (the ground constraint already removes the mirror
    /// under nodes on the ground) whose height is within 2 σ of the position's, the nearest
    /// such. `None` without one.
    fn fold_node(&self, nodes: &NodeTable, t: f64, pos: &Vector3<f64>, cov: &Matrix3<f64>) -> Option<(NodeIx, f64)> {
        let sz = cov[(2, 2)].max(0.0).sqrt();
        let ground = self.params.ground_z_m.unwrap_or(f64::NEG_INFINITY);
        self.slots
            .iter()
            .filter(|s| self.is_fresh(s, t))
            .filter_map(|s| {
                let node = s.node?;
                let p = nodes.position_at(node, t)?;
                (p.z - ground >= FOLD_MIN_HEIGHT_M && (p.z - pos.z).abs() < 2.0 * sz)
                    .then(|| (node, p, (p - pos).norm()))
            })
            .min_by(|a, b| a.2.total_cmp(&b.2))
            .map(|(node, p, _)| (node, p.z))
    }

    /// Keep the two hypotheses on their sides of the fold node's plane at `t`.
    fn keep_sides(&mut self, nodes: &NodeTable, t: f64) {
        let Some(f) = self.filter.as_mut() else { return };
        if !f.has_rival() {
            self.fold = None;
            return;
        }
        let Some(plane) = self.fold.and_then(|n| nodes.position_at(n, t)).map(|p| p.z) else { return };
        if let Err(e) = f.keep_sides(plane) {
            self.drop_filter(Some(e.to_string()));
        }
    }

    /// When the rival hypothesis has won, the height anchor holds its height at the split
    /// (unless a GPS fix gave the anchor its height).
    fn follow_swap(&mut self) {
        if let Some(f) = self.filter.as_mut()
            && let Some(anchor_z) = f.take_swap()
            && !self.anchor_from_gps
        {
            self.anchor_z = Some(anchor_z);
        }
    }

    /// Mean squared vertical component of the unit lines of sight of the fresh links (1 when
    /// every node is straight below or above, 0 when all are in the target's horizontal plane):
    /// how much the RSS reports say about the height, to first order.
    fn vertical_share(&self, nodes: &NodeTable, t: f64, pos: Vector3<f64>) -> f64 {
        let (mut sum, mut n) = (0.0, 0u32);
        for u in self.fresh_lines_of_sight(nodes, t, pos) {
            sum += u.z * u.z;
            n += 1;
        }
        if n == 0 { 1.0 } else { sum / f64::from(n) }
    }

    /// Whether the height anchor applies now: the reports say almost nothing about the height
    /// ([`VERTICAL_SHARE_WEAK`]). Judged at the filter's position; for a GPS-given anchor height
    /// `z_ref`, at that height instead. A filter whose height has drifted out of the nodes' layer
    /// sees the nodes at steep angles and would take itself for well observed — the very drift
    /// the anchor is there to stop (measured, README "Honest uncertainty": online danis-straight-01
    /// drifted 4–6 m up with σz 1.5 m and the anchor off). A trusted height well above the nodes
    /// still turns the anchor off.
    fn anchor_geometry_weak(&self, nodes: &NodeTable, t: f64, z_ref: f64) -> bool {
        let Some(f) = self.filter.as_ref() else { return false };
        let mut pos = f.position();
        if self.anchor_from_gps {
            pos.z = z_ref;
        }
        self.vertical_share(nodes, t, pos) < VERTICAL_SHARE_WEAK
    }

    /// σ (m) of the range one report of the nearest fresh link resolves at the filter's position,
    /// `d·ln10·√(σv² + σφ²)/(10γ)`: the height anchor never holds the height tighter than that
    /// (`TightParams::height_anchor_sigma_m`). A UAV 100 m from its nodes is resolved to tens of
    /// metres, and a 3 m pull to a height it had earlier would claim knowledge nobody has.
    fn nearest_range_sigma(&self, nodes: &NodeTable, t: f64) -> Option<f64> {
        let pos = self.filter.as_ref()?.position();
        let rss_sigma = (self.noise.sigma_v_db.powi(2) + self.noise.sigma_phi_db.powi(2)).sqrt();
        self.slots
            .iter()
            .filter(|s| self.is_fresh(s, t))
            .filter_map(|s| {
                let node = s.node?;
                let d = (pos - nodes.position_at(node, t)?).norm().max(self.params.min_distance_m);
                let gamma = nodes.get(node)?.estimate.channel().gamma;
                (gamma > 0.0).then(|| d * LN10 * rss_sigma / (10.0 * gamma))
            })
            .min_by(f64::total_cmp)
    }

    /// Whether slot `s`'s last report is at most `link_timeout_s` old at `t` (and not after `t`).
    fn is_fresh(&self, s: &Slot, t: f64) -> bool {
        t - s.last_t <= self.link_timeout_s && s.last_t <= t
    }

    fn fresh_links(&self, t: f64) -> usize {
        self.slots.iter().filter(|s| s.node.is_some() && self.is_fresh(s, t)).count()
    }

    /// Unit lines of sight from each fresh link's node (at time `t`) to `pos`.
    fn fresh_lines_of_sight<'a>(
        &'a self,
        nodes: &'a NodeTable,
        t: f64,
        pos: Vector3<f64>,
    ) -> impl Iterator<Item = Vector3<f64>> + 'a {
        self.slots.iter().filter(move |s| self.is_fresh(s, t)).filter_map(move |s| {
            let d = pos - nodes.position_at(s.node?, t)?;
            let len = d.norm();
            (len > 1e-9).then(|| d / len)
        })
    }

    /// GDOP of the fresh links' lines of sight (plus the vertical when a baro is fresh).
    fn gdop(&self, nodes: &NodeTable, t: f64, pos: &Vector3<f64>) -> f64 {
        let mut g = Matrix3::zeros();
        for u in self.fresh_lines_of_sight(nodes, t, *pos) {
            g += u * u.transpose();
        }
        if self.fresh_baro(t).is_some() {
            g[(2, 2)] += 1.0;
        }
        match g.try_inverse() {
            Some(inv) if inv.trace().is_finite() && inv.trace() >= 0.0 => inv.trace().sqrt().min(GDOP_CAP),
            _ => GDOP_CAP,
        }
    }
}

impl UavFilter for TightUav {
    fn on_rssi(&mut self, nodes: &NodeTable, t: f64, node: NodeIx, rssi_dbm: f64) -> Option<RangeEstimate> {
        // Non-finite values are rejected by trace/API validation before they reach the engine.
        if !(t.is_finite() && rssi_dbm.is_finite()) {
            return None;
        }
        let (pos, entry) = (nodes.position_at(node, t)?, nodes.get(node)?);
        if t - self.last_obs_t > self.params.silence_s && self.filter.is_some() {
            self.drop_filter(None);
        }
        let slot = self.slot_for(node);
        let dt = t - self.slots[slot].last_t;
        if dt.is_finite() && dt > 0.0 {
            let iv = &mut self.slots[slot].interval_s;
            *iv = if *iv > 0.0 { 0.9 * *iv + 0.1 * dt.min(5.0) } else { dt.min(5.0) };
        }
        self.slots[slot].last_t = t;
        self.last_obs_t = self.last_obs_t.max(t);
        if self.filter.is_none() {
            self.window_start.get_or_insert(t);
            self.slots[slot].sum += rssi_dbm;
            self.slots[slot].n += 1;
            self.try_init(nodes, t);
            let f = self.filter.as_ref()?;
            let (d, sigma) = f.implied_range(&pos);
            return Some(RangeEstimate { t, uav: self.uav, node, d_m: d, sigma_m: sigma });
        }
        let r = self.r_db2();
        let est = entry.estimate;
        let ch = est.channel();
        let track_after_gps = self.params.self_calibrate_after_gps;
        let calibrating =
            self.params.self_calibrate && (t - self.last_gps_t <= GPS_CALIBRATION_AGE_S || track_after_gps);
        let (phi2, tau) = (self.noise.sigma_phi_db.powi(2), self.noise.tau_s);
        let s = self.slots[slot];
        let f = self.filter.as_mut()?;
        if let Err(e) = f.predict(t) {
            self.drop_filter(Some(e.to_string()));
            return None;
        }
        // The link's view of the node's channel: its bias is kept relative to the current
        // estimate, and the estimate's uncertainty is carried as bias variance.
        let prior_pos = f.position();
        let diff = prior_pos - pos;
        let d = diff.norm().max(self.params.min_distance_m);
        let fresh_slot = s.used.is_none();
        let lg = d.log10();
        if let Some(old) = s.used
            && old != ch
        {
            f.channel_moved(slot, &old, &ch, lg);
        }
        let drift = 10.0 * self.params.gamma_drift_sigma * lg.max(0.0);
        let consider = self.params.channel_consider
            && (f.is_consider_slot(slot)
                || est.p0_sigma() > CONSIDER_MIN_P0_SIGMA_DB
                || est.gamma_sigma() > CONSIDER_MIN_GAMMA_SIGMA);
        if consider {
            // The channel's uncertainty is carried by the consider parameters, not the bias.
            f.set_link_extra_variance(slot, drift * drift, fresh_slot);
            f.set_link_channel_cov(slot, &est.cov);
            // Nodes of one site share its error: the consider links' errors correlate. Re-read
            // when the site's estimates are refreshed, and when this slot is new to it.
            let epoch = nodes.site_epoch();
            if entry.pooled.is_some() && self.cross_epoch != Some(epoch) {
                let mut blocks = Vec::new();
                for (i, si) in self.slots.iter().enumerate() {
                    let Some(ni) = si.node.filter(|_| f.is_consider_slot(i)) else { continue };
                    for (j, sj) in self.slots.iter().enumerate().skip(i + 1) {
                        if let Some(nj) = sj.node.filter(|_| f.is_consider_slot(j))
                            && let Some(c) = nodes.channel_cross(ni, nj)
                        {
                            blocks.push((i, j, c));
                        }
                    }
                }
                f.set_link_channel_crosses(&blocks);
                self.cross_epoch = Some(epoch);
            }
        } else {
            f.set_link_extra_variance(slot, est.rssi_variance_at_log(lg) + drift * drift, fresh_slot);
        }
        self.slots[slot].used = Some(ch);
        // Evidence for the node's channel from this report at the prior position (before the
        // report moved it): white noise, correlated shadowing and the position's uncertainty.
        self.pending = None;
        if calibrating {
            let u = diff / d;
            let var_d = (u.transpose() * f.position_cov() * u)[0].max(0.0);
            let slope = 10.0 * ch.gamma / (LN10 * d);
            let gps = t - self.last_gps_t <= GPS_CALIBRATION_AGE_S;
            let deweight = if gps { 1.0 } else { self.params.self_calibrate_deweight };
            let r_obs =
                deweight * (f.rssi_variance(r) + correlated_variance(phi2, tau, s.interval_s) + slope * slope * var_d);
            let (nu, s_obs) = est.innovation(d, rssi_dbm, r_obs);
            // Deep fades (one-sided) and gross outliers teach nothing about the channel.
            if nu > -3.0 * s_obs.sqrt() && nu < 5.0 * s_obs.sqrt() {
                self.pending = Some(ChannelObs { t, node, d_m: d, rssi_dbm, r_db2: r_obs });
            }
        }
        let ground = self.params.ground_z_m;
        let res = f.update_rssi(slot, &pos, &ch, rssi_dbm, r).and_then(|gate| {
            ground.map_or(Ok(()), |g| f.constrain_above(g))?;
            Ok(gate)
        });
        match res {
            // Only reports the gate took at face value feed the consistency snapshot: a fade in
            // a mean of dB values would drag the snapshot away.
            Ok(Gate::Accepted) => {
                self.slots[slot].sum += rssi_dbm;
                self.slots[slot].n += 1;
            }
            Ok(_) => {}
            Err(e) => {
                self.drop_filter(Some(e.to_string()));
                return None;
            }
        }
        self.keep_sides(nodes, t);
        self.follow_swap();
        let every = if self.params.consistency_check_s > 0.0 { self.params.consistency_check_s } else { 1.0 };
        // Neither with a barometer nor with an inertial velocity: the IMU's vertical velocity
        // carries the height from then on, and the anchor would hold a climbing UAV at the
        // height it had at the initialisation or the last GPS fix (`TightParams::
        // height_anchor_sigma_m`).
        if let (Some(sig), Some(z), None, false) =
            (self.params.height_anchor_sigma_m, self.anchor_z, self.baro, self.imu_seen)
            && t - self.last_anchor_t >= every
            && self.anchor_geometry_weak(nodes, t, z)
        {
            self.last_anchor_t = t;
            let sig = sig.max(self.nearest_range_sigma(nodes, t).unwrap_or(0.0));
            let f = self.filter.as_mut()?;
            if let Err(e) = f.update_height_anchor(z, sig) {
                self.drop_filter(Some(e.to_string()));
                return None;
            }
        }
        let f = self.filter.as_ref()?;
        let (d, sigma) = f.implied_range(&pos);
        if self.params.consistency_check_s > 0.0 && t - self.last_check_t >= self.params.consistency_check_s {
            self.check_consistency(nodes, t);
        }
        Some(RangeEstimate { t, uav: self.uav, node, d_m: d, sigma_m: sigma })
    }

    fn on_imu(&mut self, nodes: &NodeTable, t: f64, vel: Vector3<f64>, alt: Option<f64>) {
        if let Some(a) = alt.filter(|a| a.is_finite())
            && t.is_finite()
        {
            self.baro = Some((t, a));
        }
        if vel.iter().all(|v| v.is_finite()) {
            self.imu_seen = true;
        }
        let Some(f) = self.filter.as_mut() else { return };
        let mut res = f.predict(t);
        if res.is_ok() && vel.iter().all(|v| v.is_finite()) {
            res = f.update_velocity(&vel);
        }
        if let (Ok(()), Some(a)) = (&res, alt.filter(|a| a.is_finite())) {
            res = f.update_altitude(a);
        }
        if let Err(e) = res {
            self.drop_filter(Some(e.to_string()));
        }
        self.keep_sides(nodes, t);
        self.follow_swap();
    }

    fn on_gps(&mut self, _nodes: &NodeTable, t: f64, pos: Vector3<f64>) {
        if !(t.is_finite() && pos.iter().all(|v| v.is_finite())) {
            return;
        }
        if t - self.last_obs_t > self.params.silence_s {
            self.drop_filter(None);
        }
        self.last_obs_t = self.last_obs_t.max(t);
        self.last_gps_t = self.last_gps_t.max(t);
        // The height anchor holds the last trusted height: a GPS fix's, else the initialisation's.
        self.anchor_z = Some(pos.z);
        self.anchor_from_gps = true;
        match self.filter.as_mut() {
            None => {
                let cov = Matrix3::identity() * self.params.gps_sigma_m.powi(2);
                let bank = TightModes::new(t, pos, cov, self.params, self.noise, self.imu_seen);
                self.filter = Some(Box::new(TightHypotheses::single(bank)));
                self.window_start = None;
                self.failure = None;
            }
            Some(f) => {
                if let Err(e) = f.predict(t).and_then(|_| f.update_position(&pos)) {
                    self.drop_filter(Some(e.to_string()));
                }
            }
        }
    }

    fn take_channel_obs(&mut self) -> Option<ChannelObs> {
        self.pending.take()
    }

    fn innovations(&self) -> Option<InnovationStats> {
        let mut s = self.innovations_done;
        if let Some(f) = &self.filter {
            s.merge(f.innovations());
        }
        Some(s)
    }

    fn fix(&mut self, nodes: &NodeTable, t: f64) -> Result<Fix, NoFix> {
        let fresh = self.fresh_links(t);
        let Some(f) = self.filter.as_ref() else {
            if let Some(why) = &self.failure {
                return Err(NoFix::Numerical(why.clone()));
            }
            let heard = self.slots.iter().filter(|s| s.n > 0).count();
            if heard < self.min_links {
                return Err(NoFix::TooFewLinks { have: heard, need: self.min_links });
            }
            return Err(NoFix::NotInitialised);
        };
        if !(t.is_finite() && t - self.last_obs_t <= self.params.silence_s) {
            return Err(NoFix::TooFewLinks { have: fresh, need: self.min_links });
        }
        let (mut pos, mut cov) = f.position_at(t);
        let (vel, mut vel_cov) = f.velocity_at(t);
        if self.params.correlation_correction {
            let k = f.correlation_factor();
            if k > 1.0 {
                // The consider parameters' part is modelled already (its errors are the ones
                // that persist): only the rest is scaled.
                let c = f.consider_position_cov_at(t);
                cov = if c == Matrix3::zeros() { cov * k } else { c + scale_psd_part(&(cov - c), k) };
                vel_cov *= k;
            }
        }
        if let Some(g) = self.params.ground_z_m {
            pos.z = pos.z.max(g);
        }
        if !(pos.iter().all(|v| v.is_finite()) && cov.iter().all(|v| v.is_finite())) {
            return Err(NoFix::Numerical("non-finite position".into()));
        }
        let finite_vel = vel.iter().chain(vel_cov.iter()).all(|v| v.is_finite());
        let velocity = finite_vel.then_some((vel, vel_cov));
        let gdop = self.gdop(nodes, t, &pos);
        Ok(Fix { t, uav: self.uav, pos, cov, links: fresh as u32, gdop, method: MethodKind::Tight, velocity })
    }
}

/// `k·M` for the positive part of the symmetric `m` (negative eigenvalues, round-off of a
/// difference of covariances, are dropped).
fn scale_psd_part(m: &Matrix3<f64>, k: f64) -> Matrix3<f64> {
    let e = (0.5 * (m + m.transpose())).symmetric_eigen();
    let lam = e.eigenvalues.map(|l| l.max(0.0) * k);
    e.eigenvectors * Matrix3::from_diagonal(&lam) * e.eigenvectors.transpose()
}
