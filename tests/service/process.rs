//! The real binary: bind refusal, health check, SIGTERM, backup while
//! running, and recovery after SIGKILL.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use crate::support::binary::{BIN, Server, free_port, start_with};
use crate::support::{example, is_terminal, wait_for_job};
use serde_json::{Value, json};

fn start(db: &Path, port: u16) -> Server {
    start_with(db, port, &[])
}

impl Server {
    fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(self.child.id().to_string())
            .status()
            .unwrap();
        assert!(status.success());
    }

    /// Wait for the process to exit (bounded generously; not a timing test).
    fn wait(mut self) -> std::process::ExitStatus {
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            if started.elapsed() > Duration::from_secs(60) {
                let _ = self.child.kill();
                panic!("the server did not exit");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn run(args: &[&str], envs: &[(&str, &str)]) -> Output {
    let mut command = Command::new(BIN);
    command.args(args);
    for (k, v) in envs {
        command.env(k, v);
    }
    command.output().expect("the binary runs")
}

async fn submit(client: &reqwest::Client, base: &str, doc: &Value) -> String {
    let response = client
        .post(format!("{base}/v1/jobs"))
        .json(doc)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 202);
    response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

#[test]
fn refuses_a_public_address_without_a_token() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("db.sqlite");
    let output = run(
        &["serve"],
        &[
            ("CBC_TRANSFER_BIND", "0.0.0.0:0"),
            ("CBC_TRANSFER_DB", db.to_str().unwrap()),
        ],
    );
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("refusing to listen"), "{stderr}");
}

/// `serve` with these settings must exit with an error at once; returns its
/// stderr. A server that starts instead is killed and the test fails.
fn refused_to_start(envs: &[(&str, &str)]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(BIN)
        .arg("serve")
        .env("CBC_TRANSFER_BIND", format!("127.0.0.1:{}", free_port()))
        .env("CBC_TRANSFER_DB", dir.path().join("db.sqlite"))
        .envs(envs.iter().copied())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the binary starts");
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            panic!("the server started with {envs:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let output = child.wait_with_output().unwrap();
    assert!(!output.status.success());
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn blank_or_doubly_given_tokens_stop_the_start() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("token");
    std::fs::write(&file, "from-a-file\n").unwrap();
    let file = file.to_str().unwrap();
    let blank_file = dir.path().join("blank");
    std::fs::write(&blank_file, "\n").unwrap();
    let blank_file = blank_file.to_str().unwrap();
    for (envs, expected) in [
        (
            vec![("CBC_TRANSFER_API_TOKEN", "")],
            "CBC_TRANSFER_API_TOKEN is set but empty",
        ),
        (
            vec![("CBC_TRANSFER_API_TOKEN", "  ")],
            "CBC_TRANSFER_API_TOKEN is set but empty",
        ),
        (
            vec![("CBC_TRANSFER_CONTROL_TOKEN", "")],
            "CBC_TRANSFER_CONTROL_TOKEN is set but empty",
        ),
        (
            vec![("CBC_TRANSFER_API_TOKEN_FILE", blank_file)],
            "CBC_TRANSFER_API_TOKEN is set but empty",
        ),
        (
            vec![
                ("CBC_TRANSFER_API_TOKEN", "t"),
                ("CBC_TRANSFER_API_TOKEN_FILE", file),
            ],
            "not both",
        ),
        (
            vec![("CBC_TRANSFER_CONTROL_TOKEN_FILE", "/nonexistent/token")],
            "/nonexistent/token",
        ),
    ] {
        let stderr = refused_to_start(&envs);
        assert!(stderr.contains(expected), "{envs:?}: {stderr}");
    }
}

#[tokio::test]
async fn tokens_from_files() {
    let dir = tempfile::tempdir().unwrap();
    let api = dir.path().join("api-token");
    std::fs::write(&api, "api-from-file\n").unwrap();
    let control = dir.path().join("control-token");
    std::fs::write(&control, "control-from-file\r\n").unwrap();
    let server = start_with(
        dir.path().join("db.sqlite"),
        free_port(),
        &[
            ("CBC_TRANSFER_API_TOKEN_FILE", api.to_str().unwrap()),
            ("CBC_TRANSFER_CONTROL_TOKEN_FILE", control.to_str().unwrap()),
        ],
    );
    let client = reqwest::Client::new();
    let jobs = format!("{}/v1/jobs", server.base);
    let status = |request: reqwest::RequestBuilder| async move {
        request.send().await.unwrap().status().as_u16()
    };
    assert_eq!(status(client.get(&jobs)).await, 401);
    assert_eq!(
        status(client.get(&jobs).bearer_auth("api-from-file")).await,
        200
    );
    assert_eq!(
        status(client.get(&jobs).bearer_auth("control-from-file")).await,
        200
    );
    let doc = example("dc-motor");
    assert_eq!(
        status(
            client
                .post(&jobs)
                .bearer_auth("control-from-file")
                .json(&doc)
        )
        .await,
        403
    );
    server.signal("TERM");
    assert!(server.wait().success());
}

#[tokio::test]
async fn healthcheck_sigterm_and_backup_while_running() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("nested/dir/db.sqlite");
    let port = free_port();
    let server = start(&db, port);
    let client = reqwest::Client::new();

    let url = format!("{}/healthz", server.base);
    let output = run(&["healthcheck", "--url", &url], &[]);
    assert!(output.status.success(), "{output:?}");

    let mut doc = example("dc-motor");
    doc["name"] = json!("backed up");
    let id = submit(&client, &server.base, &doc).await;

    // Back up while the server runs (and maybe trains).
    let copy = dir.path().join("backup/copy.sqlite");
    let output = run(
        &[
            "backup",
            copy.to_str().unwrap(),
            "--db",
            db.to_str().unwrap(),
        ],
        &[],
    );
    assert!(output.status.success(), "{output:?}");
    // A second backup to the same path is refused rather than overwriting.
    let output = run(
        &[
            "backup",
            copy.to_str().unwrap(),
            "--db",
            db.to_str().unwrap(),
        ],
        &[],
    );
    assert!(!output.status.success());

    server.signal("TERM");
    let status = server.wait();
    assert!(
        status.success(),
        "SIGTERM ends the server cleanly: {status:?}"
    );
    let output = run(&["healthcheck", "--url", &url], &[]);
    assert!(
        !output.status.success(),
        "nothing answers after the shutdown"
    );

    // Restore: the copy is a complete database.
    let restored = dir.path().join("restored.sqlite");
    std::fs::copy(&copy, &restored).unwrap();
    let port = free_port();
    let server = start(&restored, port);
    let response = client
        .get(format!("{}/v1/jobs/{id}", server.base))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let job: Value = response.json().await.unwrap();
    assert_eq!(job["name"], "backed up");
    server.signal("TERM");
    assert!(server.wait().success());
}

