//! The HTTP API against a real listener and a real SQLite file, with the
//! scripted engine (these tests do not depend on the real pipeline).

use std::collections::BTreeSet;
use std::time::Duration;

use crate::support::*;
use cbc_transfer::service::http::routes::ROUTES;
use cbc_transfer::service::{Secret, Settings};
use futures::StreamExt;
use serde_json::{Value, json};

async fn certified_controller(app: &TestApp, name: &str) -> (String, String) {
    let id = app.submit(&job_document(name, 20, 10)).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "certified", "{job}");
    (id, job["controller_id"].as_str().unwrap().to_string())
}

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

    let response = app
        .client
        .get(app.url("/healthz"))
        .header("x-request-id", "trace-me-42")
        .send()
        .await
        .unwrap();
    assert_eq!(response.headers()["x-request-id"], "trace-me-42");
    app.stop().await;
}

#[tokio::test]
async fn whole_flow_with_scripted_engine() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (job_id, controller_id) = certified_controller(&app, "motor").await;

    let job = app.job(&job_id).await;
    assert_eq!(job["progress"]["iteration"], 20);
    assert_eq!(job["attempts"], 1);

    let response = app.get(&format!("/v1/controllers/{controller_id}")).await;
    assert_eq!(response.status(), 200);
    let controller: Value = response.json().await.unwrap();
    assert_schema(&controller, "Controller");
    assert_eq!(controller["certified"], true);
    assert_eq!(controller["job_id"], job_id.as_str());

    let certificate: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&certificate, "Certificate");
    assert_eq!(certificate["verdict"], "certified");

    let weights: Value = app
        .get(&format!("/v1/controllers/{controller_id}/weights"))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&weights, "Weights");

    // u = clamp(x1 + x2, [-1, 1]).
    let control = format!("/v1/controllers/{controller_id}/control");
    let response = app.post_json(&control, &json!({"x": [0.1, -0.05]})).await;
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "ControlResponse");
    assert!((body["u"][0].as_f64().unwrap() - 0.05).abs() < 1e-12);
    assert_eq!(body["certified"], true);
    assert_eq!(body["verdict"], "certified");
    assert!(body.get("assumptions").is_none(), "{body}");

    let response = app
        .post_json(
            &control,
            &json!({"xs": [[0.1, 0.0], [0.7, 0.1], [-0.7, -0.1]]}),
        )
        .await;
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(
        body["us"],
        json!([[0.1], [0.7999999999999999], [-0.7999999999999999]])
    );

    // A large batch goes to the blocking pool; same answers.
    let xs: Vec<Value> = (0..500).map(|i| json!([0.001 * i as f64, 0.0])).collect();
    let body: Value = app
        .post_json(&control, &json!({ "xs": xs }))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(body["us"].as_array().unwrap().len(), 500);

    // Deploy, control through the name.
    let response = app
        .put_json(
            "/v1/deployments/motor-1",
            &json!({"controller_id": controller_id}),
        )
        .await;
    assert_eq!(response.status(), 201);
    let deployment: Value = response.json().await.unwrap();
    assert_schema(&deployment, "Deployment");
    assert_eq!(deployment["revision"], 1);

    let body: Value = app
        .post_json(
            "/v1/deployments/motor-1/control",
            &json!({"x": [0.2, 0.05]}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(body["controller_id"], controller_id.as_str());

    // Swap to a second controller: the name follows at once.
    let (_, second) = certified_controller(&app, "motor v2").await;
    let response = app
        .put_json("/v1/deployments/motor-1", &json!({"controller_id": second}))
        .await;
    assert_eq!(response.status(), 200);
    let deployment: Value = response.json().await.unwrap();
    assert_eq!(deployment["revision"], 2);
    let body: Value = app
        .post_json(
            "/v1/deployments/motor-1/control",
            &json!({"x": [0.2, 0.05]}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(body["controller_id"], second.as_str());

    let list: Value = app.get("/v1/deployments").await.json().await.unwrap();
    assert_schema(&list, "DeploymentList");
    assert_eq!(list["items"].as_array().unwrap().len(), 1);
    let one: Value = app
        .get("/v1/deployments/motor-1")
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&one, "Deployment");
    app.stop().await;
}

#[tokio::test]
async fn controller_documents_are_immutable_and_exported() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (_, id) = certified_controller(&app, "exported").await;
    let base = format!("/v1/controllers/{id}");
    let certificate: Value = app
        .get(&format!("{base}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    let sha = certificate["controller_sha256"].as_str().unwrap();
    // The stable entry point firmware links against, whatever the controller.
    let symbol = "cbc_control";

    let mut etags = BTreeSet::new();
    for path in [
        "/weights",
        "/certificate",
        "/export?format=c",
        "/export?format=onnx",
    ] {
        let url = app.url(&format!("{base}{path}"));
        let response = app.client.get(&url).send().await.unwrap();
        assert_eq!(response.status(), 200, "{path}");
        let headers = response.headers().clone();
        assert_eq!(
            headers["cache-control"], "max-age=31536000, immutable",
            "{path}"
        );
        let etag = headers["etag"].to_str().unwrap().to_string();
        let body = response.bytes().await.unwrap();
        let digest = {
            use sha2::Digest;
            hex::encode(sha2::Sha256::digest(&body))
        };
        assert_eq!(etag, format!("\"{digest}\""), "{path}");
        etags.insert(etag.clone());
        // A client that has the document gets 304 without it.
        let again = app
            .client
            .get(&url)
            .header("if-none-match", format!("\"other\", {etag}"))
            .send()
            .await
            .unwrap();
        assert_eq!(again.status(), 304, "{path}");
        assert_eq!(again.headers()["etag"], etag.as_str());
        assert!(again.bytes().await.unwrap().is_empty());
        let stale = app
            .client
            .get(&url)
            .header("if-none-match", "\"other\"")
            .send()
            .await
            .unwrap();
        assert_eq!(stale.status(), 200, "{path}");

        match path {
            // The canonical text the certificate pins.
            "/weights" => assert_eq!(etag, format!("\"{sha}\"")),
            "/export?format=c" => {
                assert_eq!(headers["content-type"], "text/x-c; charset=utf-8");
                assert_eq!(
                    headers["content-disposition"],
                    format!("attachment; filename=\"{symbol}.c\"").as_str()
                );
                let text = String::from_utf8(body.to_vec()).unwrap();
                assert!(
                    text.contains(&format!(
                        "\nint {symbol}(const double x[CBC_CONTROL_X_DIM], double u[CBC_CONTROL_U_DIM])\n{{"
                    )),
                    "{text}"
                );
                assert!(text.contains(sha), "the file names its controller");
            }
            "/export?format=onnx" => {
                assert_eq!(headers["content-type"], "application/octet-stream");
                assert_eq!(
                    headers["content-disposition"],
                    format!("attachment; filename=\"{symbol}.onnx\"").as_str()
                );
            }
            _ => {}
        }
    }
    assert_eq!(etags.len(), 4, "four different documents");

    assert_problem(app.get(&format!("{base}/export")).await, 400).await;
    assert_problem(app.get(&format!("{base}/export?format=pdf")).await, 400).await;
    assert_problem(
        app.get(&format!("{base}/export?format=c&colour=blue"))
            .await,
        400,
    )
    .await;
    assert_problem(app.get("/v1/controllers/nope/export?format=c").await, 404).await;
    assert_problem(app.get("/v1/controllers/nope/weights").await, 404).await;
    app.stop().await;
}

#[tokio::test]
async fn a_jobs_history_outlives_it_and_an_old_certificate_has_no_map() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (job_id, controller_id) = certified_controller(&app, "motor").await;
    let response = app.get(&format!("/v1/jobs/{job_id}/history")).await;
    assert_eq!(response.status(), 200);
    let history: Value = response.json().await.unwrap();
    assert_schema(&history, "JobHistory");
    // The scripted certificate's history: one check at the last iteration.
    assert_eq!(history["points"][0]["iteration"], 20, "{history}");
    assert_eq!(history["job_id"], job_id.as_str());

    // The scripted engine keeps no map, as certificates of 0.3.0 did not.
    let response = app
        .get(&format!("/v1/controllers/{controller_id}/map"))
        .await;
    assert_problem(response, 404).await;
    let response = app.get("/v1/jobs/no-such-job/history").await;
    assert_problem(response, 404).await;
    app.stop().await;
}

#[tokio::test]
async fn listing_controllers_and_reading_job_documents() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    // One at a time, so that the controllers are made in this order.
    let mut jobs = Vec::new();
    for name in ["first", "second uncertified", "third"] {
        let id = app.submit(&job_document(name, 5, 5)).await;
        let job = app.wait_for(&id, is_terminal).await;
        jobs.push((id, job["controller_id"].as_str().unwrap().to_string()));
    }
    let ids = |page: &Value| -> Vec<String> {
        assert_schema(page, "ControllerList");
        page["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["id"].as_str().unwrap().to_string())
            .collect()
    };
    let page: Value = app
        .get("/v1/controllers?limit=2")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(ids(&page), [jobs[2].1.clone(), jobs[1].1.clone()]);
    let cursor = page["next_cursor"].as_str().unwrap();
    let page: Value = app
        .get(&format!("/v1/controllers?limit=2&cursor={cursor}"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(ids(&page), [jobs[0].1.clone()]);
    assert!(page.get("next_cursor").is_none(), "{page}");

    let page: Value = app
        .get("/v1/controllers?verdict=certified")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(ids(&page), [jobs[2].1.clone(), jobs[0].1.clone()]);
    let page: Value = app
        .get("/v1/controllers?verdict=not_certified")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(ids(&page), [jobs[1].1.clone()]);
    assert_eq!(page["items"][0]["certified"], false);
    let page: Value = app
        .get(&format!("/v1/controllers?job_id={}", jobs[0].0))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(ids(&page), [jobs[0].1.clone()]);
    assert_eq!(page["items"][0]["job_id"], jobs[0].0.as_str());
    for bad in [
        "verdict=maybe",
        "limit=0",
        "limit=101",
        "cursor=x",
        "colour=blue",
    ] {
        assert_problem(app.get(&format!("/v1/controllers?{bad}")).await, 400).await;
    }

    // The stored document: the posted job with its defaults, the same job
    // in meaning (submitted again, it has the same sha256).
    let response = app.get(&format!("/v1/jobs/{}/document", jobs[0].0)).await;
    assert_eq!(response.status(), 200);
    assert_eq!(
        response.headers()["cache-control"],
        "max-age=31536000, immutable"
    );
    let document: Value = response.json().await.unwrap();
    assert_schema(&document, "JobDocument");
    assert_eq!(document["name"], "first");
    assert!(document["certification"].is_object(), "defaults filled in");
    let again = app.submit(&document).await;
    let job = app.wait_for(&again, is_terminal).await;
    let mut shas = Vec::new();
    for controller in [job["controller_id"].as_str().unwrap(), &jobs[0].1] {
        let url = format!("/v1/controllers/{controller}/certificate");
        let certificate: Value = app.get(&url).await.json().await.unwrap();
        shas.push(certificate["job_sha256"].as_str().unwrap().to_string());
    }
    assert_eq!(shas[0], shas[1]);
    assert_problem(app.get("/v1/jobs/nope/document").await, 404).await;
    app.stop().await;
}

#[tokio::test]
async fn outcomes_not_certified_and_failed() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let id = app.submit(&job_document("uncertified motor", 5, 5)).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "not_certified");
    let controller_id = job["controller_id"].as_str().unwrap();
    let certificate: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(certificate["verdict"], "not_certified");
    // An uncertified controller answers, and says so, but cannot be deployed.
    let body: Value = app
        .post_json(
            &format!("/v1/controllers/{controller_id}/control"),
            &json!({"x": [0.0, 0.0]}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(body["certified"], false);
    assert_eq!(body["verdict"], "not_certified");
    assert!(body.get("assumptions").is_none(), "{body}");
    let response = app
        .put_json(
            "/v1/deployments/bad",
            &json!({"controller_id": controller_id}),
        )
        .await;
    assert_problem(response, 409).await;
    // Accepting assumptions does not make an uncertified controller deployable.
    let response = app
        .put_json(
            "/v1/deployments/bad",
            &json!({"controller_id": controller_id, "accept_assumptions": true}),
        )
        .await;
    let problem = assert_problem(response, 409).await;
    assert!(problem.get("assumptions").is_none(), "{problem}");
    assert_problem(app.get("/v1/deployments/bad").await, 404).await;

    let id = app.submit(&job_document("failing source", 5, 5)).await;
    let job = app.wait_for(&id, is_terminal).await;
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

async fn conditional_controller(app: &TestApp, name: &str) -> String {
    let id = app.submit(&job_document(name, 5, 5)).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "certified_under_assumptions", "{job}");
    job["controller_id"].as_str().unwrap().to_string()
}

/// `/control` of a conditional controller: the verdict, the assumptions'
/// names, and never `certified: true`.
async fn assert_conditional_answer(app: &TestApp, path: &str, controller_id: &str) {
    let response = app.post_json(path, &json!({"x": [0.1, -0.05]})).await;
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "ControlResponse");
    assert!((body["u"][0].as_f64().unwrap() - 0.05).abs() < 1e-12);
    assert_eq!(body["certified"], false);
    assert_eq!(body["verdict"], "certified_under_assumptions");
    assert_eq!(body["assumptions"], json!(["L_B_hull"]));
    assert_eq!(body["controller_id"], controller_id);
    // A batch above the inline limit is answered from the blocking pool.
    let xs: Vec<Value> = (0..100).map(|i| json!([0.001 * i as f64, 0.0])).collect();
    let body: Value = app
        .post_json(path, &json!({ "xs": xs }))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(body["us"].as_array().unwrap().len(), 100);
    assert_eq!(body["verdict"], "certified_under_assumptions");
    assert_eq!(body["assumptions"], json!(["L_B_hull"]));
}

/// A refused deployment of a conditional controller lists its assumptions.
async fn assert_assumptions_refused(app: &TestApp, name: &str, body: &Value) {
    let problem = assert_problem(
        app.put_json(&format!("/v1/deployments/{name}"), body).await,
        409,
    )
    .await;
    assert_eq!(
        problem["type"],
        "urn:cbc-transfer:problem:assumptions-not-accepted"
    );
    assert_eq!(
        problem["assumptions"],
        json!([scripted_assumption()]),
        "{problem}"
    );
    let detail = problem["detail"].as_str().unwrap();
    assert!(
        detail.contains("L_B_hull") && detail.contains("accept_assumptions"),
        "{detail}"
    );
}

#[tokio::test]
async fn a_verdict_under_assumptions_is_never_certified_and_deploys_only_by_opt_in() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let controller_id = conditional_controller(&app, "assumed motor").await;

    let controller: Value = app
        .get(&format!("/v1/controllers/{controller_id}"))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&controller, "Controller");
    assert_eq!(controller["certified"], false);
    assert_eq!(controller["verdict"], "certified_under_assumptions");
    assert_eq!(controller["assumptions"], json!([scripted_assumption()]));
    let certificate: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&certificate, "Certificate");
    assert_eq!(certificate["verdict"], "certified_under_assumptions");
    assert_eq!(certificate["assumptions"], json!([scripted_assumption()]));

    assert_conditional_answer(
        &app,
        &format!("/v1/controllers/{controller_id}/control"),
        &controller_id,
    )
    .await;

    // No opt-in, or a refused one: 409, and nothing is deployed.
    for body in [
        json!({"controller_id": controller_id}),
        json!({"controller_id": controller_id, "accept_assumptions": false}),
    ] {
        assert_assumptions_refused(&app, "cautious", &body).await;
    }
    assert_problem(app.get("/v1/deployments/cautious").await, 404).await;
    // An opt-in that is not a boolean is a malformed request, not a yes.
    assert_problem(
        app.put_json(
            "/v1/deployments/cautious",
            &json!({"controller_id": controller_id, "accept_assumptions": "yes"}),
        )
        .await,
        422,
    )
    .await;

    let response = app
        .put_json(
            "/v1/deployments/cautious",
            &json!({"controller_id": controller_id, "accept_assumptions": true}),
        )
        .await;
    assert_eq!(response.status(), 201);
    assert_schema(&response.json().await.unwrap(), "Deployment");
    assert_conditional_answer(&app, "/v1/deployments/cautious/control", &controller_id).await;

    // A plainly certified controller needs no opt-in, and answers without assumptions.
    let (_, certified) = certified_controller(&app, "plain motor").await;
    let response = app
        .put_json(
            "/v1/deployments/cautious",
            &json!({"controller_id": certified}),
        )
        .await;
    assert_eq!(response.status(), 200);
    let body: Value = app
        .post_json(
            "/v1/deployments/cautious/control",
            &json!({"x": [0.1, 0.0]}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(
        (&body["verdict"], &body["certified"]),
        (&json!("certified"), &json!(true))
    );
    assert!(body.get("assumptions").is_none(), "{body}");

    let conditional: Value = app
        .get("/v1/jobs?status=certified_under_assumptions")
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&conditional, "JobList");
    let names: Vec<&str> = conditional["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["assumed motor"]);
    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert_eq!(
        metric(&metrics, "cbc_jobs{status=\"certified_under_assumptions\"}"),
        1.0
    );
    assert_eq!(
        metric(
            &metrics,
            "cbc_jobs_finished_total{status=\"certified_under_assumptions\"}"
        ),
        1.0
    );
    assert_eq!(metric(&metrics, "cbc_jobs{status=\"certified\"}"), 1.0);
    app.stop().await;
}

/// After a restart the verdict comes from the database: through a
/// deployment restored at start, and through a controller loaded on demand.
#[tokio::test]
async fn a_conditional_verdict_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let deployed = conditional_controller(&app, "assumed, deployed").await;
    let kept = conditional_controller(&app, "assumed, kept").await;
    let response = app
        .put_json(
            "/v1/deployments/accepted",
            &json!({"controller_id": deployed, "accept_assumptions": true}),
        )
        .await;
    assert_eq!(response.status(), 201);
    app.stop().await;

    let app = spawn_app_in(dir.path(), |_| {}).await;
    assert_conditional_answer(&app, "/v1/deployments/accepted/control", &deployed).await;
    assert_conditional_answer(&app, &format!("/v1/controllers/{kept}/control"), &kept).await;
    assert_assumptions_refused(&app, "accepted", &json!({"controller_id": kept})).await;
    let controller: Value = app
        .get(&format!("/v1/controllers/{kept}"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(controller["assumptions"], json!([scripted_assumption()]));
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

    let list: Value = app.get("/v1/jobs").await.json().await.unwrap();
    assert_eq!(list["items"], json!([]), "nothing invalid was queued");
    app.stop().await;
}

#[tokio::test]
async fn http_errors_are_problems() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| s.max_body_bytes = 64 * 1024).await;
    let (job_id, controller_id) = certified_controller(&app, "motor").await;

    assert_problem(app.get("/v1/jobs/nope").await, 404).await;
    assert_problem(app.get("/v1/controllers/nope").await, 404).await;
    assert_problem(app.get("/v1/controllers/nope/certificate").await, 404).await;
    assert_problem(app.get("/v1/deployments/nope").await, 404).await;
    assert_problem(
        app.post_json("/v1/deployments/nope/control", &json!({"x": [0, 0]}))
            .await,
        404,
    )
    .await;
    assert_problem(
        app.post_json("/v1/controllers/nope/control", &json!({"x": [0, 0]}))
            .await,
        404,
    )
    .await;
    assert_problem(app.get("/v2/anything").await, 404).await;

    let response = app.client.delete(app.url("/v1/jobs")).send().await.unwrap();
    assert_problem(response, 405).await;
    let response = app.client.put(app.url("/healthz")).send().await.unwrap();
    assert_problem(response, 405).await;

    assert_problem(
        app.post_json(&format!("/v1/jobs/{job_id}/cancel"), &json!({}))
            .await,
        409,
    )
    .await;

    let huge = json!({"xs": vec![vec![0.0; 2]; 20_000]});
    let control = format!("/v1/controllers/{controller_id}/control");
    assert_problem(app.post_json(&control, &huge).await, 413).await;

    let response = app
        .client
        .post(app.url(&control))
        .header("content-type", "text/plain")
        .body(r#"{"x": [0, 0]}"#)
        .send()
        .await
        .unwrap();
    assert_problem(response, 415).await;
    let response = app
        .client
        .post(app.url(&control))
        .body(r#"{"x": [0, 0]}"#)
        .send()
        .await
        .unwrap();
    assert_problem(response, 415).await;

    for body in [r#"{"x": [0, "#, r#"{"x": [0, 0]} trailing"#] {
        let response = app
            .client
            .post(app.url(&control))
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        let problem = assert_problem(response, 422).await;
        assert!(
            problem["detail"]
                .as_str()
                .unwrap()
                .contains("malformed JSON"),
            "{problem}"
        );
    }

    // Type errors are located.
    let problem = assert_problem(app.post_json(&control, &json!({"x": [0, "a"]})).await, 422).await;
    assert_eq!(problem["problems"][0]["path"], "/x/1");
    // Neither or both of x and xs; unknown fields.
    assert_problem(app.post_json(&control, &json!({})).await, 422).await;
    assert_problem(
        app.post_json(&control, &json!({"x": [0, 0], "xs": [[0, 0]]}))
            .await,
        422,
    )
    .await;
    assert_problem(app.post_json(&control, &json!({"y": [0, 0]})).await, 422).await;
    // Wrong dimension, outside X (X = [-0.7, 0.7] × [-0.1, 0.1]).
    let problem = assert_problem(app.post_json(&control, &json!({"x": [0.0]})).await, 422).await;
    assert_eq!(problem["problems"][0]["path"], "/x");
    let problem = assert_problem(
        app.post_json(
            &control,
            &json!({"xs": [[0.0, 0.0], [0.8, 0.0], [0.0, -0.2]]}),
        )
        .await,
        422,
    )
    .await;
    let paths: Vec<&str> = problem["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["path"].as_str().unwrap())
        .collect();
    assert_eq!(paths, ["/xs/1", "/xs/2"]);

    // Deployments: unknown controller (404, as the spec says), bad name.
    assert_problem(
        app.put_json("/v1/deployments/d", &json!({"controller_id": "nope"}))
            .await,
        404,
    )
    .await;
    assert_problem(
        app.put_json(
            "/v1/deployments/bad%20name",
            &json!({"controller_id": controller_id}),
        )
        .await,
        422,
    )
    .await;
    // Bad paging parameters.
    assert_problem(app.get("/v1/jobs?limit=0").await, 400).await;
    assert_problem(app.get("/v1/jobs?cursor=abc").await, 400).await;
    assert_problem(app.get("/v1/jobs?status=done").await, 400).await;
    app.stop().await;
}

/// Send raw bytes and read the answer until the server closes. The write runs
/// beside the read: the server may answer, and stop reading, before a huge
/// request is all sent. Returns the status, the lower-cased head and the body.
async fn raw_exchange(app: &TestApp, request: Vec<u8>) -> (u16, String, Vec<u8>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let stream = tokio::net::TcpStream::connect(app.addr).await.unwrap();
    let (mut read, mut write) = stream.into_split();
    let writer = tokio::spawn(async move {
        let _ = write.write_all(&request).await;
        write
    });
    let mut answer = Vec::new();
    let mut chunk = vec![0u8; 64 * 1024];
    loop {
        match tokio::time::timeout(Duration::from_secs(30), read.read(&mut chunk)).await {
            Ok(Ok(0)) | Ok(Err(_)) => break,
            Ok(Ok(n)) => answer.extend_from_slice(&chunk[..n]),
            Err(_) => panic!("no end of the answer: {}", String::from_utf8_lossy(&answer)),
        }
    }
    drop(writer.await);
    let end = answer
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or_else(|| panic!("no HTTP answer: {:?}", String::from_utf8_lossy(&answer)));
    let head = String::from_utf8_lossy(&answer[..end]).to_ascii_lowercase();
    let status = head[9..12].parse().unwrap();
    (status, head, answer[end + 4..].to_vec())
}

/// problem+json with this status and a detail that says more than the
/// status line; returns the detail.
fn raw_problem(answer: &(u16, String, Vec<u8>), status: u16) -> String {
    let (got, head, body) = answer;
    assert_eq!(*got, status, "{head}");
    assert!(
        head.contains("\r\ncontent-type: application/problem+json"),
        "{head}"
    );
    let body: Value = serde_json::from_slice(body).expect("a JSON body");
    assert_schema(&body, "Problem");
    assert_eq!(body["status"], status);
    let detail = body["detail"].as_str().unwrap().to_string();
    assert_ne!(detail, body["title"].as_str().unwrap(), "{body}");
    detail
}

/// These used to be answered by hyper or axum with an empty body, or with
/// a detail that was only the status line.
#[tokio::test]
async fn errors_before_any_handler_are_problems_too() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;

    let mut huge = b"GET /healthz HTTP/1.1\r\nhost: x\r\nx-big: ".to_vec();
    huge.extend(std::iter::repeat_n(b'a', 1 << 20));
    huge.extend_from_slice(b"\r\n\r\n");
    let detail = raw_problem(&raw_exchange(&app, huge).await, 431);
    assert!(detail.contains("too large"), "{detail}");

    let mut many = b"GET /healthz HTTP/1.1\r\nhost: x\r\n".to_vec();
    for i in 0..150 {
        many.extend_from_slice(format!("x-h{i}: v\r\n").as_bytes());
    }
    many.extend_from_slice(b"\r\n");
    raw_problem(&raw_exchange(&app, many).await, 431);

    for length in ["-1", "1, 2", "lots"] {
        let request = format!(
            "POST /v1/jobs HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n\
             content-length: {length}\r\n\r\n{{}}"
        );
        let detail = raw_problem(&raw_exchange(&app, request.into_bytes()).await, 400);
        assert!(detail.contains("content-length"), "{detail}");
    }
    let detail = raw_problem(
        &raw_exchange(&app, b"GET /healthz HTTP/9.9\r\nhost: x\r\n\r\n".to_vec()).await,
        400,
    );
    assert!(detail.contains("HTTP/1.1"), "{detail}");

    let request = b"GET /v1/jobs/%ff%fe HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n";
    let detail = raw_problem(&raw_exchange(&app, request.to_vec()).await, 400);
    assert!(detail.contains("UTF-8"), "{detail}");

    // The server still answers normally afterwards.
    assert_eq!(app.get("/healthz").await.status(), 200);
    app.stop().await;
}

#[tokio::test]
async fn cancel_queued_and_running_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.engine = std::sync::Arc::new(ScriptedEngine {
            step: Duration::from_millis(20),
        })
    })
    .await;
    // A long job occupies the single worker; the second one waits.
    let running = app.submit(&job_document("long", 100_000, 10)).await;
    let queued = app.submit(&job_document("waiting", 100_000, 10)).await;
    app.wait_for(&running, |s| s == "running").await;

    let response = app
        .post_json(&format!("/v1/jobs/{queued}/cancel"), &json!({}))
        .await;
    assert_eq!(response.status(), 202);
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "Job");
    assert_eq!(body["status"], "cancelled");

    let response = app
        .post_json(&format!("/v1/jobs/{running}/cancel"), &json!({}))
        .await;
    assert_eq!(response.status(), 202);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["cancel_requested"], true);
    let job = app.wait_for(&running, is_terminal).await;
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
        let page: Value = app.get(&path).await.json().await.unwrap();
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
    let queued: Value = app
        .get("/v1/jobs?status=queued&limit=100")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(queued["items"].as_array().unwrap().len(), 5);
    let none: Value = app
        .get("/v1/jobs?status=certified")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(none["items"], json!([]));
    app.stop().await;
}

