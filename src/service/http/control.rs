//! `/control`: a controller's answer for one state or a batch, by
//! controller id or through a deployment name. A query holds one `Arc` of
//! the controller for its whole batch, so a concurrent deployment swap
//! cannot mix two controllers in one answer.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;

use crate::service::http::deployments::existing_name;
use crate::service::http::error::{ServiceError, not_found};
use crate::service::http::json::ApiJson;
use crate::service::http::state::AppState;
use crate::service::metrics::ControlOutcome;
use crate::service::run::snapshot::LoadedController;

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

async fn control(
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

fn record_control(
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
        let controller = state.snapshot.load(&state.db, &id).await?;
        control(controller, request).await
    }
    .await;
    record_control(&state, started, &result);
    result
}

pub async fn control_deployment(
    State(state): State<AppState>,
    Path(name): Path<String>,
    body: Result<ApiJson<ControlRequest>, ServiceError>,
) -> Result<ControlAnswer, ServiceError> {
    let started = Instant::now();
    let result = async {
        let ApiJson(request) = body?;
        // One Arc for the whole query: a concurrent swap cannot mix controllers.
        let controller = state
            .snapshot
            .deployment(&existing_name(&name)?)?
            .ok_or_else(|| not_found("deployment", &name))?;
        control(controller, request).await
    }
    .await;
    record_control(&state, started, &result);
    result
}
