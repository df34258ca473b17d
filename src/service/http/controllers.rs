//! The controller handlers: read, list (filtered), delete, the stored
//! certificate and weights, and the exports; and the JSON shapes they
//! exchange (see `openapi.yaml`). `/control` is in [`super::control`].

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::engine::MlpWeights;
use crate::engine::model::spec::BoxSpec;
use crate::engine::verify::certificate::{Assumption, Verdict};
use crate::export::{self, Format};
use crate::service::http::error::{ServiceError, not_found};
use crate::service::http::immutable::immutable;
use crate::service::http::paging::{next_cursor, page_limit, parse_cursor};
use crate::service::http::state::AppState;
use crate::service::store::{
    ControllerDocument, ControllerFilter, ControllerRow, DbError, Deletion, parse_time,
};

#[derive(Debug, Serialize)]
pub struct StateSetView {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

#[derive(Debug, Serialize)]
pub struct ControllerView {
    pub id: String,
    pub job_id: String,
    /// True for a plain `certified` only.
    pub certified: bool,
    pub verdict: Verdict,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub assumptions: Vec<Assumption>,
    pub input_dim: i64,
    pub output_dim: i64,
    pub state_set: StateSetView,
    pub controller_sha256: String,
    pub created_at: String,
}

impl From<ControllerRow> for ControllerView {
    fn from(row: ControllerRow) -> Self {
        ControllerView {
            id: row.id,
            job_id: row.job_id,
            certified: row.verdict == Verdict::Certified,
            verdict: row.verdict,
            assumptions: row.assumptions,
            input_dim: row.input_dim,
            output_dim: row.output_dim,
            state_set: StateSetView {
                lower: row.state_lower,
                upper: row.state_upper,
            },
            controller_sha256: row.controller_sha256,
            created_at: row.created_at,
        }
    }
}

pub async fn get_controller(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<ControllerView>, ServiceError> {
    let row = state
        .db
        .controller(&id)
        .await?
        .ok_or_else(|| not_found("controller", &id))?;
    Ok(Json(row.into()))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerListParams {
    limit: Option<u32>,
    cursor: Option<String>,
    job_id: Option<String>,
    verdict: Option<String>,
    created_after: Option<String>,
    created_before: Option<String>,
}

#[derive(Debug, Serialize)]
pub struct ControllerList {
    pub items: Vec<ControllerView>,
    /// Pass as `cursor` for the next (older) page; absent on the last page.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next_cursor: Option<String>,
}

pub async fn list_controllers(
    State(state): State<AppState>,
    params: Result<Query<ControllerListParams>, QueryRejection>,
) -> Result<Json<ControllerList>, ServiceError> {
    let Query(params) = params.map_err(|e| ServiceError::BadRequest(e.body_text()))?;
    let limit = page_limit(params.limit)?;
    let before = parse_cursor(params.cursor)?;
    let verdict = match params.verdict.as_deref() {
        None => None,
        Some(text) => Some(Verdict::parse(text).ok_or_else(|| {
            ServiceError::BadRequest(format!(
                "unknown verdict {text:?}: certified, certified_under_assumptions or not_certified"
            ))
        })?),
    };
    let time =
        |what: &str, text: Option<String>| text.map(|t| time_parameter(what, &t)).transpose();
    let filter = ControllerFilter {
        job_id: params.job_id.as_deref(),
        verdict,
        created_after: time("created_after", params.created_after)?,
        created_before: time("created_before", params.created_before)?,
    };
    let mut rows = state
        .db
        .list_controllers(before, &filter, limit + 1)
        .await?;
    let next_cursor = next_cursor(&mut rows, limit, |row| row.cursor);
    Ok(Json(ControllerList {
        items: rows.into_iter().map(ControllerView::from).collect(),
        next_cursor,
    }))
}

async fn controller_document(
    state: &AppState,
    id: &str,
    document: ControllerDocument,
) -> Result<String, ServiceError> {
    let text = state
        .db
        .controller_document(id, document)
        .await?
        .ok_or_else(|| not_found("controller", id))?;
    Ok(text)
}

pub async fn get_certificate(
    State(state): State<AppState>,
    Path(id): Path<String>,
    request: HeaderMap,
) -> Result<Response, ServiceError> {
    // Stored as the engine serialised it: served verbatim.
    let text = controller_document(&state, &id, ControllerDocument::Certificate).await?;
    Ok(immutable(
        &request,
        "application/json",
        text.into_bytes(),
        None,
    ))
}

pub async fn get_weights(
    State(state): State<AppState>,
    Path(id): Path<String>,
    request: HeaderMap,
) -> Result<Response, ServiceError> {
    // The canonical serialisation: the ETag is the certified controller_sha256.
    let text = controller_document(&state, &id, ControllerDocument::Weights).await?;
    Ok(immutable(
        &request,
        "application/json",
        text.into_bytes(),
        None,
    ))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExportParams {
    format: Option<String>,
    symbol: Option<String>,
    #[serde(default)]
    allow_uncertified: bool,
}

/// `?format=c|h|onnx[&symbol=…][&allow_uncertified=true]`: the source, its
/// header or the model, with the controller's state set `X`; a controller
/// that is not `certified` only when allowed (409 otherwise).
pub async fn export_controller(
    State(state): State<AppState>,
    Path(id): Path<String>,
    params: Result<Query<ExportParams>, QueryRejection>,
    request: HeaderMap,
) -> Result<Response, ServiceError> {
    let Query(params) = params.map_err(|e| ServiceError::BadRequest(e.body_text()))?;
    let formats = export::Format::NAMES.join(", ");
    let name = params
        .format
        .ok_or_else(|| ServiceError::BadRequest(format!("give ?format= one of {formats}")))?;
    let format = Format::parse(&name).ok_or_else(|| {
        ServiceError::BadRequest(format!("unknown export format {name:?}: one of {formats}"))
    })?;
    let options = export::Options {
        symbol: params
            .symbol
            .unwrap_or_else(|| export::DEFAULT_SYMBOL.into()),
        allow_uncertified: params.allow_uncertified,
    };
    let row = state
        .db
        .controller(&id)
        .await?
        .ok_or_else(|| not_found("controller", &id))?;
    let state_set = BoxSpec {
        lower: row.state_lower,
        upper: row.state_upper,
    };
    let weights = controller_document(&state, &id, ControllerDocument::Weights).await?;
    let certificate = controller_document(&state, &id, ControllerDocument::Certificate).await?;
    let stored = |what: &str, e: serde_json::Error| {
        ServiceError::Internal(format!("stored {what} of {id} do not parse: {e}"))
    };
    let weights: MlpWeights = serde_json::from_str(&weights).map_err(|e| stored("weights", e))?;
    let certificate: Value =
        serde_json::from_str(&certificate).map_err(|e| stored("certificate", e))?;
    // A wide network has ~10^5 weights to format: off the runtime.
    let exported = tokio::task::spawn_blocking(move || {
        export::Subject::new(&weights, &certificate, &state_set, &options)
            .map(|subject| subject.export(format))
    })
    .await
    .map_err(|e| ServiceError::Internal(format!("export task failed: {e}")))?
    .map_err(|e| match e {
        export::ExportError::Uncertified { .. } => {
            ServiceError::Conflict(format!("controller {id}: {e}"))
        }
        export::ExportError::Symbol(_) => ServiceError::BadRequest(e.to_string()),
        _ => ServiceError::Internal(format!("controller {id}: {e}")),
    })?;
    Ok(immutable(
        &request,
        format.content_type(),
        exported.bytes,
        Some(&exported.file_name),
    ))
}

pub async fn delete_controller(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    let deletion = state.db.delete_controller(&id).await;
    let controllers = deleted(deletion, "controller", &id)?;
    state.snapshot.remove_controllers(&controllers);
    tracing::info!(controller_id = %id, "controller deleted");
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// The controllers a delete took, or why it took nothing.
pub(super) fn deleted(
    deletion: Result<Deletion, DbError>,
    what: &'static str,
    id: &str,
) -> Result<Vec<String>, ServiceError> {
    let names = match deletion {
        Ok(Deletion::Deleted { controllers }) => return Ok(controllers),
        Ok(Deletion::NotFound) => return Err(not_found(what, id)),
        Ok(Deletion::Deployed(names)) => names.join(", "),
        Err(e) if e.is_reference_conflict() => "a deployment made meanwhile".to_string(),
        Err(e) => return Err(e.into()),
    };
    Err(ServiceError::Conflict(format!(
        "{what} {id} is not deleted: its controller is deployed ({names}); \
         deploy another controller under that name first"
    )))
}

/// An RFC 3339 time parameter in the form the store keeps times in; `what`
/// names the parameter in the error.
fn time_parameter(what: &str, text: &str) -> Result<String, ServiceError> {
    parse_time(text).ok_or_else(|| {
        ServiceError::BadRequest(format!(
            "{what} must be an RFC 3339 time such as 2026-12-16T09:30:00Z, not {text:?}"
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_time_parameter_that_is_no_time_is_refused_by_name() {
        assert_eq!(
            time_parameter("t", "2026-12-16T10:30:00+01:00").unwrap(),
            "2026-12-16T09:30:00.000Z"
        );
        for bad in ["", "yesterday", "2026-12-16T09:30:00"] {
            let error = time_parameter("created_after", bad)
                .unwrap_err()
                .to_string();
            assert!(
                error.contains("created_after must be an RFC 3339 time"),
                "{error}"
            );
        }
    }
}
