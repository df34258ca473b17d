//! An upgrade meets old data: a SQLite database written by the last release,
//! 0.2.0 (`tests/fixtures/release-0.2.0/`, made by the script there with
//! that release's binary: jobs in every state it knows, a job running and
//! one queued as a SIGKILL left them, two controllers, two deployments).
//! This binary migrates it, keeps every job's status, answers `/control` bit
//! for bit as 0.2.0 did, verifies every controller and finishes the running
//! and the queued job. And a database migrated by a newer release is
//! refused with a message that names both versions.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cbc_transfer::service::store::MIGRATOR;
use serde_json::{Value, json};

use super::{client_with_timeout, get_json, get_text, wait_verdict};
use crate::support::binary::{BIN, free_port, start_logged};
use crate::support::is_terminal;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/release-0.2.0")
        .join(name)
}

fn expected() -> Value {
    let text = std::fs::read_to_string(fixture("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// The `us` of an answer as the bits of each number.
fn bits(us: &Value) -> Vec<Vec<u64>> {
    us.as_array()
        .unwrap()
        .iter()
        .map(|u| {
            let row = u.as_array().unwrap();
            row.iter().map(|v| v.as_f64().unwrap().to_bits()).collect()
        })
        .collect()
}

async fn control_batch(client: &reqwest::Client, url: &str, states: &Value) -> Value {
    let response = client
        .post(url)
        .json(&json!({ "xs": states }))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200, "{url}");
    response.json::<Value>().await.unwrap()["us"].clone()
}

/// `cbc-transfer verify` on what the service holds for `controller`.
async fn verify(client: &reqwest::Client, base: &str, job: &str, controller: &str, dir: &Path) {
    let mut files = Vec::new();
    for (name, path) in [
        ("job", format!("/v1/jobs/{job}/document")),
        ("weights", format!("/v1/controllers/{controller}/weights")),
        (
            "certificate",
            format!("/v1/controllers/{controller}/certificate"),
        ),
    ] {
        let text = get_text(client, &format!("{base}{path}")).await;
        let file = dir.join(format!("{controller}-{name}.json"));
        std::fs::write(&file, text).unwrap();
        files.push(file);
    }
    let output = Command::new(BIN)
        .arg("verify")
        .arg("--job")
        .arg(&files[0])
        .arg("--controller")
        .arg(&files[1])
        .arg("--certificate")
        .arg(&files[2])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "controller {controller} of 0.2.0 does not verify: {}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}

#[tokio::test]
async fn a_database_of_release_0_2_0_opens_and_a_newer_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cbc.db");
    std::fs::copy(fixture("cbc-transfer-0.2.0.db"), &db).unwrap();
    let expected = expected();
    let server = start_logged(
        &db,
        free_port(),
        &[("RUST_LOG", "info")],
        &dir.path().join("log"),
    );
    let base = server.base.clone();
    let client = client_with_timeout(Duration::from_secs(60));
    assert_eq!(get_json(&client, &format!("{base}/readyz")).await.0, 200);

    // Every controller answers as 0.2.0 did, to the last bit, and verifies.
    let states = &expected["states"];
    let jobs = expected["jobs"].as_object().unwrap();
    for (controller, us) in expected["controllers"].as_object().unwrap() {
        let url = format!("{base}/v1/controllers/{controller}/control");
        assert_eq!(bits(&control_batch(&client, &url, states).await), bits(us));
        let (_, row) = get_json(&client, &format!("{base}/v1/controllers/{controller}")).await;
        let job = row["job_id"].as_str().unwrap();
        verify(&client, &base, job, controller, dir.path()).await;
    }
    for (name, deployment) in expected["deployments"].as_object().unwrap() {
        let (_, row) = get_json(&client, &format!("{base}/v1/deployments/{name}")).await;
        assert_eq!(row["controller_id"], deployment["controller_id"], "{row}");
        assert_eq!(row["revision"], deployment["revision"], "{row}");
        if let Some(us) = deployment.get("us") {
            let url = format!("{base}/v1/deployments/{name}/control");
            assert_eq!(bits(&control_batch(&client, &url, states).await), bits(us));
        }
    }

    // Ended jobs keep their status; the running one resumes from its
    // checkpoint, the queued one runs, and both end with a verdict.
    for (id, job) in jobs {
        let status = job["status"].as_str().unwrap();
        if is_terminal(status) {
            let url = format!("{base}/v1/jobs/{id}");
            assert_eq!(get_json(&client, &url).await.1["status"], status, "{id}");
            continue;
        }
        wait_verdict(&client, &base, id).await;
    }
    let log = server.log_text();
    let resumed: Option<u64> = log.split("resume_from=").nth(1).and_then(|rest| {
        rest.split(|c: char| !c.is_ascii_digit())
            .next()?
            .parse()
            .ok()
    });
    assert!(
        resumed >= Some(500),
        "the running job did not resume:\n{log}"
    );
    drop(server);

    // Every migration of this binary is applied, and it says who applied them.
    let pool = sqlx::SqlitePool::connect(&format!("sqlite:{}", db.display()))
        .await
        .unwrap();
    let applied: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(applied as usize, MIGRATOR.iter().count());
    let version: String = sqlx::query_scalar("SELECT version FROM service_version")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(version, env!("CARGO_PKG_VERSION"));

    // As a newer release would leave it: a migration this binary does not know.
    sqlx::query(
        "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time)
         VALUES (29990101000000, 'from a newer release', 1, x'00', 0)",
    )
    .execute(&pool)
    .await
    .unwrap();
    sqlx::query("UPDATE service_version SET version = '9.1.0'")
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let stderr = refused_to_start(&db);
    assert!(
        stderr.contains("cbc-transfer 9.1.0")
            && stderr.contains(concat!("cbc-transfer ", env!("CARGO_PKG_VERSION")))
            && stderr.contains("29990101000000"),
        "{stderr}"
    );
}

/// `serve` on `db` must exit with an error; its stderr.
fn refused_to_start(db: &Path) -> String {
    let mut child = Command::new(BIN)
        .arg("serve")
        .env("CBC_TRANSFER_BIND", format!("127.0.0.1:{}", free_port()))
        .env("CBC_TRANSFER_DB", db)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            panic!("the server started on a database of a newer release");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let output = child.wait_with_output().unwrap();
    assert!(!output.status.success());
    String::from_utf8_lossy(&output.stderr).into_owned()
}
