-- Structured problems of a failed job, and the keys of idempotent submissions.
--
-- `problems`: a JSON array of {path, message} (JSON pointers into the job
-- document) when a job failed because of its document: its source
-- certificate does not hold, or a declared constant is refuted. NULL
-- otherwise; `error` keeps the summary in words.
ALTER TABLE jobs ADD COLUMN problems TEXT;

-- `Idempotency-Key` of POST /v1/jobs: the key, the sha256 of the request
-- body it came with, and the job it created. Rows older than the configured
-- time are ignored and swept; a deleted job takes its keys with it.
CREATE TABLE idempotency_keys (
    key            TEXT    PRIMARY KEY,
    request_sha256 TEXT    NOT NULL,
    job_id         TEXT    NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    created_ms     INTEGER NOT NULL
);
