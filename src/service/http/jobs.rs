//! The job handlers: submit (with its `Idempotency-Key`), read, list,
//! cancel, delete, the stored document and the event stream; and the JSON
//! shapes they exchange (see `openapi.yaml`).

use std::convert::Infallible;
use std::time::Duration;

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
use crate::engine::SimulatorStats;
use crate::engine::{Job, Phase, Progress};
use crate::service::http::controllers::deleted;
use crate::service::http::error::{ServiceError, not_found};
use crate::service::http::immutable::immutable;
use crate::service::http::json::ApiJson;
use crate::service::http::paging::{next_cursor, page_limit, parse_cursor};
use crate::service::http::state::AppState;
use crate::service::store::{
    IdempotencyKey, Inserted, JobRow, JobStatus, KeyRecord, NewJob, ms_ago,
};

#[derive(Debug, Serialize)]
pub struct JobAccepted {
    pub id: String,
    pub status: JobStatus,
}

/// The phase of a job that has ended.
const ENDED: &str = "ended";

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProgressView {
    /// The engine's phase while the job runs; `ended` once it has a status
    /// that is its end (the last report's phase would say it still runs).
    pub phase: Option<&'static str>,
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
        let phase = |p: Phase| {
            if row.status.is_terminal() {
                ENDED
            } else {
                p.as_str()
            }
        };
        let progress = match live.or(stored) {
            Some(p) => ProgressView {
                phase: Some(phase(p.phase)),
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

/// Every simulator a job names (its source's, its target's) must be at an
/// origin the service may call.
pub(crate) fn check_simulator_allowed(job: &Job, allowed: &[String]) -> Result<(), ServiceError> {
    let spec = job.spec();
    let named = [
        ("source", &spec.source.dynamics.simulator),
        ("target", &spec.target.dynamics.simulator),
    ];
    for (system, sim) in named {
        let Some(sim) = sim else { continue };
        let origin = sim.origin().unwrap_or_default();
        if allowed.contains(&origin) {
            continue;
        }
        let listed = if allowed.is_empty() {
            "none are listed".to_string()
        } else {
            format!("it lists {}", allowed.join(", "))
        };
        return Err(ServiceError::invalid(
            format!("/{system}/dynamics/simulator/url"),
            format!(
                "the simulator origin {origin} is not allowed: this service calls only the origins in the setting CBC_TRANSFER_SIMULATORS, and {listed}"
            ),
        ));
    }
    Ok(())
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
    let idempotency = idempotency_key(&headers)?.map(|key| Idempotency {
        key,
        request_sha256: request_sha256(&document),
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
        .map_err(ServiceError::unprocessable)?;
    check_simulator_allowed(&job, &state.simulators)?;
    // Refused at once rather than queued to fail (its check is POST /v1/checks).
    if job.model().source.is_none() {
        let problem = crate::engine::source_simulator_refused();
        return Err(ServiceError::invalid(problem.path, problem.message));
    }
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
        Some(record) => replayed_job(record, &idempotency.request_sha256).map(Some),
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

pub async fn delete_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    // Stop a run here at once; a run in another process stops at its
    // next heartbeat, which finds the row gone.
    if state.db.request_cancel(&id).await? == Some(JobStatus::Running) {
        state.runs.signal_cancel(&id);
    }
    let deletion = state.db.delete_job(&id).await;
    let controllers = deleted(deletion, "job", &id)?;
    state.snapshot.remove_controllers(&controllers);
    tracing::info!(job_id = %id, controllers = controllers.len(), "job deleted");
    Ok(StatusCode::NO_CONTENT.into_response())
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

const IDEMPOTENCY_KEY: &str = "idempotency-key";
/// Longest key accepted (a UUID is 36 characters).
const MAX_KEY_LEN: usize = 255;

/// The `Idempotency-Key` of a request, if it has one.
fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ServiceError> {
    let Some(value) = headers.get(IDEMPOTENCY_KEY) else {
        return Ok(None);
    };
    let key = value.to_str().ok().filter(|k| {
        (1..=MAX_KEY_LEN).contains(&k.len()) && k.bytes().all(|b| b.is_ascii_graphic())
    });
    match key {
        Some(key) => Ok(Some(key.to_string())),
        None => Err(ServiceError::BadRequest(format!(
            "the Idempotency-Key header must be 1–{MAX_KEY_LEN} visible ASCII characters"
        ))),
    }
}

/// What identifies a request body: the sha256 of its JSON value (so key
/// order and white space do not matter).
fn request_sha256(document: &serde_json::Value) -> String {
    hex::encode(Sha256::digest(document.to_string().as_bytes()))
}

/// The job a key already stands for, if its body is the same one.
fn replayed_job(record: KeyRecord, request_sha256: &str) -> Result<String, ServiceError> {
    if record.request_sha256 == request_sha256 {
        Ok(record.job_id)
    } else {
        Err(ServiceError::IdempotencyKeyReused {
            job_id: record.job_id,
        })
    }
}
