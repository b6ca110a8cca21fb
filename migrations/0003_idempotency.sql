-- Idempotent ingestion (docs/API.md "Retries and batch ids").
--
-- 1. An exact duplicate report (same UAV, node and t) is stored once: the writer inserts reports
--    with INSERT OR IGNORE against this index and hands the engine only the rows it inserted.
--    Duplicates stored before this migration are removed first (the oldest copy is kept).
DELETE FROM rssi WHERE rowid NOT IN (SELECT MIN(rowid) FROM rssi GROUP BY uav_id, node_id, t);
CREATE UNIQUE INDEX rssi_once ON rssi (uav_id, node_id, t);

-- 2. The answer given to each batch that carried a batch id (`batch_id`, `Idempotency-Key`, or a
--    WebSocket frame's `seq` with the connection's `client_id`), written in the same transaction
--    as the batch: a retry gets the same answer and stores nothing again, also after a restart.
--    `fingerprint` tells a retry from a different batch sent under the same id. Entries older
--    than 24 h are deleted by the writer (src/storage/writer.rs, BATCH_ID_RETENTION_S).
CREATE TABLE batch_ids (
    key         TEXT    PRIMARY KEY,
    fingerprint TEXT    NOT NULL,
    accepted    INTEGER NOT NULL,
    duplicates  INTEGER NOT NULL,
    -- Server time (Unix s) of the first commit.
    created_at  REAL    NOT NULL
) WITHOUT ROWID;
CREATE INDEX batch_ids_created ON batch_ids (created_at);
