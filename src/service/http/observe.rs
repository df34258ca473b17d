//! What operators see of each request and what browsers may do: the
//! per-route metrics and access log line, gzip for large answers, and CORS
//! for the origins an operator lists (none by default).

use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderName, HeaderValue, Method, header};
use axum::middleware::Next;
use axum::response::Response;
use tower_http::compression::CompressionLayer;
use tower_http::compression::predicate::{DefaultPredicate, Predicate, SizeAbove};
use tower_http::cors::{AllowOrigin, CorsLayer};

use crate::service::http::routes::{PAGE_PATHS, ROUTES};
use crate::service::http::state::AppState;

/// The metrics label of a request that matched no route (404s of unknown
/// paths), so that probing paths cannot create new series.
pub const UNMATCHED: &str = "unmatched";

/// Answers smaller than this are sent as they are: a single `/control`
/// answer (about 100 bytes) would only grow and cost time.
pub const COMPRESS_ABOVE_BYTES: u64 = 1024;

/// The route template as a `'static` label: one of the routes we serve,
/// or [`UNMATCHED`].
fn route_label(matched: Option<&MatchedPath>) -> &'static str {
    let Some(matched) = matched else {
        return UNMATCHED;
    };
    ROUTES
        .iter()
        .map(|route| route.path)
        .chain(PAGE_PATHS.iter().copied())
        .find(|path| *path == matched.as_str())
        .unwrap_or(UNMATCHED)
}

/// Count and time every request under its route template, and log one
/// access line at `info` (target `cbc_transfer::access`, so that
/// `RUST_LOG=info,cbc_transfer::access=warn` silences it alone).
pub async fn observe(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let started = Instant::now();
    let route = route_label(request.extensions().get::<MatchedPath>());
    let method = request.method().clone();
    let request_id = request.headers().get("x-request-id").cloned();
    let response = next.run(request).await;
    let latency = started.elapsed();
    let status = response.status();
    state
        .metrics
        .http_request(method.as_str(), route, status.as_u16(), latency);
    tracing::info!(
        target: "cbc_transfer::access",
        method = %method,
        route,
        status = status.as_u16(),
        latency_ms = latency.as_secs_f64() * 1000.0,
        request_id = request_id.as_ref().and_then(|v| v.to_str().ok()).unwrap_or("-"),
        "request"
    );
    response
}

/// gzip when the client accepts it and the answer is large; never for
/// event streams (they must reach the client as each event is written).
pub fn compression() -> CompressionLayer<impl Predicate> {
    CompressionLayer::new()
        .compress_when(DefaultPredicate::new().and(SizeAbove::new(COMPRESS_ABOVE_BYTES)))
}

/// CORS for the listed origins (`CBC_TRANSFER_CORS_ORIGINS`), or `None`
/// when none are listed: then no response carries CORS headers and
/// browsers keep other origins' pages out.
pub fn cors(origins: &[HeaderValue]) -> Option<CorsLayer> {
    if origins.is_empty() {
        return None;
    }
    Some(
        CorsLayer::new()
            .allow_origin(AllowOrigin::list(origins.iter().cloned()))
            .allow_methods([Method::GET, Method::POST, Method::PUT])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                header::IF_MATCH,
                header::IF_NONE_MATCH,
                HeaderName::from_static("x-request-id"),
            ])
            .expose_headers([
                header::ETAG,
                header::RETRY_AFTER,
                header::LOCATION,
                HeaderName::from_static("x-request-id"),
            ]),
    )
}

/// The configured origins as the `Origin` header values browsers send:
/// `http` or `https`, a host, an optional port, nothing after it.
pub fn cors_origins(origins: &[String]) -> Result<Vec<HeaderValue>, String> {
    origins
        .iter()
        .map(|origin| origin.trim())
        .filter(|origin| !origin.is_empty())
        .map(|origin| {
            let authority = origin
                .strip_prefix("https://")
                .or_else(|| origin.strip_prefix("http://"));
            let valid = authority
                .is_some_and(|a| !a.is_empty() && !a.contains(['/', '?', '#', '@', ' ', '*']));
            valid
                .then(|| HeaderValue::from_str(origin).ok())
                .flatten()
                .ok_or_else(|| {
                    format!(
                        "{origin:?} is not an origin: write scheme://host[:port] (http or \
                         https, no path, no trailing slash)"
                    )
                })
        })
        .collect()
}
