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
//! must never block on the writer while the writer blocks on the engine. The writer stores them
//! in rounds, every [`FIX_WRITE_EVERY`], not as they come: the `fixes` table is keyed by (UAV, t),
//! so a write touches one page per UAV, and a write per engine step (10 a second) rewrote every
//! UAV's page ten times a second. A round's fixes, sorted by UAV, ride along in the next group
//! commits, at most [`FIX_ROWS_PER_GROUP`] in each, so that no batch waits behind a transaction of
//! fixes (one of 600 fixes took 20–40 ms: it was the p99 of the acknowledgement latency) and no
//! fsync is spent on them alone; when no batch comes, they are written on their own
//! [`FIX_WRITE_EVERY`] later. Live fixes wait for none of it (the engine publishes them
//! itself). Fixes are derived data: after a crash, the ones not yet written are recomputed by
//! the restart's resume from the stored inputs.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use sqlx::Connection;
use sqlx::postgres::PgPool;
use sqlx::sqlite::SqliteConnection;
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use super::{FixRecord, NodeRecord, StorageError, Store};
use crate::model::{GpsFix, ImuSample, NodePosition, NodeSpec, RssiReport};

/// Most rows gathered into one transaction.
pub const MAX_GROUP_ROWS: usize = 200_000;
/// Most rows one retention step deletes per table (per UAV for fixes; keeps each step short).
pub const RETAIN_STEP_ROWS: i64 = 50_000;

/// What one retention step deletes: rows older than each cutoff (a time, s), `None` keeps them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Retention {
    /// Raw inputs: reports, IMU samples, node positions, GPS.
    pub raw_before: Option<f64>,
    /// Stored fixes (the tracks).
    pub fixes_before: Option<f64>,
}
/// A report row: (t, UAV id, node id, RSSI).
pub(crate) type RssiRow = (f64, i64, i64, f64);
/// An IMU row: (t, UAV id, vx, vy, vz, altitude).
pub(crate) type ImuRow = (f64, i64, f64, f64, f64, Option<f64>);
/// A position row of [`XyzTable`]: (t, UAV or node id, x, y, z).
pub(crate) type XyzRow = (f64, i64, f64, f64, f64);

/// The tables of (t, id, x, y, z) rows.
#[derive(Debug, Clone, Copy)]
pub(crate) enum XyzTable {
    Gps,
    NodePositions,
}

/// What the writer does in the database, per backend (`storage::sqlite`, `storage::postgres`):
/// each call runs on a connection, inside the group's transaction where there is one. The
/// writer's logic (grouping, batch ids, duplicates, fix rounds) is the same for both.
pub(crate) trait WriteTx {
    /// The answer stored for batch id `key`, unless older than `retention_s`.
    async fn lookup(&mut self, key: &str, retention_s: f64) -> Result<Option<StoredAnswer>, StorageError>;
    /// Declare (or re-declare) a node; its id.
    async fn upsert_node(&mut self, r: &NodeRecord) -> Result<i64, StorageError>;
    /// Register a UAV (or find it, when another writer registered it first); its id.
    async fn insert_uav(&mut self, name: &str) -> Result<i64, StorageError>;
    /// The id of a node another writer declared (`None`: not declared).
    async fn node_id(&mut self, name: &str) -> Result<Option<i64>, StorageError>;
    /// Set (or with `None` remove) a UAV's MAVLink system id.
    async fn set_sysid(&mut self, uav: i64, sysid: Option<u8>) -> Result<(), StorageError>;
    /// Insert reports, in order, ignoring those already stored; (t, UAV, node) of those inserted.
    async fn insert_rssi(&mut self, rows: &[RssiRow]) -> Result<Vec<(f64, i64, i64)>, StorageError>;
    async fn insert_imu(&mut self, rows: &[ImuRow]) -> Result<(), StorageError>;
    async fn insert_xyz(&mut self, table: XyzTable, rows: &[XyzRow]) -> Result<(), StorageError>;
    /// Insert fixes (UAV id, fix), ignoring any already stored for that UAV and time.
    async fn insert_fixes(&mut self, rows: &[(i64, &FixRecord)]) -> Result<(), StorageError>;
    async fn insert_batch_id(
        &mut self,
        key: &str,
        fingerprint: &str,
        accepted: i64,
        duplicates: i64,
    ) -> Result<(), StorageError>;
    async fn prune_batch_ids(&mut self, older_than_s: f64) -> Result<(), StorageError>;
    /// One retention step of the raw tables: at most `step` rows of each older than `cutoff`.
    async fn retain_raw(&mut self, cutoff: f64, step: i64) -> Result<u64, StorageError>;
    /// One retention step of `fixes`: at most about `step` rows older than `cutoff`.
    async fn retain_fixes(&mut self, cutoff: f64, step: i64) -> Result<u64, StorageError>;
}

