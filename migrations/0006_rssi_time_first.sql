-- Reports arrive in time order, so an index led by `t` takes each group commit's reports on its
-- last leaf pages; `rssi_once` led by (uav_id, node_id) scattered them over one leaf per link
-- (one page write per report at 2 000 links). Same uniqueness, time first; it also serves every
-- time-range query, so `rssi_t` goes.
DROP INDEX rssi_once;
CREATE UNIQUE INDEX rssi_once ON rssi (t, uav_id, node_id);
DROP INDEX rssi_t;
