//! The reference-node table: positions (static, or a moving node's track interpolated linearly in
//! time from what has been pushed so far) and calibrated channel parameters.

use std::collections::HashMap;

use nalgebra::Vector3;

use super::{EngineConfig, EngineError};
use crate::estimation::channel::Channel;
use nalgebra::{Matrix2, Vector2};
use serde::Serialize;

use crate::estimation::channel::MIN_DISTANCE_M;
use crate::estimation::channel_est::{ChannelEstimate, mean_rssi_variance};
use crate::estimation::channel_pool::{NodeEvidence, SitePool};
use crate::model::NodeSpec;

/// Index of a node inside one engine.
pub type NodeIx = u32;

/// Report time (s) between refreshes of every pooled node's estimate from the site model.
pub const SITE_REFRESH_S: f64 = 0.5;

/// How many recent positions of a moving node are kept for interpolation.
const TRACK_KEEP: usize = 256;

#[derive(Debug, Clone)]
pub struct NodeEntry {
    pub name: String,
    /// Fixed position, or `None` for a moving node.
    pub fixed: Option<Vector3<f64>>,
    /// Recent (t, position) of a moving node, in time order.
    pub track: Vec<(f64, Vector3<f64>)>,
    /// Channel with configured defaults substituted for unknown values.
    pub channel: Channel,
    /// Whether P0 / γ were given (calibrated) rather than defaulted.
    pub p0_known: bool,
    pub gamma_known: bool,
    /// The online estimate of the channel (prior from the declaration or the defaults), shared by
    /// every UAV of the engine that hears the node; see `crate::estimation::channel_est`.
    pub estimate: ChannelEstimate,
    /// For a node declared without P0 and γ (and `ChannelPrior::pool_undeclared`), its reports'
    /// evidence in the site model that sets `estimate` (`crate::estimation::channel_pool`).
    pub pooled: Option<NodeEvidence>,
}

impl NodeEntry {
    /// Position at time `t` (causal: beyond the last known sample the last position is held).
    pub fn position_at(&self, t: f64) -> Option<Vector3<f64>> {
        if let Some(p) = self.fixed {
            return Some(p);
        }
        let tr = &self.track;
        let last = tr.last()?;
        if t >= last.0 {
            return Some(last.1);
        }
        let i = tr.partition_point(|(ti, _)| *ti <= t);
        if i == 0 {
            return Some(tr[0].1);
        }
        let (t0, p0) = tr[i - 1];
        let (t1, p1) = tr[i];
        let w = if t1 > t0 { (t - t0) / (t1 - t0) } else { 1.0 };
        Some(p0 + (p1 - p0) * w)
    }
}

/// A node's channel estimate as it is reported outside the engine (`evaluate --json`'s
/// `channels`, `GET /api/v1/nodes`' `channel_estimate`).
///
/// The default filter's current estimate of the node's channel: the prior (declared values, or
/// the defaults with wide σ) until GPS periods calibrate it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ChannelSummary {
    /// Estimated RSS at 1 m, dBm.
    pub p0_dbm: f64,
    /// Its standard deviation, dB.
    pub p0_sigma_db: f64,
    /// Estimated path-loss exponent.
    pub gamma: f64,
    /// Its standard deviation.
    pub gamma_sigma: f64,
    /// Covariance of P0 and γ (dB): they trade off along the ranges flown.
    pub p0_gamma_cov: f64,
    /// Reports that have updated it (0: the prior, declared or default).
    pub reports: u64,
}

impl From<&ChannelEstimate> for ChannelSummary {
    fn from(e: &ChannelEstimate) -> Self {
        Self {
            p0_dbm: e.theta.x,
            p0_sigma_db: e.p0_sigma(),
            gamma: e.theta.y,
            gamma_sigma: e.gamma_sigma(),
            p0_gamma_cov: e.cov[(0, 1)],
            reports: e.updates,
        }
    }
}

impl ChannelSummary {
    /// σ (dB) of the estimated mean RSS at distance `d` (m).
    pub fn rssi_sigma(&self, d: f64) -> f64 {
        let cov =
            Matrix2::new(self.p0_sigma_db.powi(2), self.p0_gamma_cov, self.p0_gamma_cov, self.gamma_sigma.powi(2));
        mean_rssi_variance(&cov, d.max(MIN_DISTANCE_M).log10()).sqrt()
    }
}

