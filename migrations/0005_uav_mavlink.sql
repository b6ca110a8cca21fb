-- MAVLink out (issue 11): which MAVLink system id each UAV's autopilot has, as set with
-- `PUT /api/v1/uavs/{uav}` `{"mavlink_sysid": N}` (1…254; null removes the mapping). Only UAVs
-- listed here get GPS_INPUT / ODOMETRY messages. One UAV per system id.
CREATE TABLE uav_mavlink (
    uav_id     INTEGER PRIMARY KEY REFERENCES uavs (id),
    sysid      INTEGER NOT NULL UNIQUE CHECK (sysid BETWEEN 1 AND 254),
    -- Server time (Unix s) of the last change.
    updated_at REAL    NOT NULL
);
