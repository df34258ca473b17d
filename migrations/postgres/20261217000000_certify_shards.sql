-- The shards of a local pass certified by many processes (the SQLite
-- migration of the same version says more).
CREATE TABLE certify_shards (
    job_id          TEXT    NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    pass            TEXT    NOT NULL,
    number          BIGINT  NOT NULL,
    blocks_start    BIGINT  NOT NULL,
    blocks_end      BIGINT  NOT NULL,
    budget          BIGINT  NOT NULL,
    stop_at_failure BIGINT  NOT NULL CHECK (stop_at_failure IN (0, 1)),
    network         TEXT    NOT NULL,
    status          TEXT    NOT NULL DEFAULT 'queued'
                            CHECK (status IN ('queued', 'running', 'done')),
    attempts        BIGINT  NOT NULL DEFAULT 0,
    -- The process (host and pid) holding the claim, for operators.
    claimed_by      TEXT,
    lease_until_ms  BIGINT,
    result          BYTEA,
    PRIMARY KEY (job_id, pass, number)
);
CREATE INDEX certify_shards_open ON certify_shards (status) WHERE status <> 'done';
