//! What survives a stop, a crash and an old schema: data and deployments
//! across a restart, one server per database file, jobs handed back at
//! shutdown and resumed, orphans of a killed process, and a database of the
//! first schema migrated without losing a row.

use std::time::Duration;

use crate::support::*;
use cbc_transfer::service::{Application, Settings};
use serde_json::{Value, json};

#[tokio::test]
async fn data_survive_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let (job_id, controller_id) = app.certified_controller("persistent").await;
    assert_eq!(app.deploy("prod", &controller_id).await.status(), 201);
    let before = app.served("prod", &[0.3, 0.01]).await;
    let certificate = app.certificate(&controller_id).await;
    app.stop().await;

    let app = spawn_app_in(dir.path(), |_| {}).await;
    let job = app.job(&job_id).await;
    assert_eq!(job["status"], "certified");
    assert_eq!(job["controller_id"], controller_id.as_str());
    assert_eq!(app.certificate(&controller_id).await, certificate);
    // The deployment is back in the snapshot without any PUT.
    assert_eq!(app.served("prod", &[0.3, 0.01]).await, before);
    app.stop().await;
}

#[tokio::test]
async fn one_server_per_database() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;
    let second = Application::build(settings_in(dir.path())).await;
    let error = second
        .err()
        .expect("a second server on the same database is refused");
    assert!(
        error.to_string().contains("another cbc-transfer server"),
        "{error}"
    );
    app.stop().await;
}

#[tokio::test]
async fn graceful_shutdown_hands_running_jobs_back_and_they_resume() {
    let dir = tempfile::tempdir().unwrap();
    let slow = |s: &mut Settings| scripted(s, Duration::from_millis(10));
    let app = spawn_app_in(dir.path(), slow).await;
    let id = app.submit(&job_document("interrupted", 400, 20)).await;
    // Wait until at least one checkpoint is behind us.
    loop {
        let job = app.job(&id).await;
        if job["progress"]["iteration"].as_u64().unwrap_or(0) >= 40 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    app.stop().await;

    // Inspect with no workers: handed back, not cancelled, not counted.
    let app = spawn_app_in(dir.path(), |s| s.workers = 0).await;
    let job = app.job(&id).await;
    assert_eq!(job["status"], "queued", "{job}");
    assert_eq!(job["attempts"], 0);
    let stopped_at = job["progress"]["iteration"].as_u64().unwrap();
    assert!(stopped_at >= 40);
    app.stop().await;

    let app = spawn_app_in(dir.path(), slow).await;
    let job = app.wait(&id).await;
    assert_eq!(job["status"], "certified");
    let certificate = app
        .certificate(job["controller_id"].as_str().unwrap())
        .await;
    let resumed_from = certificate["training"]["resumed_from"]
        .as_u64()
        .expect("resumed from a checkpoint");
    assert!(resumed_from >= 20, "{certificate}");
    app.stop().await;
}

/// A crash leaves a job `running`; the next start resumes it from its
/// checkpoint, and gives up on a job with `max_attempts` deaths counted
/// against it.
#[tokio::test]
async fn orphaned_running_jobs_are_recovered_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| s.workers = 0).await;
    let resumable = app.submit(&job_document("crashed once", 60, 10)).await;
    let hopeless = app.submit(&job_document("crashed thrice", 60, 10)).await;
    let db_path = app.db_path.clone();
    app.stop().await;

    // What a killed process leaves behind.
    let pool = sqlx::SqlitePool::connect(&format!("sqlite:{}", db_path.display()))
        .await
        .unwrap();
    let checkpoint = json!({"iteration": 30, "params": [0.5], "adam_m": [0.0], "adam_v": [0.0],
                            "rng_state": [], "best": null, "elapsed_s": 1.0});
    sqlx::query(
        "UPDATE jobs SET status = 'running', attempts = 1, lease_until_ms = 9999999999999,
             checkpoint = ?1 WHERE id = ?2",
    )
    .bind(checkpoint.to_string())
    .bind(&resumable)
    .execute(&pool)
    .await
    .unwrap();
    sqlx::query("UPDATE jobs SET status = 'running', attempts = 3, crashes = 3 WHERE id = ?1")
        .bind(&hopeless)
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;

    let app = spawn_app_in(dir.path(), |_| {}).await;
    let job = app.wait(&resumable).await;
    assert_eq!(job["status"], "certified");
    assert_eq!(job["attempts"], 2);
    let certificate = app
        .certificate(job["controller_id"].as_str().unwrap())
        .await;
    assert_eq!(certificate["training"]["resumed_from"], 30);
    let job = app.job(&hopeless).await;
    assert_eq!(job["status"], "failed");
    assert!(
        job["error"].as_str().unwrap().contains("giving up"),
        "{job}"
    );
    app.stop().await;
}

