//! The HTTP floor: the router built from [`routes::ROUTES`] with its layers
//! (request ids, metrics and access log, tracing, compression, panics and
//! every error as problem+json, body limits, timeouts, authorisation), one
//! handler file per resource, and the one mapping of errors to HTTP
//! ([`error`]). Nothing below this floor knows HTTP.

pub mod auth;
mod checks;
mod control;
mod controllers;
mod deployments;
pub mod error;
mod immutable;
mod inspect;
mod jobs;
mod json;
pub mod listener;
pub mod observe;
mod operations;
mod pages;
mod paging;
pub mod routes;
pub mod state;

use std::time::Duration;

use axum::Router;
use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{HeaderName, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::routing::{MethodRouter, delete, get, post, put};
use tower::ServiceBuilder;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::classify::ServerErrorsFailureClass;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;

use crate::service::http::auth::Access;
use crate::service::http::error::{PROBLEM_JSON, ServiceError, problem_for_status};
use crate::service::http::json::BodyLimit;
use crate::service::http::routes::{PAGE_PATHS, ROUTES, RouteSpec, Verb};
use crate::service::http::state::AppState;

/// The handler of each route in [`ROUTES`]; a route without one fails the
/// router build (and so every test) instead of silently answering 404.
fn handler(spec: &RouteSpec) -> MethodRouter<AppState> {
    match (spec.verb, spec.path) {
        (Verb::Post, "/v1/checks") => post(checks::post_check),
        (Verb::Post, "/v1/jobs") => post(jobs::submit_job),
        (Verb::Delete, "/v1/jobs/{id}") => delete(jobs::delete_job),
        (Verb::Get, "/v1/jobs") => get(jobs::list_jobs),
        (Verb::Get, "/v1/jobs/{id}") => get(jobs::get_job),
        (Verb::Get, "/v1/jobs/{id}/document") => get(jobs::get_job_document),
        (Verb::Get, "/v1/jobs/{id}/history") => get(inspect::get_history),
        (Verb::Post, "/v1/jobs/{id}/cancel") => post(jobs::cancel_job),
        (Verb::Get, "/v1/jobs/{id}/events") => get(jobs::job_events),
        (Verb::Get, "/v1/controllers") => get(controllers::list_controllers),
        (Verb::Get, "/v1/controllers/{id}") => get(controllers::get_controller),
        (Verb::Delete, "/v1/controllers/{id}") => delete(controllers::delete_controller),
        (Verb::Get, "/v1/controllers/{id}/certificate") => get(controllers::get_certificate),
        (Verb::Get, "/v1/controllers/{id}/weights") => get(controllers::get_weights),
        (Verb::Get, "/v1/controllers/{id}/map") => get(inspect::get_map),
        (Verb::Get, "/v1/controllers/{id}/figures/{name}") => get(inspect::get_figure),
        (Verb::Get, "/v1/controllers/{id}/export") => get(controllers::export_controller),
        (Verb::Post, "/v1/controllers/{id}/control") => post(control::control_controller),
        (Verb::Get, "/v1/deployments") => get(deployments::list_deployments),
        (Verb::Get, "/v1/deployments/{name}") => get(deployments::get_deployment),
        (Verb::Put, "/v1/deployments/{name}") => put(deployments::put_deployment),
        (Verb::Get, "/v1/deployments/{name}/history") => get(deployments::deployment_history),
        (Verb::Post, "/v1/deployments/{name}/rollback") => post(deployments::rollback_deployment),
        (Verb::Post, "/v1/deployments/{name}/control") => post(control::control_deployment),
        (Verb::Get, "/healthz") => get(operations::healthz),
        (Verb::Get, "/readyz") => get(operations::readyz),
        (Verb::Get, "/metrics") => get(operations::metrics),
        (verb, path) => panic!("route {} {path} is listed without a handler", verb.as_str()),
    }
}

pub fn router(state: AppState, max_body_bytes: usize, request_timeout: Duration) -> Router {
    let mut router = Router::new();
    for spec in ROUTES {
        let mut method_router = handler(spec);
        if !spec.streaming {
            method_router = method_router.layer(TimeoutLayer::with_status_code(
                StatusCode::REQUEST_TIMEOUT,
                request_timeout,
            ));
        }
        // Outermost: unauthorised requests are refused before anything else runs.
        method_router = method_router.layer(middleware::from_fn_with_state(
            (state.clone(), spec.access),
            require,
        ));
        router = router.route(spec.path, method_router);
    }
    let request_id = HeaderName::from_static("x-request-id");
    pages(router, &state, request_timeout)
        .fallback(|request: Request| async move {
            ServiceError::RouteNotFound(request.uri().path().to_string())
        })
        .method_not_allowed_fallback(|request: Request| async move {
            ServiceError::MethodNotAllowed(request.method().to_string())
        })
        .layer(
            ServiceBuilder::new()
                .layer(SetRequestIdLayer::new(request_id.clone(), MakeRequestUuid))
                .layer(middleware::from_fn_with_state(
                    state.clone(),
                    observe::observe,
                ))
                .layer(
                    TraceLayer::new_for_http()
                        .make_span_with(|request: &Request| {
                            let request_id = request
                                .headers()
                                .get("x-request-id")
                                .and_then(|v| v.to_str().ok())
                                .unwrap_or("-");
                            // Headers are not recorded: they carry bearer tokens.
                            tracing::info_span!(
                                "request",
                                method = %request.method(),
                                path = %request.uri().path(),
                                request_id = %request_id,
                            )
                        })
                        .on_failure(log_failure),
                )
                .layer(PropagateRequestIdLayer::new(request_id))
                // Inside: the problem rewriting below reads bodies uncompressed.
                .layer(observe::compression())
                .layer(CatchPanicLayer::custom(|_panic| {
                    tracing::error!("a handler panicked");
                    problem_for_status(
                        StatusCode::INTERNAL_SERVER_ERROR,
                        "the server failed to handle the request; see its log".into(),
                    )
                }))
                .layer(middleware::from_fn(problems_everywhere))
                .layer(axum::Extension(BodyLimit(max_body_bytes)))
                .layer(DefaultBodyLimit::max(max_body_bytes)),
        )
        .with_state(state)
}

/// The browser pages (not part of the JSON API, so not in [`ROUTES`]): the
/// login form is open, the rest needs read access (see `pages::require_read`).
fn pages(
    router: Router<AppState>,
    state: &AppState,
    request_timeout: Duration,
) -> Router<AppState> {
    let [index, job, controller, login, logout] = PAGE_PATHS;
    let read = Router::new()
        .route(index, get(pages::index))
        .route(job, get(pages::job_page))
        .route(controller, get(pages::controller_page))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            pages::require_read,
        ));
    let open = Router::new()
        .route(login, get(pages::get_login).post(pages::post_login))
        .route(logout, post(pages::post_logout));
    router.merge(read.merge(open).layer(TimeoutLayer::with_status_code(
        StatusCode::REQUEST_TIMEOUT,
        request_timeout,
    )))
}

