//! The deployment handlers: names that serve a certified controller, every
//! change of them kept, rollback in one call, and `If-Match` on the
//! revision (the deployment's `ETag`) so that two operators cannot
//! overwrite each other's change unknowingly. `/control` through a name
//! is in [`super::control`].

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

use crate::engine::verify::certificate::Verdict;
use crate::service::http::error::{ServiceError, not_found};
use crate::service::http::json::ApiJson;
use crate::service::http::paging::{next_cursor, page_limit, parse_cursor};
use crate::service::http::state::AppState;
use crate::service::run::snapshot::LoadedController;
use crate::service::store::{
    ChangeKind, ChangeRefused, DeploymentChange, DeploymentChangeRow, DeploymentName,
    DeploymentRow, IfMatch,
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeploymentRequest {
    controller_id: String,
    /// The caller's consent to deploy a controller whose verdict rests on
    /// declared constants.
    #[serde(default)]
    accept_assumptions: bool,
}

#[derive(Debug, Serialize)]
pub struct DeploymentView {
    pub name: String,
    pub controller_id: String,
    pub revision: i64,
    pub created_at: String,
    pub updated_at: String,
}

impl From<DeploymentRow> for DeploymentView {
    fn from(row: DeploymentRow) -> Self {
        DeploymentView {
            name: row.name.to_string(),
            controller_id: row.controller_id,
            revision: row.revision,
            created_at: row.created_at,
            updated_at: row.updated_at,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct DeploymentList {
    pub items: Vec<DeploymentView>,
}

#[derive(Debug, Serialize)]
pub struct DeploymentChangeView {
    pub revision: i64,
    pub action: String,
    /// `null` when the change created the name (or is older than the history).
    pub from_controller_id: Option<String>,
    pub to_controller_id: String,
    pub changed_by: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
    pub changed_at: String,
}

impl From<DeploymentChangeRow> for DeploymentChangeView {
    fn from(row: DeploymentChangeRow) -> Self {
        DeploymentChangeView {
            revision: row.revision,
            action: row.action,
            from_controller_id: row.from_controller_id,
            to_controller_id: row.to_controller_id,
            changed_by: row.changed_by,
            request_id: row.request_id,
            changed_at: row.changed_at,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct DeploymentHistory {
    pub items: Vec<DeploymentChangeView>,
    /// Pass as `cursor` for the next (older) page; absent on the last page.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next_cursor: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistoryParams {
    limit: Option<u32>,
    cursor: Option<String>,
}

/// A name that cannot be valid names no deployment: 404, as for any other.
pub(super) fn existing_name(name: &str) -> Result<DeploymentName, ServiceError> {
    DeploymentName::parse(name).map_err(|_| not_found("deployment", name))
}

/// The deployment's entity tag: its revision, quoted.
fn etag(revision: i64) -> HeaderValue {
    HeaderValue::from_str(&format!("\"{revision}\"")).expect("digits and quotes are a valid header")
}

/// The `If-Match` header as a precondition on the revision. Tags that are
/// not a quoted revision (weak ones included: `If-Match` compares strongly)
/// can never match, so they leave a list that fails the precondition.
fn if_match(headers: &HeaderMap) -> Option<IfMatch> {
    let values: Vec<&HeaderValue> = headers.get_all(header::IF_MATCH).iter().collect();
    if values.is_empty() {
        return None;
    }
    let tags: Vec<&str> = values
        .iter()
        .flat_map(|v| v.to_str().unwrap_or("").split(','))
        .map(str::trim)
        .collect();
    if tags.contains(&"*") {
        return Some(IfMatch::Exists);
    }
    let revisions = tags
        .iter()
        .filter_map(|tag| tag.strip_prefix('"')?.strip_suffix('"')?.parse().ok())
        .collect();
    Some(IfMatch::Revisions(revisions))
}

/// Who made a change. Writes need the API token whenever tokens are set,
/// and the token carries no further identity; an open server has no caller.
fn changed_by(state: &AppState) -> &'static str {
    if state.auth.is_secured() {
        "api"
    } else {
        "anonymous"
    }
}

/// The request's id (set by the request-id layer), as the history keeps it.
fn request_id(headers: &HeaderMap) -> Option<&str> {
    const KEPT: usize = 128;
    let id = headers.get("x-request-id")?.to_str().ok()?;
    // `to_str` succeeded, so the value is visible ASCII: any byte is a boundary.
    Some(&id[..id.len().min(KEPT)])
}

fn refused(name: &DeploymentName, refusal: ChangeRefused) -> ServiceError {
    match refusal {
        ChangeRefused::Stale {
            current: Some(current),
        } => ServiceError::PreconditionFailed(format!(
            "If-Match does not name the current revision of deployment {name}, which is \"{current}\""
        )),
        ChangeRefused::Stale { current: None } => ServiceError::PreconditionFailed(format!(
            "If-Match names a revision, but deployment {name} does not exist"
        )),
        ChangeRefused::NotDeployed => not_found("deployment", name.as_str()),
        ChangeRefused::NothingToRollBack { revision } => ServiceError::Conflict(format!(
            "revision {revision} of deployment {name} replaced no earlier controller the history \
             knows of: there is nothing to roll back to"
        )),
        ChangeRefused::PreviousControllerGone { controller_id } => ServiceError::Conflict(format!(
            "deployment {name} would roll back to controller {controller_id}, which has been \
                 deleted; deploy another controller instead"
        )),
    }
}

/// Apply a change, then serve it from this process's snapshot at once.
async fn apply(
    state: &AppState,
    headers: &HeaderMap,
    name: &DeploymentName,
    kind: ChangeKind<'_>,
) -> Result<DeploymentRow, ServiceError> {
    let precondition = if_match(headers);
    let change = DeploymentChange {
        name,
        kind,
        if_match: precondition.as_ref(),
        changed_by: changed_by(state),
        request_id: request_id(headers),
    };
    let (row, recorded) = state
        .db
        .change_deployment(change)
        .await?
        .map_err(|refusal| refused(name, refusal))?;
    // A rollback's controller was deployable when first deployed, and
    // controllers never change: it needs no new consent.
    let controller = state.snapshot.load(&state.db, &row.controller_id).await?;
    state.snapshot.deploy(name, row.revision, controller);
    tracing::info!(
        deployment = %name,
        controller_id = %row.controller_id,
        revision = row.revision,
        action = recorded.action,
        changed_by = recorded.changed_by,
        "deployment changed"
    );
    Ok(row)
}

fn deployment_response(status: StatusCode, row: DeploymentRow) -> Response {
    let tag = etag(row.revision);
    (
        status,
        [(header::ETAG, tag)],
        Json(DeploymentView::from(row)),
    )
        .into_response()
}

/// Only certified controllers are deployed; one certified under assumptions
/// only with the caller's consent.
fn check_deployable(
    controller: &LoadedController,
    accept_assumptions: bool,
) -> Result<(), ServiceError> {
    match controller.verdict {
        Verdict::Certified => Ok(()),
        Verdict::CertifiedUnderAssumptions if accept_assumptions => Ok(()),
        Verdict::CertifiedUnderAssumptions => Err(ServiceError::AssumptionsNotAccepted {
            controller_id: controller.id.clone(),
            assumptions: controller.assumptions.clone(),
        }),
        Verdict::NotCertified => Err(ServiceError::Conflict(format!(
            "controller {} is not certified; only certified controllers can be deployed",
            controller.id
        ))),
    }
}

pub async fn put_deployment(
    State(state): State<AppState>,
    Path(name): Path<String>,
    headers: HeaderMap,
    ApiJson(request): ApiJson<DeploymentRequest>,
) -> Result<Response, ServiceError> {
    let name = DeploymentName::parse(name).map_err(|e| ServiceError::invalid("", e.to_string()))?;
    let controller = state
        .snapshot
        .load(&state.db, &request.controller_id)
        .await?;
    check_deployable(&controller, request.accept_assumptions)?;
    let kind = ChangeKind::Deploy {
        controller_id: &controller.id,
    };
    let row = apply(&state, &headers, &name, kind).await?;
    let status = if row.revision == 1 {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok(deployment_response(status, row))
}

pub async fn rollback_deployment(
    State(state): State<AppState>,
    Path(name): Path<String>,
    headers: HeaderMap,
) -> Result<Response, ServiceError> {
    let name = existing_name(&name)?;
    let row = apply(&state, &headers, &name, ChangeKind::Rollback).await?;
    Ok(deployment_response(StatusCode::OK, row))
}

pub async fn deployment_history(
    State(state): State<AppState>,
    Path(name): Path<String>,
    params: Result<Query<HistoryParams>, QueryRejection>,
) -> Result<Json<DeploymentHistory>, ServiceError> {
    let Query(params) = params.map_err(|e| ServiceError::BadRequest(e.body_text()))?;
    let name = existing_name(&name)?;
    let limit = page_limit(params.limit)?;
    let before = parse_cursor(params.cursor)?;
    let mut rows = state
        .db
        .deployment_history(&name, before, limit + 1)
        .await?;
    if rows.is_empty() && before.is_none() {
        return Err(not_found("deployment", name.as_str()));
    }
    let next_cursor = next_cursor(&mut rows, limit, |row| row.revision);
    Ok(Json(DeploymentHistory {
        items: rows.into_iter().map(DeploymentChangeView::from).collect(),
        next_cursor,
    }))
}

pub async fn list_deployments(
    State(state): State<AppState>,
) -> Result<Json<DeploymentList>, ServiceError> {
    let items = state
        .db
        .deployments()
        .await?
        .into_iter()
        .map(DeploymentView::from)
        .collect();
    Ok(Json(DeploymentList { items }))
}

pub async fn get_deployment(
    State(state): State<AppState>,
    Path(name): Path<String>,
) -> Result<Response, ServiceError> {
    let row = state
        .db
        .deployment(&existing_name(&name)?)
        .await?
        .ok_or_else(|| not_found("deployment", &name))?;
    Ok(deployment_response(StatusCode::OK, row))
}
