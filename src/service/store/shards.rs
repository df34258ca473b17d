//! The shard queue of sharded local passes (docs/design.md §8): the owner
//! of a job writes one row per shard of a pass; any process claims a row
//! as it claims a job (`FOR UPDATE SKIP LOCKED`, a lease, an attempt that
//! fences the result), and the owner reads the results back once all are in.

use super::{Database, DbError, JobStatus, Pools, now_ms};

/// A pass's shard as written by its owner.
pub struct NewShard<'a> {
    pub job_id: &'a str,
    pub pass: &'a str,
    pub number: i64,
    pub blocks: (i64, i64),
    pub budget: i64,
    pub stop_at_failure: bool,
    pub network: &'a str,
}

/// Which shard a claim holds; `attempt` fences its writes.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct ShardKey {
    pub job_id: String,
    pub pass: String,
    pub number: i64,
    #[sqlx(rename = "attempts")]
    pub attempt: i64,
}

/// A claimed shard: what a process needs to certify it.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct ClaimedShard {
    #[sqlx(flatten)]
    pub key: ShardKey,
    pub blocks_start: i64,
    pub blocks_end: i64,
    pub budget: i64,
    pub stop_at_failure: bool,
    pub network: String,
}

/// A finished shard's result as stored.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct ShardResult {
    pub number: i64,
    pub blocks_start: i64,
    pub blocks_end: i64,
    pub budget: i64,
    pub result: Vec<u8>,
}

/// How far a pass is: shards done and in all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, sqlx::FromRow)]
pub struct PassProgress {
    pub done: i64,
    pub total: i64,
}

/// A shard of a running job that is queued or whose lease ran out;
/// `$2`/`$3` limit the claim to one pass when not NULL.
const CLAIMABLE: &str = "SELECT job_id, pass, number FROM certify_shards
     WHERE (status = 'queued' OR (status = 'running' AND lease_until_ms < $4))
       AND ($2 IS NULL OR (job_id = $2 AND pass = $3))
       AND EXISTS (SELECT 1 FROM jobs WHERE jobs.id = certify_shards.job_id AND jobs.status = $6)
     ORDER BY job_id, pass, number LIMIT 1";

/// This process, as `claimed_by` names it.
fn claimer() -> String {
    let host = std::env::var("HOSTNAME").unwrap_or_default();
    format!("{host}:{}", std::process::id())
}

impl Database {
    /// Write a pass's shards; rows already there (a pass resumed after its
    /// owner died) are kept with their results.
    pub async fn insert_shards(&self, shards: &[NewShard<'_>]) -> Result<(), DbError> {
        let sql = "INSERT INTO certify_shards (job_id, pass, number, blocks_start, blocks_end,
                 budget, stop_at_failure, network)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8)
             ON CONFLICT (job_id, pass, number) DO NOTHING";
        for s in shards {
            on_writer!(self, |pool| {
                sqlx::query(sql)
                    .bind(s.job_id)
                    .bind(s.pass)
                    .bind(s.number)
                    .bind(s.blocks.0)
                    .bind(s.blocks.1)
                    .bind(s.budget)
                    .bind(i64::from(s.stop_at_failure))
                    .bind(s.network)
                    .execute(pool)
                    .await?
                    .rows_affected()
            });
        }
        Ok(())
    }

    /// Claim a shard (of the pass `only`, when given) with a fresh lease.
    pub async fn claim_shard(
        &self,
        lease: std::time::Duration,
        only: Option<(&str, &str)>,
    ) -> Result<Option<ClaimedShard>, DbError> {
        let sql = format!(
            "UPDATE certify_shards SET status = 'running', attempts = attempts + 1,
                 lease_until_ms = $1, claimed_by = $5
             WHERE (job_id, pass, number) = ({CLAIMABLE}{skip_locked})
             RETURNING job_id, pass, number, attempts, blocks_start, blocks_end, budget,
                 (stop_at_failure <> 0) AS stop_at_failure, network",
            skip_locked = self.dialect().skip_locked
        );
        let now = now_ms();
        Ok(on_writer!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql.as_str()))
                .bind(now + lease.as_millis() as i64)
                .bind(only.map(|o| o.0))
                .bind(only.map(|o| o.1))
                .bind(now)
                .bind(claimer())
                .bind(JobStatus::Running)
                .fetch_optional(pool)
                .await?
        }))
    }

    /// Extend a claimed shard's lease; false when the claim is no longer held.
    pub async fn renew_shard(
        &self,
        key: &ShardKey,
        lease: std::time::Duration,
    ) -> Result<bool, DbError> {
        let sql = "UPDATE certify_shards SET lease_until_ms = $1
             WHERE job_id = $2 AND pass = $3 AND number = $4 AND attempts = $5
               AND status = 'running'";
        let affected = on_writer!(self, |pool| {
            sqlx::query(sql)
                .bind(now_ms() + lease.as_millis() as i64)
                .bind(&key.job_id)
                .bind(&key.pass)
                .bind(key.number)
                .bind(key.attempt)
                .execute(pool)
                .await?
                .rows_affected()
        });
        Ok(affected == 1)
    }

    /// Store a shard's result, only under the claim that holds it: a claim
    /// whose lease ran out and was taken again writes nothing (false).
    pub async fn finish_shard(&self, key: &ShardKey, result: &[u8]) -> Result<bool, DbError> {
        let sql = "UPDATE certify_shards SET status = 'done', result = $1, lease_until_ms = NULL
             WHERE job_id = $2 AND pass = $3 AND number = $4 AND attempts = $5
               AND status = 'running'";
        let affected = on_writer!(self, |pool| {
            sqlx::query(sql)
                .bind(result)
                .bind(&key.job_id)
                .bind(&key.pass)
                .bind(key.number)
                .bind(key.attempt)
                .execute(pool)
                .await?
                .rows_affected()
        });
        Ok(affected == 1)
    }

    pub async fn pass_progress(&self, job_id: &str, pass: &str) -> Result<PassProgress, DbError> {
        let sql = "SELECT COALESCE(SUM(CASE WHEN status = 'done' THEN 1 ELSE 0 END), 0) AS done,
                 COUNT(*) AS total
             FROM certify_shards WHERE job_id = $1 AND pass = $2";
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sql)
                .bind(job_id)
                .bind(pass)
                .fetch_one(pool)
                .await?
        }))
    }

    /// The results of a pass's finished shards, in shard order.
    pub async fn shard_results(
        &self,
        job_id: &str,
        pass: &str,
    ) -> Result<Vec<ShardResult>, DbError> {
        let sql = "SELECT number, blocks_start, blocks_end, budget, result FROM certify_shards
             WHERE job_id = $1 AND pass = $2 AND status = 'done' ORDER BY number";
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sql)
                .bind(job_id)
                .bind(pass)
                .fetch_all(pool)
                .await?
        }))
    }

    /// Drop a pass's rows once its owner has merged them.
    pub async fn delete_pass(&self, job_id: &str, pass: &str) -> Result<(), DbError> {
        let sql = "DELETE FROM certify_shards WHERE job_id = $1 AND pass = $2";
        on_writer!(self, |pool| {
            sqlx::query(sql)
                .bind(job_id)
                .bind(pass)
                .execute(pool)
                .await?
                .rows_affected()
        });
        Ok(())
    }
}
