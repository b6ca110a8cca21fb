//! Multi-row `INSERT`s for the writer: rows go in chunks of fixed sizes (1024, 256, 64, 16, 4, 1),
//! so each table has only a handful of distinct statements, all kept prepared in sqlx's
//! statement cache.

use sqlx::Sqlite;
use sqlx::sqlite::{SqliteArguments, SqliteConnection};

use super::StorageError;

type Q = sqlx::query::Query<'static, Sqlite, SqliteArguments>;

/// Insert `rows` with multi-row `INSERT`s of the fixed sizes of `stmts` (largest first), so at
/// most a handful of distinct statements exist per table and all stay in the statement cache.
pub(super) async fn insert_chunked<R>(
    conn: &mut SqliteConnection,
    stmts: &'static sql::Chunks,
    rows: &[R],
    bind: impl Fn(Q, &R) -> Q,
) -> Result<(), StorageError> {
    let mut rest = rows;
    for (n, text) in stmts.iter() {
        while rest.len() >= *n {
            let (chunk, tail) = rest.split_at(*n);
            let mut q: Q = sqlx::query(text.as_str());
            for r in chunk {
                q = bind(q, r);
            }
            q.execute(&mut *conn).await?;
            rest = tail;
        }
    }
    Ok(())
}

/// The multi-row INSERT statements.
pub(super) mod sql {
    use std::sync::LazyLock;

    /// (rows per statement, statement text), largest first, ending with 1.
    pub type Chunks = LazyLock<Vec<(usize, String)>>;

    fn build(head: &str, cols: usize) -> Vec<(usize, String)> {
        let one = format!("({})", vec!["?"; cols].join(","));
        // SQLite allows 32766 parameters per statement.
        // 1024 rows × 14 columns (fixes, the widest) = 14 336 parameters.
        [1024usize, 256, 64, 16, 4, 1]
            .into_iter()
            .map(|n| (n, format!("{head} VALUES {}", vec![one.as_str(); n].join(","))))
            .collect()
    }

    pub static RSSI: Chunks = LazyLock::new(|| build("INSERT INTO rssi (t, uav_id, node_id, rssi_dbm)", 4));
    pub static IMU: Chunks = LazyLock::new(|| build("INSERT INTO imu (t, uav_id, vx, vy, vz, alt)", 6));
    pub static GPS: Chunks = LazyLock::new(|| build("INSERT INTO gps (t, uav_id, x, y, z)", 5));
    pub static NODE_POS: Chunks = LazyLock::new(|| build("INSERT INTO node_positions (t, node_id, x, y, z)", 5));
    pub static FIX: Chunks = LazyLock::new(|| {
        build("INSERT OR IGNORE INTO fixes (uav_id, t, x, y, z, sxx, syy, szz, sxy, sxz, syz, method, links, gdop)", 14)
    });
}