/// SIGKILL in the middle of training; the next start takes the job up again
/// and it ends with a certificate. Needs the real engine.
#[tokio::test]
async fn a_killed_server_finishes_its_job_after_restart() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("db.sqlite");
    let client = reqwest::Client::new();
    let server = start(&db, free_port());
    let mut doc = example("dc-motor");
    // A long first stretch of training from the random start (the warm
    // start would certify before the first step), so the kill lands inside it.
    doc["training"] = json!({ "check_every": 3000, "max_iterations": 6000, "warm_start": "none" });
    let id = submit(&client, &server.base, &doc).await;
    wait_for_job(&client, &server.base, &id, Duration::from_secs(120), |s| {
        s == "running"
    })
    .await;
    server.signal("KILL");
    let status = server.wait();
    assert!(!status.success());

    let server = start(&db, free_port());
    let job = wait_for_job(
        &client,
        &server.base,
        &id,
        Duration::from_secs(300),
        is_terminal,
    )
    .await;
    assert!(
        job["status"] == "certified" || job["status"] == "not_certified",
        "{job}"
    );
    assert_eq!(job["attempts"], 2, "{job}");
    let controller_id = job["controller_id"].as_str().unwrap();
    let response = client
        .get(format!(
            "{}/v1/controllers/{controller_id}/certificate",
            server.base
        ))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let certificate: Value = response.json().await.unwrap();
    assert!(certificate["verdict"].is_string());
    server.signal("TERM");
    assert!(server.wait().success());
}

