//! The SQLite backend's part of a group commit ([`WriteTx`] for [`SqliteConnection`]): multi-row
//! `INSERT`s of a few fixed sizes ([`super::insert`]), `INSERT OR IGNORE` against the unique
//! indexes, fix retention along each UAV's key.

use sqlx::sqlite::SqliteConnection;

use super::insert::{insert_chunked, insert_chunked_returning, sql};
use super::writer::StoredAnswer;
use super::writer::{ImuRow, RssiRow, WriteTx, XyzRow, XyzTable, shared_write_tx, stmt};
use super::{FixRecord, NodeRecord, StorageError};

/// `stmt::NAME` as it is: the statements are written in SQLite's dialect.
macro_rules! sqlite_sql {
    ($name:ident) => {
        stmt::$name
    };
}

impl WriteTx for SqliteConnection {
    shared_write_tx!(sqlite_sql);

    async fn insert_rssi(&mut self, rows: &[RssiRow]) -> Result<Vec<(f64, i64, i64)>, StorageError> {
        insert_chunked_returning(self, &sql::RSSI, rows, |q, r| q.bind(r.0).bind(r.1).bind(r.2).bind(r.3)).await
    }

    async fn insert_imu(&mut self, rows: &[ImuRow]) -> Result<(), StorageError> {
        insert_chunked(self, &sql::IMU, rows, |q, r| q.bind(r.0).bind(r.1).bind(r.2).bind(r.3).bind(r.4).bind(r.5))
            .await
    }

    async fn insert_xyz(&mut self, table: XyzTable, rows: &[XyzRow]) -> Result<(), StorageError> {
        let stmts = match table {
            XyzTable::Gps => &sql::GPS,
            XyzTable::NodePositions => &sql::NODE_POS,
        };
        insert_chunked(self, stmts, rows, |q, r| q.bind(r.0).bind(r.1).bind(r.2).bind(r.3).bind(r.4)).await
    }

    async fn insert_fixes(&mut self, rows: &[(i64, &FixRecord)]) -> Result<(), StorageError> {
        insert_chunked(self, &sql::FIX, rows, |mut q, (u, f)| {
            q = q.bind(*u).bind(f.t).bind(f.pos[0]).bind(f.pos[1]).bind(f.pos[2]);
            for c in f.cov {
                q = q.bind(c);
            }
            q = q.bind(f.method.clone()).bind(i64::from(f.links)).bind(f.gdop);
            for k in 0..3 {
                q = q.bind(f.vel.map(|v| v[k]));
            }
            for k in 0..6 {
                q = q.bind(f.vel_cov.map(|c| c[k]));
            }
            q
        })
        .await
    }

    async fn retain_fixes(&mut self, cutoff: f64, step: i64) -> Result<u64, StorageError> {
        // `fixes` is keyed (uav, t) without a rowid: delete per UAV along its key, at most
        // `step` per UAV and step (the bound is the t of the row that many in).
        let mut deleted = 0;
        let uavs: Vec<i64> = sqlx::query_scalar("SELECT id FROM uavs").fetch_all(&mut *self).await?;
        for uav in uavs {
            deleted += sqlx::query(
                "DELETE FROM fixes WHERE uav_id = ?1 AND t < min(?2, coalesce(
                     (SELECT t FROM fixes WHERE uav_id = ?1 ORDER BY t LIMIT 1 OFFSET ?3), ?2))",
            )
            .bind(uav)
            .bind(cutoff)
            .bind(step)
            .execute(&mut *self)
            .await?
            .rows_affected();
        }
        Ok(deleted)
    }
}
