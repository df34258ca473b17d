//! Checks before queueing, deleting, retention, the controller cache and
//! idempotent submission, against a real listener and a real SQLite file.
//! Checks run the real engine (a few seconds, for the pendulum's fine source
//! grid); the jobs run the scripted engine, except one that must fail its
//! real source check (a few milliseconds).

use std::time::Duration;

use crate::support::*;
use cbc_transfer::service::Settings;
use reqwest::{Method, Response};
use serde_json::{Value, json};

/// Deploy, which must succeed.
async fn deploy(app: &TestApp, name: &str, controller_id: &str) {
    let response = app.deploy(name, controller_id).await;
    assert!(response.status().is_success(), "{}", response.status());
}

/// The paths of a 422's problems.
async fn problem_paths(response: Response) -> Vec<String> {
    let problem = assert_problem(response, 422).await;
    problem["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["path"].as_str().unwrap().to_string())
        .collect()
}

fn invalid_example(name: &str) -> Value {
    example(&format!("invalid/{name}"))
}

#[tokio::test]
async fn checks_refuse_the_invalid_examples_with_their_paths_and_queue_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    for (name, expected) in [
        ("declared-lipschitz-too-small", "/source/lipschitz/x"),
        ("pendulum-decrease", "/barrier/condition"),
        ("drone-paper-eta", "/unsafe_set"),
        ("malformed-expression", "/target/dynamics/expressions/1"),
    ] {
        let response = app.post_json("/v1/checks", &invalid_example(name)).await;
        let paths = problem_paths(response).await;
        assert!(paths.iter().any(|p| p == expected), "{name}: {paths:?}");
    }
    let jobs = app.get_json("/v1/jobs").await;
    assert_eq!(jobs["items"], json!([]), "a check queued a job");
    app.stop().await;
}

/// The one test that runs the pendulum's fine source grid (~5 s on 2 cores).
#[tokio::test]
async fn a_check_reports_constants_with_provenance_and_the_source_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| s.request_timeout = Duration::from_secs(300)).await;
    let response = app.post_json("/v1/checks", &example("pendulum")).await;
    assert_eq!(response.status(), 200);
    let report: Value = response.json().await.unwrap();
    assert_schema(&report, "CheckReport");
    assert_eq!(report["source"]["passed"], true);
    assert!(
        report["source"]["condition"]["method"]
            .as_str()
            .unwrap()
            .contains("sound grid")
    );
    assert!(
        report["source"]["condition"]["verified_eta"]
            .as_f64()
            .unwrap()
            >= 0.0132
    );
    assert_eq!(report["constants"]["L_k"]["provenance"], "exact");
    assert_eq!(report["constants"]["L_x"]["provenance"], "derived");
    assert_eq!(
        report["dimensions"],
        json!({"state": 2, "source_input": 1, "target_input": 1})
    );
    app.stop().await;
}

#[tokio::test]
async fn a_job_that_fails_its_source_check_carries_located_problems() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), real_engine).await;
    // Accepted at once: the source check is the worker's.
    let job = app.run(&invalid_example("drone-paper-eta")).await;
    assert_eq!(job["status"], "failed", "{job}");
    let paths: Vec<&str> = job["problems"]
        .as_array()
        .unwrap_or_else(|| panic!("no problems in {job}"))
        .iter()
        .map(|p| p["path"].as_str().unwrap())
        .collect();
    assert!(paths.contains(&"/unsafe_set"), "{job}");
    assert!(
        job["error"].as_str().unwrap().contains("/unsafe_set"),
        "{job}"
    );
    // Stored, so listed and read back alike.
    let list = app.get_json("/v1/jobs").await;
    assert_eq!(list["items"][0]["problems"], job["problems"]);
    app.stop().await;
}

