//! The read queries of [`Store`]: nodes, fixes (latest and tracks), and the raw rows for engine
//! resume and for `swarmloc export`. Written once in SQLite's dialect, run on either backend
//! ([`super::dialect`]); all use the indexes of the migrations.

use super::dialect::{Cols, pg};
use super::{Db, FixRecord, NodeRecord, StorageError, Store};
use crate::model::{GpsFix, ImuSample, NodePosition, RssiReport};

/// The raw rows of a time range, each table in (t, commit) order.
#[derive(Debug, Clone, Default)]
pub struct RawRows {
    pub rssi: Vec<RssiReport>,
    pub imu: Vec<ImuSample>,
    pub gps: Vec<GpsFix>,
    pub node_positions: Vec<NodePosition>,
}

/// The rows of `$sql` (SQLite's dialect) with `$bind`s on the backend of `$store`, each decoded
/// by `$decode` (a function of `&impl Cols`).
macro_rules! rows {
    ($store:expr, $sql:expr, [$($bind:expr),*], $decode:expr) => {{
        let rows: Result<Vec<_>, sqlx::Error> = match &$store.db {
            Db::Sqlite(d) => {
                sqlx::query($sql)$(.bind($bind))*.fetch_all(&d.pool).await?.iter().map($decode).collect()
            }
            Db::Postgres(d) => {
                sqlx::query(sqlx::AssertSqlSafe(pg($sql)))$(.bind($bind))*.fetch_all(&d.pool).await?.iter().map($decode).collect()
            }
        };
        rows?
    }};
}

/// The columns [`fix_from_row`] reads, of `fixes f` joined with `uavs u`.
macro_rules! fix_columns {
    () => {
        "u.name, f.t, f.x, f.y, f.z, f.sxx, f.syy, f.szz, f.sxy, f.sxz, f.syz, f.method, f.links, f.gdop,
         f.vx, f.vy, f.vz, f.svxx, f.svyy, f.svzz, f.svxy, f.svxz, f.svyz"
    };
}

fn fix_from_row(r: &impl Cols) -> Result<FixRecord, sqlx::Error> {
    Ok(FixRecord {
        uav: r.string(0)?,
        t: r.f64(1)?,
        pos: [r.f64(2)?, r.f64(3)?, r.f64(4)?],
        cov: [r.f64(5)?, r.f64(6)?, r.f64(7)?, r.f64(8)?, r.f64(9)?, r.f64(10)?],
        method: r.string(11)?,
        links: r.i64(12)?.clamp(0, u32::MAX as i64) as u32,
        gdop: r.f64(13)?,
        vel: opt_array::<3>(r, 14)?,
        vel_cov: opt_array::<6>(r, 17)?,
    })
}

/// `N` nullable columns from `first` on: all given, or `None` (a NULL in any).
fn opt_array<const N: usize>(r: &impl Cols, first: usize) -> Result<Option<[f64; N]>, sqlx::Error> {
    let mut out = [0.0; N];
    for (k, v) in out.iter_mut().enumerate() {
        match r.opt_f64(first + k)? {
            Some(x) => *v = x,
            None => return Ok(None),
        }
    }
    Ok(Some(out))
}

/// A query's single value: the first column of its first row.
fn first<T>(rows: Vec<T>) -> Option<T> {
    rows.into_iter().next()
}

impl Store {
    /// Every declared node, in declaration order (the order engines index them).
    pub async fn nodes(&self) -> Result<Vec<NodeRecord>, StorageError> {
        Ok(rows!(self, "SELECT name, x, y, z, p0_dbm, gamma, moving FROM nodes ORDER BY id", [], |r| {
            Ok(NodeRecord {
                node: r.string(0)?,
                x: r.opt_f64(1)?,
                y: r.opt_f64(2)?,
                z: r.opt_f64(3)?,
                p0_dbm: r.opt_f64(4)?,
                gamma: r.opt_f64(5)?,
                moving: r.bool(6)?,
            })
        }))
    }

    /// Every UAV's MAVLink system id (`uav_mavlink`, migration 0005), by UAV name.
    pub async fn uav_mavlink(&self) -> Result<Vec<(String, u8)>, StorageError> {
        Ok(rows!(
            self,
            "SELECT u.name, m.sysid FROM uav_mavlink m JOIN uavs u ON u.id = m.uav_id ORDER BY u.name",
            [],
            |r| Ok((r.string(0)?, r.i64(1)?.clamp(1, 254) as u8))
        ))
    }

