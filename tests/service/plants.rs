//! Deployment names bound to the plant they drive, and undeploying, as an
//! operator who never read our code would try them: the pendulum's
//! controller sent to the motor's name, a rebind asked for on purpose, an
//! undeploy with a stale revision, the history afterwards. An application
//! in this process on a real SQLite file with the scripted engine (whose
//! `/control` answer is the sum of the state's components). About 3 s.

use crate::support::*;
use serde_json::{Value, json};

/// A certified controller of `doc` (scripted, a few steps): (job, controller).
async fn certified(app: &TestApp, mut doc: Value) -> (String, String) {
    doc["training"] = json!({ "max_iterations": 10, "check_every": 5 });
    let id = app.submit(&doc).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "certified", "{job}");
    (id, job["controller_id"].as_str().unwrap().to_string())
}

fn motor(name: &str) -> Value {
    let mut doc = example("dc-motor");
    doc["name"] = json!(name);
    doc
}

async fn deploy(app: &TestApp, name: &str, body: Value) -> reqwest::Response {
    app.put_json(&format!("/v1/deployments/{name}"), &body)
        .await
}

/// A 2xx deployment answer: its body, checked against the schema and its ETag.
async fn deployed(response: reqwest::Response, status: u16) -> Value {
    assert_eq!(response.status(), status);
    let etag = response.headers()["etag"].to_str().unwrap().to_string();
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "Deployment");
    assert_eq!(etag, format!("\"{}\"", body["revision"]));
    body
}

async fn undeploy(app: &TestApp, name: &str, if_match: Option<&str>) -> reqwest::Response {
    let mut request = app
        .client
        .delete(app.url(&format!("/v1/deployments/{name}")));
    if let Some(tag) = if_match {
        request = request.header("if-match", tag);
    }
    request.send().await.unwrap()
}

/// Which controller answers `/control` through `name` at a state both the
/// motor's and the pendulum's X hold (the hazard: either would answer).
async fn served_by(app: &TestApp, name: &str) -> Value {
    let response = app
        .post_json(
            &format!("/v1/deployments/{name}/control"),
            &json!({"x": [0.1, -0.05]}),
        )
        .await;
    if response.status() == 404 {
        return Value::Null;
    }
    let body: Value = response.json().await.unwrap();
    body["controller_id"].clone()
}

/// `(revision, action, to, plant_label)` of each change, newest first.
async fn history(app: &TestApp, name: &str) -> Vec<(i64, String, Value, Value)> {
    let response = app.get(&format!("/v1/deployments/{name}/history")).await;
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "DeploymentHistory");
    body["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["revision"].as_i64().unwrap(),
                c["action"].as_str().unwrap().to_string(),
                c["to_controller_id"].clone(),
                c["plant_label"].clone(),
            )
        })
        .collect()
}

#[tokio::test]
async fn the_pendulums_controller_is_refused_under_the_motors_name_unless_rebound() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (_, motor_a) = certified(&app, motor("dc-motor")).await;
    // The same motor trained again under another name and seed: same plant.
    let mut again = motor("dc-motor, second try");
    again["eps"] = json!(0.02);
    let (_, motor_b) = certified(&app, again).await;
    let (_, pendulum) = certified(&app, example("pendulum")).await;

    let first = deployed(
        deploy(&app, "motor-1", json!({ "controller_id": motor_a })).await,
        201,
    )
    .await;
    let motor_plant = first["plant"].as_str().unwrap().to_string();
    assert!(motor_plant.starts_with("sha256:"), "{first}");
    assert_eq!(first["plant_label"], "dc-motor");

    let refused = assert_problem(
        deploy(&app, "motor-1", json!({ "controller_id": pendulum })).await,
        409,
    )
    .await;
    assert_eq!(refused["type"], "urn:cbc-transfer:problem:other-plant");
    let detail = refused["detail"].as_str().unwrap();
    for part in [
        "motor-1",
        "\"dc-motor\"",
        "\"pendulum",
        &pendulum,
        "\"rebind\": true",
    ] {
        assert!(detail.contains(part), "{part} not in {detail}");
    }
    assert_eq!(served_by(&app, "motor-1").await, json!(motor_a));

    let same_plant = deployed(
        deploy(&app, "motor-1", json!({ "controller_id": motor_b })).await,
        200,
    )
    .await;
    assert_eq!(same_plant["plant"], json!(motor_plant));

    let rebound = deployed(
        deploy(
            &app,
            "motor-1",
            json!({ "controller_id": pendulum, "rebind": true }),
        )
        .await,
        200,
    )
    .await;
    assert_ne!(rebound["plant"], json!(motor_plant));
    assert!(
        rebound["plant_label"]
            .as_str()
            .unwrap()
            .starts_with("pendulum")
    );
    assert_eq!(served_by(&app, "motor-1").await, json!(pendulum));
    // Undoing the rebind by a rollback would drive the pendulum's binding
    // with the motor's controller: refused, naming both.
    let body = assert_problem(
        app.post_json("/v1/deployments/motor-1/rollback", &json!({}))
            .await,
        409,
    )
    .await;
    assert_eq!(body["type"], "urn:cbc-transfer:problem:other-plant");
    assert!(
        body["detail"].as_str().unwrap().contains(&motor_b),
        "{body}"
    );
    // A rebind is a deploy the history names as such; rebinding to the
    // plant already bound is a plain deploy.
    let back = deployed(
        deploy(
            &app,
            "motor-1",
            json!({ "controller_id": motor_b, "rebind": true }),
        )
        .await,
        200,
    )
    .await;
    assert_eq!(back["plant"], json!(motor_plant));
    let changes: Vec<(i64, String)> = history(&app, "motor-1")
        .await
        .into_iter()
        .map(|(revision, action, ..)| (revision, action))
        .collect();
    let expected = [(4, "rebind"), (3, "rebind"), (2, "deploy"), (1, "deploy")];
    let expected: Vec<(i64, String)> = expected.iter().map(|(r, a)| (*r, a.to_string())).collect();
    assert_eq!(changes, expected);
    app.stop().await;
}