#[tokio::test]
async fn deleting_refuses_what_a_deployment_names_and_takes_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (deployed_job, deployed) = app.certified_controller("deployed motor").await;
    let (other_job, other) = app.certified_controller("other motor").await;
    deploy(&app, "prod", &deployed).await;

    let refused = assert_problem(
        app.delete(&format!("/v1/controllers/{deployed}")).await,
        409,
    )
    .await;
    assert!(
        refused["detail"].as_str().unwrap().contains("prod"),
        "{refused}"
    );
    assert_problem(app.delete(&format!("/v1/jobs/{deployed_job}")).await, 409).await;
    assert_eq!(
        app.job(&deployed_job).await["controller_id"],
        json!(deployed)
    );

    // Queried once, so cached: the delete must drop it from the cache too.
    let state = json!({"x": [0.1, 0.0]});
    assert_eq!(app.control(&other, &state).await.status(), 200);
    let response = app.delete(&format!("/v1/controllers/{other}")).await;
    assert_eq!(response.status(), 204);
    assert_problem(app.get(&format!("/v1/controllers/{other}")).await, 404).await;
    assert_problem(app.control(&other, &state).await, 404).await;
    assert!(app.job(&other_job).await.get("controller_id").is_none());
    assert_eq!(
        app.delete(&format!("/v1/jobs/{other_job}")).await.status(),
        204
    );
    assert_problem(app.get(&format!("/v1/jobs/{other_job}")).await, 404).await;
    assert_problem(app.delete(&format!("/v1/jobs/{other_job}")).await, 404).await;

    // Once the name points elsewhere, the first job goes with its controller.
    let (_, replacement) = app.certified_controller("replacement motor").await;
    deploy(&app, "prod", &replacement).await;
    assert_eq!(
        app.delete(&format!("/v1/jobs/{deployed_job}"))
            .await
            .status(),
        204
    );
    assert_problem(app.get(&format!("/v1/controllers/{deployed}")).await, 404).await;
    let body = app.served("prod", &[0.1, 0.0]).await;
    assert_eq!(body["controller_id"], json!(replacement));
    app.stop().await;
}

#[tokio::test]
async fn deleting_a_running_or_queued_job_cancels_it_and_stores_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    // 2 ms × 100 000 steps: runs until it is stopped.
    let running = app
        .submit(&job_document("long motor", 100_000, 1_000))
        .await;
    app.wait_for(&running, |s| s == "running").await;
    let queued = app.submit(&job_document("waiting motor", 20, 10)).await;
    assert_eq!(app.job(&queued).await["status"], "queued");
    for id in [&queued, &running] {
        assert_eq!(app.delete(&format!("/v1/jobs/{id}")).await.status(), 204);
        assert_problem(app.get(&format!("/v1/jobs/{id}")).await, 404).await;
    }
    // The worker is free again: the long run stopped instead of finishing.
    let (next, _) = app.certified_controller("next motor").await;
    let controllers = app.get_json("/v1/controllers").await;
    let owners: Vec<&Value> = controllers["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| &c["job_id"])
        .collect();
    assert_eq!(owners, vec![&json!(next)]);
    app.stop().await;
}

#[tokio::test]
async fn retention_deletes_ended_jobs_that_are_not_deployed() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (kept_job, kept) = app.certified_controller("deployed motor").await;
    let (gone_job, gone) = app.certified_controller("old motor").await;
    let failed = app.submit(&job_document("failing motor", 5, 5)).await;
    app.wait(&failed).await;
    deploy(&app, "prod", &kept).await;
    app.stop().await;

    // The same database with a short retention; one long job keeps running.
    let app = spawn_app_in(dir.path(), |s| s.retention = Some(Duration::from_secs(1))).await;
    let running = app
        .submit(&job_document("long motor", 100_000, 1_000))
        .await;
    for id in [&gone_job, &failed] {
        wait_until_gone(&app, &format!("/v1/jobs/{id}")).await;
    }
    assert_problem(app.get(&format!("/v1/controllers/{gone}")).await, 404).await;
    assert_eq!(app.job(&kept_job).await["controller_id"], json!(kept));
    assert_eq!(app.job(&running).await["status"], "running");
    let body = app.served("prod", &[0.1, 0.0]).await;
    assert_eq!(body["controller_id"], json!(kept));
    app.stop().await;
}

