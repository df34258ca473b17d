-- Which deaths of the server count against a job (Database::recover_orphans):
-- `crashes` counts those that did; `run_checkpoints` counts the checkpoints
-- the current run has saved, since a run that saved one made progress.
-- `attempts` keeps counting claims, which fence every write of a run.
ALTER TABLE jobs ADD COLUMN crashes INTEGER NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN run_checkpoints INTEGER NOT NULL DEFAULT 0;