/// The site model's channel (the nodes declared without P0 and γ, estimated together).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SiteSummary {
    pub p0_dbm: f64,
    pub p0_sigma_db: f64,
    pub gamma: f64,
    pub gamma_sigma: f64,
    pub p0_gamma_cov: f64,
    /// Nodes in the site model.
    pub nodes: usize,
}

/// All reference nodes of one engine.
#[derive(Debug, Clone, Default)]
pub struct NodeTable {
    entries: Vec<NodeEntry>,
    index: HashMap<String, NodeIx>,
    /// The site model of the pooled (undeclared) nodes, made with the first of them.
    site: Option<SitePool>,
    /// Report time of the last refresh of every pooled node's estimate from the site.
    site_refreshed_t: Option<f64>,
    /// How many times the site's estimates were refreshed: the covariances between pooled
    /// nodes' errors ([`NodeTable::channel_cross`]) are re-read by the filters when it moves.
    site_epoch: u64,
}

impl NodeTable {
    pub fn new(specs: &[NodeSpec], config: &EngineConfig) -> Result<Self, EngineError> {
        let mut t = NodeTable::default();
        for s in specs {
            t.upsert(s, config)?;
        }
        Ok(t)
    }

    fn entry_from(spec: &NodeSpec, config: &EngineConfig) -> Result<NodeEntry, EngineError> {
        if let Some(p) = spec.problems().into_iter().next() {
            return Err(EngineError::BadNode {
                node: spec.node.clone(),
                problem: format!("{} {}", p.field, p.problem),
            });
        }
        let fixed = spec.pos.map(|p| Vector3::new(p[0], p[1], p[2]));
        Ok(NodeEntry {
            name: spec.node.clone(),
            fixed,
            track: Vec::new(),
            channel: Channel::new(
                spec.p0_dbm.unwrap_or(config.default_p0_dbm),
                spec.gamma.unwrap_or(config.default_gamma),
            ),
            p0_known: spec.p0_dbm.is_some(),
            gamma_known: spec.gamma.is_some(),
            pooled: (config.channel.pool_undeclared && spec.p0_dbm.is_none() && spec.gamma.is_none())
                .then(NodeEvidence::default),
            estimate: ChannelEstimate::from_prior(
                spec.p0_dbm,
                spec.gamma,
                config.default_p0_dbm,
                config.default_gamma,
                &config.channel,
            ),
        })
    }

    /// Add a node or replace its declaration (its track so far is kept, and so is its channel
    /// estimate when the declared P0 and γ are unchanged).
    pub fn upsert(&mut self, spec: &NodeSpec, config: &EngineConfig) -> Result<NodeIx, EngineError> {
        let mut entry = Self::entry_from(spec, config)?;
        if let Some(&ix) = self.index.get(&spec.node) {
            let old = &mut self.entries[ix as usize];
            entry.track = std::mem::take(&mut old.track);
            if old.channel == entry.channel && (old.p0_known, old.gamma_known) == (entry.p0_known, entry.gamma_known) {
                entry.estimate = old.estimate;
                if entry.pooled.is_some() {
                    entry.pooled = old.pooled;
                }
            }
            if let (Some(ev), Some(site)) = (old.pooled, self.site.as_mut())
                && entry.pooled != old.pooled
            {
                site.remove(&ev);
            }
            self.entries[ix as usize] = entry;
            return Ok(ix);
        }
        if entry.pooled.is_some() && self.site.is_none() {
            // The site's prior is what is left of the undeclared prior once the nodes' spread
            // is taken out, so that a node nobody has heard yet is exactly that prior
            // (`σ_site² = σ_unknown² − σ_spread²`, at least a tenth of σ_unknown).
            let c = &config.channel;
            let site_sigma =
                |unknown: f64, spread: f64| (unknown * unknown - spread * spread).max(0.01 * unknown * unknown).sqrt();
            self.site = SitePool::new(
                Vector2::new(config.default_p0_dbm, config.default_gamma),
                Vector2::new(
                    site_sigma(c.unknown_p0_sigma_db, c.node_p0_spread_db),
                    site_sigma(c.unknown_gamma_sigma, c.node_gamma_spread),
                ),
                Vector2::new(c.node_p0_spread_db, c.node_gamma_spread),
            );
        }
        let ix = self.entries.len() as NodeIx;
        self.index.insert(spec.node.clone(), ix);
        self.entries.push(entry);
        Ok(ix)
    }

