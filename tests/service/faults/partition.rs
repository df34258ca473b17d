//! A node cut off: its process frozen (SIGSTOP) while it trains a job, past
//! its lease, so that to the database it is gone; another node takes the
//! job over; the frozen one is let go (SIGCONT) and must find its writes
//! refused, drop the job, and leave the certificate to the new owner.

use std::time::Duration;

use sqlx::Row;

use super::{
    client_with_timeout, eventually, get_json, metric, submit, training_job, wait_verdict,
};
use crate::support::binary::{free_port, start_logged};
use crate::support::postgres::Cluster;

#[tokio::test]
async fn a_frozen_node_past_its_lease_loses_its_job_to_another_and_writes_nothing() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let url = cluster.create_database("partition").await;
    let dir = tempfile::tempdir().unwrap();
    let envs = [
        ("CBC_TRANSFER_LEASE_S", "2"),
        ("CBC_TRANSFER_SHARD_MIN_BLOCKS", "0"),
        ("RUST_LOG", "info"),
    ];
    let client = client_with_timeout(Duration::from_secs(30));
    // The first node alone, so that it is the one that claims the job.
    let stale = start_logged(&url, free_port(), &envs, &dir.path().join("stale.log"));
    let doc = training_job("cut off", 8000, 7);
    let id = submit(&client, &stale.base, &doc).await;
    let job_url = format!("{}/v1/jobs/{id}", stale.base);
    // Well into its training, with its progress written under its attempt.
    eventually("the job trains", Duration::from_secs(180), || async {
        let (_, job) = get_json(&client, &job_url).await;
        (job["progress"]["iteration"].as_u64() > Some(500)).then_some(())
    })
    .await;
    let owner = start_logged(&url, free_port(), &envs, &dir.path().join("owner.log"));

    stale.freeze();
    let pool = sqlx::PgPool::connect(&url).await.unwrap();
    eventually(
        "the other node takes the job over",
        Duration::from_secs(60),
        || async {
            let row =
                sqlx::query("SELECT attempts, status::text AS status FROM jobs WHERE id = $1")
                    .bind(&id)
                    .fetch_one(&pool)
                    .await
                    .unwrap();
            let (attempts, status): (i64, String) = (row.get("attempts"), row.get("status"));
            (attempts == 2 && status == "running").then_some(())
        },
    )
    .await;
    stale.thaw();

    // The thawed node notices at its next write and stops the run.
    let lost = r#"cbc_job_run_duration_seconds_count{outcome="lost_lease"}"#;
    eventually(
        "the stale node drops the run",
        Duration::from_secs(60),
        || async { (metric(&client, &stale.base, lost).await == 1.0).then_some(()) },
    )
    .await;
    let job = wait_verdict(&client, &owner.base, &id).await;
    assert_eq!(job["attempts"], 2, "{job}");

    // One controller, stored by the new owner; the stale node finished nothing.
    let controllers: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM controllers WHERE job_id = $1")
        .bind(&id)
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    assert_eq!(controllers, 1);
    let finished = "cbc_jobs_finished_total";
    assert_eq!(metric(&client, &stale.base, finished).await, 0.0);
    assert_eq!(metric(&client, &owner.base, finished).await, 1.0);
    let log = stale.log_text();
    assert!(
        log.contains("lost the lease") || log.contains("write was refused"),
        "the stale node never said it lost the job:\n{log}"
    );
}
