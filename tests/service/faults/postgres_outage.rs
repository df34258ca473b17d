//! Postgres goes away and comes back under two nodes that train, certify
//! shards and answer `/control`: stopped with `pg_ctl stop -m immediate`
//! (a crash: every connection cut) for several seconds, started again,
//! and later restarted with `pg_ctl restart -m immediate`.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use super::{
    client_with_timeout, deploy, eventually, get_json, motor_job, submit, training_job,
    wait_terminal, wait_verdict,
};
use crate::support::binary::{Server, free_port, start_logged};
use crate::support::postgres::Cluster;

/// Every request of the service is bounded by this (the setting)...
const REQUEST_TIMEOUT_S: u64 = 5;
/// ...so one without an answer this long after it was sent has hung.
const HUNG_AFTER: Duration = Duration::from_secs(REQUEST_TIMEOUT_S + 10);
/// How long the database stays down: past the lease, the deployment
/// sync's poll and the 5 s after which the old code refused deployments.
const OUTAGE: Duration = Duration::from_secs(8);

/// Each done write of a shard row is logged beside each insert of the row,
/// by triggers of the test's own: a pass's rows are inserted once (a pass
/// run again after its rows were merged and deleted inserts them again),
/// so a result written twice is two `done` entries without an `insert`
/// between them.
const SHARD_WRITE_LOG: &str = "
CREATE TABLE shard_write_log (seq BIGSERIAL PRIMARY KEY, job_id TEXT, pass TEXT,
                              number BIGINT, event TEXT, attempts BIGINT);
CREATE FUNCTION log_shard_write() RETURNS trigger AS $$
BEGIN
  IF TG_OP = 'INSERT' THEN
    INSERT INTO shard_write_log (job_id, pass, number, event, attempts)
      VALUES (NEW.job_id, NEW.pass, NEW.number, 'insert', NEW.attempts);
  ELSIF NEW.status = 'done' THEN
    INSERT INTO shard_write_log (job_id, pass, number, event, attempts)
      VALUES (NEW.job_id, NEW.pass, NEW.number, 'done', NEW.attempts);
  END IF;
  RETURN NEW;
END $$ LANGUAGE plpgsql;
CREATE TRIGGER shard_written AFTER INSERT OR UPDATE ON certify_shards
  FOR EACH ROW EXECUTE FUNCTION log_shard_write();
";

/// A deployment query; `(status, body, Snapshot-Age header)`.
async fn control_arm(client: &reqwest::Client, base: &str) -> (u16, Value, Option<f64>) {
    let response = client
        .post(format!("{base}/v1/deployments/arm/control"))
        .json(&json!({ "x": [0.01, -0.02] }))
        .send()
        .await
        .unwrap_or_else(|e| panic!("/control on {base} hung or failed: {e}"));
    let status = response.status().as_u16();
    let header = response
        .headers()
        .get("snapshot-age")
        .map(|v| v.to_str().unwrap().parse::<f64>().unwrap());
    (status, response.json().await.unwrap_or(Value::Null), header)
}

/// What the two nodes answered while the database was down.
#[derive(Default, Debug)]
struct Outage {
    readyz_refused: [bool; 2],
    oldest_snapshot_s: f64,
    control_answers: usize,
}

