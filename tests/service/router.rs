//! The router without a socket: requests go through `tower::ServiceExt::oneshot`
//! on `Application::router`, so these check exactly what the layers answer —
//! authentication on every route by its access level, 404 and 405 as
//! problem+json, a body that is not JSON — without a listener or workers.

use axum::Router;
use axum::body::{Body, to_bytes};
use axum::http::{Method, Request, StatusCode, header};
use cbc_transfer::service::http::auth::Access;
use cbc_transfer::service::http::routes::ROUTES;
use cbc_transfer::service::{Application, Secret};
use serde_json::Value;
use tower::ServiceExt;

use crate::support::{assert_schema, settings_in};

const API_TOKEN: &str = "router-api-token-0123456789abcdef";
const CONTROL_TOKEN: &str = "router-control-token-0123456789ab";

async fn secured_router(dir: &std::path::Path) -> Router {
    let mut settings = settings_in(dir);
    settings.api_token = Some(Secret::new(API_TOKEN));
    settings.control_token = Some(Secret::new(CONTROL_TOKEN));
    Application::build(settings)
        .await
        .expect("the application builds")
        .router()
}

fn request(method: Method, path: &str, token: Option<&str>) -> Request<Body> {
    let mut builder = Request::builder().method(method).uri(path);
    if let Some(token) = token {
        builder = builder.header(header::AUTHORIZATION, format!("Bearer {token}"));
    }
    builder.body(Body::empty()).unwrap()
}

/// Sends one request; returns the status and, for problem+json, the body.
async fn send(router: &Router, request: Request<Body>) -> (StatusCode, Option<Value>) {
    let response = router.clone().oneshot(request).await.unwrap();
    let status = response.status();
    let problem = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v == "application/problem+json");
    let body = to_bytes(response.into_body(), 1 << 20).await.unwrap();
    let problem = problem.then(|| serde_json::from_slice::<Value>(&body).unwrap());
    (status, problem)
}

/// A concrete path for a route template.
fn concrete(template: &str) -> String {
    template
        .replace("{id}", "00000000-0000-0000-0000-000000000000")
        .replace("{name}", "router-test")
}

fn method(verb: &str) -> Method {
    Method::from_bytes(verb.as_bytes()).unwrap()
}

#[tokio::test]
async fn every_route_refuses_a_missing_or_wrong_token_by_its_access_level() {
    let dir = tempfile::tempdir().unwrap();
    let router = secured_router(dir.path()).await;
    for spec in ROUTES {
        let path = concrete(spec.path);
        let verb = method(spec.verb.as_str());
        let cases: &[(Option<&str>, bool)] = match spec.access {
            Access::Public => &[(None, true)],
            Access::Read => &[
                (None, false),
                (Some("wrong"), false),
                (Some(CONTROL_TOKEN), true),
            ],
            Access::Write => &[
                (None, false),
                (Some(CONTROL_TOKEN), false),
                (Some(API_TOKEN), true),
            ],
        };
        for (token, allowed) in cases {
            let (status, problem) = send(&router, request(verb.clone(), &path, *token)).await;
            let what = format!("{} {path} with {token:?}", spec.verb.as_str());
            // A valid token without the right is 403; none or a wrong one 401.
            let refused = if *token == Some(CONTROL_TOKEN) {
                StatusCode::FORBIDDEN
            } else {
                StatusCode::UNAUTHORIZED
            };
            if *allowed {
                assert!(
                    ![StatusCode::UNAUTHORIZED, StatusCode::FORBIDDEN].contains(&status),
                    "{what}"
                );
            } else {
                assert_eq!(status, refused, "{what}");
                let problem = problem.unwrap_or_else(|| panic!("{what}: not problem+json"));
                assert_schema(&problem, "Problem");
                assert_eq!(problem["status"], refused.as_u16(), "{what}");
            }
        }
    }
}

#[tokio::test]
async fn unknown_paths_and_methods_are_problems() {
    let dir = tempfile::tempdir().unwrap();
    let router = secured_router(dir.path()).await;
    let (status, problem) = send(
        &router,
        request(Method::GET, "/v1/nothing-here", Some(API_TOKEN)),
    )
    .await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    let problem = problem.expect("problem+json");
    assert_schema(&problem, "Problem");
    assert!(
        problem["detail"]
            .as_str()
            .unwrap()
            .contains("/v1/nothing-here"),
        "{problem}"
    );

    let (status, problem) = send(&router, request(Method::PUT, "/healthz", Some(API_TOKEN))).await;
    assert_eq!(status, StatusCode::METHOD_NOT_ALLOWED);
    assert_schema(&problem.expect("problem+json"), "Problem");
}

#[tokio::test]
async fn a_body_that_is_not_json_is_a_problem_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let router = secured_router(dir.path()).await;
    let request = Request::builder()
        .method(Method::POST)
        .uri("/v1/jobs")
        .header(header::AUTHORIZATION, format!("Bearer {API_TOKEN}"))
        .header(header::CONTENT_TYPE, "application/json")
        .body(Body::from("{\"name\": "))
        .unwrap();
    let (status, problem) = send(&router, request).await;
    assert!(status.is_client_error(), "{status}");
    let problem = problem.expect("problem+json");
    assert_schema(&problem, "Problem");
    assert_eq!(problem["status"], status.as_u16());
}