/// Error responses made outside our handlers (timeouts, the router's own
/// rejections such as a path that is not UTF-8) become problem+json too, so
/// clients see one error shape; the rejection's own text is the detail.
/// The pages' own HTML answers (the login form's 401) stay as they are.
async fn problems_everywhere(request: Request, next: Next) -> Response {
    let response = next.run(request).await;
    let status = response.status();
    let is_problem = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| {
            v.as_bytes() == PROBLEM_JSON.as_bytes() || v.as_bytes().starts_with(b"text/html")
        });
    if (status.is_client_error() || status.is_server_error()) && !is_problem {
        let text = axum::body::to_bytes(response.into_body(), REJECTION_TEXT_LIMIT)
            .await
            .ok()
            .and_then(|bytes| String::from_utf8(bytes.to_vec()).ok())
            .filter(|text| !text.trim().is_empty());
        let detail = match (status, text) {
            (StatusCode::REQUEST_TIMEOUT, _) => "the request took too long".to_string(),
            (status, Some(text)) if status.is_client_error() => text,
            _ => status.canonical_reason().unwrap_or("error").to_string(),
        };
        return problem_for_status(status, detail);
    }
    response
}

/// Refuse a request without the access its route needs.
async fn require(
    State((state, access)): State<(AppState, Access)>,
    request: Request,
    next: Next,
) -> Result<Response, ServiceError> {
    match state.auth.decide(access, auth::presented_token(&request)) {
        auth::Decision::Allowed => Ok(next.run(request).await),
        auth::Decision::Unauthenticated => Err(ServiceError::Unauthorized),
        auth::Decision::Forbidden => Err(ServiceError::Forbidden),
    }
}

/// A 503 is back-pressure (a full queue, too many submissions, not ready
/// yet), which the server answers on purpose: a warning, not an error.
fn log_failure(class: ServerErrorsFailureClass, latency: Duration, _span: &tracing::Span) {
    let latency_ms = latency.as_millis();
    match class {
        ServerErrorsFailureClass::StatusCode(StatusCode::SERVICE_UNAVAILABLE) => {
            tracing::warn!(latency_ms, "refused with 503 (back-pressure or not ready)")
        }
        class => tracing::error!(%class, latency_ms, "response failed"),
    }
}

/// Rejections by axum and tower-http are one short line of text.
const REJECTION_TEXT_LIMIT: usize = 4096;
