-- Trusted positions of a UAV while its GPS works (`POST /api/v1/gps`): the engine's `tight`
-- filter takes them as position measurements and calibrates the nodes' P0 and γ from the reports
-- heard meanwhile. Kept, replayed on resume and exported like the other raw inputs.
CREATE TABLE gps (
    t      REAL    NOT NULL,
    uav_id INTEGER NOT NULL REFERENCES uavs (id),
    x      REAL    NOT NULL,
    y      REAL    NOT NULL,
    z      REAL    NOT NULL
);
CREATE INDEX gps_t ON gps (t);
