//! Controllers through the API, with the scripted engine on a real listener
//! and SQLite file: the whole way from a job to `/control` by id and by a
//! deployment name, the immutable documents and exports, a job's history,
//! and listing controllers with their filters.

use std::collections::BTreeSet;

use crate::support::*;
use reqwest::Method;
use serde_json::{Value, json};

#[tokio::test]
async fn whole_flow_with_scripted_engine() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (job_id, controller_id) = app.certified_controller("motor").await;

    let job = app.job(&job_id).await;
    assert_eq!(job["progress"]["iteration"], 20);
    assert_eq!(job["attempts"], 1);

    let response = app.get(&format!("/v1/controllers/{controller_id}")).await;
    assert_eq!(response.status(), 200);
    let controller: Value = response.json().await.unwrap();
    assert_schema(&controller, "Controller");
    assert_eq!(controller["certified"], true);
    assert_eq!(controller["job_id"], job_id.as_str());

    let certificate = app.certificate(&controller_id).await;
    assert_schema(&certificate, "Certificate");
    assert_eq!(certificate["verdict"], "certified");

    let weights = app
        .get_json(&format!("/v1/controllers/{controller_id}/weights"))
        .await;
    assert_schema(&weights, "Weights");

    // u = clamp(x1 + x2, [-1, 1]).
    let response = app
        .control(&controller_id, &json!({"x": [0.1, -0.05]}))
        .await;
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "ControlResponse");
    assert!((body["u"][0].as_f64().unwrap() - 0.05).abs() < 1e-12);
    assert_eq!(body["certified"], true);
    assert_eq!(body["verdict"], "certified");
    assert!(body.get("assumptions").is_none(), "{body}");

    let batch = json!({"xs": [[0.1, 0.0], [0.7, 0.1], [-0.7, -0.1]]});
    let body: Value = app
        .control(&controller_id, &batch)
        .await
        .json()
        .await
        .unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(
        body["us"],
        json!([[0.1], [0.7999999999999999], [-0.7999999999999999]])
    );

    // A large batch goes to the blocking pool; same answers.
    let xs: Vec<Value> = (0..500).map(|i| json!([0.001 * i as f64, 0.0])).collect();
    let body: Value = app
        .control(&controller_id, &json!({ "xs": xs }))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(body["us"].as_array().unwrap().len(), 500);

    // Deploy, control through the name.
    let response = app.deploy("motor-1", &controller_id).await;
    assert_eq!(response.status(), 201);
    let deployment: Value = response.json().await.unwrap();
    assert_schema(&deployment, "Deployment");
    assert_eq!(deployment["revision"], 1);

    let response = app
        .control_deployment("motor-1", &json!({"x": [0.2, 0.05]}))
        .await;
    // On SQLite this process makes every change: its snapshot is never behind.
    assert_eq!(response.headers()["snapshot-age"], "0");
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "ControlResponse");
    assert_eq!(body["controller_id"], controller_id.as_str());
    assert_eq!(body["snapshot_age_s"], 0.0);

    // Swap to a second controller: the name follows at once.
    let (_, second) = app.certified_controller("motor v2").await;
    let response = app.deploy("motor-1", &second).await;
    assert_eq!(response.status(), 200);
    let deployment: Value = response.json().await.unwrap();
    assert_eq!(deployment["revision"], 2);
    let body = app.served("motor-1", &[0.2, 0.05]).await;
    assert_eq!(body["controller_id"], second.as_str());

    let list = app.get_json("/v1/deployments").await;
    assert_schema(&list, "DeploymentList");
    assert_eq!(list["items"].as_array().unwrap().len(), 1);
    let one = app.get_json("/v1/deployments/motor-1").await;
    assert_schema(&one, "Deployment");
    app.stop().await;
}

#[tokio::test]
async fn controller_documents_are_immutable_and_exported() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (_, id) = app.certified_controller("exported").await;
    let base = format!("/v1/controllers/{id}");
    let certificate = app.certificate(&id).await;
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
        let url = format!("{base}{path}");
        let response = app.get(&url).await;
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
        let if_none_match =
            |tags: String| send(app.request(Method::GET, &url).header("if-none-match", tags));
        let again = if_none_match(format!("\"other\", {etag}")).await;
        assert_eq!(again.status(), 304, "{path}");
        assert_eq!(again.headers()["etag"], etag.as_str());
        assert!(again.bytes().await.unwrap().is_empty());
        let stale = if_none_match("\"other\"".to_string()).await;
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

    for bad in ["", "?format=pdf", "?format=c&colour=blue"] {
        assert_problem(app.get(&format!("{base}/export{bad}")).await, 400).await;
    }
    assert_problem(app.get("/v1/controllers/nope/export?format=c").await, 404).await;
    assert_problem(app.get("/v1/controllers/nope/weights").await, 404).await;
    app.stop().await;
}

#[tokio::test]
async fn a_jobs_history_outlives_it_and_an_old_certificate_has_no_map() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (job_id, controller_id) = app.certified_controller("motor").await;
    let response = app.get(&format!("/v1/jobs/{job_id}/history")).await;
    assert_eq!(response.status(), 200);
    let history: Value = response.json().await.unwrap();
    assert_schema(&history, "JobHistory");
    // The scripted certificate's history: one check at the last iteration.
    assert_eq!(history["points"][0]["iteration"], 20, "{history}");
    assert_eq!(history["job_id"], job_id.as_str());
    // The certificate's own bound beside the checks' (the scripted
    // certificate states η/2 where its check said 0.05).
    let certificate = app.certificate(&controller_id).await;
    assert_eq!(history["final_bound"], certificate["bound"], "{history}");
    assert_ne!(history["final_bound"], history["points"][0]["bound"]);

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
        let job = app.wait(&id).await;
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
    let page = app.get_json("/v1/controllers?limit=2").await;
    assert_eq!(ids(&page), [jobs[2].1.clone(), jobs[1].1.clone()]);
    let cursor = page["next_cursor"].as_str().unwrap();
    let page = app
        .get_json(&format!("/v1/controllers?limit=2&cursor={cursor}"))
        .await;
    assert_eq!(ids(&page), [jobs[0].1.clone()]);
    assert!(page.get("next_cursor").is_none(), "{page}");

    let page = app.get_json("/v1/controllers?verdict=certified").await;
    assert_eq!(ids(&page), [jobs[2].1.clone(), jobs[0].1.clone()]);
    let page = app.get_json("/v1/controllers?verdict=not_certified").await;
    assert_eq!(ids(&page), [jobs[1].1.clone()]);
    assert_eq!(page["items"][0]["certified"], false);
    let page = app
        .get_json(&format!("/v1/controllers?job_id={}", jobs[0].0))
        .await;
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
    let job = app.run(&document).await;
    let mut shas = Vec::new();
    for controller in [job["controller_id"].as_str().unwrap(), &jobs[0].1] {
        let certificate = app.certificate(controller).await;
        shas.push(certificate["job_sha256"].as_str().unwrap().to_string());
    }
    assert_eq!(shas[0], shas[1]);
    assert_problem(app.get("/v1/jobs/nope/document").await, 404).await;
    app.stop().await;
}
