-- The shards of a local pass certified by many processes (Postgres only;
-- the table exists on SQLite too so that both schemas stay alike). One row
-- per shard of one pass of one job: `pass` names the network and the kind
-- of pass, so a run that resumes after its owner died finds the shards
-- already done. `attempts` fences the result: only the claim that holds the
-- lease may write it. `result` is the shard's LocalResult as CBOR.
CREATE TABLE certify_shards (
    job_id          TEXT    NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    pass            TEXT    NOT NULL,
    number          INTEGER NOT NULL,
    blocks_start    INTEGER NOT NULL,
    blocks_end      INTEGER NOT NULL,
    budget          INTEGER NOT NULL,
    stop_at_failure INTEGER NOT NULL CHECK (stop_at_failure IN (0, 1)),
    network         TEXT    NOT NULL,
    status          TEXT    NOT NULL DEFAULT 'queued'
                            CHECK (status IN ('queued', 'running', 'done')),
    attempts        INTEGER NOT NULL DEFAULT 0,
    -- The process (host and pid) holding the claim, for operators.
    claimed_by      TEXT,
    lease_until_ms  INTEGER,
    result          BLOB,
    PRIMARY KEY (job_id, pass, number)
);
