-- A third verdict, `certified_under_assumptions`, for jobs and controllers
-- (the SQLite migration of the same version rebuilds its tables for this;
-- Postgres alters the type and the constraint in place).
ALTER TYPE job_status ADD VALUE 'certified_under_assumptions' BEFORE 'not_certified';

ALTER TABLE controllers DROP CONSTRAINT controllers_verdict_check;
ALTER TABLE controllers ADD CONSTRAINT controllers_verdict_check
    CHECK (verdict IN ('certified', 'certified_under_assumptions', 'not_certified'));
