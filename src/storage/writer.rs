//! The single database writer: group commit.
//!
//! Every ingestion request hands its (already validated) batch to [`WriterHandle::commit`] and
//! waits for the acknowledgement. The writer task takes the first job waiting, then every other
//! job already queued (up to [`MAX_GROUP_ROWS`] rows), writes them all in ONE transaction with
//! multi-row `INSERT`s, commits, and only then acknowledges each job. So a `200` means committed,
//! and one fsync serves every concurrent request. Committed batches are then forwarded, in commit
//! order, to the engine (through the `committed` channel), so the engine sees exactly the order
//! of the database's rowids.
//!
//! Fixes produced by the engine arrive on a separate unbounded channel ([`FixSink`]): the engine
//! must never block on the writer while the writer blocks on the engine.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use sqlx::Connection;
use sqlx::sqlite::SqliteConnection;
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use super::insert::{insert_chunked, sql};
use super::{FixRecord, NodeRecord, StorageError, Store};
use crate::model::{GpsFix, ImuSample, NodePosition, NodeSpec, RssiReport};

/// Most rows gathered into one transaction.
pub const MAX_GROUP_ROWS: usize = 200_000;
/// Most raw rows one retention step deletes per table (keeps each transaction short).
pub const RETAIN_STEP_ROWS: i64 = 50_000;

/// One validated ingestion batch.
#[derive(Debug, Clone, PartialEq)]
pub enum Batch {
    Reports(Vec<RssiReport>),
    Imu(Vec<ImuSample>),
    Gps(Vec<GpsFix>),
    NodePositions(Vec<NodePosition>),
    Node(NodeSpec),
    /// No rows: the senders of `nodes` and `uavs` have sent everything up to `t` (a batch's
    /// `until`), forwarded in commit order right behind the batch it belongs to.
    Until {
        nodes: Vec<String>,
        uavs: Vec<String>,
        t: f64,
    },
}

impl Batch {
    /// Rows this batch writes.
    pub fn rows(&self) -> usize {
        match self {
            Batch::Reports(v) => v.len(),
            Batch::Imu(v) => v.len(),
            Batch::Gps(v) => v.len(),
            Batch::NodePositions(v) => v.len(),
            Batch::Node(_) => 1,
            Batch::Until { .. } => 0,
        }
    }
}

/// What the writer forwards after each commit: the batches in commit order and the timing.
#[derive(Debug)]
pub struct Committed {
    pub batches: Vec<Batch>,
    pub rows: u64,
    pub seconds: f64,
}

enum Job {
    Write(Batch, oneshot::Sender<Result<(), StorageError>>),
    Retain(f64, oneshot::Sender<Result<u64, StorageError>>),
}

/// The request side of the writer (cheap to clone).
#[derive(Debug, Clone)]
pub struct WriterHandle {
    jobs: mpsc::Sender<Job>,
    health: Arc<WriterHealth>,
}

/// What `/healthz` needs to know of the writer: whether its last commit failed (and why), and
/// since when it has been busy with the write in progress.
#[derive(Debug, Default)]
pub struct WriterHealth(Mutex<HealthState>);

#[derive(Debug, Default)]
struct HealthState {
    busy_since: Option<Instant>,
    /// The last write failed: its error, and whether it was a full disk (`SQLITE_FULL`).
    failed: Option<(String, bool)>,
}

/// Why the writer is not healthy.
#[derive(Debug, Clone, PartialEq)]
pub enum WriterProblem {
    /// The last commit failed with this error.
    CommitFailed(String),
    /// The last commit failed because the disk (or `--max-db-bytes`) is full.
    Full,
    /// A write has been in progress for this long (s), longer than allowed.
    Overdue(f64),
}

impl std::fmt::Display for WriterProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WriterProblem::CommitFailed(e) => write!(f, "the last commit failed: {e}"),
            WriterProblem::Full => f.write_str("the last commit failed: the database or its disk is full"),
            WriterProblem::Overdue(s) => {
                write!(f, "a commit has been in progress for {s:.1} s (the disk, or the engine behind it, is stalled)")
            }
        }
    }
}