/// An undeploy lets the retention have the controller the name held (as
/// ARCHITECTURE.md says: an undeployed row no longer holds it), while the
/// name keeps its history; a controller still deployed elsewhere stays.
#[tokio::test]
async fn retention_collects_a_controller_once_its_deployment_is_undeployed() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (freed_job, freed) = app.certified_controller("retired motor").await;
    let (held_job, held) = app.certified_controller("serving motor").await;
    deploy(&app, "line-1", &freed).await;
    deploy(&app, "line-2", &held).await;
    let undeployed = app
        .client
        .delete(app.url("/v1/deployments/line-1"))
        .header("if-match", "\"1\"")
        .send()
        .await
        .unwrap();
    assert_eq!(undeployed.status(), 200);
    app.stop().await;

    let app = spawn_app_in(dir.path(), |s| s.retention = Some(Duration::from_secs(1))).await;
    wait_until_gone(&app, &format!("/v1/jobs/{freed_job}")).await;
    assert_problem(app.get(&format!("/v1/controllers/{freed}")).await, 404).await;
    assert_eq!(app.job(&held_job).await["controller_id"], json!(held));
    assert_eq!(
        app.served("line-2", &[0.1, 0.0]).await["controller_id"],
        json!(held)
    );
    let history: Value = app
        .get("/v1/deployments/line-1/history")
        .await
        .json()
        .await
        .unwrap();
    let actions: Vec<&Value> = history["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| &c["action"])
        .collect();
    assert_eq!(actions, [&json!("undeploy"), &json!("deploy")], "{history}");
    app.stop().await;
}

