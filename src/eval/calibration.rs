//! Channel calibration of a trace (docs/METHOD.md eq. 4–5): per node, the least-squares P0 and γ over
//! every report whose true distance is known (truth interpolated at the report time, see
//! [`super::truth`]), pooled over the UAVs that node heard; and the model residual per link,
//! `y − (P0 − 10·γ·log10 d_true)`, which `allan` analyses.

use crate::estimation::NumError;
use crate::estimation::calibrate::{ChannelFit, ChannelFitter, MIN_CLUSTERS};
use crate::estimation::channel::Channel;
use crate::model::NodeSpec;
use crate::trace::Trace;

use super::EvalError;
use super::truth::TruthTable;

/// The calibration of one node: its fit, or why there is none.
/// Edge (m) of the cells of the true position whose reports are taken to share their shadowing
/// for the standard errors (`ChannelFitter::push_in`): indoor and near-ground shadowing
/// decorrelates over a few metres, so reports from one 2 m cell, at whatever time, are one
/// place's worth of evidence.
pub(crate) const CLUSTER_CELL_M: f64 = 2.0;

/// A fitted γ outside this range is implausible for a radio channel (free space is 2; corridors
/// go down to ~1.6, cluttered rooms up to ~4–6): the fit says more about the geometry of the
/// calibration data (distances that barely vary, a node behind a wall) than about the channel.
pub(crate) const PLAUSIBLE_GAMMA: std::ops::RangeInclusive<f64> = 1.5..=6.0;

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct NodeCalibration {
    pub node: String,
    pub fit: Result<ChannelFit, NumError>,
}

/// Fit P0 and γ of every node of `trace` from its reports with known true distance.
pub(crate) fn calibrate_trace(trace: &Trace) -> Result<Vec<NodeCalibration>, EvalError> {
    let truth = TruthTable::new(trace);
    if !truth.has_truth() {
        return Err(super::no_truth(trace, "calibration needs the true distances"));
    }
    let mut fitters = vec![ChannelFitter::new(); trace.nodes.len()];
    for r in &trace.rssi {
        if let (Some(f), Some(d)) = (fitters.get_mut(r.node as usize), truth.distance(r.uav, r.node, r.t)) {
            let cell = truth.uav_at(r.uav, r.t).map(|p| [p.x, p.y, p.z].map(|v| (v / CLUSTER_CELL_M).floor() as i64));
            f.push_in(d, r.rssi_dbm, cell);
        }
    }
    Ok(trace.nodes.iter().zip(&fitters).map(|(n, f)| NodeCalibration { node: n.node.clone(), fit: f.fit() }).collect())
}

/// The trace's nodes with the fitted P0 and γ (unchanged where a node could not be fitted).
/// What a user should know about each fit before trusting it: γ outside [`PLAUSIBLE_GAMMA`],
/// and fits from fewer than `MIN_CLUSTERS` places (their standard errors count every report
/// as independent).
pub(crate) fn warnings(cal: &[NodeCalibration]) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for c in cal {
        let Ok(f) = &c.fit else { continue };
        if !PLAUSIBLE_GAMMA.contains(&f.gamma) {
            out.push((
                c.node.clone(),
                format!(
                    "γ = {:.2} ± {:.2} is implausible for a radio channel (expected {}–{}): the calibration \
                     distances ({:.1}–{:.1} m) may not vary enough, or the node is shadowed; check it before use",
                    f.gamma,
                    f.se_gamma,
                    PLAUSIBLE_GAMMA.start(),
                    PLAUSIBLE_GAMMA.end(),
                    f.d_min_m,
                    f.d_max_m
                ),
            ));
        }
        if f.clusters < MIN_CLUSTERS {
            out.push((
                c.node.clone(),
                format!(
                    "the reports come from {} place(s) of {CLUSTER_CELL_M} m: its standard errors treat them as \
                     independent and are too small",
                    f.clusters
                ),
            ));
        }
    }
    out
}

