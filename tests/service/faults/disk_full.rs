//! The disk fills: the SQLite database on a small tmpfs (mounted by the
//! test, `size=`), filled by a file while a job trains. Writes are refused
//! with a 503 problem that says so and a log line, reads and `/control`
//! go on, nothing stored is lost or corrupted (`PRAGMA integrity_check`), a
//! backup to the full disk fails and leaves nothing, and once the file is
//! removed the service carries on by itself.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use serde_json::{Value, json};

use super::{
    client_with_timeout, deploy, eventually, get_json, get_text, motor_job, submit, training_job,
    wait_terminal,
};
use crate::support::binary::{BIN, free_port, start_logged};

/// A tmpfs of `size` mounted at `dir`, unmounted on drop.
struct SmallDisk {
    dir: PathBuf,
}

impl SmallDisk {
    /// `None` (after saying why) where mounting is not allowed, unless
    /// `CBC_TRANSFER_REQUIRE_MOUNT` is set (CI, as root), when it fails.
    fn mount(dir: &Path, size: &str) -> Option<SmallDisk> {
        std::fs::create_dir_all(dir).unwrap();
        let output = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output()
            .expect("mount runs");
        if output.status.success() {
            return Some(SmallDisk {
                dir: dir.to_path_buf(),
            });
        }
        let why = String::from_utf8_lossy(&output.stderr);
        assert!(
            std::env::var_os("CBC_TRANSFER_REQUIRE_MOUNT").is_none(),
            "CBC_TRANSFER_REQUIRE_MOUNT is set but a tmpfs cannot be mounted: {why}"
        );
        eprintln!("SKIPPED: cannot mount a tmpfs (needs root): {why}");
        None
    }

    /// Write a file until the disk refuses; returns its path.
    fn fill(&self) -> PathBuf {
        let path = self.dir.join("filler");
        let mut file = std::fs::File::create(&path).unwrap();
        let chunk = vec![0x5a_u8; 64 * 1024];
        loop {
            match file.write(&chunk) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) if e.raw_os_error() == Some(libc::ENOSPC) => break,
                Err(e) => panic!("filling the disk: {e}"),
            }
        }
        // What did not fit in a whole chunk, byte by byte in smaller ones.
        for size in [4096, 512, 1] {
            while file.write_all(&chunk[..size]).is_ok() {}
        }
        path
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.dir).status();
    }
}

/// `PRAGMA integrity_check` through a connection of the test's own.
async fn integrity(db: &Path) -> String {
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .read_only(true);
    let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
    let result: String = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    result
}

async fn put_deployment(
    client: &reqwest::Client,
    base: &str,
    name: &str,
    id: &str,
) -> (u16, Value, bool) {
    let response = client
        .put(format!("{base}/v1/deployments/{name}"))
        .json(&json!({ "controller_id": id }))
        .send()
        .await
        .expect("a write answers on a full disk");
    let status = response.status().as_u16();
    let retry_after = response.headers().contains_key("retry-after");
    (
        status,
        response.json().await.unwrap_or(Value::Null),
        retry_after,
    )
}

#[tokio::test]
async fn a_full_disk_refuses_writes_keeps_what_is_stored_and_recovers_by_itself() {
    let dir = tempfile::tempdir().unwrap();
    let Some(disk) = SmallDisk::mount(&dir.path().join("small"), "24m") else {
        return;
    };
    let db = disk.dir.join("data/cbc.db");
    let envs = [("CBC_TRANSFER_LEASE_S", "5")];
    let server = start_logged(&db, free_port(), &envs, &dir.path().join("server.log"));
    let client = client_with_timeout(Duration::from_secs(60));
    let base = server.base.clone();

    // Stored before the disk fills: a certified job and its deployment.
    let stored = submit(&client, &base, &motor_job("stored before", json!({}))).await;
    let stored_job = wait_terminal(&client, &base, &stored).await;
    assert_eq!(stored_job["status"], "certified", "{stored_job}");
    let controller = stored_job["controller_id"].as_str().unwrap().to_string();
    let certificate_url = format!("{base}/v1/controllers/{controller}/certificate");
    let certificate = get_text(&client, &certificate_url).await;
    deploy(&client, &base, "arm", &controller).await;

    // A job that trains while the disk fills (its progress is written each second).
    let running = submit(&client, &base, &training_job("trains through", 6000, 3)).await;
    eventually("the job trains", Duration::from_secs(180), || async {
        let (_, job) = get_json(&client, &format!("{base}/v1/jobs/{running}")).await;
        (job["progress"]["iteration"].as_u64() > Some(250)).then_some(())
    })
    .await;

    let filler = disk.fill();
    // SQLite reuses space its log already has: writes fail once they need more.
    let mut refused = None;
    for i in 0..5000 {
        let (status, body, retry_after) =
            put_deployment(&client, &base, &format!("fill-{i}"), &controller).await;
        if status != 200 && status != 201 {
            assert_eq!(status, 503, "{body}");
            assert!(retry_after, "a 503 says when to retry");
            refused = Some(body);
            break;
        }
    }
    let refused = refused.expect("a write was refused once the disk was full");
    assert_eq!(
        refused["type"], "urn:cbc-transfer:problem:disk-full",
        "{refused}"
    );
    let detail = refused["detail"].as_str().unwrap();
    assert!(
        detail.contains("disk is full") && detail.contains("intact"),
        "{detail}"
    );
    let log = server.log_text();
    assert!(log.contains("disk is full"), "no log line says so:\n{log}");
    let (status, body) = get_json(&client, &format!("{base}/v1/jobs")).await;
    assert_eq!(status, 200, "reads go on: {body}");
    let response = client
        .post(format!("{base}/v1/deployments/arm/control"))
        .json(&json!({ "x": [0.01, 0.0] }))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200, "/control goes on");

    // A backup to the full disk fails, says why and leaves no file.
    let backup = disk.dir.join("backup.db");
    let output = Command::new(BIN)
        .arg("backup")
        .arg(&backup)
        .arg("--db")
        .arg(&db)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success(),
        "a backup to a full disk succeeded"
    );
    assert!(stderr.contains("full"), "{stderr}");
    assert!(!backup.exists(), "a partial backup was left behind");
    assert_eq!(integrity(&db).await, "ok");

    // Space returns: the service carries on without being touched.
    std::fs::remove_file(filler).unwrap();
    eventually("writes succeed again", Duration::from_secs(60), || async {
        let (status, _, _) = put_deployment(&client, &base, "after", &controller).await;
        (status == 200 || status == 201).then_some(())
    })
    .await;
    let trained = wait_terminal(&client, &base, &running).await;
    assert!(
        trained["status"] == "certified" || trained["status"] == "not_certified",
        "{trained}"
    );
    let later = submit(
        &client,
        &base,
        &motor_job("after the disk was freed", json!({ "seed": 5 })),
    )
    .await;
    assert_eq!(
        wait_terminal(&client, &base, &later).await["status"],
        "certified"
    );
    let again = get_text(&client, &certificate_url).await;
    assert_eq!(again, certificate, "a stored certificate changed");
    assert_eq!(integrity(&db).await, "ok");
    let output = Command::new(BIN)
        .arg("backup")
        .arg(&backup)
        .arg("--db")
        .arg(&db)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    drop(server);
}