#[tokio::test]
async fn events_stream_until_the_job_ends() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.engine = std::sync::Arc::new(ScriptedEngine {
            step: Duration::from_millis(5),
        })
    })
    .await;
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

#[tokio::test]
async fn data_survive_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (job_id, controller_id) = certified_controller(&app, "persistent").await;
    let response = app
        .put_json(
            "/v1/deployments/prod",
            &json!({"controller_id": controller_id}),
        )
        .await;
    assert_eq!(response.status(), 201);
    let before: Value = app
        .post_json("/v1/deployments/prod/control", &json!({"x": [0.3, 0.01]}))
        .await
        .json()
        .await
        .unwrap();
    let certificate: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    app.stop().await;

    let app = spawn_app_in(dir.path(), |_| {}).await;
    let job = app.job(&job_id).await;
    assert_eq!(job["status"], "certified");
    assert_eq!(job["controller_id"], controller_id.as_str());
    let again: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(again, certificate);
    // The deployment is back in the snapshot without any PUT.
    let after: Value = app
        .post_json("/v1/deployments/prod/control", &json!({"x": [0.3, 0.01]}))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(after, before);
    app.stop().await;
}

#[tokio::test]
async fn one_server_per_database() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let second = cbc_transfer::service::Application::build(settings_in(dir.path())).await;
    let error = second
        .err()
        .expect("a second server on the same database is refused");
    assert!(
        error.to_string().contains("another cbc-transfer server"),
        "{error}"
    );
    app.stop().await;
}