pub(crate) fn calibrated_nodes(trace: &Trace, cal: &[NodeCalibration]) -> Vec<NodeSpec> {
    trace
        .nodes
        .iter()
        .zip(cal)
        .map(|(n, c)| match &c.fit {
            Ok(f) => NodeSpec { p0_dbm: Some(f.p0_dbm), gamma: Some(f.gamma), ..n.clone() },
            Err(_) => n.clone(),
        })
        .collect()
}

/// Residuals of one link in time order.
/// Shadowing between places: the spread of the mean model residual of a node over the
/// [`CLUSTER_CELL_M`] cells of the true position its reports came from. At one static place
/// shadowing is a constant offset, so an Allan analysis over time cannot see it; a target that
/// moves through the places meets it as coloured noise.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub(crate) struct PlaceShadowing {
    /// σ (dB) of the per-cell mean residual about its node's mean, after removing what the white
    /// noise of a cell's mean contributes.
    pub sigma_db: f64,
    /// Node–cell pairs with at least [`MIN_CELL_REPORTS`] reports, and distinct cells.
    pub node_cells: usize,
    pub places: usize,
}

/// Fewest reports of one node in one cell for its mean to count in [`place_shadowing`].
pub(crate) const MIN_CELL_REPORTS: usize = 10;

/// [`PlaceShadowing`] of `trace` under the calibrated `nodes`; `None` when no node was heard
/// from two places.
pub(crate) fn place_shadowing(trace: &Trace, nodes: &[NodeSpec]) -> Result<Option<PlaceShadowing>, EvalError> {
    let truth = TruthTable::new(trace);
    let channels = node_channels(nodes)?;
    // (node, cell) → (n, Σr, Σr²)
    let mut cells: std::collections::HashMap<(u32, [i64; 3]), (f64, f64, f64)> = Default::default();
    for r in &trace.rssi {
        let (Some(ch), Some(d), Some(p)) =
            (channels.get(r.node as usize), truth.distance(r.uav, r.node, r.t), truth.uav_at(r.uav, r.t))
        else {
            continue;
        };
        let key = (r.node, [p.x, p.y, p.z].map(|v| (v / CLUSTER_CELL_M).floor() as i64));
        let e = r.rssi_dbm - ch.rssi(d);
        let c = cells.entry(key).or_default();
        c.0 += 1.0;
        c.1 += e;
        c.2 += e * e;
    }
    let mut per_node: std::collections::BTreeMap<u32, Vec<(f64, f64)>> = Default::default();
    let mut places = std::collections::HashSet::new();
    for ((node, cell), (n, s, s2)) in &cells {
        if *n >= MIN_CELL_REPORTS as f64 {
            let mean = s / n;
            let var = ((s2 / n - mean * mean) * n / (n - 1.0)).max(0.0);
            per_node.entry(*node).or_default().push((mean, var / n));
            places.insert(*cell);
        }
    }
    let (mut ss, mut dof, mut noise, mut k) = (0.0, 0.0, 0.0, 0usize);
    for means in per_node.values().filter(|m| m.len() >= 2) {
        let m = means.iter().map(|(v, _)| v).sum::<f64>() / means.len() as f64;
        ss += means.iter().map(|(v, _)| (v - m).powi(2)).sum::<f64>();
        dof += means.len() as f64 - 1.0;
        noise += means.iter().map(|(_, w)| w).sum::<f64>();
        k += means.len();
    }
    if dof < 1.0 {
        return Ok(None);
    }
    let between = (ss / dof - noise / k as f64).max(0.0);
    Ok(Some(PlaceShadowing { sigma_db: between.sqrt(), node_cells: k, places: places.len() }))
}

