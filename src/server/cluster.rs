//! The server's part of cluster mode (`crate::cluster` has the stream layout): the worker that
//! owns partitions, and the relays that keep every front end's node table and live fixes in step
//! with the others.
//!
//! A worker renews its lease on every partition it owns each [`renew_every`] and counts the
//! live workers (each keeps a key alive in `swarmloc_workers`); it owns at most
//! ⌈partitions / live workers⌉, takes free partitions up to that share and gives back the ones
//! above it, so that partitions spread over the workers and a dead worker's partitions are free
//! again `--nats-lease-s` after its last renewal. An owned partition runs as a single server
//! runs its engine (`run_partition`): a one-shard pipeline over the engine, resumed from the
//! stored inputs of the partition's UAVs of the last `--resume-s`, then fed in stream order from
//! the partition's durable consumer through the worker's one group-commit writer (shared by its
//! partitions, so that a commit carries whatever all of them have waiting; each committed batch
//! goes back to its partition's engine by the tag it was enqueued with). A message is acknowledged once every batch of it is committed; a worker
//! that dies before that leaves it to JetStream, which delivers it again to the next owner after
//! the ack wait (the lease time), and that owner waits as long before it starts consuming, so
//! that the old owner's unfinished messages come first, in order.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, anyhow};
use async_nats::HeaderMap;
use async_nats::jetstream::{self, consumer, kv};
use futures_util::StreamExt;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::live::LiveHub;
use super::pipeline::{Pipeline, PipelineConfig};
use super::tasks;
use crate::cluster::bus::{InMsg, NodePos};
use crate::cluster::{Cluster, SUBJECT_FIXES, SUBJECT_NODES, partition_of, subject_fix, subject_in};
use crate::ingest::Registry;
use crate::metrics::Metrics;
use crate::model::NodeSpec;
use crate::storage::Batch;
use crate::storage::writer::{Committed, Writer};
use crate::storage::{FixRecord, NodeRecord, Store};

/// The header naming the instance that computed a fix (a front end in role `all` skips its own).
const INSTANCE_HEADER: &str = "Swarmloc-Instance";
/// Messages of a partition handed to its writer and not yet acknowledged, at most.
const IN_FLIGHT: usize = 1024;

/// How often a worker renews its leases and looks for partitions to take or give back.
fn renew_every(lease_s: f64) -> Duration {
    Duration::from_secs_f64((lease_s / 3.0).clamp(0.2, 1.0))
}

/// What a worker runs its partitions with.
pub(crate) struct WorkerCtx {
    pub store: Store,
    /// One shard per partition: the partitions are the unit of parallelism.
    pub pipeline: PipelineConfig,
    pub live: LiveHub,
    pub metrics: Metrics,
    pub resume_s: f64,
}

struct Owned {
    revision: u64,
    /// When the last renewal that succeeded was sent (ms since the Unix epoch).
    confirmed: Arc<AtomicU64>,
    stop: CancellationToken,
    task: tokio::task::JoinHandle<()>,
}

impl Owned {
    fn age(&self) -> Duration {
        Duration::from_millis(now_ms().saturating_sub(self.confirmed.load(Ordering::Acquire)))
    }
}

/// What a partition checks before each message: that its lease was confirmed recently enough
/// that no other worker can have taken it. Renewals come every third of a lease; a partition
/// whose lease is older than three quarters of it pauses (pulls nothing) until a renewal
/// confirms it or the worker stops it. Another worker takes a lapsed lease only a full lease
/// after its last renewal, and consumes only an ack wait after that.
#[derive(Clone)]
struct Fence {
    confirmed: Arc<AtomicU64>,
    lease: Duration,
}

impl Fence {
    fn holds(&self) -> bool {
        let age = now_ms().saturating_sub(self.confirmed.load(Ordering::Acquire));
        u128::from(age) * 4 < self.lease.as_millis() * 3
    }
}

fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// Wait a second before trying again: `false` when `cancel` came first (give up).
async fn retry_after_1s(cancel: &CancellationToken) -> bool {
    tokio::select! {
        _ = cancel.cancelled() => false,
        _ = tokio::time::sleep(Duration::from_secs(1)) => true,
    }
}

/// Renew lease `k`: its new revision, `None` when another worker holds it.
async fn renew(leases: &kv::Store, k: u32, me: &str, revision: u64) -> anyhow::Result<Option<u64>> {
    match leases.update(lease_key(k), me.to_owned().into(), revision).await {
        Ok(rev) => Ok(Some(rev)),
        Err(e) if e.kind() == kv::UpdateErrorKind::WrongLastRevision => {
            // An update that took effect but whose answer was lost (a NATS server failing
            // over) leaves this worker with an old revision: the lease is still its own if the
            // entry names it.
            match leases.entry(lease_key(k)).await? {
                Some(e) if e.value.as_ref() == me.as_bytes() && e.operation == kv::Operation::Put => {
                    Ok(Some(e.revision))
                }
                _ => Ok(None),
            }
        }
        Err(e) => Err(e.into()),
    }
}

fn lease_key(k: u32) -> String {
    format!("p{k}")
}

/// Own partitions until `cancel`, then give them back (so that another worker takes them at
/// once, without waiting for the leases to lapse).
pub(crate) async fn run_worker(cluster: Cluster, ctx: Arc<WorkerCtx>, cancel: CancellationToken) {
    let me = cluster.config.instance.clone();
    let partitions = cluster.config.partitions;
    let lease = Duration::from_secs_f64(cluster.config.lease_s);
    let mut owned: BTreeMap<u32, Owned> = BTreeMap::new();
    let mut tick = tokio::time::interval(renew_every(cluster.config.lease_s));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // Where this worker starts looking for free partitions: spread over the workers.
    let first = (crate::cluster::fnv1a64(me.as_bytes()) % u64::from(partitions)) as u32;
    let (committed_tx, committed_rx) = mpsc::channel(64);
    let (writer, handle, sink) = loop {
        match Writer::connect(&ctx.store, 4096, committed_tx.clone()).await {
            Ok(w) => break w,
            Err(e) => {
                tracing::warn!(error = %e, "cannot connect the worker's writer; again in 1 s");
                if !retry_after_1s(&cancel).await {
                    return;
                }
            }
        }
    };
    drop(committed_tx);
    let writer_stop = CancellationToken::new();
    let writer_task = tokio::spawn(writer.run(writer_stop.clone()));
    let w = Arc::new(WorkerWriter { handle, sink, routes: Default::default() });
    let router = tokio::spawn(route_committed(committed_rx, w.clone()));
    tracing::info!(instance = %me, partitions, "cluster worker started");
    loop {
        tokio::select! {
            _ = cancel.cancelled() => break,
            _ = tick.tick() => {}
        }
        if let Err(e) = cluster.workers.put(&me, bytes::Bytes::from_static(b"1")).await {
            tracing::warn!(error = %e, "cannot announce this worker");
        }
        // Every lease at once, each within half a lease: one slow answer must not hold up the
        // others. A lease counts from the moment its renewal was sent, not answered.
        let sent = now_ms();
        let renewals = futures_util::future::join_all(owned.iter().map(|(k, o)| {
            let (leases, me, k, revision) = (&cluster.leases, me.as_str(), *k, o.revision);
            async move { (k, tokio::time::timeout(lease / 2, renew(leases, k, me, revision)).await) }
        }))
        .await;
        let mut lost = Vec::new();
        for (k, r) in renewals {
            let Some(o) = owned.get_mut(&k) else { continue };
            match r {
                Ok(Ok(Some(revision))) => {
                    o.revision = revision;
                    o.confirmed.store(sent, Ordering::Release);
                }
                Ok(Ok(None)) => lost.push(k),
                Ok(Err(e)) if o.age() >= lease => {
                    tracing::warn!(partition = k, error = %e, "lease not renewed in time");
                    lost.push(k);
                }
                Ok(Err(e)) => tracing::warn!(partition = k, error = %e, "cannot renew a lease; retrying"),
                Err(_) if o.age() >= lease => {
                    tracing::warn!(partition = k, "lease not renewed in time (no answer)");
                    lost.push(k);
                }
                Err(_) => tracing::warn!(partition = k, "a lease renewal got no answer in time; retrying"),
            }
        }
        for k in lost {
            tracing::warn!(partition = k, "lease lost: stopping the partition (another worker takes it)");
            if let Some(o) = owned.remove(&k) {
                // Stopped at once; its in-flight commits finish beside the renewals.
                o.stop.cancel();
                tokio::spawn(o.task);
            }
        }
        ctx.metrics.partitions_owned(owned.len());
        let live = live_workers(&cluster.workers).await.unwrap_or(1).max(1);
        let share = partitions.div_ceil(live as u32) as usize;
        if owned.len() < share {
            for i in 0..partitions {
                let k = (first + i) % partitions;
                if owned.len() >= share {
                    break;
                }
                if owned.contains_key(&k) {
                    continue;
                }
                let sent = now_ms();
                match cluster.leases.create(lease_key(k), me.clone().into()).await {
                    Ok(revision) => {
                        tracing::info!(partition = k, "partition taken");
                        let stop = CancellationToken::new();
                        let confirmed = Arc::new(AtomicU64::new(sent));
                        let fence = Fence { confirmed: confirmed.clone(), lease };
                        let task = tokio::spawn(partition_loop(
                            cluster.clone(),
                            ctx.clone(),
                            w.clone(),
                            k,
                            fence,
                            stop.clone(),
                        ));
                        owned.insert(k, Owned { revision, confirmed, stop, task });
                    }
                    Err(e) if e.kind() == kv::CreateErrorKind::AlreadyExists => {}
                    Err(e) => tracing::warn!(partition = k, error = %e, "cannot take a lease"),
                }
            }
        } else if owned.len() > share {
            // Give back the last ones: a worker that joined takes them.
            let extra: Vec<u32> = owned.keys().rev().take(owned.len() - share).copied().collect();
            for k in extra {
                if let Some(o) = owned.remove(&k) {
                    tracing::info!(partition = k, live_workers = live, "partition given back");
                    let cluster = cluster.clone();
                    tokio::spawn(async move { release(&cluster, k, o).await });
                }
            }
        }
        ctx.metrics.partitions_owned(owned.len());
    }
    for o in owned.values() {
        o.stop.cancel();
    }
    for (k, o) in std::mem::take(&mut owned) {
        release(&cluster, k, o).await;
    }
    ctx.metrics.partitions_owned(0);
    let _ = cluster.workers.delete(&me).await;
    // The writer commits what it holds, then the router ends.
    drop(w);
    writer_stop.cancel();
    let _ = writer_task.await;
    let _ = router.await;
    tracing::info!(instance = %me, "cluster worker stopped");
}