impl WriterHealth {
    fn lock(&self) -> std::sync::MutexGuard<'_, HealthState> {
        self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The writer took work (a group of jobs, or fixes): busy until [`WriterHealth::finish`].
    fn start(&self) {
        self.lock().busy_since.get_or_insert_with(Instant::now);
    }

    /// The work taken is done (written and forwarded to the engine).
    fn finish(&self) {
        self.lock().busy_since = None;
    }

    /// The outcome of one write: `Ok` clears a previous failure.
    fn record(&self, r: Result<(), &StorageError>) {
        self.lock().failed = r.err().map(|e| (e.to_string(), e.is_full()));
    }

    /// The writer's problem, if any; a write in progress for more than `overdue` is one.
    pub fn problem(&self, overdue: Duration) -> Option<WriterProblem> {
        let g = self.lock();
        if let Some(since) = g.busy_since
            && since.elapsed() > overdue
        {
            return Some(WriterProblem::Overdue(since.elapsed().as_secs_f64()));
        }
        match &g.failed {
            Some((_, true)) => Some(WriterProblem::Full),
            Some((e, false)) => Some(WriterProblem::CommitFailed(e.clone())),
            None => None,
        }
    }
}

impl std::fmt::Debug for Job {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Job")
    }
}

impl WriterHandle {
    /// Write `batch` and wait until it is committed.
    pub async fn commit(&self, batch: Batch) -> Result<(), StorageError> {
        let (tx, rx) = oneshot::channel();
        self.jobs.send(Job::Write(batch, tx)).await.map_err(|_| StorageError::WriterGone)?;
        rx.await.map_err(|_| StorageError::WriterGone)?
    }

    /// Write `batch`, queue `then` (a [`Batch::Until`]) right behind it, and wait until `batch`
    /// is committed (not `then`: it writes nothing).
    pub async fn commit_then(&self, batch: Batch, then: Option<Batch>) -> Result<(), StorageError> {
        let (tx, rx) = oneshot::channel();
        self.jobs.send(Job::Write(batch, tx)).await.map_err(|_| StorageError::WriterGone)?;
        if let Some(b) = then {
            let (tx2, _) = oneshot::channel();
            self.jobs.send(Job::Write(b, tx2)).await.map_err(|_| StorageError::WriterGone)?;
        }
        rx.await.map_err(|_| StorageError::WriterGone)?
    }

    /// Delete up to [`RETAIN_STEP_ROWS`] raw rows per table older than `cutoff`; returns how many.
    pub async fn retain(&self, cutoff: f64) -> Result<u64, StorageError> {
        let (tx, rx) = oneshot::channel();
        self.jobs.send(Job::Retain(cutoff, tx)).await.map_err(|_| StorageError::WriterGone)?;
        rx.await.map_err(|_| StorageError::WriterGone)?
    }

    /// Jobs waiting for the writer.
    pub fn queued(&self) -> usize {
        self.jobs.max_capacity() - self.jobs.capacity()
    }

    /// The writer's health (last commit, write in progress).
    pub fn health(&self) -> &WriterHealth {
        &self.health
    }
}

/// Where the engine sends fixes to be stored (usable from any thread; never blocks).
#[derive(Debug, Clone)]
pub struct FixSink(mpsc::UnboundedSender<Vec<FixRecord>>);

impl FixSink {
    pub fn store(&self, fixes: Vec<FixRecord>) {
        if !fixes.is_empty() {
            // Only fails once the writer has finished, i.e. after shutdown: nothing to do then.
            let _ = self.0.send(fixes);
        }
    }
}

/// The writer task's state.
pub struct Writer {
    conn: SqliteConnection,
    jobs: mpsc::Receiver<Job>,
    fixes: mpsc::UnboundedReceiver<Vec<FixRecord>>,
    committed: mpsc::Sender<Committed>,
    uav_ids: HashMap<String, i64>,
    node_ids: HashMap<String, i64>,
    health: Arc<WriterHealth>,
    /// To check before each commit that the database file is still there.
    store: Store,
}

