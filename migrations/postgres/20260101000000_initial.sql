-- cbc-transfer schema for Postgres: the same tables and columns as the
-- SQLite migration of the same version (one directory up), so that one set
-- of queries serves both (a test compares the migrated schemas). Where the
-- types differ, the reason is given. Timestamps are RFC 3339 UTC text with
-- milliseconds, as SQLite writes them; leases are Unix milliseconds.

-- SQLite checks the status text; Postgres has a type for it.
CREATE TYPE job_status AS ENUM
    ('queued', 'running', 'certified', 'not_certified', 'failed', 'cancelled');

CREATE TABLE jobs (
    -- Monotonic insertion order: the queue's FIFO order and the paging cursor.
    seq              BIGINT  GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id               TEXT    NOT NULL UNIQUE,
    name             TEXT    NOT NULL,
    status           job_status NOT NULL,
    -- The normalised job document (defaults filled in); re-validated by the worker.
    spec             TEXT    NOT NULL,
    job_sha256       TEXT    NOT NULL,
    max_iterations   BIGINT  NOT NULL,
    eta              DOUBLE PRECISION NOT NULL,
    -- Claims by a worker that did not end in a clean hand-back (graceful shutdown).
    attempts         BIGINT  NOT NULL DEFAULT 0,
    -- Set while running; a lease in the past means the worker is gone.
    lease_until_ms   BIGINT,
    -- 0 or 1 as in SQLite, so that the queries compare it the same way.
    cancel_requested BIGINT  NOT NULL DEFAULT 0 CHECK (cancel_requested IN (0, 1)),
    -- The engine's last Progress and Checkpoint, as JSON.
    progress         TEXT,
    checkpoint       TEXT,
    controller_id    TEXT,
    error            TEXT,
    created_at       TEXT    NOT NULL DEFAULT
        to_char(statement_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"'),
    updated_at       TEXT    NOT NULL DEFAULT
        to_char(statement_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"')
);

CREATE INDEX jobs_by_status ON jobs (status, seq);

CREATE TABLE controllers (
    -- SQLite's implicit rowid, made explicit: the paging cursor.
    rowid             BIGINT  GENERATED ALWAYS AS IDENTITY UNIQUE,
    id                TEXT    PRIMARY KEY,
    job_id            TEXT    NOT NULL REFERENCES jobs (id),
    verdict           TEXT    NOT NULL CONSTRAINT controllers_verdict_check
                          CHECK (verdict IN ('certified', 'not_certified')),
    input_dim         BIGINT  NOT NULL,
    output_dim        BIGINT  NOT NULL,
    -- The job's state set X as JSON arrays: /control refuses states outside it.
    state_lower       TEXT    NOT NULL,
    state_upper       TEXT    NOT NULL,
    controller_sha256 TEXT    NOT NULL,
    weights           TEXT    NOT NULL,
    certificate       TEXT    NOT NULL,
    created_at        TEXT    NOT NULL DEFAULT
        to_char(statement_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"')
);

CREATE TABLE deployments (
    name          TEXT    PRIMARY KEY,
    controller_id TEXT    NOT NULL REFERENCES controllers (id),
    -- Incremented by every PUT, so clients (and replicas) can tell swaps apart.
    revision      BIGINT  NOT NULL DEFAULT 1,
    created_at    TEXT    NOT NULL DEFAULT
        to_char(statement_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"'),
    updated_at    TEXT    NOT NULL DEFAULT
        to_char(statement_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"')
);

-- Only Postgres has other processes to tell. A deployment change reaches
-- every process's /control snapshot through `cbc_deployments` (each also
-- polls, for notifications lost while its connection was down); a new job
-- wakes idle workers everywhere through `cbc_jobs`. Notifications are sent
-- at commit.
CREATE FUNCTION notify_deployment_change() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    PERFORM pg_notify('cbc_deployments', NEW.name);
    RETURN NULL;
END $$;

CREATE TRIGGER deployments_notify AFTER INSERT OR UPDATE ON deployments
    FOR EACH ROW EXECUTE FUNCTION notify_deployment_change();

CREATE FUNCTION notify_job_queued() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    PERFORM pg_notify('cbc_jobs', NEW.id);
    RETURN NULL;
END $$;

CREATE TRIGGER jobs_notify AFTER INSERT OR UPDATE OF status ON jobs
    FOR EACH ROW WHEN (NEW.status = 'queued') EXECUTE FUNCTION notify_job_queued();