/// The statements both backends run alike, in SQLite's dialect (PostgreSQL's impl translates
/// them once with [`super::dialect::pg`]).
pub(crate) mod stmt {
    pub(crate) const LOOKUP: &str = "SELECT fingerprint, accepted, duplicates FROM batch_ids
         WHERE key = ? AND created_at >= unixepoch('subsec') - ?";
    pub(crate) const UPSERT_NODE: &str = "INSERT INTO nodes (name, x, y, z, moving, p0_dbm, gamma, updated_at)
         VALUES (?, ?, ?, ?, ?, ?, ?, unixepoch('subsec'))
         ON CONFLICT (name) DO UPDATE SET x = excluded.x, y = excluded.y, z = excluded.z,
           moving = excluded.moving, p0_dbm = excluded.p0_dbm, gamma = excluded.gamma,
           updated_at = excluded.updated_at
         RETURNING id";
    /// Several writers may share one database (the cluster's workers on PostgreSQL): a UAV
    /// another one registered first is found, not an error.
    pub(crate) const INSERT_UAV: &str =
        "INSERT INTO uavs (name) VALUES (?) ON CONFLICT (name) DO UPDATE SET name = excluded.name RETURNING id";
    pub(crate) const NODE_ID: &str = "SELECT id FROM nodes WHERE name = ?";
    pub(crate) const SET_SYSID: &str =
        "INSERT INTO uav_mavlink (uav_id, sysid, updated_at) VALUES (?, ?, unixepoch('subsec'))
         ON CONFLICT (uav_id) DO UPDATE SET sysid = excluded.sysid, updated_at = excluded.updated_at";
    pub(crate) const DELETE_SYSID: &str = "DELETE FROM uav_mavlink WHERE uav_id = ?";
    pub(crate) const INSERT_BATCH_ID: &str =
        "INSERT INTO batch_ids (key, fingerprint, accepted, duplicates, created_at)
         VALUES (?, ?, ?, ?, unixepoch('subsec'))";
    pub(crate) const PRUNE_BATCH_IDS: &str = "DELETE FROM batch_ids WHERE created_at < unixepoch('subsec') - ?";
    /// One retention step of each raw table, along its commit order.
    pub(crate) const RETAIN_RSSI: &str = "DELETE FROM rssi WHERE rowid IN (SELECT rowid FROM rssi WHERE t < ? LIMIT ?)";
    pub(crate) const RETAIN_IMU: &str = "DELETE FROM imu WHERE rowid IN (SELECT rowid FROM imu WHERE t < ? LIMIT ?)";
    pub(crate) const RETAIN_NODE_POSITIONS: &str =
        "DELETE FROM node_positions WHERE rowid IN (SELECT rowid FROM node_positions WHERE t < ? LIMIT ?)";
    pub(crate) const RETAIN_GPS: &str = "DELETE FROM gps WHERE rowid IN (SELECT rowid FROM gps WHERE t < ? LIMIT ?)";
}

/// The [`WriteTx`] methods both backends implement alike, over the statements of [`stmt`]:
/// `$sql!(NAME)` gives the backend's text of `stmt::NAME`.
macro_rules! shared_write_tx {
    ($sql:ident) => {
        async fn lookup(&mut self, key: &str, retention_s: f64) -> Result<Option<StoredAnswer>, StorageError> {
            let row: Option<(String, i64, i64)> =
                sqlx::query_as($sql!(LOOKUP)).bind(key).bind(retention_s).fetch_optional(&mut *self).await?;
            Ok(row.map(|(fingerprint, a, d)| StoredAnswer {
                fingerprint,
                accepted: usize::try_from(a).unwrap_or(0),
                duplicates: usize::try_from(d).unwrap_or(0),
            }))
        }

        async fn upsert_node(&mut self, r: &NodeRecord) -> Result<i64, StorageError> {
            Ok(sqlx::query_scalar($sql!(UPSERT_NODE))
                .bind(&r.node)
                .bind(r.x)
                .bind(r.y)
                .bind(r.z)
                .bind(r.moving)
                .bind(r.p0_dbm)
                .bind(r.gamma)
                .fetch_one(&mut *self)
                .await?)
        }

        async fn insert_uav(&mut self, name: &str) -> Result<i64, StorageError> {
            Ok(sqlx::query_scalar($sql!(INSERT_UAV)).bind(name).fetch_one(&mut *self).await?)
        }

        async fn node_id(&mut self, name: &str) -> Result<Option<i64>, StorageError> {
            Ok(sqlx::query_scalar($sql!(NODE_ID)).bind(name).fetch_optional(&mut *self).await?)
        }

        async fn set_sysid(&mut self, uav: i64, sysid: Option<u8>) -> Result<(), StorageError> {
            match sysid {
                Some(s) => sqlx::query($sql!(SET_SYSID)).bind(uav).bind(i64::from(s)).execute(&mut *self).await?,
                None => sqlx::query($sql!(DELETE_SYSID)).bind(uav).execute(&mut *self).await?,
            };
            Ok(())
        }

        async fn insert_batch_id(
            &mut self,
            key: &str,
            fingerprint: &str,
            accepted: i64,
            duplicates: i64,
        ) -> Result<(), StorageError> {
            sqlx::query($sql!(INSERT_BATCH_ID))
                .bind(key)
                .bind(fingerprint)
                .bind(accepted)
                .bind(duplicates)
                .execute(&mut *self)
                .await?;
            Ok(())
        }

        async fn prune_batch_ids(&mut self, older_than_s: f64) -> Result<(), StorageError> {
            sqlx::query($sql!(PRUNE_BATCH_IDS)).bind(older_than_s).execute(&mut *self).await?;
            Ok(())
        }

        async fn retain_raw(&mut self, cutoff: f64, step: i64) -> Result<u64, StorageError> {
            let mut deleted = 0;
            for q in [$sql!(RETAIN_RSSI), $sql!(RETAIN_IMU), $sql!(RETAIN_NODE_POSITIONS), $sql!(RETAIN_GPS)] {
                deleted += sqlx::query(q).bind(cutoff).bind(step).execute(&mut *self).await?.rows_affected();
            }
            Ok(deleted)
        }
    };
}
pub(crate) use shared_write_tx;

/// The writer's connection: SQLite's own, or a pool of one to PostgreSQL (which reconnects
/// after the server restarts).
enum WriterConn {
    Sqlite(SqliteConnection),
    Postgres(PgPool),
}

/// Run `$body` with `$tx` bound to a connection inside a transaction of `$conn`, and commit.
macro_rules! in_tx {
    ($conn:expr, $tx:ident => $body:expr) => {
        match $conn {
            WriterConn::Sqlite(c) => {
                let mut t = c.begin().await?;
                let $tx: &mut SqliteConnection = &mut *t;
                let r = $body;
                t.commit().await?;
                r
            }
            WriterConn::Postgres(p) => {
                let mut t = p.begin().await?;
                let $tx: &mut sqlx::PgConnection = &mut *t;
                let r = $body;
                t.commit().await?;
                r
            }
        }
    };
}

/// Run `$body` with `$c` bound to a connection of `$conn`, outside a transaction.
macro_rules! on_conn {
    ($conn:expr, $c:ident => $body:expr) => {
        match $conn {
            WriterConn::Sqlite(conn) => {
                let $c: &mut SqliteConnection = conn;
                $body
            }
            WriterConn::Postgres(p) => {
                let mut conn = p.acquire().await?;
                let $c: &mut sqlx::PgConnection = &mut *conn;
                $body
            }
        }
    };
}

