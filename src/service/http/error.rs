//! The HTTP floor's one error type and the single mapping to HTTP of its
//! own errors and of the floors' below ([`DbError`], [`RunError`]): every
//! error leaves as `application/problem+json` (RFC 9457).

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::engine::Problem;
use crate::engine::model::problem::summarize;
use crate::engine::verify::certificate::Assumption;
use crate::service::run::RunError;
use crate::service::store::DbError;

pub const PROBLEM_JSON: &str = "application/problem+json";

/// hyper's limits on a request head (its defaults, which the server keeps):
/// beyond them hyper answers 431 before any handler runs.
pub const MAX_HEADERS: usize = 100;
pub const MAX_HEAD_BYTES: usize = 8192 + 4096 * 100;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("{what} {id} does not exist")]
    NotFound { what: &'static str, id: String },
    #[error("no route for {0}")]
    RouteNotFound(String),
    #[error("method {0} is not allowed on this resource")]
    MethodNotAllowed(String),
    #[error("{0}")]
    Conflict(String),
    /// An `If-Match` that does not name the resource's current revision.
    #[error("{0}")]
    PreconditionFailed(String),
    #[error(
        "controller {controller_id} is certified only under assumptions ({}); deploy it with \"accept_assumptions\": true to accept them",
        listed(.assumptions)
    )]
    AssumptionsNotAccepted {
        controller_id: String,
        assumptions: Vec<Assumption>,
    },
    #[error("the request body exceeds the limit of {0} bytes")]
    PayloadTooLarge(usize),
    #[error("the request body must be JSON (content-type: application/json)")]
    UnsupportedMediaType,
    #[error("{summary}")]
    Unprocessable {
        summary: String,
        problems: Vec<Problem>,
    },
    #[error(
        "the Idempotency-Key header was sent before with another request body (it created \
         job {job_id}); send a new key for a new job"
    )]
    IdempotencyKeyReused { job_id: String },
    #[error("{0}")]
    BadRequest(String),
    #[error(
        "the request is not valid HTTP/1.1: its request line or a header field could not be \
         parsed (for example an invalid method, URI or version, or a content-length that is \
         not a single non-negative integer)"
    )]
    MalformedHttp,
    #[error(
        "the request head is too large: at most {MAX_HEADERS} header fields and about \
         {} KiB of request line and headers are read",
        MAX_HEAD_BYTES / 1024
    )]
    HeadTooLarge,
    #[error("the request URI is too long")]
    UriTooLong,
    #[error("a valid bearer token is required")]
    Unauthorized,
    /// A valid token that does not grant the route (the control token writing).
    #[error("this token may read and query controllers but not change anything; use the API token")]
    Forbidden,
    #[error("{0}")]
    Overloaded(String),
    #[error("{0}")]
    Unavailable(String),
    #[error("database error: {0}")]
    Database(#[from] DbError),
    #[error("internal error: {0}")]
    Internal(String),
}

/// The 404 of a missing row.
pub fn not_found(what: &'static str, id: &str) -> ServiceError {
    ServiceError::NotFound {
        what,
        id: id.to_string(),
    }
}

impl From<RunError> for ServiceError {
    fn from(error: RunError) -> ServiceError {
        match error {
            RunError::NotFound { what, id } => ServiceError::NotFound { what, id },
            RunError::InvalidStates(problems) => ServiceError::unprocessable(problems),
            RunError::Stale { .. } => ServiceError::Unavailable(error.to_string()),
            RunError::Store(e) => ServiceError::Database(e),
            RunError::InvalidWeights { .. } | RunError::UnreadableWeights { .. } => {
                ServiceError::Internal(error.to_string())
            }
        }
    }
}

impl ServiceError {
    /// A 422 with every problem found, located by JSON pointer.
    pub fn unprocessable(problems: Vec<Problem>) -> ServiceError {
        ServiceError::Unprocessable {
            summary: summarize(&problems),
            problems,
        }
    }

    /// A 422 with one problem, for request bodies that parse but make no sense.
    pub fn invalid(path: impl Into<String>, message: impl Into<String>) -> ServiceError {
        let problem = Problem {
            path: path.into(),
            message: message.into(),
        };
        ServiceError::Unprocessable {
            summary: problem.to_string(),
            problems: vec![problem],
        }
    }

