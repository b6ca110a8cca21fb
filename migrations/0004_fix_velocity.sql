-- Velocity in every fix (issue 11): the ENU velocity (m/s) of the methods that estimate it (the
-- default `tight`) and its covariance ((m/s)², as API.md's [sxx, syy, szz, sxy, sxz, syz]).
-- NULL for the range methods, which estimate positions only, and for fixes stored before this
-- migration.
ALTER TABLE fixes ADD COLUMN vx   REAL;
ALTER TABLE fixes ADD COLUMN vy   REAL;
ALTER TABLE fixes ADD COLUMN vz   REAL;
ALTER TABLE fixes ADD COLUMN svxx REAL;
ALTER TABLE fixes ADD COLUMN svyy REAL;
ALTER TABLE fixes ADD COLUMN svzz REAL;
ALTER TABLE fixes ADD COLUMN svxy REAL;
ALTER TABLE fixes ADD COLUMN svxz REAL;
ALTER TABLE fixes ADD COLUMN svyz REAL;
