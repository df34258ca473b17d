//! Deployments with history and rollback, `If-Match` on the revision, and
//! who made each change, against a real listener on a real SQLite file with
//! the scripted engine.

use crate::support::*;
use cbc_transfer::service::Secret;
use reqwest::{Method, RequestBuilder, Response};
use serde_json::{Value, json};

/// Send a change with a known request id and an optional `If-Match`.
async fn change(request: RequestBuilder, if_match: Option<&str>) -> Response {
    let mut request = request.header("x-request-id", "ops-test-change");
    if let Some(tag) = if_match {
        request = request.header("if-match", tag);
    }
    send(request).await
}

async fn put(app: &TestApp, name: &str, controller: &str, if_match: Option<&str>) -> Response {
    let request = app
        .request(Method::PUT, &format!("/v1/deployments/{name}"))
        .json(&json!({ "controller_id": controller }));
    change(request, if_match).await
}

async fn rollback(app: &TestApp, name: &str, if_match: Option<&str>) -> Response {
    let request = app.request(Method::POST, &format!("/v1/deployments/{name}/rollback"));
    change(request, if_match).await
}

/// The deployment's revision, checked against its `ETag`.
async fn deployed(response: Response, status: u16) -> (i64, String) {
    assert_eq!(response.status(), status);
    let etag = response.headers()["etag"].to_str().unwrap().to_string();
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "Deployment");
    let revision = body["revision"].as_i64().unwrap();
    assert_eq!(etag, format!("\"{revision}\""));
    (
        revision,
        body["controller_id"].as_str().unwrap().to_string(),
    )
}

async fn served_by(app: &TestApp, name: &str) -> String {
    let body = app.served(name, &[0.1, 0.0]).await;
    body["controller_id"].as_str().unwrap().to_string()
}

async fn history(app: &TestApp, query: &str) -> Value {
    let response = app
        .get(&format!("/v1/deployments/arm/history{query}"))
        .await;
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "DeploymentHistory");
    body
}

#[tokio::test]
async fn deployments_keep_their_history_roll_back_and_honour_if_match() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (_, a) = app.certified_controller("first").await;
    let (_, b) = app.certified_controller("second").await;

    assert_problem(rollback(&app, "arm", None).await, 404).await;
    assert_problem(app.get("/v1/deployments/arm/history").await, 404).await;
    // `*` needs the deployment to exist.
    assert_problem(put(&app, "arm", &a, Some("*")).await, 412).await;

    assert_eq!(
        deployed(put(&app, "arm", &a, None).await, 201).await,
        (1, a.clone())
    );
    let (revision, _) = deployed(app.get("/v1/deployments/arm").await, 200).await;
    assert_eq!(revision, 1);
    let body = assert_problem(rollback(&app, "arm", None).await, 409).await;
    assert!(
        body["detail"]
            .as_str()
            .unwrap()
            .contains("nothing to roll back"),
        "{body}"
    );

    // A stale or weak tag changes nothing.
    for stale in ["\"2\"", "W/\"1\"", "1", "\"1\"x"] {
        let body = assert_problem(put(&app, "arm", &b, Some(stale)).await, 412).await;
        assert!(
            body["detail"].as_str().unwrap().contains("\"1\""),
            "{stale}: {body}"
        );
    }
    assert_eq!(served_by(&app, "arm").await, a);
    assert_eq!(
        deployed(put(&app, "arm", &b, Some("\"7\", \"1\"")).await, 200).await,
        (2, b.clone())
    );
    assert_eq!(served_by(&app, "arm").await, b);

    assert_problem(rollback(&app, "arm", Some("\"1\"")).await, 412).await;
    assert_eq!(served_by(&app, "arm").await, b);
    assert_eq!(
        deployed(rollback(&app, "arm", Some("\"2\"")).await, 200).await,
        (3, a.clone())
    );
    assert_eq!(served_by(&app, "arm").await, a);
    // A second rollback undoes the first.
    assert_eq!(
        deployed(rollback(&app, "arm", None).await, 200).await,
        (4, b.clone())
    );
    assert_eq!(served_by(&app, "arm").await, b);

    let all = history(&app, "").await;
    let entries: Vec<(i64, &str, Value, &str)> = all["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e["revision"].as_i64().unwrap(),
                e["action"].as_str().unwrap(),
                e["from_controller_id"].clone(),
                e["to_controller_id"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        entries,
        vec![
            (4, "rollback", json!(a), b.as_str()),
            (3, "rollback", json!(b), a.as_str()),
            (2, "deploy", json!(a), b.as_str()),
            (1, "deploy", Value::Null, a.as_str()),
        ]
    );
    for entry in all["items"].as_array().unwrap() {
        assert_eq!(entry["changed_by"], "anonymous", "{entry}");
        assert_eq!(entry["request_id"], "ops-test-change", "{entry}");
    }
    assert!(all.get("next_cursor").is_none(), "{all}");

    let first = history(&app, "?limit=3").await;
    assert_eq!(first["items"].as_array().unwrap().len(), 3);
    assert_eq!(first["next_cursor"], "2");
    let rest = history(&app, "?limit=3&cursor=2").await;
    assert_eq!(rest["items"][0]["revision"], 1);
    assert!(rest.get("next_cursor").is_none(), "{rest}");
    assert_problem(app.get("/v1/deployments/arm/history?cursor=x").await, 400).await;
    app.stop().await;
}

/// With tokens set, the history names the API token as the one who changed it.
#[tokio::test]
async fn a_change_made_with_the_api_token_is_recorded_as_such() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.api_token = Some(Secret::new("ops-api"));
        s.control_token = Some(Secret::new("ops-control"));
    })
    .await;
    let as_holder =
        |method: Method, path: &str, token: &str| app.request(method, path).bearer_auth(token);
    let doc = job_document("tokened", 20, 10);
    let accepted: Value = send(as_holder(Method::POST, "/v1/jobs", "ops-api").json(&doc))
        .await
        .json()
        .await
        .unwrap();
    let id = accepted["id"].as_str().unwrap();
    let job = loop {
        let path = format!("/v1/jobs/{id}");
        let job: Value = send(as_holder(Method::GET, &path, "ops-control"))
            .await
            .json()
            .await
            .unwrap();
        if is_terminal(job["status"].as_str().unwrap()) {
            break job;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    };
    let controller = job["controller_id"].as_str().unwrap();
    let put = |token: &'static str| {
        let request = as_holder(Method::PUT, "/v1/deployments/arm", token);
        send(request.json(&json!({ "controller_id": controller })))
    };
    assert_problem(put("ops-control").await, 403).await;
    assert_eq!(put("ops-api").await.status(), 201);
    let rollback = as_holder(Method::POST, "/v1/deployments/arm/rollback", "ops-control");
    assert_problem(send(rollback).await, 403).await;
    let history: Value = send(as_holder(
        Method::GET,
        "/v1/deployments/arm/history",
        "ops-control",
    ))
    .await
    .json()
    .await
    .unwrap();
    assert_eq!(history["items"][0]["changed_by"], "api", "{history}");
    app.stop().await;
}
