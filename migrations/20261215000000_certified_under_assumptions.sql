-- no-transaction
-- A third verdict, `certified_under_assumptions`, for jobs and controllers.
--
-- SQLite cannot alter a CHECK constraint, so `jobs` and `controllers` are
-- rebuilt (the procedure of https://www.sqlite.org/lang_altertable.html,
-- section 7). Foreign keys must be off while a referenced table is dropped
-- and its copy renamed into place, and `PRAGMA foreign_keys` does nothing
-- inside a transaction: hence `no-transaction` above and an explicit
-- transaction around the rebuild. Every row is copied as it is; a crash
-- before sqlx records this migration leaves either the old or the new
-- schema, and running the script again on the new one rebuilds it again.

PRAGMA foreign_keys = OFF;

BEGIN;

CREATE TABLE new_jobs (
    -- Monotonic insertion order: the queue's FIFO order and the paging cursor.
    seq              INTEGER PRIMARY KEY AUTOINCREMENT,
    id               TEXT    NOT NULL UNIQUE,
    name             TEXT    NOT NULL,
    status           TEXT    NOT NULL CHECK (status IN
                        ('queued', 'running', 'certified', 'certified_under_assumptions',
                         'not_certified', 'failed', 'cancelled')),
    -- The normalised job document (defaults filled in); re-validated by the worker.
    spec             TEXT    NOT NULL,
    job_sha256       TEXT    NOT NULL,
    max_iterations   INTEGER NOT NULL,
    eta              REAL    NOT NULL,
    -- Claims by a worker that did not end in a clean hand-back (graceful shutdown).
    attempts         INTEGER NOT NULL DEFAULT 0,
    -- Set while running; a lease in the past means the worker is gone.
    lease_until_ms   INTEGER,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    -- The engine's last Progress and Checkpoint, as JSON.
    progress         TEXT,
    checkpoint       TEXT,
    controller_id    TEXT,
    error            TEXT,
    created_at       TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    updated_at       TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

INSERT INTO new_jobs (seq, id, name, status, spec, job_sha256, max_iterations, eta, attempts,
                      lease_until_ms, cancel_requested, progress, checkpoint, controller_id,
                      error, created_at, updated_at)
SELECT seq, id, name, status, spec, job_sha256, max_iterations, eta, attempts,
       lease_until_ms, cancel_requested, progress, checkpoint, controller_id,
       error, created_at, updated_at
FROM jobs;

-- AUTOINCREMENT never reuses a `seq`, even one whose row is gone: the copy
-- takes over the high-water mark, not only max(seq). (DROP TABLE removes the
-- old counter, RENAME renames the new one.)
DELETE FROM sqlite_sequence WHERE name = 'new_jobs';
INSERT INTO sqlite_sequence (name, seq) SELECT 'new_jobs', seq FROM sqlite_sequence WHERE name = 'jobs';

DROP TABLE jobs;
ALTER TABLE new_jobs RENAME TO jobs;
CREATE INDEX jobs_by_status ON jobs (status, seq);

CREATE TABLE new_controllers (
    id                TEXT    PRIMARY KEY,
    job_id            TEXT    NOT NULL REFERENCES jobs (id),
    verdict           TEXT    NOT NULL CHECK (verdict IN
                         ('certified', 'certified_under_assumptions', 'not_certified')),
    input_dim         INTEGER NOT NULL,
    output_dim        INTEGER NOT NULL,
    -- The job's state set X as JSON arrays: /control refuses states outside it.
    state_lower       TEXT    NOT NULL,
    state_upper       TEXT    NOT NULL,
    controller_sha256 TEXT    NOT NULL,
    weights           TEXT    NOT NULL,
    certificate       TEXT    NOT NULL,
    created_at        TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

INSERT INTO new_controllers (id, job_id, verdict, input_dim, output_dim, state_lower,
                             state_upper, controller_sha256, weights, certificate, created_at)
SELECT id, job_id, verdict, input_dim, output_dim, state_lower,
       state_upper, controller_sha256, weights, certificate, created_at
FROM controllers;

DROP TABLE controllers;
ALTER TABLE new_controllers RENAME TO controllers;

COMMIT;

PRAGMA foreign_keys = ON;
