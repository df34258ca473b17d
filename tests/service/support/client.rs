//! A small client of the API, so that a test reads like what it does with
//! the service (`app.submit(&doc)`, `app.wait(&id)`, `app.deploy(name, id)`)
//! rather than like the request it builds. The plain verbs (`get`,
//! `post_json`, …) are here too, for what has no method of its own: a test
//! that checks a status or a header sends the request and reads the answer
//! itself.

use std::time::Duration;

use reqwest::{Method, RequestBuilder, Response};
use serde_json::{Value, json};

use super::{TestApp, assert_schema, is_terminal, job_document, wait_for_job};

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// A request to build further (headers, a token, a body); send it with
    /// [`send`].
    pub fn request(&self, method: Method, path: &str) -> RequestBuilder {
        self.client.request(method, self.url(path))
    }

    pub async fn get(&self, path: &str) -> Response {
        send(self.request(Method::GET, path)).await
    }

    /// The body of a GET as JSON, whatever its status.
    pub async fn get_json(&self, path: &str) -> Value {
        self.get(path).await.json().await.expect("a JSON body")
    }

    pub async fn post_json(&self, path: &str, body: &Value) -> Response {
        send(self.request(Method::POST, path).json(body)).await
    }

    pub async fn put_json(&self, path: &str, body: &Value) -> Response {
        send(self.request(Method::PUT, path).json(body)).await
    }

    pub async fn delete(&self, path: &str) -> Response {
        send(self.request(Method::DELETE, path)).await
    }

    // ----- jobs -----------------------------------------------------------

    /// Submit a job that must be accepted; its id.
    pub async fn submit(&self, doc: &Value) -> String {
        let response = self.post_json("/v1/jobs", doc).await;
        assert_eq!(
            response.status(),
            202,
            "{}",
            response.text().await.unwrap_or_default()
        );
        let body: Value = response.json().await.unwrap();
        assert_schema(&body, "JobAccepted");
        body["id"].as_str().unwrap().to_string()
    }

    /// The job, which must exist.
    pub async fn job(&self, id: &str) -> Value {
        let response = self.get(&format!("/v1/jobs/{id}")).await;
        assert_eq!(response.status(), 200);
        let body: Value = response.json().await.unwrap();
        assert_schema(&body, "Job");
        body
    }

    /// Poll until the job's status satisfies `done` (generous bound: the
    /// machine is shared; this is not a timing assertion).
    pub async fn wait_for(&self, id: &str, done: impl Fn(&str) -> bool) -> Value {
        wait_for_job(&self.client, &self.base, id, Duration::from_secs(120), done).await
    }

    /// The job once it has ended.
    pub async fn wait(&self, id: &str) -> Value {
        self.wait_for(id, is_terminal).await
    }

    /// Submit `doc` and wait for its end: the ended job.
    pub async fn run(&self, doc: &Value) -> Value {
        let id = self.submit(doc).await;
        self.wait(&id).await
    }

    pub async fn cancel(&self, id: &str) -> Response {
        self.post_json(&format!("/v1/jobs/{id}/cancel"), &json!({}))
            .await
    }

    // ----- controllers ----------------------------------------------------

    /// Run `doc`, which must end `status`: its job id and controller id.
    pub async fn controller_of(&self, doc: &Value, status: &str) -> (String, String) {
        let id = self.submit(doc).await;
        let job = self.wait(&id).await;
        assert_eq!(job["status"], status, "{job}");
        (id, job["controller_id"].as_str().unwrap().to_string())
    }

    /// A short scripted job named `name`, certified: its job and controller ids.
    pub async fn certified_controller(&self, name: &str) -> (String, String) {
        self.controller_of(&job_document(name, 20, 10), "certified")
            .await
    }

    pub async fn controller(&self, id: &str) -> Value {
        self.get_json(&format!("/v1/controllers/{id}")).await
    }

    pub async fn certificate(&self, controller_id: &str) -> Value {
        self.get_json(&format!("/v1/controllers/{controller_id}/certificate"))
            .await
    }

    /// `/control` of a controller by id.
    pub async fn control(&self, controller_id: &str, body: &Value) -> Response {
        let path = format!("/v1/controllers/{controller_id}/control");
        self.post_json(&path, body).await
    }

    // ----- deployments ----------------------------------------------------

    /// Deploy `controller_id` under `name`.
    pub async fn deploy(&self, name: &str, controller_id: &str) -> Response {
        let body = json!({ "controller_id": controller_id });
        self.put_json(&format!("/v1/deployments/{name}"), &body)
            .await
    }

    /// Deploy a controller certified under assumptions, accepting them.
    pub async fn deploy_accepting_assumptions(&self, name: &str, controller_id: &str) -> Response {
        let body = json!({ "controller_id": controller_id, "accept_assumptions": true });
        self.put_json(&format!("/v1/deployments/{name}"), &body)
            .await
    }

    /// `/control` through a deployment name.
    pub async fn control_deployment(&self, name: &str, body: &Value) -> Response {
        let path = format!("/v1/deployments/{name}/control");
        self.post_json(&path, body).await
    }

    /// The answer of the deployment `name` for the state `x`.
    pub async fn served(&self, name: &str, x: &[f64]) -> Value {
        let response = self.control_deployment(name, &json!({ "x": x })).await;
        response.json().await.expect("a JSON body")
    }

    // ----- operations -----------------------------------------------------

    /// The Prometheus text of `/metrics`.
    pub async fn metrics(&self) -> String {
        self.get("/metrics").await.text().await.unwrap()
    }
}

pub async fn send(request: RequestBuilder) -> Response {
    request.send().await.expect("the request is sent")
}