fn node_channels(nodes: &[NodeSpec]) -> Result<Vec<Channel>, EvalError> {
    nodes
        .iter()
        .map(|n| match (n.p0_dbm, n.gamma) {
            (Some(p0), Some(g)) => Ok(Channel::new(p0, g)),
            _ => Err(EvalError::Option(format!(
                "node {:?} has no p0_dbm/gamma: calibrate first (swarmloc calibrate) and pass --nodes",
                n.node
            ))),
        })
        .collect()
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LinkResiduals {
    pub uav: u32,
    pub node: u32,
    pub t: Vec<f64>,
    /// `y − (P0 − 10·γ·log10 d_true)` (dB).
    pub residual: Vec<f64>,
}

/// Model residuals of every link with true distances, using the P0 and γ of `nodes` (which
/// must be calibrated: a node without them is an error naming it).
pub(crate) fn link_residuals(trace: &Trace, nodes: &[NodeSpec]) -> Result<Vec<LinkResiduals>, EvalError> {
    let truth = TruthTable::new(trace);
    if !truth.has_truth() {
        return Err(super::no_truth(trace, "the noise analysis needs the true distances"));
    }
    let channels = node_channels(nodes)?;
    let n_nodes = nodes.len();
    let mut links: Vec<Option<LinkResiduals>> = vec![None; trace.uavs.len() * n_nodes];
    for r in &trace.rssi {
        let Some(ch) = channels.get(r.node as usize) else { continue };
        let Some(d) = truth.distance(r.uav, r.node, r.t) else { continue };
        let k = r.uav as usize * n_nodes + r.node as usize;
        let Some(slot) = links.get_mut(k) else { continue };
        let l =
            slot.get_or_insert_with(|| LinkResiduals { uav: r.uav, node: r.node, t: Vec::new(), residual: Vec::new() });
        l.t.push(r.t);
        l.residual.push(r.rssi_dbm - ch.rssi(d));
    }
    let mut out: Vec<LinkResiduals> = links.into_iter().flatten().collect();
    for l in &mut out {
        if l.t.windows(2).any(|w| w[1] < w[0]) {
            let mut idx: Vec<usize> = (0..l.t.len()).collect();
            idx.sort_by(|&a, &b| l.t[a].total_cmp(&l.t[b]));
            l.t = idx.iter().map(|&i| l.t[i]).collect();
            l.residual = idx.iter().map(|&i| l.residual[i]).collect();
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace::{PosRow, RssiRow};

    #[test]
    fn recovers_channel_from_a_noiseless_trace() {
        let ch = Channel::new(-47.0, 2.4);
        let mut tr = Trace {
            nodes: vec![
                NodeSpec { node: "a".into(), pos: Some([0.0, 0.0, 0.0]), p0_dbm: None, gamma: None },
                NodeSpec { node: "b".into(), pos: Some([50.0, 0.0, 0.0]), p0_dbm: None, gamma: None },
            ],
            uavs: vec!["u".into()],
            ..Default::default()
        };
        for k in 0..200 {
            let t = k as f64 * 0.1;
            let x = 1.0 + t * 2.0;
            tr.truth.push(PosRow { t, id: 0, pos: [x, 0.0, 0.0] });
            tr.rssi.push(RssiRow { t, uav: 0, node: 0, rssi_dbm: ch.rssi(x) });
        }
        let cal = calibrate_trace(&tr).unwrap();
        let f = cal[0].fit.as_ref().unwrap();
        assert!((f.p0_dbm + 47.0).abs() < 1e-9 && (f.gamma - 2.4).abs() < 1e-9, "{f:?}");
        assert!(matches!(cal[1].fit, Err(NumError::TooFew { have: 0, .. })));
        let nodes = calibrated_nodes(&tr, &cal);
        assert_eq!(nodes[0].gamma, Some(f.gamma));
        assert_eq!(nodes[1].gamma, None);
        assert!(link_residuals(&tr, &nodes).is_err(), "node b is uncalibrated");
        let res = link_residuals(&tr, &nodes[..1]).unwrap();
        assert_eq!(res.len(), 1);
        assert!(res[0].residual.iter().all(|r| r.abs() < 1e-9));
    }
}