/// Each row of `table` as the SQL literals of its columns (`quote` keeps
/// `1`, `1.0` and `'1'` apart), sorted.
async fn dump(pool: &sqlx::SqlitePool, table: &str) -> Vec<String> {
    let columns: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
        "SELECT name FROM pragma_table_info(?1) WHERE name NOT IN ({ADDED_LATER}) ORDER BY cid"
    )))
    .bind(table)
    .fetch_all(pool)
    .await
    .unwrap();
    let row = columns
        .iter()
        .map(|c| format!("quote({c})"))
        .collect::<Vec<_>>()
        .join(" || '|' || ");
    let mut rows: Vec<String> =
        sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT {row} FROM {table}")))
            .fetch_all(pool)
            .await
            .unwrap();
    rows.sort();
    rows
}

/// Rows, column definitions (types, NOT NULL, defaults, keys), indexes and
/// the AUTOINCREMENT counter: everything a rebuild of the tables could lose.
/// Columns that migrations after the verdict rebuild add (with defaults):
/// left out of the comparison, checked on their own.
const ADDED_LATER: &str = "'crashes', 'run_checkpoints', 'problems', 'plant', 'plant_label'";

async fn database_contents(pool: &sqlx::SqlitePool) -> Vec<Vec<String>> {
    let mut contents = Vec::new();
    for table in ["jobs", "controllers", "deployments"] {
        contents.push(dump(pool, table).await);
        contents.push(
            sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "SELECT name || ' ' || type || ' ' || \"notnull\" || ' ' ||
                        ifnull(dflt_value, 'no default') || ' ' || pk
                 FROM pragma_table_info(?1) WHERE name NOT IN ({ADDED_LATER}) ORDER BY cid"
            )))
            .bind(table)
            .fetch_all(pool)
            .await
            .unwrap(),
        );
    }
    contents.push(
        sqlx::query_scalar(
            "SELECT name || ' on ' || tbl_name || ': ' || ifnull(sql, 'automatic')
             FROM sqlite_master WHERE type = 'index'
                  AND tbl_name IN ('jobs', 'controllers', 'deployments', '_sqlx_migrations')
             ORDER BY name",
        )
        .fetch_all(pool)
        .await
        .unwrap(),
    );
    contents.push(dump(pool, "sqlite_sequence").await);
    contents
}