async fn stop_part(o: Owned) {
    o.stop.cancel();
    let _ = o.task.await;
}

/// Stop partition `k` after what it has in flight, then free its lease.
async fn release(cluster: &Cluster, k: u32, o: Owned) {
    let revision = o.revision;
    stop_part(o).await;
    if let Err(e) = cluster.leases.delete_expect_revision(lease_key(k), Some(revision)).await {
        tracing::debug!(partition = k, error = %e, "lease not deleted (it lapses)");
    }
}

async fn live_workers(workers: &kv::Store) -> anyhow::Result<usize> {
    let keys = workers.keys().await?;
    let keys: Vec<_> = keys.collect().await;
    Ok(keys.into_iter().filter(Result::is_ok).count())
}

/// Run partition `k` until `stop`; after a failure (the database unreachable, the stream gone)
/// start it again from stored data, as a restarted server does.
async fn partition_loop(
    cluster: Cluster,
    ctx: Arc<WorkerCtx>,
    w: Arc<WorkerWriter>,
    k: u32,
    fence: Fence,
    stop: CancellationToken,
) {
    loop {
        let started = Instant::now();
        match run_partition(&cluster, &ctx, &w, k, &fence, &stop).await {
            Ok(()) => return,
            Err(e) => {
                tracing::error!(partition = k, error = %format!("{e:#}"), after_s = started.elapsed().as_secs_f64(),
                    "partition failed; starting it again from stored data");
                if !retry_after_1s(&stop).await {
                    return;
                }
            }
        }
    }
}

