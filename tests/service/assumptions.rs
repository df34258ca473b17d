//! A verdict under assumptions through every resource that shows it: the
//! controller, its certificate, `/control` by id and by name, deployment
//! (only by opt-in), the job list and the metrics, and after a restart.

use crate::support::*;
use serde_json::{Value, json};

async fn conditional_controller(app: &TestApp, name: &str) -> String {
    let doc = job_document(name, 5, 5);
    let (_, controller_id) = app.controller_of(&doc, "certified_under_assumptions").await;
    controller_id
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

    let controller = app.controller(&controller_id).await;
    assert_schema(&controller, "Controller");
    assert_eq!(controller["certified"], false);
    assert_eq!(controller["verdict"], "certified_under_assumptions");
    assert_eq!(controller["assumptions"], json!([scripted_assumption()]));
    let certificate = app.certificate(&controller_id).await;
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
        .deploy_accepting_assumptions("cautious", &controller_id)
        .await;
    assert_eq!(response.status(), 201);
    assert_schema(&response.json().await.unwrap(), "Deployment");
    assert_conditional_answer(&app, "/v1/deployments/cautious/control", &controller_id).await;

    // A plainly certified controller needs no opt-in, and answers without assumptions.
    let (_, certified) = app.certified_controller("plain motor").await;
    assert_eq!(app.deploy("cautious", &certified).await.status(), 200);
    let body = app.served("cautious", &[0.1, 0.0]).await;
    assert_schema(&body, "ControlResponse");
    assert_eq!(
        (&body["verdict"], &body["certified"]),
        (&json!("certified"), &json!(true))
    );
    assert!(body.get("assumptions").is_none(), "{body}");

    let conditional = app
        .get_json("/v1/jobs?status=certified_under_assumptions")
        .await;
    assert_schema(&conditional, "JobList");
    let names: Vec<&str> = conditional["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["assumed motor"]);
    let metrics = app.metrics().await;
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
        .deploy_accepting_assumptions("accepted", &deployed)
        .await;
    assert_eq!(response.status(), 201);
    app.stop().await;

    let app = spawn_app_in(dir.path(), |_| {}).await;
    assert_conditional_answer(&app, "/v1/deployments/accepted/control", &deployed).await;
    assert_conditional_answer(&app, &format!("/v1/controllers/{kept}/control"), &kept).await;
    assert_assumptions_refused(&app, "accepted", &json!({"controller_id": kept})).await;
    let controller = app.controller(&kept).await;
    assert_eq!(controller["assumptions"], json!([scripted_assumption()]));
    app.stop().await;
}
