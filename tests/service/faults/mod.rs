//! The parts around the service fail, each caused by the test itself on
//! real processes: Postgres restarts under two nodes (`postgres_outage`), a
//! node is frozen past its lease (`partition`), SQLite's disk fills
//! (`disk_full`), a database of the last release meets this binary
//! (`upgrade`), and load that does not stop (`load`). The suite runs alone
//! with `cargo test --release --test service faults::`.

mod disk_full;
mod load;
mod partition;
mod postgres_outage;
mod upgrade;

use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::support::{example, is_terminal};

/// The DC motor, named `name`, with `training` merged over its own.
pub fn motor_job(name: &str, training: Value) -> Value {
    let mut doc = example("dc-motor");
    doc["name"] = json!(name);
    for (key, value) in training.as_object().expect("an object") {
        doc["training"][key] = value.clone();
    }
    doc
}

/// A motor job that trains from the random start for `iterations` steps
/// and is checked only at their end: the motor is certified at its first
/// check even from a random start (the warm start before any step), so a
/// job that must still be training later cannot check before.
pub fn training_job(name: &str, iterations: u64, seed: u64) -> Value {
    motor_job(
        name,
        json!({ "max_iterations": iterations, "check_every": iterations,
                "seed": seed, "warm_start": "none" }),
    )
}

/// A client whose every request gives up after `limit`: a request that
/// has no answer by then hung.
pub fn client_with_timeout(limit: Duration) -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(limit)
        .build()
        .expect("a client")
}

pub async fn submit(client: &reqwest::Client, base: &str, doc: &Value) -> String {
    let response = client
        .post(format!("{base}/v1/jobs"))
        .json(doc)
        .send()
        .await
        .expect("POST /v1/jobs");
    let status = response.status();
    let body: Value = response.json().await.unwrap_or(Value::Null);
    assert_eq!(status, 202, "{body}");
    body["id"].as_str().unwrap().to_string()
}

pub async fn get_json(client: &reqwest::Client, url: &str) -> (u16, Value) {
    let response = client.get(url).send().await.expect("GET");
    let status = response.status().as_u16();
    (status, response.json().await.unwrap_or(Value::Null))
}

/// Wait until job `id` has ended (a bounded wait: a job that never ends
/// fails the test); its view.
pub async fn wait_terminal(client: &reqwest::Client, base: &str, id: &str) -> Value {
    eventually("the job ends", Duration::from_secs(300), || async {
        let (_, job) = get_json(client, &format!("{base}/v1/jobs/{id}")).await;
        job["status"]
            .as_str()
            .is_some_and(is_terminal)
            .then_some(job)
    })
    .await
}

/// As [`wait_terminal`], for a job that must end with a verdict.
pub async fn wait_verdict(client: &reqwest::Client, base: &str, id: &str) -> Value {
    let job = wait_terminal(client, base, id).await;
    assert!(
        job["status"] == "certified" || job["status"] == "not_certified",
        "{job}"
    );
    job
}

/// The body of a GET that must succeed.
pub async fn get_text(client: &reqwest::Client, url: &str) -> String {
    let response = client.get(url).send().await.expect("GET");
    assert!(
        response.status().is_success(),
        "{url}: {}",
        response.status()
    );
    response.text().await.unwrap()
}

pub async fn deploy(client: &reqwest::Client, base: &str, name: &str, controller_id: &str) {
    let response = client
        .put(format!("{base}/v1/deployments/{name}"))
        .json(&json!({ "controller_id": controller_id }))
        .send()
        .await
        .expect("PUT");
    let status = response.status();
    assert!(status.is_success(), "{}", response.text().await.unwrap());
}

/// The sum of the values of the metric lines of `base` that start with
/// `prefix` (a name, with labels if given).
pub async fn metric(client: &reqwest::Client, base: &str, prefix: &str) -> f64 {
    let text = client
        .get(format!("{base}/metrics"))
        .send()
        .await
        .expect("GET /metrics")
        .text()
        .await
        .unwrap();
    text.lines()
        .filter(|l| l.starts_with(prefix))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// Poll `check` every 50 ms until it returns `Some`, for at most `limit`
/// (generous: the machine is shared; this bounds a hang, it times nothing).
pub async fn eventually<T, F, Fut>(what: &str, limit: Duration, mut check: F) -> T
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Option<T>>,
{
    let started = Instant::now();
    loop {
        if let Some(value) = check().await {
            return value;
        }
        assert!(started.elapsed() < limit, "{what}: not within {limit:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
