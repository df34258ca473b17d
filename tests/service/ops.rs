//! Deployments with history and rollback, and what operators see (per-route
//! metrics, the access log, gzip, CORS), against a real listener on a real
//! SQLite file with the scripted engine. About 5 s: four short scripted jobs.

use std::io::Read;

use crate::support::binary;
use crate::support::*;
use cbc_transfer::service::{Application, Secret};
use serde_json::{Value, json};

async fn certified_controller(app: &TestApp, name: &str) -> (String, String) {
    let id = app.submit(&job_document(name, 20, 10)).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "certified", "{job}");
    (id, job["controller_id"].as_str().unwrap().to_string())
}

/// Send a change with a known request id and an optional `If-Match`.
async fn change(request: reqwest::RequestBuilder, if_match: Option<&str>) -> reqwest::Response {
    let mut request = request.header("x-request-id", "ops-test-change");
    if let Some(tag) = if_match {
        request = request.header("if-match", tag);
    }
    request.send().await.unwrap()
}

async fn put(
    app: &TestApp,
    name: &str,
    controller: &str,
    if_match: Option<&str>,
) -> reqwest::Response {
    let request = app
        .client
        .put(app.url(&format!("/v1/deployments/{name}")))
        .json(&json!({ "controller_id": controller }));
    change(request, if_match).await
}

async fn rollback(app: &TestApp, name: &str, if_match: Option<&str>) -> reqwest::Response {
    let request = app
        .client
        .post(app.url(&format!("/v1/deployments/{name}/rollback")));
    change(request, if_match).await
}

/// The deployment's revision, checked against its `ETag`.
async fn deployed(response: reqwest::Response, status: u16) -> (i64, String) {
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
    let body: Value = app
        .post_json(
            &format!("/v1/deployments/{name}/control"),
            &json!({"x": [0.1, 0.0]}),
        )
        .await
        .json()
        .await
        .unwrap();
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
    let (_, a) = certified_controller(&app, "first").await;
    let (_, b) = certified_controller(&app, "second").await;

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
    let auth = |request: reqwest::RequestBuilder, token: &str| request.bearer_auth(token);
    let doc = job_document("tokened", 20, 10);
    let accepted: Value = auth(app.client.post(app.url("/v1/jobs")), "ops-api")
        .json(&doc)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let id = accepted["id"].as_str().unwrap();
    let job = loop {
        let job: Value = auth(
            app.client.get(app.url(&format!("/v1/jobs/{id}"))),
            "ops-control",
        )
        .send()
        .await
        .unwrap()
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
        auth(app.client.put(app.url("/v1/deployments/arm")), token)
            .json(&json!({ "controller_id": controller }))
            .send()
    };
    assert_problem(put("ops-control").await.unwrap(), 403).await;
    assert_eq!(put("ops-api").await.unwrap().status(), 201);
    let rollback = auth(
        app.client.post(app.url("/v1/deployments/arm/rollback")),
        "ops-control",
    );
    assert_problem(rollback.send().await.unwrap(), 403).await;
    let history: Value = auth(
        app.client.get(app.url("/v1/deployments/arm/history")),
        "ops-control",
    )
    .send()
    .await
    .unwrap()
    .json()
    .await
    .unwrap();
    assert_eq!(history["items"][0]["changed_by"], "api", "{history}");
    app.stop().await;
}

/// The line of `text` with every one of `parts`, if any.
fn line_with<'a>(text: &'a str, parts: &[&str]) -> Option<&'a str> {
    text.lines()
        .find(|line| parts.iter().all(|p| line.contains(p)))
}

fn series(metrics: &str, parts: &[&str]) -> f64 {
    line_with(metrics, parts)
        .and_then(|line| line.rsplit(' ').next()?.parse().ok())
        .unwrap_or(0.0)
}

