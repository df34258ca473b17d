//! Jobs through the API, against a real listener and a real SQLite file with
//! the scripted engine (one test runs the real one): submission and its
//! refusals, outcomes, cancel, the queue's limit, paging, the event stream.

use std::collections::BTreeSet;
use std::time::Duration;

use crate::support::*;
use futures::StreamExt;
use reqwest::Method;
use serde_json::{Value, json};

#[tokio::test]
async fn outcomes_not_certified_and_failed() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (_, controller_id) = app
        .controller_of(&job_document("uncertified motor", 5, 5), "not_certified")
        .await;
    let certificate = app.certificate(&controller_id).await;
    assert_eq!(certificate["verdict"], "not_certified");
    // An uncertified controller answers, and says so, but cannot be deployed.
    let body: Value = app
        .control(&controller_id, &json!({"x": [0.0, 0.0]}))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(body["certified"], false);
    assert_eq!(body["verdict"], "not_certified");
    assert!(body.get("assumptions").is_none(), "{body}");
    assert_problem(app.deploy("bad", &controller_id).await, 409).await;
    // Accepting assumptions does not make an uncertified controller deployable.
    let response = app
        .deploy_accepting_assumptions("bad", &controller_id)
        .await;
    let problem = assert_problem(response, 409).await;
    assert!(problem.get("assumptions").is_none(), "{problem}");
    assert_problem(app.get("/v1/deployments/bad").await, 404).await;

    let job = app.run(&job_document("failing source", 5, 5)).await;
    assert_eq!(job["status"], "failed");
    assert!(
        job["error"]
            .as_str()
            .unwrap()
            .contains("source certificate"),
        "{job}"
    );
    assert!(job.get("controller_id").is_none());
    app.stop().await;
}

#[tokio::test]
async fn invalid_jobs_list_every_problem() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let mut doc = job_document("x", 5, 5);
    doc["eps"] = json!(-1.0);
    doc["barrier"]["eta"] = json!("big");
    doc["colour"] = json!("blue");
    let body = assert_problem(app.post_json("/v1/jobs", &doc).await, 422).await;
    let paths: BTreeSet<String> = body["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["path"].as_str().unwrap().to_string())
        .collect();
    assert!(paths.contains("/colour"), "{body}");
    assert!(paths.contains("/barrier/eta"), "{body}");

    let body = assert_problem(app.post_json("/v1/jobs", &json!({"name": 7})).await, 422).await;
    assert!(body["problems"].as_array().unwrap().len() >= 5, "{body}");

    let list = app.get_json("/v1/jobs").await;
    assert_eq!(list["items"], json!([]), "nothing invalid was queued");
    app.stop().await;
}

#[tokio::test]
async fn cancel_queued_and_running_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| scripted(s, Duration::from_millis(20))).await;
    // A long job occupies the single worker; the second one waits.
    let running = app.submit(&job_document("long", 100_000, 10)).await;
    let queued = app.submit(&job_document("waiting", 100_000, 10)).await;
    app.wait_for(&running, |s| s == "running").await;

    let response = app.cancel(&queued).await;
    assert_eq!(response.status(), 202);
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "Job");
    assert_eq!(body["status"], "cancelled");

    let response = app.cancel(&running).await;
    assert_eq!(response.status(), 202);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["cancel_requested"], true);
    let job = app.wait(&running).await;
    assert_eq!(job["status"], "cancelled");
    assert!(job["progress"]["iteration"].as_u64().unwrap() < 100_000);
    app.stop().await;
}

#[tokio::test]
async fn a_full_queue_refuses_with_503() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.workers = 0;
        s.max_queued_jobs = 2;
    })
    .await;
    app.submit(&job_document("a", 5, 5)).await;
    app.submit(&job_document("b", 5, 5)).await;
    let response = app.post_json("/v1/jobs", &job_document("c", 5, 5)).await;
    assert_eq!(response.headers()["retry-after"], "5");
    assert_problem(response, 503).await;
    app.stop().await;
}

#[tokio::test]
async fn paging_through_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| s.workers = 0).await;
    let mut ids = Vec::new();
    for i in 0..5 {
        ids.push(app.submit(&job_document(&format!("job {i}"), 5, 5)).await);
    }
    let mut seen = Vec::new();
    let mut cursor: Option<String> = None;
    let mut pages = 0;
    loop {
        let path = match &cursor {
            Some(c) => format!("/v1/jobs?limit=2&cursor={c}"),
            None => "/v1/jobs?limit=2".to_string(),
        };
        let page = app.get_json(&path).await;
        assert_schema(&page, "JobList");
        pages += 1;
        seen.extend(
            page["items"]
                .as_array()
                .unwrap()
                .iter()
                .map(|j| j["id"].as_str().unwrap().to_string()),
        );
        match page.get("next_cursor").and_then(Value::as_str) {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(pages, 3);
    ids.reverse();
    assert_eq!(seen, ids, "newest first, each once");
    let queued = app.get_json("/v1/jobs?status=queued&limit=100").await;
    assert_eq!(queued["items"].as_array().unwrap().len(), 5);
    let none = app.get_json("/v1/jobs?status=certified").await;
    assert_eq!(none["items"], json!([]));
    app.stop().await;
}

#[tokio::test]
async fn events_stream_until_the_job_ends() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| scripted(s, Duration::from_millis(5))).await;
    let id = app.submit(&job_document("streamed", 200, 50)).await;
    assert_problem(app.get("/v1/jobs/nope/events").await, 404).await;
    let response = app.get(&format!("/v1/jobs/{id}/events")).await;
    assert_eq!(response.status(), 200);
    assert!(
        response.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let mut text = String::new();
    let mut body = response.bytes_stream();
    // The stream ends by itself after the `end` event.
    while let Some(chunk) = body.next().await {
        text.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
    }
    let events: Vec<(&str, Value)> = text
        .split("\n\n")
        .filter_map(|block| {
            let event = block.lines().find_map(|l| l.strip_prefix("event: "))?;
            let data = block.lines().find_map(|l| l.strip_prefix("data: "))?;
            Some((event, serde_json::from_str(data).unwrap()))
        })
        .collect();
    let (last, data) = events.last().expect("at least one event");
    assert_eq!(*last, "end");
    assert_eq!(data["status"], "certified");
    for (_, data) in &events {
        assert_schema(data, "Job");
    }
    app.stop().await;
}

