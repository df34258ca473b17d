//! What operators and orchestrators ask: liveness, readiness (the
//! database and its migrations, the workers), the Prometheus metrics, and
//! the API's contract (`openapi.yaml`, as built into this binary).

use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::service::http::error::ServiceError;
use crate::service::http::state::AppState;
use crate::service::run::deployment_sync::{POLL, sync};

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

/// How long readiness waits for the database: an orchestrator's probe
/// must get an answer, not a hung request, while the database is away.
const READY_TIMEOUT: Duration = Duration::from_secs(2);

pub async fn readyz(State(state): State<AppState>) -> Result<Json<Readiness>, ServiceError> {
    let mut failures = Vec::new();
    let checked = tokio::time::timeout(READY_TIMEOUT, state.db.check_ready()).await;
    let database = match checked.unwrap_or_else(|_| {
        Err(format!(
            "database unreachable: no answer within {} s",
            READY_TIMEOUT.as_secs()
        ))
    }) {
        Ok(()) => {
            if let Some(stale) = fresh_snapshot(&state).await {
                failures.push(stale);
            }
            "ok".to_string()
        }
        Err(e) => {
            failures.push(e.clone());
            if let Some(age) = state.snapshot.age() {
                failures.push(format!(
                    "deployment queries are answered from a snapshot {:.1} s old",
                    age.as_secs_f64()
                ));
            }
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

/// A snapshot older than this when the database answers was not read
/// again since the database came back (the sync reads it every
/// [`POLL`], and its read that waited for the outage began before it):
/// readiness reads it again itself rather than wait for the next poll.
const FRESH_SNAPSHOT: Duration = Duration::from_secs(2 * POLL.as_secs());

/// On a shared database, `None` once the deployment snapshot is fresh:
/// a process is ready to answer `/control` only from deployments read
/// since the database returned, so readiness reads them again when the
/// last read is older than [`FRESH_SNAPSHOT`]; else why not.
async fn fresh_snapshot(state: &AppState) -> Option<String> {
    let age = state.snapshot.age()?;
    if age <= FRESH_SNAPSHOT {
        return None;
    }
    let read = tokio::time::timeout(READY_TIMEOUT, sync(&state.db, &state.snapshot)).await;
    let why = match read {
        Ok(Ok(_)) => return None,
        Ok(Err(error)) => error.to_string(),
        Err(_) => format!("no answer within {} s", READY_TIMEOUT.as_secs()),
    };
    Some(format!(
        "the deployment snapshot is {:.1} s old and reading it again failed: {why}",
        age.as_secs_f64()
    ))
}

pub async fn metrics(State(state): State<AppState>) -> Result<Response, ServiceError> {
    // Scraped most when something is wrong: without the database, the
    // job counts are left out rather than the whole answer.
    let counts = match state.db.count_by_status().await {
        Ok(counts) => Some(counts),
        Err(error) if error.is_transient() => {
            tracing::warn!(%error, "metrics without job counts: the database is unreachable");
            None
        }
        Err(error) => return Err(error.into()),
    };
    state
        .metrics
        .database(counts.is_some(), state.snapshot.age());
    let counts = counts.unwrap_or_default();
    state
        .metrics
        .workers_alive(state.workers_alive.load(Ordering::Relaxed));
    let text = state.metrics.render(&counts);
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response())
}

/// The contract this binary was built with: the same file the tests hold
/// the routes and the answers to.
const OPENAPI: &str = include_str!("../../../openapi.yaml");

pub async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI).into_response()
}