/// How long the answer of a batch with a batch id is kept (`batch_ids`, migration 0003): a
/// retry within this time gets the first answer and stores nothing again.
pub const BATCH_ID_RETENTION_S: f64 = 86_400.0;
/// How often (at most) the writer deletes expired batch ids.
const BATCH_ID_PRUNE_EVERY: Duration = Duration::from_secs(60);
/// How often the writer stores the fixes the engine has sent (see the module doc).
pub const FIX_WRITE_EVERY: Duration = Duration::from_millis(250);
/// Most fixes of a round added to one group commit (see the module doc).
pub const FIX_ROWS_PER_GROUP: usize = 64;
/// Most fixes in one transaction of fixes alone.
const FIX_ROWS_ALONE: usize = 4_096;
/// How long the writer waits for its PostgreSQL connection before the group fails (503).
const PG_ACQUIRE_TIMEOUT: Duration = Duration::from_secs(2);
/// How often [`checkpoint`] copies the WAL into the database file.
pub const CHECKPOINT_EVERY: Duration = Duration::from_millis(500);
/// The writer's own automatic checkpoint, a backstop for when [`checkpoint`] falls behind:
/// WAL pages (4 KiB) before a commit checkpoints by itself (SQLite's default is 1 000).
const WRITER_AUTOCHECKPOINT_PAGES: u32 = 16_384;

/// The id of a batch sent under a batch id (`crate::ingest::BatchId`): its key in `batch_ids`
/// and a fingerprint of its content, to tell a retry from another batch under the same id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BatchKey {
    pub key: String,
    pub fingerprint: String,
}

/// The answer stored for a batch id.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct StoredAnswer {
    pub fingerprint: String,
    pub accepted: usize,
    pub duplicates: usize,
}

/// What became of one written batch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Committed now; `duplicates` of its reports were already stored (same UAV, node and t)
    /// and were neither stored nor handed to the engine again.
    Stored { duplicates: usize },
    /// Its batch id was already committed: nothing was written, this is the first answer.
    Replay(StoredAnswer),
}

/// One validated ingestion batch (serialisable: the cluster's front ends publish it to the
/// workers, `server::cluster`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", content = "data", rename_all = "snake_case")]
pub enum Batch {
    Reports(Vec<RssiReport>),
    Imu(Vec<ImuSample>),
    Gps(Vec<GpsFix>),
    NodePositions(Vec<NodePosition>),
    Node(NodeSpec),
    /// A UAV's MAVLink system id (`None`: no longer sent over MAVLink); migration 0005. The
    /// caller checks that no other UAV has the id (`server::mavlink::SysidMap`).
    UavMavlink {
        uav: String,
        sysid: Option<u8>,
    },
    /// No rows: the senders of `nodes` and `uavs` have sent everything up to `t` (a batch's
    /// `until`), forwarded in commit order right behind the batch it belongs to.
    Until {
        nodes: Vec<String>,
        uavs: Vec<String>,
        t: f64,
    },
    /// No rows: a batch stored by someone else, for the engine only — forwarded in commit order,
    /// not written. A cluster's front end stores a node declaration itself and the first
    /// partition's copy of a node's positions stores them; every partition's engine needs both.
    EngineOnly(Box<Batch>),
}

impl Batch {
    /// Rows this batch writes.
    pub fn rows(&self) -> usize {
        match self {
            Batch::Reports(v) => v.len(),
            Batch::Imu(v) => v.len(),
            Batch::Gps(v) => v.len(),
            Batch::NodePositions(v) => v.len(),
            Batch::Node(_) | Batch::UavMavlink { .. } => 1,
            Batch::Until { .. } | Batch::EngineOnly(_) => 0,
        }
    }
}

/// What the writer forwards after each commit: the batches in commit order and the timing.
#[derive(Debug)]
pub struct Committed {
    pub batches: Vec<Batch>,
    /// The tag each batch was enqueued with ([`WriterHandle::enqueue_tagged`]; 0 otherwise).
    pub tags: Vec<u32>,
    pub rows: u64,
    pub seconds: f64,
}

type Ack = oneshot::Sender<Result<Outcome, StorageError>>;

enum Job {
    Write(Batch, Option<BatchKey>, Ack, u32),
    Retain(Retention, oneshot::Sender<Result<u64, StorageError>>),
    Lookup(String, oneshot::Sender<Result<Option<StoredAnswer>, StorageError>>),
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
    pub async fn commit(&self, batch: Batch) -> Result<Outcome, StorageError> {
        self.commit_then(batch, None, None).await
    }

    /// Write `batch` (under `key`, if it has a batch id), queue `then` (a [`Batch::Until`])
    /// right behind it, and wait until `batch` is committed (not `then`: it writes nothing).
    pub async fn commit_then(
        &self,
        batch: Batch,
        key: Option<BatchKey>,
        then: Option<Batch>,
    ) -> Result<Outcome, StorageError> {
        self.enqueue(batch, key, then).await?.await.map_err(|_| StorageError::WriterGone)?
    }

    /// [`WriterHandle::commit_then`] without waiting for the commit: once this returns, `batch`
    /// is queued behind everything enqueued before it (so a caller that enqueues in order is
    /// committed in order); the receiver gets its outcome.
    pub async fn enqueue(
        &self,
        batch: Batch,
        key: Option<BatchKey>,
        then: Option<Batch>,
    ) -> Result<oneshot::Receiver<Result<Outcome, StorageError>>, StorageError> {
        self.enqueue_tagged(batch, key, then, 0).await
    }

    /// [`WriterHandle::enqueue`] with a tag that [`Committed::tags`] gives back with the batch
    /// (a cluster worker's partition, so that one writer serves every partition it owns).
    pub async fn enqueue_tagged(
        &self,
        batch: Batch,
        key: Option<BatchKey>,
        then: Option<Batch>,
        tag: u32,
    ) -> Result<oneshot::Receiver<Result<Outcome, StorageError>>, StorageError> {
        let (tx, rx) = oneshot::channel();
        self.jobs.send(Job::Write(batch, key, tx, tag)).await.map_err(|_| StorageError::WriterGone)?;
        if let Some(b) = then {
            let (tx2, _) = oneshot::channel();
            self.jobs.send(Job::Write(b, None, tx2, tag)).await.map_err(|_| StorageError::WriterGone)?;
        }
        Ok(rx)
    }

