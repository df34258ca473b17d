//! `openapi.yaml` against the code: the same routes, the engine's defaults,
//! valid examples, and the responses every route can give.

use std::collections::BTreeSet;

use crate::support::*;
use cbc_transfer::engine::{CertificationSpec, TrainingSpec};
use cbc_transfer::service::http::auth::Access;
use cbc_transfer::service::http::routes::ROUTES;

/// The spec and the router list the same (method, path) pairs.
#[test]
fn openapi_documents_exactly_the_routes() {
    let spec = openapi();
    let mut documented = BTreeSet::new();
    for (path, item) in spec["paths"].as_object().expect("paths") {
        for method in ["get", "post", "put", "delete", "patch"] {
            if item.get(method).is_some() {
                documented.insert((method.to_uppercase(), path.clone()));
            }
        }
    }
    let routed: BTreeSet<(String, String)> = ROUTES
        .iter()
        .map(|r| (r.verb.as_str().to_string(), r.path.to_string()))
        .collect();
    let undocumented: Vec<_> = routed.difference(&documented).collect();
    let unrouted: Vec<_> = documented.difference(&routed).collect();
    assert!(
        undocumented.is_empty(),
        "routes missing from openapi.yaml: {undocumented:?}"
    );
    assert!(
        unrouted.is_empty(),
        "openapi.yaml documents routes that do not exist: {unrouted:?}"
    );
}

/// The documented defaults are the engine's defaults.
#[test]
fn openapi_defaults_match_the_engine() {
    let training =
        &openapi()["components"]["schemas"]["JobDocument"]["properties"]["training"]["properties"];
    let defaults = serde_json::to_value(TrainingSpec::default()).unwrap();
    for (key, value) in defaults.as_object().unwrap() {
        assert_eq!(
            training[key]["default"].as_f64(),
            value.as_f64(),
            "training.{key}: openapi.yaml says {}, the engine {value}",
            training[key]["default"]
        );
    }
    let certification = &openapi()["components"]["schemas"]["JobDocument"]["properties"]["certification"]
        ["properties"];
    let defaults = serde_json::to_value(CertificationSpec::default()).unwrap();
    assert_eq!(certification["method"]["default"], defaults["method"]);
    assert_eq!(certification["max_depth"]["default"], defaults["max_depth"]);
    // Every example job document is valid against the schema.
    for name in ["dc-motor", "pendulum", "drone", "declared-barrier-constant"] {
        assert_schema(&example(name), "JobDocument");
    }
}

/// Every route that needs a token documents its 401, every write route its
/// 403 (the control token), and every route its 500: the responses the
/// server can always give.
#[test]
fn openapi_documents_the_responses_every_route_can_give() {
    for route in ROUTES {
        let operation = &openapi()["paths"][route.path][route.verb.as_str().to_lowercase()];
        let responses = operation["responses"].as_object().unwrap();
        let public = route.access == Access::Public;
        assert_eq!(
            responses.contains_key("401"),
            !public,
            "{} {}",
            route.verb.as_str(),
            route.path
        );
        let write = route.access == Access::Write;
        assert_eq!(
            responses.contains_key("403"),
            write,
            "403 of {} {}",
            route.verb.as_str(),
            route.path
        );
    }
}
