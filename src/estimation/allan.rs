//! Allan variance of a sampled series, docs/METHOD.md eq. 6, with the χ² confidence interval of eq. 7.
//!
//! For a cluster of m samples (τ = m·Δ) the K = ⌊N/m⌋ cluster means μ_k give
//! `AVAR(τ) = Σ_{k=1}^{K−1} (μ_{k+1} − μ_k)² / (2(K−1))`, non-overlapping clusters, m = 1, 2, 4, …
//! The interval uses F = K − 1 degrees of freedom: `F·AVAR/χ²_{1−α/2}(F) ≤ σ² ≤ F·AVAR/χ²_{α/2}(F)`.
//!
//! Irregular report times: samples are taken **consecutively** (cluster m = m consecutive reports)
//! and τ = m·Δ with Δ the median report interval; a gap longer than [`GAP_FACTOR`]·Δ starts a new
//! segment, and segments (and links, for the pooled curve) are combined by summing the squared
//! differences and their counts at each m. The fit of eq. 8–11 is in [`fit`].

pub(crate) mod chi2;
pub(crate) mod fit;

use super::NumError;

/// A gap longer than this many median intervals splits a series into segments.
pub(crate) const GAP_FACTOR: f64 = 10.0;

/// One point of the Allan curve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub(crate) struct AllanPoint {
    /// Cluster size (samples).
    pub m: usize,
    /// τ = m·Δ (s).
    pub tau_s: f64,
    /// Allan variance (units² of the series).
    pub avar: f64,
    /// Degrees of freedom F (number of cluster-mean differences).
    pub dof: usize,
    /// Confidence interval of the Allan variance.
    pub lo: f64,
    pub hi: f64,
}

impl AllanPoint {
    /// Allan deviation.
    pub(crate) fn adev(&self) -> f64 {
        self.avar.sqrt()
    }
}

/// Sums of squared cluster-mean differences per m = 2^i, over any number of segments.
#[derive(Debug, Clone, Default)]
pub(crate) struct AllanAccumulator {
    /// (Σ (μ_{k+1} − μ_k)², number of differences) for m = 2^i.
    levels: Vec<(f64, usize)>,
    samples: usize,
}

impl AllanAccumulator {
    pub(crate) fn new() -> Self {
        Self::default()
    }

    /// Add one contiguous segment of consecutive samples.
    pub(crate) fn add_segment(&mut self, y: &[f64]) {
        self.samples += y.len();
        let mut m = 1usize;
        let mut level = 0usize;
        while y.len() / m >= 2 {
            let k = y.len() / m;
            let mut prev: Option<f64> = None;
            let (mut ss, mut count) = (0.0, 0usize);
            for c in 0..k {
                let mu = y[c * m..(c + 1) * m].iter().sum::<f64>() / m as f64;
                if let Some(p) = prev {
                    ss += (mu - p) * (mu - p);
                    count += 1;
                }
                prev = Some(mu);
            }
            if self.levels.len() <= level {
                self.levels.push((0.0, 0));
            }
            self.levels[level].0 += ss;
            self.levels[level].1 += count;
            m *= 2;
            level += 1;
        }
    }

    /// Add the segments of a series with (sorted) times `t`, split at gaps > [`GAP_FACTOR`]·`dt_s`.
    pub(crate) fn add_series(&mut self, t: &[f64], y: &[f64], dt_s: f64) {
        for r in split_segments(t, dt_s) {
            self.add_segment(&y[r]);
        }
    }

    /// Combine with another accumulator (pooling links).
    pub(crate) fn merge(&mut self, other: &AllanAccumulator) {
        if self.levels.len() < other.levels.len() {
            self.levels.resize(other.levels.len(), (0.0, 0));
        }
        for (a, b) in self.levels.iter_mut().zip(&other.levels) {
            a.0 += b.0;
            a.1 += b.1;
        }
        self.samples += other.samples;
    }

    pub(crate) fn samples(&self) -> usize {
        self.samples
    }

    /// The Allan curve with τ = m·`dt_s` and intervals at `confidence` (e.g. 0.95); points with
    /// fewer than `min_dof` degrees of freedom are left out.
    pub(crate) fn points(&self, dt_s: f64, confidence: f64, min_dof: usize) -> Result<Vec<AllanPoint>, NumError> {
        let alpha = 1.0 - confidence;
        let mut out = Vec::new();
        for (i, &(ss, count)) in self.levels.iter().enumerate() {
            if count < min_dof.max(1) {
                continue;
            }
            let f = count as f64;
            let avar = ss / (2.0 * f);
            let q_hi = chi2::chi2_quantile(1.0 - alpha / 2.0, f)?;
            let q_lo = chi2::chi2_quantile(alpha / 2.0, f)?;
            let m = 1usize << i;
            out.push(AllanPoint {
                m,
                tau_s: m as f64 * dt_s,
                avar,
                dof: count,
                lo: f * avar / q_hi,
                hi: f * avar / q_lo,
            });
        }
        Ok(out)
    }
}

