//! The background tasks of a running server: engine resume at start-up, the dispatcher that
//! forwards committed batches to the engine in commit order, and maintenance (retention of raw
//! rows, the database-size gauge).

use std::collections::HashMap;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::pipeline::{Item, Pipeline};
use crate::metrics::Metrics;
use crate::storage::writer::{Committed, RETAIN_STEP_ROWS, Retention};
use crate::storage::{Batch, Store, WriterHandle};

/// Replay the last `resume_s` seconds of stored inputs into the fresh engine: of the UAVs that
/// `keep` names (a cluster worker's partition; all in a single process), and every node position.
pub(crate) async fn resume(
    store: &Store,
    resume_s: f64,
    metrics: &Metrics,
    pipeline: &Pipeline,
    keep: impl Fn(&str) -> bool,
) -> anyhow::Result<()> {
    let Some(tmax) = store.latest_report_t().await? else { return Ok(()) };
    let from = tmax - resume_s;
    for (node, t) in store.last_heard_since(from).await? {
        metrics.node_heard_n(&node, 0, t);
    }
    if resume_s <= 0.0 {
        return Ok(());
    }
    let raw = store.raw_rows(from, f64::INFINITY).await?;
    let mut items: Vec<Item> =
        Vec::with_capacity(raw.rssi.len() + raw.imu.len() + raw.gps.len() + raw.node_positions.len());
    items.extend(raw.node_positions.into_iter().map(Item::NodePos));
    items.extend(raw.imu.into_iter().filter(|s| keep(&s.uav)).map(Item::Imu));
    items.extend(raw.gps.into_iter().filter(|s| keep(&s.uav)).map(Item::Gps));
    items.extend(raw.rssi.into_iter().filter(|r| keep(&r.uav)).map(Item::Rssi));
    items.sort_by(|a, b| a.t().total_cmp(&b.t()));
    tracing::info!(inputs = items.len(), from, "resuming the engine from stored inputs");
    for chunk in items.chunks(10_000) {
        pipeline.items(chunk.to_vec()).await;
    }
    Ok(())
}

/// How often the shards are ticked.
pub(super) const TICK: Duration = Duration::from_millis(20);

/// Forward committed batches to the engine in commit order; tick the shards; flush at the end.
pub(crate) async fn dispatch(mut rx: mpsc::Receiver<Committed>, pipeline: Pipeline, metrics: Metrics) {
    // Ticks let a shard notice a silent source (its hold is ≥ 50 ms) without waiting for input.
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let c = tokio::select! {
            c = rx.recv() => match c { Some(c) => c, None => break },
            _ = tick.tick() => { pipeline.tick(); continue; }
        };
        metrics.batch_committed(c.rows, c.seconds);
        let mut items = Vec::new();
        let mut heard: HashMap<String, (u64, f64)> = HashMap::new();
        for b in c.batches {
            let b = match b {
                Batch::EngineOnly(b) => *b,
                b => b,
            };
            match b {
                Batch::Node(spec) => {
                    pipeline.items(std::mem::take(&mut items)).await;
                    pipeline.node(&spec).await;
                }
                Batch::Reports(v) => {
                    for r in &v {
                        match heard.get_mut(r.node.as_str()) {
                            Some(e) => {
                                e.0 += 1;
                                e.1 = e.1.max(r.t);
                            }
                            None => {
                                heard.insert(r.node.clone(), (1, r.t));
                            }
                        }
                    }
                    items.extend(v.into_iter().map(Item::Rssi));
                }
                Batch::Imu(v) => items.extend(v.into_iter().map(Item::Imu)),
                Batch::Gps(v) => items.extend(v.into_iter().map(Item::Gps)),
                Batch::NodePositions(v) => items.extend(v.into_iter().map(Item::NodePos)),
                Batch::Until { nodes, uavs, t } => items.push(Item::Until { nodes, uavs, t }),
                // Read by the MAVLink sender from `server::mavlink::SysidMap`, not the engine.
                Batch::UavMavlink { .. } => {}
                // Unwrapped above (never nested).
                Batch::EngineOnly(_) => {}
            }
        }
        pipeline.items(items).await;
        let per_node: Vec<(String, u64, f64)> = heard.into_iter().map(|(k, (n, t))| (k, n, t)).collect();
        for (node, n, t) in &per_node {
            metrics.node_batch(node, *n, *t);
        }
        metrics.engine_queue_depth(pipeline.queue_depth());
    }
    pipeline.finish().await;
}

/// Retention of raw rows and of fixes, and the database-size gauge. A retention of 0 keeps
/// those rows forever.
pub(super) async fn maintenance(
    writer: WriterHandle,
    store: Store,
    metrics: Metrics,
    retention_s: f64,
    fix_retention_s: f64,
    cancel: CancellationToken,
) {
    let shortest = [retention_s, fix_retention_s].into_iter().filter(|&r| r > 0.0).fold(f64::INFINITY, f64::min);
    let period = if shortest.is_finite() { (shortest / 4.0).clamp(0.2, 10.0) } else { 10.0 };
    let mut iv = tokio::time::interval(Duration::from_secs_f64(period));
    loop {
        tokio::select! {
            _ = cancel.cancelled() => break,
            _ = iv.tick() => {}
        }
        metrics.database_bytes(store.size_bytes().await.unwrap_or(0));
        if !shortest.is_finite() {
            continue;
        }
        let now = crate::ingest::now();
        let before = |r: f64| (r > 0.0).then_some(now - r);
        let step = Retention { raw_before: before(retention_s), fixes_before: before(fix_retention_s) };
        loop {
            match writer.retain(step).await {
                Ok(n) if n >= RETAIN_STEP_ROWS as u64 => continue,
                Ok(_) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "retention step failed");
                    break;
                }
            }
        }
    }
}