async fn run_partition(
    cluster: &Cluster,
    ctx: &WorkerCtx,
    w: &WorkerWriter,
    k: u32,
    fence: &Fence,
    stop: &CancellationToken,
) -> anyhow::Result<()> {
    let partitions = cluster.config.partitions;
    let specs: Vec<NodeSpec> = ctx.store.nodes().await?.iter().map(NodeRecord::spec).collect();
    let pipeline = Pipeline::start(&ctx.pipeline, &specs, w.sink.clone(), ctx.live.clone(), ctx.metrics.clone())
        .context("starting the partition's engine")?;
    // The previous owner's unacknowledged messages are delivered again once their ack wait has
    // passed: wait as long, so that they come before the newer ones.
    tokio::select! {
        _ = stop.cancelled() => {
            pipeline.finish().await;
            return Ok(());
        }
        _ = tokio::time::sleep(cluster.config.ack_wait()) => {}
    }
    let t0 = Instant::now();
    tasks::resume(&ctx.store, ctx.resume_s, &ctx.metrics, &pipeline, |uav| partition_of(uav, partitions) == k)
        .await
        .context("resuming the partition from stored inputs")?;
    tracing::info!(partition = k, seconds = t0.elapsed().as_secs_f64(), "partition resumed; consuming");
    let (tx, rx) = mpsc::channel(64);
    w.routes.lock().unwrap_or_else(std::sync::PoisonError::into_inner).insert(k, tx);
    let dispatcher = tokio::spawn(tasks::dispatch(rx, pipeline, ctx.metrics.clone()));
    let r = consume(cluster, k, &w.handle, fence, stop).await;
    // Its committed batches go nowhere from now on (they are stored): the engine flushes.
    w.routes.lock().unwrap_or_else(std::sync::PoisonError::into_inner).remove(&k);
    let _ = dispatcher.await;
    r
}

/// The group-commit writer a worker's partitions share (one transaction for whatever all of
/// them have waiting, as in a single server), and where each partition's committed batches go.
struct WorkerWriter {
    handle: crate::storage::WriterHandle,
    sink: crate::storage::writer::FixSink,
    routes: std::sync::Mutex<std::collections::HashMap<u32, mpsc::Sender<Committed>>>,
}

/// Hand each committed batch to the engine of the partition it was enqueued for (its tag).
async fn route_committed(mut rx: mpsc::Receiver<Committed>, w: Arc<WorkerWriter>) {
    while let Some(c) = rx.recv().await {
        let mut per: BTreeMap<u32, Vec<Batch>> = BTreeMap::new();
        for (b, tag) in c.batches.into_iter().zip(c.tags) {
            per.entry(tag).or_default().push(b);
        }
        for (k, batches) in per {
            let tx = w.routes.lock().unwrap_or_else(std::sync::PoisonError::into_inner).get(&k).cloned();
            if let Some(tx) = tx {
                let rows = batches.iter().map(|b| b.rows() as u64).sum();
                let tags = vec![k; batches.len()];
                let _ = tx.send(Committed { batches, tags, rows, seconds: c.seconds }).await;
            }
        }
    }
}