/// Poll until `path` answers 404 (a generous bound, not a timing assertion).
async fn wait_until_gone(app: &TestApp, path: &str) {
    for _ in 0..600 {
        if app.get(path).await.status() == 404 {
            return;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("{path} was not swept");
}

#[tokio::test]
async fn controllers_evicted_from_a_small_cache_still_answer() {
    let dir = tempfile::tempdir().unwrap();
    let capacity = std::num::NonZeroUsize::new(1).unwrap();
    let app = spawn_app_in(dir.path(), |s| s.controller_cache = capacity).await;
    let (_, first) = app.certified_controller("first motor").await;
    let (_, second) = app.certified_controller("second motor").await;
    deploy(&app, "prod", &first).await;
    // Each query evicts the other controller; every answer is still its own.
    for id in [&first, &second, &first, &second] {
        let body: Value = app
            .control(id, &json!({"x": [0.25, 0.0]}))
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(
            (&body["controller_id"], &body["u"]),
            (&json!(id), &json!([0.25]))
        );
        let deployed = app.served("prod", &[0.25, 0.0]).await;
        assert_eq!(deployed["controller_id"], json!(first));
    }
    app.stop().await;
}

#[tokio::test]
async fn controllers_filter_by_creation_time() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (_, first) = app.certified_controller("first motor").await;
    tokio::time::sleep(Duration::from_millis(5)).await;
    let (_, second) = app.certified_controller("second motor").await;
    let created = app.controller(&second).await;
    let at = created["created_at"].as_str().unwrap();
    let ids = |page: Value| -> Vec<String> {
        page["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["id"].as_str().unwrap().to_string())
            .collect()
    };
    let page = |query: String| {
        let app = &app;
        async move {
            let response = app.get(&format!("/v1/controllers?{query}")).await;
            assert_eq!(response.status(), 200);
            let body: Value = response.json().await.unwrap();
            assert_schema(&body, "ControllerList");
            body
        }
    };
    assert_eq!(
        ids(page(format!("created_after={at}")).await),
        vec![second.clone()]
    );
    assert_eq!(
        ids(page(format!("created_before={at}")).await),
        vec![first.clone()]
    );
    // The same instant with an offset (`+` encoded, as a client must).
    let shifted = shift_to_plus_one(at);
    assert_eq!(
        ids(page(format!("created_after={}", shifted.replace('+', "%2B"))).await),
        vec![second]
    );
    let response = app.get("/v1/controllers?created_after=yesterday").await;
    let problem = assert_problem(response, 400).await;
    assert!(
        problem["detail"]
            .as_str()
            .unwrap()
            .contains("created_after"),
        "{problem}"
    );
    app.stop().await;
}

/// `2026-12-16T09:30:00.123Z` as `2026-12-16T10:30:00.123+01:00` (the
/// tests do not run near midnight often enough to need the date to roll).
fn shift_to_plus_one(at: &str) -> String {
    let hour: u32 = at[11..13].parse().unwrap();
    if hour == 23 {
        return at.to_string();
    }
    format!(
        "{}{:02}{}+01:00",
        &at[..11],
        hour + 1,
        &at[13..at.len() - 1]
    )
}

async fn submit_with_key(app: &TestApp, key: &str, doc: &Value) -> Response {
    submit_text(app, key, doc.to_string()).await
}

async fn submit_text(app: &TestApp, key: &str, body: String) -> Response {
    let request = app
        .request(Method::POST, "/v1/jobs")
        .header("Idempotency-Key", key)
        .header("content-type", "application/json")
        .body(body);
    send(request).await
}

/// The id and Location of a 202.
async fn accepted(response: Response) -> (String, String) {
    assert_eq!(response.status(), 202);
    let location = response.headers()["location"].to_str().unwrap().to_string();
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "JobAccepted");
    (body["id"].as_str().unwrap().to_string(), location)
}

#[tokio::test]
async fn a_retried_submission_returns_the_first_job() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let doc = job_document("keyed motor", 20, 10);
    let first = accepted(submit_with_key(&app, "key-1", &doc).await).await;
    // The same JSON value, written differently, is the same body.
    let pretty = serde_json::to_string_pretty(&doc).unwrap();
    let again = accepted(submit_text(&app, "key-1", pretty).await).await;
    assert_eq!(again, first);
    // Concurrent first submissions of a new key make one job.
    let (a, b) = tokio::join!(
        submit_with_key(&app, "key-2", &doc),
        submit_with_key(&app, "key-2", &doc)
    );
    assert_eq!(accepted(a).await, accepted(b).await);
    let jobs = app.get_json("/v1/jobs").await;
    assert_eq!(jobs["items"].as_array().unwrap().len(), 2, "{jobs}");

    let other = job_document("another motor", 20, 10);
    let response = submit_with_key(&app, "key-1", &other).await;
    let problem = assert_problem(response, 422).await;
    assert_eq!(
        problem["type"],
        "urn:cbc-transfer:problem:idempotency-key-reused"
    );
    assert!(
        problem["detail"]
            .as_str()
            .unwrap()
            .contains("Idempotency-Key"),
        "{problem}"
    );
    assert_problem(submit_with_key(&app, &"k".repeat(256), &doc).await, 400).await;

    // A retry after the job ended answers its status now.
    app.wait(&first.0).await;
    let response = submit_with_key(&app, "key-1", &doc).await;
    assert_eq!(response.status(), 202);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["status"], "certified");
    app.stop().await;
}

#[tokio::test]
async fn idempotency_keys_expire() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.idempotency_ttl = Duration::from_millis(500)
    })
    .await;
    let doc = job_document("keyed motor", 5, 5);
    let (first, _) = accepted(submit_with_key(&app, "key", &doc).await).await;
    tokio::time::sleep(Duration::from_millis(800)).await;
    // Expired: the key is free for another body, and makes a new job.
    let other = job_document("another motor", 5, 5);
    let (second, _) = accepted(submit_with_key(&app, "key", &other).await).await;
    assert_ne!(second, first);
    app.stop().await;
}

