//! Deployments and their history. Every change of a name — a deploy or a
//! rollback — writes the new revision of `deployments` and one row of
//! `deployment_changes` in one transaction, after checking the caller's
//! `If-Match` against the revision it replaces. Changes of one name are
//! serialised: SQLite has one writer, and on Postgres a change takes an
//! advisory lock on the name, so the revision read, the precondition and
//! the `from` of the history row all describe the row actually replaced.

use super::{Database, DbError, DeploymentName, Pools};

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct DeploymentRow {
    pub name: DeploymentName,
    pub controller_id: String,
    pub revision: i64,
    pub created_at: String,
    pub updated_at: String,
}

const DEPLOYMENT_COLUMNS: &str = "name, controller_id, revision, created_at, updated_at";

/// One kept change of a name.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct DeploymentChangeRow {
    pub revision: i64,
    /// `deploy`, `rollback`, or `recorded` (a revision made before the
    /// history was kept; what it replaced is unknown).
    pub action: String,
    pub from_controller_id: Option<String>,
    pub to_controller_id: String,
    pub changed_by: String,
    pub request_id: Option<String>,
    pub changed_at: String,
}

const CHANGE_COLUMNS: &str =
    "revision, action, from_controller_id, to_controller_id, changed_by, request_id, changed_at";

/// What a change does.
#[derive(Debug, Clone, Copy)]
pub enum ChangeKind<'a> {
    /// Point the name at this controller (checked by the caller).
    Deploy { controller_id: &'a str },
    /// Point the name back at what its current revision replaced.
    Rollback,
}

impl ChangeKind<'_> {
    fn action(&self) -> &'static str {
        match self {
            ChangeKind::Deploy { .. } => "deploy",
            ChangeKind::Rollback => "rollback",
        }
    }
}

/// An `If-Match` precondition on the revision a change replaces.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum IfMatch {
    /// `*`: the deployment must exist.
    Exists,
    /// Any of these revisions (an empty list never matches).
    Revisions(Vec<i64>),
}

impl IfMatch {
    fn admits(&self, current: Option<i64>) -> bool {
        match (self, current) {
            (_, None) => false,
            (IfMatch::Exists, Some(_)) => true,
            (IfMatch::Revisions(revisions), Some(current)) => revisions.contains(&current),
        }
    }
}

/// A change as the API asks for it.
#[derive(Debug, Clone, Copy)]
pub struct DeploymentChange<'a> {
    pub name: &'a DeploymentName,
    pub kind: ChangeKind<'a>,
    pub if_match: Option<&'a IfMatch>,
    /// Who asked (the caller's identity) and the request's id.
    pub changed_by: &'a str,
    pub request_id: Option<&'a str>,
}

/// Why a change was not made (nothing was written).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChangeRefused {
    /// `If-Match` named another revision; `current` is the one in place.
    Stale { current: Option<i64> },
    /// A rollback of a name that is not deployed.
    NotDeployed,
    /// A rollback of a revision that replaced nothing known.
    NothingToRollBack { revision: i64 },
    /// A rollback to a controller that has been deleted since.
    PreviousControllerGone { controller_id: String },
}

/// The Postgres lock serialising changes of one name (the first key sets
/// these locks apart from the queue's).
const POSTGRES_NAME_LOCK: &str = "SELECT pg_advisory_xact_lock(7240322, hashtext($1))";