async fn job_state(client: &reqwest::Client, base: &str, id: &str) -> Option<Value> {
    let response = client
        .get(format!("{base}/v1/jobs/{id}"))
        .send()
        .await
        .ok()?;
    response.json().await.ok()
}

/// Operators' kills used to count against the job: the third failed it
/// ("the run stopped without a result 3 times"). A job that saved a
/// checkpoint in each run it lost made progress, so it is resumed however
/// often the server dies.
#[tokio::test]
async fn kills_of_a_job_that_makes_progress_never_fail_it() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("db.sqlite");
    let client = reqwest::Client::new();
    let mut server = start(&db, free_port());
    let mut doc = example("drone");
    // The paper's bound never certifies the drone, so it trains to the end
    // of its budget, with a checkpoint every 300 iterations.
    doc["certification"] = json!({ "method": "paper" });
    doc["training"] = json!({ "check_every": 300, "max_iterations": 6000 });
    let id = submit(&client, &server.base, &doc).await;
    let mut reached = 0;
    for kill in 0..4 {
        let started = Instant::now();
        loop {
            let job = job_state(&client, &server.base, &id).await;
            let iteration = job
                .as_ref()
                .and_then(|j| j["progress"]["iteration"].as_u64())
                .unwrap_or(0);
            if iteration >= reached + 600 {
                reached = iteration;
                break;
            }
            let status = job.as_ref().map(|j| j["status"].clone());
            assert!(
                !job.as_ref()
                    .is_some_and(|j| is_terminal(j["status"].as_str().unwrap())),
                "kill {kill}: the job ended early: {status:?} {job:?}"
            );
            assert!(started.elapsed() < Duration::from_secs(120), "{job:?}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        server.signal("KILL");
        assert!(!server.wait().success());
        server = start(&db, free_port());
    }
    let job = wait_for_job(
        &client,
        &server.base,
        &id,
        Duration::from_secs(300),
        is_terminal,
    )
    .await;
    assert_eq!(job["status"], "not_certified", "{job}");
    assert_eq!(job["attempts"], 5, "{job}");
    server.signal("TERM");
    assert!(server.wait().success());
}

/// The other side of the rule: a job that brings the server down before it
/// saves anything is failed after three such deaths instead of taking the
/// service down for ever.
#[tokio::test]
async fn a_job_that_dies_before_any_checkpoint_fails_after_three_deaths() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("db.sqlite");
    let client = reqwest::Client::new();
    let mut server = start(&db, free_port());
    // The pendulum's source check takes seconds; each kill lands inside it.
    let id = submit(&client, &server.base, &example("pendulum")).await;
    for _ in 0..3 {
        let started = Instant::now();
        loop {
            let job = job_state(&client, &server.base, &id).await;
            if job.as_ref().is_some_and(|j| {
                j["status"] == "running" && j["progress"]["phase"] == "source_check"
            }) {
                break;
            }
            assert!(started.elapsed() < Duration::from_secs(60), "{job:?}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        server.signal("KILL");
        assert!(!server.wait().success());
        server = start(&db, free_port());
    }
    let job = job_state(&client, &server.base, &id).await.unwrap();
    assert_eq!(job["status"], "failed", "{job}");
    assert!(
        job["error"].as_str().unwrap().contains("giving up"),
        "{job}"
    );
    server.signal("TERM");
    assert!(server.wait().success());
}

/// Back-pressure used to be logged as an ERROR ("response failed"), and
/// the text log carried colour codes into files.
#[tokio::test]
async fn back_pressure_is_no_error_and_a_log_file_has_no_colours() {
    let dir = tempfile::tempdir().unwrap();
    let log_path = dir.path().join("server.log");
    let port = free_port();
    let child = Command::new(BIN)
        .arg("serve")
        .env("CBC_TRANSFER_BIND", format!("127.0.0.1:{port}"))
        .env("CBC_TRANSFER_DB", dir.path().join("db.sqlite"))
        .env("CBC_TRANSFER_WORKERS", "0")
        .env("CBC_TRANSFER_MAX_QUEUED_JOBS", "1")
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    let server = Server {
        child,
        base: format!("http://127.0.0.1:{port}"),
    };
    let started = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(started.elapsed() < Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(50));
    }
    let client = reqwest::Client::new();
    let doc = example("dc-motor");
    submit(&client, &server.base, &doc).await;
    let response = client
        .post(format!("{}/v1/jobs", server.base))
        .json(&doc)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 503);
    server.signal("TERM");
    assert!(server.wait().success());
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(log.contains("refused with 503"), "{log}");
    assert!(!log.contains("ERROR"), "{log}");
    assert!(!log.contains('\u{1b}'), "{log:?}");
}

