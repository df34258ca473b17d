//! What operators see: health and readiness, request ids, the metrics (by
//! route template, after a job and control queries), the access log of the
//! real binary, gzip for large answers, and CORS, against a real listener
//! on a real SQLite file with the scripted engine.

use std::io::Read;

use crate::support::binary;
use crate::support::*;
use cbc_transfer::service::{Application, Secret};
use reqwest::{Method, Response};
use serde_json::{Value, json};

#[tokio::test]
async fn health_readiness_and_request_ids() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let response = app.get("/healthz").await;
    assert_eq!(response.status(), 200);
    assert!(response.headers().contains_key("x-request-id"));
    assert_schema(&response.json().await.unwrap(), "Health");

    let response = app.get("/readyz").await;
    assert_eq!(response.status(), 200);
    assert_schema(&response.json().await.unwrap(), "Readiness");

    let response = send(
        app.request(Method::GET, "/healthz")
            .header("x-request-id", "trace-me-42"),
    )
    .await;
    assert_eq!(response.headers()["x-request-id"], "trace-me-42");

    // The contract, served as the binary was built with it.
    let response = app.get("/openapi.yaml").await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "application/yaml");
    let served: Value = serde_yaml::from_str(&response.text().await.unwrap()).unwrap();
    assert_eq!(&served, openapi());
    app.stop().await;
}

#[tokio::test]
async fn metrics_move_after_a_job_and_a_control_query() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let before = app.metrics().await;
    assert!(before.contains("cbc_build_info{version=\""), "{before}");
    let (_, controller_id) = app.certified_controller("measured").await;
    let response = app.control(&controller_id, &json!({"x": [0.0, 0.0]})).await;
    assert_eq!(response.status(), 200);
    app.control(&controller_id, &json!({"x": [9.0, 0.0]})).await;
    let after = app.metrics().await;
    assert_eq!(
        metric(&after, "cbc_control_requests_total{status=\"ok\"}"),
        1.0
    );
    assert_eq!(
        metric(&after, "cbc_control_requests_total{status=\"rejected\"}"),
        1.0
    );
    assert_eq!(
        metric(&after, "cbc_control_request_duration_seconds_count"),
        2.0
    );
    assert_eq!(metric(&after, "cbc_training_iterations_total"), 20.0);
    assert_eq!(
        metric(&after, "cbc_certification_cells_total{kind=\"relevant\"}"),
        40.0
    );
    assert_eq!(metric(&after, "cbc_jobs{status=\"certified\"}"), 1.0);
    assert_eq!(
        metric(&after, "cbc_jobs_finished_total{status=\"certified\"}"),
        1.0
    );
    assert_eq!(metric(&after, "cbc_queue_depth"), 0.0);
    assert_eq!(metric(&after, "cbc_workers_alive"), 1.0);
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
    let (job_id, _) = app.certified_controller("observed").await;
    for _ in 0..2 {
        assert_eq!(app.get(&format!("/v1/jobs/{job_id}")).await.status(), 200);
    }
    assert_eq!(app.get("/v1/jobs/no-such-job").await.status(), 404);
    assert_eq!(app.get("/no/such/route").await.status(), 404);
    let metrics = app.metrics().await;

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
        log: Some(log.clone()),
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
    let (job_id, controller) = app.certified_controller("compressed").await;
    let control = |states: Value, gzip: bool| {
        let path = format!("/v1/controllers/{controller}/control");
        let mut request = app.request(Method::POST, &path).json(&states);
        if gzip {
            request = request.header("accept-encoding", "gzip");
        }
        send(request)
    };
    let xs: Vec<Value> = (0..200).map(|i| json!([0.001 * i as f64, 0.0])).collect();
    let batch = json!({ "xs": xs });
    let plain = control(batch.clone(), false).await;
    assert!(plain.headers().get("content-encoding").is_none());
    let plain = plain.bytes().await.unwrap();
    assert!(plain.len() > 1024, "the answer is small: {}", plain.len());
    let zipped = control(batch, true).await;
    assert_eq!(zipped.headers()["content-encoding"], "gzip");
    let zipped = zipped.bytes().await.unwrap();
    assert!(zipped.len() < plain.len());
    assert_eq!(gunzip(&zipped), plain.to_vec());

    // Small answers and event streams go as they are.
    let single = control(json!({"x": [0.1, 0.0]}), true).await;
    assert_eq!(single.status(), 200);
    assert!(single.headers().get("content-encoding").is_none());
    let events = send(
        app.request(Method::GET, &format!("/v1/jobs/{job_id}/events"))
            .header("accept-encoding", "gzip"),
    )
    .await;
    assert_eq!(events.headers()["content-type"], "text/event-stream");
    assert!(events.headers().get("content-encoding").is_none());
    app.stop().await;
}

async fn preflight(app: &TestApp, origin: &str) -> Response {
    let request = app
        .request(Method::OPTIONS, "/v1/deployments/arm")
        .header("origin", origin)
        .header("access-control-request-method", "PUT")
        .header(
            "access-control-request-headers",
            "authorization, if-match, content-type",
        );
    send(request).await
}

async fn cross_origin_get(app: &TestApp, origin: &str) -> Response {
    let request = app
        .request(Method::GET, "/v1/deployments")
        .header("origin", origin)
        .bearer_auth("ops-api");
    send(request).await
}

/// The origin an answer allows, if any.
fn allowed_origin(answer: &Response) -> Option<&str> {
    let value = answer.headers().get("access-control-allow-origin")?;
    Some(value.to_str().unwrap())
}

#[tokio::test]
async fn cors_is_off_by_default_and_on_for_listed_origins_only() {
    let origin = "https://ops.example.com";
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| s.api_token = Some(Secret::new("ops-api"))).await;
    let answer = cross_origin_get(&app, origin).await;
    assert_eq!(answer.status(), 200);
    assert_eq!(allowed_origin(&answer), None);
    let answer = preflight(&app, origin).await;
    assert_eq!(allowed_origin(&answer), None);
    assert!(!answer.status().is_success());
    app.stop().await;

    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.api_token = Some(Secret::new("ops-api"));
        s.cors_origins = vec![origin.into(), "http://localhost:5173".into()];
    })
    .await;
    let answer = cross_origin_get(&app, origin).await;
    assert_eq!(allowed_origin(&answer), Some(origin));
    let exposed = answer.headers()["access-control-expose-headers"]
        .to_str()
        .unwrap();
    assert!(exposed.contains("etag"), "{exposed}");
    // A preflight carries no credentials and is answered before authorisation.
    let answer = preflight(&app, origin).await;
    assert!(answer.status().is_success(), "{}", answer.status());
    assert_eq!(allowed_origin(&answer), Some(origin));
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
    assert_eq!(allowed_origin(&answer), None);
    let answer = preflight(&app, stranger).await;
    assert_eq!(allowed_origin(&answer), None);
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