/// Feed partition `k`'s messages to `writer` in stream order, acknowledging each once committed.
async fn consume(
    cluster: &Cluster,
    k: u32,
    writer: &crate::storage::WriterHandle,
    fence: &Fence,
    stop: &CancellationToken,
) -> anyhow::Result<()> {
    let name = format!("part-{k}");
    let consumer: jetstream::consumer::PullConsumer = cluster
        .stream_in
        .get_or_create_consumer(
            &name,
            consumer::pull::Config {
                durable_name: Some(name.clone()),
                filter_subject: subject_in(k),
                ack_policy: consumer::AckPolicy::Explicit,
                ack_wait: cluster.config.ack_wait(),
                max_ack_pending: IN_FLIGHT as i64 * 2,
                deliver_policy: consumer::DeliverPolicy::All,
                ..Default::default()
            },
        )
        .await
        .with_context(|| format!("creating consumer {name}"))?;
    // Pulls that expire within seconds: after a NATS server fails, the next pull finds the
    // consumer's new leader (a pull's default life is 30 s).
    let mut messages = consumer
        .stream()
        .max_messages_per_batch(256)
        .expires(Duration::from_secs(5))
        .heartbeat(Duration::from_secs(1))
        .messages()
        .await
        .with_context(|| format!("consuming {name}"))?;
    type Pending = (
        jetstream::Message,
        Vec<tokio::sync::oneshot::Receiver<Result<crate::storage::writer::Outcome, crate::storage::StorageError>>>,
    );
    let (inflight_tx, mut inflight_rx) = mpsc::channel::<Pending>(IN_FLIGHT);
    let mut acker = tokio::spawn(async move {
        while let Some((msg, outcomes)) = inflight_rx.recv().await {
            for rx in outcomes {
                match rx.await {
                    Ok(Ok(_)) => {}
                    Ok(Err(e)) => return Err(anyhow!("committing a batch: {e}")),
                    Err(_) => return Err(anyhow!("the writer stopped")),
                }
            }
            if let Err(e) = msg.ack().await {
                // Delivered again after the ack wait: stored once, not applied twice.
                tracing::warn!(error = %e, "acknowledgement not sent");
            }
        }
        Ok(())
    });
    let fed = loop {
        // Nothing is taken while the lease is not confirmed (see `Fence`).
        while !fence.holds() && !stop.is_cancelled() {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let next = tokio::select! {
            _ = stop.cancelled() => break Ok(()),
            r = &mut acker => {
                return match r {
                    Ok(Ok(())) => Err(anyhow!("the acknowledger stopped")),
                    Ok(Err(e)) => Err(e),
                    Err(e) => Err(anyhow!("the acknowledger failed: {e}")),
                };
            }
            m = messages.next() => m,
        };
        let msg = match next {
            None => break Err(anyhow!("the stream of {name} ended")),
            Some(Err(e)) => {
                tracing::warn!(partition = k, error = %e, "consumer");
                continue;
            }
            Some(Ok(m)) => m,
        };
        let parsed: Vec<InMsg> = match serde_json::from_slice(&msg.payload) {
            Ok(m) => m,
            Err(e) => {
                // A front end of another version (a rolling upgrade): its batches were
                // acknowledged, so the message stays on the stream for a worker that reads it.
                tracing::error!(partition = k, error = %e, subject = %msg.subject,
                    "undecodable message left on the stream (delivered again in 30 s)");
                let _ = msg.ack_with(jetstream::AckKind::Nak(Some(Duration::from_secs(30)))).await;
                continue;
            }
        };
        // A message delivered again (its worker died between commit and acknowledgement), or a
        // node's positions reaching every partition, is stored once: every raw table has a
        // unique key (migrations/postgres/0002) and the writer skips what it already holds.
        let mut outcomes = Vec::with_capacity(parsed.len());
        for b in parsed.into_iter().flat_map(|m| std::iter::once(m.batch).chain(m.then)) {
            outcomes.push(writer.enqueue_tagged(b, None, None, k).await?);
        }
        if inflight_tx.send((msg, outcomes)).await.is_err() {
            break Err(anyhow!("the acknowledger stopped"));
        }
    };
    // Let what is in flight commit and be acknowledged.
    drop(inflight_tx);
    match acker.await {
        Ok(Ok(())) => fed,
        Ok(Err(e)) => Err(e),
        Err(e) => Err(anyhow!("the acknowledger failed: {e}")),
    }
}

/// Keep `registry` (the node table ingestion validates against) up to date with the nodes
/// declared and moved through any front end, until `cancel`.
pub(crate) async fn follow_nodes(cluster: Cluster, registry: Registry, cancel: CancellationToken) {
    loop {
        let follow = async {
            let consumer = cluster
                .stream_nodes
                .create_consumer(consumer::pull::OrderedConfig {
                    filter_subject: SUBJECT_NODES.into(),
                    deliver_policy: consumer::DeliverPolicy::LastPerSubject,
                    ..Default::default()
                })
                .await?;
            let mut messages = consumer.messages().await?;
            while let Some(m) = messages.next().await {
                let m = m?;
                apply_node_message(&registry, &m.subject, &m.payload);
            }
            Ok::<_, anyhow::Error>(())
        };
        tokio::select! {
            _ = cancel.cancelled() => return,
            r = follow => {
                if let Err(e) = r {
                    tracing::warn!(error = %format!("{e:#}"), "following the cluster's nodes; again in 1 s");
                }
            }
        }
        if !retry_after_1s(&cancel).await {
            return;
        }
    }
}

fn apply_node_message(registry: &Registry, subject: &str, payload: &[u8]) {
    if subject.starts_with("swarmloc.nodes.decl.") {
        match serde_json::from_slice::<NodeSpec>(payload) {
            Ok(spec) => registry.upsert(NodeRecord::from_spec(&spec)),
            Err(e) => tracing::error!(%subject, error = %e, "undecodable node declaration"),
        }
    } else if subject.starts_with("swarmloc.nodes.pos.") {
        match serde_json::from_slice::<NodePos>(payload) {
            Ok(p) => registry.moved(&p.node, p.t, p.pos),
            Err(e) => tracing::error!(%subject, error = %e, "undecodable node position"),
        }
    }
}

/// Publish the fixes of this instance's engine (`LiveHub`'s tap) on their UAVs' subjects.
pub(crate) async fn publish_fixes(cluster: Cluster, mut fixes: mpsc::UnboundedReceiver<FixRecord>) {
    let me = cluster.config.instance.clone();
    while let Some(f) = fixes.recv().await {
        let body = match serde_json::to_vec(&f) {
            Ok(b) => b,
            Err(e) => {
                tracing::error!(error = %e, "cannot encode a fix");
                continue;
            }
        };
        let mut headers = HeaderMap::new();
        headers.insert(INSTANCE_HEADER, me.as_str());
        // Core NATS: at most once (the fix is stored in any case; a live client that misses
        // one gets the next).
        if let Err(e) = cluster.client.publish_with_headers(subject_fix(&f.uav), headers, body.into()).await {
            tracing::warn!(error = %e, "cannot publish a fix");
        }
    }
}

/// Relay the fixes the cluster's workers publish to this instance's live hub (its
/// `/api/v1/live`, MQTT and MAVLink out), but for this instance's own.
pub(crate) async fn relay_fixes(cluster: Cluster, live: LiveHub, cancel: CancellationToken) {
    let me = cluster.config.instance.clone();
    let mut sub = loop {
        match cluster.client.subscribe(SUBJECT_FIXES).await {
            Ok(s) => break s,
            Err(e) => {
                tracing::warn!(error = %e, "cannot subscribe to the cluster's fixes; again in 1 s");
                if !retry_after_1s(&cancel).await {
                    return;
                }
            }
        }
    };
    loop {
        let m = tokio::select! {
            _ = cancel.cancelled() => return,
            m = sub.next() => match m { Some(m) => m, None => return },
        };
        if m.headers.as_ref().and_then(|h| h.get(INSTANCE_HEADER)).is_some_and(|v| v.as_str() == me) {
            continue;
        }
        match serde_json::from_slice::<FixRecord>(&m.payload) {
            Ok(f) => live.relay(&f),
            Err(e) => tracing::error!(subject = %m.subject, error = %e, "undecodable fix"),
        }
    }
}
