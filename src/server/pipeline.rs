//! The engine behind the server: UAVs sharded over worker threads, fed with committed batches.
//!
//! Each shard is a std thread owning a [`Scheduler`] (per-source watermarks + fix grid, see
//! `crate::engine::schedule`) over its own [`Engine`]. A UAV's reports and IMU samples go to
//! shard `hash(uav) mod N`; node declarations and node positions go to every shard, so each
//! engine has the full node table. Every shard also learns every node's watermark (the newest
//! time of its committed reports), so a node that hears no UAV of a shard does not hold that
//! shard back. UAV filters are independent of each other except through the nodes'
//! channel estimates (`tight` self-calibration): the evidence a shard's UAVs produce during GPS
//! periods is handed to every other shard (applied when that shard takes its next message), so
//! every UAV calibrates the nodes for all; without GPS input a UAV's fixes do not depend on which
//! shard or how many shards run it. The math never runs on the async runtime:
//! the dispatcher only moves batches into bounded channels (back-pressure reaches ingestion).
//!
//! Fixes are stored through the writer's [`FixSink`] and published on the [`LiveHub`].
//!
//! Resume after a restart: `run` replays the last `--resume-s` seconds of stored inputs through
//! [`Pipeline::items`] before serving, so each filter restarts from the recent data and tracks
//! continue; recomputed fixes the database already holds are ignored (`INSERT OR IGNORE`).

use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::mpsc;

use nalgebra::Vector3;

use super::live::LiveHub;
use super::metrics::Metrics;
use crate::cluster::shard_of;
use crate::engine::schedule::{ScheduleConfig, ScheduleSink, Scheduler, Source};
use crate::engine::{ChannelObs, ChannelSummary, Engine, EngineConfig, EngineError, Fix, Input, NoFix, UavIx};
use crate::estimation::tight::InnovationStats;
use crate::model::{GpsFix, ImuSample, NodePosition, NodeSpec, RssiReport};
use crate::storage::FixRecord;
use crate::storage::writer::FixSink;

/// Messages queued per shard before the dispatcher waits.
const SHARD_QUEUE: usize = 256;

/// One committed input, with names (interned by the shard that applies it).
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Item {
    Rssi(RssiReport),
    Imu(ImuSample),
    Gps(GpsFix),
    NodePos(NodePosition),
    /// Not an input: the senders of `nodes` and `uavs` have sent everything before `t`.
    Until {
        nodes: Vec<String>,
        uavs: Vec<String>,
        t: f64,
    },
}

impl Item {
    pub(crate) fn t(&self) -> f64 {
        match self {
            Item::Rssi(r) => r.t,
            Item::Imu(s) => s.t,
            Item::Gps(s) => s.t,
            Item::NodePos(p) => p.t,
            Item::Until { t, .. } => *t,
        }
    }
}

enum ShardMsg {
    Node(NodeSpec),
    /// A shard's items, and the watermark of every node of the batch (shared by all shards).
    Items(Vec<Item>, Arc<Vec<(String, f64)>>),
    Tick,
    Flush,
}

/// Pipeline settings.
#[derive(Debug, Clone)]
pub(crate) struct PipelineConfig {
    pub engine: EngineConfig,
    pub shards: usize,
    pub schedule: ScheduleConfig,
    /// Node and GPS positions outside this site never reach the engine (ingest refuses them;
    /// this guards rows stored before the rule, replayed on resume).
    pub site: crate::ingest::validate::Site,
    /// A UAV whose newest input is this much (s of data time) behind its shard's release point
    /// is evicted: its filter and scheduler state are dropped, and it starts afresh when it
    /// sends again (`--uav-idle-s`; never below `--resume-s`, so that what a returning UAV
    /// finds is what a restart would give it: no stored input of the last `--resume-s`).
    pub uav_idle_s: f64,
}

/// How often a shard looks for idle UAVs to evict.
const EVICT_EVERY: Duration = Duration::from_secs(1);

