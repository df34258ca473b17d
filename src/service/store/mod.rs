//! Storage and the table-backed job queue, on SQLite or Postgres.
//!
//! Every query is written once, as text both engines accept (`$n`
//! parameters, `RETURNING`, `ON CONFLICT`), and compiled for each pool by
//! the `on_writer!` / `on_reader!` macros; the few fragments the dialects
//! spell differently are in [`Dialect`].
//!
//! SQLite: one writer connection serialises every write (SQLite allows one
//! writer at a time anyway; queueing here avoids busy errors), a small pool
//! of readers works beside it thanks to WAL, and one process owns the file.
//! Postgres: one pool shared by any number of processes; the queue claims
//! with `FOR UPDATE SKIP LOCKED`, and leases and attempt fencing keep each
//! job with one run at a time.

mod error;
mod location;
mod time;
mod types;

use std::path::Path;
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde_json::Value;
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

pub use error::DbError;
pub use location::DatabaseLocation;
pub use time::{parse_time, stored_time};
pub use types::{DeploymentName, InvalidDeploymentName, JobStatus};

use crate::engine::verify::certificate::{Assumption, Verdict};

/// The embedded SQLite migrations, applied at start.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");
/// The same schema for Postgres, one file per SQLite file with the same
/// version (a test keeps the two sets and their tables in step).
pub static POSTGRES_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/postgres");

/// The Postgres channels the schema's triggers notify (`migrations/postgres`).
pub const DEPLOYMENTS_CHANNEL: &str = "cbc_deployments";
pub const JOBS_CHANNEL: &str = "cbc_jobs";

/// What the two SQL dialects spell differently.
struct Dialect {
    /// The current time as RFC 3339 UTC text with milliseconds.
    now: &'static str,
    /// Appended to the claim's sub-select: other processes skip the row
    /// this one is taking instead of waiting for it.
    skip_locked: &'static str,
    /// The certificate's `assumptions` array as JSON text, or NULL.
    assumptions: &'static str,
    /// Serialises submissions, so the queue limit holds across processes
    /// (SQLite has one writer, which serialises them already).
    queue_lock: Option<&'static str>,
    /// Milliseconds since a row's `created_at`, as a whole number.
    age_ms: &'static str,
}

const SQLITE: Dialect = Dialect {
    now: "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
    skip_locked: "",
    assumptions: "json_extract(certificate, '$.assumptions')",
    queue_lock: None,
    age_ms: "CAST((julianday('now') - julianday(created_at)) * 86400000 AS INTEGER)",
};

const POSTGRES: Dialect = Dialect {
    now: "to_char(statement_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"')",
    skip_locked: " FOR UPDATE SKIP LOCKED",
    assumptions: "certificate::json ->> 'assumptions'",
    // Any constant key; held until the submitting transaction ends.
    queue_lock: Some("SELECT pg_advisory_xact_lock(7240321)"),
    age_ms: "CAST(EXTRACT(EPOCH FROM (statement_timestamp() - CAST(created_at AS timestamptz))) \
             * 1000 AS BIGINT)",
};

#[derive(Clone)]
enum Pools {
    Sqlite {
        writer: SqlitePool,
        reader: SqlitePool,
    },
    Postgres(PgPool),
}

/// `$body` once per engine, with `$pool` the pool that writes.
macro_rules! on_writer {
    ($db:expr, |$pool:ident| $body:expr) => {
        match &$db.pools {
            Pools::Sqlite { writer: $pool, .. } => $body,
            Pools::Postgres($pool) => $body,
        }
    };
}

/// `$body` once per engine, with `$pool` the pool that reads.
macro_rules! on_reader {
    ($db:expr, |$pool:ident| $body:expr) => {
        match &$db.pools {
            Pools::Sqlite { reader: $pool, .. } => $body,
            Pools::Postgres($pool) => $body,
        }
    };
}

