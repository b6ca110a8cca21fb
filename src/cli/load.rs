//! `swarmloc load`: drive a running server with a simulated swarm at a fixed offered rate and
//! report what it sustained — offered and accepted reports/s, ack latency, report-to-live-fix
//! latency, errors by status and the server's resident memory — and, with `--bare`, the same
//! generator against a parse-and-answer axum handler in the same run, for the stack's ceiling.

pub mod bare;
pub mod drive;
pub mod live;
pub mod memory;
pub mod report;
pub mod sim;
pub mod swarm;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;

use drive::{SendStats, Shared, Target, Transport};
use live::{Departures, LiveStats};
use report::{Comparison, Memory, Report};
use sim::SwarmSpec;
use swarm::{Swarm, unix_now};

/// Options of `swarmloc load`.
#[derive(Debug, Clone, Args)]
pub struct LoadArgs {
    /// Base URL of the server to drive, e.g. `http://127.0.0.1:8080`; several, comma-separated,
    /// for the front ends of a cluster (streams spread over them in turn; nodes, the live stream
    /// and the memory figures from the first). May be left out with `--bare`.
    #[arg(long, env = "SWARMLOC_LOAD_URL")]
    pub url: Option<String>,
    /// Number of simulated UAVs.
    #[arg(long, env = "SWARMLOC_LOAD_UAVS", default_value_t = 100)]
    pub uavs: usize,
    /// Number of reference nodes (one of them moves).
    #[arg(long, env = "SWARMLOC_LOAD_NODES", default_value_t = 8)]
    pub nodes: usize,
    /// Reports per second of each UAV–node link: offered rate = uavs × nodes × rate.
    #[arg(long, env = "SWARMLOC_LOAD_RATE", default_value_t = 10.0)]
    pub rate: f64,
    /// Seconds to drive the server.
    #[arg(long, env = "SWARMLOC_LOAD_DURATION", default_value_t = 30.0)]
    pub duration: f64,
    /// Most reports per request (a batch also leaves once its oldest report waited `--max-wait-ms`).
    #[arg(long, env = "SWARMLOC_LOAD_BATCH", default_value_t = 500)]
    pub batch: usize,
    /// Longest a report waits for its batch to fill (ms).
    #[arg(long, env = "SWARMLOC_LOAD_MAX_WAIT_MS", default_value_t = 50.0)]
    pub max_wait_ms: f64,
    /// How batches travel: one POST each, or frames on the ingest WebSocket.
    #[arg(long, env = "SWARMLOC_LOAD_TRANSPORT", value_enum, default_value_t = Transport::Http)]
    pub transport: Transport,
    /// Requests (HTTP) or frames (WS) in flight at most, over all streams. Each stream (a node's
    /// reports and positions, the IMU, or the one gateway) sends its batches in order, one at a
    /// time, on a WebSocket of its own with `--transport ws`.
    #[arg(long, env = "SWARMLOC_LOAD_CONCURRENCY", default_value_t = 4)]
    pub concurrency: usize,
    /// With `--transport ws`: frames each stream sends before it waits for the oldest one's
    /// ack (a streaming node sends each batch when it is due). 1 = one at a time, as over HTTP.
    /// The frames in flight count against `--concurrency`.
    #[arg(long, env = "SWARMLOC_LOAD_WS_WINDOW", default_value_t = 1)]
    pub ws_window: usize,
    /// Bearer token (needs the ingest role); also passed as `?token=` on WebSockets.
    #[arg(long, env = "SWARMLOC_LOAD_TOKEN")]
    pub token: Option<String>,
    /// Print the report as JSON on stdout instead of a table.
    #[arg(long, env = "SWARMLOC_LOAD_JSON")]
    pub json: bool,
    /// Read the server's resident memory from /proc/PID/status (VmRSS, VmHWM) instead of /metrics.
    #[arg(long, env = "SWARMLOC_LOAD_SERVER_PID")]
    pub server_pid: Option<u32>,
    /// Also drive a bare axum handler (parse + answer only) in this process with the same
    /// generator, and report the server's accepted rate as a fraction of it.
    #[arg(long, env = "SWARMLOC_LOAD_BARE")]
    pub bare: bool,
    /// Seconds of swarm to simulate; the generator loops over it for longer runs.
    #[arg(long, env = "SWARMLOC_LOAD_SIM_SECONDS", default_value_t = 20.0)]
    pub sim_seconds: f64,
    /// Seed of the simulated swarm.
    #[arg(long, env = "SWARMLOC_LOAD_SEED", default_value_t = 1)]
    pub seed: u64,
    /// Send all nodes' reports as one stream (one gateway relaying every node, batches across
    /// the workers) instead of one stream per node, each in time order on one worker.
    #[arg(long, env = "SWARMLOC_LOAD_GATEWAY")]
    pub gateway: bool,
    /// Make the first node's clock run this many seconds ahead (its reports carry later times).
    #[arg(long, env = "SWARMLOC_LOAD_FAST_NODE_S", value_name = "S")]
    pub fast_node_s: Option<f64>,
    /// Do not subscribe to /api/v1/live (no report-to-fix latency).
    #[arg(long, env = "SWARMLOC_LOAD_NO_LIVE")]
    pub no_live: bool,
    /// Subscribe to the live fixes of the first N UAVs only (`/api/v1/live?uav=...`): the latency
    /// of a sample, so that the generator need not read every fix at high fix rates. 0: all.
    #[arg(long, env = "SWARMLOC_LOAD_LIVE_UAVS", value_name = "N", default_value_t = 0)]
    pub live_uavs: usize,
}

