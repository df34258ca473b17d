//! Shared helpers of the service integration tests: an application on a real
//! TCP port with a real SQLite file, a scripted engine, and validation of
//! responses against `openapi.yaml`.

pub mod binary;
pub mod postgres;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use cbc_transfer::engine::model::spec::BoxSpec;
use cbc_transfer::engine::nn::mlp::LayerWeights;
use cbc_transfer::engine::verify::certificate::{
    Assumption, Bounds, Cells, Certificate, Evidence, NextStates, Verdict,
};
use cbc_transfer::engine::verify::history::HistoryPoint;
use cbc_transfer::engine::{
    Checkpoint, EngineError, Job, MlpWeights, Outcome, Phase, Problem, Progress, RunControl,
};
use cbc_transfer::service::{Application, Settings, TransferEngine};
use serde_json::{Value, json};
use tokio::sync::oneshot;

/// A stand-in for the engine whose behaviour the job's name selects:
/// - `fail…`: the source check fails;
/// - otherwise `training.max_iterations` steps of `step` each, a checkpoint
///   every `training.check_every`, cancellable at every step, resuming from
///   a checkpoint; the result is not certified if the name has
///   `uncertified`, certified under one assumption (`L_B_hull`) if it has
///   `assumed`, and certified otherwise.
///
/// The controller is `u = clamp(x1 + … + xn, U)` for each input, so tests
/// can check `/control` answers exactly.
pub struct ScriptedEngine {
    pub step: Duration,
}

impl TransferEngine for ScriptedEngine {
    fn transfer(&self, job: &Job, run: &RunControl) -> Result<Outcome, EngineError> {
        let name = &job.spec().name;
        if name.starts_with("fail") {
            return Err(EngineError::SourceCheckFailed(vec![Problem {
                path: "/initial_set".into(),
                message: "condition (1) fails on 3 cells; worst B = 0.2 at [0, 0]".into(),
            }]));
        }
        let max = job.spec().training.max_iterations;
        let every = job.spec().training.check_every.max(1);
        let resumed_from = run.resume.as_ref().map(|c| c.iteration);
        let start = resumed_from.unwrap_or(0);
        let eta = job.spec().barrier.eta;
        let progress = |iteration: u64| Progress {
            phase: Phase::Training,
            iteration,
            max_iterations: max,
            loss: Some(1.0 / (1.0 + iteration as f64)),
            e: Some(0.01),
            bound: Some(eta / 2.0),
            eta,
            elapsed_s: iteration as f64 * self.step.as_secs_f64(),
            fraction: Some(iteration as f64 / max as f64),
            simulator: None,
        };
        for iteration in start + 1..=max {
            if run.cancel.load(Ordering::Relaxed) {
                (run.on_checkpoint)(&checkpoint(iteration - 1));
                return Ok(Outcome::Cancelled);
            }
            std::thread::sleep(self.step);
            (run.on_progress)(&progress(iteration));
            if iteration % every == 0 {
                (run.on_checkpoint)(&checkpoint(iteration));
            }
        }
        let controller = sum_controller(job);
        let verdict = if name.contains("uncertified") {
            Verdict::NotCertified
        } else if name.contains("assumed") {
            Verdict::CertifiedUnderAssumptions
        } else {
            Verdict::Certified
        };
        Ok(Outcome::Finished {
            certificate: Box::new(certificate(job, &controller, verdict, resumed_from)),
            controller,
        })
    }
}

fn checkpoint(iteration: u64) -> Checkpoint {
    Checkpoint {
        iteration,
        params: vec![0.5; 4],
        adam_m: vec![0.0; 4],
        adam_v: vec![0.0; 4],
        rng_state: vec![1, 2, 3],
        best: None,
        elapsed_s: 0.0,
        history: vec![HistoryPoint {
            iteration,
            loss: Some(1.0 / (1.0 + iteration as f64)),
            e: Some(0.01),
            bound: Some(0.05),
        }],
        source: None,
    }
}

fn sum_controller(job: &Job) -> MlpWeights {
    let m = job.m_target();
    MlpWeights {
        input_dim: job.n(),
        output_dim: m,
        activation: "relu".into(),
        layers: vec![LayerWeights {
            weights: vec![vec![1.0; job.n()]; m],
            biases: vec![0.0; m],
        }],
        output_bounds: Some(BoxSpec {
            lower: job.target_input().lo.clone(),
            upper: job.target_input().hi.clone(),
        }),
    }
}

/// The assumption of a scripted `certified_under_assumptions` verdict.
pub fn scripted_assumption() -> Assumption {
    Assumption {
        constant: "L_B_hull".into(),
        path: "/barrier/lipschitz".into(),
        value: 2.5,
        evidence: Evidence {
            pairs: 4096,
            max_quotient: 2.25,
            witness: [vec![0.1, -0.05], vec![0.125, -0.05]],
        },
    }
}