    /// The answer stored for batch id `key`, if it was committed within [`BATCH_ID_RETENTION_S`].
    pub async fn lookup(&self, key: &str) -> Result<Option<StoredAnswer>, StorageError> {
        let (tx, rx) = oneshot::channel();
        self.jobs.send(Job::Lookup(key.to_owned(), tx)).await.map_err(|_| StorageError::WriterGone)?;
        rx.await.map_err(|_| StorageError::WriterGone)?
    }

    /// Delete up to [`RETAIN_STEP_ROWS`] rows per table older than the cutoffs of `r`; returns
    /// how many.
    pub async fn retain(&self, r: Retention) -> Result<u64, StorageError> {
        let (tx, rx) = oneshot::channel();
        self.jobs.send(Job::Retain(r, tx)).await.map_err(|_| StorageError::WriterGone)?;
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
    conn: WriterConn,
    jobs: mpsc::Receiver<Job>,
    fixes: mpsc::UnboundedReceiver<Vec<FixRecord>>,
    committed: mpsc::Sender<Committed>,
    uav_ids: HashMap<String, i64>,
    node_ids: HashMap<String, i64>,
    health: Arc<WriterHealth>,
    /// To check before each commit that the database file is still there.
    store: Store,
    /// When expired batch ids were last deleted.
    pruned: Option<Instant>,
    /// When the next round of fixes is due (see the module doc).
    fixes_due: tokio::time::Instant,
    /// The fixes of the current round not yet written, by UAV.
    fixes_pending: std::collections::VecDeque<FixRecord>,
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
        let mut conn = match &store.db {
            super::Db::Sqlite(db) => {
                let mut conn = db.options.connect().await?;
                if let Some(pages) = db.max_pages {
                    // The cap of `--max-db-bytes`: beyond it SQLite refuses writes with SQLITE_FULL.
                    sqlx::query(sqlx::AssertSqlSafe(format!("PRAGMA max_page_count = {pages}")))
                        .execute(&mut conn)
                        .await?;
                }
                // Checkpoints run beside the writer ([`checkpoint`]), not inside its commits.
                sqlx::query(sqlx::AssertSqlSafe(format!("PRAGMA wal_autocheckpoint = {WRITER_AUTOCHECKPOINT_PAGES}")))
                    .execute(&mut conn)
                    .await?;
                WriterConn::Sqlite(conn)
            }
            super::Db::Postgres(pg) => {
                // One connection, so that commits are in the writer's order (and `seq` with them).
                let options = pg.pool.connect_options().as_ref().clone();
                let pool = sqlx::postgres::PgPoolOptions::new()
                    .max_connections(1)
                    .acquire_timeout(PG_ACQUIRE_TIMEOUT)
                    .connect_with(options)
                    .await?;
                WriterConn::Postgres(pool)
            }
        };
        let (uav_ids, node_ids) = on_conn!(&mut conn, c => {
            let uavs: Vec<(String, i64)> = sqlx::query_as("SELECT name, id FROM uavs").fetch_all(&mut *c).await?;
            let nodes: Vec<(String, i64)> = sqlx::query_as("SELECT name, id FROM nodes").fetch_all(&mut *c).await?;
            (uavs.into_iter().collect(), nodes.into_iter().collect())
        });
        let (jobs_tx, jobs) = mpsc::channel(queue.max(1));
        let (fix_tx, fixes) = mpsc::unbounded_channel();
        let health = Arc::new(WriterHealth::default());
        let w = Self {
            conn,
            jobs,
            fixes,
            committed,
            uav_ids,
            node_ids,
            health: health.clone(),
            store: store.clone(),
            pruned: None,
            fixes_due: tokio::time::Instant::now() + FIX_WRITE_EVERY,
            fixes_pending: Default::default(),
        };
        Ok((w, WriterHandle { jobs: jobs_tx, health }, FixSink(fix_tx)))
    }

