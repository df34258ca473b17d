//! The one list of routes. The router ([`super::router`]) is built from
//! it, the metrics label requests by it, and a test compares it with the
//! (method, path) pairs of `openapi.yaml`.

use crate::service::http::auth::Access;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verb {
    Get,
    Post,
    Put,
    Delete,
}

impl Verb {
    pub fn as_str(self) -> &'static str {
        match self {
            Verb::Get => "GET",
            Verb::Post => "POST",
            Verb::Put => "PUT",
            Verb::Delete => "DELETE",
        }
    }
}

/// A route as documented: what the OpenAPI test compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RouteSpec {
    pub verb: Verb,
    /// In axum's and OpenAPI's shared `{param}` syntax.
    pub path: &'static str,
    pub access: Access,
    /// Long-lived responses (server-sent events) get no request timeout.
    pub streaming: bool,
}

const fn route(verb: Verb, path: &'static str, access: Access) -> RouteSpec {
    RouteSpec {
        verb,
        path,
        access,
        streaming: false,
    }
}

pub const ROUTES: &[RouteSpec] = &[
    route(Verb::Post, "/v1/checks", Access::Write),
    route(Verb::Post, "/v1/jobs", Access::Write),
    route(Verb::Get, "/v1/jobs", Access::Read),
    route(Verb::Get, "/v1/jobs/{id}", Access::Read),
    route(Verb::Delete, "/v1/jobs/{id}", Access::Write),
    route(Verb::Get, "/v1/jobs/{id}/document", Access::Read),
    route(Verb::Get, "/v1/jobs/{id}/history", Access::Read),
    route(Verb::Post, "/v1/jobs/{id}/cancel", Access::Write),
    RouteSpec {
        streaming: true,
        ..route(Verb::Get, "/v1/jobs/{id}/events", Access::Read)
    },
    route(Verb::Get, "/v1/controllers", Access::Read),
    route(Verb::Get, "/v1/controllers/{id}", Access::Read),
    route(Verb::Delete, "/v1/controllers/{id}", Access::Write),
    route(Verb::Get, "/v1/controllers/{id}/certificate", Access::Read),
    route(Verb::Get, "/v1/controllers/{id}/weights", Access::Read),
    route(Verb::Get, "/v1/controllers/{id}/map", Access::Read),
    route(
        Verb::Get,
        "/v1/controllers/{id}/figures/{name}",
        Access::Read,
    ),
    route(Verb::Get, "/v1/controllers/{id}/export", Access::Read),
    route(Verb::Post, "/v1/controllers/{id}/control", Access::Read),
    // Deployments: names, their history and rollback.
    route(Verb::Get, "/v1/deployments", Access::Read),
    route(Verb::Get, "/v1/deployments/{name}", Access::Read),
    route(Verb::Put, "/v1/deployments/{name}", Access::Write),
    route(Verb::Get, "/v1/deployments/{name}/history", Access::Read),
    route(Verb::Post, "/v1/deployments/{name}/rollback", Access::Write),
    route(Verb::Post, "/v1/deployments/{name}/control", Access::Read),
    route(Verb::Get, "/healthz", Access::Public),
    route(Verb::Get, "/readyz", Access::Public),
    route(Verb::Get, "/metrics", Access::Read),
];

/// The browser pages' routes, as metrics label them.
pub const PAGE_PATHS: [&str; 5] = ["/", "/jobs/{id}", "/controllers/{id}", "/login", "/logout"];