/// Run the take-back statement `$sql` on `$executor`; the statuses it set.
macro_rules! take_back {
    ($executor:expr, $sql:expr, $now:expr, $max_attempts:expr) => {
        sqlx::query_scalar::<_, JobStatus>(sqlx::AssertSqlSafe($sql))
            .bind($max_attempts as i64)
            .bind($now)
            .bind(JobStatus::Cancelled)
            .bind(JobStatus::Failed)
            .bind(JobStatus::Queued)
            .bind(JobStatus::Running)
            .fetch_all($executor)
            .await?
    };
}

// After the macros above, which it uses.
mod lifecycle;

pub use lifecycle::{Deletion, IdempotencyKey, KeyRecord, Swept, ms_ago};

mod deployments;
mod shards;

pub use shards::{ClaimedShard, NewShard, PassProgress, ShardKey, ShardResult};

pub use deployments::{
    ChangeKind, ChangeRefused, DeploymentChange, DeploymentChangeRow, DeploymentRow, IfMatch,
};

#[derive(Clone)]
pub struct Database {
    pools: Pools,
}

/// A job row without its (large) document and checkpoint.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct JobRow {
    pub seq: i64,
    pub id: String,
    pub name: String,
    pub status: JobStatus,
    pub max_iterations: i64,
    pub eta: f64,
    pub attempts: i64,
    pub cancel_requested: bool,
    pub progress: Option<String>,
    pub controller_id: Option<String>,
    pub error: Option<String>,
    /// JSON array of located problems, when the job failed because of its document.
    pub problems: Option<String>,
    pub created_at: String,
    pub updated_at: String,
}

const JOB_COLUMNS: &str = "seq, id, name, status, max_iterations, eta, attempts, \
     (cancel_requested <> 0) AS cancel_requested, progress, controller_id, error, problems, \
     created_at, updated_at";

pub struct NewJob<'a> {
    pub id: &'a str,
    pub name: &'a str,
    pub spec: &'a Value,
    pub job_sha256: &'a str,
    pub max_iterations: u64,
    pub eta: f64,
}

/// What a worker gets when it claims a job. `attempt` fences every later
/// write: a worker whose lease was taken over cannot overwrite the new run.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct ClaimedJob {
    pub id: String,
    pub spec: String,
    pub checkpoint: Option<String>,
    #[sqlx(rename = "attempts")]
    pub attempt: i64,
    pub cancel_requested: bool,
    /// Milliseconds from submission to this claim, on a job's first claim
    /// only (later claims resume a job that already ran).
    pub queue_wait_ms: Option<i64>,
}

pub struct NewController<'a> {
    pub id: &'a str,
    pub job_id: &'a str,
    pub verdict: Verdict,
    pub input_dim: usize,
    pub output_dim: usize,
    pub state_lower: &'a [f64],
    pub state_upper: &'a [f64],
    pub controller_sha256: &'a str,
    pub weights: &'a str,
    pub certificate: &'a str,
}

#[derive(Debug, Clone)]
pub struct ControllerRow {
    /// The paging cursor: SQLite's implicit `rowid`, a Postgres identity
    /// column of that name.
    pub cursor: i64,
    pub id: String,
    pub job_id: String,
    pub verdict: Verdict,
    /// From the certificate: what a `certified_under_assumptions` verdict
    /// rests on (empty otherwise, and in certificates older than the field).
    pub assumptions: Vec<Assumption>,
    pub input_dim: i64,
    pub output_dim: i64,
    pub state_lower: Vec<f64>,
    pub state_upper: Vec<f64>,
    pub controller_sha256: String,
    pub created_at: String,
}

/// A controller row as stored, before its JSON columns are read.
#[derive(sqlx::FromRow)]
struct StoredController {
    cursor: i64,
    id: String,
    job_id: String,
    verdict: String,
    assumptions: Option<String>,
    input_dim: i64,
    output_dim: i64,
    state_lower: String,
    state_upper: String,
    controller_sha256: String,
    created_at: String,
}

impl TryFrom<StoredController> for ControllerRow {
    type Error = DbError;