/// `uav=` of a live subscription to `names` (percent-encoded but for unreserved characters).
fn uav_query(names: &[String]) -> String {
    let mut q = String::from("uav=");
    for (i, n) in names.iter().enumerate() {
        if i > 0 {
            q.push_str("%2C");
        }
        for b in n.bytes() {
            if b.is_ascii_alphanumeric() || b"-_.~".contains(&b) {
                q.push(b as char);
            } else {
                q.push_str(&format!("%{b:02X}"));
            }
        }
    }
    q
}

/// The UAVs whose live fixes the generator follows.
fn live_uavs(args: &LoadArgs) -> usize {
    if args.live_uavs == 0 { args.uavs } else { args.live_uavs.min(args.uavs) }
}

pub fn run(args: LoadArgs) -> anyhow::Result<()> {
    if args.url.is_none() && !args.bare {
        anyhow::bail!("give --url URL of a running server, or --bare, or both");
    }
    if !(args.duration.is_finite() && args.duration > 0.0) {
        anyhow::bail!("--duration must be a positive number of seconds (got {})", args.duration);
    }
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(run_async(args))
}

async fn run_async(args: LoadArgs) -> anyhow::Result<()> {
    let spec = SwarmSpec {
        uavs: args.uavs,
        nodes: args.nodes,
        rate_hz: args.rate,
        duration_s: args.sim_seconds.min(args.duration.max(1.0)),
        seed: args.seed,
    };
    let trace = tokio::task::spawn_blocking(move || sim::simulated_trace(&spec)).await??;
    let server = match &args.url {
        Some(url) => Some(measure(url, trace.clone(), &args, args.server_pid).await?),
        None => None,
    };
    let bare = if args.bare {
        let b = bare::BareServer::start(2)?;
        let mut plain = args.clone();
        plain.token = None;
        let mut r = measure(&b.url(), trace, &plain, Some(std::process::id())).await?;
        drop(b);
        r.target = format!("bare axum at {}", r.target);
        if let Some(m) = &mut r.memory {
            m.source = "self: generator + bare handler".into();
        }
        Some(r)
    } else {
        None
    };
    let out = match (server, bare) {
        (Some(server), Some(bare)) => {
            let ratio = if bare.accepted_reports_per_s > 0.0 {
                server.accepted_reports_per_s / bare.accepted_reports_per_s
            } else {
                0.0
            };
            let c = Comparison { server, bare, accepted_ratio: ratio };
            if args.json { serde_json::to_string_pretty(&c)? } else { report::comparison_table(&c) }
        }
        (Some(r), None) | (None, Some(r)) => {
            if args.json {
                serde_json::to_string_pretty(&r)?
            } else {
                report::table(&r)
            }
        }
        (None, None) => unreachable!("checked in run"),
    };
    println!("{out}");
    Ok(())
}

/// Register the nodes of `trace` with `PUT /api/v1/nodes/{node}`.
pub async fn register_nodes(
    client: &reqwest::Client,
    base: &str,
    token: Option<&str>,
    trace: &crate::trace::Trace,
) -> anyhow::Result<()> {
    for (node, body) in swarm::node_bodies(trace) {
        let url = format!("{base}/api/v1/nodes/{node}");
        let mut req = client.put(&url).json(&body);
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        let res = req.send().await.with_context(|| format!("PUT {url}"))?;
        if !res.status().is_success() {
            let status = res.status();
            let text = res.text().await.unwrap_or_default();
            anyhow::bail!("PUT {url} answered {status}: {text}");
        }
    }
    Ok(())
}