/// The body of [`Database::change_deployment`] on one pool's transaction.
macro_rules! change_in {
    ($pool:expr, $change:expr, $lock:expr, $upsert:expr) => {{
        let change = $change;
        let mut tx = $pool.begin().await?;
        if let Some(lock) = $lock {
            sqlx::query(lock)
                .bind(change.name)
                .execute(&mut *tx)
                .await?;
        }
        let current: Option<(String, i64)> =
            sqlx::query_as("SELECT controller_id, revision FROM deployments WHERE name = $1")
                .bind(change.name)
                .fetch_optional(&mut *tx)
                .await?;
        let current_revision = current.as_ref().map(|(_, revision)| *revision);
        match change.if_match {
            Some(if_match) if !if_match.admits(current_revision) => {
                return Ok(Err(ChangeRefused::Stale {
                    current: current_revision,
                }));
            }
            _ => {}
        }
        let to = match change.kind {
            ChangeKind::Deploy { controller_id } => controller_id.to_string(),
            ChangeKind::Rollback => {
                let Some(revision) = current_revision else {
                    return Ok(Err(ChangeRefused::NotDeployed));
                };
                let replaced: Option<Option<String>> = sqlx::query_scalar(
                    "SELECT from_controller_id FROM deployment_changes
                     WHERE name = $1 AND revision = $2",
                )
                .bind(change.name)
                .bind(revision)
                .fetch_optional(&mut *tx)
                .await?;
                let Some(previous) = replaced.flatten() else {
                    return Ok(Err(ChangeRefused::NothingToRollBack { revision }));
                };
                let exists: Option<i32> =
                    sqlx::query_scalar("SELECT 1 FROM controllers WHERE id = $1")
                        .bind(&previous)
                        .fetch_optional(&mut *tx)
                        .await?;
                if exists.is_none() {
                    return Ok(Err(ChangeRefused::PreviousControllerGone {
                        controller_id: previous,
                    }));
                }
                previous
            }
        };
        let row: DeploymentRow = sqlx::query_as(sqlx::AssertSqlSafe($upsert))
            .bind(change.name)
            .bind(&to)
            .fetch_one(&mut *tx)
            .await?;
        let insert = format!(
            "INSERT INTO deployment_changes (name, revision, action, from_controller_id,
                 to_controller_id, changed_by, request_id, changed_at)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING {CHANGE_COLUMNS}"
        );
        let recorded: DeploymentChangeRow = sqlx::query_as(sqlx::AssertSqlSafe(insert))
            .bind(change.name)
            .bind(row.revision)
            .bind(change.kind.action())
            .bind(current.map(|(controller_id, _)| controller_id))
            .bind(&to)
            .bind(change.changed_by)
            .bind(change.request_id)
            .bind(&row.updated_at)
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(Ok((row, recorded)))
    }};
}

impl Database {
    /// Make a change of a deployment and record it, or refuse it without
    /// writing anything. On Postgres the `deployments` trigger tells every
    /// other process (`cbc_deployments`) once the transaction commits.
    pub async fn change_deployment(
        &self,
        change: DeploymentChange<'_>,
    ) -> Result<Result<(DeploymentRow, DeploymentChangeRow), ChangeRefused>, DbError> {
        let upsert = format!(
            "INSERT INTO deployments (name, controller_id) VALUES ($1, $2)
             ON CONFLICT (name) DO UPDATE SET controller_id = excluded.controller_id,
                 revision = deployments.revision + 1, updated_at = {now}
             RETURNING {DEPLOYMENT_COLUMNS}",
            now = self.dialect().now
        );
        match &self.pools {
            Pools::Sqlite { writer, .. } => change_in!(writer, change, None::<&str>, upsert),
            Pools::Postgres(pool) => change_in!(pool, change, Some(POSTGRES_NAME_LOCK), upsert),
        }
    }

    /// A name's changes, newest first: revisions below `before` (a page's
    /// cursor), at most `limit`.
    pub async fn deployment_history(
        &self,
        name: &DeploymentName,
        before: Option<i64>,
        limit: u32,
    ) -> Result<Vec<DeploymentChangeRow>, DbError> {
        let sql = format!(
            "SELECT {CHANGE_COLUMNS} FROM deployment_changes
             WHERE name = $1 AND ($2 IS NULL OR revision < $2)
             ORDER BY revision DESC LIMIT $3"
        );
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(name)
                .bind(before)
                .bind(limit as i64)
                .fetch_all(pool)
                .await?
        }))
    }

    pub async fn deployment(
        &self,
        name: &DeploymentName,
    ) -> Result<Option<DeploymentRow>, DbError> {
        let sql = format!("SELECT {DEPLOYMENT_COLUMNS} FROM deployments WHERE name = $1");
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(name)
                .fetch_optional(pool)
                .await?
        }))
    }

    pub async fn deployments(&self) -> Result<Vec<DeploymentRow>, DbError> {
        let sql = format!("SELECT {DEPLOYMENT_COLUMNS} FROM deployments ORDER BY name");
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .fetch_all(pool)
                .await?
        }))
    }
}
