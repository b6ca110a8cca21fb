//! Storage through sqlx: the one narrow interface the server uses, over two backends.
//!
//! - [`Store`] opens (creating and migrating) the database and answers the read queries
//!   ([`queries`]).
//! - [`writer`] is the single writer task: it gathers every batch waiting into one transaction
//!   (group commit), commits, and only then acknowledges each batch.
//! - Backends ([`DbLocation`]): SQLite, a file (the default, embedded), and PostgreSQL
//!   (`--db postgres://…`), each with its own migrations (`migrations/`, `migrations/postgres/`).
//!   The queries are written once, in SQLite's dialect, and translated for PostgreSQL
//!   ([`dialect`]); what each backend does inside a group commit is its [`writer::WriteTx`].
//!
//! Durability choice (SQLite): WAL journal with `synchronous=FULL` by default. In WAL mode,
//! `NORMAL` already survives a crash of the *process* (`kill -9`): a committed transaction is in
//! the WAL file in the OS page cache, and the OS writes it out. It can lose the last transactions
//! on a power cut or kernel crash, because the WAL is then only fsynced at checkpoints. `FULL`
//! fsyncs the WAL at every commit, so an acknowledged batch survives a power cut as well; group
//! commit amortises that fsync over every batch waiting, so the cost in throughput is small.
//! `--sync normal` trades the power-cut guarantee for latency. PostgreSQL's durability is its
//! own configuration's (`synchronous_commit`, on by default: a commit is flushed to its WAL).

pub mod dialect;
mod insert;
mod postgres;
pub mod queries;
mod sqlite;
pub mod writer;

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use serde::Serialize;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous};
use thiserror::Error;

pub use writer::{Batch, Writer, WriterHandle};

/// Errors of the storage layer. Their text is for logs, never for HTTP clients.
#[derive(Debug, Error)]
pub enum StorageError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("migrating the database: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A database opened read-only whose schema is not this version's.
    #[error("{0}")]
    Schema(String),
    #[error("the database writer has stopped")]
    WriterGone,
    #[error("unknown node {0:?} (not in the node table)")]
    UnknownNode(String),
    /// The database server could not be reached for this batch's group (see
    /// [`StorageError::is_unreachable`]).
    #[error("{0}")]
    Unreachable(String),
    /// The database file was deleted or replaced: a commit would go to a file nobody will open again.
    #[error("{0}")]
    FileGone(String),
}

impl StorageError {
    /// The database server cannot be reached or is shutting down (PostgreSQL): connection
    /// errors, an exhausted pool, SQLSTATE classes 08 (connection exception) and 57P
    /// (operator intervention: shutdown, restart). Worth retrying.
    pub fn is_unreachable(&self) -> bool {
        match self {
            StorageError::Db(
                sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::Protocol(_),
            ) => true,
            StorageError::Unreachable(_) => true,
            StorageError::Db(sqlx::Error::Database(e)) => e
                .try_downcast_ref::<sqlx::postgres::PgDatabaseError>()
                .is_some_and(|pg| pg.code().starts_with("08") || pg.code().starts_with("57P")),
            _ => false,
        }
    }

    /// SQLite refused the write because the database or its disk is full (`SQLITE_FULL`,
    /// also what `--max-db-bytes` gives).
    pub fn is_full(&self) -> bool {
        match self {
            StorageError::Db(sqlx::Error::Database(e)) => match e.try_downcast_ref::<sqlx::postgres::PgDatabaseError>()
            {
                // PostgreSQL: SQLSTATE 53100 disk_full.
                Some(pg) => pg.code() == "53100",
                None => e.code().and_then(|c| c.parse::<i32>().ok()).is_some_and(|c| c & 0xff == 13),
            },
            _ => false,
        }
    }
}

/// How hard each commit is pushed to disk (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SyncMode {
    /// fsync at every commit: acknowledged data survives a power cut.
    #[default]
    Full,
    /// WAL + NORMAL: acknowledged data survives a process crash, not a power cut.
    Normal,
}