#[tokio::test]
async fn requests_are_counted_by_route_template() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (job_id, _) = certified_controller(&app, "observed").await;
    for _ in 0..2 {
        assert_eq!(app.get(&format!("/v1/jobs/{job_id}")).await.status(), 200);
    }
    assert_eq!(app.get("/v1/jobs/no-such-job").await.status(), 404);
    assert_eq!(app.get("/no/such/route").await.status(), 404);
    let metrics = app.get("/metrics").await.text().await.unwrap();

    let template = "route=\"/v1/jobs/{id}\"";
    let get = "method=\"GET\"";
    assert!(
        series(
            &metrics,
            &["cbc_http_requests_total{", template, get, "status=\"200\""]
        ) >= 2.0,
        "{metrics}"
    );
    assert_eq!(
        series(
            &metrics,
            &["cbc_http_requests_total{", template, get, "status=\"404\""]
        ),
        1.0
    );
    assert_eq!(
        series(
            &metrics,
            &[
                "cbc_http_requests_total{",
                "route=\"unmatched\"",
                "status=\"404\""
            ]
        ),
        1.0
    );
    assert!(
        series(
            &metrics,
            &[
                "cbc_http_request_duration_seconds_count{",
                template,
                "status=\"200\""
            ]
        ) >= 2.0
    );
    assert!(
        line_with(
            &metrics,
            &[
                "cbc_http_request_duration_seconds_bucket{",
                template,
                "le=\"0.001\""
            ]
        )
        .is_some()
    );
    assert!(!metrics.contains(&job_id), "a raw path became a label");
    assert!(!metrics.contains("no/such"), "a raw path became a label");
    assert_eq!(
        series(&metrics, &["cbc_job_queue_wait_seconds_count"]),
        1.0,
        "{metrics}"
    );
    assert_eq!(
        series(
            &metrics,
            &[
                "cbc_job_run_duration_seconds_count{",
                "outcome=\"certified\""
            ]
        ),
        1.0
    );

    app.stop().await;
}

/// The real binary logs one JSON line per request at `info` (its default
/// level), with the route template, never the raw path.
#[tokio::test]
async fn every_request_leaves_an_access_line() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("server.log");
    let port = binary::free_port();
    let child = std::process::Command::new(binary::BIN)
        .args(["serve", "--log-format", "json"])
        .env_remove("CBC_TRANSFER_API_TOKEN")
        .env_remove("CBC_TRANSFER_CONTROL_TOKEN")
        .env_remove("RUST_LOG")
        .env("CBC_TRANSFER_BIND", format!("127.0.0.1:{port}"))
        .env("CBC_TRANSFER_DB", dir.path().join("cbc.db"))
        .env("CBC_TRANSFER_WORKERS", "0")
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("the binary starts");
    let server = binary::Server {
        child,
        base: format!("http://127.0.0.1:{port}"),
    };
    let client = reqwest::Client::new();
    let started = std::time::Instant::now();
    loop {
        let answer = client
            .get(format!("{}/v1/jobs/no-such-job", server.base))
            .header("x-request-id", "ops-access-line")
            .send()
            .await;
        if let Ok(answer) = answer {
            assert_eq!(answer.status(), 404);
            break;
        }
        assert!(started.elapsed().as_secs() < 30, "the server did not start");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    drop(server);
    let text = std::fs::read_to_string(&log).unwrap();
    let line: Value = text
        .lines()
        .filter_map(|line| serde_json::from_str::<Value>(line).ok())
        .find(|line| line["target"] == "cbc_transfer::access" && line["status"] == 404)
        .unwrap_or_else(|| panic!("no access line:\n{text}"));
    assert_eq!(line["level"], "INFO", "{line}");
    assert_eq!(line["method"], "GET", "{line}");
    assert_eq!(line["route"], "/v1/jobs/{id}", "{line}");
    assert_eq!(line["request_id"], "ops-access-line", "{line}");
    assert!(
        line["latency_ms"].as_f64().is_some_and(|ms| ms >= 0.0),
        "{line}"
    );
    assert!(
        !text.contains("no-such-job"),
        "a raw path was logged:\n{text}"
    );
}

fn gunzip(bytes: &[u8]) -> Vec<u8> {
    let mut text = Vec::new();
    flate2::read::GzDecoder::new(bytes)
        .read_to_end(&mut text)
        .unwrap();
    text
}

