//! The numbers of one load run and how they are printed: latency samples and their
//! percentiles, error counts by status, the report as a table or JSON, and the side-by-side
//! comparison with the bare-axum ceiling.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

/// Latency samples in milliseconds.
#[derive(Debug, Default, Clone)]
pub struct Samples(Vec<f64>);

impl Samples {
    pub fn push(&mut self, ms: f64) {
        if ms.is_finite() {
            self.0.push(ms);
        }
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// p50, p99 and max (nearest-rank), or `None` without samples.
    pub fn summary(&self) -> Option<Latency> {
        if self.0.is_empty() {
            return None;
        }
        let mut v = self.0.clone();
        v.sort_by(f64::total_cmp);
        let rank = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Some(Latency { count: v.len(), p50_ms: rank(0.50), p99_ms: rank(0.99), max_ms: v[v.len() - 1] })
    }
}

/// Percentiles of one latency.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Latency {
    pub count: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

/// Where the resident memory figure comes from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Memory {
    /// Resident set size at the end of the run (bytes).
    pub rss_bytes: u64,
    /// Largest RSS seen while the run lasted (bytes; sampled, or the kernel's VmHWM).
    pub peak_rss_bytes: u64,
    /// `metrics` (`process_resident_memory_bytes`), `proc` (/proc/PID/status) or `self`.
    pub source: String,
    /// The trend of the samples (every 2 s) after the warm-up: the soak figure.
    pub slope: Option<MemorySlope>,
}

/// Least-squares trend of resident memory over a run, after its first fifth (the warm-up: caches,
/// the engine's per-UAV state and the database pages fill then).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MemorySlope {
    /// Start of the fitted span (s after the run's start) and how many samples it holds.
    pub from_s: f64,
    pub samples: usize,
    /// Slope (bytes per hour) and its standard error (white residuals assumed: the samples are
    /// 2 s apart and their noise is allocator churn, so this is a lower bound).
    pub bytes_per_hour: f64,
    pub se_bytes_per_hour: f64,
    /// The same over the second half of the fitted span (NaN with too few samples there).
    pub second_half_bytes_per_hour: f64,
    pub second_half_se_bytes_per_hour: f64,
    /// Resident memory at the first and last fitted sample (bytes).
    pub first_rss_bytes: u64,
    pub last_rss_bytes: u64,
}

/// The trend of `(seconds since start, rss bytes)` samples after the first fifth of the run,
/// and of its second half alone (a trend that levels off shows there); `None` with fewer than
/// 10 samples after the first fifth.
pub fn memory_slope(samples: &[(f64, u64)]) -> Option<MemorySlope> {
    let end = samples.last()?.0;
    let from = 0.2 * end;
    let (b, se, n) = least_squares(samples, from)?;
    let (b2, se2, _) = least_squares(samples, 0.6 * end).unwrap_or((f64::NAN, f64::NAN, 0));
    let first = samples.iter().find(|(t, _)| *t >= from)?.1;
    Some(MemorySlope {
        from_s: from,
        samples: n,
        bytes_per_hour: b * 3600.0,
        se_bytes_per_hour: se * 3600.0,
        second_half_bytes_per_hour: b2 * 3600.0,
        second_half_se_bytes_per_hour: se2 * 3600.0,
        first_rss_bytes: first,
        last_rss_bytes: samples.last()?.1,
    })
}

/// Slope (bytes per s), its standard error and the sample count of the samples from `from` s.
fn least_squares(samples: &[(f64, u64)], from: f64) -> Option<(f64, f64, usize)> {
    let fit: Vec<(f64, f64)> = samples.iter().filter(|(t, _)| *t >= from).map(|&(t, r)| (t, r as f64)).collect();
    let n = fit.len();
    if n < 10 {
        return None;
    }
    let nf = n as f64;
    let (mt, mr) = (fit.iter().map(|p| p.0).sum::<f64>() / nf, fit.iter().map(|p| p.1).sum::<f64>() / nf);
    let stt: f64 = fit.iter().map(|p| (p.0 - mt).powi(2)).sum();
    if stt <= 0.0 {
        return None;
    }
    let b = fit.iter().map(|p| (p.0 - mt) * (p.1 - mr)).sum::<f64>() / stt;
    let resid: f64 = fit.iter().map(|p| (p.1 - mr - b * (p.0 - mt)).powi(2)).sum();
    Some((b, (resid / (nf - 2.0) / stt).sqrt(), n))
}

