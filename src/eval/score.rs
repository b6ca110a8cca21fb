//! Scoring a replay against truth (`docs/TRACE_FORMAT.md`, "Scoring").
//!
//! - Range error: `|d̂ − ‖u(t) − r_j(t)‖|` for every range estimate at report time `t`, with the
//!   UAV's truth interpolated to `t` (where truth covers `t`, see [`super::truth`]) and the node at
//!   its position at `t`.
//! - Position error: `‖p̂ − u(g)‖` for every fix at its time `g` (a grid time, or a broadcast
//!   with `--fix-times broadcast`), where truth covers `g`.
//! - Availability: the share of fix requests `g` (per UAV, where truth covers `g`) with a fix at
//!   some request in `[g − 1 s, g]`.
//! - NEES of position: `eᵀ P⁻¹ e` per fix (≈ 3 on average for a consistent 3-D covariance).
//!
//! Only times `≥ calibrate_until` count. Quantiles interpolate linearly between order statistics.

use nalgebra::Vector3;
use serde::Serialize;

use super::truth::{TruthCursor, TruthTable};
use crate::engine::schedule::ScheduleSink;
use crate::engine::{ChannelSummary, Fix, NoFix, RangeEstimate, SiteSummary, UavIx};
use crate::estimation::tight::InnovationStats;

/// A fix counts as available at a grid point when it is at most this old (s).
pub const MAX_FIX_AGE_S: f64 = 1.0;

/// Quantiles and RMSE of a set of errors; `None` fields when there are no errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorStats {
    pub p50_m: Option<f64>,
    pub p80_m: Option<f64>,
    pub p95_m: Option<f64>,
    pub rmse_m: Option<f64>,
    pub n: usize,
}

/// Linear-interpolation quantile of sorted data (type 7), `None` when empty.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    let h = (n - 1) as f64 * q.clamp(0.0, 1.0);
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (h - lo as f64))
}

impl ErrorStats {
    /// Statistics of `errors` (sorted in place, by `f64::total_cmp`; a radix sort, see
    /// [`super::radix`]: the same order as the comparison sort, so the same RMSE sum).
    pub fn from_errors(errors: &mut [f64]) -> Self {
        super::radix::sort_total(errors);
        let n = errors.len();
        let rmse = (n > 0).then(|| (errors.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt());
        ErrorStats {
            p50_m: quantile_sorted(errors, 0.5),
            p80_m: quantile_sorted(errors, 0.8),
            p95_m: quantile_sorted(errors, 0.95),
            rmse_m: rmse,
            n,
        }
    }
}

/// Counts of the reasons fix requests failed (over all grid points, calibration included).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct NoFixCounts {
    pub too_few_links: usize,
    pub singular_geometry: usize,
    pub not_converged: usize,
    pub not_initialised: usize,
    pub numerical: usize,
    pub unavailable: usize,
}

impl NoFixCounts {
    fn add(&mut self, e: &NoFix) {
        match e {
            NoFix::TooFewLinks { .. } => self.too_few_links += 1,
            NoFix::SingularGeometry => self.singular_geometry += 1,
            NoFix::NotConverged => self.not_converged += 1,
            NoFix::NotInitialised => self.not_initialised += 1,
            NoFix::Numerical(_) => self.numerical += 1,
            NoFix::Unavailable(_) => self.unavailable += 1,
        }
    }
}

/// The 95 % quantile of χ² with 3 degrees of freedom.
pub const CHI2_3_95: f64 = 7.814_727_903_251_178;

/// Number of batches for the batch-means interval of the mean NEES.
pub const NEES_BATCHES: usize = 20;

/// Student t quantile t₀.₉₇₅ with `NEES_BATCHES − 1` = 19 degrees of freedom.
const T_975_19: f64 = 2.093_024_054_408_263;

