-- Structured problems of a failed job, and the keys of idempotent
-- submissions (the SQLite migration of the same version says more).
ALTER TABLE jobs ADD COLUMN problems TEXT;

CREATE TABLE idempotency_keys (
    key            TEXT    PRIMARY KEY,
    request_sha256 TEXT    NOT NULL,
    job_id         TEXT    NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    created_ms     BIGINT  NOT NULL
);