#[tokio::test]
async fn graceful_shutdown_hands_running_jobs_back_and_they_resume() {
    let dir = tempfile::tempdir().unwrap();
    let slow = |s: &mut Settings| {
        s.engine = std::sync::Arc::new(ScriptedEngine {
            step: Duration::from_millis(10),
        })
    };
    let app = spawn_app_in(dir.path(), slow).await;
    let id = app.submit(&job_document("interrupted", 400, 20)).await;
    // Wait until at least one checkpoint is behind us.
    loop {
        let job = app.job(&id).await;
        if job["progress"]["iteration"].as_u64().unwrap_or(0) >= 40 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    app.stop().await;

    // Inspect with no workers: handed back, not cancelled, not counted.
    let app = spawn_app_in(dir.path(), |s| s.workers = 0).await;
    let job = app.job(&id).await;
    assert_eq!(job["status"], "queued", "{job}");
    assert_eq!(job["attempts"], 0);
    let stopped_at = job["progress"]["iteration"].as_u64().unwrap();
    assert!(stopped_at >= 40);
    app.stop().await;

    let app = spawn_app_in(dir.path(), slow).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "certified");
    let controller_id = job["controller_id"].as_str().unwrap();
    let certificate: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    let resumed_from = certificate["training"]["resumed_from"]
        .as_u64()
        .expect("resumed from a checkpoint");
    assert!(resumed_from >= 20, "{certificate}");
    app.stop().await;
}

