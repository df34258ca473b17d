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
use std::time::Instant;

use axum::Json;
use axum::extract::State;
use serde::Serialize;
use serde_json::Value;

use crate::engine::model::problem::summarize;
use crate::engine::model::simulator::Simulator;
use crate::engine::verify::certificate::{Assumption, FamilyReport};
use crate::engine::verify::certify::Certifier;
use crate::engine::verify::constants;
use crate::engine::verify::family as engine_family;
use crate::engine::verify::source_check::{self, SourceReport};
use crate::engine::verify::target::{Source, Target};
use crate::engine::{EngineError, Job, Limits, Problem};
use crate::service::http::error::ServiceError;
use crate::service::http::jobs::check_simulator_allowed;
use crate::service::http::json::ApiJson;
use crate::service::http::state::AppState;
use crate::service::run::worker::{connect_simulator, connect_source_simulator};

/// The answer to a document whose source certificate holds.
#[derive(Debug, Serialize)]
pub struct CheckReport {
    pub name: String,
    pub job_sha256: String,
    pub dimensions: Dimensions,
    pub cells: Cells,
    /// Each constant with its value and provenance (exact, derived, declared).
    pub constants: serde_json::Map<String, Value>,
    /// Declared constants the verdict of a job would rest on.
    pub assumptions: Vec<Assumption>,
    /// Declared constants that were not used, in words.
    pub warnings: Vec<String>,
    pub source: SourceReport,
    /// The target family and its irreducible mismatch (absent for one plant).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub family: Option<FamilyReport>,
    pub elapsed_s: f64,
}

#[derive(Debug, Serialize)]
pub struct Dimensions {
    pub state: usize,
    pub source_input: usize,
    pub target_input: usize,
}

#[derive(Debug, Serialize)]
pub struct Cells {
    pub eps: f64,
    /// Cells of the certification grid (never materialised).
    pub total: f64,
    /// Of those, the cells that may meet the region the condition is asked on.
    pub relevant: u64,
    pub source_check_eps: f64,
    pub source_check_cells: f64,
}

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

fn cancelled() -> ServiceError {
    ServiceError::Unavailable("the check was cancelled".into())
}

/// The check itself, on a pool thread.
fn check(
    document: &Value,
    limits: &Limits,
    simulators: &[String],
    cancel: &AtomicBool,
) -> Result<CheckReport, ServiceError> {
    let started = Instant::now();
    let job = Job::from_json(document, limits).map_err(unprocessable)?;
    check_simulator_allowed(&job, simulators)?;
    let internal = |e: EngineError| ServiceError::Internal(e.to_string());
    let simulator = connect_simulator(&job).map_err(internal)?;
    let source_simulator = connect_source_simulator(&job).map_err(internal)?;
    let target = match &simulator {
        Some(sim) => Target::simulated(sim as &dyn Simulator),
        None => Target::of_job(job.model()),
    };
    let source_view = Source::of(
        job.model(),
        source_simulator.as_ref().map(|s| s as &dyn Simulator),
    );
    let consts = constants::compute_with(&job, (&source_view, &target), cancel);
    if let Some(failure) = target.failure().or(source_view.failure()) {
        return Err(ServiceError::Unavailable(format!(
            "the job's simulator could not be asked: {failure}"
        )));
    }
    let consts = consts.map_err(unprocessable)?;
    let relevant = Certifier::new(&job, &consts)
        .count_relevant(cancel)
        .ok_or_else(cancelled)?;
    let source = source_check::check_through(&job, &consts, &source_view, &|_| {}, cancel);
    if cancel.load(Ordering::Relaxed) {
        return Err(cancelled());
    }
    if let Some(failure) = source_view.failure() {
        return Err(ServiceError::Unavailable(format!(
            "the job's source simulator could not be asked: {failure}"
        )));
    }
    let problems = source.problems();
    if !problems.is_empty() {
        return Err(unprocessable(problems));
    }
    let family = engine_family::report(&job, &consts);
    if let Some(irreducible) = family.as_ref().and_then(|f| f.irreducible.as_ref()) {
        let problems = engine_family::refusal(irreducible, &job);
        if !problems.is_empty() {
            return Err(unprocessable(problems));
        }
    }
    Ok(CheckReport {
        name: job.spec().name.clone(),
        job_sha256: job.sha256().to_string(),
        dimensions: Dimensions {
            state: job.n(),
            source_input: job.m_source(),
            target_input: job.m_target(),
        },
        cells: Cells {
            eps: job.spec().eps,
            total: job.cells_for(job.spec().eps),
            relevant,
            source_check_eps: job.source_eps(),
            source_check_cells: job.cells_for(job.source_eps()),
        },
        constants: consts.to_json(job.model()),
        assumptions: consts.assumptions.clone(),
        warnings: consts.warnings.clone(),
        source,
        family,
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}
