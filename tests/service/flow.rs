//! The whole flow with the real engine: the DC motor case study is
//! submitted, trained, certified, queried and deployed.

use crate::support::*;
use serde_json::{Value, json};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dc_motor_is_certified_queried_and_deployed() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), real_engine).await;
    let job = app.run(&example("dc-motor")).await;
    assert_eq!(job["status"], "certified", "{job}");
    assert!(job["progress"]["bound"].as_f64().unwrap() < 0.35, "{job}");
    let controller_id = job["controller_id"].as_str().unwrap().to_string();

    let certificate = app.certificate(&controller_id).await;
    assert_schema(&certificate, "Certificate");
    assert_eq!(certificate["verdict"], "certified");
    assert!(certificate["margin"].as_f64().unwrap() > 0.0);

    let weights = app
        .get_json(&format!("/v1/controllers/{controller_id}/weights"))
        .await;
    assert_schema(&weights, "Weights");
    assert_eq!(weights["input_dim"], 2);

    // The answers lie in the target's input set [-1, 1].
    let states = json!({"xs": [[0.0, 0.0], [0.05, -0.01], [-0.1, 0.02]]});
    let body: Value = app
        .control(&controller_id, &states)
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    for u in body["us"].as_array().unwrap() {
        let u = u[0].as_f64().unwrap();
        assert!((-1.0..=1.0).contains(&u), "{body}");
    }
    let response = app.control(&controller_id, &json!({"x": [0.9, 0.0]})).await;
    assert_problem(response, 422).await;

    assert_eq!(app.deploy("motor", &controller_id).await.status(), 201);
    let through = app.served("motor", &[0.05, -0.01]).await;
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
    let app = spawn_app_in(dir.path(), real_engine).await;
    let (_, controller_id) = app
        .controller_of(
            &example("declared-barrier-constant"),
            "certified_under_assumptions",
        )
        .await;

    let certificate = app.certificate(&controller_id).await;
    assert_schema(&certificate, "Certificate");
    assert_eq!(certificate["verdict"], "certified_under_assumptions");
    let assumptions = certificate["assumptions"].clone();
    assert_eq!(assumptions[0]["constant"], "L_B_hull", "{certificate}");

    let problem = assert_problem(app.deploy("barrier", &controller_id).await, 409).await;
    assert_eq!(problem["assumptions"], assumptions);

    let response = app
        .deploy_accepting_assumptions("barrier", &controller_id)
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

/// Stored weights are checked against their job when a controller is
/// loaded, not trusted because their sha matches the stored certificate:
/// a clamp widened past `Û`, sha and certificate rewritten to match, is
/// refused by `/control` with the field it names.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stored_weights_that_do_not_fit_their_job_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), real_engine).await;
    let (_, controller_id) = app.controller_of(&example("dc-motor"), "certified").await;
    let db_path = app.db_path.clone();
    app.stop().await;

    let pool = sqlx::SqlitePool::connect(&format!("sqlite:{}", db_path.display()))
        .await
        .unwrap();
    let (weights, certificate): (String, String) =
        sqlx::query_as("SELECT weights, certificate FROM controllers WHERE id = ?1")
            .bind(&controller_id)
            .fetch_one(&pool)
            .await
            .unwrap();
    let mut weights: Value = serde_json::from_str(&weights).unwrap();
    weights["output_bounds"]["upper"][0] = json!(5.0);
    let sha = serde_json::from_value::<cbc_transfer::engine::MlpWeights>(weights.clone())
        .unwrap()
        .sha256();
    let mut certificate: Value = serde_json::from_str(&certificate).unwrap();
    certificate["controller_sha256"] = json!(sha);
    sqlx::query(
        "UPDATE controllers SET weights = ?1, certificate = ?2, controller_sha256 = ?3 WHERE id = ?4",
    )
    .bind(weights.to_string())
    .bind(certificate.to_string())
    .bind(&sha)
    .bind(&controller_id)
    .execute(&pool)
    .await
    .unwrap();
    pool.close().await;

    let app = spawn_app_in(dir.path(), real_engine).await;
    let response = app
        .control(&controller_id, &json!({"x": [0.05, -0.01]}))
        .await;
    let problem = assert_problem(response, 422).await;
    assert_eq!(
        problem["problems"][0]["path"], "/output_bounds/upper/0",
        "{problem}"
    );
    app.stop().await;
}

/// A family of plants through the service: the certificate lists Θ and the
/// robustness scale, the job page shows them, and every `/control` answer
/// (directly and through a deployment) carries the family the controller
/// is certified for.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_family_is_certified_shown_and_carried_by_control() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), real_engine).await;
    let mut doc = example("dc-motor-family");
    doc["certification"] = json!({"robustness": true});
    let (id, controller_id) = app.controller_of(&doc, "certified").await;
    let certificate = app.certificate(&controller_id).await;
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
        .control(&controller_id, &json!({"x": [0.05, -0.01]}))
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(body["family"]["parameters"], family["parameters"], "{body}");
    let response = app.deploy("motor-fleet", &controller_id).await;
    assert_eq!(response.status(), 201);
    let through = app.served("motor-fleet", &[0.05, -0.01]).await;
    assert_eq!(through["family"], body["family"], "{through}");
    app.stop().await;
}
