//! SQLite storage and the table-backed job queue.
//!
//! One writer connection serialises every write (SQLite allows one writer at
//! a time anyway; queueing here avoids busy errors), a small pool of readers
//! works beside it thanks to WAL. All queries are runtime queries.

use std::path::Path;
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde_json::Value;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use sqlx::{Row, Sqlite, Transaction};

use crate::engine::verify::certificate::{Assumption, Verdict};
use crate::service::error::ServiceError;

/// The embedded migrations, applied at start.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!();

const NOW: &str = "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')";

#[derive(Clone)]
pub struct Database {
    writer: SqlitePool,
    reader: SqlitePool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobStatus {
    Queued,
    Running,
    Certified,
    CertifiedUnderAssumptions,
    NotCertified,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub const ALL: [JobStatus; 7] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Certified,
        JobStatus::CertifiedUnderAssumptions,
        JobStatus::NotCertified,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
            JobStatus::Certified => Verdict::Certified.as_str(),
            JobStatus::CertifiedUnderAssumptions => Verdict::CertifiedUnderAssumptions.as_str(),
            JobStatus::NotCertified => Verdict::NotCertified.as_str(),
        }
    }

    pub fn parse(text: &str) -> Option<JobStatus> {
        JobStatus::ALL.into_iter().find(|s| s.as_str() == text)
    }

    pub fn is_terminal(self) -> bool {
        !matches!(self, JobStatus::Queued | JobStatus::Running)
    }
}

/// A job that produced a controller ends with the status of its verdict.
impl From<Verdict> for JobStatus {
    fn from(verdict: Verdict) -> JobStatus {
        match verdict {
            Verdict::Certified => JobStatus::Certified,
            Verdict::CertifiedUnderAssumptions => JobStatus::CertifiedUnderAssumptions,
            Verdict::NotCertified => JobStatus::NotCertified,
        }
    }
}

/// A job row without its (large) document and checkpoint.
#[derive(Debug, Clone)]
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
    pub created_at: String,
    pub updated_at: String,
}

const JOB_COLUMNS: &str = "seq, id, name, status, max_iterations, eta, attempts, cancel_requested, \
     progress, controller_id, error, created_at, updated_at";

impl JobRow {
    fn from_row(row: &SqliteRow) -> Result<JobRow, sqlx::Error> {
        let status: String = row.try_get("status")?;
        Ok(JobRow {
            seq: row.try_get("seq")?,
            id: row.try_get("id")?,
            name: row.try_get("name")?,
            status: JobStatus::parse(&status).ok_or_else(|| {
                sqlx::Error::Decode(format!("unknown job status {status:?}").into())
            })?,
            max_iterations: row.try_get("max_iterations")?,
            eta: row.try_get("eta")?,
            attempts: row.try_get("attempts")?,
            cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
            progress: row.try_get("progress")?,
            controller_id: row.try_get("controller_id")?,
            error: row.try_get("error")?,
            created_at: row.try_get("created_at")?,
            updated_at: row.try_get("updated_at")?,
        })
    }
}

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
#[derive(Debug, Clone)]
pub struct ClaimedJob {
    pub id: String,
    pub spec: String,
    pub checkpoint: Option<String>,
    pub attempt: i64,
    pub cancel_requested: bool,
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

// Only the assumptions of the certificate, not the whole document.
const CONTROLLER_COLUMNS: &str = "id, job_id, verdict, \
     json_extract(certificate, '$.assumptions') AS assumptions, input_dim, output_dim, \
     state_lower, state_upper, controller_sha256, created_at";

impl ControllerRow {
    fn from_row(row: &SqliteRow) -> Result<ControllerRow, sqlx::Error> {
        let verdict: String = row.try_get("verdict")?;
        let assumptions: Option<String> = row.try_get("assumptions")?;
        Ok(ControllerRow {
            id: row.try_get("id")?,
            job_id: row.try_get("job_id")?,
            verdict: Verdict::parse(&verdict).ok_or_else(|| {
                sqlx::Error::Decode(format!("unknown verdict {verdict:?}").into())
            })?,
            assumptions: match assumptions {
                Some(text) => {
                    serde_json::from_str(&text).map_err(|e| sqlx::Error::Decode(Box::new(e)))?
                }
                None => Vec::new(),
            },
            input_dim: row.try_get("input_dim")?,
            output_dim: row.try_get("output_dim")?,
            state_lower: json_floats(&row.try_get::<String, _>("state_lower")?)?,
            state_upper: json_floats(&row.try_get::<String, _>("state_upper")?)?,
            controller_sha256: row.try_get("controller_sha256")?,
            created_at: row.try_get("created_at")?,
        })
    }
}

#[derive(Debug, Clone)]
pub struct DeploymentRow {
    pub name: String,
    pub controller_id: String,
    pub revision: i64,
    pub created_at: String,
    pub updated_at: String,
}

impl DeploymentRow {
    fn from_row(row: &SqliteRow) -> Result<DeploymentRow, sqlx::Error> {
        Ok(DeploymentRow {
            name: row.try_get("name")?,
            controller_id: row.try_get("controller_id")?,
            revision: row.try_get("revision")?,
            created_at: row.try_get("created_at")?,
            updated_at: row.try_get("updated_at")?,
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

fn options(path: &Path) -> SqliteConnectOptions {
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

fn json_floats(text: &str) -> Result<Vec<f64>, sqlx::Error> {
    serde_json::from_str(text).map_err(|e| sqlx::Error::Decode(Box::new(e)))
}

impl Database {
    /// Open (creating the file and its directories) and migrate.
    pub async fn open(path: &Path) -> Result<Database, sqlx::Error> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)?;
        }
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options(path))
            .await?;
        MIGRATOR.run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options(path).create_if_missing(false))
            .await?;
        Ok(Database { writer, reader })
    }

