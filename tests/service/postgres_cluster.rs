//! Many processes on one Postgres database: the real binary, a real
//! PostgreSQL cluster started by the test itself (see
//! `crate::support::postgres`). Costs about a minute on two cores: each
//! test starts its own cluster (about 2 s) and the queue test trains six
//! small jobs with the real engine.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use crate::support::binary::{Server, free_port, start_with};
use crate::support::postgres::Cluster;
use crate::support::{example, is_terminal, wait_for_job};
use cbc_transfer::service::store::{Database, DatabaseLocation};
use serde_json::{Value, json};
use sqlx::Row;

/// Every table and its columns, as `(table, column)` pairs.
async fn sqlite_columns(path: &std::path::Path) -> BTreeSet<(String, String)> {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite:{}", path.display()))
        .await
        .unwrap();
    let rows = sqlx::query(
        "SELECT m.name AS t, p.name AS c FROM sqlite_master m JOIN pragma_table_info(m.name) p
         WHERE m.type = 'table' AND m.name NOT LIKE 'sqlite_%' AND m.name NOT LIKE '_sqlx%'",
    )
    .fetch_all(&pool)
    .await
    .unwrap();
    pool.close().await;
    let mut columns: BTreeSet<(String, String)> =
        rows.iter().map(|r| (r.get("t"), r.get("c"))).collect();
    // SQLite's implicit rowid is the controllers' paging cursor; Postgres
    // spells it as a column.
    columns.insert(("controllers".into(), "rowid".into()));
    columns
}

async fn postgres_columns(url: &str) -> BTreeSet<(String, String)> {
    let pool = sqlx::PgPool::connect(url).await.unwrap();
    let rows = sqlx::query(
        "SELECT table_name::text AS t, column_name::text AS c FROM information_schema.columns
         WHERE table_schema = 'public' AND table_name NOT LIKE '\\_sqlx%'",
    )
    .fetch_all(&pool)
    .await
    .unwrap();
    pool.close().await;
    rows.iter().map(|r| (r.get("t"), r.get("c"))).collect()
}

#[tokio::test]
async fn both_engines_migrate_to_the_same_tables_and_columns() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let url = cluster.create_database("schema").await;
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("cbc.db");
    for location in [DatabaseLocation::Sqlite(file.clone()), url.parse().unwrap()] {
        Database::open(&location).await.unwrap().close().await;
    }
    let sqlite = sqlite_columns(&file).await;
    let postgres = postgres_columns(&url).await;
    assert!(sqlite.contains(&("jobs".into(), "run_checkpoints".into())));
    assert_eq!(
        sqlite.symmetric_difference(&postgres).collect::<Vec<_>>(),
        Vec::<&(String, String)>::new(),
        "columns in only one of the two schemas"
    );
}

/// A job of the real engine that trains for a few seconds on a shared
/// machine: from the random start (the warm start would certify the motor
/// before the first step), with the first certificate check after 1 500
/// iterations.
fn small_job(index: usize) -> Value {
    let mut doc = example("dc-motor");
    doc["name"] = json!(format!("fleet job {index}"));
    doc["training"] =
        json!({ "check_every": 1500, "max_iterations": 6000, "seed": index, "warm_start": "none" });
    doc
}

async fn submit(client: &reqwest::Client, base: &str, doc: &Value) -> String {
    let response = client
        .post(format!("{base}/v1/jobs"))
        .json(doc)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 202, "{}", response.text().await.unwrap());
    response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

async fn get_json(client: &reqwest::Client, url: &str) -> (u16, Value) {
    let response = client.get(url).send().await.unwrap();
    let status = response.status().as_u16();
    (status, response.json().await.unwrap_or(Value::Null))
}