/// Counters shared by the shards (read by `/healthz`).
#[derive(Debug, Default)]
pub struct PipelineStats {
    /// Inputs handed to the shards and not yet processed.
    pub queued: AtomicI64,
    pub late: AtomicU64,
    pub refused: AtomicU64,
    pub fixes: AtomicU64,
    /// Per shard: milliseconds since the Unix epoch of its last activity.
    pub heartbeat_ms: Vec<AtomicU64>,
    /// Per shard: its engine's node channel estimates, refreshed at most every
    /// [`CHANNEL_PUBLISH_EVERY`] (each shard's UAVs calibrate the shard's copy of the node table).
    pub channels: Vec<Mutex<Vec<(String, ChannelSummary)>>>,
    /// Every UAV the shards have seen, by name.
    pub uav_status: Mutex<std::collections::HashMap<String, UavStatus>>,
}

/// What the engine last said about one UAV (`GET /api/v1/uavs`): whether the last fix that was
/// due could be given, why not, and the whiteness check of its filter.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct UavStatus {
    /// Time of the last fix that was due, Unix s.
    pub t: f64,
    /// Whether it could be given.
    pub fix: bool,
    /// Why not.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = no_fix_reason, required = false)]
    pub reason: Option<&'static str>,
    /// The reason as a sentence, e.g. "too few fresh links: 2 of 3".
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub detail: Option<String>,
    /// Time of the last fix given, Unix s, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub last_fix_t: Option<f64>,
    /// Lag-one correlation of the filter's consecutive normalised RSS innovations and how many
    /// pairs it rests on (`tight`; docs/METHOD.md "Checking the noise model"), and whether it
    /// says they are not white (`InnovationStats::rho1_significant`): the noise model misses
    /// shadowing, and the fix's covariance has been widened for it.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub innovation_rho1: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub innovation_pairs: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub innovations_correlated: Option<bool>,
}

fn no_fix_reason() -> utoipa::openapi::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    ObjectBuilder::new()
        .schema_type(Type::String)
        .enum_values(Some(crate::engine::NoFix::CODES))
        .description(Some("Why the fix could not be given."))
        .build()
}

impl UavStatus {
    fn blank(t: f64) -> Self {
        Self {
            t,
            fix: false,
            reason: None,
            detail: None,
            last_fix_t: None,
            innovation_rho1: None,
            innovation_pairs: None,
            innovations_correlated: None,
        }
    }

    fn set_innovations(&mut self, i: &InnovationStats) {
        self.innovation_rho1 = i.rho1();
        self.innovation_pairs = Some(i.pairs);
        self.innovations_correlated = Some(i.rho1_significant().is_some_and(|r| r > 0.0));
    }
}

/// How often a shard publishes its node channel estimates for `GET /api/v1/nodes`.
pub(crate) const CHANNEL_PUBLISH_EVERY: Duration = Duration::from_millis(500);

impl PipelineStats {
    /// The estimate of `node` from the shard whose UAVs taught it most.
    pub fn channel_of(&self, node: &str) -> Option<ChannelSummary> {
        let mut best: Option<ChannelSummary> = None;
        for shard in &self.channels {
            let v = shard.lock().unwrap_or_else(PoisonError::into_inner);
            if let Some((_, c)) = v.iter().find(|(n, _)| n == node)
                && best.is_none_or(|b| c.reports > b.reports)
            {
                best = Some(*c);
            }
        }
        best
    }
}