/// One run of the generator against `base` (the server must be up): register the nodes,
/// subscribe to the live stream, drive for `--duration`, and collect the report.
pub async fn measure(
    urls: &str,
    trace: crate::trace::Trace,
    args: &LoadArgs,
    pid: Option<u32>,
) -> anyhow::Result<Report> {
    let mut bases = urls.split(',').map(|u| u.trim().trim_end_matches('/').to_string());
    let base = bases.next().unwrap_or_default();
    let base = base.as_str();
    let client = reqwest::Client::new();
    let token = args.token.as_deref();
    register_nodes(&client, base, token, &trace).await?;
    let target = Target {
        base: base.to_string(),
        others: bases.collect(),
        token: args.token.clone(),
        transport: args.transport,
        concurrency: args.concurrency.max(1),
        ws_window: args.ws_window.max(1),
    };
    let shared = Shared {
        stats: Arc::new(Mutex::new(SendStats::default())),
        departures: Arc::new(Mutex::new(Departures::new(trace.uavs.len()))),
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let live_stats = Arc::new(Mutex::new(LiveStats::default()));
    let live_task = if args.no_live {
        None
    } else {
        let ix: HashMap<String, u32> = trace.uavs.iter().enumerate().map(|(i, u)| (u.clone(), i as u32)).collect();
        let mut url = target.ws_url("/api/v1/live");
        if args.live_uavs > 0 {
            let sample = &trace.uavs[..args.live_uavs.min(trace.uavs.len())];
            url.push(if url.contains('?') { '&' } else { '?' });
            url.push_str(&uav_query(sample));
        }
        Some(live::subscribe(&url, ix, shared.departures.clone(), live_stats.clone(), stop_rx.clone()).await?)
    };
    // Resident memory: sampled every 2 s, for the peak and the trend.
    let metrics_url = format!("{base}/metrics");
    let sampler = {
        let client = client.clone();
        let token = args.token.clone();
        let mut stop = stop_rx.clone();
        let url = metrics_url.clone();
        tokio::spawn(async move {
            let mut peak: Option<u64> = None;
            let mut samples = Vec::new();
            let start = Instant::now();
            loop {
                let now = sample_memory(&client, &url, token.as_deref(), pid).await;
                if let Some((rss, p, _)) = &now {
                    peak = Some(peak.unwrap_or(0).max(*rss).max(*p));
                    samples.push((start.elapsed().as_secs_f64(), *rss));
                }
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(2)) => {}
                    _ = stop.changed() => return (peak, samples),
                }
            }
        })
    };
    let mut swarm = Swarm::new(trace, unix_now() + 0.05, args.batch, args.max_wait_ms / 1e3)?;
    if args.gateway {
        swarm = swarm.single_gateway();
    }
    if let Some(ahead) = args.fast_node_s {
        anyhow::ensure!(ahead.is_finite(), "--fast-node-s must be a finite number of seconds");
        swarm = swarm.clock_ahead(0, ahead)?;
    }
    let late_before = late_reports(&client, base, token).await;
    let scheduled = swarm.report_rate();
    let duration = Duration::from_secs_f64(args.duration);
    let bar = progress_bar(duration, args.json);
    let stats_for_bar = shared.stats.clone();
    let progress = move |elapsed: Duration| {
        bar.set_position(elapsed.as_millis() as u64);
        if let Ok(s) = stats_for_bar.lock() {
            let secs = elapsed.as_secs_f64().max(1e-3);
            bar.set_message(format!("{:.0} accepted reports/s", s.reports_accepted as f64 / secs));
        }
    };
    let until = Instant::now() + duration;
    // Ctrl-C ends the run early, with its report (of the time actually run).
    let (interrupt_tx, interrupt_rx) = tokio::sync::watch::channel(false);
    let interrupt = tokio::spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            eprintln!("load: interrupted; reporting what was measured so far");
            let _ = interrupt_tx.send(true);
        }
    });
    drive::drive(swarm, &target, &shared, Some(until), interrupt_rx, &progress).await?;
    interrupt.abort();
    // Trailing fixes: wait until none arrived for 300 ms (at most 3 s).
    let waited = Instant::now();
    while waited.elapsed() < Duration::from_secs(3) {
        let last = live_stats.lock().ok().and_then(|s| s.last_fix);
        if live_task.is_none() || last.is_none_or(|l| l.elapsed() > Duration::from_millis(300)) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let final_mem = sample_memory(&client, &metrics_url, token, pid).await;
    let late_after = late_reports(&client, base, token).await;
    let _ = stop_tx.send(true);
    if let Some(t) = live_task {
        let _ = t.await;
    }
    let (peak, mem_samples) = sampler.await.unwrap_or_default();
    let s = shared.stats.lock().map_err(|_| anyhow::anyhow!("stats lock poisoned"))?;
    let l = live_stats.lock().map_err(|_| anyhow::anyhow!("live stats lock poisoned"))?;
    let elapsed = match (s.first_due, s.last_done) {
        (Some(a), Some(b)) if b > a => b.duration_since(a).as_secs_f64(),
        _ => args.duration,
    };
    let offered = s.reports_sent as f64 / elapsed;
    let behind = (s.batches > 0 && s.late * 100 > s.batches) || offered < 0.95 * scheduled;
    Ok(Report {
        target: base.to_string(),
        transport: match args.transport {
            Transport::Ws if target.ws_window > 1 => format!("ws, {} frames in flight per stream", target.ws_window),
            t => format!("{t:?}").to_lowercase(),
        },
        uavs: args.uavs,
        nodes: args.nodes,
        rate_hz: args.rate,
        batch: args.batch,
        concurrency: target.concurrency,
        elapsed_s: elapsed,
        scheduled_reports_per_s: scheduled,
        offered_reports_per_s: offered,
        accepted_reports_per_s: s.reports_accepted as f64 / elapsed,
        reports_sent: s.reports_sent,
        reports_accepted: s.reports_accepted,
        batches_sent: s.batches,
        side_items_sent: s.side_sent,
        ack: s.ack.summary(),
        report_to_fix: l.latency.summary(),
        due_to_fix: l.due_latency.summary(),
        fixes_received: l.fixes,
        fixes_per_uav_per_s: l.fixes as f64 / (live_uavs(args).max(1) as f64 * elapsed),
        late_reports: late_before.zip(late_after).map(|(a, b)| b.saturating_sub(a)),
        send_lag: s.lag.summary(),
        batches_late: s.late,
        generator_behind: behind,
        errors: s.errors.clone(),
        memory: final_mem.map(|(rss, p, source)| Memory {
            rss_bytes: rss,
            peak_rss_bytes: p.max(peak.unwrap_or(0)).max(rss),
            source,
            slope: report::memory_slope(&mem_samples),
        }),
    })
}

