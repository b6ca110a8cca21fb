-- swarmloc schema, version 1. Never edit this file once released: add 0002_*.sql instead.
--
-- Times `t` are Unix seconds (REAL) on the reference nodes' clock; coordinates are metres in the
-- local ENU frame. Names (node and UAV ids) are interned into small integer ids so the raw tables
-- stay narrow: ingestion writes ~100 000 rows/s and every byte per row counts.
--
-- Resuming the engine after a restart needs nothing beyond these tables: the server replays the
-- last `--resume-s` seconds of `rssi`, `imu` and `node_positions` (with the node declarations of
-- `nodes`) into fresh filters through the same reorder window as live data
-- (see src/server/pipeline.rs).

-- Reference nodes, as declared with `PUT /api/v1/nodes/{node}`.
CREATE TABLE nodes (
    id         INTEGER PRIMARY KEY,
    name       TEXT    NOT NULL UNIQUE,
    -- Fixed ENU position; all three NULL for a node that moves (see node_positions).
    x          REAL,
    y          REAL,
    z          REAL,
    moving     INTEGER NOT NULL CHECK (moving IN (0, 1)),
    -- Calibration: RSS at 1 m (dBm) and path-loss exponent; NULL = unknown (engine default).
    p0_dbm     REAL,
    gamma      REAL,
    -- Server time (Unix s) of the last declaration.
    updated_at REAL    NOT NULL
);

-- UAVs, registered on first sight in a report or IMU sample.
CREATE TABLE uavs (
    id   INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE
);

-- Raw RSSI reports, kept for `--retention-s` (export, re-scoring, engine resume).
-- rowid order is commit order, which is also the order the engine received them.
CREATE TABLE rssi (
    t        REAL    NOT NULL,
    uav_id   INTEGER NOT NULL REFERENCES uavs (id),
    node_id  INTEGER NOT NULL REFERENCES nodes (id),
    rssi_dbm REAL    NOT NULL
);
-- Serves retention, resume replay and export (all by time range).
CREATE INDEX rssi_t ON rssi (t);

-- The UAVs' own inertial estimates: ENU velocity (m/s) and optional barometric altitude (m).
CREATE TABLE imu (
    t      REAL    NOT NULL,
    uav_id INTEGER NOT NULL REFERENCES uavs (id),
    vx     REAL    NOT NULL,
    vy     REAL    NOT NULL,
    vz     REAL    NOT NULL,
    alt    REAL
);
CREATE INDEX imu_t ON imu (t);

-- Positions over time of moving reference nodes.
CREATE TABLE node_positions (
    t       REAL    NOT NULL,
    node_id INTEGER NOT NULL REFERENCES nodes (id),
    x       REAL    NOT NULL,
    y       REAL    NOT NULL,
    z       REAL    NOT NULL
);
CREATE INDEX node_positions_t ON node_positions (t);

-- Position fixes the engine produced, on the grid t = k / fix_rate_hz. Not subject to retention.
-- One fix per UAV and grid time: a replay after a restart that recomputes a stored fix is ignored.
CREATE TABLE fixes (
    uav_id INTEGER NOT NULL REFERENCES uavs (id),
    t      REAL    NOT NULL,
    x      REAL    NOT NULL,
    y      REAL    NOT NULL,
    z      REAL    NOT NULL,
    -- Covariance (m²) as API.md's [sxx, syy, szz, sxy, sxz, syz].
    sxx    REAL    NOT NULL,
    syy    REAL    NOT NULL,
    szz    REAL    NOT NULL,
    sxy    REAL    NOT NULL,
    sxz    REAL    NOT NULL,
    syz    REAL    NOT NULL,
    method TEXT    NOT NULL,
    links  INTEGER NOT NULL,
    gdop   REAL    NOT NULL,
    -- Serves the track query (UAV, time range) and the latest fix per UAV.
    PRIMARY KEY (uav_id, t)
) WITHOUT ROWID;