    /// Run until `stop`; then commit every job already queued, refuse new ones, and keep
    /// storing fixes until every [`FixSink`] is dropped (the engine has flushed).
    pub async fn run(mut self, stop: CancellationToken) {
        loop {
            let first = tokio::select! {
                biased;
                j = self.jobs.recv() => match j { Some(j) => j, None => break },
                // No batch to carry them: the fixes go on their own.
                _ = tokio::time::sleep_until(self.fixes_due + FIX_WRITE_EVERY) => {
                    self.write_fixes_alone().await;
                    continue;
                }
                _ = stop.cancelled() => break,
            };
            let mut jobs = vec![first];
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
        let mut last: Vec<FixRecord> = self.fixes_pending.drain(..).collect();
        while let Some(f) = self.fixes.recv().await {
            last.extend(f);
        }
        for chunk in last.chunks(FIX_ROWS_ALONE) {
            self.store_fixes(chunk).await;
        }
        match self.conn {
            WriterConn::Sqlite(mut c) => {
                let _ = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)").execute(&mut c).await;
                let _ = c.close().await;
            }
            WriterConn::Postgres(p) => p.close().await,
        }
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
                Job::Write(b, key, ack, tag) => writes.push((b, key, ack, tag)),
                Job::Retain(cutoff, ack) => {
                    let r = self.retain(cutoff).await;
                    self.health.record(r.as_ref().map(|_| ()));
                    let _ = ack.send(r);
                }
                Job::Lookup(key, ack) => {
                    let _ = ack.send(self.lookup(&key).await);
                }
            }
        }
        if writes.is_empty() {
            return;
        }
        let start = Instant::now();
        let batches: Vec<(&Batch, Option<&BatchKey>)> = writes.iter().map(|(b, k, _, _)| (b, k.as_ref())).collect();
        let nothing_to_write = batches.iter().all(|(b, _)| matches!(b, Batch::Until { .. } | Batch::EngineOnly(_)));
        let written = if nothing_to_write {
            Ok(batches.iter().map(|_| Written::default()).collect())
        } else {
            let fixes = self.fixes_for_group();
            let w = self.write_group(&batches, &fixes).await;
            self.health.record(w.as_ref().map(|_| ()));
            if w.is_err() {
                // Stored on their own, so that they cannot fail the batches again.
                self.store_fixes(&fixes).await;
            }
            w
        };
        match written {
            Ok(results) => {
                let seconds = start.elapsed().as_secs_f64();
                let mut done = Vec::with_capacity(writes.len());
                let mut tags = Vec::with_capacity(writes.len());
                for ((b, _, ack, tag), w) in writes.into_iter().zip(results) {
                    let (outcome, fwd) = w.apply(b);
                    let _ = ack.send(Ok(outcome));
                    if let Some(f) = fwd {
                        done.push(f);
                        tags.push(tag);
                    }
                }
                let rows = done.iter().map(|b| b.rows() as u64).sum();
                let _ = self.committed.send(Committed { batches: done, tags, rows, seconds }).await;
            }
            Err(e) if e.is_unreachable() => {
                // The database is down: a retry of each batch would wait as long again.
                tracing::error!(error = %e, batches = writes.len(), "group commit failed: the database cannot be reached");
                let why = e.to_string();
                for (_, _, ack, _) in writes {
                    let _ = ack.send(Err(StorageError::Unreachable(why.clone())));
                }
            }
            Err(e) => {
                // One bad batch must not fail the others: retry each on its own.
                tracing::warn!(error = %e, "group commit failed; retrying batch by batch");
                for (b, key, ack, tag) in writes {
                    let start = Instant::now();
                    let w = self.write_group(&[(&b, key.as_ref())], &[]).await;
                    self.health.record(w.as_ref().map(|_| ()));
                    match w {
                        Ok(mut w) => {
                            let (outcome, fwd) = w.pop().unwrap_or_default().apply(b);
                            let _ = ack.send(Ok(outcome));
                            let batches: Vec<Batch> = fwd.into_iter().collect();
                            let rows = batches.iter().map(|b| b.rows() as u64).sum();
                            let c =
                                Committed { rows, tags: vec![tag; batches.len()], batches, seconds: elapsed(start) };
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

    /// Write `batches` in one transaction: a batch whose batch id is already stored (or appears
    /// earlier in the group) writes nothing; reports already stored are ignored (the unique index
    /// `rssi_once`); each batch with a batch id has its answer stored in the same transaction;
    /// `fixes` ride along (see the module doc).
    async fn write_group(
        &mut self,
        batches: &[(&Batch, Option<&BatchKey>)],
        fixes: &[FixRecord],
    ) -> Result<Vec<Written>, StorageError> {
        // SQLite would commit into a deleted file (its descriptor stays open) and acknowledge
        // data that is lost at the next start: refuse instead (one `stat` per group commit).
        if let Some(problem) = self.store.file_problem() {
            return Err(StorageError::FileGone(problem));
        }
        let prune = self.pruned.is_none_or(|p| p.elapsed() >= BATCH_ID_PRUNE_EVERY);
        let (known_uavs, known_nodes) = (&self.uav_ids, &self.node_ids);
        let (results, new_uavs, new_nodes, pruned) = in_tx!(&mut self.conn, tx => {
            fill_group(tx, known_uavs, known_nodes, batches, fixes, prune).await?
        });
        if pruned {
            self.pruned = Some(Instant::now());
        }
        self.uav_ids.extend(new_uavs);
        self.node_ids.extend(new_nodes);
        Ok(results)
    }

    /// The answer stored for batch id `key` (expired ones excluded).
    async fn lookup(&mut self, key: &str) -> Result<Option<StoredAnswer>, StorageError> {
        on_conn!(&mut self.conn, c => c.lookup(key, BATCH_ID_RETENTION_S).await)
    }

    /// Start a round of fixes when one is due and the last is written: every fix received
    /// since, by UAV (so that a transaction touches each UAV's pages of `fixes` once).
    fn next_fix_round(&mut self) {
        if !self.fixes_pending.is_empty() || tokio::time::Instant::now() < self.fixes_due {
            return;
        }
        self.fixes_due = tokio::time::Instant::now() + FIX_WRITE_EVERY;
        let mut fixes = Vec::new();
        while let Ok(more) = self.fixes.try_recv() {
            fixes.extend(more);
        }
        fixes.sort_by(|a, b| a.uav.cmp(&b.uav).then(a.t.total_cmp(&b.t)));
        self.fixes_pending = fixes.into();
    }

    /// The fixes the next group commit carries: [`FIX_ROWS_PER_GROUP`], or up to
    /// [`FIX_ROWS_ALONE`] when the round is late (the next one is due), so that they cannot pile
    /// up when the groups are few and large.
    fn fixes_for_group(&mut self) -> Vec<FixRecord> {
        let late = !self.fixes_pending.is_empty() && tokio::time::Instant::now() >= self.fixes_due;
        self.next_fix_round();
        let quota = if late { FIX_ROWS_ALONE } else { FIX_ROWS_PER_GROUP };
        let n = self.fixes_pending.len().min(quota);
        self.fixes_pending.drain(..n).collect()
    }

    /// Write the rest of the round, and the fixes received since, in transactions of their own.
    async fn write_fixes_alone(&mut self) {
        let mut fixes: Vec<FixRecord> = self.fixes_pending.drain(..).collect();
        self.fixes_due = tokio::time::Instant::now();
        self.next_fix_round();
        fixes.extend(self.fixes_pending.drain(..));
        for chunk in fixes.chunks(FIX_ROWS_ALONE) {
            self.store_fixes(chunk).await;
        }
    }

    async fn store_fixes(&mut self, fixes: &[FixRecord]) {
        if fixes.is_empty() {
            return;
        }
        self.health.start();
        let start = Instant::now();
        let r: Result<(), StorageError> = async {
            let known = &self.uav_ids;
            let mut new_uavs = HashMap::new();
            in_tx!(&mut self.conn, tx => insert_fixes(tx, known, &mut new_uavs, fixes).await?);
            self.uav_ids.extend(new_uavs);
            Ok(())
        }
        .await;
        self.health.record(r.as_ref().map(|_| ()));
        self.health.finish();
        match r {
            Ok(()) => tracing::debug!(fixes = fixes.len(), seconds = elapsed(start), "fixes stored"),
            Err(e) => tracing::error!(error = %e, fixes = fixes.len(), "storing fixes failed"),
        }
    }

    async fn retain(&mut self, r: Retention) -> Result<u64, StorageError> {
        on_conn!(&mut self.conn, c => {
            let mut deleted = 0;
            if let Some(cutoff) = r.raw_before {
                deleted += c.retain_raw(cutoff, RETAIN_STEP_ROWS).await?;
            }
            if let Some(cutoff) = r.fixes_before {
                deleted += c.retain_fixes(cutoff, RETAIN_STEP_ROWS).await?;
            }
            Ok(deleted)
        })
    }
}

/// Copy the WAL into the database file every [`CHECKPOINT_EVERY`] until `stop`, on a
/// connection of its own, so that the writer's commits never do it. SQLite checkpoints by
/// itself inside the commit that fills the WAL past `wal_autocheckpoint` pages (1 000 by
/// default): that commit writes every page back to the database file and fsyncs it, and each
/// batch waiting behind it waits too (the p99 of the acknowledgement latency). A passive
/// checkpoint takes no writer lock, so commits go on while it runs; the writer's own automatic
/// checkpoint stays as a backstop at [`WRITER_AUTOCHECKPOINT_PAGES`]. Under steady ingestion a
/// commit lands during nearly every passive checkpoint, so the WAL is seldom found fully copied
/// and restarted: it grows to the backstop, whose checkpoint inside a commit then has only the
/// last frames left to copy, and restarts it (the file stays at that size, about 64 MiB).
pub async fn checkpoint(store: Store, stop: CancellationToken) {
    let Some(pool) = store.sqlite_pool().cloned() else { return };
    let mut iv = tokio::time::interval(CHECKPOINT_EVERY);
    iv.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = stop.cancelled() => break,
            _ = iv.tick() => {}
        }
        if let Err(e) = sqlx::query("PRAGMA wal_checkpoint(PASSIVE)").execute(&pool).await {
            tracing::warn!(error = %e, "WAL checkpoint failed");
        }
    }
}

fn elapsed(start: Instant) -> f64 {
    start.elapsed().as_secs_f64()
}

fn job_rows(j: &Job) -> usize {
    match j {
        Job::Write(b, ..) => b.rows(),
        Job::Retain(..) | Job::Lookup(..) => 1,
    }
}

/// A batch whose batch id was already written.
#[derive(Debug, Clone)]
enum ReplayOf {
    /// By the batch of this index in the same group.
    Group(usize),
    Stored(StoredAnswer),
}

/// What `write_group` did with one batch.
#[derive(Debug, Clone, Default)]
struct Written {
    replay_of: Option<ReplayOf>,
    /// Indices of its reports that were already stored.
    duplicate: Vec<usize>,
}

impl Written {
    /// The answer for `b`, and what of it goes on to the engine: nothing of a replay, only the
    /// newly stored reports of a batch with duplicates.
    fn apply(self, b: Batch) -> (Outcome, Option<Batch>) {
        match self.replay_of {
            Some(ReplayOf::Stored(a)) => (Outcome::Replay(a), None),
            // Resolved by `write_group`; not reached.
            Some(ReplayOf::Group(_)) => (Outcome::Stored { duplicates: 0 }, None),
            None if self.duplicate.is_empty() => (Outcome::Stored { duplicates: 0 }, Some(b)),
            None => {
                let duplicates = self.duplicate.len();
                let fwd = match b {
                    Batch::Reports(v) => {
                        let dup: HashSet<usize> = self.duplicate.into_iter().collect();
                        let fresh: Vec<RssiReport> =
                            v.into_iter().enumerate().filter(|(k, _)| !dup.contains(k)).map(|(_, r)| r).collect();
                        (!fresh.is_empty()).then_some(Batch::Reports(fresh))
                    }
                    b => Some(b),
                };
                (Outcome::Stored { duplicates }, fwd)
            }
        }
    }
}

/// What [`fill_group`] did: per batch, the UAVs and nodes it added, whether it pruned.
type Group = (Vec<Written>, HashMap<String, i64>, HashMap<String, i64>, bool);

/// The inside of a group commit, on `tx` (see [`Writer::write_group`]): the results per batch,
/// the UAVs and nodes it added, and whether expired batch ids were pruned (when `prune`).
async fn fill_group<T: WriteTx>(
    tx: &mut T,
    known_uavs: &HashMap<String, i64>,
    known_nodes: &HashMap<String, i64>,
    batches: &[(&Batch, Option<&BatchKey>)],
    fixes: &[FixRecord],
    prune: bool,
) -> Result<Group, StorageError> {
    let mut new_uavs: HashMap<String, i64> = HashMap::new();
    let mut new_nodes: HashMap<String, i64> = HashMap::new();
    let mut results: Vec<Written> = vec![Written::default(); batches.len()];
    // Batch ids of this group: key → index of the batch that writes it.
    let mut group_keys: HashMap<&str, usize> = HashMap::new();
    // The rows of every batch of the group, per table, in batch order: each table then takes
    // a few large multi-row INSERTs for the whole group instead of a tail of small ones per
    // batch (a 500-report batch alone needed 1 × 256 + 3 × 64 + 3 × 16 + 1 × 4 statements).
    let mut rssi = Vec::new();
    // (batch index, report index) of each row of `rssi`.
    let mut rssi_of = Vec::new();
    let mut imu = Vec::new();
    let mut pos = Vec::new();
    let mut gps = Vec::new();
    for (i, (b, key)) in batches.iter().enumerate() {
        if let Some(k) = key {
            if let Some(&j) = group_keys.get(k.key.as_str()) {
                results[i].replay_of = Some(ReplayOf::Group(j));
                continue;
            }
            if let Some(a) = tx.lookup(&k.key, BATCH_ID_RETENTION_S).await? {
                results[i].replay_of = Some(ReplayOf::Stored(a));
                continue;
            }
            group_keys.insert(k.key.as_str(), i);
        }
        match b {
            Batch::Node(spec) => {
                let r = NodeRecord::from_spec(spec);
                let id = tx.upsert_node(&r).await?;
                new_nodes.insert(r.node, id);
            }
            Batch::Until { .. } | Batch::EngineOnly(_) => {}
            Batch::UavMavlink { uav, sysid } => {
                let u = uav_id(tx, known_uavs, &mut new_uavs, uav).await?;
                tx.set_sysid(u, *sysid).await?;
            }
            Batch::Reports(v) => {
                rssi.reserve(v.len());
                for (k, r) in v.iter().enumerate() {
                    let u = uav_id(tx, known_uavs, &mut new_uavs, &r.uav).await?;
                    let n = node_id(tx, known_nodes, &mut new_nodes, &r.node).await?;
                    rssi.push((r.t, u, n, r.rssi_dbm));
                    rssi_of.push((i, k));
                }
            }
            Batch::Imu(v) => {
                imu.reserve(v.len());
                for s in v {
                    let u = uav_id(tx, known_uavs, &mut new_uavs, &s.uav).await?;
                    imu.push((s.t, u, s.vx, s.vy, s.vz, s.alt));
                }
            }
            Batch::Gps(v) => {
                for s in v {
                    let u = uav_id(tx, known_uavs, &mut new_uavs, &s.uav).await?;
                    gps.push((s.t, u, s.x, s.y, s.z));
                }
            }
            Batch::NodePositions(v) => {
                for p in v {
                    pos.push((p.t, node_id(tx, known_nodes, &mut new_nodes, &p.node).await?, p.x, p.y, p.z));
                }
            }
        }
    }
    // Reports: INSERT OR IGNORE ... RETURNING gives the rows actually inserted; every other
    // row was already stored (before, or earlier in this group) and is a duplicate.
    let inserted = tx.insert_rssi(&rssi).await?;
    if inserted.len() < rssi.len() {
        let mut fresh: HashSet<(u64, i64, i64)> = inserted.into_iter().map(|(t, u, n)| (t.to_bits(), u, n)).collect();
        for (r, &(i, k)) in rssi.iter().zip(&rssi_of) {
            if !fresh.remove(&(r.0.to_bits(), r.1, r.2)) {
                results[i].duplicate.push(k);
            }
        }
    }
    tx.insert_imu(&imu).await?;
    tx.insert_xyz(XyzTable::NodePositions, &pos).await?;
    tx.insert_xyz(XyzTable::Gps, &gps).await?;
    insert_fixes(tx, known_uavs, &mut new_uavs, fixes).await?;
    // The answers of the batch ids written now, in the same transaction as their rows.
    for (key, &i) in &group_keys {
        let (b, k) = batches[i];
        let fingerprint = k.map_or("", |k| k.fingerprint.as_str());
        tx.insert_batch_id(key, fingerprint, b.rows() as i64, results[i].duplicate.len() as i64).await?;
    }
    // Replays of a batch id first written in this group answer as that batch.
    for i in 0..results.len() {
        if let Some(ReplayOf::Group(j)) = results[i].replay_of {
            let (b, k) = batches[j];
            let a = StoredAnswer {
                fingerprint: k.map_or(String::new(), |k| k.fingerprint.clone()),
                accepted: b.rows(),
                duplicates: results[j].duplicate.len(),
            };
            results[i].replay_of = Some(ReplayOf::Stored(a));
        }
    }
    let prune = prune && !group_keys.is_empty();
    if prune {
        tx.prune_batch_ids(BATCH_ID_RETENTION_S).await?;
    }
    Ok((results, new_uavs, new_nodes, prune))
}

/// Insert `fixes` (ids of UAVs not yet in `known` are added to `new`).
async fn insert_fixes<T: WriteTx>(
    tx: &mut T,
    known: &HashMap<String, i64>,
    new: &mut HashMap<String, i64>,
    fixes: &[FixRecord],
) -> Result<(), StorageError> {
    let mut rows = Vec::with_capacity(fixes.len());
    for f in fixes {
        rows.push((uav_id(tx, known, new, &f.uav).await?, f));
    }
    tx.insert_fixes(&rows).await
}

/// The id of `name` from the writer's ids (`known`, and `new` of this group), else `fetch`ed
/// from the database and added to `new`.
async fn interned(
    known: &HashMap<String, i64>,
    new: &mut HashMap<String, i64>,
    name: &str,
    fetch: impl AsyncFnOnce() -> Result<i64, StorageError>,
) -> Result<i64, StorageError> {
    if let Some(&id) = known.get(name).or_else(|| new.get(name)) {
        return Ok(id);
    }
    let id = fetch().await?;
    new.insert(name.to_owned(), id);
    Ok(id)
}

async fn uav_id<T: WriteTx>(
    tx: &mut T,
    known: &HashMap<String, i64>,
    new: &mut HashMap<String, i64>,
    name: &str,
) -> Result<i64, StorageError> {
    interned(known, new, name, async || tx.insert_uav(name).await).await
}

/// The id of node `name`: known to this writer, or declared since by another writer sharing the
/// database (a cluster's front end, or another worker).
async fn node_id<T: WriteTx>(
    tx: &mut T,
    known: &HashMap<String, i64>,
    new: &mut HashMap<String, i64>,
    name: &str,
) -> Result<i64, StorageError> {
    interned(known, new, name, async || {
        tx.node_id(name).await?.ok_or_else(|| StorageError::UnknownNode(name.to_owned()))
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::storage::SyncMode;

    fn report(t: f64, node: &str) -> RssiReport {
        RssiReport { t, uav: "u1".into(), node: node.into(), rssi_dbm: -60.0 }
    }

    /// SQLite keeps its memory statistics (`/metrics`' `swarmloc_sqlite_memory_bytes`): with a
    /// database open and read, its allocator holds something, and its peak at least as much.
    #[tokio::test]
    async fn sqlite_memory_statistics_are_kept() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("m.db"), SyncMode::Normal).await.unwrap();
        let _: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM rssi").fetch_one(store.sqlite_pool().unwrap()).await.unwrap();
        let m = crate::storage::sqlite_memory();
        assert!(m.used > 0, "{m:?}: SQLite was built without memory statistics");
        assert!(m.highwater >= m.used, "{m:?}");
    }

    /// What reaches the engine: a report already stored is not handed over again, a replay of a
    /// batch id hands over nothing (issue 9 item 12: duplicates were applied twice).
    #[tokio::test]
    async fn only_newly_stored_reports_reach_the_engine() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("w.db"), SyncMode::Normal).await.unwrap();
        let (tx, mut rx) = mpsc::channel(16);
        let (w, h, _fixes) = Writer::connect(&store, 16, tx).await.unwrap();
        let stop = CancellationToken::new();
        let task = tokio::spawn(w.run(stop.clone()));
        let mut forwarded = async || -> Vec<Batch> { rx.recv().await.unwrap().batches };
        for n in ["a", "b"] {
            h.commit(Batch::Node(NodeSpec { node: n.into(), pos: Some([0.0, 0.0, 1.0]), p0_dbm: None, gamma: None }))
                .await
                .unwrap();
            forwarded().await;
        }
        let first = vec![report(1.0, "a"), report(1.0, "b")];
        assert_eq!(h.commit(Batch::Reports(first.clone())).await.unwrap(), Outcome::Stored { duplicates: 0 });
        assert_eq!(forwarded().await, vec![Batch::Reports(first.clone())]);
        // One old, one new, and the new one twice in the same batch.
        let second = vec![report(1.0, "a"), report(2.0, "a"), report(2.0, "a")];
        assert_eq!(h.commit(Batch::Reports(second)).await.unwrap(), Outcome::Stored { duplicates: 2 });
        assert_eq!(forwarded().await, vec![Batch::Reports(vec![report(2.0, "a")])]);
        // A batch id: stored once; the retry is answered with the first answer, forwards nothing.
        let key = BatchKey { key: "b:x".into(), fingerprint: "f".into() };
        let third = Batch::Reports(vec![report(3.0, "b")]);
        let o = h.commit_then(third.clone(), Some(key.clone()), None).await.unwrap();
        assert_eq!(o, Outcome::Stored { duplicates: 0 });
        assert_eq!(forwarded().await, vec![third.clone()]);
        let o = h.commit_then(third, Some(key), None).await.unwrap();
        let answer = StoredAnswer { fingerprint: "f".into(), accepted: 1, duplicates: 0 };
        assert_eq!(o, Outcome::Replay(answer.clone()));
        assert_eq!(forwarded().await, Vec::<Batch>::new());
        assert_eq!(h.lookup("b:x").await.unwrap(), Some(answer));
        assert_eq!(h.lookup("b:y").await.unwrap(), None);
        stop.cancel();
        drop(h);
        drop(_fixes);
        task.await.unwrap();
        let n: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM rssi").fetch_one(store.sqlite_pool().unwrap()).await.unwrap();
        assert_eq!(n, 4);
    }

    fn fix(uav: &str, t: f64) -> FixRecord {
        FixRecord {
            uav: uav.into(),
            t,
            pos: [1.0, 2.0, 3.0],
            cov: [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            method: "tight".into(),
            links: 3,
            gdop: 1.5,
            vel: None,
            vel_cov: None,
        }
    }

    async fn count(store: &Store, sql: &str) -> i64 {
        sqlx::query_scalar(sqlx::AssertSqlSafe(sql.to_owned())).fetch_one(store.sqlite_pool().unwrap()).await.unwrap()
    }

    /// Fixes are stored in rounds: with batches coming, at most FIX_ROWS_PER_GROUP of a round
    /// ride along in each group commit; with none, the round goes on its own within
    /// 2 × FIX_WRITE_EVERY; at shutdown, whatever is left.
    #[tokio::test]
    async fn fixes_ride_along_with_group_commits_or_go_alone_and_none_is_lost_at_shutdown() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("w.db"), SyncMode::Normal).await.unwrap();
        let (tx, mut rx) = mpsc::channel(1024);
        let (w, h, fixes) = Writer::connect(&store, 16, tx).await.unwrap();
        let stop = CancellationToken::new();
        let task = tokio::spawn(w.run(stop.clone()));
        tokio::spawn(async move { while rx.recv().await.is_some() {} });
        h.commit(Batch::Node(NodeSpec { node: "a".into(), pos: Some([0.0, 0.0, 1.0]), p0_dbm: None, gamma: None }))
            .await
            .unwrap();
        // A round of 3 × FIX_ROWS_PER_GROUP fixes of 10 UAVs, then one batch per 10 ms: the
        // round is written 64 fixes per group commit, in the 3 commits after it is due.
        let n = 3 * FIX_ROWS_PER_GROUP;
        fixes.store((0..n).map(|i| fix(&format!("u{}", i % 10), (i / 10) as f64 * 0.1)).collect());
        tokio::time::sleep(FIX_WRITE_EVERY + Duration::from_millis(20)).await;
        let mut stored = Vec::new();
        for k in 0..4 {
            h.commit(Batch::Reports(vec![report(f64::from(k), "a")])).await.unwrap();
            stored.push(count(&store, "SELECT COUNT(*) FROM fixes").await as usize);
        }
        assert_eq!(stored, vec![FIX_ROWS_PER_GROUP, 2 * FIX_ROWS_PER_GROUP, n, n], "per group commit");
        // No batch: a round goes alone within 2 × FIX_WRITE_EVERY.
        fixes.store(vec![fix("u1", 100.0), fix("u2", 100.0)]);
        tokio::time::sleep(2 * FIX_WRITE_EVERY + Duration::from_millis(100)).await;
        assert_eq!(count(&store, "SELECT COUNT(*) FROM fixes").await as usize, n + 2, "alone");
        // Shutdown stores what is left.
        fixes.store(vec![fix("u3", 200.0)]);
        stop.cancel();
        drop(h);
        drop(fixes);
        task.await.unwrap();
        assert_eq!(count(&store, "SELECT COUNT(*) FROM fixes").await as usize, n + 3, "at shutdown");
    }
}
