//! The PostgreSQL backend: connection, migrations (`migrations/postgres/`), and what the
//! writer does inside a group commit ([`super::writer::WriteTx`] for [`PgConnection`]): bulk
//! inserts as one `INSERT ... SELECT FROM UNNEST(...)` per table (one statement of a few arrays,
//! whatever the number of rows), conflicts by `ON CONFLICT`.

use std::sync::LazyLock;
use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgConnection, PgPool, PgPoolOptions};

use super::dialect::pg;
use super::writer::StoredAnswer;
use super::writer::{ImuRow, RssiRow, WriteTx, XyzRow, XyzTable, shared_write_tx, stmt};
use super::{FixRecord, NodeRecord, StorageError};

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/postgres");

#[derive(Debug, Clone)]
pub(crate) struct PgDb {
    pub(crate) pool: PgPool,
}

impl PgDb {
    /// Connect to `url`; with `migrate`, apply the migrations, else check they all were.
    pub(crate) async fn open(url: &str, migrate: bool) -> Result<Self, StorageError> {
        let options: PgConnectOptions = url.parse()?;
        let pool = PgPoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(2))
            .connect_with(options)
            .await?;
        if migrate {
            MIGRATOR.run(&pool).await?;
        } else {
            let applied: Vec<i64> =
                match sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success").fetch_all(&pool).await {
                    Ok(v) => v,
                    Err(sqlx::Error::Database(e)) if e.code().as_deref() == Some("42P01") => Vec::new(),
                    Err(e) => return Err(e.into()),
                };
            if let Some(m) = MIGRATOR.iter().find(|m| !applied.contains(&m.version)) {
                pool.close().await;
                return Err(StorageError::Schema(format!(
                    "{} has not been migrated to this version's schema (migration {} {} is missing): run `swarmloc serve` on it once",
                    super::dialect::redact_url(url),
                    m.version,
                    m.description
                )));
            }
        }
        Ok(Self { pool })
    }
}

/// `stmt::NAME` in PostgreSQL's dialect, translated once.
macro_rules! pg_sql {
    ($name:ident) => {{
        static TEXT: LazyLock<String> = LazyLock::new(|| pg(stmt::$name));
        sqlx::AssertSqlSafe(TEXT.as_str())
    }};
}

impl WriteTx for PgConnection {
    shared_write_tx!(pg_sql);

    async fn insert_rssi(&mut self, rows: &[RssiRow]) -> Result<Vec<(f64, i64, i64)>, StorageError> {
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        // WITH ORDINALITY keeps the rows' order, so `seq` follows it.
        let inserted: Vec<(f64, i64, i64)> = sqlx::query_as(
            "INSERT INTO rssi (t, uav_id, node_id, rssi_dbm)
             SELECT t, u, n, r FROM UNNEST($1::float8[], $2::int8[], $3::int8[], $4::float8[])
               WITH ORDINALITY AS x(t, u, n, r, o) ORDER BY o
             ON CONFLICT DO NOTHING RETURNING t, uav_id, node_id",
        )
        .bind(rows.iter().map(|r| r.0).collect::<Vec<_>>())
        .bind(rows.iter().map(|r| r.1).collect::<Vec<_>>())
        .bind(rows.iter().map(|r| r.2).collect::<Vec<_>>())
        .bind(rows.iter().map(|r| r.3).collect::<Vec<_>>())
        .fetch_all(&mut *self)
        .await?;
        Ok(inserted)
    }

    async fn insert_imu(&mut self, rows: &[ImuRow]) -> Result<(), StorageError> {
        if rows.is_empty() {
            return Ok(());
        }
        sqlx::query(
            "INSERT INTO imu (t, uav_id, vx, vy, vz, alt)
             SELECT t, u, vx, vy, vz, alt
               FROM UNNEST($1::float8[], $2::int8[], $3::float8[], $4::float8[], $5::float8[], $6::float8[])
               WITH ORDINALITY AS x(t, u, vx, vy, vz, alt, o) ORDER BY o
             ON CONFLICT DO NOTHING",
        )
        .bind(rows.iter().map(|r| r.0).collect::<Vec<_>>())
        .bind(rows.iter().map(|r| r.1).collect::<Vec<_>>())
        .bind(rows.iter().map(|r| r.2).collect::<Vec<_>>())
        .bind(rows.iter().map(|r| r.3).collect::<Vec<_>>())
        .bind(rows.iter().map(|r| r.4).collect::<Vec<_>>())
        .bind(rows.iter().map(|r| r.5).collect::<Vec<_>>())
        .execute(&mut *self)
        .await?;
        Ok(())
    }