/// The report of one run against one target.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub target: String,
    pub transport: String,
    pub uavs: usize,
    pub nodes: usize,
    pub rate_hz: f64,
    pub batch: usize,
    pub concurrency: usize,
    /// Wall-clock seconds from the first due batch to the last answer.
    pub elapsed_s: f64,
    /// Reports per second the simulated swarm schedules (UAVs × nodes × rate, less dropouts).
    pub scheduled_reports_per_s: f64,
    /// Reports per second actually sent.
    pub offered_reports_per_s: f64,
    /// Reports per second the target acknowledged (`accepted` summed over 200 answers / acks).
    pub accepted_reports_per_s: f64,
    pub reports_sent: u64,
    pub reports_accepted: u64,
    /// Report batches (requests or frames) sent.
    pub batches_sent: u64,
    /// IMU samples and node positions sent beside the reports (not counted above).
    pub side_items_sent: u64,
    /// From sending a report batch to its answer.
    pub ack: Option<Latency>,
    /// From sending the newest report of a UAV before a live fix to receiving that fix.
    pub report_to_fix: Option<Latency>,
    /// Live fix arrival minus its grid time: the pipeline's delay once the fix is due.
    pub due_to_fix: Option<Latency>,
    pub fixes_received: u64,
    /// Live fixes received per UAV per second of the run.
    pub fixes_per_uav_per_s: f64,
    /// Reports the server stored but did not apply (behind its release point) during the run;
    /// `None` when the target does not report it.
    pub late_reports: Option<u64>,
    /// How late batches left compared with their due time (the generator's own lag).
    pub send_lag: Option<Latency>,
    /// Batches sent more than 10 ms after their due time.
    pub batches_late: u64,
    /// True when the offered rate was not held (late batches above 1 %, or offered < 95 % of scheduled).
    pub generator_behind: bool,
    /// Failed requests by HTTP status (`"422"`), ack error (`"ws-error"`) or transport failure.
    pub errors: BTreeMap<String, u64>,
    pub memory: Option<Memory>,
}

/// Both runs of `--bare` and their ratio.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub server: Report,
    pub bare: Report,
    /// accepted reports/s of the server ÷ that of the bare handler.
    pub accepted_ratio: f64,
}

fn lat(l: &Option<Latency>) -> String {
    match l {
        Some(l) => format!("{:.1} / {:.1} / {:.1} ms (n={})", l.p50_ms, l.p99_ms, l.max_ms, l.count),
        None => "—".into(),
    }
}

const MIB: f64 = 1024.0 * 1024.0;

fn mib(b: u64) -> String {
    format!("{:.1} MiB", b as f64 / MIB)
}

/// Rows (label, value) of one report.
fn rows(r: &Report) -> Vec<(&'static str, String)> {
    let mut v = vec![
        ("target", r.target.clone()),
        ("transport / batch / concurrency", format!("{} / {} / {}", r.transport, r.batch, r.concurrency)),
        ("swarm", format!("{} UAVs × {} nodes at {} Hz", r.uavs, r.nodes, r.rate_hz)),
        ("elapsed", format!("{:.1} s", r.elapsed_s)),
        ("scheduled reports/s", format!("{:.0}", r.scheduled_reports_per_s)),
        ("offered reports/s", format!("{:.0}", r.offered_reports_per_s)),
        ("accepted reports/s", format!("{:.0}", r.accepted_reports_per_s)),
        ("reports sent / accepted", format!("{} / {}", r.reports_sent, r.reports_accepted)),
        ("report batches sent", r.batches_sent.to_string()),
        ("ack latency p50/p99/max", lat(&r.ack)),
        ("report→fix p50/p99/max", lat(&r.report_to_fix)),
        ("fix due→fix p50/p99/max", lat(&r.due_to_fix)),
        ("live fixes received", format!("{} ({:.2} per UAV per s)", r.fixes_received, r.fixes_per_uav_per_s)),
        ("late reports (server)", r.late_reports.map_or_else(|| "—".into(), |n| n.to_string())),
        ("send lag p50/p99/max", lat(&r.send_lag)),
        ("batches >10 ms late", r.batches_late.to_string()),
    ];
    let errors = if r.errors.is_empty() {
        "none".to_string()
    } else {
        r.errors.iter().map(|(k, n)| format!("{k}: {n}")).collect::<Vec<_>>().join(", ")
    };
    v.push(("errors", errors));
    v.push((
        "server resident memory",
        match &r.memory {
            Some(m) => format!("{} (peak {}, from {})", mib(m.rss_bytes), mib(m.peak_rss_bytes), m.source),
            None => "unknown (no process_resident_memory_bytes in /metrics; pass --server-pid)".into(),
        },
    ));
    if let Some(s) = r.memory.as_ref().and_then(|m| m.slope) {
        v.push((
            "memory trend after warm-up",
            format!(
                "{:+.2} ± {:.2} MiB/h ({} → {} over {} samples from {:.0} s; second half {:+.2} ± {:.2})",
                s.bytes_per_hour / MIB,
                s.se_bytes_per_hour / MIB,
                mib(s.first_rss_bytes),
                mib(s.last_rss_bytes),
                s.samples,
                s.from_s,
                s.second_half_bytes_per_hour / MIB,
                s.second_half_se_bytes_per_hour / MIB
            ),
        ));
    }
    v
}

