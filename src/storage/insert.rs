//! Multi-row `INSERT`s for the writer: rows go in chunks of fixed sizes (1024, 256, 64, 16, 4, 1),
//! so each table has only a handful of distinct statements, all kept prepared in sqlx's
//! statement cache.

use sqlx::Sqlite;
use sqlx::sqlite::{SqliteArguments, SqliteConnection};

use super::StorageError;

type Q = sqlx::query::Query<'static, Sqlite, SqliteArguments>;

/// The statements of `stmts` (largest first) that cover `rows`, each with its rows bound: at
/// most a handful of distinct statements exist per table, and all stay in the statement cache.
fn chunked<'a, R>(
    stmts: &'static sql::Chunks,
    rows: &'a [R],
    bind: &'a impl Fn(Q, &R) -> Q,
) -> impl Iterator<Item = Q> + 'a {
    let mut rest = rows;
    stmts.iter().flat_map(move |(n, text)| {
        let mut out = Vec::new();
        while rest.len() >= *n {
            let (chunk, tail) = rest.split_at(*n);
            out.push(chunk.iter().fold(sqlx::query(text.as_str()), bind));
            rest = tail;
        }
        out
    })
}

/// Insert `rows` with multi-row `INSERT`s of the fixed sizes of `stmts`.
pub(super) async fn insert_chunked<R>(
    conn: &mut SqliteConnection,
    stmts: &'static sql::Chunks,
    rows: &[R],
    bind: impl Fn(Q, &R) -> Q,
) -> Result<(), StorageError> {
    for q in chunked(stmts, rows, &bind) {
        q.execute(&mut *conn).await?;
    }
    Ok(())
}

/// Like [`insert_chunked`] for the reports (`sql::RSSI`, `INSERT OR IGNORE ... RETURNING`):
/// returns (t, uav_id, node_id) of the rows actually inserted, not of those ignored as
/// already stored.
pub(super) async fn insert_chunked_returning<R>(
    conn: &mut SqliteConnection,
    stmts: &'static sql::Chunks,
    rows: &[R],
    bind: impl Fn(Q, &R) -> Q,
) -> Result<Vec<(f64, i64, i64)>, StorageError> {
    use sqlx::Row;
    let mut out = Vec::with_capacity(rows.len());
    for q in chunked(stmts, rows, &bind) {
        for row in q.fetch_all(&mut *conn).await? {
            out.push((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?));
        }
    }
    Ok(out)
}

/// The multi-row INSERT statements.
pub(super) mod sql {
    use std::sync::LazyLock;

    /// (rows per statement, statement text), largest first, ending with 1.
    pub(crate) type Chunks = LazyLock<Vec<(usize, String)>>;

    fn build(head: &str, cols: usize) -> Vec<(usize, String)> {
        build_with(head, cols, "")
    }

    fn build_with(head: &str, cols: usize, tail: &str) -> Vec<(usize, String)> {
        let one = format!("({})", vec!["?"; cols].join(","));
        // SQLite allows 32766 parameters per statement.
        // 1024 rows × 23 columns (fixes, the widest) = 23 552 parameters.
        [1024usize, 256, 64, 16, 4, 1]
            .into_iter()
            .map(|n| (n, format!("{head} VALUES {}{tail}", vec![one.as_str(); n].join(","))))
            .collect()
    }

    /// An exact duplicate (same UAV, node and t: the unique index `rssi_once`) is ignored;
    /// RETURNING names the rows inserted.
    pub(crate) static RSSI: Chunks = LazyLock::new(|| {
        build_with("INSERT OR IGNORE INTO rssi (t, uav_id, node_id, rssi_dbm)", 4, " RETURNING t, uav_id, node_id")
    });
    pub(crate) static IMU: Chunks = LazyLock::new(|| build("INSERT INTO imu (t, uav_id, vx, vy, vz, alt)", 6));
    pub(crate) static GPS: Chunks = LazyLock::new(|| build("INSERT INTO gps (t, uav_id, x, y, z)", 5));
    pub(crate) static NODE_POS: Chunks = LazyLock::new(|| build("INSERT INTO node_positions (t, node_id, x, y, z)", 5));
    pub(crate) static FIX: Chunks = LazyLock::new(|| {
        build(
            "INSERT OR IGNORE INTO fixes (uav_id, t, x, y, z, sxx, syy, szz, sxy, sxz, syz, method, links, gdop, \
             vx, vy, vz, svxx, svyy, svzz, svxy, svxz, svyz)",
            23,
        )
    });
}
