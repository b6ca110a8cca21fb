-- Every input row once, as reports already are (`rssi_once`): an IMU sample or GPS fix per UAV
-- and time, a position per node and time. In a cluster (README "Cluster") a message of the
-- ingest stream is delivered again when its worker dies between its commit and its
-- acknowledgement, and a node's positions reach every partition; the writer inserts with
-- ON CONFLICT DO NOTHING, so such a row is stored once. Rows stored twice before this migration
-- (the same sample posted twice) keep their first copy.

DELETE FROM imu a USING imu b WHERE a.uav_id = b.uav_id AND a.t = b.t AND a.seq > b.seq;
CREATE UNIQUE INDEX imu_once ON imu (uav_id, t);

DELETE FROM gps a USING gps b WHERE a.uav_id = b.uav_id AND a.t = b.t AND a.seq > b.seq;
CREATE UNIQUE INDEX gps_once ON gps (uav_id, t);

DELETE FROM node_positions a USING node_positions b
 WHERE a.node_id = b.node_id AND a.t = b.t AND a.seq > b.seq;
CREATE UNIQUE INDEX node_positions_once ON node_positions (node_id, t);
-- The unique index serves the look-ups of the newest position that this one served.
DROP INDEX node_positions_node;
