//! Channel calibration of a trace (docs/METHOD.md eq. 4–5): per node, the least-squares P0 and γ over
//! every report whose true distance is known (truth interpolated at the report time, see
//! [`super::truth`]), pooled over the UAVs that node heard; and the model residual per link,
//! `y − (P0 − 10·γ·log10 d_true)`, which `allan` analyses.

use crate::estimation::NumError;
use crate::estimation::calibrate::{ChannelFit, ChannelFitter};
use crate::estimation::channel::Channel;
use crate::model::NodeSpec;
use crate::trace::Trace;

use super::EvalError;
use super::truth::TruthTable;

/// The calibration of one node: its fit, or why there is none.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeCalibration {
    pub node: String,
    pub fit: Result<ChannelFit, NumError>,
}

/// Fit P0 and γ of every node of `trace` from its reports with known true distance.
pub fn calibrate_trace(trace: &Trace) -> Result<Vec<NodeCalibration>, EvalError> {
    let truth = TruthTable::new(trace);
    if !truth.has_truth() {
        return Err(EvalError::BadTrace(format!("{}: no truth.csv rows: no true distances", trace.dir.display())));
    }
    let mut fitters = vec![ChannelFitter::new(); trace.nodes.len()];
    for r in &trace.rssi {
        if let (Some(f), Some(d)) = (fitters.get_mut(r.node as usize), truth.distance(r.uav, r.node, r.t)) {
            f.push(d, r.rssi_dbm);
        }
    }
    Ok(trace.nodes.iter().zip(&fitters).map(|(n, f)| NodeCalibration { node: n.node.clone(), fit: f.fit() }).collect())
}

/// The trace's nodes with the fitted P0 and γ (unchanged where a node could not be fitted).
pub fn calibrated_nodes(trace: &Trace, cal: &[NodeCalibration]) -> Vec<NodeSpec> {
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
#[derive(Debug, Clone, PartialEq)]
pub struct LinkResiduals {
    pub uav: u32,
    pub node: u32,
    pub t: Vec<f64>,
    /// `y − (P0 − 10·γ·log10 d_true)` (dB).
    pub residual: Vec<f64>,
}

/// Model residuals of every link with true distances, using the P0 and γ of `nodes` (which
/// must be calibrated: a node without them is an error naming it).
pub fn link_residuals(trace: &Trace, nodes: &[NodeSpec]) -> Result<Vec<LinkResiduals>, EvalError> {
    let truth = TruthTable::new(trace);
    if !truth.has_truth() {
        return Err(EvalError::BadTrace(format!("{}: no truth.csv rows: no true distances", trace.dir.display())));
    }
    let mut channels = Vec::with_capacity(nodes.len());
    for n in nodes {
        match (n.p0_dbm, n.gamma) {
            (Some(p0), Some(g)) => channels.push(Channel::new(p0, g)),
            _ => {
                return Err(EvalError::Option(format!(
                    "node {:?} has no p0_dbm/gamma: calibrate first (swarmloc calibrate) and pass --nodes",
                    n.node
                )));
            }
        }
    }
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