impl FromStr for SyncMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "full" => Ok(SyncMode::Full),
            "normal" => Ok(SyncMode::Normal),
            _ => Err(format!("unknown sync mode {s:?}; expected full or normal")),
        }
    }
}

/// Where the database is: a SQLite file, or a PostgreSQL server (`postgres://` or
/// `postgresql://` URL, in libpq's form: `postgres://user:password@host:port/dbname?options`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DbLocation {
    Sqlite(PathBuf),
    Postgres(String),
}

impl DbLocation {
    /// The SQLite file, if that is the backend.
    pub fn sqlite_path(&self) -> Option<&Path> {
        match self {
            DbLocation::Sqlite(p) => Some(p),
            DbLocation::Postgres(_) => None,
        }
    }
}

impl FromStr for DbLocation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            Ok(DbLocation::Postgres(s.to_owned()))
        } else if s.is_empty() {
            Err("the database must be a file path or a postgres:// URL, not empty".into())
        } else {
            Ok(DbLocation::Sqlite(PathBuf::from(s)))
        }
    }
}

impl From<PathBuf> for DbLocation {
    fn from(p: PathBuf) -> Self {
        DbLocation::Sqlite(p)
    }
}

/// The file path, or the URL with its password replaced by `***` (for logs and errors).
impl std::fmt::Display for DbLocation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DbLocation::Sqlite(p) => write!(f, "{}", p.display()),
            DbLocation::Postgres(url) => f.write_str(&dialect::redact_url(url)),
        }
    }
}

/// A stored reference node.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NodeRecord {
    pub node: String,
    pub x: Option<f64>,
    pub y: Option<f64>,
    pub z: Option<f64>,
    pub p0_dbm: Option<f64>,
    pub gamma: Option<f64>,
    pub moving: bool,
}

impl NodeRecord {
    pub fn spec(&self) -> crate::model::NodeSpec {
        let pos = match (self.x, self.y, self.z) {
            (Some(x), Some(y), Some(z)) => Some([x, y, z]),
            _ => None,
        };
        crate::model::NodeSpec { node: self.node.clone(), pos, p0_dbm: self.p0_dbm, gamma: self.gamma }
    }

    pub fn from_spec(spec: &crate::model::NodeSpec) -> Self {
        let p = spec.pos;
        Self {
            node: spec.node.clone(),
            x: p.map(|p| p[0]),
            y: p.map(|p| p[1]),
            z: p.map(|p| p[2]),
            p0_dbm: spec.p0_dbm,
            gamma: spec.gamma,
            moving: p.is_none(),
        }
    }
}

/// A stored position fix (ENU metres, covariance in docs/API.md's order).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FixRecord {
    pub uav: String,
    pub t: f64,
    pub pos: [f64; 3],
    pub cov: [f64; 6],
    pub method: String,
    pub links: u32,
    pub gdop: f64,
    /// ENU velocity (m/s) and its covariance `[sxx, syy, szz, sxy, sxz, syz]` ((m/s)²), when the
    /// method estimates it (migration 0004).
    pub vel: Option<[f64; 3]>,
    pub vel_cov: Option<[f64; 6]>,
}

/// The database: a small read pool plus what the writer connects with.
#[derive(Debug, Clone)]
pub struct Store {
    db: Db,
}

#[derive(Debug, Clone)]
enum Db {
    Sqlite(Box<SqliteDb>),
    Postgres(postgres::PgDb),
}

#[derive(Debug, Clone)]
pub(crate) struct SqliteDb {
    pool: SqlitePool,
    options: SqliteConnectOptions,
    path: PathBuf,
    /// The writer's `PRAGMA max_page_count` (`--max-db-bytes`), if capped.
    max_pages: Option<u64>,
    /// Device and inode of the database file when it was opened (to notice its deletion).
    file_id: Option<(u64, u64)>,
}

