//! The SQLite backend's part of a group commit ([`WriteTx`] for [`SqliteConnection`]): multi-row
//! `INSERT`s of a few fixed sizes ([`super::insert`]), `INSERT OR IGNORE` against the unique
//! indexes, retention along the rowid.

use sqlx::sqlite::SqliteConnection;

use super::insert::{insert_chunked, insert_chunked_returning, sql};
use super::writer::StoredAnswer;
use super::writer::{ImuRow, Retention, RssiRow, WriteTx, XyzRow, XyzTable};
use super::{FixRecord, NodeRecord, StorageError};

impl WriteTx for SqliteConnection {
    async fn lookup(&mut self, key: &str, retention_s: f64) -> Result<Option<StoredAnswer>, StorageError> {
        let row: Option<(String, i64, i64)> = sqlx::query_as(
            "SELECT fingerprint, accepted, duplicates FROM batch_ids WHERE key = ? AND created_at >= unixepoch('subsec') - ?",
        )
        .bind(key)
        .bind(retention_s)
        .fetch_optional(&mut *self)
        .await?;
        Ok(row.map(|(fingerprint, a, d)| StoredAnswer {
            fingerprint,
            accepted: usize::try_from(a).unwrap_or(0),
            duplicates: usize::try_from(d).unwrap_or(0),
        }))
    }

    async fn upsert_node(&mut self, r: &NodeRecord) -> Result<i64, StorageError> {
        Ok(sqlx::query_scalar(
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
        .fetch_one(&mut *self)
        .await?)
    }

    async fn insert_uav(&mut self, name: &str) -> Result<i64, StorageError> {
        Ok(sqlx::query_scalar("INSERT INTO uavs (name) VALUES (?) RETURNING id")
            .bind(name)
            .fetch_one(&mut *self)
            .await?)
    }

    async fn set_sysid(&mut self, uav: i64, sysid: Option<u8>) -> Result<(), StorageError> {
        match sysid {
            Some(s) => {
                sqlx::query(
                    "INSERT INTO uav_mavlink (uav_id, sysid, updated_at) VALUES (?, ?, unixepoch('subsec'))
                 ON CONFLICT (uav_id) DO UPDATE SET sysid = excluded.sysid, updated_at = excluded.updated_at",
                )
                .bind(uav)
                .bind(i64::from(s))
                .execute(&mut *self)
                .await?
            }
            None => sqlx::query("DELETE FROM uav_mavlink WHERE uav_id = ?").bind(uav).execute(&mut *self).await?,
        };
        Ok(())
    }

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

    async fn insert_batch_id(
        &mut self,
        key: &str,
        fingerprint: &str,
        accepted: i64,
        duplicates: i64,
    ) -> Result<(), StorageError> {
        sqlx::query(
            "INSERT INTO batch_ids (key, fingerprint, accepted, duplicates, created_at)
             VALUES (?, ?, ?, ?, unixepoch('subsec'))",
        )
        .bind(key)
        .bind(fingerprint)
        .bind(accepted)
        .bind(duplicates)
        .execute(&mut *self)
        .await?;
        Ok(())
    }

    async fn prune_batch_ids(&mut self, older_than_s: f64) -> Result<(), StorageError> {
        sqlx::query("DELETE FROM batch_ids WHERE created_at < unixepoch('subsec') - ?")
            .bind(older_than_s)
            .execute(&mut *self)
            .await?;
        Ok(())
    }

    async fn retain(&mut self, r: Retention, step: i64) -> Result<u64, StorageError> {
        let mut deleted = 0;
        if let Some(cutoff) = r.raw_before {
            for q in [
                "DELETE FROM rssi WHERE rowid IN (SELECT rowid FROM rssi WHERE t < ? LIMIT ?)",
                "DELETE FROM imu WHERE rowid IN (SELECT rowid FROM imu WHERE t < ? LIMIT ?)",
                "DELETE FROM node_positions WHERE rowid IN (SELECT rowid FROM node_positions WHERE t < ? LIMIT ?)",
                "DELETE FROM gps WHERE rowid IN (SELECT rowid FROM gps WHERE t < ? LIMIT ?)",
            ] {
                deleted += sqlx::query(q).bind(cutoff).bind(step).execute(&mut *self).await?.rows_affected();
            }
        }
        if let Some(cutoff) = r.fixes_before {
            // `fixes` is keyed (uav, t) without a rowid: delete per UAV along its key, at most
            // `step` per UAV and step (the bound is the t of the row that many in).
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
        }
        Ok(deleted)
    }
}
