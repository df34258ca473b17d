-- Which deaths of a server count against a job (Database::recover_orphans
-- and reap_expired): `crashes` counts those that did; `run_checkpoints`
-- counts the checkpoints the current run has saved, since a run that saved
-- one made progress.
ALTER TABLE jobs ADD COLUMN crashes BIGINT NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN run_checkpoints BIGINT NOT NULL DEFAULT 0;