/// The server's count of reports stored but not applied (behind the release point), from
/// `/healthz`; `None` when it does not say (the bare handler).
async fn late_reports(client: &reqwest::Client, base: &str, token: Option<&str>) -> Option<u64> {
    let mut req = client.get(format!("{base}/healthz"));
    if let Some(t) = token {
        req = req.bearer_auth(t);
    }
    let v: serde_json::Value = req.send().await.ok()?.json().await.ok()?;
    v.get("late_reports")?.as_u64()
}

/// `(rss, peak, source)` from /proc when `pid` is given, else from the server's /metrics.
async fn sample_memory(
    client: &reqwest::Client,
    metrics_url: &str,
    token: Option<&str>,
    pid: Option<u32>,
) -> Option<(u64, u64, String)> {
    match pid {
        Some(pid) => memory::read_proc(pid).ok().map(|(r, p)| (r, p, format!("proc ({pid})"))),
        None => memory::scrape(client, metrics_url, token).await.map(|r| (r, r, "metrics".to_string())),
    }
}

fn progress_bar(duration: Duration, quiet: bool) -> indicatif::ProgressBar {
    if quiet {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(duration.as_millis() as u64);
    if let Ok(style) = indicatif::ProgressStyle::with_template("{elapsed:>4} [{bar:30}] {percent:>3}% {msg}") {
        bar.set_style(style);
    }
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_sample_is_one_encoded_uav_parameter() {
        let names = ["uav-1".to_string(), "u 2".to_string(), "é".to_string()];
        assert_eq!(uav_query(&names), "uav=uav-1%2Cu%202%2C%C3%A9");
    }
}