    fn try_from(row: StoredController) -> Result<ControllerRow, DbError> {
        let verdict = Verdict::parse(&row.verdict)
            .ok_or_else(|| DbError::corrupt("verdict", format!("{:?}", row.verdict)))?;
        let assumptions = match row.assumptions {
            Some(text) => {
                serde_json::from_str(&text).map_err(|e| DbError::corrupt("assumptions", e))?
            }
            None => Vec::new(),
        };
        let floats = |text: &str| -> Result<Vec<f64>, DbError> {
            serde_json::from_str(text).map_err(|e| DbError::corrupt("state set", e))
        };
        Ok(ControllerRow {
            cursor: row.cursor,
            verdict,
            assumptions,
            state_lower: floats(&row.state_lower)?,
            state_upper: floats(&row.state_upper)?,
            id: row.id,
            job_id: row.job_id,
            input_dim: row.input_dim,
            output_dim: row.output_dim,
            controller_sha256: row.controller_sha256,
            created_at: row.created_at,
        })
    }
}

/// What happened to the jobs a restart or the lease reaper took back.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Recovered {
    pub requeued: u64,
    pub failed: u64,
    pub cancelled: u64,
}

pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or_default()
}

fn sqlite_options(path: &Path) -> SqliteConnectOptions {
    SqliteConnectOptions::new()
        .filename(path)
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        // NORMAL in WAL mode is durable across process crashes; only a power
        // loss may drop the last transactions.
        .synchronous(SqliteSynchronous::Normal)
        .busy_timeout(Duration::from_secs(5))
        .foreign_keys(true)
}

/// Postgres notifications of the schema's triggers; lost ones (while the
/// connection is re-established) are made up for by the caller's poll.
pub struct ChangeFeed(PgListener);

/// What a notification is about.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    Deployment,
    JobQueued,
}

impl ChangeFeed {
    /// The next notification; an error means the connection broke (the
    /// listener reconnects on the next call).
    pub async fn next(&mut self) -> Result<Change, DbError> {
        let notification = self.0.recv().await?;
        Ok(if notification.channel() == JOBS_CHANNEL {
            Change::JobQueued
        } else {
            Change::Deployment
        })
    }
}

impl Database {
    /// Open (creating a SQLite file and its directories) and migrate.
    pub async fn open(location: &DatabaseLocation) -> Result<Database, DbError> {
        match location {
            DatabaseLocation::Sqlite(path) => Database::open_sqlite(path).await,
            DatabaseLocation::Postgres(options) => Database::open_postgres(options).await,
        }
    }