/// Every new statement once on Postgres (the same SQL text as on SQLite):
/// the time filter, both deletes and their 409s, idempotency keys, the
/// retention sweep. Skipped where PostgreSQL is not installed.
#[tokio::test]
async fn the_lifecycle_runs_on_postgres_too() {
    let Some(cluster) = crate::support::postgres::Cluster::start() else {
        return;
    };
    let url = cluster.create_database("lifecycle").await;
    let dir = tempfile::tempdir().unwrap();
    let on_postgres = |s: &mut Settings| s.database = url.parse().unwrap();
    let app = spawn_app_in(dir.path(), on_postgres).await;
    let (kept_job, kept) = app.certified_controller("deployed motor").await;
    let (gone_job, gone) = app.certified_controller("other motor").await;
    deploy(&app, "prod", &kept).await;
    assert_problem(app.delete(&format!("/v1/controllers/{kept}")).await, 409).await;
    assert_problem(app.delete(&format!("/v1/jobs/{kept_job}")).await, 409).await;
    let created = app.controller(&gone).await;
    let after = app
        .get_json(&format!(
            "/v1/controllers?created_after={}",
            created["created_at"].as_str().unwrap()
        ))
        .await;
    assert_eq!(after["items"][0]["id"], json!(gone));
    assert_eq!(after["items"].as_array().unwrap().len(), 1);
    assert_eq!(
        app.delete(&format!("/v1/controllers/{gone}"))
            .await
            .status(),
        204
    );
    assert_eq!(
        app.delete(&format!("/v1/jobs/{gone_job}")).await.status(),
        204
    );

    let doc = job_document("keyed motor", 5, 5);
    let first = accepted(submit_with_key(&app, "pg-key", &doc).await).await;
    assert_eq!(
        accepted(submit_with_key(&app, "pg-key", &doc).await).await,
        first
    );
    let other = job_document("failing motor", 5, 5);
    assert_problem(submit_with_key(&app, "pg-key", &other).await, 422).await;
    let failed = app.submit(&other).await;
    app.wait(&failed).await;
    app.wait(&first.0).await;
    app.stop().await;

    let app = spawn_app_in(dir.path(), |s| {
        on_postgres(s);
        s.retention = Some(Duration::from_secs(1));
    })
    .await;
    for id in [&failed, &first.0] {
        wait_until_gone(&app, &format!("/v1/jobs/{id}")).await;
    }
    assert_eq!(app.job(&kept_job).await["controller_id"], json!(kept));
    app.stop().await;
}

/// The race of two first submissions with one key, made deterministic at
/// the store: a live key is never taken over (the second insert stores
/// nothing, not even its job); an expired one is.
#[tokio::test]
async fn a_live_key_is_never_taken_over_by_a_second_insert() {
    use cbc_transfer::service::store::{Database, IdempotencyKey, Inserted, NewJob, ms_ago};
    let dir = tempfile::tempdir().unwrap();
    let db = Database::open(&dir.path().join("cbc.db").into())
        .await
        .unwrap();
    let spec = json!({});
    let job = |id: &'static str| NewJob {
        id,
        name: id,
        spec: &spec,
        job_sha256: "aa",
        max_iterations: 5,
        eta: 0.1,
    };
    let live = |since: i64| IdempotencyKey {
        key: "key",
        request_sha256: "bb",
        live_since_ms: since,
    };
    let hour_ago = ms_ago(Duration::from_secs(3600));
    let first = db
        .insert_job(&job("first"), 10, Some(&live(hour_ago)))
        .await;
    assert_eq!(first.unwrap(), Inserted::Queued);
    let second = db
        .insert_job(&job("second"), 10, Some(&live(hour_ago)))
        .await;
    assert_eq!(second.unwrap(), Inserted::KeyTaken);
    assert!(
        db.job("second").await.unwrap().is_none(),
        "the refused job was stored"
    );
    let record = db.idempotency_key("key", hour_ago).await.unwrap().unwrap();
    assert_eq!(record.job_id, "first");
    // Live only since a moment from now: the first row has expired.
    let future = ms_ago(Duration::ZERO) + 60_000;
    let third = db.insert_job(&job("third"), 10, Some(&live(future))).await;
    assert_eq!(third.unwrap(), Inserted::Queued);
    let record = db.idempotency_key("key", hour_ago).await.unwrap().unwrap();
    assert_eq!(record.job_id, "third");
    db.close().await;
}