impl Writer {
    /// Connect the writer; returns it with its request handle and the fix sink.
    /// `committed` receives every committed group (bounded: back-pressure on ingestion).
    pub async fn connect(
        store: &Store,
        queue: usize,
        committed: mpsc::Sender<Committed>,
    ) -> Result<(Self, WriterHandle, FixSink), StorageError> {
        use sqlx::ConnectOptions;
        let mut conn = store.options.connect().await?;
        if let Some(pages) = store.max_pages {
            // The cap of `--max-db-bytes`: beyond it SQLite refuses writes with SQLITE_FULL.
            sqlx::query(sqlx::AssertSqlSafe(format!("PRAGMA max_page_count = {pages}"))).execute(&mut conn).await?;
        }
        let uav_ids = sqlx::query_as::<_, (String, i64)>("SELECT name, id FROM uavs")
            .fetch_all(&mut conn)
            .await?
            .into_iter()
            .collect();
        let node_ids = sqlx::query_as::<_, (String, i64)>("SELECT name, id FROM nodes")
            .fetch_all(&mut conn)
            .await?
            .into_iter()
            .collect();
        let (jobs_tx, jobs) = mpsc::channel(queue.max(1));
        let (fix_tx, fixes) = mpsc::unbounded_channel();
        let health = Arc::new(WriterHealth::default());
        let w = Self { conn, jobs, fixes, committed, uav_ids, node_ids, health: health.clone(), store: store.clone() };
        Ok((w, WriterHandle { jobs: jobs_tx, health }, FixSink(fix_tx)))
    }