/// The versions of the migrations applied to the database (none without the table).
async fn applied_migrations(pool: &SqlitePool) -> Result<Vec<i64>, sqlx::Error> {
    match sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success").fetch_all(pool).await {
        Err(sqlx::Error::Database(e)) if e.message().contains("no such table") => Ok(Vec::new()),
        r => r,
    }
}

fn shm_path(db: &Path) -> PathBuf {
    let mut p = db.as_os_str().to_owned();
    p.push("-shm");
    PathBuf::from(p)
}

fn file_id(path: &Path) -> Option<(u64, u64)> {
    let m = std::fs::metadata(path).ok()?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        Some((m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        let _ = m;
        Some((0, 0))
    }
}

/// What SQLite's own allocator holds (bytes), for every connection of the process together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SqliteMemory {
    pub used: u64,
    pub highwater: u64,
}

/// SQLite's memory statistics (`sqlite3_memory_used`, `sqlite3_memory_highwater`): the page
/// caches (at most `cache_size`, 2 MiB by default, per connection), prepared statements and
/// schemas of every connection. What of the process's memory SQLite holds, apart from the rest.
pub fn sqlite_memory() -> SqliteMemory {
    // SAFETY: both functions only read SQLite's global memory counters, under its own mutex;
    // they take no pointer and may be called from any thread at any time (sqlite.org, "Memory
    // Allocation Subsystem"), also before any connection is opened.
    let (used, highwater) =
        unsafe { (libsqlite3_sys::sqlite3_memory_used(), libsqlite3_sys::sqlite3_memory_highwater(0)) };
    SqliteMemory { used: used.max(0) as u64, highwater: highwater.max(0) as u64 }
}