/// Allan curve of one evenly treated series `y` (no gaps) with sample interval `dt_s`.
#[cfg(test)]
pub fn allan_variance(y: &[f64], dt_s: f64, confidence: f64) -> Result<Vec<AllanPoint>, NumError> {
    let mut acc = AllanAccumulator::new();
    acc.add_segment(y);
    acc.points(dt_s, confidence, 1)
}

/// Median of the positive intervals between consecutive (sorted) times.
pub(crate) fn median_interval(t: &[f64]) -> Option<f64> {
    let mut d: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).filter(|d| *d > 0.0 && d.is_finite()).collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    Some(d[d.len() / 2])
}

/// Index ranges of `t` without a gap longer than [`GAP_FACTOR`]·`dt_s`.
pub(crate) fn split_segments(t: &[f64], dt_s: f64) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..t.len() {
        if t[i] - t[i - 1] > GAP_FACTOR * dt_s {
            out.push(start..i);
            start = i;
        }
    }
    if start < t.len() {
        out.push(start..t.len());
    }
    out
}

/// Weighted least-squares slope of ln AVAR against ln τ (weights F/2, the inverse variance of
/// ln AVAR), with its standard error. White noise has slope −1.
#[cfg(test)]
pub fn loglog_slope(points: &[AllanPoint]) -> Result<(f64, f64), NumError> {
    if points.len() < 3 {
        return Err(NumError::TooFew { have: points.len(), need: 3 });
    }
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for p in points {
        let w = p.dof as f64 / 2.0;
        sw += w;
        sx += w * p.tau_s.ln();
        sy += w * p.avar.ln();
    }
    let (mx, my) = (sx / sw, sy / sw);
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for p in points {
        let w = p.dof as f64 / 2.0;
        let dx = p.tau_s.ln() - mx;
        sxx += w * dx * dx;
        sxy += w * dx * (p.avar.ln() - my);
    }
    if sxx.is_nan() || sxx <= 0.0 {
        return Err(NumError::Singular("all τ equal"));
    }
    let slope = sxy / sxx;
    if !slope.is_finite() {
        return Err(NumError::NonFinite("Allan slope"));
    }
    Ok((slope, (1.0 / sxx).sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn white(n: usize, sigma: f64, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let d = Normal::new(0.0, sigma).unwrap();
        (0..n).map(|_| d.sample(&mut rng)).collect()
    }

    #[test]
    fn white_noise_has_slope_minus_one_within_its_interval() {
        let y = white(1 << 18, 3.0, 7);
        let pts = allan_variance(&y, 0.1, 0.95).unwrap();
        let used: Vec<_> = pts.into_iter().filter(|p| p.dof >= 30).collect();
        let (slope, se) = loglog_slope(&used).unwrap();
        assert!(se < 0.02, "slope se {se} too wide for a meaningful test");
        assert!((slope + 1.0).abs() < 2.0 * 1.96 * se, "slope {slope} ± {se}");
        // The m = 1 value is the sample variance (σ² = 9) and lies inside its own interval.
        let p1 = used[0];
        assert_eq!(p1.m, 1);
        assert!(p1.lo < 9.0 && 9.0 < p1.hi, "{p1:?}");
    }

    #[test]
    fn hand_computed_example() {
        // Clusters of 1: diffs 1, 1, −2 → Σ² = 6, K−1 = 3 → 1.0. Clusters of 2: means 1.5, 2 → 0.125.
        let pts = allan_variance(&[1.0, 2.0, 3.0, 1.0], 1.0, 0.9).unwrap();
        assert_eq!(pts.len(), 2);
        assert!((pts[0].avar - 1.0).abs() < 1e-12);
        assert!((pts[1].avar - 0.125).abs() < 1e-12);
        assert_eq!(pts[1].dof, 1);
    }

    #[test]
    fn gaps_split_segments_and_pooling_adds_counts() {
        let t = [0.0, 1.0, 2.0, 3.0, 100.0, 101.0, 102.0];
        assert_eq!(split_segments(&t, 1.0), vec![0..4, 4..7]);
        let mut acc = AllanAccumulator::new();
        acc.add_series(&t, &[0.0, 1.0, 0.0, 1.0, 5.0, 6.0, 5.0], 1.0);
        let p = acc.points(1.0, 0.95, 1).unwrap();
        // m = 1: 3 + 2 differences, all of size 1.
        assert_eq!(p[0].dof, 5);
        assert!((p[0].avar - 0.5).abs() < 1e-12);
        assert_eq!(median_interval(&t), Some(1.0));
    }
}