    pub async fn close(&self) {
        self.reader.close().await;
        self.writer.close().await;
    }

    /// Readiness: the database answers and every embedded migration is applied.
    pub async fn check_ready(&self) -> Result<(), String> {
        let applied: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations WHERE success = 1")
                .fetch_one(&self.reader)
                .await
                .map_err(|e| format!("database unreachable: {e}"))?;
        let expected = MIGRATOR.iter().count() as i64;
        if applied < expected {
            return Err(format!("{applied} of {expected} migrations applied"));
        }
        Ok(())
    }

    // ----- jobs ---------------------------------------------------------

    /// Insert a queued job unless the queue already holds `max_queued`;
    /// `false` means the queue is full. Atomic because there is one writer.
    pub async fn insert_job(
        &self,
        job: &NewJob<'_>,
        max_queued: usize,
    ) -> Result<bool, sqlx::Error> {
        let result = sqlx::query(
            "INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta)
             SELECT ?1, ?2, 'queued', ?3, ?4, ?5, ?6
             WHERE (SELECT COUNT(*) FROM jobs WHERE status = 'queued') < ?7",
        )
        .bind(job.id)
        .bind(job.name)
        .bind(job.spec.to_string())
        .bind(job.job_sha256)
        .bind(job.max_iterations as i64)
        .bind(job.eta)
        .bind(max_queued as i64)
        .execute(&self.writer)
        .await?;
        Ok(result.rows_affected() == 1)
    }

    pub async fn job(&self, id: &str) -> Result<Option<JobRow>, sqlx::Error> {
        let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = ?1");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        row.as_ref().map(JobRow::from_row).transpose()
    }