    pub fn push_position(&mut self, node: NodeIx, t: f64, pos: Vector3<f64>) -> Result<(), EngineError> {
        let e = self.entries.get_mut(node as usize).ok_or(EngineError::UnknownNode(node))?;
        if let Some(last) = e.track.last()
            && t < last.0
        {
            // Out of order: insert in place (rare; the server's reorder window handles most).
            let i = e.track.partition_point(|(ti, _)| *ti <= t);
            e.track.insert(i, (t, pos));
            return Ok(());
        }
        if e.track.len() >= 2 * TRACK_KEEP {
            e.track.drain(..TRACK_KEEP);
        }
        e.track.push((t, pos));
        Ok(())
    }

    pub fn index(&self, name: &str) -> Option<NodeIx> {
        self.index.get(name).copied()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn get(&self, ix: NodeIx) -> Option<&NodeEntry> {
        self.entries.get(ix as usize)
    }

    pub fn entries(&self) -> &[NodeEntry] {
        &self.entries
    }

    /// Position of node `ix` at time `t`, if known.
    pub fn position_at(&self, ix: NodeIx, t: f64) -> Option<Vector3<f64>> {
        self.entries.get(ix as usize)?.position_at(t)
    }

    /// Channel of node `ix` (configured defaults substituted for unknowns).
    pub fn channel(&self, ix: NodeIx) -> Channel {
        self.entries[ix as usize].channel
    }

    /// Every node's name and current channel estimate, in index order.
    pub fn channel_summaries(&self) -> Vec<(String, ChannelSummary)> {
        self.entries.iter().map(|e| (e.name.clone(), ChannelSummary::from(&e.estimate))).collect()
    }

    /// Fold one report's evidence into the node's shared channel estimate (walked to its time
    /// first). A numerically failed update leaves the estimate as it was.
    ///
    /// A pooled node's report goes into the site model instead: its own estimate follows at once,
    /// every other pooled node's (whose prior, the site, moved a little) every
    /// [`SITE_REFRESH_S`] of report time.
    pub fn apply_channel_obs(&mut self, obs: &super::ChannelObs) {
        let Some(e) = self.entries.get_mut(obs.node as usize) else { return };
        e.estimate.predict(obs.t);
        let (Some(ev), Some(site)) = (e.pooled.as_mut(), self.site.as_mut()) else {
            // An error here means a non-finite or non-positive input: the estimate is unchanged.
            let _ = e.estimate.update(obs.d_m, obs.rssi_dbm, obs.r_db2);
            return;
        };
        if !site.add(ev, obs.d_m.max(MIN_DISTANCE_M).log10(), obs.rssi_dbm, obs.r_db2) {
            return;
        }
        if let Some((mean, cov)) = site.node(ev) {
            e.estimate.set(mean, cov);
        }
        e.estimate.updates += 1;
        if self.site_refreshed_t.is_none_or(|t0| obs.t - t0 >= SITE_REFRESH_S) {
            self.site_refreshed_t = Some(obs.t);
            self.refresh_site();
        }
    }

    /// Set every pooled node's estimate from the site model.
    fn refresh_site(&mut self) {
        let Some(site) = self.site.as_ref() else { return };
        self.site_epoch += 1;
        for e in &mut self.entries {
            if let Some((mean, cov)) = e.pooled.as_ref().and_then(|ev| site.node(ev)) {
                e.estimate.set(mean, cov);
            }
        }
    }

    /// Refreshes of the site model so far (see `site_epoch`).
    pub fn site_epoch(&self) -> u64 {
        self.site_epoch
    }

    /// The covariance of the channel errors of nodes `a` ≠ `b` (`SitePool::cross`): `None` unless
    /// both are pooled (a declared node's error is its own).
    pub fn channel_cross(&self, a: NodeIx, b: NodeIx) -> Option<Matrix2<f64>> {
        if a == b {
            return None;
        }
        let site = self.site.as_ref()?;
        site.cross(self.get(a)?.pooled.as_ref()?, self.get(b)?.pooled.as_ref()?)
    }

    /// The site's channel and its covariance (pooled nodes only; `None` without any).
    pub fn site_summary(&self) -> Option<SiteSummary> {
        let (m, c) = self.site.as_ref()?.site()?;
        Some(SiteSummary {
            p0_dbm: m.x,
            p0_sigma_db: c[(0, 0)].max(0.0).sqrt(),
            gamma: m.y,
            gamma_sigma: c[(1, 1)].max(0.0).sqrt(),
            p0_gamma_cov: c[(0, 1)],
            nodes: self.entries.iter().filter(|e| e.pooled.is_some()).count(),
        })
    }
}
