//! The end of a job's life: deleting jobs and controllers (never one a
//! deployment names), the retention sweep, and the idempotency keys of
//! submissions. Same SQL text on both engines, like the rest of the store.

use super::{Database, DbError, JobStatus, Pools, now_ms};

/// An `Idempotency-Key` as [`Database::insert_job`] stores it: rows created
/// before `live_since_ms` count as gone (the sweep deletes them later).
pub struct IdempotencyKey<'a> {
    pub key: &'a str,
    pub request_sha256: &'a str,
    pub live_since_ms: i64,
}

/// Takes the key for the new job `$3`, replacing an expired row; touches
/// no row (0 affected) when a live one holds the key.
pub(super) const CLAIM_KEY: &str =
    "INSERT INTO idempotency_keys (key, request_sha256, job_id, created_ms)
     VALUES ($1, $2, $3, $4)
     ON CONFLICT (key) DO UPDATE SET request_sha256 = excluded.request_sha256,
         job_id = excluded.job_id, created_ms = excluded.created_ms
     WHERE idempotency_keys.created_ms < $5";

/// The job a live key created, and the body it came with.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct KeyRecord {
    pub job_id: String,
    pub request_sha256: String,
}

/// What a delete did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Deletion {
    /// Gone, with these controllers (to drop from the in-memory cache).
    Deleted {
        controllers: Vec<String>,
    },
    NotFound,
    /// Nothing was deleted: these deployments name a controller it would
    /// take (empty when a deployment took one while the delete ran).
    Deployed(Vec<String>),
}

/// What a sweep deleted.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Swept {
    pub jobs: u64,
    pub controllers: Vec<String>,
    pub keys: u64,
}

/// An ended job none of whose controllers is deployed, last changed before `$1`.
const EXPIRED_JOB: &str = "status NOT IN ($2, $3) AND updated_at < $1 AND NOT EXISTS
     (SELECT 1 FROM controllers c JOIN deployments d ON d.controller_id = c.id
      WHERE c.job_id = jobs.id)";

impl Database {
    /// The live row of `key`, if any.
    pub async fn idempotency_key(
        &self,
        key: &str,
        live_since_ms: i64,
    ) -> Result<Option<KeyRecord>, DbError> {
        let sql = "SELECT job_id, request_sha256 FROM idempotency_keys
                   WHERE key = $1 AND created_ms >= $2";
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sql)
                .bind(key)
                .bind(live_since_ms)
                .fetch_optional(pool)
                .await?
        }))
    }

    /// Delete a job with its controllers and keys, unless a deployment
    /// names one of its controllers. A run of it that is still going finds
    /// its row gone: every later write of the run names the row and changes
    /// nothing, and its next heartbeat stops it.
    pub async fn delete_job(&self, id: &str) -> Result<Deletion, DbError> {
        let exists = "SELECT COUNT(*) FROM jobs WHERE id = $1";
        let deployed = "SELECT d.name FROM deployments d
                        JOIN controllers c ON c.id = d.controller_id
                        WHERE c.job_id = $1 ORDER BY d.name";
        let controllers = "DELETE FROM controllers WHERE job_id = $1 RETURNING id";
        let job = "DELETE FROM jobs WHERE id = $1";
        let result = on_writer!(self, |pool| {
            let mut tx = pool.begin().await?;
            let count: i64 = sqlx::query_scalar(exists)
                .bind(id)
                .fetch_one(&mut *tx)
                .await?;
            let names: Vec<String> = sqlx::query_scalar(deployed)
                .bind(id)
                .fetch_all(&mut *tx)
                .await?;
            if count == 0 {
                Deletion::NotFound
            } else if !names.is_empty() {
                Deletion::Deployed(names)
            } else {
                let ids: Vec<String> = sqlx::query_scalar(controllers)
                    .bind(id)
                    .fetch_all(&mut *tx)
                    .await?;
                sqlx::query(job).bind(id).execute(&mut *tx).await?;
                tx.commit().await?;
                Deletion::Deleted { controllers: ids }
            }
        });
        Ok(result)
    }

    /// Delete a controller no deployment names; its job stays, without
    /// `controller_id`.
    pub async fn delete_controller(&self, id: &str) -> Result<Deletion, DbError> {
        let deployed = "SELECT name FROM deployments WHERE controller_id = $1 ORDER BY name";
        let controller = "DELETE FROM controllers WHERE id = $1";
        let job = "UPDATE jobs SET controller_id = NULL WHERE controller_id = $1";
        let result = on_writer!(self, |pool| {
            let mut tx = pool.begin().await?;
            let names: Vec<String> = sqlx::query_scalar(deployed)
                .bind(id)
                .fetch_all(&mut *tx)
                .await?;
            if !names.is_empty() {
                Deletion::Deployed(names)
            } else {
                let deleted = sqlx::query(controller)
                    .bind(id)
                    .execute(&mut *tx)
                    .await?
                    .rows_affected();
                if deleted == 0 {
                    Deletion::NotFound
                } else {
                    sqlx::query(job).bind(id).execute(&mut *tx).await?;
                    tx.commit().await?;
                    Deletion::Deleted {
                        controllers: vec![id.to_string()],
                    }
                }
            }
        });
        Ok(result)
    }

    /// Delete the ended jobs last changed before `ended_before` (RFC 3339
    /// UTC text as stored; `None`: keep every job) none of whose
    /// controllers is deployed, with their controllers, and the
    /// idempotency keys created before `keys_before_ms`.
    pub async fn sweep(
        &self,
        ended_before: Option<&str>,
        keys_before_ms: i64,
    ) -> Result<Swept, DbError> {
        let controllers = format!(
            "DELETE FROM controllers WHERE job_id IN (SELECT id FROM jobs WHERE {EXPIRED_JOB})
             RETURNING id"
        );
        let jobs = format!("DELETE FROM jobs WHERE {EXPIRED_JOB}");
        let keys = "DELETE FROM idempotency_keys WHERE created_ms < $1";
        Ok(on_writer!(self, |pool| {
            let mut tx = pool.begin().await?;
            let mut swept = Swept::default();
            if let Some(cutoff) = ended_before {
                swept.controllers = sqlx::query_scalar(sqlx::AssertSqlSafe(controllers))
                    .bind(cutoff)
                    .bind(JobStatus::Queued)
                    .bind(JobStatus::Running)
                    .fetch_all(&mut *tx)
                    .await?;
                swept.jobs = sqlx::query(sqlx::AssertSqlSafe(jobs))
                    .bind(cutoff)
                    .bind(JobStatus::Queued)
                    .bind(JobStatus::Running)
                    .execute(&mut *tx)
                    .await?
                    .rows_affected();
            }
            swept.keys = sqlx::query(keys)
                .bind(keys_before_ms)
                .execute(&mut *tx)
                .await?
                .rows_affected();
            tx.commit().await?;
            swept
        }))
    }
}

impl DbError {
    /// A write refused because a row still refers to the one it would
    /// delete (a deployment that named a controller meanwhile).
    pub fn is_reference_conflict(&self) -> bool {
        matches!(self, DbError::Query(sqlx::Error::Database(e)) if e.is_foreign_key_violation())
    }
}

/// The milliseconds clock as the keys store it, `age` ago.
pub fn ms_ago(age: std::time::Duration) -> i64 {
    now_ms().saturating_sub(age.as_millis().min(i64::MAX as u128) as i64)
}