/// Documents that used to be accepted and then took the machine down (RSS
/// of 4–8 GiB, no answer to cancel) or never ended by themselves.
#[tokio::test]
async fn jobs_beyond_the_resource_limits_are_refused_up_front() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let with = |edit: &dyn Fn(&mut Value)| {
        let mut doc = example("dc-motor");
        edit(&mut doc);
        doc
    };
    let cases: Vec<(Value, Vec<(&str, &str)>)> = vec![
        (
            with(&|d| d["network"] = json!({"hidden": [4096, 4096, 4096, 4096]})),
            vec![
                ("/network/hidden", "max_job_memory"),
                ("/network/hidden", "max_step_work"),
            ],
        ),
        (
            with(&|d| d["training"] = json!({"batch_size": 1_048_576})),
            vec![("/training/batch_size", "max_step_work")],
        ),
        (
            with(&|d| d["network"] = json!({"hidden": vec![4096; 16]})),
            vec![("/network/hidden", "max_job_memory")],
        ),
        (
            with(&|d| d["network"] = json!({"hidden": vec![1; 200_000]})),
            vec![("/network/hidden", "1..=64 hidden layers")],
        ),
        (
            with(&|d| d["training"] = json!({"max_iterations": u64::MAX, "time_limit_s": 1e308})),
            vec![
                ("/training/max_iterations", "max_iterations of 10000000"),
                ("/training/time_limit_s", "max_time_limit_s of 86400"),
            ],
        ),
    ];
    for (doc, expected) in cases {
        let body = assert_problem(app.post_json("/v1/jobs", &doc).await, 422).await;
        for (path, words) in expected {
            assert!(
                body["problems"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|p| p["path"] == path && p["message"].as_str().unwrap().contains(words)),
                "{path} {words:?}: {body}"
            );
        }
    }
    let list = app.get_json("/v1/jobs").await;
    assert_eq!(list["items"], json!([]));
    app.stop().await;
}

/// The heaviest network the default limits allow, on the real engine: it is
/// accepted, `/healthz` answers at once while it trains, and a cancel ends
/// it promptly (a training step is bounded by `max_step_work`, and a
/// cancelled run's checkpoint is not written).
#[tokio::test]
async fn the_heaviest_allowed_job_answers_health_and_cancel_promptly() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), real_engine).await;
    let mut doc = example("dc-motor");
    doc["network"] = json!({"hidden": [1200, 1200]});
    // From the random start: the warm start would certify before training.
    doc["training"] =
        json!({"max_iterations": 100_000, "check_every": 100_000, "warm_start": "none"});
    let id = app.submit(&doc).await;
    app.wait_for(&id, |s| s == "running").await;
    // Past the network's initialisation, into the training steps.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let mut latencies = Vec::new();
    for _ in 0..20 {
        let asked = std::time::Instant::now();
        assert_eq!(app.get("/healthz").await.status(), 200);
        latencies.push(asked.elapsed());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    latencies.sort();
    assert!(latencies[10] < Duration::from_millis(10), "{latencies:?}");

    let asked = std::time::Instant::now();
    assert_eq!(app.cancel(&id).await.status(), 202);
    let job = app.wait(&id).await;
    let waited = asked.elapsed();
    assert_eq!(job["status"], "cancelled", "{job}");
    // About a second of work at most; the rest is slack for a shared machine.
    assert!(waited < Duration::from_secs(3), "cancel took {waited:?}");
    app.stop().await;
}

/// Where schemathesis found the server and openapi.yaml disagreeing, and
/// the smaller holes: a duplicate key (serde_json keeps the last), a name
/// of any length, `null` read as "absent".
#[tokio::test]
async fn requests_are_read_as_the_spec_says() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (_, controller_id) = app.certified_controller("motor").await;

    let page = app.get_json("/v1/jobs?cursor=").await;
    assert_schema(&page, "JobList");
    assert_eq!(page["items"].as_array().unwrap().len(), 1);

    for body in [
        json!({"x": [0.0, 0.0], "xs": null}),
        json!({"x": null, "xs": [[0.0, 0.0]]}),
        json!({"x": null}),
    ] {
        assert_problem(app.control(&controller_id, &body).await, 422).await;
    }

    let text = serde_json::to_string(&job_document("first", 5, 5)).unwrap();
    let doubled = text.replacen('{', r#"{"eps": 1e-9, "#, 1);
    let response = send(
        app.request(Method::POST, "/v1/jobs")
            .header("content-type", "application/json")
            .body(doubled),
    )
    .await;
    let body = assert_problem(response, 422).await;
    assert_eq!(body["problems"][0]["path"], "/eps", "{body}");
    assert!(
        body["problems"][0]["message"]
            .as_str()
            .unwrap()
            .contains("duplicate key `eps`"),
        "{body}"
    );

    let long = "n".repeat(201);
    let body = assert_problem(
        app.post_json("/v1/jobs", &job_document(&long, 5, 5)).await,
        422,
    )
    .await;
    assert_eq!(body["problems"][0]["path"], "/name", "{body}");
    app.submit(&job_document(&"n".repeat(200), 5, 5)).await;
    app.stop().await;
}