/// Batch-means 95 % interval of the mean of `v` (in order); `None` with fewer than
/// `2·NEES_BATCHES` values.
pub fn batch_means_ci95(v: &[f64]) -> Option<[f64; 2]> {
    let n = v.len();
    if n < 2 * NEES_BATCHES {
        return None;
    }
    let means: Vec<f64> = (0..NEES_BATCHES)
        .map(|b| {
            let (lo, hi) = (b * n / NEES_BATCHES, (b + 1) * n / NEES_BATCHES);
            v[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
        })
        .collect();
    let m = means.iter().sum::<f64>() / NEES_BATCHES as f64;
    let var = means.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (NEES_BATCHES - 1) as f64;
    let half = T_975_19 * (var / NEES_BATCHES as f64).sqrt();
    Some([m - half, m + half])
}

/// A [`ScheduleSink`] that scores on the fly (and optionally records what it scored).
pub struct Scorer<'a> {
    truth: &'a TruthTable,
    cursor: TruthCursor,
    from_t: f64,
    range_err: Vec<f64>,
    pos_err: Vec<f64>,
    /// Per-error (t, error) pairs are not kept; NEES values of fixes with an invertible P.
    nees: Vec<f64>,
    nees_failed: usize,
    last_fix: Vec<f64>,
    avail_points: usize,
    avail_hits: usize,
    no_fix: NoFixCounts,
    channels: Vec<(String, ChannelSummary)>,
    channel_site: Option<SiteSummary>,
    innovations: Option<InnovationStats>,
    record: bool,
    pub recorded_ranges: Vec<RangeEstimate>,
    pub recorded_fixes: Vec<Fix>,
}

/// What a [`Scorer`] measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scores {
    pub range: ErrorStats,
    pub position: ErrorStats,
    /// Share of truth-covered grid points with a fix no older than [`MAX_FIX_AGE_S`]; `None` when
    /// there are no such points.
    pub availability: Option<f64>,
    pub nees_mean: Option<f64>,
    /// 95 % confidence interval of the mean NEES by batch means ([`NEES_BATCHES`] consecutive
    /// batches, Student t): the fixes of a flight are correlated in time, so the spread of
    /// batch means, not of single fixes, measures how well the mean is known.
    pub nees_ci95: Option<[f64; 2]>,
    /// Share of fixes whose true position lies inside their 95 % ellipsoid (NEES ≤ χ²₃(0.95) =
    /// [`CHI2_3_95`]): 0.95 for a consistent covariance.
    pub coverage95: Option<f64>,
    /// Fixes whose covariance could not be inverted for the NEES.
    pub nees_failed: usize,
    pub no_fix: NoFixCounts,
    /// Each node's name and channel estimate at the end of the replay.
    pub channels: Vec<(String, ChannelSummary)>,
    /// The site model's channel of the undeclared nodes at the end of the replay, if any.
    pub channel_site: Option<SiteSummary>,
    /// The whiteness check of the RSS innovations (`tight`), over the whole replay.
    pub innovations: Option<InnovationStats>,
    /// Sorted errors, for the CDF figures.
    #[serde(skip)]
    pub range_errors: Vec<f64>,
    #[serde(skip)]
    pub position_errors: Vec<f64>,
}

impl<'a> Scorer<'a> {
    /// Score against `truth` from time `from_t` on, for `n_uavs` UAVs; `record` keeps every range
    /// estimate and successful fix (for `--out`).
    pub fn new(truth: &'a TruthTable, n_uavs: usize, from_t: f64, record: bool) -> Self {
        Scorer {
            truth,
            cursor: truth.cursor(),
            from_t,
            range_err: Vec::new(),
            pos_err: Vec::new(),
            nees: Vec::new(),
            nees_failed: 0,
            last_fix: vec![f64::NEG_INFINITY; n_uavs],
            avail_points: 0,
            avail_hits: 0,
            no_fix: NoFixCounts::default(),
            channels: Vec::new(),
            channel_site: None,
            innovations: None,
            record,
            recorded_ranges: Vec::new(),
            recorded_fixes: Vec::new(),
        }
    }

    /// Make room for `ranges` range errors and `fixes` position errors (pre-sized buffers: no
    /// regrowth during a replay).
    pub fn reserve(&mut self, ranges: usize, fixes: usize) {
        self.range_err.reserve(ranges);
        self.pos_err.reserve(fixes);
        self.nees.reserve(fixes);
    }

    pub fn finish(mut self) -> (Scores, Vec<RangeEstimate>, Vec<Fix>) {
        let range = ErrorStats::from_errors(&mut self.range_err);
        let position = ErrorStats::from_errors(&mut self.pos_err);
        let scores = Scores {
            range,
            position,
            availability: (self.avail_points > 0).then(|| self.avail_hits as f64 / self.avail_points as f64),
            nees_mean: (!self.nees.is_empty()).then(|| self.nees.iter().sum::<f64>() / self.nees.len() as f64),
            nees_ci95: batch_means_ci95(&self.nees),
            coverage95: (!self.nees.is_empty())
                .then(|| self.nees.iter().filter(|&&v| v <= CHI2_3_95).count() as f64 / self.nees.len() as f64),
            nees_failed: self.nees_failed,
            no_fix: self.no_fix,
            channels: self.channels,
            channel_site: self.channel_site,
            innovations: self.innovations,
            range_errors: self.range_err,
            position_errors: self.pos_err,
        };
        (scores, self.recorded_ranges, self.recorded_fixes)
    }
}

