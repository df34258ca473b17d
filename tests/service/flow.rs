//! The whole flow with the real engine: the DC motor case study is
//! submitted, trained, certified, queried and deployed.

use std::sync::Arc;

use crate::support::*;
use cbc_transfer::service::CbcEngine;
use serde_json::{Value, json};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dc_motor_is_certified_queried_and_deployed() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.engine = Arc::new(CbcEngine);
        s.threads = 2;
    })
    .await;
    let id = app.submit(&example("dc-motor")).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "certified", "{job}");
    assert!(job["progress"]["bound"].as_f64().unwrap() < 0.35, "{job}");
    let controller_id = job["controller_id"].as_str().unwrap().to_string();

    let certificate: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&certificate, "Certificate");
    assert_eq!(certificate["verdict"], "certified");
    assert!(certificate["margin"].as_f64().unwrap() > 0.0);

    let weights: Value = app
        .get(&format!("/v1/controllers/{controller_id}/weights"))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&weights, "Weights");
    assert_eq!(weights["input_dim"], 2);

    // The answers lie in the target's input set [-1, 1].
    let body: Value = app
        .post_json(
            &format!("/v1/controllers/{controller_id}/control"),
            &json!({"xs": [[0.0, 0.0], [0.05, -0.01], [-0.1, 0.02]]}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    for u in body["us"].as_array().unwrap() {
        let u = u[0].as_f64().unwrap();
        assert!((-1.0..=1.0).contains(&u), "{body}");
    }
    let response = app
        .post_json(
            &format!("/v1/controllers/{controller_id}/control"),
            &json!({"x": [0.9, 0.0]}),
        )
        .await;
    assert_problem(response, 422).await;

    let response = app
        .put_json(
            "/v1/deployments/motor",
            &json!({"controller_id": controller_id}),
        )
        .await;
    assert_eq!(response.status(), 201);
    let through: Value = app
        .post_json(
            "/v1/deployments/motor/control",
            &json!({"x": [0.05, -0.01]}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(through["u"][0], body["us"][1][0]);
    assert_eq!(through["certified"], true);
    assert_eq!(through["verdict"], "certified");
    app.stop().await;
}

/// The real engine on a job whose verdict rests on a declared `L_B`: the
/// service calls it what it is, deploys it only by opt-in, and every
/// `/control` answer says so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_declared_constant_gives_a_conditional_deployment() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.engine = Arc::new(CbcEngine);
        s.threads = 2;
    })
    .await;
    let id = app.submit(&example("declared-barrier-constant")).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "certified_under_assumptions", "{job}");
    let controller_id = job["controller_id"].as_str().unwrap().to_string();

    let certificate: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&certificate, "Certificate");
    assert_eq!(certificate["verdict"], "certified_under_assumptions");
    let assumptions = certificate["assumptions"].clone();
    assert_eq!(assumptions[0]["constant"], "L_B_hull", "{certificate}");

    let refused = app
        .put_json(
            "/v1/deployments/barrier",
            &json!({"controller_id": controller_id}),
        )
        .await;
    let problem = assert_problem(refused, 409).await;
    assert_eq!(problem["assumptions"], assumptions);

    let response = app
        .put_json(
            "/v1/deployments/barrier",
            &json!({"controller_id": controller_id, "accept_assumptions": true}),
        )
        .await;
    assert_eq!(response.status(), 201);
    for path in [
        format!("/v1/controllers/{controller_id}/control"),
        "/v1/deployments/barrier/control".to_string(),
    ] {
        let body: Value = app
            .post_json(&path, &json!({"x": [0.3]}))
            .await
            .json()
            .await
            .unwrap();
        assert_schema(&body, "ControlResponse");
        assert_eq!(body["certified"], false, "{body}");
        assert_eq!(body["verdict"], "certified_under_assumptions");
        assert_eq!(body["assumptions"], json!(["L_B_hull"]));
        let u = body["u"][0].as_f64().unwrap();
        assert!((-1.0..=1.0).contains(&u), "{body}");
    }
    app.stop().await;
}

/// A family of plants through the service: the certificate lists Θ and the
/// robustness scale, the job page shows them, and every `/control` answer
/// (directly and through a deployment) carries the family the controller
/// is certified for.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_family_is_certified_shown_and_carried_by_control() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.engine = Arc::new(CbcEngine);
        s.threads = 2;
    })
    .await;
    let mut doc = example("dc-motor-family");
    doc["certification"] = json!({"robustness": true});
    let id = app.submit(&doc).await;
    let job = app.wait_for(&id, is_terminal).await;
    assert_eq!(job["status"], "certified", "{job}");
    let controller_id = job["controller_id"].as_str().unwrap().to_string();
    let certificate: Value = app
        .get(&format!("/v1/controllers/{controller_id}/certificate"))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&certificate, "Certificate");
    let family = &certificate["family"];
    assert_eq!(family["parameters"][1]["name"], "R", "{family}");
    assert_eq!(family["parameters"][1]["lower"], 1.14, "{family}");
    let statement = family["robustness"]["statement"].as_str().unwrap();

    let page = app.get(&format!("/jobs/{id}")).await.text().await.unwrap();
    assert!(page.contains("<table id=\"family\">"), "{page}");
    assert!(
        page.contains("<td>R</td><td>1.14</td><td>1.26</td>"),
        "{page}"
    );
    assert!(
        page.contains("id=\"robustness\"") && page.contains(statement),
        "{page}"
    );

    let body: Value = app
        .post_json(
            &format!("/v1/controllers/{controller_id}/control"),
            &json!({"x": [0.05, -0.01]}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(body["family"]["parameters"], family["parameters"], "{body}");
    let response = app
        .put_json(
            "/v1/deployments/motor-fleet",
            &json!({"controller_id": controller_id}),
        )
        .await;
    assert_eq!(response.status(), 201);
    let through: Value = app
        .post_json(
            "/v1/deployments/motor-fleet/control",
            &json!({"x": [0.05, -0.01]}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(through["family"], body["family"], "{through}");
    app.stop().await;
}