    pub fn status(&self) -> StatusCode {
        match self {
            ServiceError::NotFound { .. } | ServiceError::RouteNotFound(_) => StatusCode::NOT_FOUND,
            ServiceError::MethodNotAllowed(_) => StatusCode::METHOD_NOT_ALLOWED,
            ServiceError::Conflict(_) | ServiceError::AssumptionsNotAccepted { .. } => {
                StatusCode::CONFLICT
            }
            ServiceError::PreconditionFailed(_) => StatusCode::PRECONDITION_FAILED,
            ServiceError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ServiceError::UnsupportedMediaType => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ServiceError::Unprocessable { .. } | ServiceError::IdempotencyKeyReused { .. } => {
                StatusCode::UNPROCESSABLE_ENTITY
            }
            ServiceError::BadRequest(_) | ServiceError::MalformedHttp => StatusCode::BAD_REQUEST,
            ServiceError::HeadTooLarge => StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            ServiceError::UriTooLong => StatusCode::URI_TOO_LONG,
            ServiceError::Unauthorized => StatusCode::UNAUTHORIZED,
            ServiceError::Forbidden => StatusCode::FORBIDDEN,
            ServiceError::Overloaded(_) | ServiceError::Unavailable(_) => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            ServiceError::Database(_) | ServiceError::Internal(_) => {
                StatusCode::INTERNAL_SERVER_ERROR
            }
        }
    }

    fn kind(&self) -> &'static str {
        match self {
            ServiceError::NotFound { .. } | ServiceError::RouteNotFound(_) => "not-found",
            ServiceError::MethodNotAllowed(_) => "method-not-allowed",
            ServiceError::Conflict(_) => "conflict",
            ServiceError::AssumptionsNotAccepted { .. } => "assumptions-not-accepted",
            ServiceError::PreconditionFailed(_) => "precondition-failed",
            ServiceError::PayloadTooLarge(_) => "payload-too-large",
            ServiceError::UnsupportedMediaType => "unsupported-media-type",
            ServiceError::Unprocessable { .. } => "invalid-request",
            ServiceError::IdempotencyKeyReused { .. } => "idempotency-key-reused",
            ServiceError::BadRequest(_) => "bad-request",
            ServiceError::MalformedHttp => "malformed-http",
            ServiceError::HeadTooLarge => "head-too-large",
            ServiceError::UriTooLong => "uri-too-long",
            ServiceError::Unauthorized => "unauthorized",
            ServiceError::Forbidden => "forbidden",
            ServiceError::Overloaded(_) => "overloaded",
            ServiceError::Unavailable(_) => "unavailable",
            ServiceError::Database(_) | ServiceError::Internal(_) => "internal",
        }
    }
}

/// The RFC 9457 body; `problems` lists every located problem of a 422.
#[derive(Debug, Serialize)]
pub struct ProblemBody {
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub problems: Option<Vec<Problem>>,
    /// What a refused deployment would have accepted.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub assumptions: Option<Vec<Assumption>>,
}

fn listed(assumptions: &[Assumption]) -> String {
    let each: Vec<String> = assumptions
        .iter()
        .map(|a| format!("{} = {} declared at {}", a.constant, a.value, a.path))
        .collect();
    each.join(", ")
}

/// A problem response for a bare status code (used for responses produced
/// outside our handlers, e.g. by a timeout layer).
pub fn problem_for_status(status: StatusCode, detail: String) -> Response {
    let body = ProblemBody {
        kind: format!(
            "urn:cbc-transfer:problem:{}",
            status
                .canonical_reason()
                .unwrap_or("error")
                .to_lowercase()
                .replace(' ', "-")
        ),
        title: status.canonical_reason().unwrap_or("Error").to_string(),
        status: status.as_u16(),
        detail,
        problems: None,
        assumptions: None,
    };
    problem_response(status, &body)
}

fn problem_response(status: StatusCode, body: &ProblemBody) -> Response {
    let json = serde_json::to_vec(body).expect("a problem body serialises");
    let mut response = (status, json).into_response();
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    response
}

impl ServiceError {
    /// The one mapping to a problem body, shared by handler errors and the
    /// errors the connection layer answers before a request is parsed.
    pub fn into_problem(self) -> ProblemBody {
        let status = self.status();
        // Server-side failures are logged in full and answered vaguely: the
        // database's message may carry paths and SQL.
        let detail = if status.is_server_error() && status != StatusCode::SERVICE_UNAVAILABLE {
            tracing::error!(error = %self, "request failed");
            "the server failed to handle the request; see its log".to_string()
        } else {
            self.to_string()
        };
        let kind = format!("urn:cbc-transfer:problem:{}", self.kind());
        let (problems, assumptions) = match self {
            ServiceError::Unprocessable { problems, .. } => (Some(problems), None),
            ServiceError::AssumptionsNotAccepted { assumptions, .. } => (None, Some(assumptions)),
            _ => (None, None),
        };
        ProblemBody {
            kind,
            title: status.canonical_reason().unwrap_or("Error").to_string(),
            status: status.as_u16(),
            detail,
            problems,
            assumptions,
        }
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        let status = self.status();
        let body = self.into_problem();
        let mut response = problem_response(status, &body);
        let headers = response.headers_mut();
        if status == StatusCode::UNAUTHORIZED {
            headers.insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"cbc-transfer\""),
            );
        }
        if status == StatusCode::SERVICE_UNAVAILABLE {
            headers.insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
        }
        response
    }
}
