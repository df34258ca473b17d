//! What operators and orchestrators ask: liveness, readiness (the
//! database and its migrations, the workers) and the Prometheus metrics.

use std::sync::atomic::Ordering;

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::service::http::error::ServiceError;
use crate::service::http::state::AppState;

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