impl Store {
    /// Open (creating if missing) and migrate the database at `path`.
    pub async fn open(path: &Path, sync: SyncMode) -> Result<Self, StorageError> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(match sync {
                SyncMode::Full => SqliteSynchronous::Full,
                SyncMode::Normal => SqliteSynchronous::Normal,
            })
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new().max_connections(4).connect_with(options.clone()).await?;
        sqlx::migrate!().run(&pool).await?;
        Ok(Self::sqlite(SqliteDb { pool, options, path: path.to_owned(), max_pages: None, file_id: file_id(path) }))
    }

    fn sqlite(db: SqliteDb) -> Self {
        Self { db: Db::Sqlite(Box::new(db)) }
    }

    /// Open (migrating) the database at `location`: a SQLite file (with `sync`) or PostgreSQL.
    pub async fn open_at(location: &DbLocation, sync: SyncMode) -> Result<Self, StorageError> {
        match location {
            DbLocation::Sqlite(path) => Self::open(path, sync).await,
            DbLocation::Postgres(url) => Ok(Self { db: Db::Postgres(postgres::PgDb::open(url, true).await?) }),
        }
    }

    /// [`Store::open_read_only`] at `location` (PostgreSQL: connect, check the schema, migrate
    /// nothing).
    pub async fn open_read_only_at(location: &DbLocation) -> Result<Self, StorageError> {
        match location {
            DbLocation::Sqlite(path) => Self::open_read_only(path).await,
            DbLocation::Postgres(url) => Ok(Self { db: Db::Postgres(postgres::PgDb::open(url, false).await?) }),
        }
    }

    /// Open an existing database for reading only (`export`): no migration, no journal-mode
    /// change, nothing written, so a file the user may only read can be exported (and one a
    /// running server writes, read beside it). Its schema must be this version's: an older
    /// one is an error saying to open it once with `serve` (which migrates it).
    pub async fn open_read_only(path: &Path) -> Result<Self, StorageError> {
        let options = SqliteConnectOptions::new().filename(path).read_only(true).busy_timeout(Duration::from_secs(10));
        let connect = |o: SqliteConnectOptions| SqlitePoolOptions::new().max_connections(2).connect_with(o);
        let mut pool = connect(options.clone()).await?;
        let applied = match applied_migrations(&pool).await {
            Ok(v) => v,
            // A WAL database in a folder we may not write: SQLite cannot create its `-shm`
            // file. Without one no server has it open (a server's connection keeps it), so the
            // file cannot change while it is read: read it as immutable.
            Err(e) if !shm_path(path).exists() => {
                pool.close().await;
                pool = connect(options.clone().immutable(true)).await?;
                applied_migrations(&pool).await.map_err(|_| e)?
            }
            Err(e) => return Err(e.into()),
        };
        let migrator = sqlx::migrate!();
        if let Some(m) = migrator.iter().find(|m| !applied.contains(&m.version)) {
            pool.close().await;
            return Err(StorageError::Schema(format!(
                "{} has not been migrated to this version's schema (migration {} {} is missing): run `swarmloc serve` on it once, or on a writable copy",
                path.display(),
                m.version,
                m.description
            )));
        }
        Ok(Self::sqlite(SqliteDb { pool, options, path: path.to_owned(), max_pages: None, file_id: file_id(path) }))
    }

    /// Cap the database at about `bytes` (the writer's `PRAGMA max_page_count`): writes beyond
    /// fail like on a full disk. `0` = no cap. SQLite only: PostgreSQL's size is its server's
    /// to limit, and a cap asked of it is an error.
    pub async fn with_max_bytes(mut self, bytes: u64) -> Result<Self, StorageError> {
        if bytes == 0 {
            return Ok(self);
        }
        match &mut self.db {
            Db::Sqlite(d) => {
                let page: i64 = sqlx::query_scalar("PRAGMA page_size").fetch_one(&d.pool).await?;
                d.max_pages = Some((bytes / page.max(512) as u64).max(1));
                Ok(self)
            }
            Db::Postgres(_) => Err(StorageError::Schema(
                "--max-db-bytes caps a SQLite file; limit a PostgreSQL database on its server".into(),
            )),
        }
    }

    /// Whether the database file is still the one opened: `Some(problem)` when it was deleted or
    /// replaced (SQLite would go on writing to the deleted file, and lose everything at exit).
    pub fn file_problem(&self) -> Option<String> {
        let Db::Sqlite(d) = &self.db else { return None };
        let opened = d.file_id?;
        match file_id(&d.path) {
            None => Some(format!("the database file {} was deleted", d.path.display())),
            Some(now) if now != opened => {
                Some(format!("the database file {} was replaced by another file", d.path.display()))
            }
            Some(_) => None,
        }
    }

    /// The SQLite read pool, if that is the backend.
    pub(crate) fn sqlite_pool(&self) -> Option<&SqlitePool> {
        match &self.db {
            Db::Sqlite(d) => Some(&d.pool),
            Db::Postgres(_) => None,
        }
    }

    /// A liveness check of the database (`/healthz`).
    pub async fn check(&self) -> Result<(), StorageError> {
        match &self.db {
            Db::Sqlite(d) => {
                sqlx::query("SELECT 1").execute(&d.pool).await?;
            }
            Db::Postgres(d) => {
                sqlx::query("SELECT 1").execute(&d.pool).await?;
            }
        }
        Ok(())
    }

    /// Size of the database (bytes): the SQLite file with its WAL, or PostgreSQL's
    /// `pg_database_size`.
    pub async fn size_bytes(&self) -> Result<u64, StorageError> {
        match &self.db {
            Db::Sqlite(d) => {
                let mut total = 0;
                for suffix in ["", "-wal", "-shm"] {
                    let mut p = d.path.clone().into_os_string();
                    p.push(suffix);
                    total += std::fs::metadata(PathBuf::from(p)).map(|m| m.len()).unwrap_or(0);
                }
                Ok(total)
            }
            Db::Postgres(d) => {
                let n: i64 =
                    sqlx::query_scalar("SELECT pg_database_size(current_database())").fetch_one(&d.pool).await?;
                Ok(n.max(0) as u64)
            }
        }
    }

    /// Close the read pool (the writer closes its own connection).
    pub async fn close(&self) {
        match &self.db {
            Db::Sqlite(d) => d.pool.close().await,
            Db::Postgres(d) => d.pool.close().await,
        }
    }
}