    /// The latest stored fix of every UAV.
    pub async fn latest_fixes(&self) -> Result<Vec<FixRecord>, StorageError> {
        const SQL: &str = concat!(
            "SELECT ",
            fix_columns!(),
            " FROM uavs u JOIN fixes f ON f.uav_id = u.id
              AND f.t = (SELECT MAX(t) FROM fixes WHERE uav_id = u.id) ORDER BY u.name"
        );
        Ok(rows!(self, SQL, [], fix_from_row))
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
        let Some(id) = first(rows!(self, "SELECT id FROM uavs WHERE name = ?", [uav], |r| r.i64(0))) else {
            return Ok(None);
        };
        const SQL: &str = concat!(
            "SELECT ",
            fix_columns!(),
            " FROM fixes f JOIN uavs u ON u.id = f.uav_id
              WHERE f.uav_id = ? AND f.t >= ? AND f.t <= ? ORDER BY f.t LIMIT ?"
        );
        Ok(Some(rows!(self, SQL, [id, from, to, limit], fix_from_row)))
    }

    /// The latest report time stored, if any.
    pub async fn latest_report_t(&self) -> Result<Option<f64>, StorageError> {
        Ok(first(rows!(self, "SELECT MAX(t) FROM rssi", [], |r| r.opt_f64(0))).flatten())
    }

    /// Raw rows with `from <= t <= to`, each table ordered by (t, commit order).
    pub async fn raw_rows(&self, from: f64, to: f64) -> Result<RawRows, StorageError> {
        let rssi = rows!(
            self,
            "SELECT r.t, u.name, n.name, r.rssi_dbm FROM rssi r
             JOIN uavs u ON u.id = r.uav_id JOIN nodes n ON n.id = r.node_id
             WHERE r.t >= ? AND r.t <= ? ORDER BY r.t, r.rowid",
            [from, to],
            |r| Ok(RssiReport { t: r.f64(0)?, uav: r.string(1)?, node: r.string(2)?, rssi_dbm: r.f64(3)? })
        );
        let imu = rows!(
            self,
            "SELECT i.t, u.name, i.vx, i.vy, i.vz, i.alt FROM imu i JOIN uavs u ON u.id = i.uav_id
             WHERE i.t >= ? AND i.t <= ? ORDER BY i.t, i.rowid",
            [from, to],
            |r| Ok(ImuSample {
                t: r.f64(0)?,
                uav: r.string(1)?,
                vx: r.f64(2)?,
                vy: r.f64(3)?,
                vz: r.f64(4)?,
                alt: r.opt_f64(5)?,
            })
        );
        let node_positions = rows!(
            self,
            "SELECT p.t, n.name, p.x, p.y, p.z FROM node_positions p JOIN nodes n ON n.id = p.node_id
             WHERE p.t >= ? AND p.t <= ? ORDER BY p.t, p.rowid",
            [from, to],
            |r| Ok(NodePosition { t: r.f64(0)?, node: r.string(1)?, x: r.f64(2)?, y: r.f64(3)?, z: r.f64(4)? })
        );
        let gps = rows!(
            self,
            "SELECT g.t, u.name, g.x, g.y, g.z FROM gps g JOIN uavs u ON u.id = g.uav_id
             WHERE g.t >= ? AND g.t <= ? ORDER BY g.t, g.rowid",
            [from, to],
            |r| Ok(GpsFix { t: r.f64(0)?, uav: r.string(1)?, x: r.f64(2)?, y: r.f64(3)?, z: r.f64(4)? })
        );
        Ok(RawRows { rssi, imu, gps, node_positions })
    }

    /// Per node: the latest report time stored since `since` (for `last_heard_t` after restart).
    pub async fn last_heard_since(&self, since: f64) -> Result<Vec<(String, f64)>, StorageError> {
        Ok(rows!(
            self,
            "SELECT n.name, MAX(r.t) FROM rssi r JOIN nodes n ON n.id = r.node_id WHERE r.t >= ? GROUP BY n.name",
            [since],
            |r| Ok((r.string(0)?, r.f64(1)?))
        ))
    }

    /// Per moving node: its stored position with the largest `t` (`GET /api/v1/nodes` after a
    /// restart). One query per moving node, walking the `t` index from the newest row down.
    pub async fn latest_node_positions(&self) -> Result<Vec<(String, f64, [f64; 3])>, StorageError> {
        let moving = rows!(self, "SELECT id, name FROM nodes WHERE moving", [], |r| Ok((r.i64(0)?, r.string(1)?)));
        let mut out = Vec::with_capacity(moving.len());
        for (id, name) in moving {
            let row = first(rows!(
                self,
                "SELECT t, x, y, z FROM node_positions WHERE node_id = ? ORDER BY t DESC, rowid DESC LIMIT 1",
                [id],
                |r| Ok((r.f64(0)?, [r.f64(1)?, r.f64(2)?, r.f64(3)?]))
            ));
            if let Some((t, pos)) = row {
                out.push((name, t, pos));
            }
        }
        Ok(out)
    }
}