    /// Newest first; `before` is the `seq` cursor of the previous page.
    pub async fn list_jobs(
        &self,
        before: Option<i64>,
        status: Option<JobStatus>,
        limit: u32,
    ) -> Result<Vec<JobRow>, sqlx::Error> {
        let sql = format!(
            "SELECT {JOB_COLUMNS} FROM jobs
             WHERE (?1 IS NULL OR seq < ?1) AND (?2 IS NULL OR status = ?2)
             ORDER BY seq DESC LIMIT ?3"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(before)
            .bind(status.map(JobStatus::as_str))
            .bind(limit as i64)
            .fetch_all(&self.reader)
            .await?;
        rows.iter().map(JobRow::from_row).collect()
    }

    pub async fn count_by_status(&self) -> Result<Vec<(JobStatus, i64)>, sqlx::Error> {
        let rows = sqlx::query("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status")
            .fetch_all(&self.reader)
            .await?;
        let mut counts: Vec<(JobStatus, i64)> = JobStatus::ALL.iter().map(|s| (*s, 0)).collect();
        for row in rows {
            let status: String = row.try_get("status")?;
            let n: i64 = row.try_get("n")?;
            if let Some(entry) = counts.iter_mut().find(|(s, _)| s.as_str() == status) {
                entry.1 = n;
            }
        }
        Ok(counts)
    }

    /// Cancel: a queued job ends at once, a running one gets the flag its
    /// worker polls. `None` when the job is not queued or running.
    pub async fn request_cancel(&self, id: &str) -> Result<Option<JobStatus>, sqlx::Error> {
        let sql = format!(
            "UPDATE jobs SET cancel_requested = 1, updated_at = {NOW},
                 status = CASE WHEN status = 'queued' THEN 'cancelled' ELSE status END
             WHERE id = ?1 AND status IN ('queued', 'running')
             RETURNING status"
        );
        let status: Option<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .bind(id)
            .fetch_optional(&self.writer)
            .await?;
        Ok(status.as_deref().and_then(JobStatus::parse))
    }

    /// Claim the oldest queued job in one statement, so two workers can
    /// never take the same one.
    pub async fn claim_next(&self, lease: Duration) -> Result<Option<ClaimedJob>, sqlx::Error> {
        let sql = format!(
            "UPDATE jobs SET status = 'running', attempts = attempts + 1, run_checkpoints = 0,
                 lease_until_ms = ?1, updated_at = {NOW}
             WHERE seq = (SELECT seq FROM jobs WHERE status = 'queued' ORDER BY seq LIMIT 1)
             RETURNING id, spec, checkpoint, attempts, cancel_requested"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(now_ms() + lease.as_millis() as i64)
            .fetch_optional(&self.writer)
            .await?;
        row.map(|row| {
            Ok(ClaimedJob {
                id: row.try_get("id")?,
                spec: row.try_get("spec")?,
                checkpoint: row.try_get("checkpoint")?,
                attempt: row.try_get("attempts")?,
                cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
            })
        })
        .transpose()
    }

    /// Extend the lease; returns the cancel flag, or `None` if this run no
    /// longer owns the job.
    pub async fn heartbeat(
        &self,
        id: &str,
        attempt: i64,
        lease: Duration,
    ) -> Result<Option<bool>, sqlx::Error> {
        let sql = format!(
            "UPDATE jobs SET lease_until_ms = ?1, updated_at = {NOW}
             WHERE id = ?2 AND attempts = ?3 AND status = 'running'
             RETURNING cancel_requested"
        );
        let flag: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .bind(now_ms() + lease.as_millis() as i64)
            .bind(id)
            .bind(attempt)
            .fetch_optional(&self.writer)
            .await?;
        Ok(flag.map(|f| f != 0))
    }

    pub async fn save_progress(
        &self,
        id: &str,
        attempt: i64,
        progress: &str,
        checkpoint: Option<&str>,
    ) -> Result<(), sqlx::Error> {
        let sql = format!(
            "UPDATE jobs SET progress = ?1, checkpoint = COALESCE(?2, checkpoint),
                 run_checkpoints = run_checkpoints + (?2 IS NOT NULL), updated_at = {NOW}
             WHERE id = ?3 AND attempts = ?4 AND status = 'running'"
        );
        sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(progress)
            .bind(checkpoint)
            .bind(id)
            .bind(attempt)
            .execute(&self.writer)
            .await?;
        Ok(())
    }

    /// End a run with a terminal status other than a controller result.
    pub async fn finish_job(
        &self,
        id: &str,
        attempt: i64,
        status: JobStatus,
        error: Option<&str>,
    ) -> Result<(), sqlx::Error> {
        let sql = format!(
            "UPDATE jobs SET status = ?1, error = ?2, lease_until_ms = NULL, checkpoint = NULL,
                 updated_at = {NOW}
             WHERE id = ?3 AND attempts = ?4 AND status = 'running'"
        );
        sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(status.as_str())
            .bind(error)
            .bind(id)
            .bind(attempt)
            .execute(&self.writer)
            .await?;
        Ok(())
    }

    /// Hand a job back at shutdown: queued again with its checkpoint, and the
    /// claim does not count as an attempt. A cancel requested meanwhile wins.
    pub async fn hand_back(&self, id: &str, attempt: i64) -> Result<(), sqlx::Error> {
        let sql = format!(
            "UPDATE jobs SET
                 status = CASE WHEN cancel_requested = 1 THEN 'cancelled' ELSE 'queued' END,
                 attempts = attempts - 1, lease_until_ms = NULL, updated_at = {NOW}
             WHERE id = ?1 AND attempts = ?2 AND status = 'running'"
        );
        sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(id)
            .bind(attempt)
            .execute(&self.writer)
            .await?;
        Ok(())
    }

    /// Store the controller and its certificate and end the job, atomically.
    pub async fn finish_with_controller(
        &self,
        attempt: i64,
        controller: &NewController<'_>,
        final_progress: Option<&str>,
    ) -> Result<bool, sqlx::Error> {
        let mut tx: Transaction<'_, Sqlite> = self.writer.begin().await?;
        let sql = format!(
            "UPDATE jobs SET status = ?1, controller_id = ?2, lease_until_ms = NULL,
                 checkpoint = NULL, progress = COALESCE(?3, progress), updated_at = {NOW}
             WHERE id = ?4 AND attempts = ?5 AND status = 'running'"
        );
        let updated = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(JobStatus::from(controller.verdict).as_str())
            .bind(controller.id)
            .bind(final_progress)
            .bind(controller.job_id)
            .bind(attempt)
            .execute(&mut *tx)
            .await?;
        if updated.rows_affected() == 0 {
            // Fenced: another run owns the job now; drop this result.
            tx.rollback().await?;
            return Ok(false);
        }
        sqlx::query(
            "INSERT INTO controllers (id, job_id, verdict, input_dim, output_dim, state_lower,
                 state_upper, controller_sha256, weights, certificate)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
        )
        .bind(controller.id)
        .bind(controller.job_id)
        .bind(controller.verdict.as_str())
        .bind(controller.input_dim as i64)
        .bind(controller.output_dim as i64)
        .bind(serde_json::to_string(controller.state_lower).expect("floats serialise"))
        .bind(serde_json::to_string(controller.state_upper).expect("floats serialise"))
        .bind(controller.controller_sha256)
        .bind(controller.weights)
        .bind(controller.certificate)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(true)
    }

    /// At start-up, with the database lock held: every job still `running`
    /// belongs to a process that died. Resume it (its checkpoint is kept),
    /// unless it was being cancelled, or the death counts against it and it
    /// has used up its attempts.
    ///
    /// A death counts against a job only when the job looks like its cause:
    /// it was the only job running, and its run had saved no checkpoint. A
    /// run that made progress is not what kills the server (resuming it only
    /// gets further), and with several jobs running the culprit is unknown;
    /// so operators' restarts and kills do not fail jobs, while a job that
    /// brings the server down before it gets anywhere is failed after
    /// `max_attempts` such deaths.
    pub async fn recover_orphans(&self, max_attempts: u32) -> Result<Recovered, sqlx::Error> {
        let mut tx: Transaction<'_, Sqlite> = self.writer.begin().await?;
        let running: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE status = 'running'")
            .fetch_one(&mut *tx)
            .await?;
        let strike = if running == 1 {
            "run_checkpoints = 0"
        } else {
            "0"
        };
        let recovered =
            take_back(&mut tx, "status = 'running'", strike, None, max_attempts).await?;
        tx.commit().await?;
        Ok(recovered)
    }

    /// Take back running jobs whose lease expired: the process lives, but the
    /// run stopped renewing its lease. It counts against the job like a
    /// death, when the run had saved no checkpoint.
    pub async fn reap_expired(&self, max_attempts: u32) -> Result<Recovered, sqlx::Error> {
        let mut tx: Transaction<'_, Sqlite> = self.writer.begin().await?;
        let recovered = take_back(
            &mut tx,
            "status = 'running' AND lease_until_ms < ?2",
            "run_checkpoints = 0",
            Some(now_ms()),
            max_attempts,
        )
        .await?;
        tx.commit().await?;
        Ok(recovered)
    }

    // ----- controllers ----------------------------------------------------

    pub async fn controller(&self, id: &str) -> Result<Option<ControllerRow>, sqlx::Error> {
        let sql = format!("SELECT {CONTROLLER_COLUMNS} FROM controllers WHERE id = ?1");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        row.as_ref().map(ControllerRow::from_row).transpose()
    }

    /// Newest first, with each row's `rowid` (the paging cursor; `before` is
    /// the previous page's last), optionally of one job or one verdict.
    pub async fn list_controllers(
        &self,
        before: Option<i64>,
        job_id: Option<&str>,
        verdict: Option<Verdict>,
        limit: u32,
    ) -> Result<Vec<(i64, ControllerRow)>, sqlx::Error> {
        let sql = format!(
            "SELECT rowid, {CONTROLLER_COLUMNS} FROM controllers
             WHERE (?1 IS NULL OR rowid < ?1) AND (?2 IS NULL OR job_id = ?2)
                   AND (?3 IS NULL OR verdict = ?3)
             ORDER BY rowid DESC LIMIT ?4"
        );
        let verdict = verdict.map(Verdict::as_str);
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(before)
            .bind(job_id)
            .bind(verdict)
            .bind(limit as i64)
            .fetch_all(&self.reader)
            .await?;
        rows.iter()
            .map(|row| Ok((row.try_get("rowid")?, ControllerRow::from_row(row)?)))
            .collect()
    }

    /// The job document as stored at submission (normalised, defaults filled in).
    pub async fn job_document(&self, id: &str) -> Result<Option<String>, sqlx::Error> {
        sqlx::query_scalar("SELECT spec FROM jobs WHERE id = ?1")
            .bind(id)
            .fetch_optional(&self.reader)
            .await
    }

    /// The checkpoint of a job that has not ended (`None` before its first
    /// certificate check and once it has ended).
    pub async fn job_checkpoint(&self, id: &str) -> Result<Option<String>, sqlx::Error> {
        let checkpoint: Option<Option<String>> =
            sqlx::query_scalar("SELECT checkpoint FROM jobs WHERE id = ?1")
                .bind(id)
                .fetch_optional(&self.reader)
                .await?;
        Ok(checkpoint.flatten())
    }

    /// `certificate` or `weights` text of a controller.
    pub async fn controller_document(
        &self,
        id: &str,
        document: ControllerDocument,
    ) -> Result<Option<String>, sqlx::Error> {
        let sql = match document {
            ControllerDocument::Certificate => "SELECT certificate FROM controllers WHERE id = ?1",
            ControllerDocument::Weights => "SELECT weights FROM controllers WHERE id = ?1",
        };
        sqlx::query_scalar(sql)
            .bind(id)
            .fetch_optional(&self.reader)
            .await
    }

    // ----- deployments ----------------------------------------------------

    pub async fn upsert_deployment(
        &self,
        name: &str,
        controller_id: &str,
    ) -> Result<DeploymentRow, sqlx::Error> {
        let sql = format!(
            "INSERT INTO deployments (name, controller_id) VALUES (?1, ?2)
             ON CONFLICT (name) DO UPDATE SET controller_id = excluded.controller_id,
                 revision = revision + 1, updated_at = {NOW}
             RETURNING name, controller_id, revision, created_at, updated_at"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(name)
            .bind(controller_id)
            .fetch_one(&self.writer)
            .await?;
        DeploymentRow::from_row(&row)
    }

    pub async fn deployment(&self, name: &str) -> Result<Option<DeploymentRow>, sqlx::Error> {
        let row = sqlx::query(
            "SELECT name, controller_id, revision, created_at, updated_at
             FROM deployments WHERE name = ?1",
        )
        .bind(name)
        .fetch_optional(&self.reader)
        .await?;
        row.as_ref().map(DeploymentRow::from_row).transpose()
    }

    pub async fn deployments(&self) -> Result<Vec<DeploymentRow>, sqlx::Error> {
        let rows = sqlx::query(
            "SELECT name, controller_id, revision, created_at, updated_at
             FROM deployments ORDER BY name",
        )
        .fetch_all(&self.reader)
        .await?;
        rows.iter().map(DeploymentRow::from_row).collect()
    }

    /// Weights of every deployed controller, to fill the snapshot at start.
    pub async fn deployed_weights(&self) -> Result<Vec<(String, String, String)>, sqlx::Error> {
        let rows = sqlx::query(
            "SELECT d.name, c.id, c.weights FROM deployments d
             JOIN controllers c ON c.id = d.controller_id",
        )
        .fetch_all(&self.reader)
        .await?;
        rows.iter()
            .map(|r| Ok((r.try_get(0)?, r.try_get(1)?, r.try_get(2)?)))
            .collect()
    }
}

/// Requeue (or fail, or cancel) the running jobs matching `condition`;
/// `strike` is the SQL condition under which this counts against a job.
async fn take_back(
    tx: &mut Transaction<'_, Sqlite>,
    condition: &str,
    strike: &str,
    now: Option<i64>,
    max_attempts: u32,
) -> Result<Recovered, sqlx::Error> {
    let crashes = format!("(crashes + CASE WHEN {strike} THEN 1 ELSE 0 END)");
    let sql = format!(
        "UPDATE jobs SET
             status = CASE WHEN cancel_requested = 1 THEN 'cancelled'
                           WHEN {crashes} >= ?1 THEN 'failed'
                           ELSE 'queued' END,
             error = CASE WHEN cancel_requested = 0 AND {crashes} >= ?1
                          THEN 'the server died ' || {crashes} || ' times while this job ran \
                                alone without saving a checkpoint; giving up'
                          ELSE error END,
             crashes = {crashes},
             lease_until_ms = NULL, updated_at = {NOW}
         WHERE {condition}
         RETURNING status"
    );
    let statuses: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
        .bind(max_attempts as i64)
        .bind(now)
        .fetch_all(&mut **tx)
        .await?;
    let mut recovered = Recovered::default();
    for status in statuses {
        match status.as_str() {
            "queued" => recovered.requeued += 1,
            "failed" => recovered.failed += 1,
            _ => recovered.cancelled += 1,
        }
    }
    Ok(recovered)
}

#[derive(Debug, Clone, Copy)]
pub enum ControllerDocument {
    Certificate,
    Weights,
}

/// Copy the live database into `target` with `VACUUM INTO`: a consistent
/// snapshot taken through SQLite itself, safe while a server writes.
pub async fn backup(database: &Path, target: &Path) -> Result<(), ServiceError> {
    if target.exists() {
        return Err(ServiceError::Conflict(format!(
            "{} already exists; refusing to overwrite it",
            target.display()
        )));
    }
    if let Some(parent) = target.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| ServiceError::Internal(e.to_string()))?;
    }
    let options = SqliteConnectOptions::from_str("sqlite:")?
        .filename(database)
        .create_if_missing(false)
        .busy_timeout(Duration::from_secs(30));
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(options)
        .await?;
    let target_text = target
        .to_str()
        .ok_or_else(|| ServiceError::BadRequest("the backup path must be UTF-8".into()))?;
    let result = sqlx::query("VACUUM INTO ?1")
        .bind(target_text)
        .execute(&pool)
        .await;
    pool.close().await;
    result?;
    Ok(())
}

/// The 404 of a missing row.
pub fn not_found(what: &'static str, id: &str) -> ServiceError {
    ServiceError::NotFound {
        what,
        id: id.to_string(),
    }
}