/// A crash leaves a job `running`; the next start resumes it from its
/// checkpoint, and gives up on a job with `max_attempts` deaths counted
/// against it.
#[tokio::test]
async fn orphaned_running_jobs_are_recovered_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| s.workers = 0).await;
    let resumable = app.submit(&job_document("crashed once", 60, 10)).await;
    let hopeless = app.submit(&job_document("crashed thrice", 60, 10)).await;
    let db_path = app.db_path.clone();
    app.stop().await;

    // What a killed process leaves behind.
    let pool = sqlx::SqlitePool::connect(&format!("sqlite:{}", db_path.display()))
        .await
        .unwrap();
    let checkpoint = json!({"iteration": 30, "params": [0.5], "adam_m": [0.0], "adam_v": [0.0],
                            "rng_state": [], "best": null, "elapsed_s": 1.0});
    sqlx::query(
        "UPDATE jobs SET status = 'running', attempts = 1, lease_until_ms = 9999999999999,
             checkpoint = ?1 WHERE id = ?2",
    )
    .bind(checkpoint.to_string())
    .bind(&resumable)
    .execute(&pool)
    .await
    .unwrap();
    sqlx::query("UPDATE jobs SET status = 'running', attempts = 3, crashes = 3 WHERE id = ?1")
        .bind(&hopeless)
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;

    let app = spawn_app_in(dir.path(), |_| {}).await;
    let job = app.wait_for(&resumable, is_terminal).await;
    assert_eq!(job["status"], "certified");
    assert_eq!(job["attempts"], 2);
    let certificate: Value = app
        .get(&format!(
            "/v1/controllers/{}/certificate",
            job["controller_id"].as_str().unwrap()
        ))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(certificate["training"]["resumed_from"], 30);
    let job = app.job(&hopeless).await;
    assert_eq!(job["status"], "failed");
    assert!(
        job["error"].as_str().unwrap().contains("giving up"),
        "{job}"
    );
    app.stop().await;
}

