-- cbc-transfer schema (DESIGN §3). Timestamps are RFC 3339 UTC text with
-- milliseconds; leases are Unix milliseconds so they compare as integers.

CREATE TABLE jobs (
    -- Monotonic insertion order: the queue's FIFO order and the paging cursor.
    seq              INTEGER PRIMARY KEY AUTOINCREMENT,
    id               TEXT    NOT NULL UNIQUE,
    name             TEXT    NOT NULL,
    status           TEXT    NOT NULL CHECK (status IN
                        ('queued', 'running', 'certified', 'not_certified', 'failed', 'cancelled')),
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

CREATE INDEX jobs_by_status ON jobs (status, seq);

CREATE TABLE controllers (
    id                TEXT    PRIMARY KEY,
    job_id            TEXT    NOT NULL REFERENCES jobs (id),
    verdict           TEXT    NOT NULL CHECK (verdict IN ('certified', 'not_certified')),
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

CREATE TABLE deployments (
    name          TEXT    PRIMARY KEY,
    controller_id TEXT    NOT NULL REFERENCES controllers (id),
    -- Incremented by every PUT, so clients can tell swaps apart.
    revision      INTEGER NOT NULL DEFAULT 1,
    created_at    TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    updated_at    TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