impl PipelineStats {
    /// Every shard was active in the last `within` (shards are ticked every 250 ms, so a stale
    /// heartbeat means a thread stopped or is stuck).
    pub fn healthy(&self, within: Duration) -> bool {
        let now = now_ms();
        self.heartbeat_ms.iter().all(|h| now.saturating_sub(h.load(Ordering::Relaxed)) <= within.as_millis() as u64)
    }
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// The running shards.
pub(crate) struct Pipeline {
    txs: Vec<mpsc::Sender<ShardMsg>>,
    threads: Vec<std::thread::JoinHandle<()>>,
    pub stats: Arc<PipelineStats>,
    site: crate::ingest::validate::Site,
}

fn status_entry<'a>(
    map: &'a mut std::collections::HashMap<String, UavStatus>,
    name: &str,
    t: f64,
) -> &'a mut UavStatus {
    // The name is allocated only for a UAV not seen before.
    if !map.contains_key(name) {
        map.insert(name.to_owned(), UavStatus::blank(t));
    }
    map.get_mut(name).expect("inserted above")
}

impl Pipeline {
    pub(crate) fn start(
        cfg: &PipelineConfig,
        nodes: &[NodeSpec],
        sink: FixSink,
        live: LiveHub,
        metrics: Metrics,
    ) -> Result<Self, EngineError> {
        let n = cfg.shards.max(1);
        let stats = Arc::new(PipelineStats {
            heartbeat_ms: (0..n).map(|_| AtomicU64::new(now_ms())).collect(),
            channels: (0..n).map(|_| Mutex::new(Vec::new())).collect(),
            ..Default::default()
        });
        let mut txs = Vec::with_capacity(n);
        let mut threads = Vec::with_capacity(n);
        // Channel evidence (GPS-period reports) crosses shards, so every UAV calibrates the
        // nodes for every other: one unbounded queue per shard, fed by all the others.
        let (obs_txs, obs_rxs): (Vec<_>, Vec<_>) =
            (0..n).map(|_| std::sync::mpsc::channel::<Vec<ChannelObs>>()).unzip();
        for (i, obs_rx) in obs_rxs.into_iter().enumerate() {
            let mut engine = Engine::new(cfg.engine.clone(), nodes)?;
            if n > 1 {
                engine.share_channel_obs();
            }
            let peers: Vec<_> = obs_txs.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, t)| t.clone()).collect();
            let sched = Scheduler::new(engine, cfg.schedule);
            let (tx, rx) = mpsc::channel(SHARD_QUEUE);
            let shard = Shard {
                i,
                sched,
                rx,
                sink: sink.clone(),
                live: live.clone(),
                metrics: metrics.clone(),
                stats: stats.clone(),
                started: Instant::now(),
                unknown: 0,
                peers,
                obs_rx,
                uav_idle_s: cfg.uav_idle_s,
                last_evict: Instant::now(),
            };
            let handle = std::thread::Builder::new()
                .name(format!("engine-{i}"))
                .spawn(move || shard.run())
                .map_err(|e| EngineError::BadNode { node: String::new(), problem: format!("spawning thread: {e}") })?;
            txs.push(tx);
            threads.push(handle);
        }
        Ok(Self { txs, threads, stats, site: cfg.site })
    }

    /// Declare or replace a node in every shard.
    pub(crate) async fn node(&self, spec: &NodeSpec) {
        for tx in &self.txs {
            let _ = tx.send(ShardMsg::Node(spec.clone())).await;
        }
    }

    /// Route committed inputs to their shards (node positions to all), with every node's
    /// watermark to every shard.
    pub(crate) async fn items(&self, items: Vec<Item>) {
        let n = self.txs.len();
        let mut per: Vec<Vec<Item>> = (0..n).map(|_| Vec::new()).collect();
        let mut marks: Vec<(String, f64)> = Vec::new();
        let mut mark = |node: &str, t: f64| match marks.iter_mut().find(|(m, _)| m == node) {
            Some(m) => m.1 = m.1.max(t),
            None => marks.push((node.to_owned(), t)),
        };
        let mut outside = 0usize;
        let inside = |p: [f64; 3]| self.site.contains(p);
        for it in items {
            match &it {
                Item::Rssi(r) => mark(&r.node, r.t),
                Item::NodePos(p) => mark(&p.node, p.t),
                Item::Imu(_) | Item::Gps(_) => {}
                Item::Until { nodes, uavs, t } => {
                    for node in nodes {
                        mark(node, *t);
                    }
                    // A UAV's watermark matters to its own shard only.
                    for uav in uavs {
                        per[shard_of(uav, n)].push(Item::Until { nodes: Vec::new(), uavs: vec![uav.clone()], t: *t });
                    }
                    continue;
                }
            }
            match &it {
                // Out of the site: the watermark above still counts, the position is not applied.
                Item::NodePos(p) if !inside([p.x, p.y, p.z]) => outside += 1,
                Item::Gps(g) if !inside([g.x, g.y, g.z]) => outside += 1,
                Item::Rssi(r) => per[shard_of(&r.uav, n)].push(it),
                Item::Imu(s) => per[shard_of(&s.uav, n)].push(it),
                Item::Gps(s) => per[shard_of(&s.uav, n)].push(it),
                Item::NodePos(_) => {
                    for p in per.iter_mut() {
                        p.push(it.clone());
                    }
                }
                Item::Until { .. } => {}
            }
        }
        if outside > 0 {
            tracing::warn!(outside, radius_m = self.site.radius, "positions outside the site not applied");
        }
        let marks = Arc::new(marks);
        for (tx, v) in self.txs.iter().zip(per) {
            if !v.is_empty() || !marks.is_empty() {
                self.stats.queued.fetch_add(v.len() as i64, Ordering::Relaxed);
                let _ = tx.send(ShardMsg::Items(v, marks.clone())).await;
            }
        }
    }

    /// Nudge every shard (idle flush, heartbeat). Never waits: a busy shard skips the tick.
    pub(crate) fn tick(&self) {
        for tx in &self.txs {
            let _ = tx.try_send(ShardMsg::Tick);
        }
    }

    /// Inputs waiting in the shards' queues.
    pub(crate) fn queue_depth(&self) -> i64 {
        self.stats.queued.load(Ordering::Relaxed)
    }

    /// Apply everything buffered, emit the last fixes, and stop the shards.
    /// (Called once the dispatcher has forwarded every committed batch.)
    pub(crate) async fn finish(self) {
        for tx in &self.txs {
            let _ = tx.send(ShardMsg::Flush).await;
        }
        drop(self.txs);
        let threads = self.threads;
        let _ = tokio::task::spawn_blocking(move || {
            for t in threads {
                let _ = t.join();
            }
        })
        .await;
    }
}