/// The human-readable table of one report.
pub fn table(r: &Report) -> String {
    let mut s = String::new();
    for (k, v) in rows(r) {
        let _ = writeln!(s, "{k:<32} {v}");
    }
    if r.generator_behind {
        let _ =
            writeln!(s, "WARNING: the generator did not hold the offered rate (late batches or offered < scheduled);");
        let _ = writeln!(s, "         the figures above are for the rate actually offered.");
    }
    s
}

/// Side-by-side table of the server and the bare handler.
pub fn comparison_table(c: &Comparison) -> String {
    let a = rows(&c.server);
    let b = rows(&c.bare);
    let mut s = String::new();
    let _ = writeln!(s, "{:<32} {:<44} bare axum (parse + answer only)", "", "server");
    for ((k, va), (_, vb)) in a.iter().zip(b.iter()) {
        let _ = writeln!(s, "{k:<32} {va:<44} {vb}");
    }
    let _ = writeln!(s, "{:<32} {:.3}", "accepted ratio server/bare", c.accepted_ratio);
    if c.bare.accepted_reports_per_s >= 0.95 * c.bare.scheduled_reports_per_s {
        let _ = writeln!(s, "NOTE: the bare handler accepted the whole offered rate, so its ceiling is higher and the");
        let _ = writeln!(s, "      ratio to it lower than shown: raise --uavs/--rate until the bare run falls behind.");
    }
    for (name, r) in [("server", &c.server), ("bare", &c.bare)] {
        if r.generator_behind {
            let _ = writeln!(s, "WARNING: during the {name} run the generator did not hold the offered rate.");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_slope_fits_after_the_warm_up() {
        // A fast rise over the first 20 s (the warm-up), then 1 MiB per hour with ±64 KiB of
        // alternating noise, sampled every 2 s for 100 s.
        let mib = 1024.0 * 1024.0;
        let s: Vec<(f64, u64)> = (0..=50)
            .map(|k| {
                let t = 2.0 * k as f64;
                let base = if t < 20.0 { 10.0 * mib * t / 20.0 } else { 10.0 * mib + mib * (t - 20.0) / 3600.0 };
                let noise = if k % 2 == 0 { 65536.0 } else { -65536.0 };
                (t, (base + noise) as u64)
            })
            .collect();
        let m = memory_slope(&s).unwrap();
        assert_eq!((m.from_s, m.samples), (20.0, 41));
        assert!((m.bytes_per_hour / mib - 1.0).abs() < 3.0 * m.se_bytes_per_hour / mib + 0.5, "{m:?}");
        assert!(m.se_bytes_per_hour > 0.0);
        // Flat memory: a slope of zero within its error; too few samples: none.
        let flat: Vec<(f64, u64)> = (0..=50).map(|k| (2.0 * k as f64, 50 << 20)).collect();
        assert_eq!(memory_slope(&flat).unwrap().bytes_per_hour, 0.0);
        assert!(memory_slope(&flat[..8]).is_none());
        // Growth that levels off (a cache filling to its bound): the second half is flat.
        let level: Vec<(f64, u64)> =
            (0..=100).map(|k| (2.0 * k as f64, ((10.0 + (k.min(40) as f64) / 40.0) * mib) as u64)).collect();
        let m = memory_slope(&level).unwrap();
        assert!(m.bytes_per_hour > 0.0 && m.second_half_bytes_per_hour == 0.0, "{m:?}");
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        let mut s = Samples::default();
        for i in 1..=100 {
            s.push(i as f64);
        }
        s.push(f64::NAN);
        let l = s.summary().unwrap();
        assert_eq!((l.count, l.p50_ms, l.p99_ms, l.max_ms), (100, 50.0, 99.0, 100.0));
        assert!(Samples::default().summary().is_none());
    }
}