#[tokio::test]
async fn large_answers_are_gzipped_for_clients_that_ask() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (job_id, controller) = certified_controller(&app, "compressed").await;
    let control = |states: Value, gzip: bool| {
        let mut request = app
            .client
            .post(app.url(&format!("/v1/controllers/{controller}/control")))
            .json(&states);
        if gzip {
            request = request.header("accept-encoding", "gzip");
        }
        request.send()
    };
    let xs: Vec<Value> = (0..200).map(|i| json!([0.001 * i as f64, 0.0])).collect();
    let batch = json!({ "xs": xs });
    let plain = control(batch.clone(), false).await.unwrap();
    assert!(plain.headers().get("content-encoding").is_none());
    let plain = plain.bytes().await.unwrap();
    assert!(plain.len() > 1024, "the answer is small: {}", plain.len());
    let zipped = control(batch, true).await.unwrap();
    assert_eq!(zipped.headers()["content-encoding"], "gzip");
    let zipped = zipped.bytes().await.unwrap();
    assert!(zipped.len() < plain.len());
    assert_eq!(gunzip(&zipped), plain.to_vec());

    // Small answers and event streams go as they are.
    let single = control(json!({"x": [0.1, 0.0]}), true).await.unwrap();
    assert_eq!(single.status(), 200);
    assert!(single.headers().get("content-encoding").is_none());
    let events = app
        .client
        .get(app.url(&format!("/v1/jobs/{job_id}/events")))
        .header("accept-encoding", "gzip")
        .send()
        .await
        .unwrap();
    assert_eq!(events.headers()["content-type"], "text/event-stream");
    assert!(events.headers().get("content-encoding").is_none());
    app.stop().await;
}

async fn preflight(app: &TestApp, origin: &str) -> reqwest::Response {
    app.client
        .request(reqwest::Method::OPTIONS, app.url("/v1/deployments/arm"))
        .header("origin", origin)
        .header("access-control-request-method", "PUT")
        .header(
            "access-control-request-headers",
            "authorization, if-match, content-type",
        )
        .send()
        .await
        .unwrap()
}

async fn cross_origin_get(app: &TestApp, origin: &str) -> reqwest::Response {
    app.client
        .get(app.url("/v1/deployments"))
        .header("origin", origin)
        .bearer_auth("ops-api")
        .send()
        .await
        .unwrap()
}

#[tokio::test]
async fn cors_is_off_by_default_and_on_for_listed_origins_only() {
    let origin = "https://ops.example.com";
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| s.api_token = Some(Secret::new("ops-api"))).await;
    let answer = cross_origin_get(&app, origin).await;
    assert_eq!(answer.status(), 200);
    assert!(
        answer
            .headers()
            .get("access-control-allow-origin")
            .is_none()
    );
    let answer = preflight(&app, origin).await;
    assert!(
        answer
            .headers()
            .get("access-control-allow-origin")
            .is_none()
    );
    assert!(!answer.status().is_success());
    app.stop().await;

    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.api_token = Some(Secret::new("ops-api"));
        s.cors_origins = vec![origin.into(), "http://localhost:5173".into()];
    })
    .await;
    let answer = cross_origin_get(&app, origin).await;
    assert_eq!(answer.headers()["access-control-allow-origin"], origin);
    let exposed = answer.headers()["access-control-expose-headers"]
        .to_str()
        .unwrap();
    assert!(exposed.contains("etag"), "{exposed}");
    // A preflight carries no credentials and is answered before authorisation.
    let answer = preflight(&app, origin).await;
    assert!(answer.status().is_success(), "{}", answer.status());
    assert_eq!(answer.headers()["access-control-allow-origin"], origin);
    let methods = answer.headers()["access-control-allow-methods"]
        .to_str()
        .unwrap();
    assert!(methods.contains("PUT"), "{methods}");
    let allowed = answer.headers()["access-control-allow-headers"]
        .to_str()
        .unwrap();
    assert!(allowed.contains("if-match"), "{allowed}");

    let stranger = "https://evil.example.net";
    let answer = cross_origin_get(&app, stranger).await;
    assert!(
        answer
            .headers()
            .get("access-control-allow-origin")
            .is_none()
    );
    let answer = preflight(&app, stranger).await;
    assert!(
        answer
            .headers()
            .get("access-control-allow-origin")
            .is_none()
    );
    app.stop().await;
}

#[tokio::test]
async fn a_cors_origin_that_is_not_one_stops_the_start() {
    for bad in [
        "ops.example.com",
        "https://ops.example.com/",
        "https://*.example.com",
        "ftp://x",
    ] {
        let dir = tempfile::tempdir().unwrap();
        let mut settings = settings_in(dir.path());
        settings.cors_origins = vec![bad.into()];
        let error = Application::build(settings).await.err().expect("refused");
        let message = format!("{error:#}");
        assert!(
            message.contains("CBC_TRANSFER_CORS_ORIGINS") && message.contains(bad),
            "{message}"
        );
    }
}
