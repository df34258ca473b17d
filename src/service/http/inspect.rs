//! What a job and a controller leave to look at: the training history of a
//! job (while it runs from its last checkpoint, after it ends from its
//! certificate), the certification map of a controller, and its figures.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::HeaderMap;
use axum::response::Response;
use serde::{Deserialize, Serialize};

use crate::engine::model::problem::summarize;
use crate::engine::verify::history::HistoryPoint;
use crate::engine::verify::map::CertificationMap;
use crate::engine::{Certificate, Job, Limits, Mlp, MlpWeights};
use crate::plot;
use crate::service::http::error::{ServiceError, not_found};
use crate::service::http::immutable::immutable;
use crate::service::http::state::AppState;
use crate::service::store::ControllerDocument;

#[derive(Debug, Serialize)]
pub struct HistoryView {
    pub job_id: String,
    pub eta: f64,
    /// One point per certificate check, oldest first.
    pub points: Vec<HistoryPoint>,
}

/// The parts of a stored checkpoint or certificate that pictures need;
/// serde skips the rest (the weights, the network's parameters).
#[derive(Debug, Default, Deserialize)]
pub struct Pictured {
    #[serde(default)]
    pub history: Vec<HistoryPoint>,
    #[serde(default)]
    pub map: Option<CertificationMap>,
}

fn pictured(text: &str, what: &str) -> Result<Pictured, ServiceError> {
    serde_json::from_str(text)
        .map_err(|e| ServiceError::Internal(format!("the stored {what} does not parse: {e}")))
}

/// The history of a job: from its certificate once it has a controller,
/// else from its checkpoint (empty before the first certificate check).
pub async fn history_of(state: &AppState, id: &str) -> Result<HistoryView, ServiceError> {
    let row = state
        .db
        .job(id)
        .await?
        .ok_or_else(|| not_found("job", id))?;
    let points = match &row.controller_id {
        Some(controller) => certificate_parts(state, controller).await?.history,
        None => match state.db.job_checkpoint(id).await? {
            Some(text) => pictured(&text, "checkpoint")?.history,
            None => Vec::new(),
        },
    };
    Ok(HistoryView {
        job_id: row.id,
        eta: row.eta,
        points,
    })
}

pub async fn certificate_parts(state: &AppState, id: &str) -> Result<Pictured, ServiceError> {
    let text = state
        .db
        .controller_document(id, ControllerDocument::Certificate)
        .await?
        .ok_or_else(|| not_found("controller", id))?;
    pictured(&text, "certificate")
}

pub async fn get_history(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<HistoryView>, ServiceError> {
    history_of(&state, &id).await.map(Json)
}

pub async fn get_map(
    State(state): State<AppState>,
    Path(id): Path<String>,
    request: HeaderMap,
) -> Result<Response, ServiceError> {
    let map = certificate_parts(&state, &id)
        .await?
        .map
        .ok_or_else(|| not_found("certification map of controller", &id))?;
    let body = serde_json::to_vec(&map).map_err(|e| ServiceError::Internal(e.to_string()))?;
    Ok(immutable(&request, "application/json", body, None))
}

/// The figure `name` (one of [`plot::FIGURE_FILES`]) of a controller,
/// drawn from its job, weights and certificate.
pub async fn get_figure(
    State(state): State<AppState>,
    Path((id, name)): Path<(String, String)>,
    request: HeaderMap,
) -> Result<Response, ServiceError> {
    let Some(index) = plot::FIGURE_FILES.iter().position(|f| *f == name) else {
        return Err(not_found("figure", &name));
    };
    let row = state
        .db
        .controller(&id)
        .await?
        .ok_or_else(|| not_found("controller", &id))?;
    let stored = |what: &str, text: Option<String>| {
        text.ok_or_else(|| ServiceError::Internal(format!("controller {id} has no stored {what}")))
    };
    let spec = stored("job", state.db.job_document(&row.job_id).await?)?;
    let weights = stored(
        "weights",
        state
            .db
            .controller_document(&id, ControllerDocument::Weights)
            .await?,
    )?;
    let certificate = stored(
        "certificate",
        state
            .db
            .controller_document(&id, ControllerDocument::Certificate)
            .await?,
    )?;
    let limits = state.limits.clone();
    // Tracing the level set and simulating trajectories is CPU work.
    let svg = tokio::task::spawn_blocking(move || {
        draw_figure(&spec, &weights, &certificate, &limits, index)
    })
    .await
    .map_err(|e| ServiceError::Internal(format!("figure task failed: {e}")))??;
    Ok(immutable(&request, "image/svg+xml", svg.into_bytes(), None))
}

fn draw_figure(
    spec: &str,
    weights: &str,
    certificate: &str,
    limits: &Limits,
    index: usize,
) -> Result<String, ServiceError> {
    let internal = |what: &str, e: String| ServiceError::Internal(format!("stored {what}: {e}"));
    let spec: serde_json::Value =
        serde_json::from_str(spec).map_err(|e| internal("job", e.to_string()))?;
    let job = Job::from_json(&spec, limits).map_err(|p| internal("job", summarize(&p)))?;
    let weights: MlpWeights =
        serde_json::from_str(weights).map_err(|e| internal("weights", e.to_string()))?;
    let khat = Mlp::from_weights(&weights, Some(&job.spec().target.input_set))
        .map_err(|_| internal("weights", "not a valid network".into()))?;
    let certificate: Certificate =
        serde_json::from_str(certificate).map_err(|e| internal("certificate", e.to_string()))?;
    let mut figures = plot::figures(&job, &khat, &certificate)
        .map_err(|e| ServiceError::Internal(e.to_string()))?;
    Ok(figures.swap_remove(index).svg)
}