    async fn open_sqlite(path: &Path) -> Result<Database, DbError> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|source| DbError::Directory {
                path: parent.to_path_buf(),
                source,
            })?;
        }
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(sqlite_options(path))
            .await?;
        MIGRATOR.run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(sqlite_options(path).create_if_missing(false))
            .await?;
        Ok(Database {
            pools: Pools::Sqlite { writer, reader },
        })
    }

    /// Processes that start together migrate one after another: sqlx holds
    /// an advisory lock while it migrates.
    async fn open_postgres(options: &PgConnectOptions) -> Result<Database, DbError> {
        let pool = PgPoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options.clone())
            .await?;
        POSTGRES_MIGRATOR.run(&pool).await?;
        Ok(Database {
            pools: Pools::Postgres(pool),
        })
    }

    fn dialect(&self) -> &'static Dialect {
        match self.pools {
            Pools::Sqlite { .. } => &SQLITE,
            Pools::Postgres(_) => &POSTGRES,
        }
    }

    fn migrator(&self) -> &'static sqlx::migrate::Migrator {
        match self.pools {
            Pools::Sqlite { .. } => &MIGRATOR,
            Pools::Postgres(_) => &POSTGRES_MIGRATOR,
        }
    }

    /// Whether other processes may share this database.
    pub fn is_shared(&self) -> bool {
        matches!(self.pools, Pools::Postgres(_))
    }

    pub async fn close(&self) {
        match &self.pools {
            Pools::Sqlite { writer, reader } => {
                reader.close().await;
                writer.close().await;
            }
            Pools::Postgres(pool) => pool.close().await,
        }
    }

    /// Postgres notifications of deployment changes and new jobs; `None`
    /// on SQLite, where this process makes every change itself.
    pub async fn change_feed(&self) -> Result<Option<ChangeFeed>, DbError> {
        let Pools::Postgres(pool) = &self.pools else {
            return Ok(None);
        };
        let mut listener = PgListener::connect_with(pool).await?;
        listener
            .listen_all([DEPLOYMENTS_CHANNEL, JOBS_CHANNEL])
            .await?;
        Ok(Some(ChangeFeed(listener)))
    }

    /// Readiness: the database answers and every embedded migration is applied.
    pub async fn check_ready(&self) -> Result<(), String> {
        let sql = "SELECT COUNT(*) FROM _sqlx_migrations WHERE success";
        let applied: i64 = on_reader!(self, |pool| sqlx::query_scalar(sql).fetch_one(pool).await)
            .map_err(|e| format!("database unreachable: {e}"))?;
        let expected = self.migrator().iter().count() as i64;
        if applied < expected {
            return Err(format!("{applied} of {expected} migrations applied"));
        }
        Ok(())
    }

    // ----- jobs ---------------------------------------------------------

    /// Insert a queued job unless the queue already holds `max_queued`, and
    /// with it its idempotency key unless a live one is taken. Atomic: SQLite
    /// has one writer, and on Postgres submissions take the queue lock (and
    /// a second insert of a key waits for the first to commit).
    pub async fn insert_job(
        &self,
        job: &NewJob<'_>,
        max_queued: usize,
        key: Option<&IdempotencyKey<'_>>,
    ) -> Result<Inserted, DbError> {
        let sql = "INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta)
             SELECT $1, $2, $3, $4, $5, $6, $7
             WHERE (SELECT COUNT(*) FROM jobs WHERE status = $3) < $8";
        let queue_lock = self.dialect().queue_lock;
        let inserted = on_writer!(self, |pool| {
            let mut tx = pool.begin().await?;
            if let Some(lock) = queue_lock {
                sqlx::query(lock).execute(&mut *tx).await?;
            }
            let result = sqlx::query(sql)
                .bind(job.id)
                .bind(job.name)
                .bind(JobStatus::Queued)
                .bind(job.spec.to_string())
                .bind(job.job_sha256)
                .bind(job.max_iterations as i64)
                .bind(job.eta)
                .bind(max_queued as i64)
                .execute(&mut *tx)
                .await?;
            if result.rows_affected() == 0 {
                Inserted::QueueFull
            } else if let Some(key) = key
                && sqlx::query(lifecycle::CLAIM_KEY)
                    .bind(key.key)
                    .bind(key.request_sha256)
                    .bind(job.id)
                    .bind(now_ms())
                    .bind(key.live_since_ms)
                    .execute(&mut *tx)
                    .await?
                    .rows_affected()
                    == 0
            {
                // Dropping the transaction rolls the job back.
                Inserted::KeyTaken
            } else {
                tx.commit().await?;
                Inserted::Queued
            }
        });
        Ok(inserted)
    }

    pub async fn job(&self, id: &str) -> Result<Option<JobRow>, DbError> {
        let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1");
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(id)
                .fetch_optional(pool)
                .await?
        }))
    }

    /// Newest first; `before` is the `seq` cursor of the previous page.
    pub async fn list_jobs(
        &self,
        before: Option<i64>,
        status: Option<JobStatus>,
        limit: u32,
    ) -> Result<Vec<JobRow>, DbError> {
        let sql = format!(
            "SELECT {JOB_COLUMNS} FROM jobs
             WHERE ($1 IS NULL OR seq < $1) AND ($2 IS NULL OR status = $2)
             ORDER BY seq DESC LIMIT $3"
        );
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(before)
                .bind(status)
                .bind(limit as i64)
                .fetch_all(pool)
                .await?
        }))
    }

    pub async fn count_by_status(&self) -> Result<Vec<(JobStatus, i64)>, DbError> {
        let sql = "SELECT status, COUNT(*) FROM jobs GROUP BY status";
        let present: Vec<(JobStatus, i64)> =
            on_reader!(self, |pool| sqlx::query_as(sql).fetch_all(pool).await?);
        Ok(JobStatus::ALL
            .iter()
            .map(|status| {
                let n = present.iter().find(|(s, _)| s == status).map_or(0, |p| p.1);
                (*status, n)
            })
            .collect())
    }

    /// Cancel: a queued job ends at once, a running one gets the flag its
    /// worker polls. `None` when the job is not queued or running.
    pub async fn request_cancel(&self, id: &str) -> Result<Option<JobStatus>, DbError> {
        let sql = format!(
            "UPDATE jobs SET cancel_requested = 1, updated_at = {now},
                 status = CASE WHEN status = $2 THEN $3 ELSE status END
             WHERE id = $1 AND status IN ($2, $4)
             RETURNING status",
            now = self.dialect().now
        );
        Ok(on_writer!(self, |pool| {
            sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
                .bind(id)
                .bind(JobStatus::Queued)
                .bind(JobStatus::Cancelled)
                .bind(JobStatus::Running)
                .fetch_optional(pool)
                .await?
        }))
    }

    /// Claim the oldest queued job in one statement, so two workers can
    /// never take the same one (on Postgres the row is locked by the
    /// sub-select, and other processes skip it rather than wait).
    pub async fn claim_next(&self, lease: Duration) -> Result<Option<ClaimedJob>, DbError> {
        let dialect = self.dialect();
        let sql = format!(
            "UPDATE jobs SET status = $2, attempts = attempts + 1, run_checkpoints = 0,
                 lease_until_ms = $1, updated_at = {now}
             WHERE status = $3 AND seq = (SELECT seq FROM jobs WHERE status = $3
                                          ORDER BY seq LIMIT 1{skip_locked})
             RETURNING id, spec, checkpoint, attempts, (cancel_requested <> 0) AS cancel_requested,
                 CASE WHEN attempts = 1 THEN {age_ms} END AS queue_wait_ms",
            now = dialect.now,
            skip_locked = dialect.skip_locked,
            age_ms = dialect.age_ms
        );
        Ok(on_writer!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(now_ms() + lease.as_millis() as i64)
                .bind(JobStatus::Running)
                .bind(JobStatus::Queued)
                .fetch_optional(pool)
                .await?
        }))
    }

    /// Extend the lease; returns the cancel flag, or `None` if this run no
    /// longer owns the job.
    pub async fn heartbeat(
        &self,
        id: &str,
        attempt: i64,
        lease: Duration,
    ) -> Result<Option<bool>, DbError> {
        let sql = format!(
            "UPDATE jobs SET lease_until_ms = $1, updated_at = {now}
             WHERE id = $2 AND attempts = $3 AND status = $4
             RETURNING (cancel_requested <> 0)",
            now = self.dialect().now
        );
        Ok(on_writer!(self, |pool| {
            sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
                .bind(now_ms() + lease.as_millis() as i64)
                .bind(id)
                .bind(attempt)
                .bind(JobStatus::Running)
                .fetch_optional(pool)
                .await?
        }))
    }

    pub async fn save_progress(
        &self,
        id: &str,
        attempt: i64,
        progress: &str,
        checkpoint: Option<&str>,
    ) -> Result<(), DbError> {
        let sql = format!(
            "UPDATE jobs SET progress = $1, checkpoint = COALESCE($2, checkpoint),
                 run_checkpoints = run_checkpoints + CASE WHEN $2 IS NULL THEN 0 ELSE 1 END,
                 updated_at = {now}
             WHERE id = $3 AND attempts = $4 AND status = $5",
            now = self.dialect().now
        );
        on_writer!(self, |pool| {
            sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(progress)
                .bind(checkpoint)
                .bind(id)
                .bind(attempt)
                .bind(JobStatus::Running)
                .execute(pool)
                .await?
                .rows_affected()
        });
        Ok(())
    }

    /// End a run with a terminal status other than a controller result.
    pub async fn finish_job(
        &self,
        id: &str,
        attempt: i64,
        status: JobStatus,
        error: Option<&str>,
        problems: Option<&str>,
    ) -> Result<(), DbError> {
        let sql = format!(
            "UPDATE jobs SET status = $1, error = $2, problems = $6, lease_until_ms = NULL,
                 checkpoint = NULL, updated_at = {now}
             WHERE id = $3 AND attempts = $4 AND status = $5",
            now = self.dialect().now
        );
        on_writer!(self, |pool| {
            sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(status)
                .bind(error)
                .bind(id)
                .bind(attempt)
                .bind(JobStatus::Running)
                .bind(problems)
                .execute(pool)
                .await?
                .rows_affected()
        });
        Ok(())
    }

    /// Hand a job back at shutdown: queued again with its checkpoint, and the
    /// claim does not count as an attempt. A cancel requested meanwhile wins.
    pub async fn hand_back(&self, id: &str, attempt: i64) -> Result<(), DbError> {
        let sql = format!(
            "UPDATE jobs SET
                 status = CASE WHEN cancel_requested = 1 THEN $3 ELSE $4 END,
                 attempts = attempts - 1, lease_until_ms = NULL, updated_at = {now}
             WHERE id = $1 AND attempts = $2 AND status = $5",
            now = self.dialect().now
        );
        on_writer!(self, |pool| {
            sqlx::query(sqlx::AssertSqlSafe(sql))
                .bind(id)
                .bind(attempt)
                .bind(JobStatus::Cancelled)
                .bind(JobStatus::Queued)
                .bind(JobStatus::Running)
                .execute(pool)
                .await?
                .rows_affected()
        });
        Ok(())
    }

    /// Store the controller and its certificate and end the job, atomically.
    /// `false`: fenced, another run owns the job now, and nothing is stored.
    pub async fn finish_with_controller(
        &self,
        attempt: i64,
        controller: &NewController<'_>,
        final_progress: Option<&str>,
    ) -> Result<bool, DbError> {
        let finish = format!(
            "UPDATE jobs SET status = $1, controller_id = $2, lease_until_ms = NULL,
                 checkpoint = NULL, progress = COALESCE($3, progress), updated_at = {now}
             WHERE id = $4 AND attempts = $5 AND status = $6",
            now = self.dialect().now
        );
        let insert = "INSERT INTO controllers (id, job_id, verdict, input_dim, output_dim,
                 state_lower, state_upper, controller_sha256, weights, certificate)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)";
        let floats = |v: &[f64]| serde_json::to_string(v).expect("floats serialise");
        Ok(on_writer!(self, |pool| {
            let mut tx = pool.begin().await?;
            let updated = sqlx::query(sqlx::AssertSqlSafe(finish))
                .bind(JobStatus::from(controller.verdict))
                .bind(controller.id)
                .bind(final_progress)
                .bind(controller.job_id)
                .bind(attempt)
                .bind(JobStatus::Running)
                .execute(&mut *tx)
                .await?;
            if updated.rows_affected() == 0 {
                tx.rollback().await?;
                false
            } else {
                sqlx::query(insert)
                    .bind(controller.id)
                    .bind(controller.job_id)
                    .bind(controller.verdict.as_str())
                    .bind(controller.input_dim as i64)
                    .bind(controller.output_dim as i64)
                    .bind(floats(controller.state_lower))
                    .bind(floats(controller.state_upper))
                    .bind(controller.controller_sha256)
                    .bind(controller.weights)
                    .bind(controller.certificate)
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                true
            }
        }))
    }

    /// At start-up of the one process a SQLite file allows, with its lock
    /// held: every job still `running` belongs to a process that died.
    /// Resume it (its checkpoint is kept), unless it was being cancelled, or
    /// the death counts against it and it has used up its attempts.
    /// (On Postgres other processes may be alive: their jobs come back
    /// through [`Database::reap_expired`] once their leases run out.)
    ///
    /// A death counts against a job only when the job looks like its cause:
    /// it was the only job running, and its run had saved no checkpoint. A
    /// run that made progress is not what kills the server (resuming it only
    /// gets further), and with several jobs running the culprit is unknown;
    /// so operators' restarts and kills do not fail jobs, while a job that
    /// brings the server down before it gets anywhere is failed after
    /// `max_attempts` such deaths.
    pub async fn recover_orphans(&self, max_attempts: u32) -> Result<Recovered, DbError> {
        let Pools::Sqlite { writer, .. } = &self.pools else {
            return Ok(Recovered::default());
        };
        let mut tx = writer.begin().await?;
        let running: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE status = $1")
            .bind(JobStatus::Running)
            .fetch_one(&mut *tx)
            .await?;
        let strike = if running == 1 {
            "run_checkpoints = 0"
        } else {
            "0 = 1"
        };
        let sql = take_back_sql(&SQLITE, strike);
        let statuses = take_back!(&mut *tx, sql, None::<i64>, max_attempts);
        tx.commit().await?;
        Ok(Recovered::count(statuses))
    }

    /// Take back running jobs whose lease expired: the process died or
    /// stopped renewing its lease. It counts against the job like a death,
    /// when the run had saved no checkpoint.
    pub async fn reap_expired(&self, max_attempts: u32) -> Result<Recovered, DbError> {
        let sql = take_back_sql(self.dialect(), "run_checkpoints = 0");
        let statuses = on_writer!(self, |pool| take_back!(
            pool,
            sql,
            Some(now_ms()),
            max_attempts
        ));
        Ok(Recovered::count(statuses))
    }

    // ----- controllers ----------------------------------------------------

    fn controller_columns(&self) -> String {
        // Only the assumptions of the certificate, not the whole document.
        format!(
            "rowid AS cursor, id, job_id, verdict, {} AS assumptions, input_dim, output_dim, \
             state_lower, state_upper, controller_sha256, created_at",
            self.dialect().assumptions
        )
    }

    pub async fn controller(&self, id: &str) -> Result<Option<ControllerRow>, DbError> {
        let sql = format!(
            "SELECT {} FROM controllers WHERE id = $1",
            self.controller_columns()
        );
        let row: Option<StoredController> = on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(id)
                .fetch_optional(pool)
                .await?
        });
        row.map(ControllerRow::try_from).transpose()
    }

    /// Newest first (`before` is the previous page's last cursor), of
    /// those that pass `filter`.
    pub async fn list_controllers(
        &self,
        before: Option<i64>,
        filter: &ControllerFilter<'_>,
        limit: u32,
    ) -> Result<Vec<ControllerRow>, DbError> {
        // Timestamps are stored as fixed-width RFC 3339 UTC text, which
        // orders as the times do.
        let sql = format!(
            "SELECT {} FROM controllers
             WHERE ($1 IS NULL OR rowid < $1) AND ($2 IS NULL OR job_id = $2)
                   AND ($3 IS NULL OR verdict = $3)
                   AND ($5 IS NULL OR created_at >= $5) AND ($6 IS NULL OR created_at < $6)
             ORDER BY rowid DESC LIMIT $4",
            self.controller_columns()
        );
        let rows: Vec<StoredController> = on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(before)
                .bind(filter.job_id)
                .bind(filter.verdict.map(Verdict::as_str))
                .bind(limit as i64)
                .bind(filter.created_after.as_deref())
                .bind(filter.created_before.as_deref())
                .fetch_all(pool)
                .await?
        });
        rows.into_iter().map(ControllerRow::try_from).collect()
    }

    /// The job document as stored at submission (normalised, defaults filled in).
    pub async fn job_document(&self, id: &str) -> Result<Option<String>, DbError> {
        Ok(on_reader!(self, |pool| {
            sqlx::query_scalar("SELECT spec FROM jobs WHERE id = $1")
                .bind(id)
                .fetch_optional(pool)
                .await?
        }))
    }

    /// The checkpoint of a job that has not ended (`None` before its first
    /// certificate check and once it has ended).
    pub async fn job_checkpoint(&self, id: &str) -> Result<Option<String>, DbError> {
        let checkpoint: Option<Option<String>> = on_reader!(self, |pool| {
            sqlx::query_scalar("SELECT checkpoint FROM jobs WHERE id = $1")
                .bind(id)
                .fetch_optional(pool)
                .await?
        });
        Ok(checkpoint.flatten())
    }

    /// `certificate` or `weights` text of a controller.
    pub async fn controller_document(
        &self,
        id: &str,
        document: ControllerDocument,
    ) -> Result<Option<String>, DbError> {
        let sql = match document {
            ControllerDocument::Certificate => "SELECT certificate FROM controllers WHERE id = $1",
            ControllerDocument::Weights => "SELECT weights FROM controllers WHERE id = $1",
        };
        Ok(on_reader!(self, |pool| {
            sqlx::query_scalar(sql)
                .bind(id)
                .fetch_optional(pool)
                .await?
        }))
    }
}