#[tokio::test]
async fn bearer_tokens_guard_writes_and_reads() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.api_token = Some(Secret::new("api-secret"));
        s.control_token = Some(Secret::new("control-secret"));
    })
    .await;
    let doc = job_document("guarded", 5, 5);
    let response = app.post_json("/v1/jobs", &doc).await;
    assert_eq!(
        response.headers()["www-authenticate"],
        "Bearer realm=\"cbc-transfer\""
    );
    assert_problem(response, 401).await;
    let response = app
        .client
        .post(app.url("/v1/jobs"))
        .bearer_auth("control-secret")
        .json(&doc)
        .send()
        .await
        .unwrap();
    // A valid token without the right: forbidden, not unauthenticated.
    assert_problem(response, 403).await;
    let response = app
        .client
        .post(app.url("/v1/jobs"))
        .bearer_auth("api-secret-but-longer")
        .json(&doc)
        .send()
        .await
        .unwrap();
    assert_problem(response, 401).await;
    let response = app
        .client
        .post(app.url("/v1/jobs"))
        .bearer_auth("api-secret")
        .json(&doc)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 202);
    let id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    // Reads: either token; none is 401.
    assert_problem(app.get(&format!("/v1/jobs/{id}")).await, 401).await;
    assert_problem(app.get("/metrics").await, 401).await;
    for token in ["api-secret", "control-secret"] {
        let response = app
            .client
            .get(app.url(&format!("/v1/jobs/{id}")))
            .bearer_auth(token)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 200);
    }
    // Public probes.
    assert_eq!(app.get("/healthz").await.status(), 200);
    assert_eq!(app.get("/readyz").await.status(), 200);
    app.stop().await;
}