    async fn insert_xyz(&mut self, table: XyzTable, rows: &[XyzRow]) -> Result<(), StorageError> {
        if rows.is_empty() {
            return Ok(());
        }
        let sql = match table {
            XyzTable::Gps => {
                "INSERT INTO gps (t, uav_id, x, y, z) SELECT t, i, x, y, z
                   FROM UNNEST($1::float8[], $2::int8[], $3::float8[], $4::float8[], $5::float8[])
                   WITH ORDINALITY AS r(t, i, x, y, z, o) ORDER BY o
                 ON CONFLICT DO NOTHING"
            }
            XyzTable::NodePositions => {
                "INSERT INTO node_positions (t, node_id, x, y, z) SELECT t, i, x, y, z
                   FROM UNNEST($1::float8[], $2::int8[], $3::float8[], $4::float8[], $5::float8[])
                   WITH ORDINALITY AS r(t, i, x, y, z, o) ORDER BY o
                 ON CONFLICT DO NOTHING"
            }
        };
        sqlx::query(sql)
            .bind(rows.iter().map(|r| r.0).collect::<Vec<_>>())
            .bind(rows.iter().map(|r| r.1).collect::<Vec<_>>())
            .bind(rows.iter().map(|r| r.2).collect::<Vec<_>>())
            .bind(rows.iter().map(|r| r.3).collect::<Vec<_>>())
            .bind(rows.iter().map(|r| r.4).collect::<Vec<_>>())
            .execute(&mut *self)
            .await?;
        Ok(())
    }

    async fn insert_fixes(&mut self, rows: &[(i64, &FixRecord)]) -> Result<(), StorageError> {
        if rows.is_empty() {
            return Ok(());
        }
        let col = |f: &dyn Fn(&FixRecord) -> f64| rows.iter().map(|(_, r)| f(r)).collect::<Vec<f64>>();
        let opt = |f: &dyn Fn(&FixRecord) -> Option<f64>| rows.iter().map(|(_, r)| f(r)).collect::<Vec<Option<f64>>>();
        let mut q = sqlx::query(
            "INSERT INTO fixes (uav_id, t, x, y, z, sxx, syy, szz, sxy, sxz, syz, method, links, gdop,
                                vx, vy, vz, svxx, svyy, svzz, svxy, svxz, svyz)
             SELECT * FROM UNNEST($1::int8[], $2::float8[], $3::float8[], $4::float8[], $5::float8[],
                    $6::float8[], $7::float8[], $8::float8[], $9::float8[], $10::float8[], $11::float8[],
                    $12::text[], $13::int8[], $14::float8[],
                    $15::float8[], $16::float8[], $17::float8[], $18::float8[], $19::float8[], $20::float8[],
                    $21::float8[], $22::float8[], $23::float8[])
             ON CONFLICT DO NOTHING",
        )
        .bind(rows.iter().map(|(u, _)| *u).collect::<Vec<i64>>())
        .bind(col(&|f| f.t));
        for k in 0..3 {
            q = q.bind(col(&|f| f.pos[k]));
        }
        for k in 0..6 {
            q = q.bind(col(&|f| f.cov[k]));
        }
        q = q
            .bind(rows.iter().map(|(_, f)| f.method.clone()).collect::<Vec<String>>())
            .bind(rows.iter().map(|(_, f)| i64::from(f.links)).collect::<Vec<i64>>())
            .bind(col(&|f| f.gdop));
        for k in 0..3 {
            q = q.bind(opt(&|f| f.vel.map(|v| v[k])));
        }
        for k in 0..6 {
            q = q.bind(opt(&|f| f.vel_cov.map(|c| c[k])));
        }
        q.execute(&mut *self).await?;
        Ok(())
    }

    async fn retain_fixes(&mut self, cutoff: f64, step: i64) -> Result<u64, StorageError> {
        Ok(sqlx::query("DELETE FROM fixes WHERE (uav_id, t) IN (SELECT uav_id, t FROM fixes WHERE t < $1 LIMIT $2)")
            .bind(cutoff)
            .bind(step)
            .execute(&mut *self)
            .await?
            .rows_affected())
    }
}
