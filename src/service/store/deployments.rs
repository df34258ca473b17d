//! Deployments and their history. Every change of a name — a deploy, a
//! rebind, a rollback or an undeploy — writes the new revision of
//! `deployments` and one row of `deployment_changes` in one transaction,
//! after checking the caller's `If-Match` against the revision it replaces
//! and the plant of the controller against the plant the name is bound to.
//! Changes of one name are serialised: SQLite has one writer, and on
//! Postgres a change takes an advisory lock on the name, so the revision
//! read, the precondition, the binding and the `from` of the history row
//! all describe the row actually replaced.
//!
//! An undeployed name keeps its row with no controller: its plant, its
//! history and its revision count stay, and it holds no controller.

use super::{Database, DbError, DeploymentName, Pools};
use crate::engine::Plant;

#[derive(Debug, Clone, sqlx::FromRow)]
pub struct DeploymentRow {
    pub name: DeploymentName,
    /// `None` once undeployed.
    pub controller_id: Option<String>,
    pub revision: i64,
    pub created_at: String,
    pub updated_at: String,
    /// The plant the name drives (`None`: deployed before names were bound,
    /// and not changed since).
    pub plant: Option<String>,
    pub plant_label: Option<String>,
}

const DEPLOYMENT_COLUMNS: &str =
    "name, controller_id, revision, created_at, updated_at, plant, plant_label";

/// One kept change of a name.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct DeploymentChangeRow {
    pub revision: i64,
    /// `deploy`, `rebind` (a deploy for another plant, asked for),
    /// `rollback`, `undeploy`, or `recorded` (a revision made before the
    /// history was kept; what it replaced is unknown).
    pub action: String,
    pub from_controller_id: Option<String>,
    /// `None` for an undeploy.
    pub to_controller_id: Option<String>,
    /// The plant the name is bound to after the change.
    pub plant: Option<String>,
    pub plant_label: Option<String>,
    pub changed_by: String,
    pub request_id: Option<String>,
    pub changed_at: String,
}

const CHANGE_COLUMNS: &str = "revision, action, from_controller_id, to_controller_id, plant, \
     plant_label, changed_by, request_id, changed_at";

/// What a change does.
#[derive(Debug, Clone, Copy)]
pub enum ChangeKind<'a> {
    /// Point the name at this controller (its verdict checked by the
    /// caller); one made for another plant than the name's only with `rebind`.
    Deploy {
        controller_id: &'a str,
        rebind: bool,
    },
    /// Point the name back at what its current revision replaced, which
    /// must have been made for the plant the name is bound to.
    Rollback,
    /// Serve nothing under the name any more.
    Undeploy,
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
    /// `If-Match` named another revision; `current` is the one in place
    /// (`None`: the name is not deployed).
    Stale { current: Option<i64> },
    /// A rollback or undeploy of a name that is not deployed.
    NotDeployed,
    /// A controller to deploy that does not exist.
    NoSuchController { controller_id: String },
    /// A rollback of a revision that replaced nothing known.
    NothingToRollBack { revision: i64 },
    /// A rollback to a controller that has been deleted since.
    PreviousControllerGone { controller_id: String },
    /// The controller was made for another plant than the name drives, and
    /// the change did not ask to rebind the name (a rollback never does).
    OtherPlant {
        controller_id: String,
        bound: Plant,
        offered: Plant,
        rollback: bool,
    },
}

/// What a change did.
#[derive(Debug, Clone)]
pub struct Changed {
    pub row: DeploymentRow,
    pub recorded: DeploymentChangeRow,
}

impl Changed {
    /// The change deployed a controller under a name that served none.
    pub fn created(&self) -> bool {
        self.recorded.from_controller_id.is_none() && self.row.controller_id.is_some()
    }
}

/// The Postgres lock serialising changes of one name (the first key sets
/// these locks apart from the queue's).
const POSTGRES_NAME_LOCK: &str = "SELECT pg_advisory_xact_lock(7240322, hashtext($1))";

/// The plant a stored controller was made for (from its job's document),
/// or `None` when the controller does not exist; on `$tx`.
macro_rules! plant_of {
    ($tx:expr, $controller_id:expr) => {{
        let spec: Option<String> = sqlx::query_scalar(
            "SELECT j.spec FROM controllers c JOIN jobs j ON j.id = c.job_id WHERE c.id = $1",
        )
        .bind($controller_id)
        .fetch_optional(&mut *$tx)
        .await?;
        spec.map(|text| Plant::of_document(&text).map_err(|e| DbError::corrupt("job document", e)))
            .transpose()?
    }};
}

/// The plant the name of the row `$current` drives: its own, or for a name
/// deployed before names were bound, the plant of the controller it serves.
macro_rules! bound_plant {
    ($tx:expr, $current:expr) => {
        match $current.as_ref() {
            Some(Current {
                plant: Some(id),
                plant_label,
                ..
            }) => Some(Plant {
                id: id.clone(),
                label: plant_label.clone().unwrap_or_default(),
            }),
            Some(Current {
                controller_id: Some(serving),
                ..
            }) => plant_of!($tx, serving),
            _ => None,
        }
    };
}

/// The current row of the name being changed, as the change sees it.
#[derive(sqlx::FromRow)]
struct Current {
    controller_id: Option<String>,
    revision: i64,
    plant: Option<String>,
    plant_label: Option<String>,
}

/// What a change will write once it is allowed.
struct Decided {
    to: Option<String>,
    action: &'static str,
    plant: Option<Plant>,
}