/// A control token alone used to leave submissions, cancels and deployments
/// open to anyone while reads needed the token.
#[tokio::test]
async fn a_control_token_alone_leaves_no_route_open() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.control_token = Some(Secret::new("control-secret"));
    })
    .await;
    let doc = job_document("unguarded?", 5, 5);
    // No token or a wrong one: 401; the control token: 403.
    for (token, refused) in [
        (None, 401),
        (Some("control-secret"), 403),
        (Some("wrong"), 401),
    ] {
        let with = |request: reqwest::RequestBuilder| match token {
            Some(t) => request.bearer_auth(t),
            None => request,
        };
        let response = with(app.client.post(app.url("/v1/jobs")).json(&doc))
            .send()
            .await
            .unwrap();
        assert_problem(response, refused).await;
        let response = with(
            app.client
                .post(app.url("/v1/jobs/some-job/cancel"))
                .json(&json!({})),
        )
        .send()
        .await
        .unwrap();
        assert_problem(response, refused).await;
        let response = with(
            app.client
                .put(app.url("/v1/deployments/d"))
                .json(&json!({"controller_id": "c"})),
        )
        .send()
        .await
        .unwrap();
        assert_problem(response, refused).await;
    }
    assert_problem(app.get("/v1/jobs").await, 401).await;
    let response = app
        .client
        .get(app.url("/v1/jobs"))
        .bearer_auth("control-secret")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    assert_eq!(app.get("/healthz").await.status(), 200);
    app.stop().await;
}

/// A blank token used to count as a token (and allow a public address), an
/// empty one as no token at all.
#[tokio::test]
async fn blank_tokens_are_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    for (blank, public) in [
        ("", false),
        (" ", true),
        ("\t\n", false),
        (" padded ", true),
    ] {
        for control in [false, true] {
            let mut settings = settings_in(dir.path());
            if public {
                settings.bind = "0.0.0.0:0".parse().unwrap();
            }
            if control {
                settings.control_token = Some(Secret::new(blank));
            } else {
                settings.api_token = Some(Secret::new(blank));
            }
            let error = cbc_transfer::service::Application::build(settings)
                .await
                .err()
                .unwrap_or_else(|| panic!("the token {blank:?} was accepted"));
            let name = if control { "CONTROL" } else { "API" };
            assert!(
                error
                    .to_string()
                    .contains(&format!("CBC_TRANSFER_{name}_TOKEN")),
                "{error}"
            );
        }
    }
}

#[tokio::test]
async fn no_token_means_loopback_only() {
    let dir = tempfile::tempdir().unwrap();
    let mut settings = settings_in(dir.path());
    settings.bind = "0.0.0.0:0".parse().unwrap();
    let refused = cbc_transfer::service::Application::build(settings.clone()).await;
    let error = refused.err().expect("refused without a token");
    assert!(error.to_string().contains("refusing to listen"), "{error}");

    let mut insecure = settings.clone();
    insecure.insecure_no_auth = true;
    let app = spawn_with(insecure).await;
    app.stop().await;

    let mut with_token = settings;
    with_token.api_token = Some(Secret::new("t"));
    let app = spawn_with(with_token).await;
    app.stop().await;
}

fn metric(text: &str, name_and_labels: &str) -> f64 {
    text.lines()
        .find_map(|line| line.strip_prefix(name_and_labels)?.trim().parse().ok())
        .unwrap_or(0.0)
}

#[tokio::test]
async fn metrics_move_after_a_job_and_a_control_query() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let before = app.get("/metrics").await.text().await.unwrap();
    assert!(before.contains("cbc_build_info{version=\""), "{before}");
    let (_, controller_id) = certified_controller(&app, "measured").await;
    let response = app
        .post_json(
            &format!("/v1/controllers/{controller_id}/control"),
            &json!({"x": [0.0, 0.0]}),
        )
        .await;
    assert_eq!(response.status(), 200);
    app.post_json(
        &format!("/v1/controllers/{controller_id}/control"),
        &json!({"x": [9.0, 0.0]}),
    )
    .await;
    let after = app.get("/metrics").await.text().await.unwrap();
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
    let defaults =
        serde_json::to_value(cbc_transfer::engine::model::spec::TrainingSpec::default()).unwrap();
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
    let defaults =
        serde_json::to_value(cbc_transfer::engine::model::spec::CertificationSpec::default())
            .unwrap();
    assert_eq!(certification["method"]["default"], defaults["method"]);
    assert_eq!(certification["max_depth"]["default"], defaults["max_depth"]);
    // Every example job document is valid against the schema.
    for name in ["dc-motor", "pendulum", "drone", "declared-barrier-constant"] {
        assert_schema(&example(name), "JobDocument");
    }
}