/// The fixes of a scheduler step, and the fixes due that could not be given.
#[derive(Default)]
struct Fixes(Vec<Fix>, Vec<(UavIx, f64, NoFix)>);

impl ScheduleSink for Fixes {
    fn fix(&mut self, t: f64, uav: UavIx, result: &Result<Fix, NoFix>) {
        match result {
            Ok(f) => self.0.push(*f),
            Err(e) => self.1.push((uav, t, e.clone())),
        }
    }
}

struct Shard {
    i: usize,
    sched: Scheduler,
    rx: mpsc::Receiver<ShardMsg>,
    sink: FixSink,
    live: LiveHub,
    metrics: Metrics,
    stats: Arc<PipelineStats>,
    /// The arrival clock of the scheduler: seconds since the shard started.
    started: Instant,
    /// Inputs naming a node this engine does not know.
    unknown: u64,
    /// Queues of the other shards for this shard's channel evidence, and this shard's own.
    peers: Vec<std::sync::mpsc::Sender<Vec<ChannelObs>>>,
    obs_rx: std::sync::mpsc::Receiver<Vec<ChannelObs>>,
    /// [`PipelineConfig::uav_idle_s`], and when idle UAVs were last looked for.
    uav_idle_s: f64,
    last_evict: Instant,
}

