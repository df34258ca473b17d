//! `POST /v1/checks`: what `cbc-transfer check` runs, without queueing a
//! job — validation, the Lipschitz constants with their provenance, the
//! relevant cells and the source certificate. A document that fails any of
//! them is answered 422 with every problem located by its JSON pointer.
//!
//! The check runs on the training pool (nice 10, like training, so that
//! `/control` answers first), bounded by the job limits and by
//! `max_concurrent_checks`; when the request ends early (the client went
//! away, or the request timeout) the check is cancelled.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use axum::Json;
use axum::extract::State;
use serde_json::Value;

use crate::engine::Simulator;
use crate::engine::summarize;
use crate::engine::{self, CheckReport, EngineError, Job, Limits, Problem};
use crate::service::http::error::ServiceError;
use crate::service::http::jobs::check_simulator_allowed;
use crate::service::http::json::ApiJson;
use crate::service::http::state::AppState;
use crate::service::run::worker::{connect_simulator, connect_source_simulator};

/// Sets the flag when dropped: the request's future is dropped when the
/// client goes away or the request times out, and the check stops with it.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

pub async fn post_check(
    State(state): State<AppState>,
    ApiJson(document): ApiJson<Value>,
) -> Result<Json<CheckReport>, ServiceError> {
    let _permit = state.checks.try_acquire().map_err(|_| {
        ServiceError::Overloaded("too many checks are running; retry shortly".into())
    })?;
    let cancel = Arc::new(AtomicBool::new(false));
    let _cancel_on_drop = CancelOnDrop(cancel.clone());
    let limits = state.limits.clone();
    let simulators = state.simulators.clone();
    let (answer, answered) = tokio::sync::oneshot::channel();
    state.pool.spawn(move || {
        let _ = answer.send(check(&document, &limits, &simulators, &cancel));
    });
    let report = answered
        .await
        .map_err(|_| ServiceError::Internal("the check ended without an answer".into()))??;
    Ok(Json(report))
}

fn unprocessable(problems: Vec<Problem>) -> ServiceError {
    ServiceError::Unprocessable {
        summary: summarize(&problems),
        problems,
    }
}

/// The check itself (`engine::check`), on a pool thread.
fn check(
    document: &Value,
    limits: &Limits,
    simulators: &[String],
    cancel: &AtomicBool,
) -> Result<CheckReport, ServiceError> {
    let job = Job::from_json(document, limits).map_err(unprocessable)?;
    check_simulator_allowed(&job, simulators)?;
    let internal = |e: EngineError| ServiceError::Internal(e.to_string());
    let simulator = connect_simulator(&job).map_err(internal)?;
    let source_simulator = connect_source_simulator(&job).map_err(internal)?;
    let simulator = simulator.as_ref().map(|sim| sim as &dyn Simulator);
    let source_simulator = source_simulator.as_ref().map(|sim| sim as &dyn Simulator);
    let report = engine::check(&job, simulator, source_simulator, cancel).map_err(refused)?;
    report.refusal().map_err(refused)?;
    Ok(report)
}

/// What the checks' refusal is answered as.
fn refused(error: EngineError) -> ServiceError {
    match error {
        EngineError::Invalid(problems)
        | EngineError::SourceCheckFailed(problems)
        | EngineError::Impossible(problems) => unprocessable(problems),
        EngineError::Simulator(failure) => {
            ServiceError::Unavailable(format!("the job's simulator could not be asked: {failure}"))
        }
        EngineError::Cancelled => ServiceError::Unavailable("the check was cancelled".into()),
        EngineError::Internal(why) => ServiceError::Internal(why),
    }
}