    /// Run until `stop`; then commit every job already queued, refuse new ones, and keep
    /// storing fixes until every [`FixSink`] is dropped (the engine has flushed).
    pub async fn run(mut self, stop: CancellationToken) {
        loop {
            let first = tokio::select! {
                biased;
                j = self.jobs.recv() => match j { Some(j) => Some(j), None => break },
                f = self.fixes.recv() => { if let Some(f) = f { self.write_fixes(f).await; } continue; }
                _ = stop.cancelled() => break,
            };
            let mut jobs: Vec<Job> = first.into_iter().collect();
            self.gather(&mut jobs);
            self.process(jobs).await;
        }
        self.jobs.close();
        loop {
            let mut jobs = Vec::new();
            self.gather(&mut jobs);
            if jobs.is_empty() {
                break;
            }
            self.process(jobs).await;
        }
        // Dropping `committed` tells the engine no more input comes: it flushes and drops its sinks.
        let (dummy, _) = mpsc::channel(1);
        drop(std::mem::replace(&mut self.committed, dummy));
        while let Some(f) = self.fixes.recv().await {
            self.write_fixes(f).await;
        }
        let _ = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)").execute(&mut self.conn).await;
        let _ = self.conn.close().await;
    }

    fn gather(&mut self, jobs: &mut Vec<Job>) {
        let mut rows: usize = jobs.iter().map(job_rows).sum();
        while rows < MAX_GROUP_ROWS {
            match self.jobs.try_recv() {
                Ok(j) => {
                    rows += job_rows(&j);
                    jobs.push(j);
                }
                Err(_) => break,
            }
        }
    }

    /// Write `jobs`, acknowledge them, forward them to the engine; the writer counts as busy
    /// (`/healthz`'s overdue commit) from the start until they are forwarded.
    async fn process(&mut self, jobs: Vec<Job>) {
        self.health.start();
        self.process_inner(jobs).await;
        self.health.finish();
    }

    async fn process_inner(&mut self, jobs: Vec<Job>) {
        let mut writes = Vec::with_capacity(jobs.len());
        for j in jobs {
            match j {
                Job::Write(b, ack) => writes.push((b, ack)),
                Job::Retain(cutoff, ack) => {
                    let r = self.retain(cutoff).await;
                    self.health.record(r.as_ref().map(|_| ()));
                    let _ = ack.send(r);
                }
            }
        }
        if writes.is_empty() {
            return;
        }
        let start = Instant::now();
        let batches: Vec<&Batch> = writes.iter().map(|(b, _)| b).collect();
        let nothing_to_write = batches.iter().all(|b| matches!(b, Batch::Until { .. }));
        let written = if nothing_to_write {
            Ok(())
        } else {
            let w = self.write_group(&batches).await;
            self.health.record(w.as_ref().map(|_| ()));
            w
        };
        match written {
            Ok(()) => {
                let seconds = start.elapsed().as_secs_f64();
                let rows = batches.iter().map(|b| b.rows() as u64).sum();
                let mut done = Vec::with_capacity(writes.len());
                for (b, ack) in writes {
                    let _ = ack.send(Ok(()));
                    done.push(b);
                }
                let _ = self.committed.send(Committed { batches: done, rows, seconds }).await;
            }
            Err(e) => {
                // One bad batch must not fail the others: retry each on its own.
                tracing::warn!(error = %e, "group commit failed; retrying batch by batch");
                for (b, ack) in writes {
                    let start = Instant::now();
                    let w = self.write_group(&[&b]).await;
                    self.health.record(w.as_ref().map(|_| ()));
                    match w {
                        Ok(()) => {
                            let _ = ack.send(Ok(()));
                            let c = Committed { rows: b.rows() as u64, batches: vec![b], seconds: elapsed(start) };
                            let _ = self.committed.send(c).await;
                        }
                        Err(e) => {
                            tracing::error!(error = %e, "batch commit failed");
                            let _ = ack.send(Err(e));
                        }
                    }
                }
            }
        }
    }

    async fn write_group(&mut self, batches: &[&Batch]) -> Result<(), StorageError> {
        // SQLite would commit into a deleted file (its descriptor stays open) and acknowledge
        // data that is lost at the next start: refuse instead (one `stat` per group commit).
        if let Some(problem) = self.store.file_problem() {
            return Err(StorageError::FileGone(problem));
        }
        let mut tx = self.conn.begin().await?;
        let mut new_uavs: HashMap<String, i64> = HashMap::new();
        let mut new_nodes: HashMap<String, i64> = HashMap::new();
        // The rows of every batch of the group, per table, in batch order: each table then takes
        // a few large multi-row INSERTs for the whole group instead of a tail of small ones per
        // batch (a 500-report batch alone needed 1 × 256 + 3 × 64 + 3 × 16 + 1 × 4 statements).
        let mut rssi = Vec::new();
        let mut imu = Vec::new();
        let mut pos = Vec::new();
        let mut gps = Vec::new();
        for b in batches {
            match b {
                Batch::Node(spec) => {
                    let r = NodeRecord::from_spec(spec);
                    let id: i64 = sqlx::query_scalar(
                        "INSERT INTO nodes (name, x, y, z, moving, p0_dbm, gamma, updated_at)
                         VALUES (?, ?, ?, ?, ?, ?, ?, unixepoch('subsec'))
                         ON CONFLICT (name) DO UPDATE SET x = excluded.x, y = excluded.y, z = excluded.z,
                           moving = excluded.moving, p0_dbm = excluded.p0_dbm, gamma = excluded.gamma,
                           updated_at = excluded.updated_at
                         RETURNING id",
                    )
                    .bind(&r.node)
                    .bind(r.x)
                    .bind(r.y)
                    .bind(r.z)
                    .bind(r.moving)
                    .bind(r.p0_dbm)
                    .bind(r.gamma)
                    .fetch_one(&mut *tx)
                    .await?;
                    new_nodes.insert(r.node, id);
                }
                Batch::Until { .. } => {}
                Batch::Reports(v) => {
                    rssi.reserve(v.len());
                    for r in v {
                        let u = uav_id(&mut tx, &self.uav_ids, &mut new_uavs, &r.uav).await?;
                        let n = node_id(&self.node_ids, &new_nodes, &r.node)?;
                        rssi.push((r.t, u, n, r.rssi_dbm));
                    }
                }
                Batch::Imu(v) => {
                    imu.reserve(v.len());
                    for s in v {
                        let u = uav_id(&mut tx, &self.uav_ids, &mut new_uavs, &s.uav).await?;
                        imu.push((s.t, u, s.vx, s.vy, s.vz, s.alt));
                    }
                }
                Batch::Gps(v) => {
                    for s in v {
                        let u = uav_id(&mut tx, &self.uav_ids, &mut new_uavs, &s.uav).await?;
                        gps.push((s.t, u, s.x, s.y, s.z));
                    }
                }
                Batch::NodePositions(v) => {
                    for p in v {
                        pos.push((p.t, node_id(&self.node_ids, &new_nodes, &p.node)?, p.x, p.y, p.z));
                    }
                }
            }
        }
        insert_chunked(&mut tx, &sql::RSSI, &rssi, |q, r| q.bind(r.0).bind(r.1).bind(r.2).bind(r.3)).await?;
        insert_chunked(&mut tx, &sql::IMU, &imu, |q, r| q.bind(r.0).bind(r.1).bind(r.2).bind(r.3).bind(r.4).bind(r.5))
            .await?;
        insert_chunked(&mut tx, &sql::NODE_POS, &pos, |q, r| q.bind(r.0).bind(r.1).bind(r.2).bind(r.3).bind(r.4))
            .await?;
        insert_chunked(&mut tx, &sql::GPS, &gps, |q, r| q.bind(r.0).bind(r.1).bind(r.2).bind(r.3).bind(r.4)).await?;
        tx.commit().await?;
        self.uav_ids.extend(new_uavs);
        self.node_ids.extend(new_nodes);
        Ok(())
    }

    async fn write_fixes(&mut self, mut fixes: Vec<FixRecord>) {
        while let Ok(more) = self.fixes.try_recv() {
            fixes.extend(more);
        }
        self.health.start();
        let r: Result<(), StorageError> = async {
            let mut tx = self.conn.begin().await?;
            let mut new_uavs = HashMap::new();
            let mut rows = Vec::with_capacity(fixes.len());
            for f in &fixes {
                let u = uav_id(&mut tx, &self.uav_ids, &mut new_uavs, &f.uav).await?;
                rows.push((u, f));
            }
            insert_chunked(&mut tx, &sql::FIX, &rows, |mut q, (u, f)| {
                q = q.bind(*u).bind(f.t).bind(f.pos[0]).bind(f.pos[1]).bind(f.pos[2]);
                for c in f.cov {
                    q = q.bind(c);
                }
                q.bind(f.method.clone()).bind(f.links as i64).bind(f.gdop)
            })
            .await?;
            tx.commit().await?;
            self.uav_ids.extend(new_uavs);
            Ok(())
        }
        .await;
        self.health.record(r.as_ref().map(|_| ()));
        self.health.finish();
        if let Err(e) = r {
            tracing::error!(error = %e, fixes = fixes.len(), "storing fixes failed");
        }
    }

    async fn retain(&mut self, cutoff: f64) -> Result<u64, StorageError> {
        let mut deleted = 0;
        for q in [
            "DELETE FROM rssi WHERE rowid IN (SELECT rowid FROM rssi WHERE t < ? LIMIT ?)",
            "DELETE FROM imu WHERE rowid IN (SELECT rowid FROM imu WHERE t < ? LIMIT ?)",
            "DELETE FROM node_positions WHERE rowid IN (SELECT rowid FROM node_positions WHERE t < ? LIMIT ?)",
        ] {
            deleted +=
                sqlx::query(q).bind(cutoff).bind(RETAIN_STEP_ROWS).execute(&mut self.conn).await?.rows_affected();
        }
        Ok(deleted)
    }
}

fn elapsed(start: Instant) -> f64 {
    start.elapsed().as_secs_f64()
}

fn job_rows(j: &Job) -> usize {
    match j {
        Job::Write(b, _) => b.rows(),
        Job::Retain(..) => 1,
    }
}

async fn uav_id(
    conn: &mut SqliteConnection,
    known: &HashMap<String, i64>,
    new: &mut HashMap<String, i64>,
    name: &str,
) -> Result<i64, StorageError> {
    if let Some(&id) = known.get(name).or_else(|| new.get(name)) {
        return Ok(id);
    }
    let id: i64 =
        sqlx::query_scalar("INSERT INTO uavs (name) VALUES (?) RETURNING id").bind(name).fetch_one(conn).await?;
    new.insert(name.to_owned(), id);
    Ok(id)
}

fn node_id(known: &HashMap<String, i64>, new: &HashMap<String, i64>, name: &str) -> Result<i64, StorageError> {
    known.get(name).or_else(|| new.get(name)).copied().ok_or_else(|| StorageError::UnknownNode(name.to_owned()))
}