impl Shard {
    /// Apply the other shards' channel evidence, and hand them this shard's.
    fn exchange_channel_obs(&mut self) {
        while let Ok(v) = self.obs_rx.try_recv() {
            self.sched.engine_mut().apply_foreign_obs(&v);
        }
        let mine = self.sched.engine_mut().take_shared_obs();
        if !mine.is_empty() {
            for p in &self.peers {
                // A peer that has stopped (shutdown) no longer needs it.
                let _ = p.send(mine.clone());
            }
        }
    }

    /// Intern the names of `item` in this shard's engine; `None` for an unknown node (and for a
    /// watermark, which [`Shard::run`] applies itself).
    fn input(&mut self, item: Item) -> Option<Input> {
        let e = self.sched.engine_mut();
        Some(match item {
            Item::Until { .. } => return None,
            Item::Rssi(r) => {
                let node = e.node_ix(&r.node)?;
                Input::Rssi { t: r.t, uav: e.uav_ix(&r.uav), node, rssi_dbm: r.rssi_dbm }
            }
            Item::Imu(s) => {
                Input::Imu { t: s.t, uav: e.uav_ix(&s.uav), vel: Vector3::new(s.vx, s.vy, s.vz), alt: s.alt }
            }
            Item::Gps(s) => Input::Gps { t: s.t, uav: e.uav_ix(&s.uav), pos: Vector3::new(s.x, s.y, s.z) },
            Item::NodePos(p) => Input::NodePos { t: p.t, node: e.node_ix(&p.node)?, pos: Vector3::new(p.x, p.y, p.z) },
        })
    }

    fn run(mut self) {
        let mut out = Fixes::default();
        let mut last = self.sched.stats;
        let mut last_unknown = 0;
        let mut last_channels: Option<Instant> = None;
        while let Some(msg) = self.rx.blocking_recv() {
            self.stats.heartbeat_ms[self.i].store(now_ms(), Ordering::Relaxed);
            self.exchange_channel_obs();
            let now = self.started.elapsed().as_secs_f64();
            match msg {
                ShardMsg::Node(spec) => {
                    if let Err(e) = self.sched.engine_mut().upsert_node(&spec) {
                        tracing::warn!(error = %e, "engine refused a node declaration");
                    }
                }
                ShardMsg::Items(items, marks) => {
                    self.stats.queued.fetch_sub(items.len() as i64, Ordering::Relaxed);
                    for it in items {
                        if let Item::Until { uavs, t, .. } = &it {
                            for uav in uavs {
                                let u = self.sched.engine_mut().uav_ix(uav);
                                self.sched.mark(Source::Uav(u), *t, now);
                            }
                            continue;
                        }
                        match self.input(it) {
                            Some(input) => {
                                self.sched.offer(input, Source::of(&input), now);
                            }
                            None => self.unknown += 1,
                        }
                    }
                    for (node, t) in marks.iter() {
                        if let Some(n) = self.sched.engine().node_ix(node) {
                            self.sched.mark(Source::Node(n), *t, now);
                        }
                    }
                    self.sched.advance(now, &mut out);
                }
                ShardMsg::Tick => self.sched.advance(now, &mut out),
                ShardMsg::Flush => self.sched.flush(&mut out),
            }
            let s = self.sched.stats;
            if s.late > last.late {
                // Stored but not applied: behind the release point.
                self.metrics.reports_rejected("too_late", s.late - last.late);
            }
            self.stats.late.fetch_add(s.late - last.late, Ordering::Relaxed);
            let refused = s.refused - last.refused + self.unknown - last_unknown;
            self.stats.refused.fetch_add(refused, Ordering::Relaxed);
            last = s;
            last_unknown = self.unknown;
            self.record_status(&out);
            out.1.clear();
            if !out.0.is_empty() {
                self.publish(&mut out.0);
            }
            if self.last_evict.elapsed() >= EVICT_EVERY {
                self.last_evict = Instant::now();
                self.evict_idle();
            }
            if last_channels.is_none_or(|t| t.elapsed() >= CHANNEL_PUBLISH_EVERY) {
                last_channels = Some(Instant::now());
                self.publish_channels();
                self.publish_innovations();
            }
        }
        self.publish_channels();
    }

