-- swarmloc schema for PostgreSQL, version 1: the tables of the SQLite migrations 0001–0006 in
-- one, with PostgreSQL's types. Never edit this file once released: add 0002_*.sql instead.
--
-- Times `t` are Unix seconds on the reference nodes' clock; coordinates are metres in the local
-- ENU frame. Names are interned into integer ids (`nodes`, `uavs`) so the raw tables stay narrow.
-- SQLite keeps commit order in its rowid; here every raw table has an explicit `seq` (a
-- sequence, in commit order of the single writer), which resume and export order by.
--
-- The high-volume tables (rssi, imu, node_positions, gps, fixes) declare no foreign keys: their
-- ids come from the writer itself, which creates the `uavs` / `nodes` row in the same
-- transaction, and neither table ever loses a row. PostgreSQL checks a foreign key with a
-- trigger per inserted row: with them, the server took 31 849 / 35 014 reports/s in the
-- capacity run, without them 58 401 / 54 398 (README "On PostgreSQL").

CREATE TABLE nodes (
    id         BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    name       TEXT    NOT NULL UNIQUE,
    -- Fixed ENU position; all three NULL for a node that moves (see node_positions).
    x          DOUBLE PRECISION,
    y          DOUBLE PRECISION,
    z          DOUBLE PRECISION,
    moving     BOOLEAN NOT NULL,
    -- Calibration: RSS at 1 m (dBm) and path-loss exponent; NULL = unknown (engine default).
    p0_dbm     DOUBLE PRECISION,
    gamma      DOUBLE PRECISION,
    -- Server time (Unix s) of the last declaration.
    updated_at DOUBLE PRECISION NOT NULL
);

CREATE TABLE uavs (
    id   BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    name TEXT NOT NULL UNIQUE
);

-- Raw RSSI reports, kept for `--retention-s`. One row per (t, UAV, node): an exact duplicate is
-- not stored again (INSERT ... ON CONFLICT DO NOTHING against `rssi_once`).
CREATE TABLE rssi (
    seq      BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    t        DOUBLE PRECISION NOT NULL,
    uav_id   BIGINT NOT NULL,
    node_id  BIGINT NOT NULL,
    rssi_dbm DOUBLE PRECISION NOT NULL
);
CREATE UNIQUE INDEX rssi_once ON rssi (t, uav_id, node_id);

CREATE TABLE imu (
    seq    BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    t      DOUBLE PRECISION NOT NULL,
    uav_id BIGINT NOT NULL,
    vx     DOUBLE PRECISION NOT NULL,
    vy     DOUBLE PRECISION NOT NULL,
    vz     DOUBLE PRECISION NOT NULL,
    alt    DOUBLE PRECISION
);
CREATE INDEX imu_t ON imu (t);

CREATE TABLE node_positions (
    seq     BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    t       DOUBLE PRECISION NOT NULL,
    node_id BIGINT NOT NULL,
    x       DOUBLE PRECISION NOT NULL,
    y       DOUBLE PRECISION NOT NULL,
    z       DOUBLE PRECISION NOT NULL
);
CREATE INDEX node_positions_t ON node_positions (t);
CREATE INDEX node_positions_node ON node_positions (node_id, t);

CREATE TABLE gps (
    seq    BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    t      DOUBLE PRECISION NOT NULL,
    uav_id BIGINT NOT NULL,
    x      DOUBLE PRECISION NOT NULL,
    y      DOUBLE PRECISION NOT NULL,
    z      DOUBLE PRECISION NOT NULL
);
CREATE INDEX gps_t ON gps (t);

-- Position fixes; one per UAV and time (a recomputed fix after a restart is ignored).
CREATE TABLE fixes (
    uav_id BIGINT NOT NULL,
    t      DOUBLE PRECISION NOT NULL,
    x      DOUBLE PRECISION NOT NULL,
    y      DOUBLE PRECISION NOT NULL,
    z      DOUBLE PRECISION NOT NULL,
    -- Covariance (m²) as API.md's [sxx, syy, szz, sxy, sxz, syz].
    sxx    DOUBLE PRECISION NOT NULL,
    syy    DOUBLE PRECISION NOT NULL,
    szz    DOUBLE PRECISION NOT NULL,
    sxy    DOUBLE PRECISION NOT NULL,
    sxz    DOUBLE PRECISION NOT NULL,
    syz    DOUBLE PRECISION NOT NULL,
    method TEXT    NOT NULL,
    links  BIGINT  NOT NULL,
    gdop   DOUBLE PRECISION NOT NULL,
    -- ENU velocity (m/s) and its covariance ((m/s)²), NULL for methods without one.
    vx     DOUBLE PRECISION,
    vy     DOUBLE PRECISION,
    vz     DOUBLE PRECISION,
    svxx   DOUBLE PRECISION,
    svyy   DOUBLE PRECISION,
    svzz   DOUBLE PRECISION,
    svxy   DOUBLE PRECISION,
    svxz   DOUBLE PRECISION,
    svyz   DOUBLE PRECISION,
    PRIMARY KEY (uav_id, t)
);
-- Serves fix retention (by time, over all UAVs).
CREATE INDEX fixes_t ON fixes (t);

-- The answer given to each batch that carried a batch id (docs/API.md "Retries and batch ids").
CREATE TABLE batch_ids (
    key         TEXT    PRIMARY KEY,
    fingerprint TEXT    NOT NULL,
    accepted    BIGINT  NOT NULL,
    duplicates  BIGINT  NOT NULL,
    created_at  DOUBLE PRECISION NOT NULL
);
CREATE INDEX batch_ids_created ON batch_ids (created_at);

CREATE TABLE uav_mavlink (
    uav_id     BIGINT PRIMARY KEY REFERENCES uavs (id),
    sysid      BIGINT NOT NULL UNIQUE CHECK (sysid BETWEEN 1 AND 254),
    updated_at DOUBLE PRECISION NOT NULL
);
