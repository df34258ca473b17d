//! Request handlers and the JSON shapes they exchange (see `openapi.yaml`).

use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures::{Stream, StreamExt};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::engine::Problem;
use crate::engine::model::simulator::SimulatorStats;
use crate::engine::verify::certificate::{Assumption, Verdict};
use crate::engine::{Job, MlpWeights, Phase, Progress};
use crate::export::{self, Format};
use crate::service::db::{
    ControllerDocument, ControllerFilter, ControllerRow, IdempotencyKey, Inserted, JobRow,
    JobStatus, NewJob, ms_ago, not_found,
};
use crate::service::deployments::load_controller;
use crate::service::error::ServiceError;
use crate::service::json::ApiJson;
use crate::service::lifecycle;
use crate::service::metrics::ControlOutcome;
use crate::service::snapshot::LoadedController;
use crate::service::state::AppState;

// ----- jobs -------------------------------------------------------------

#[derive(Debug, Serialize)]
pub struct JobAccepted {
    pub id: String,
    pub status: JobStatus,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProgressView {
    pub phase: Option<Phase>,
    pub iteration: u64,
    pub max_iterations: u64,
    pub loss: Option<f64>,
    #[serde(rename = "E")]
    pub e: Option<f64>,
    pub bound: Option<f64>,
    pub eta: f64,
    pub elapsed_s: f64,
    /// Fraction of the current phase done, where the engine knows it.
    pub fraction: Option<f64>,
    /// A simulated target's calls, states and waiting so far.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub simulator: Option<SimulatorStats>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JobView {
    pub id: String,
    pub name: String,
    pub status: JobStatus,
    pub progress: ProgressView,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controller_id: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Where in the job document a failure lies (a failed source check, a
    /// refuted declared constant), each with its JSON pointer.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub problems: Vec<Problem>,
    pub cancel_requested: bool,
    pub attempts: i64,
    pub created_at: String,
    pub updated_at: String,
}

impl JobView {
    /// `live` (from a run in this process) is fresher than the stored progress.
    fn new(row: JobRow, live: Option<Progress>) -> JobView {
        let stored: Option<Progress> = row
            .progress
            .as_deref()
            .and_then(|text| serde_json::from_str(text).ok());
        let progress = match live.or(stored) {
            Some(p) => ProgressView {
                phase: Some(p.phase),
                iteration: p.iteration,
                max_iterations: p.max_iterations,
                loss: p.loss,
                e: p.e,
                bound: p.bound,
                eta: p.eta,
                elapsed_s: p.elapsed_s,
                fraction: p.fraction,
                simulator: p.simulator,
            },
            None => ProgressView {
                phase: None,
                iteration: 0,
                max_iterations: row.max_iterations.max(0) as u64,
                loss: None,
                e: None,
                bound: None,
                eta: row.eta,
                elapsed_s: 0.0,
                fraction: None,
                simulator: None,
            },
        };
        // Written by this service from a `Vec<Problem>`: unreadable means none.
        let problems = row
            .problems
            .as_deref()
            .and_then(|text| serde_json::from_str(text).ok())
            .unwrap_or_default();
        JobView {
            id: row.id,
            name: row.name,
            status: row.status,
            progress,
            controller_id: row.controller_id,
            error: row.error,
            problems,
            cancel_requested: row.cancel_requested,
            attempts: row.attempts,
            created_at: row.created_at,
            updated_at: row.updated_at,
        }
    }
}

/// The service calls only the simulator origins its operator listed.
pub(crate) fn check_simulator_allowed(job: &Job, allowed: &[String]) -> Result<(), ServiceError> {
    let Some(sim) = &job.spec().target.dynamics.simulator else {
        return Ok(());
    };
    let origin = sim.origin().unwrap_or_default();
    if allowed.contains(&origin) {
        return Ok(());
    }
    let listed = if allowed.is_empty() {
        "none are listed".to_string()
    } else {
        format!("it lists {}", allowed.join(", "))
    };
    Err(ServiceError::invalid(
        "/target/dynamics/simulator/url",
        format!(
            "the simulator origin {origin} is not allowed: this service calls only the origins in the setting CBC_TRANSFER_SIMULATORS, and {listed}"
        ),
    ))
}

/// A submission's `Idempotency-Key` with the hash of its body.
struct Idempotency {
    key: String,
    request_sha256: String,
}

pub async fn submit_job(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiJson(document): ApiJson<Value>,
) -> Result<Response, ServiceError> {
    let idempotency = lifecycle::idempotency_key(&headers)?.map(|key| Idempotency {
        key,
        request_sha256: lifecycle::request_sha256(&document),
    });
    // A retry is answered before the (costly) validation.
    if let Some(job_id) = earlier_job(&state, idempotency.as_ref()).await? {
        return accepted(&state, job_id).await;
    }
    let job = validate_submission(&state, document).await?;
    let id = uuid::Uuid::new_v4().to_string();
    let key = idempotency.as_ref().map(|i| IdempotencyKey {
        key: &i.key,
        request_sha256: &i.request_sha256,
        live_since_ms: ms_ago(state.idempotency_ttl),
    });
    match insert_job(&state, &id, &job, key.as_ref()).await? {
        Inserted::Queued => {}
        Inserted::QueueFull => {
            return Err(ServiceError::Overloaded(format!(
                "the queue holds {} jobs, its limit; retry when some have started",
                state.max_queued_jobs
            )));
        }
        // A submission with the same key got in first.
        Inserted::KeyTaken => {
            let job_id = earlier_job(&state, idempotency.as_ref()).await?;
            let job_id = job_id.ok_or_else(|| {
                ServiceError::Internal("an idempotency key was taken and is gone".into())
            })?;
            return accepted(&state, job_id).await;
        }
    }
    state.metrics.job_submitted();
    state.runs.wake.notify_one();
    tracing::info!(job_id = %id, name = %job.spec().name, "job queued");
    Ok(accepted_response(id, JobStatus::Queued))
}

/// The document as a job, if it is one this service may run.
async fn validate_submission(state: &AppState, document: Value) -> Result<Job, ServiceError> {
    let _permit = state.submissions.try_acquire().map_err(|_| {
        ServiceError::Overloaded(
            "too many job submissions are being validated; retry shortly".into(),
        )
    })?;
    let limits = state.limits.clone();
    // Validation parses expressions and counts cells: CPU work, off the runtime.
    let job = tokio::task::spawn_blocking(move || Job::from_json(&document, &limits))
        .await
        .map_err(|e| ServiceError::Internal(format!("validation task failed: {e}")))?
        .map_err(|problems| ServiceError::Unprocessable {
            summary: crate::engine::model::problem::summarize(&problems),
            problems,
        })?;
    check_simulator_allowed(&job, &state.simulators)?;
    Ok(job)
}

async fn insert_job(
    state: &AppState,
    id: &str,
    job: &Job,
    key: Option<&IdempotencyKey<'_>>,
) -> Result<Inserted, ServiceError> {
    let spec =
        serde_json::to_value(job.spec()).map_err(|e| ServiceError::Internal(e.to_string()))?;
    let new_job = NewJob {
        id,
        name: &job.spec().name,
        spec: &spec,
        job_sha256: job.sha256(),
        max_iterations: job.spec().training.max_iterations,
        eta: job.spec().barrier.eta,
    };
    Ok(state
        .db
        .insert_job(&new_job, state.max_queued_jobs, key)
        .await?)
}

/// The job an earlier submission with this key created (422 if that came
/// with another body).
async fn earlier_job(
    state: &AppState,
    idempotency: Option<&Idempotency>,
) -> Result<Option<String>, ServiceError> {
    let Some(idempotency) = idempotency else {
        return Ok(None);
    };
    let live_since = ms_ago(state.idempotency_ttl);
    match state
        .db
        .idempotency_key(&idempotency.key, live_since)
        .await?
    {
        Some(record) => lifecycle::replayed_job(record, &idempotency.request_sha256).map(Some),
        None => Ok(None),
    }
}

/// The answer to a retried submission: the first one's, with the job's
/// status now.
async fn accepted(state: &AppState, job_id: String) -> Result<Response, ServiceError> {
    let view = job_view(state, &job_id).await?;
    Ok(accepted_response(job_id, view.status))
}

fn accepted_response(id: String, status: JobStatus) -> Response {
    let location = format!("/v1/jobs/{id}");
    (
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(JobAccepted { id, status }),
    )
        .into_response()
}

pub(crate) async fn job_view(state: &AppState, id: &str) -> Result<JobView, ServiceError> {
    let row = state
        .db
        .job(id)
        .await?
        .ok_or_else(|| not_found("job", id))?;
    let live = if row.status == JobStatus::Running {
        state.runs.latest_progress(id)
    } else {
        None
    };
    Ok(JobView::new(row, live))
}

pub async fn get_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ServiceError> {
    job_view(&state, &id).await.map(Json)
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListParams {
    limit: Option<u32>,
    cursor: Option<String>,
    status: Option<String>,
}

#[derive(Debug, Serialize)]
pub struct JobList {
    pub items: Vec<JobView>,
    /// Pass as `cursor` for the next (older) page; absent on the last page.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next_cursor: Option<String>,
}

const MAX_PAGE: u32 = 100;
const DEFAULT_PAGE: u32 = 20;

pub(crate) fn page_limit(limit: Option<u32>) -> Result<u32, ServiceError> {
    let limit = limit.unwrap_or(DEFAULT_PAGE);
    if (1..=MAX_PAGE).contains(&limit) {
        Ok(limit)
    } else {
        Err(ServiceError::BadRequest(format!(
            "limit must be between 1 and {MAX_PAGE}"
        )))
    }
}

pub(crate) fn parse_cursor(cursor: Option<String>) -> Result<Option<i64>, ServiceError> {
    // An empty `cursor=` is what a client sends for "from the start".
    cursor
        .filter(|c| !c.is_empty())
        .map(|c| {
            c.parse::<i64>()
                .map_err(|_| ServiceError::BadRequest(format!("invalid cursor {c:?}")))
        })
        .transpose()
}

/// Rows are fetched one more than the page holds: the extra one tells that
/// another page exists, and the page's last row is its cursor.
pub(crate) fn next_cursor<T>(
    rows: &mut Vec<T>,
    limit: u32,
    key: impl Fn(&T) -> i64,
) -> Option<String> {
    if rows.len() > limit as usize {
        rows.truncate(limit as usize);
        rows.last().map(|r| key(r).to_string())
    } else {
        None
    }
}

pub async fn list_jobs(
    State(state): State<AppState>,
    params: Result<Query<ListParams>, QueryRejection>,
) -> Result<Json<JobList>, ServiceError> {
    let Query(params) = params.map_err(|e| ServiceError::BadRequest(e.body_text()))?;
    let limit = page_limit(params.limit)?;
    let before = parse_cursor(params.cursor)?;
    let status = params
        .status
        .map(|s| s.parse::<JobStatus>().map_err(ServiceError::BadRequest))
        .transpose()?;
    let mut rows = state.db.list_jobs(before, status, limit + 1).await?;
    let next_cursor = next_cursor(&mut rows, limit, |r| r.seq);
    let items = rows
        .into_iter()
        .map(|row| {
            let live = (row.status == JobStatus::Running)
                .then(|| state.runs.latest_progress(&row.id))
                .flatten();
            JobView::new(row, live)
        })
        .collect();
    Ok(Json(JobList { items, next_cursor }))
}

pub async fn get_job_document(
    State(state): State<AppState>,
    Path(id): Path<String>,
    request: HeaderMap,
) -> Result<Response, ServiceError> {
    let text = state
        .db
        .job_document(&id)
        .await?
        .ok_or_else(|| not_found("job", &id))?;
    Ok(immutable(
        &request,
        "application/json",
        text.into_bytes(),
        None,
    ))
}

pub async fn cancel_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    match state.db.request_cancel(&id).await? {
        Some(status) => {
            if status == JobStatus::Running {
                state.runs.signal_cancel(&id);
            } else {
                state.metrics.job_finished(JobStatus::Cancelled);
            }
            tracing::info!(job_id = %id, "cancel requested");
            let view = job_view(&state, &id).await?;
            Ok((StatusCode::ACCEPTED, Json(view)).into_response())
        }
        None => {
            let row = state
                .db
                .job(&id)
                .await?
                .ok_or_else(|| not_found("job", &id))?;
            Err(ServiceError::Conflict(format!(
                "job {id} has already ended ({}); there is nothing to cancel",
                row.status.as_str()
            )))
        }
    }
}

/// How often the event stream looks for news.
const EVENT_POLL: Duration = Duration::from_millis(250);

pub async fn job_events(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ServiceError> {
    // 404 before the stream starts, not as an event.
    let first = job_view(&state, &id).await?;
    let mut shutdown = state.shutdown.clone();
    let stop = async move {
        let _ = shutdown.wait_for(|stopping| *stopping).await;
    };
    let stream = futures::stream::unfold(
        (state, id, Some(first), None::<JobView>, false),
        |(state, id, mut pending, mut last, done)| async move {
            if done {
                return None;
            }
            loop {
                let view = match pending.take() {
                    Some(view) => view,
                    None => {
                        tokio::time::sleep(EVENT_POLL).await;
                        match job_view(&state, &id).await {
                            Ok(view) => view,
                            Err(error) => {
                                let event = Event::default()
                                    .event("error")
                                    .json_data(error.into_problem())
                                    .expect("a problem body serialises");
                                return Some((Ok(event), (state, id, None, last, true)));
                            }
                        }
                    }
                };
                let terminal = view.status.is_terminal();
                if terminal || last.as_ref() != Some(&view) {
                    let name = if terminal { "end" } else { "progress" };
                    let event = Event::default()
                        .event(name)
                        .json_data(&view)
                        .expect("a job view serialises");
                    last = Some(view);
                    return Some((Ok(event), (state, id, None, last, terminal)));
                }
            }
        },
    )
    .take_until(stop);
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

// ----- controllers --------------------------------------------------------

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
    let time = |what: &str, text: Option<String>| {
        text.map(|t| lifecycle::parse_time(what, &t)).transpose()
    };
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

/// A response for a document that never changes under its URL (a
/// controller's weights, certificate and exports are fixed when its job
/// ends): `ETag` is the sha256 of the body, so a client that has it gets
/// 304 without the body, and caches may keep it for good.
pub(crate) fn immutable(
    request: &HeaderMap,
    content_type: &'static str,
    body: Vec<u8>,
    file_name: Option<&str>,
) -> Response {
    let etag = format!("\"{}\"", hex::encode(Sha256::digest(&body)));
    let cache = "max-age=31536000, immutable";
    let known = request
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|tag| tag.trim().trim_start_matches("W/"))
        .any(|tag| tag == etag || tag == "*");
    if known {
        return (
            StatusCode::NOT_MODIFIED,
            [(header::ETAG, etag), (header::CACHE_CONTROL, cache.into())],
        )
            .into_response();
    }
    let mut response = (
        [
            (header::CONTENT_TYPE, content_type.to_string()),
            (header::ETAG, etag),
            (header::CACHE_CONTROL, cache.to_string()),
        ],
        body,
    )
        .into_response();
    if let Some(name) = file_name
        && let Ok(value) = format!("attachment; filename=\"{name}\"").parse()
    {
        response
            .headers_mut()
            .insert(header::CONTENT_DISPOSITION, value);
    }
    response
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
}

pub async fn export_controller(
    State(state): State<AppState>,
    Path(id): Path<String>,
    params: Result<Query<ExportParams>, QueryRejection>,
    request: HeaderMap,
) -> Result<Response, ServiceError> {
    let Query(params) = params.map_err(|e| ServiceError::BadRequest(e.body_text()))?;
    let name = params
        .format
        .ok_or_else(|| ServiceError::BadRequest("give ?format=c or ?format=onnx".into()))?;
    let format = Format::parse(&name).ok_or_else(|| {
        ServiceError::BadRequest(format!("unknown export format {name:?}: c or onnx"))
    })?;
    let weights = controller_document(&state, &id, ControllerDocument::Weights).await?;
    let certificate = controller_document(&state, &id, ControllerDocument::Certificate).await?;
    let stored = |what: &str, e: serde_json::Error| {
        ServiceError::Internal(format!("stored {what} of {id} do not parse: {e}"))
    };
    let weights: MlpWeights = serde_json::from_str(&weights).map_err(|e| stored("weights", e))?;
    let certificate: Value =
        serde_json::from_str(&certificate).map_err(|e| stored("certificate", e))?;
    // A wide network has ~10^5 weights to format: off the runtime.
    let exported =
        tokio::task::spawn_blocking(move || export::export(&weights, &certificate, format))
            .await
            .map_err(|e| ServiceError::Internal(format!("export task failed: {e}")))?
            .map_err(|e| ServiceError::Internal(format!("controller {id}: {e}")))?;
    Ok(immutable(
        &request,
        format.content_type(),
        exported.bytes,
        Some(&exported.file_name),
    ))
}

pub(crate) async fn loaded_controller(
    state: &AppState,
    id: &str,
) -> Result<Arc<LoadedController>, ServiceError> {
    load_controller(&state.db, &state.snapshot, id).await
}

/// Exactly one of `x` and `xs`; `null` is neither (the spec has no
/// nullable fields), so it is refused rather than read as absent.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlRequest {
    #[serde(default, deserialize_with = "present")]
    x: Option<Vec<f64>>,
    #[serde(default, deserialize_with = "present")]
    xs: Option<Vec<Vec<f64>>>,
}

fn present<'de, D, T>(deserializer: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    T::deserialize(deserializer).map(Some)
}

/// A `/control` answer, serialised by [`LoadedController::answer_one`] and
/// [`LoadedController::answer_batch`] (see `ControlResponse` in openapi.yaml).
pub struct ControlAnswer(Vec<u8>);

impl IntoResponse for ControlAnswer {
    fn into_response(self) -> Response {
        ([(header::CONTENT_TYPE, "application/json")], self.0).into_response()
    }
}

/// Largest batch per query; bigger batches should be split by the client.
pub const MAX_BATCH: usize = 10_000;
/// Batches above this are evaluated on the blocking pool, not the runtime.
const INLINE_BATCH: usize = 64;

pub(crate) async fn control(
    controller: Arc<LoadedController>,
    request: ControlRequest,
) -> Result<ControlAnswer, ServiceError> {
    let (states, single) = match (request.x, request.xs) {
        (Some(x), None) => (vec![x], true),
        (None, Some(xs)) => (xs, false),
        _ => {
            return Err(ServiceError::invalid(
                "",
                "give exactly one of `x` (a state) or `xs` (a list of states)",
            ));
        }
    };
    if states.len() > MAX_BATCH {
        return Err(ServiceError::invalid(
            "/xs",
            format!("at most {MAX_BATCH} states per query"),
        ));
    }
    let path_of = move |i: usize| {
        if single {
            "/x".to_string()
        } else {
            format!("/xs/{i}")
        }
    };
    let inline = states.len() <= INLINE_BATCH;
    // Serialising a large batch is work too: it is done with the evaluation.
    let answer = move |controller: &LoadedController| -> Result<ControlAnswer, ServiceError> {
        let outputs = controller.control(&states, path_of)?;
        Ok(ControlAnswer(if single {
            controller.answer_one(&outputs[0])
        } else {
            controller.answer_batch(&outputs)
        }))
    };
    if inline {
        answer(&controller)
    } else {
        tokio::task::spawn_blocking(move || answer(&controller))
            .await
            .map_err(|e| ServiceError::Internal(format!("control task failed: {e}")))?
    }
}

pub(crate) fn record_control(
    state: &AppState,
    started: Instant,
    result: &Result<ControlAnswer, ServiceError>,
) {
    let outcome = match result {
        Ok(_) => ControlOutcome::Ok,
        Err(ServiceError::NotFound { .. }) => ControlOutcome::NotFound,
        Err(e) if e.status().is_client_error() => ControlOutcome::Rejected,
        Err(_) => ControlOutcome::Error,
    };
    state
        .metrics
        .control(outcome, started.elapsed().as_secs_f64());
}

pub async fn control_controller(
    State(state): State<AppState>,
    Path(id): Path<String>,
    body: Result<ApiJson<ControlRequest>, ServiceError>,
) -> Result<ControlAnswer, ServiceError> {
    let started = Instant::now();
    let result = async {
        let ApiJson(request) = body?;
        let controller = loaded_controller(&state, &id).await?;
        control(controller, request).await
    }
    .await;
    record_control(&state, started, &result);
    result
}

// ----- operations ---------------------------------------------------------

#[derive(Debug, Serialize)]
pub struct Health {
    pub status: &'static str,
    pub version: &'static str,
}

pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok",
        version: env!("CARGO_PKG_VERSION"),
    })
}

#[derive(Debug, Serialize)]
pub struct Readiness {
    pub status: &'static str,
    pub database: String,
    pub workers: String,
}

pub async fn readyz(State(state): State<AppState>) -> Result<Json<Readiness>, ServiceError> {
    let mut failures = Vec::new();
    let database = match state.db.check_ready().await {
        Ok(()) => "ok".to_string(),
        Err(e) => {
            failures.push(e.clone());
            e
        }
    };
    let alive = state.workers_alive.load(Ordering::Relaxed);
    if alive < state.workers_expected {
        failures.push(format!(
            "{alive} of {} workers alive",
            state.workers_expected
        ));
    }
    if !failures.is_empty() {
        return Err(ServiceError::Unavailable(format!(
            "not ready: {}",
            failures.join("; ")
        )));
    }
    Ok(Json(Readiness {
        status: "ready",
        database,
        workers: format!("{alive}/{}", state.workers_expected),
    }))
}

pub async fn metrics(State(state): State<AppState>) -> Result<Response, ServiceError> {
    let counts = state.db.count_by_status().await?;
    state
        .metrics
        .workers_alive(state.workers_alive.load(Ordering::Relaxed));
    let text = state.metrics.render(&counts);
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response())
}