/// The statement that requeues (or fails, or cancels) running jobs whose
/// lease ended before `$2` (every running job when `$2` is NULL); `strike`
/// is the SQL condition under which this counts against a job.
fn take_back_sql(dialect: &Dialect, strike: &str) -> String {
    let crashes = format!("(crashes + CASE WHEN {strike} THEN 1 ELSE 0 END)");
    format!(
        "UPDATE jobs SET
             status = CASE WHEN cancel_requested = 1 THEN $3
                           WHEN {crashes} >= $1 THEN $4
                           ELSE $5 END,
             error = CASE WHEN cancel_requested = 0 AND {crashes} >= $1
                          THEN 'the server died ' || {crashes} || ' times while this job ran \
                                alone without saving a checkpoint; giving up'
                          ELSE error END,
             crashes = {crashes},
             lease_until_ms = NULL, updated_at = {now}
         WHERE status = $6 AND ($2 IS NULL OR lease_until_ms < $2)
         RETURNING status",
        now = dialect.now
    )
}

impl Recovered {
    fn count(statuses: Vec<JobStatus>) -> Recovered {
        let mut recovered = Recovered::default();
        for status in statuses {
            match status {
                JobStatus::Queued => recovered.requeued += 1,
                JobStatus::Failed => recovered.failed += 1,
                _ => recovered.cancelled += 1,
            }
        }
        recovered
    }
}

