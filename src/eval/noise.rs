//! Noise analysis of a trace: the Allan curve of each link's model residual and of all links
//! pooled (docs/METHOD.md eq. 6–7), and the fit of σv, σφ and T to each (eq. 8–11).
//!
//! Report times are irregular: clusters are runs of consecutive reports and τ = m·Δ with Δ the
//! link's median report interval (the pooled curve uses the median of the links' Δ); gaps longer
//! than `GAP_FACTOR`·Δ split a link into segments (see `crate::estimation::allan`).

use serde::Serialize;

use crate::estimation::NumError;
use crate::estimation::allan::fit::{NoiseFit, fit_noise};
use crate::estimation::allan::{AllanAccumulator, AllanPoint, median_interval};
use crate::trace::Trace;

use super::EvalError;
use super::calibration::LinkResiduals;

/// Points with fewer degrees of freedom are not reported or fitted.
pub(crate) const MIN_DOF: usize = 3;

/// Allan curve and noise fit of one link (or of the pool: `uav` and `node` = `"*"`).
#[derive(Debug, Clone, Serialize)]
pub(crate) struct LinkNoise {
    pub uav: String,
    pub node: String,
    /// Residual samples used.
    pub n: usize,
    /// Sample interval Δ (s) the τ axis uses.
    pub dt_s: f64,
    /// Standard deviation of the residual (dB).
    pub residual_sd_db: f64,
    pub points: Vec<AllanPoint>,
    #[serde(serialize_with = "ser_fit")]
    pub fit: Result<NoiseFit, NumError>,
}

fn ser_fit<S: serde::Serializer>(fit: &Result<NoiseFit, NumError>, s: S) -> Result<S::Ok, S::Error> {
    match fit {
        Ok(f) => f.serialize(s),
        Err(e) => serde_json::json!({ "error": e.to_string() }).serialize(s),
    }
}

/// Per-link and pooled analysis.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct NoiseAnalysis {
    pub confidence: f64,
    pub links: Vec<LinkNoise>,
    pub pooled: LinkNoise,
}

fn sd(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

fn finish(
    uav: String,
    node: String,
    acc: &AllanAccumulator,
    dt: f64,
    sd_db: f64,
    confidence: f64,
) -> Result<LinkNoise, EvalError> {
    let points = acc.points(dt, confidence, MIN_DOF)?;
    let fit = fit_noise(&points, dt);
    Ok(LinkNoise { uav, node, n: acc.samples(), dt_s: dt, residual_sd_db: sd_db, points, fit })
}

/// Analyse the residuals of `trace`'s links (from `calibration::link_residuals`) at `confidence`
/// (e.g. 0.95). Links with fewer than two reports are skipped.
pub(crate) fn analyse(trace: &Trace, residuals: &[LinkResiduals], confidence: f64) -> Result<NoiseAnalysis, EvalError> {
    if !(confidence > 0.0 && confidence < 1.0) {
        return Err(EvalError::Option(format!("confidence must be in (0, 1), not {confidence}")));
    }
    let mut links = Vec::new();
    let mut pooled = AllanAccumulator::new();
    let mut dts = Vec::new();
    let mut all = Vec::new();
    for l in residuals {
        let Some(dt) = median_interval(&l.t) else { continue };
        let mut acc = AllanAccumulator::new();
        acc.add_series(&l.t, &l.residual, dt);
        pooled.merge(&acc);
        dts.push(dt);
        all.extend_from_slice(&l.residual);
        let uav = trace.uavs.get(l.uav as usize).cloned().unwrap_or_default();
        let node = trace.nodes.get(l.node as usize).map(|n| n.node.clone()).unwrap_or_default();
        links.push(finish(uav, node, &acc, dt, sd(&l.residual), confidence)?);
    }
    if links.is_empty() {
        return Err(EvalError::BadTrace("no link has two or more reports with a true distance".into()));
    }
    dts.sort_by(f64::total_cmp);
    let dt = dts[dts.len() / 2];
    let pooled = finish("*".into(), "*".into(), &pooled, dt, sd(&all), confidence)?;
    Ok(NoiseAnalysis { confidence, links, pooled })
}