/// Each row of `table` as the SQL literals of its columns (`quote` keeps
/// `1`, `1.0` and `'1'` apart), sorted.
async fn dump(pool: &sqlx::SqlitePool, table: &str) -> Vec<String> {
    let columns: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
        "SELECT name FROM pragma_table_info(?1) WHERE name NOT IN ({ADDED_LATER}) ORDER BY cid"
    )))
    .bind(table)
    .fetch_all(pool)
    .await
    .unwrap();
    let row = columns
        .iter()
        .map(|c| format!("quote({c})"))
        .collect::<Vec<_>>()
        .join(" || '|' || ");
    let mut rows: Vec<String> =
        sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT {row} FROM {table}")))
            .fetch_all(pool)
            .await
            .unwrap();
    rows.sort();
    rows
}

/// Rows, column definitions (types, NOT NULL, defaults, keys), indexes and
/// the AUTOINCREMENT counter: everything a rebuild of the tables could lose.
/// Columns that migrations after the verdict rebuild add (with defaults):
/// left out of the comparison, checked on their own.
const ADDED_LATER: &str = "'crashes', 'run_checkpoints', 'problems'";

async fn database_contents(pool: &sqlx::SqlitePool) -> Vec<Vec<String>> {
    let mut contents = Vec::new();
    for table in ["jobs", "controllers", "deployments"] {
        contents.push(dump(pool, table).await);
        contents.push(
            sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "SELECT name || ' ' || type || ' ' || \"notnull\" || ' ' ||
                        ifnull(dflt_value, 'no default') || ' ' || pk
                 FROM pragma_table_info(?1) WHERE name NOT IN ({ADDED_LATER}) ORDER BY cid"
            )))
            .bind(table)
            .fetch_all(pool)
            .await
            .unwrap(),
        );
    }
    contents.push(
        sqlx::query_scalar(
            "SELECT name || ' on ' || tbl_name || ': ' || ifnull(sql, 'automatic')
             FROM sqlite_master WHERE type = 'index'
                  AND tbl_name IN ('jobs', 'controllers', 'deployments', '_sqlx_migrations')
             ORDER BY name",
        )
        .fetch_all(pool)
        .await
        .unwrap(),
    );
    contents.push(dump(pool, "sqlite_sequence").await);
    contents
}