async fn get_json(client: &reqwest::Client, url: String) -> Value {
    let response = client.get(&url).send().await.unwrap();
    assert_eq!(response.status(), 200, "{url}");
    response.json().await.unwrap()
}

/// Wait until some job runs in `phase`; false when every job ended first.
async fn wait_for_phase(client: &reqwest::Client, base: &str, ids: &[String], phase: &str) -> bool {
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(120) {
        let mut all_ended = true;
        for id in ids {
            let Some(job) = job_state(client, base, id).await else {
                all_ended = false;
                continue;
            };
            if job["status"] == "running" && job["progress"]["phase"] == phase {
                return true;
            }
            all_ended &= is_terminal(job["status"].as_str().unwrap_or("queued"));
        }
        if all_ended {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("no job reached {phase} within 120 s");
}

/// The operator's worst day over a queue of jobs: SIGKILL lands in the
/// source check, in training and in the final certificate pass, with a
/// restart after each. Afterwards every job has ended with a verdict (none
/// failed, none lost), each has exactly one controller (none duplicated),
/// and every certificate verifies from files with `cbc-transfer verify`.
#[tokio::test]
async fn sigkill_in_every_phase_over_a_queue_of_jobs_loses_and_duplicates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("db.sqlite");
    let client = reqwest::Client::new();
    let mut server = start(&db, free_port());
    let mut long_training = example("dc-motor");
    long_training["name"] = json!("dc-motor, long training");
    // From the random start: the warm start certifies the motor before any step.
    long_training["training"] =
        json!({ "check_every": 500, "max_iterations": 4000, "warm_start": "none" });
    let docs = [example("pendulum"), long_training, example("dc-motor")];
    let mut ids = Vec::new();
    for doc in &docs {
        ids.push(submit(&client, &server.base, doc).await);
    }
    let mut kills = 0;
    for phase in ["source_check", "training", "certifying"] {
        if !wait_for_phase(&client, &server.base, &ids, phase).await {
            break;
        }
        server.signal("KILL");
        assert!(!server.wait().success());
        kills += 1;
        server = start(&db, free_port());
    }
    assert!(kills >= 2, "the kills must land while jobs run ({kills})");

    let mut controllers = Vec::new();
    for id in &ids {
        let job = wait_for_job(
            &client,
            &server.base,
            id,
            Duration::from_secs(300),
            is_terminal,
        )
        .await;
        let status = job["status"].as_str().unwrap();
        assert!(
            ["certified", "not_certified", "certified_under_assumptions"].contains(&status),
            "{job}"
        );
        controllers.push(job["controller_id"].as_str().unwrap().to_string());
    }
    let listed = get_json(&client, format!("{}/v1/controllers", server.base)).await;
    let listed = listed["items"].as_array().unwrap();
    assert_eq!(
        listed.len(),
        ids.len(),
        "one controller per job: {listed:?}"
    );
    for (id, controller) in ids.iter().zip(&controllers) {
        let base = &server.base;
        let files = [
            ("job.json", format!("{base}/v1/jobs/{id}/document")),
            (
                "controller.json",
                format!("{base}/v1/controllers/{controller}/weights"),
            ),
            (
                "certificate.json",
                format!("{base}/v1/controllers/{controller}/certificate"),
            ),
        ];
        for (name, url) in files {
            let body = get_json(&client, url).await;
            std::fs::write(dir.path().join(name), body.to_string()).unwrap();
        }
        let path = |name: &str| dir.path().join(name).display().to_string();
        let verified = run(
            &[
                "verify",
                "--job",
                &path("job.json"),
                "--controller",
                &path("controller.json"),
                "--certificate",
                &path("certificate.json"),
            ],
            &[],
        );
        assert!(
            verified.status.success(),
            "job {id}: {}",
            String::from_utf8_lossy(&verified.stdout)
        );
    }
    server.signal("TERM");
    assert!(server.wait().success());
}