/// What [`Database::insert_job`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Inserted {
    Queued,
    /// The queue holds its limit; nothing was stored.
    QueueFull,
    /// A live row holds the idempotency key; nothing was stored.
    KeyTaken,
}

/// Which controllers a listing keeps; `None` keeps all.
#[derive(Debug, Default)]
pub struct ControllerFilter<'a> {
    pub job_id: Option<&'a str>,
    pub verdict: Option<Verdict>,
    /// Created at or after, as stored: RFC 3339 UTC with milliseconds.
    pub created_after: Option<String>,
    /// Created strictly before, in the same form.
    pub created_before: Option<String>,
}

#[derive(Debug, Clone, Copy)]
pub enum ControllerDocument {
    Certificate,
    Weights,
}

/// Copy the live SQLite database into `target` with `VACUUM INTO`: a
/// consistent snapshot taken through SQLite itself, safe while a server
/// writes. (A Postgres store is backed up with Postgres's own tools.)
pub async fn backup(database: &Path, target: &Path) -> Result<(), DbError> {
    if target.exists() {
        return Err(DbError::BackupExists(target.to_path_buf()));
    }
    if let Some(parent) = target.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|source| DbError::Directory {
            path: parent.to_path_buf(),
            source,
        })?;
    }
    let target_text = target.to_str().ok_or(DbError::BackupPathNotUtf8)?;
    let options = SqliteConnectOptions::from_str("sqlite:")?
        .filename(database)
        .create_if_missing(false)
        .busy_timeout(Duration::from_secs(30));
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(options)
        .await?;
    let result = sqlx::query("VACUUM INTO $1")
        .bind(target_text)
        .execute(&pool)
        .await;
    pool.close().await;
    result?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every migration exists for both engines, under the same version.
    #[test]
    fn the_two_migration_sets_are_in_step() {
        let versions = |m: &sqlx::migrate::Migrator| -> Vec<(i64, String)> {
            m.iter()
                .map(|m| (m.version, m.description.to_string()))
                .collect()
        };
        assert_eq!(versions(&MIGRATOR), versions(&POSTGRES_MIGRATOR));
    }
}