/// A database written by the first schema, migrated: every row, column
/// default, index and the paging counter survive, foreign keys still hold,
/// and the widened CHECKs take the new verdict but nothing else.
#[tokio::test]
async fn a_database_of_the_first_schema_keeps_its_data_when_migrated() {
    use cbc_transfer::service::store::MIGRATOR;
    use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("data/cbc.db");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let options = SqliteConnectOptions::new()
        .filename(&path)
        .create_if_missing(true)
        .foreign_keys(true);
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(options.clone())
        .await
        .unwrap();
    let first = MIGRATOR.iter().next().unwrap().version;
    assert!(MIGRATOR.iter().count() > 1, "nothing to migrate");
    MIGRATOR.run_to(first, &pool).await.unwrap();

    let weights = json!({"input_dim": 2, "output_dim": 1, "activation": "relu",
        "layers": [{"weights": [[1.0, 1.0]], "biases": [0.0]}],
        "output_bounds": {"lower": [-1.0], "upper": [1.0]}});
    // The certificates of that schema had no `assumptions`.
    let certificate = |verdict: &str| json!({"verdict": verdict, "bound": 0.1}).to_string();
    sqlx::raw_sql(sqlx::AssertSqlSafe(format!(
        "INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta, attempts,
                           progress, controller_id, created_at, updated_at)
         VALUES ('j1', 'old certified', 'certified', '{{}}', 'aa', 20, 0.35, 1,
                 '{{\"phase\":\"certifying\",\"iteration\":20}}', 'c1',
                 '2026-01-02T03:04:05.678Z', '2026-01-02T03:04:06.789Z');
         INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta, controller_id, error)
         VALUES ('j2', 'old not certified', 'not_certified', '{{}}', 'bb', 5, 0.35, 'c2', NULL);
         INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta, cancel_requested)
         VALUES ('j3', 'old failed', 'failed', '{{}}', 'cc', 5, 0.35, 1);
         INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta)
         VALUES ('j4', 'gone', 'cancelled', '{{}}', 'dd', 5, 0.35);
         DELETE FROM jobs WHERE id = 'j4';
         INSERT INTO controllers (id, job_id, verdict, input_dim, output_dim, state_lower,
                                  state_upper, controller_sha256, weights, certificate)
         VALUES ('c1', 'j1', 'certified', 2, 1, '[-0.7,-0.1]', '[0.7,0.1]', 'h1', '{weights}', '{c1}'),
                ('c2', 'j2', 'not_certified', 2, 1, '[-0.7,-0.1]', '[0.7,0.1]', 'h2', '{weights}', '{c2}');
         INSERT INTO deployments (name, controller_id, revision) VALUES ('prod', 'c1', 3);",
        c1 = certificate("certified"),
        c2 = certificate("not_certified"),
    )))
    .execute(&pool)
    .await
    .unwrap();
    let before = database_contents(&pool).await;
    pool.close().await;

    let app = spawn_app_in(dir.path(), |s| s.workers = 0).await;
    let pool = SqlitePoolOptions::new()
        .connect_with(options.clone())
        .await
        .unwrap();
    assert_eq!(database_contents(&pool).await, before);
    let added: Vec<i64> = sqlx::query_scalar("SELECT crashes + run_checkpoints FROM jobs")
        .fetch_all(&pool)
        .await
        .unwrap();
    assert_eq!(added, vec![0, 0, 0]);
    let violations: Vec<String> =
        sqlx::query_scalar("SELECT \"table\" FROM pragma_foreign_key_check")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert_eq!(violations, Vec::<String>::new());

    // The old rows, through the API.
    let job = app.job("j1").await;
    assert_eq!(
        (&job["status"], &job["controller_id"]),
        (&json!("certified"), &json!("c1"))
    );
    let controller: Value = app.get("/v1/controllers/c2").await.json().await.unwrap();
    assert_schema(&controller, "Controller");
    assert_eq!(controller["verdict"], "not_certified");
    let body: Value = app
        .post_json("/v1/deployments/prod/control", &json!({"x": [0.25, 0.05]}))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(body["u"], json!([0.3]));
    assert_eq!(body["verdict"], "certified");
    // A deployment older than the history is in it once, as it stands.
    let history: Value = app
        .get("/v1/deployments/prod/history")
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&history, "DeploymentHistory");
    assert_eq!(
        history["items"],
        json!([{"revision": 3, "action": "recorded", "from_controller_id": null,
                "to_controller_id": "c1", "changed_by": "migration",
                "changed_at": history["items"][0]["changed_at"]}])
    );
    assert_problem(
        app.post_json("/v1/deployments/prod/rollback", &json!({}))
            .await,
        409,
    )
    .await;

    // The widened CHECKs: the new verdict goes in, a made-up one does not.
    sqlx::query(
        "INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta)
         VALUES ('j5', 'new', 'certified_under_assumptions', '{}', 'ee', 5, 0.35)",
    )
    .execute(&pool)
    .await
    .unwrap();
    let seq: i64 = sqlx::query_scalar("SELECT seq FROM jobs WHERE id = 'j5'")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(seq, 5, "AUTOINCREMENT reused the seq of a deleted job");
    sqlx::query(
        "INSERT INTO controllers (id, job_id, verdict, input_dim, output_dim, state_lower,
                                  state_upper, controller_sha256, weights, certificate)
         VALUES ('c5', 'j5', 'certified_under_assumptions', 2, 1, '[0,0]', '[1,1]', 'h5', '{}', '{}')",
    )
    .execute(&pool)
    .await
    .unwrap();
    for bad in [
        "UPDATE jobs SET status = 'probably_certified' WHERE id = 'j5'",
        "UPDATE controllers SET verdict = 'probably_certified' WHERE id = 'c5'",
        "UPDATE controllers SET job_id = 'no such job' WHERE id = 'c5'",
    ] {
        assert!(
            sqlx::query(sqlx::AssertSqlSafe(bad))
                .execute(&pool)
                .await
                .is_err(),
            "{bad} was accepted"
        );
    }
    pool.close().await;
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
    let list: Value = app.get("/v1/jobs").await.json().await.unwrap();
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
    let app = spawn_app_in(dir.path(), |s| {
        s.engine = std::sync::Arc::new(cbc_transfer::service::CbcEngine);
        s.threads = 2;
    })
    .await;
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
    let response = app
        .post_json(&format!("/v1/jobs/{id}/cancel"), &json!({}))
        .await;
    assert_eq!(response.status(), 202);
    let job = app.wait_for(&id, is_terminal).await;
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
    let (_, controller_id) = certified_controller(&app, "motor").await;

    let page: Value = app.get("/v1/jobs?cursor=").await.json().await.unwrap();
    assert_schema(&page, "JobList");
    assert_eq!(page["items"].as_array().unwrap().len(), 1);

    let control = format!("/v1/controllers/{controller_id}/control");
    for body in [
        json!({"x": [0.0, 0.0], "xs": null}),
        json!({"x": null, "xs": [[0.0, 0.0]]}),
        json!({"x": null}),
    ] {
        assert_problem(app.post_json(&control, &body).await, 422).await;
    }

    let text = serde_json::to_string(&job_document("first", 5, 5)).unwrap();
    let doubled = text.replacen('{', r#"{"eps": 1e-9, "#, 1);
    let response = app
        .client
        .post(app.url("/v1/jobs"))
        .header("content-type", "application/json")
        .body(doubled)
        .send()
        .await
        .unwrap();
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

/// Every route that needs a token documents its 401, every write route its
/// 403 (the control token), and every route its 500: the responses the
/// server can always give.
#[test]
fn openapi_documents_the_responses_every_route_can_give() {
    for route in ROUTES {
        let operation = &openapi()["paths"][route.path][route.verb.as_str().to_lowercase()];
        let responses = operation["responses"].as_object().unwrap();
        let public = route.access == cbc_transfer::service::http::auth::Access::Public;
        assert_eq!(
            responses.contains_key("401"),
            !public,
            "{} {}",
            route.verb.as_str(),
            route.path
        );
        let write = route.access == cbc_transfer::service::http::auth::Access::Write;
        assert_eq!(
            responses.contains_key("403"),
            write,
            "403 of {} {}",
            route.verb.as_str(),
            route.path
        );
    }
}

/// The pages' cookie grants exactly what its token grants as a bearer.
#[tokio::test]
async fn the_login_cookie_grants_what_its_token_grants() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.api_token = Some(Secret::new("api-secret"));
        s.control_token = Some(Secret::new("control-secret"));
    })
    .await;
    let plain = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let page = plain.get(app.url("/")).send().await.unwrap();
    assert_eq!(page.status(), 401);
    assert!(page.text().await.unwrap().contains("name=\"token\""));

    let login = |token: &'static str| {
        plain
            .post(app.url("/login"))
            .header("content-type", "application/x-www-form-urlencoded")
            .body(format!("token={token}"))
            .send()
    };
    assert_eq!(login("wrong").await.unwrap().status(), 401);
    let cookie_of = |response: &reqwest::Response| {
        let set = response.headers()["set-cookie"]
            .to_str()
            .unwrap()
            .to_string();
        assert!(
            set.contains("HttpOnly") && set.contains("SameSite=Strict"),
            "{set}"
        );
        assert!(
            !response.headers()["location"]
                .to_str()
                .unwrap()
                .contains("secret")
        );
        set.split(';').next().unwrap().to_string()
    };
    let control = login("control-secret").await.unwrap();
    assert_eq!(control.status(), 303);
    let control = cookie_of(&control);
    let api = cookie_of(&login("api-secret").await.unwrap());

    let with = |cookie: &str, request: reqwest::RequestBuilder| {
        request.header("cookie", cookie.to_string()).send()
    };
    assert_eq!(
        with(&control, plain.get(app.url("/")))
            .await
            .unwrap()
            .status(),
        200
    );
    assert_eq!(
        with(&control, plain.get(app.url("/v1/jobs")))
            .await
            .unwrap()
            .status(),
        200
    );
    // A control token reads but never writes, in a cookie as in a header.
    let job = job_document("cookie", 20, 10);
    let submit = |cookie: &str| with(cookie, plain.post(app.url("/v1/jobs")).json(&job));
    assert_eq!(submit(&control).await.unwrap().status(), 403);
    assert_eq!(submit(&api).await.unwrap().status(), 202);
    assert_eq!(submit("cbc_token=forged").await.unwrap().status(), 401);
    app.stop().await;
}