/// Probe both nodes for `OUTAGE`: `/control` through the deployment must
/// answer from the snapshot with its age; `/readyz`, a job read and a
/// submission must be refused with 503, and nothing may hang.
async fn probe_outage(client: &reqwest::Client, nodes: [&Server; 2], job: &str) -> Outage {
    let mut seen = Outage::default();
    let started = Instant::now();
    while started.elapsed() < OUTAGE {
        for (i, node) in nodes.iter().enumerate() {
            let (status, body, header) = control_arm(client, &node.base).await;
            assert_eq!(status, 200, "/control during the outage: {body}");
            let age = body["snapshot_age_s"].as_f64().expect("an age");
            assert_eq!(header, Some(age), "the header and the field agree");
            seen.oldest_snapshot_s = seen.oldest_snapshot_s.max(age);
            seen.control_answers += 1;

            let (status, body) = get_json(client, &format!("{}/readyz", node.base)).await;
            if status == 503 {
                let detail = body["detail"].as_str().unwrap();
                assert!(detail.contains("database unreachable"), "{detail}");
                seen.readyz_refused[i] = true;
            }
            let (status, body) = get_json(client, &format!("{}/v1/jobs/{job}", node.base)).await;
            if status != 200 {
                assert_eq!(status, 503, "{body}");
                assert_eq!(
                    body["type"],
                    "urn:cbc-transfer:problem:database-unavailable"
                );
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    seen
}

async fn wait_ready(client: &reqwest::Client, node: &Server) {
    let url = format!("{}/readyz", node.base);
    eventually("ready again", Duration::from_secs(60), || async {
        (get_json(client, &url).await.0 == 200).then_some(())
    })
    .await;
}

/// Wait until some shard is being certified, and return how many are.
async fn shards_in_flight(pool: &sqlx::PgPool) -> i64 {
    let started = Instant::now();
    loop {
        let running: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM certify_shards WHERE status = 'running'")
                .fetch_one(pool)
                .await
                .unwrap();
        if running > 0 {
            return running;
        }
        assert!(
            started.elapsed() < Duration::from_secs(180),
            "no shard was ever certified"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// Per shard row, its log must alternate insert, done, insert, done…
async fn assert_no_shard_written_twice(pool: &sqlx::PgPool) {
    let log: Vec<(String, String, i64, String)> =
        sqlx::query_as("SELECT job_id, pass, number, event FROM shard_write_log ORDER BY seq")
            .fetch_all(pool)
            .await
            .unwrap();
    let mut last: BTreeMap<(String, String, i64), String> = BTreeMap::new();
    let mut done = 0;
    for (job, pass, number, event) in log {
        let previous = last.insert((job.clone(), pass.clone(), number), event.clone());
        if event == "done" {
            done += 1;
            assert_eq!(
                previous.as_deref(),
                Some("insert"),
                "shard {number} of pass {pass} of job {job} was written twice"
            );
        }
    }
    assert!(done > 0, "no shard result was written at all");
}

#[tokio::test]
async fn postgres_stopped_and_restarted_under_two_nodes_loses_nothing() {
    let Some(mut cluster) = Cluster::start() else {
        return;
    };
    let url = cluster.create_database("outage").await;
    let dir = tempfile::tempdir().unwrap();
    let timeout = REQUEST_TIMEOUT_S.to_string();
    let envs = [
        ("CBC_TRANSFER_LEASE_S", "3"),
        ("CBC_TRANSFER_REQUEST_TIMEOUT_S", timeout.as_str()),
        // Every local pass of the motor is certified in shards.
        ("CBC_TRANSFER_SHARD_MIN_BLOCKS", "1"),
    ];
    let nodes: Vec<Server> = (0..2)
        .map(|i| {
            let log = dir.path().join(format!("node{i}.log"));
            start_logged(&url, free_port(), &envs, &log)
        })
        .collect();
    let client = client_with_timeout(HUNG_AFTER);
    let pool = sqlx::PgPool::connect(&url).await.unwrap();
    sqlx::raw_sql(SHARD_WRITE_LOG).execute(&pool).await.unwrap();

    // A deployment to answer through while the database is away.
    let first = submit(&client, &nodes[0].base, &motor_job("deployed", json!({}))).await;
    let done = wait_terminal(&client, &nodes[0].base, &first).await;
    assert_eq!(done["status"], "certified", "{done}");
    deploy(
        &client,
        &nodes[0].base,
        "arm",
        done["controller_id"].as_str().unwrap(),
    )
    .await;
    for node in &nodes {
        eventually(
            "the deployment reaches both",
            Duration::from_secs(30),
            || async { (control_arm(&client, &node.base).await.0 == 200).then_some(()) },
        )
        .await;
    }

    // Two nodes busy: warm-started jobs whose passes are sharded, and jobs
    // that train for a while.
    let mut ids = vec![first];
    let docs = [
        motor_job("sharded 1", json!({ "seed": 11 })),
        training_job("training 1", 6000, 1),
        motor_job("sharded 2", json!({ "seed": 12 })),
        training_job("training 2", 6000, 2),
    ];
    for (i, doc) in docs.iter().enumerate() {
        ids.push(submit(&client, &nodes[i % 2].base, doc).await);
    }
    let in_flight = shards_in_flight(&pool).await;

    cluster.stop();
    let seen = probe_outage(&client, [&nodes[0], &nodes[1]], &ids[2]).await;
    let (status, body) = {
        let response = client
            .post(format!("{}/v1/jobs", nodes[1].base))
            .json(&docs[0])
            .send()
            .await
            .expect("a submission without its database answers");
        let retry = response.headers().get("retry-after").cloned();
        let status = response.status().as_u16();
        assert!(retry.is_some(), "503 without Retry-After");
        (status, response.json::<Value>().await.unwrap())
    };
    assert_eq!(status, 503, "{body}");
    cluster.start_again();
    eprintln!("outage with {in_flight} shard(s) in flight: {seen:?}");
    assert_eq!(seen.readyz_refused, [true, true], "readyz never said");
    assert!(seen.oldest_snapshot_s > 3.0, "{seen:?}");
    // Ready means ready to answer from deployments read since the
    // database came back: the first ready answer already has a fresh
    // snapshot (read at most 2 s before it, by the sync or by the probe).
    for node in &nodes {
        wait_ready(&client, node).await;
        let (_, _, age) = control_arm(&client, &node.base).await;
        let age = age.expect("an age");
        assert!(age < 3.0, "ready with a snapshot {age} s old");
    }

    // A crash and a restart of the database while the training jobs run.
    cluster.restart_immediately();
    for node in &nodes {
        wait_ready(&client, node).await;
    }

    let base = &nodes[0].base;
    for id in &ids {
        let job = wait_verdict(&client, base, id).await;
        let controller = job["controller_id"].as_str().expect("a controller");
        let certificate = format!("{base}/v1/controllers/{controller}/certificate");
        assert_eq!(get_json(&client, &certificate).await.0, 200);
    }
    let per_job: Vec<(String, i64)> =
        sqlx::query_as("SELECT job_id, COUNT(*) FROM controllers GROUP BY job_id")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert_eq!(per_job.len(), ids.len(), "{per_job:?}");
    assert!(per_job.iter().all(|(_, n)| *n == 1), "{per_job:?}");
    assert_no_shard_written_twice(&pool).await;
    pool.close().await;
    for node in &nodes {
        let log = node.log_text();
        assert!(!log.contains("panicked"), "{log}");
    }
}