/// `cbc_jobs_finished_total` of one process, over all statuses.
async fn jobs_finished_here(client: &reqwest::Client, base: &str) -> u64 {
    let text = client
        .get(format!("{base}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .filter(|l| l.starts_with("cbc_jobs_finished_total"))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum::<f64>() as u64
}

async fn count_running(client: &reqwest::Client, base: &str) -> usize {
    let (_, list) = get_json(client, &format!("{base}/v1/jobs?status=running")).await;
    list["items"].as_array().map_or(0, Vec::len)
}

/// Three processes, one worker each: the jobs spread over them; one is
/// killed while all three train; its job is taken back after the lease and
/// finished elsewhere; every job ends with exactly one controller.
#[tokio::test]
async fn three_processes_share_the_queue_and_lose_nothing_to_a_kill() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let url = cluster.create_database("fleet").await;
    let envs = [("CBC_TRANSFER_LEASE_S", "3")];
    let mut servers: Vec<Server> = (0..3)
        .map(|_| start_with(&url, free_port(), &envs))
        .collect();
    let client = reqwest::Client::new();
    let mut ids = Vec::new();
    for index in 0..6 {
        // Submitted through every process in turn: any of them takes jobs.
        let base = &servers[index % 3].base;
        ids.push(submit(&client, base, &small_job(index)).await);
    }

    // One worker per process and three jobs running: each process trains one.
    let started = Instant::now();
    while count_running(&client, &servers[0].base).await < 3 {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "three jobs never ran at once"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut killed = servers.remove(1);
    let finished_before_kill = jobs_finished_here(&client, &killed.base).await;
    killed.child.kill().unwrap(); // SIGKILL
    killed.child.wait().unwrap();

    let base = servers[0].base.clone();
    let mut controllers = BTreeSet::new();
    for id in &ids {
        let job = wait_for_job(&client, &base, id, Duration::from_secs(300), is_terminal).await;
        assert!(
            job["status"] == "certified" || job["status"] == "not_certified",
            "{job}"
        );
        let controller_id = job["controller_id"].as_str().unwrap().to_string();
        let certificate = format!("{base}/v1/controllers/{controller_id}/certificate");
        assert_eq!(get_json(&client, &certificate).await.0, 200, "{job}");
        controllers.insert(controller_id);
    }
    assert_eq!(controllers.len(), ids.len(), "two jobs share a controller");

    // Nothing duplicated: one controller row per job, and the killed run's
    // job was claimed exactly twice.
    let pool = sqlx::PgPool::connect(&url).await.unwrap();
    let per_job: Vec<(String, i64)> =
        sqlx::query_as("SELECT job_id, COUNT(*) FROM controllers GROUP BY job_id")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert_eq!(per_job.len(), ids.len());
    assert!(per_job.iter().all(|(_, n)| *n == 1), "{per_job:?}");
    let attempts: BTreeMap<String, i64> = sqlx::query_as("SELECT id, attempts FROM jobs")
        .fetch_all(&pool)
        .await
        .unwrap()
        .into_iter()
        .collect();
    pool.close().await;
    let retried = attempts.values().filter(|a| **a == 2).count();
    assert_eq!(
        retried, 1,
        "exactly the killed run's job runs twice: {attempts:?}"
    );
    assert!(
        attempts.values().all(|a| (1..=2).contains(a)),
        "{attempts:?}"
    );

    // The survivors finished the rest between them, and both took part.
    let mut finished = Vec::new();
    for server in &servers {
        finished.push(jobs_finished_here(&client, &server.base).await);
    }
    let rest = ids.len() as u64 - finished_before_kill;
    assert_eq!(finished.iter().sum::<u64>(), rest, "{finished:?}");
    assert!(finished.iter().all(|n| *n >= 1), "{finished:?}");
}

async fn control_deployment(client: &reqwest::Client, base: &str, name: &str) -> (u16, Value) {
    let response = client
        .post(format!("{base}/v1/deployments/{name}/control"))
        .json(&json!({ "x": [0.0, 0.0] }))
        .send()
        .await
        .unwrap();
    let status = response.status().as_u16();
    (status, response.json().await.unwrap_or(Value::Null))
}

/// Poll `base` until deployment `name` answers with `controller_id`.
async fn wait_for_controller(
    client: &reqwest::Client,
    base: &str,
    name: &str,
    controller_id: &str,
) {
    let started = Instant::now();
    loop {
        let (status, body) = control_deployment(client, base, name).await;
        if status == 200 && body["controller_id"] == controller_id {
            return;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "{base} never answered with {controller_id}: {status} {body}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn deploy(client: &reqwest::Client, base: &str, name: &str, controller_id: &str) {
    let response = client
        .put(format!("{base}/v1/deployments/{name}"))
        .json(&json!({ "controller_id": controller_id }))
        .send()
        .await
        .unwrap();
    assert!(
        response.status().is_success(),
        "{}",
        response.text().await.unwrap()
    );
}

/// A process with no workers follows deployments made through another, the
/// other follows those made through it (a rollback too), neither goes back
/// to an older controller, an `If-Match` made stale by the other is refused, and once the database is gone the replica refuses deployment
/// queries instead of serving what may have been replaced.
#[tokio::test]
async fn a_deployment_change_reaches_a_control_replica() {
    let Some(mut cluster) = Cluster::start() else {
        return;
    };
    let url = cluster.create_database("replica").await;
    let trainer = start_with(&url, free_port(), &[]);
    let replica = start_with(&url, free_port(), &[("CBC_TRANSFER_CONTROL_ONLY", "true")]);
    let client = reqwest::Client::new();
    let mut controllers = Vec::new();
    for index in 0..2 {
        let mut doc = small_job(index);
        doc["training"]["check_every"] = json!(500);
        // Submitted to the replica: it queues, the trainer trains.
        let id = submit(&client, &replica.base, &doc).await;
        let job = wait_for_job(
            &client,
            &replica.base,
            &id,
            Duration::from_secs(300),
            is_terminal,
        )
        .await;
        assert_eq!(job["status"], "certified", "{job}");
        controllers.push(job["controller_id"].as_str().unwrap().to_string());
    }
    assert_eq!(jobs_finished_here(&client, &replica.base).await, 0);

    deploy(&client, &trainer.base, "arm", &controllers[0]).await;
    wait_for_controller(&client, &replica.base, "arm", &controllers[0]).await;
    deploy(&client, &replica.base, "arm", &controllers[1]).await;
    wait_for_controller(&client, &trainer.base, "arm", &controllers[1]).await;
    for _ in 0..20 {
        let (status, body) = control_deployment(&client, &replica.base, "arm").await;
        assert_eq!(
            (status, body["controller_id"].as_str()),
            (200, Some(&*controllers[1]))
        );
    }
    // A rollback through one process reaches the other, and a change
    // against a revision another process has replaced is refused there.
    let response = client
        .post(format!("{}/v1/deployments/arm/rollback", trainer.base))
        .header("if-match", "\"2\"")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200, "{}", response.text().await.unwrap());
    wait_for_controller(&client, &replica.base, "arm", &controllers[0]).await;
    let stale = client
        .put(format!("{}/v1/deployments/arm", replica.base))
        .header("if-match", "\"2\"")
        .json(&json!({ "controller_id": controllers[1] }))
        .send()
        .await
        .unwrap();
    assert_eq!(stale.status(), 412);
    let (_, history) = get_json(
        &client,
        &format!("{}/v1/deployments/arm/history", replica.base),
    )
    .await;
    let actions: Vec<(&str, &str)> = history["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e["action"].as_str().unwrap(),
                e["to_controller_id"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        actions,
        [
            ("rollback", &*controllers[0]),
            ("deploy", &*controllers[1]),
            ("deploy", &*controllers[0])
        ]
    );

    cluster.stop();
    let started = Instant::now();
    loop {
        let (status, body) = control_deployment(&client, &replica.base, "arm").await;
        if status == 503 {
            assert!(
                body["detail"].as_str().unwrap().contains("deployments"),
                "{body}"
            );
            break;
        }
        assert_eq!(status, 200, "{body}");
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "the replica kept answering without its database"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Controllers never change once stored: asked for by id, it still answers.
    let by_id = format!("{}/v1/controllers/{}/control", replica.base, controllers[1]);
    let response = client
        .post(by_id)
        .json(&json!({ "x": [0.0, 0.0] }))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
}

/// The drone's certificate computed in this process, as one node does.
fn one_node_certificate(doc: &Value) -> Value {
    use cbc_transfer::engine::{self, Job, Limits, Outcome, RunControl};
    let job = Job::from_json(doc, &Limits::default()).unwrap();
    let cancel = std::sync::atomic::AtomicBool::new(false);
    let control = RunControl::quiet(&cancel);
    match engine::transfer(&job, &control).unwrap() {
        Outcome::Finished { certificate, .. } => serde_json::to_value(*certificate).unwrap(),
        Outcome::Cancelled => panic!("not cancelled"),
    }
}

/// Wait until some process holds a shard of a pass, and return who.
async fn first_shard_holder(pool: &sqlx::PgPool) -> String {
    let started = Instant::now();
    loop {
        let running: Option<String> = sqlx::query_scalar(
            "SELECT claimed_by FROM certify_shards
             WHERE status = 'running' AND claimed_by IS NOT NULL LIMIT 1",
        )
        .fetch_optional(pool)
        .await
        .unwrap();
        if let Some(shard) = running {
            return shard;
        }
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "no shard was ever certified"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// A shard a process is about to finish when the test reads its row may be
/// done before the SIGKILL lands, so only the claims still `running` once
/// the process is dead count as killed mid-shard.
type KilledClaim = (String, i64, i64);

/// SIGKILLs a process that holds a shard and returns it with its claims
/// that were still running when it died; when none were, tries the holder
/// of another shard, keeping one process alive to finish the job.
async fn kill_a_holder_mid_shard(
    pool: &sqlx::PgPool,
    servers: &mut Vec<Server>,
) -> (String, Vec<KilledClaim>) {
    while servers.len() > 1 {
        let holder = first_shard_holder(pool).await;
        let victim = servers
            .iter()
            .position(|s| holder.ends_with(&format!(":{}", s.child.id())))
            .unwrap_or_else(|| panic!("{holder} is none of the processes"));
        let mut killed = servers.remove(victim);
        killed.child.kill().unwrap(); // SIGKILL, while it certifies the shard
        killed.child.wait().unwrap();
        let in_flight: Vec<KilledClaim> = sqlx::query_as(
            "SELECT pass, number, attempts FROM certify_shards
             WHERE status = 'running' AND claimed_by = $1",
        )
        .bind(&holder)
        .fetch_all(pool)
        .await
        .unwrap();
        if !in_flight.is_empty() {
            return (holder, in_flight);
        }
    }
    panic!("every kill came just after its shards finished");
}

/// One large job on three processes: its local pass is cut into shards that
/// all three certify; the process holding a shard is killed with SIGKILL;
/// the shard is claimed again after its lease (and, if the killed process
/// owned the job, the job too, reusing the shards already done), and the
/// certificate equals the one computed on one node: same verdict, bounds
/// and cell counts (a shard counted twice would show in the box count).
/// Costs about 30 s: the drone trained twice, once here and once sharded.
#[tokio::test]
async fn a_sharded_certificate_survives_a_kill_mid_shard_and_equals_one_node() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let url = cluster.create_database("shards").await;
    let envs = [("CBC_TRANSFER_LEASE_S", "3")];
    let mut servers: Vec<Server> = (0..3)
        .map(|_| start_with(&url, free_port(), &envs))
        .collect();
    let client = reqwest::Client::new();
    let doc = example("drone");
    let id = submit(&client, &servers[0].base, &doc).await;

    let pool = sqlx::PgPool::connect(&url).await.unwrap();
    let (holder, in_flight) = kill_a_holder_mid_shard(&pool, &mut servers).await;

    // The killed claims never write; later claims of their shards do.
    let mut claimed_again = false;
    let base = servers[0].base.clone();
    let job = loop {
        for (pass, number, attempt) in &in_flight {
            let row: Option<(i64, String)> = sqlx::query_as(
                "SELECT attempts, status FROM certify_shards WHERE pass = $1 AND number = $2",
            )
            .bind(pass)
            .bind(number)
            .fetch_optional(&pool)
            .await
            .unwrap();
            if let Some((attempts, status)) = &row {
                assert!(
                    *attempts > *attempt || status != "done",
                    "the killed claim of shard {number} wrote"
                );
                claimed_again |= *attempts > *attempt;
            }
        }
        let (_, job) = get_json(&client, &format!("{base}/v1/jobs/{id}")).await;
        if is_terminal(job["status"].as_str().unwrap()) {
            break job;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(job["status"], "certified", "{job}");
    // Two attempts when the killed process owned the job, one otherwise.
    eprintln!(
        "killed {holder} in shards {in_flight:?}; the job took {} attempt(s)",
        job["attempts"]
    );
    let leftover: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM certify_shards")
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    assert!(
        claimed_again || leftover == 0,
        "the shard was never claimed again"
    );

    let controller_id = job["controller_id"].as_str().unwrap();
    let certificate = format!("{base}/v1/controllers/{controller_id}/certificate");
    let (status, sharded) = get_json(&client, &certificate).await;
    assert_eq!(status, 200);
    let one = one_node_certificate(&doc);
    for field in ["verdict", "bound", "bounds", "cells", "e"] {
        assert_eq!(sharded[field], one[field], "{field}");
    }
}