/// `eᵀ P⁻¹ e` through a Cholesky factorisation; `None` when P is not positive definite.
pub fn nees(e: &Vector3<f64>, cov: &nalgebra::Matrix3<f64>) -> Option<f64> {
    let ch = cov.cholesky()?;
    let v = e.dot(&ch.solve(e));
    v.is_finite().then_some(v)
}

impl ScheduleSink for Scorer<'_> {
    fn finished(&mut self, engine: &crate::engine::Engine) {
        self.channels = engine.nodes().channel_summaries();
        self.channel_site = engine.nodes().site_summary();
        self.innovations = engine.innovations();
    }

    fn range(&mut self, est: &RangeEstimate) {
        if self.record {
            self.recorded_ranges.push(*est);
        }
        if est.t < self.from_t || !est.d_m.is_finite() {
            return;
        }
        if let Some(d) = self.truth.distance_cursor(est.uav, est.node, est.t, &mut self.cursor) {
            self.range_err.push((est.d_m - d).abs());
        }
    }

    fn fix(&mut self, t: f64, uav: UavIx, result: &Result<Fix, NoFix>) {
        match result {
            Ok(f) => {
                if let Some(last) = self.last_fix.get_mut(uav as usize) {
                    *last = t;
                }
                if self.record {
                    self.recorded_fixes.push(*f);
                }
            }
            Err(e) => self.no_fix.add(e),
        }
        if t < self.from_t {
            return;
        }
        let Some(truth) = self.truth.uav_at_cursor(uav, t, &mut self.cursor) else { return };
        self.avail_points += 1;
        let last = self.last_fix.get(uav as usize).copied().unwrap_or(f64::NEG_INFINITY);
        if t - last <= MAX_FIX_AGE_S + 1e-9 {
            self.avail_hits += 1;
        }
        if let Ok(f) = result {
            let e = f.pos - truth;
            let err = e.norm();
            if err.is_finite() {
                self.pos_err.push(err);
                match nees(&e, &f.cov) {
                    Some(v) => self.nees.push(v),
                    None => self.nees_failed += 1,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_of_a_known_sample() {
        let mut e: Vec<f64> = (1..=11).rev().map(f64::from).collect();
        let s = ErrorStats::from_errors(&mut e);
        assert_eq!(s.p50_m, Some(6.0));
        assert_eq!(s.p80_m, Some(9.0));
        assert!((s.p95_m.unwrap() - 10.5).abs() < 1e-12);
        assert!((s.rmse_m.unwrap() - (506.0f64 / 11.0).sqrt()).abs() < 1e-12);
        assert_eq!(ErrorStats::from_errors(&mut []).p50_m, None);
    }

    #[test]
    fn batch_means_interval_covers_the_mean_of_iid_chi2() {
        use rand::{Rng, SeedableRng};
        use rand_distr::ChiSquared;
        let mut hits = 0;
        for seed in 0..200u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let v: Vec<f64> = (0..2000).map(|_| rng.sample(ChiSquared::new(3.0).unwrap())).collect();
            let [lo, hi] = batch_means_ci95(&v).unwrap();
            hits += usize::from(lo <= 3.0 && 3.0 <= hi);
            let cover = v.iter().filter(|&&x| x <= CHI2_3_95).count() as f64 / v.len() as f64;
            assert!((cover - 0.95).abs() < 0.02, "coverage {cover}");
        }
        // Nominal 95 %: 190 of 200; allow the binomial spread.
        assert!((180..=198).contains(&hits), "{hits} of 200 intervals cover the mean");
        assert!(batch_means_ci95(&[1.0; 10]).is_none());
    }

    #[test]
    fn nees_of_identity_covariance_is_squared_norm() {
        let e = Vector3::new(1.0, 2.0, 2.0);
        assert!((nees(&e, &nalgebra::Matrix3::identity()).unwrap() - 9.0).abs() < 1e-12);
        assert!(nees(&e, &nalgebra::Matrix3::zeros()).is_none());
    }
}