fn certificate(
    job: &Job,
    controller: &MlpWeights,
    verdict: Verdict,
    resumed_from: Option<u64>,
) -> Certificate {
    let eta = job.spec().barrier.eta;
    let bound = if verdict == Verdict::NotCertified {
        eta * 2.0
    } else {
        eta / 2.0
    };
    let assumptions = if verdict == Verdict::CertifiedUnderAssumptions {
        vec![scripted_assumption()]
    } else {
        vec![]
    };
    Certificate {
        verdict,
        method: "local".into(),
        condition: json!("invariance"),
        eta,
        bound,
        margin: eta - bound,
        bounds: Bounds {
            paper: 10.0,
            mismatch: 1.0,
            local: Some(bound),
        },
        e: 0.01,
        eps: job.spec().eps,
        cells: Cells {
            total: 100,
            relevant: 40,
            refined: 2,
            boxes_evaluated: 48,
        },
        bound_form: "scripted".into(),
        lipschitz: serde_json::Map::new(),
        source_check: json!({"ok": true}),
        next_states: NextStates {
            inside_state_set: true,
            method: "scripted".into(),
        },
        worst_cell: None,
        rounding: "1e-12 relative".into(),
        reason: None,
        assumptions,
        warnings: vec![],
        tightening: None,
        simulator: None,
        simulation: None,
        training: json!({ "resumed_from": resumed_from }),
        history: checkpoint(job.spec().training.max_iterations).history,
        map: None,
        controller_sha256: controller.sha256(),
        job_sha256: job.sha256().to_string(),
        version: "scripted".into(),
    }
}

/// The dc-motor case with a short scripted training.
pub fn job_document(name: &str, iterations: u64, check_every: u64) -> Value {
    let mut doc = example("dc-motor");
    doc["name"] = json!(name);
    doc["training"] = json!({ "max_iterations": iterations, "check_every": check_every });
    doc
}

pub fn example(name: &str) -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("examples/{name}.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("example parses")
}

pub struct TestApp {
    pub base: String,
    pub addr: SocketAddr,
    pub client: reqwest::Client,
    pub db_path: PathBuf,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

pub fn settings_in(dir: &Path) -> Settings {
    let mut settings = Settings::new("127.0.0.1:0".parse().unwrap(), dir.join("data/cbc.db"));
    settings.threads = 1;
    settings.shutdown_timeout = Duration::from_secs(10);
    settings.engine = Arc::new(ScriptedEngine {
        step: Duration::from_millis(2),
    });
    settings
}

/// An application with the scripted engine on a database in `dir`.
pub async fn spawn_app_in(dir: &Path, configure: impl FnOnce(&mut Settings)) -> TestApp {
    let mut settings = settings_in(dir);
    configure(&mut settings);
    spawn_with(settings).await
}

pub async fn spawn_with(settings: Settings) -> TestApp {
    let db_path = settings
        .database
        .sqlite_file()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let app = Application::build(settings)
        .await
        .expect("the application builds");
    let addr = app.local_addr();
    let (stop, stopped) = oneshot::channel::<()>();
    let task = tokio::spawn(app.run_until_stopped(async move {
        let _ = stopped.await;
    }));
    TestApp {
        base: format!("http://{addr}"),
        addr,
        client: reqwest::Client::new(),
        db_path,
        stop: Some(stop),
        task,
    }
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Graceful stop; returns when the application has fully stopped.
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        (&mut self.task)
            .await
            .expect("the application task joins")
            .expect("the application stops cleanly");
    }

    pub async fn get(&self, path: &str) -> reqwest::Response {
        self.client.get(self.url(path)).send().await.expect("GET")
    }

    pub async fn post_json(&self, path: &str, body: &Value) -> reqwest::Response {
        self.client
            .post(self.url(path))
            .json(body)
            .send()
            .await
            .expect("POST")
    }

    pub async fn put_json(&self, path: &str, body: &Value) -> reqwest::Response {
        self.client
            .put(self.url(path))
            .json(body)
            .send()
            .await
            .expect("PUT")
    }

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
}

pub async fn wait_for_job(
    client: &reqwest::Client,
    base: &str,
    id: &str,
    limit: Duration,
    done: impl Fn(&str) -> bool,
) -> Value {
    let started = Instant::now();
    loop {
        if let Ok(response) = client.get(format!("{base}/v1/jobs/{id}")).send().await
            && let Ok(body) = response.json::<Value>().await
        {
            if body["status"].as_str().is_some_and(&done) {
                return body;
            }
            if started.elapsed() > limit {
                panic!("job {id} did not reach the expected status: {body}");
            }
        }
        assert!(started.elapsed() < limit, "job {id}: no answer from {base}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

pub fn is_terminal(status: &str) -> bool {
    !matches!(status, "queued" | "running")
}

pub fn openapi() -> &'static Value {
    static SPEC: OnceLock<Value> = OnceLock::new();
    SPEC.get_or_init(|| {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi.yaml");
        let text = std::fs::read_to_string(path).expect("openapi.yaml is readable");
        serde_yaml::from_str(&text).expect("openapi.yaml parses")
    })
}

/// Validate `instance` against `#/components/schemas/<schema>`.
pub fn assert_schema(instance: &Value, schema: &str) {
    let root = json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$ref": format!("#/components/schemas/{schema}"),
        "components": openapi()["components"],
    });
    let validator = jsonschema::validator_for(&root).expect("the schema compiles");
    let errors: Vec<String> = validator
        .iter_errors(instance)
        .map(|e| format!("{} at {}", e, e.instance_path))
        .collect();
    assert!(
        errors.is_empty(),
        "{schema} does not match {instance}:\n{}",
        errors.join("\n")
    );
}

/// A problem+json response with this status; returns its body.
pub async fn assert_problem(response: reqwest::Response, status: u16) -> Value {
    assert_eq!(response.status(), status);
    assert_eq!(
        response.headers()["content-type"].to_str().unwrap(),
        "application/problem+json"
    );
    let body: Value = response.json().await.unwrap();
    assert_schema(&body, "Problem");
    assert_eq!(body["status"], status);
    body
}
