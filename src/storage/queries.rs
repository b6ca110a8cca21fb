//! The read queries of [`Store`]: nodes, fixes (latest and tracks), and the raw rows for engine
//! resume and for `swarmloc export`. All use the indexes of `migrations/0001_initial.sql`.

use sqlx::Row;
use sqlx::sqlite::{SqlitePool, SqliteRow};

use super::{FixRecord, NodeRecord, StorageError, Store};
use crate::model::{GpsFix, ImuSample, NodePosition, RssiReport};

/// The raw rows of a time range, each table in (t, commit) order.
#[derive(Debug, Clone, Default)]
pub struct RawRows {
    pub rssi: Vec<RssiReport>,
    pub imu: Vec<ImuSample>,
    pub gps: Vec<GpsFix>,
    pub node_positions: Vec<NodePosition>,
}

fn fix_from_row(r: &SqliteRow) -> Result<FixRecord, sqlx::Error> {
    Ok(FixRecord {
        uav: r.try_get(0)?,
        t: r.try_get(1)?,
        pos: [r.try_get(2)?, r.try_get(3)?, r.try_get(4)?],
        cov: [r.try_get(5)?, r.try_get(6)?, r.try_get(7)?, r.try_get(8)?, r.try_get(9)?, r.try_get(10)?],
        method: r.try_get(11)?,
        links: r.try_get::<i64, _>(12)?.clamp(0, u32::MAX as i64) as u32,
        gdop: r.try_get(13)?,
        vel: opt_array::<3>(r, 14)?,
        vel_cov: opt_array::<6>(r, 17)?,
    })
}

/// `N` nullable columns from `first` on: all given, or `None` (a NULL in any).
fn opt_array<const N: usize>(r: &SqliteRow, first: usize) -> Result<Option<[f64; N]>, sqlx::Error> {
    let mut out = [0.0; N];
    for (k, v) in out.iter_mut().enumerate() {
        match r.try_get::<Option<f64>, _>(first + k)? {
            Some(x) => *v = x,
            None => return Ok(None),
        }
    }
    Ok(Some(out))
}

/// The rows of `sql` (its two `?` bound to `from` and `to`), each decoded by `decode`.
async fn rows_between<T>(
    pool: &SqlitePool,
    sql: &'static str,
    from: f64,
    to: f64,
    decode: impl Fn(&SqliteRow) -> Result<T, sqlx::Error>,
) -> Result<Vec<T>, sqlx::Error> {
    sqlx::query(sql).bind(from).bind(to).fetch_all(pool).await?.iter().map(decode).collect()
}

impl Store {
    /// Every declared node, in declaration order (the order engines index them).
    pub async fn nodes(&self) -> Result<Vec<NodeRecord>, StorageError> {
        let rows = sqlx::query("SELECT name, x, y, z, p0_dbm, gamma, moving FROM nodes ORDER BY id")
            .fetch_all(self.pool())
            .await?;
        rows.iter()
            .map(|r| {
                Ok(NodeRecord {
                    node: r.try_get(0)?,
                    x: r.try_get(1)?,
                    y: r.try_get(2)?,
                    z: r.try_get(3)?,
                    p0_dbm: r.try_get(4)?,
                    gamma: r.try_get(5)?,
                    moving: r.try_get(6)?,
                })
            })
            .collect::<Result<_, sqlx::Error>>()
            .map_err(Into::into)
    }

    /// Every UAV's MAVLink system id (`uav_mavlink`, migration 0005), by UAV name.
    pub async fn uav_mavlink(&self) -> Result<Vec<(String, u8)>, StorageError> {
        let rows =
            sqlx::query("SELECT u.name, m.sysid FROM uav_mavlink m JOIN uavs u ON u.id = m.uav_id ORDER BY u.name")
                .fetch_all(self.pool())
                .await?;
        rows.iter()
            .map(|r| Ok((r.try_get::<String, _>(0)?, r.try_get::<i64, _>(1)?.clamp(1, 254) as u8)))
            .collect::<Result<_, sqlx::Error>>()
            .map_err(Into::into)
    }

    /// The latest stored fix of every UAV.
    pub async fn latest_fixes(&self) -> Result<Vec<FixRecord>, StorageError> {
        let sql =
            "SELECT u.name, f.t, f.x, f.y, f.z, f.sxx, f.syy, f.szz, f.sxy, f.sxz, f.syz, f.method, f.links, f.gdop,
                   f.vx, f.vy, f.vz, f.svxx, f.svyy, f.svzz, f.svxy, f.svxz, f.svyz
                   FROM uavs u JOIN fixes f ON f.uav_id = u.id
                   AND f.t = (SELECT MAX(t) FROM fixes WHERE uav_id = u.id) ORDER BY u.name";
        let rows = sqlx::query(sql).fetch_all(self.pool()).await?;
        rows.iter().map(fix_from_row).collect::<Result<_, _>>().map_err(Into::into)
    }

