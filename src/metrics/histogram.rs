//! A lock-free Prometheus histogram with fixed bucket bounds.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

use super::render::{fmt_f64, header};

/// Commit-latency buckets (seconds): 0.5 ms … 2 s.
pub(super) const COMMIT_SECONDS: &[f64] = &[0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0];
/// Batch-size buckets (items per committed batch).
pub(super) const BATCH_ITEMS: &[f64] =
    &[1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0];

/// Counts per bucket (not cumulative; the renderer accumulates), a `+Inf` bucket, sum and count.
#[derive(Debug)]
pub(super) struct Histogram {
    bounds: &'static [f64],
    counts: Box<[AtomicU64]>,
    sum_bits: AtomicU64,
    count: AtomicU64,
}

impl Histogram {
    pub(super) fn new(bounds: &'static [f64]) -> Self {
        debug_assert!(bounds.windows(2).all(|w| w[0] < w[1]), "bucket bounds must increase");
        Histogram {
            bounds,
            counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(),
            sum_bits: AtomicU64::new(0f64.to_bits()),
            count: AtomicU64::new(0),
        }
    }

    /// Records `v`; negative values count as 0, non-finite ones are not recorded (they would
    /// poison the sum) — callers pass measured durations and sizes, which are finite.
    pub(super) fn observe(&self, v: f64) {
        if !v.is_finite() {
            return;
        }
        let v = v.max(0.0);
        let i = self.bounds.partition_point(|b| *b < v);
        self.counts[i].fetch_add(1, Relaxed);
        let _ = self.sum_bits.fetch_update(Relaxed, Relaxed, |bits| Some((f64::from_bits(bits) + v).to_bits()));
        self.count.fetch_add(1, Relaxed);
    }

    /// Writes the family: `HELP`, `TYPE`, cumulative `_bucket{le}` lines, `_sum`, `_count`.
    pub(super) fn render(&self, out: &mut String, name: &str, help: &str) {
        header(out, name, help, "histogram");
        let mut cumulative = 0u64;
        for (i, c) in self.counts.iter().enumerate() {
            cumulative += c.load(Relaxed);
            let le = self.bounds.get(i).map_or_else(|| "+Inf".to_string(), |b| fmt_f64(*b));
            let _ = writeln!(out, "{name}_bucket{{le=\"{le}\"}} {cumulative}");
        }
        // `_count` is the `+Inf` bucket, so the two always agree even while others observe.
        let _ = writeln!(out, "{name}_sum {}", fmt_f64(f64::from_bits(self.sum_bits.load(Relaxed))));
        let _ = writeln!(out, "{name}_count {cumulative}");
    }

    #[cfg(test)]
    pub(super) fn count(&self) -> u64 {
        self.count.load(Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_cumulative_and_bounds_inclusive() {
        let h = Histogram::new(&[1.0, 2.0, 5.0]);
        for v in [0.5, 1.0, 1.5, 2.0, 4.0, 9.0, -3.0, f64::NAN] {
            h.observe(v);
        }
        let mut s = String::new();
        h.render(&mut s, "x", "help");
        let want = "# HELP x help\n# TYPE x histogram\n\
                    x_bucket{le=\"1\"} 3\nx_bucket{le=\"2\"} 5\nx_bucket{le=\"5\"} 6\nx_bucket{le=\"+Inf\"} 7\n\
                    x_sum 18\nx_count 7\n";
        assert_eq!(s, want);
        assert_eq!(h.count(), 7, "NaN is not recorded, -3 counts as 0");
    }
}