    /// Evict the UAVs idle for `uav_idle_s` ([`Scheduler::evict_idle`]): their status goes too.
    fn evict_idle(&mut self) {
        let gone = self.sched.evict_idle(self.uav_idle_s);
        if gone.is_empty() {
            return;
        }
        tracing::debug!(shard = self.i, evicted = gone.len(), "idle UAVs evicted");
        self.metrics.uavs_evicted(gone.len() as u64);
        let mut map = self.stats.uav_status.lock().unwrap_or_else(PoisonError::into_inner);
        for name in &gone {
            map.remove(name);
        }
    }

    /// The status of every UAV a fix was due for in this step, and the no-fix counters.
    fn record_status(&self, out: &Fixes) {
        if out.0.is_empty() && out.1.is_empty() {
            return;
        }
        let engine = self.sched.engine();
        let mut map = self.stats.uav_status.lock().unwrap_or_else(PoisonError::into_inner);
        for f in &out.0 {
            let Some(name) = engine.uav_name(f.uav) else { continue };
            let s = status_entry(&mut map, name, f.t);
            if f.t >= s.t {
                (s.t, s.fix, s.reason, s.detail) = (f.t, true, None, None);
            }
            s.last_fix_t = Some(s.last_fix_t.map_or(f.t, |l| l.max(f.t)));
        }
        for (uav, t, why) in &out.1 {
            self.metrics.no_fix(why.code(), 1);
            let Some(name) = engine.uav_name(*uav) else { continue };
            let s = status_entry(&mut map, name, *t);
            if *t >= s.t {
                (s.t, s.fix, s.reason, s.detail) = (*t, false, Some(why.code()), Some(why.to_string()));
            }
        }
    }

    /// Refresh the whiteness check of this shard's UAVs in their status.
    fn publish_innovations(&self) {
        let engine = self.sched.engine();
        let mut map = self.stats.uav_status.lock().unwrap_or_else(PoisonError::into_inner);
        for ix in 0..engine.uavs_seen() {
            let ix = ix as UavIx;
            if let (Some(name), Some(i)) = (engine.uav_name(ix), engine.uav_innovations(ix))
                && let Some(s) = map.get_mut(name)
            {
                s.set_innovations(&i);
            }
        }
    }

    fn publish_channels(&self) {
        let out = self.sched.engine().nodes().channel_summaries();
        if let Some(slot) = self.stats.channels.get(self.i) {
            *slot.lock().unwrap_or_else(PoisonError::into_inner) = out;
        }
    }

    fn publish(&mut self, fixes: &mut Vec<Fix>) {
        let engine = self.sched.engine();
        let records: Vec<FixRecord> = fixes
            .drain(..)
            .filter_map(|f| {
                let uav = engine.uav_name(f.uav)?.to_owned();
                let cov = f.cov6();
                let finite = f.pos.iter().chain(cov.iter()).all(|v| v.is_finite()) && f.gdop.is_finite();
                if !finite {
                    tracing::warn!(uav, t = f.t, "engine produced a non-finite fix; dropped");
                    return None;
                }
                Some(FixRecord {
                    uav,
                    t: f.t,
                    pos: [f.pos.x, f.pos.y, f.pos.z],
                    cov,
                    method: f.method.name().to_owned(),
                    links: f.links,
                    gdop: f.gdop,
                    vel: f.velocity.map(|(v, _)| [v.x, v.y, v.z]),
                    vel_cov: f.velocity.map(|(_, c)| crate::engine::cov6(&c)),
                })
            })
            .collect();
        self.stats.fixes.fetch_add(records.len() as u64, Ordering::Relaxed);
        self.metrics.fixes_emitted(records.len() as u64);
        for r in &records {
            self.live.publish(r);
        }
        self.sink.store(records);
    }
}