    /// The stored fixes of `uav` with `from <= t <= to`, in time order, at most `limit`.
    /// `None` when the UAV was never seen.
    pub async fn track(
        &self,
        uav: &str,
        from: f64,
        to: f64,
        limit: i64,
    ) -> Result<Option<Vec<FixRecord>>, StorageError> {
        let id: Option<i64> =
            sqlx::query_scalar("SELECT id FROM uavs WHERE name = ?").bind(uav).fetch_optional(self.pool()).await?;
        let Some(id) = id else { return Ok(None) };
        let rows = sqlx::query(
            "SELECT u.name, f.t, f.x, f.y, f.z, f.sxx, f.syy, f.szz, f.sxy, f.sxz, f.syz, f.method, f.links, f.gdop,
                   f.vx, f.vy, f.vz, f.svxx, f.svyy, f.svzz, f.svxy, f.svxz, f.svyz
             FROM fixes f JOIN uavs u ON u.id = f.uav_id
             WHERE f.uav_id = ? AND f.t >= ? AND f.t <= ? ORDER BY f.t LIMIT ?",
        )
        .bind(id)
        .bind(from)
        .bind(to)
        .bind(limit)
        .fetch_all(self.pool())
        .await?;
        Ok(Some(rows.iter().map(fix_from_row).collect::<Result<_, _>>()?))
    }

    /// The latest report time stored, if any.
    pub async fn latest_report_t(&self) -> Result<Option<f64>, StorageError> {
        Ok(sqlx::query_scalar("SELECT MAX(t) FROM rssi").fetch_one(self.pool()).await?)
    }

    /// Raw rows with `from <= t <= to`, each table ordered by (t, commit order).
    pub async fn raw_rows(&self, from: f64, to: f64) -> Result<RawRows, StorageError> {
        let pool = self.pool();
        let rssi = rows_between(
            pool,
            "SELECT r.t, u.name, n.name, r.rssi_dbm FROM rssi r
             JOIN uavs u ON u.id = r.uav_id JOIN nodes n ON n.id = r.node_id
             WHERE r.t >= ? AND r.t <= ? ORDER BY r.t, r.rowid",
            from,
            to,
            |r| Ok(RssiReport { t: r.try_get(0)?, uav: r.try_get(1)?, node: r.try_get(2)?, rssi_dbm: r.try_get(3)? }),
        )
        .await?;
        let imu = rows_between(
            pool,
            "SELECT i.t, u.name, i.vx, i.vy, i.vz, i.alt FROM imu i JOIN uavs u ON u.id = i.uav_id
             WHERE i.t >= ? AND i.t <= ? ORDER BY i.t, i.rowid",
            from,
            to,
            |r| {
                Ok(ImuSample {
                    t: r.try_get(0)?,
                    uav: r.try_get(1)?,
                    vx: r.try_get(2)?,
                    vy: r.try_get(3)?,
                    vz: r.try_get(4)?,
                    alt: r.try_get(5)?,
                })
            },
        )
        .await?;
        let node_positions = rows_between(
            pool,
            "SELECT p.t, n.name, p.x, p.y, p.z FROM node_positions p JOIN nodes n ON n.id = p.node_id
             WHERE p.t >= ? AND p.t <= ? ORDER BY p.t, p.rowid",
            from,
            to,
            |r| {
                Ok(NodePosition {
                    t: r.try_get(0)?,
                    node: r.try_get(1)?,
                    x: r.try_get(2)?,
                    y: r.try_get(3)?,
                    z: r.try_get(4)?,
                })
            },
        )
        .await?;
        let gps = rows_between(
            pool,
            "SELECT g.t, u.name, g.x, g.y, g.z FROM gps g JOIN uavs u ON u.id = g.uav_id
             WHERE g.t >= ? AND g.t <= ? ORDER BY g.t, g.rowid",
            from,
            to,
            |r| {
                Ok(GpsFix {
                    t: r.try_get(0)?,
                    uav: r.try_get(1)?,
                    x: r.try_get(2)?,
                    y: r.try_get(3)?,
                    z: r.try_get(4)?,
                })
            },
        )
        .await?;
        Ok(RawRows { rssi, imu, gps, node_positions })
    }

    /// Per node: the latest report time stored since `since` (for `last_heard_t` after restart).
    pub async fn last_heard_since(&self, since: f64) -> Result<Vec<(String, f64)>, StorageError> {
        Ok(sqlx::query_as(
            "SELECT n.name, MAX(r.t) FROM rssi r JOIN nodes n ON n.id = r.node_id WHERE r.t >= ? GROUP BY n.name",
        )
        .bind(since)
        .fetch_all(self.pool())
        .await?)
    }

    /// Per moving node: its stored position with the largest `t` (`GET /api/v1/nodes` after a
    /// restart). One query per moving node, walking the `t` index from the newest row down.
    pub async fn latest_node_positions(&self) -> Result<Vec<(String, f64, [f64; 3])>, StorageError> {
        let moving: Vec<(i64, String)> =
            sqlx::query_as("SELECT id, name FROM nodes WHERE moving = 1").fetch_all(self.pool()).await?;
        let mut out = Vec::with_capacity(moving.len());
        for (id, name) in moving {
            let row: Option<(f64, f64, f64, f64)> = sqlx::query_as(
                "SELECT t, x, y, z FROM node_positions WHERE node_id = ? ORDER BY t DESC, rowid DESC LIMIT 1",
            )
            .bind(id)
            .fetch_optional(self.pool())
            .await?;
            if let Some((t, x, y, z)) = row {
                out.push((name, t, [x, y, z]));
            }
        }
        Ok(out)
    }
}