#[tokio::test]
async fn a_declared_system_is_the_plant_whatever_its_target_says() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let mut rig = motor("motor on rig 7");
    rig["system"] = json!("lab/rig-7");
    let (_, first) = certified(&app, rig.clone()).await;
    // The rig's motor re-identified: other parameters, the same system.
    rig["target"]["dynamics"]["params"]["R"] = json!(1.3);
    let (_, second) = certified(&app, rig).await;
    let (_, undeclared) = certified(&app, motor("dc-motor")).await;

    let body = deployed(
        deploy(&app, "rig-7", json!({ "controller_id": first })).await,
        201,
    )
    .await;
    assert_eq!(
        (&body["plant"], &body["plant_label"]),
        (&json!("system:lab/rig-7"), &json!("lab/rig-7"))
    );
    deployed(
        deploy(&app, "rig-7", json!({ "controller_id": second })).await,
        200,
    )
    .await;
    let refused = assert_problem(
        deploy(&app, "rig-7", json!({ "controller_id": undeclared })).await,
        409,
    )
    .await;
    assert!(
        refused["detail"]
            .as_str()
            .unwrap()
            .contains("system \"lab/rig-7\""),
        "{refused}"
    );
    // A system name that is not one is refused where it is written.
    let mut bad = motor("bad system");
    bad["system"] = json!("rig 7");
    let response = app.post_json("/v1/jobs", &bad).await;
    let body = assert_problem(response, 422).await;
    assert_eq!(body["problems"][0]["path"], "/system", "{body}");
    app.stop().await;
}

#[tokio::test]
async fn undeploying_needs_the_current_revision_and_keeps_history_and_plant() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (motor_job, motor_controller) = certified(&app, motor("dc-motor")).await;
    let (_, pendulum) = certified(&app, example("pendulum")).await;
    deployed(
        deploy(&app, "arm", json!({ "controller_id": motor_controller })).await,
        201,
    )
    .await;
    let refused = assert_problem(
        app.client
            .delete(app.url(&format!("/v1/jobs/{motor_job}")))
            .send()
            .await
            .unwrap(),
        409,
    )
    .await;
    assert!(
        refused["detail"].as_str().unwrap().contains("arm"),
        "{refused}"
    );

    let body = assert_problem(undeploy(&app, "arm", None).await, 428).await;
    assert!(body["detail"].as_str().unwrap().contains("\"1\""), "{body}");
    let body = assert_problem(undeploy(&app, "arm", Some("\"7\"")).await, 412).await;
    assert!(body["detail"].as_str().unwrap().contains("\"1\""), "{body}");
    assert_eq!(served_by(&app, "arm").await, json!(motor_controller));

    let response = undeploy(&app, "arm", Some("\"1\"")).await;
    assert_eq!(response.status(), 200);
    let change: Value = response.json().await.unwrap();
    assert_schema(&change, "DeploymentChange");
    assert_eq!(
        (
            &change["revision"],
            &change["action"],
            &change["from_controller_id"]
        ),
        (&json!(2), &json!("undeploy"), &json!(motor_controller))
    );
    assert_eq!(change["to_controller_id"], Value::Null);

    assert_problem(app.get("/v1/deployments/arm").await, 404).await;
    assert_eq!(served_by(&app, "arm").await, Value::Null);
    let list: Value = app.get("/v1/deployments").await.json().await.unwrap();
    assert_eq!(list["items"], json!([]));
    assert_problem(undeploy(&app, "arm", Some("*")).await, 404).await;
    assert_problem(
        app.post_json("/v1/deployments/arm/rollback", &json!({}))
            .await,
        404,
    )
    .await;
    assert_eq!(
        history(&app, "arm").await,
        vec![
            (2, "undeploy".into(), Value::Null, json!("dc-motor")),
            (
                1,
                "deploy".into(),
                json!(motor_controller),
                json!("dc-motor")
            ),
        ]
    );
    // Named by no deployment, the job and its controller can go now.
    let response = app
        .client
        .delete(app.url(&format!("/v1/jobs/{motor_job}")))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 204);

    // The name still drives the motor: another plant's controller needs
    // a rebind, and then makes the name anew.
    let body = assert_problem(
        deploy(&app, "arm", json!({ "controller_id": pendulum })).await,
        409,
    )
    .await;
    assert_eq!(body["type"], "urn:cbc-transfer:problem:other-plant");
    let again = deployed(
        deploy(
            &app,
            "arm",
            json!({ "controller_id": pendulum, "rebind": true }),
        )
        .await,
        201,
    )
    .await;
    assert_eq!(again["revision"], 3);
    assert_eq!(served_by(&app, "arm").await, json!(pendulum));
    assert_eq!(history(&app, "arm").await[0].1, "rebind");
    app.stop().await;
}