/// A database written by the first schema, migrated: every row, column
/// default, index and the paging counter survive, foreign keys still hold,
/// and the widened CHECKs take the new verdict but nothing else.
#[tokio::test]
async fn a_database_of_the_first_schema_keeps_its_data_when_migrated() {
    use cbc_transfer::service::store::MIGRATOR;
    use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("data/cbc.db");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let options = SqliteConnectOptions::new()
        .filename(&path)
        .create_if_missing(true)
        .foreign_keys(true);
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(options.clone())
        .await
        .unwrap();
    let first = MIGRATOR.iter().next().unwrap().version;
    assert!(MIGRATOR.iter().count() > 1, "nothing to migrate");
    MIGRATOR.run_to(first, &pool).await.unwrap();

    let weights = json!({"input_dim": 2, "output_dim": 1, "activation": "relu",
        "layers": [{"weights": [[1.0, 1.0]], "biases": [0.0]}],
        "output_bounds": {"lower": [-1.0], "upper": [1.0]}});
    // The certificates of that schema had no `assumptions`.
    let certificate = |verdict: &str| json!({"verdict": verdict, "bound": 0.1}).to_string();
    sqlx::raw_sql(sqlx::AssertSqlSafe(format!(
        "INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta, attempts,
                           progress, controller_id, created_at, updated_at)
         VALUES ('j1', 'old certified', 'certified', '{{}}', 'aa', 20, 0.35, 1,
                 '{{\"phase\":\"certifying\",\"iteration\":20}}', 'c1',
                 '2026-01-02T03:04:05.678Z', '2026-01-02T03:04:06.789Z');
         INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta, controller_id, error)
         VALUES ('j2', 'old not certified', 'not_certified', '{{}}', 'bb', 5, 0.35, 'c2', NULL);
         INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta, cancel_requested)
         VALUES ('j3', 'old failed', 'failed', '{{}}', 'cc', 5, 0.35, 1);
         INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta, controller_id)
         VALUES ('j6', 'old pendulum', 'certified', '{{}}', 'ff', 5, 0.35, 'c6');
         INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta)
         VALUES ('j4', 'gone', 'cancelled', '{{}}', 'dd', 5, 0.35);
         DELETE FROM jobs WHERE id = 'j4';
         INSERT INTO controllers (id, job_id, verdict, input_dim, output_dim, state_lower,
                                  state_upper, controller_sha256, weights, certificate)
         VALUES ('c1', 'j1', 'certified', 2, 1, '[-0.7,-0.1]', '[0.7,0.1]', 'h1', '{weights}', '{c1}'),
                ('c2', 'j2', 'not_certified', 2, 1, '[-0.7,-0.1]', '[0.7,0.1]', 'h2', '{weights}', '{c2}'),
                ('c6', 'j6', 'certified', 2, 1, '[-0.7,-0.7]', '[0.7,0.7]', 'h6', '{weights}', '{c1}');
         INSERT INTO deployments (name, controller_id, revision) VALUES ('prod', 'c1', 3);",
        c1 = certificate("certified"),
        c2 = certificate("not_certified"),
    )))
    .execute(&pool)
    .await
    .unwrap();
    // The plants of the two certified controllers: the motor's and the pendulum's.
    for (job, case) in [("j1", "dc-motor"), ("j6", "pendulum")] {
        sqlx::query("UPDATE jobs SET spec = ?1 WHERE id = ?2")
            .bind(example(case).to_string())
            .bind(job)
            .execute(&pool)
            .await
            .unwrap();
    }
    let mut before = database_contents(&pool).await;
    pool.close().await;
    // An undeployed name keeps its row without a controller.
    for definition in before.iter_mut().flatten() {
        if definition == "controller_id TEXT 1 no default 0" {
            *definition = "controller_id TEXT 0 no default 0".into();
        }
    }

    let app = spawn_app_in(dir.path(), |s| s.workers = 0).await;
    let pool = SqlitePoolOptions::new()
        .connect_with(options.clone())
        .await
        .unwrap();
    assert_eq!(database_contents(&pool).await, before);
    let added: Vec<i64> = sqlx::query_scalar("SELECT crashes + run_checkpoints FROM jobs")
        .fetch_all(&pool)
        .await
        .unwrap();
    assert_eq!(added, vec![0; 4]);
    let violations: Vec<String> =
        sqlx::query_scalar("SELECT \"table\" FROM pragma_foreign_key_check")
            .fetch_all(&pool)
            .await
            .unwrap();
    assert_eq!(violations, Vec::<String>::new());

    // The old rows, through the API.
    let job = app.job("j1").await;
    assert_eq!(
        (&job["status"], &job["controller_id"]),
        (&json!("certified"), &json!("c1"))
    );
    let controller = app.controller("c2").await;
    assert_schema(&controller, "Controller");
    assert_eq!(controller["verdict"], "not_certified");
    let body = app.served("prod", &[0.25, 0.05]).await;
    assert_schema(&body, "ControlResponse");
    assert_eq!(body["u"], json!([0.3]));
    assert_eq!(body["verdict"], "certified");
    // A deployment older than the history is in it once, as it stands.
    let history = app.get_json("/v1/deployments/prod/history").await;
    assert_schema(&history, "DeploymentHistory");
    assert_eq!(
        history["items"],
        json!([{"revision": 3, "action": "recorded", "from_controller_id": null,
                "to_controller_id": "c1", "changed_by": "migration",
                "changed_at": history["items"][0]["changed_at"]}])
    );
    assert_problem(
        app.post_json("/v1/deployments/prod/rollback", &json!({}))
            .await,
        409,
    )
    .await;
    // A name older than the binding drives the plant of what it serves: it
    // is bound at its first change.
    let deployment = app.get_json("/v1/deployments/prod").await;
    assert_schema(&deployment, "Deployment");
    assert_eq!(deployment["plant"], Value::Null);
    let body = assert_problem(app.deploy("prod", "c6").await, 409).await;
    assert!(
        body["detail"].as_str().unwrap().contains("dc motor: R=1"),
        "{body}"
    );
    let rebound = app
        .put_json(
            "/v1/deployments/prod",
            &json!({"controller_id": "c6", "rebind": true}),
        )
        .await;
    assert_eq!(rebound.status(), 200);
    let rebound: Value = rebound.json().await.unwrap();
    assert!(rebound["plant"].as_str().unwrap().starts_with("sha256:"));
    assert_eq!(rebound["plant_label"], example("pendulum")["name"]);

    // The widened CHECKs: the new verdict goes in, a made-up one does not.
    sqlx::query(
        "INSERT INTO jobs (id, name, status, spec, job_sha256, max_iterations, eta)
         VALUES ('j5', 'new', 'certified_under_assumptions', '{}', 'ee', 5, 0.35)",
    )
    .execute(&pool)
    .await
    .unwrap();
    let seq: i64 = sqlx::query_scalar("SELECT seq FROM jobs WHERE id = 'j5'")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(seq, 6, "AUTOINCREMENT reused the seq of a deleted job");
    sqlx::query(
        "INSERT INTO controllers (id, job_id, verdict, input_dim, output_dim, state_lower,
                                  state_upper, controller_sha256, weights, certificate)
         VALUES ('c5', 'j5', 'certified_under_assumptions', 2, 1, '[0,0]', '[1,1]', 'h5', '{}', '{}')",
    )
    .execute(&pool)
    .await
    .unwrap();
    for bad in [
        "UPDATE jobs SET status = 'probably_certified' WHERE id = 'j5'",
        "UPDATE controllers SET verdict = 'probably_certified' WHERE id = 'c5'",
        "UPDATE controllers SET job_id = 'no such job' WHERE id = 'c5'",
    ] {
        assert!(
            sqlx::query(sqlx::AssertSqlSafe(bad))
                .execute(&pool)
                .await
                .is_err(),
            "{bad} was accepted"
        );
    }
    pool.close().await;
    app.stop().await;
}