/// What deploying `$controller_id` under the name of the row `$current`
/// writes, or the refusal it returns; on `$tx`.
macro_rules! deploy_decision {
    ($tx:expr, $current:expr, $controller_id:expr, $rebind:expr) => {{
        let controller_id: &str = $controller_id;
        let Some(offered) = plant_of!($tx, controller_id) else {
            return Ok(Err(ChangeRefused::NoSuchController {
                controller_id: controller_id.to_string(),
            }));
        };
        let action = match bound_plant!($tx, $current) {
            Some(bound) if bound.id != offered.id && !$rebind => {
                return Ok(Err(ChangeRefused::OtherPlant {
                    controller_id: controller_id.to_string(),
                    bound,
                    offered,
                    rollback: false,
                }));
            }
            Some(bound) if bound.id != offered.id => "rebind",
            _ => "deploy",
        };
        Decided {
            to: Some(controller_id.to_string()),
            action,
            plant: Some(offered),
        }
    }};
}

/// What rolling back revision `$revision` of the name of the row
/// `$current` writes, or the refusal it returns; on `$tx`.
macro_rules! rollback_decision {
    ($tx:expr, $current:expr, $name:expr, $revision:expr) => {{
        let revision: i64 = $revision;
        let replaced: Option<Option<String>> = sqlx::query_scalar(
            "SELECT from_controller_id FROM deployment_changes
             WHERE name = $1 AND revision = $2",
        )
        .bind($name)
        .bind(revision)
        .fetch_optional(&mut *$tx)
        .await?;
        let Some(previous) = replaced.flatten() else {
            return Ok(Err(ChangeRefused::NothingToRollBack { revision }));
        };
        let Some(offered) = plant_of!($tx, &previous) else {
            return Ok(Err(ChangeRefused::PreviousControllerGone {
                controller_id: previous,
            }));
        };
        if let Some(bound) = bound_plant!($tx, $current).filter(|b| b.id != offered.id) {
            return Ok(Err(ChangeRefused::OtherPlant {
                controller_id: previous,
                bound,
                offered,
                rollback: true,
            }));
        }
        Decided {
            to: Some(previous),
            action: "rollback",
            plant: Some(offered),
        }
    }};
}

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
        let current: Option<Current> = sqlx::query_as(
            "SELECT controller_id, revision, plant, plant_label FROM deployments WHERE name = $1",
        )
        .bind(change.name)
        .fetch_optional(&mut *tx)
        .await?;
        // An undeployed name does not exist for preconditions and rollbacks.
        let live = current.as_ref().filter(|c| c.controller_id.is_some());
        let live_revision = live.map(|c| c.revision);
        if !matches!(change.kind, ChangeKind::Deploy { .. }) && live.is_none() {
            return Ok(Err(ChangeRefused::NotDeployed));
        }
        if let Some(if_match) = change.if_match
            && !if_match.admits(live_revision)
        {
            return Ok(Err(ChangeRefused::Stale {
                current: live_revision,
            }));
        }
        let decided = match change.kind {
            ChangeKind::Deploy {
                controller_id,
                rebind,
            } => deploy_decision!(tx, current, controller_id, rebind),
            ChangeKind::Rollback => {
                let revision = live_revision.expect("checked above");
                rollback_decision!(tx, current, change.name, revision)
            }
            ChangeKind::Undeploy => Decided {
                to: None,
                action: "undeploy",
                plant: bound_plant!(tx, current),
            },
        };
        let (plant, plant_label) = match decided.plant {
            Some(plant) => (Some(plant.id), Some(plant.label)),
            None => (None, None),
        };
        let row: DeploymentRow = sqlx::query_as(sqlx::AssertSqlSafe($upsert))
            .bind(change.name)
            .bind(&decided.to)
            .bind(&plant)
            .bind(&plant_label)
            .fetch_one(&mut *tx)
            .await?;
        let insert = format!(
            "INSERT INTO deployment_changes (name, revision, action, from_controller_id,
                 to_controller_id, plant, plant_label, changed_by, request_id, changed_at)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) RETURNING {CHANGE_COLUMNS}"
        );
        let recorded: DeploymentChangeRow = sqlx::query_as(sqlx::AssertSqlSafe(insert))
            .bind(change.name)
            .bind(row.revision)
            .bind(decided.action)
            .bind(current.and_then(|c| c.controller_id))
            .bind(&decided.to)
            .bind(&plant)
            .bind(&plant_label)
            .bind(change.changed_by)
            .bind(change.request_id)
            .bind(&row.updated_at)
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(Ok(Changed { row, recorded }))
    }};
}

impl Database {
    /// Make a change of a deployment and record it, or refuse it without
    /// writing anything. On Postgres the `deployments` trigger tells every
    /// other process (`cbc_deployments`) once the transaction commits.
    pub async fn change_deployment(
        &self,
        change: DeploymentChange<'_>,
    ) -> Result<Result<Changed, ChangeRefused>, DbError> {
        // A name deployed again after an undeploy is created anew.
        let upsert = format!(
            "INSERT INTO deployments (name, controller_id, plant, plant_label) VALUES ($1, $2, $3, $4)
             ON CONFLICT (name) DO UPDATE SET controller_id = excluded.controller_id,
                 plant = excluded.plant, plant_label = excluded.plant_label,
                 revision = deployments.revision + 1, updated_at = {now},
                 created_at = CASE WHEN deployments.controller_id IS NULL THEN {now}
                                   ELSE deployments.created_at END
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

    /// The name's row, also when undeployed (no controller).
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

    /// Every name, undeployed ones (no controller) included.
    pub async fn deployments(&self) -> Result<Vec<DeploymentRow>, DbError> {
        let sql = format!("SELECT {DEPLOYMENT_COLUMNS} FROM deployments ORDER BY name");
        Ok(on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .fetch_all(pool)
                .await?
        }))
    }
}
