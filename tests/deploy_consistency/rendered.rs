//! The compose files as compose itself renders them (`config`: its variable
//! interpolation, `.env` files, anchors and merges), and the binary started
//! with exactly what each of our services would get: the image's ENV under
//! the service's rendered `environment` (a name compose leaves without a
//! value is not set at all), and the image's ENTRYPOINT and CMD unless the
//! service overrides them. It must become healthy by the service's own
//! health check.
//!
//! Only what a process on the host cannot share with a container is
//! changed: the port (a free one on the same address), paths in the
//! service's volumes (under a temporary directory) and the database host
//! `postgres` (a throw-away cluster, made with the user, password and
//! database the compose file gives its postgres service).
//!
//! The renderer is Debian's `docker-compose` (or the `docker compose`
//! plugin). Without either the tests are skipped with a message, unless
//! `CBC_TRANSFER_REQUIRE_COMPOSE` is set (CI sets it).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_yaml::Value;

use crate::dockerfile::{command_words, dockerfile, image_healthcheck};
use crate::{BIN, free_port, string};

// The throw-away cluster tests/service uses; this test needs only part of it.
#[allow(dead_code)]
#[path = "../service/support/postgres.rs"]
mod postgres;

const SINGLE: &str = "compose.yaml";
const CLUSTER: &str = "deploy/cluster/compose.yaml";
const IMAGE: &str = "cbc-transfer:latest";
/// The container port the image listens on (its `CBC_TRANSFER_BIND`).
const CONTAINER_AUTHORITY: &str = "127.0.0.1:8080";

/// The renderer's command words, or `None` (after saying why) when there
/// is none and none is required.
pub(crate) fn renderer() -> Option<&'static [String]> {
    static FOUND: OnceLock<Option<Vec<String>>> = OnceLock::new();
    let found = FOUND.get_or_init(|| {
        let candidates: [&[&str]; 2] = [&["docker-compose"], &["docker", "compose"]];
        candidates
            .into_iter()
            .find(|words| {
                Command::new(words[0])
                    .args(&words[1..])
                    .arg("version")
                    .output()
                    .is_ok_and(|o| o.status.success())
            })
            .map(|words| words.iter().map(|w| w.to_string()).collect())
    });
    if found.is_none() {
        assert!(
            std::env::var_os("CBC_TRANSFER_REQUIRE_COMPOSE").is_none(),
            "CBC_TRANSFER_REQUIRE_COMPOSE is set but neither `docker-compose` nor \
             `docker compose` runs (Debian: apt-get install docker-compose)"
        );
        eprintln!("SKIPPED: no docker-compose to render the compose files with");
    }
    found.as_deref()
}

/// `config` of `file` with only `shell` in the environment and `dotenv` as
/// the `.env` file: the rendered document, or compose's error.
pub(crate) fn render(
    file: &str,
    dotenv: &str,
    shell: &[(&str, &str)],
) -> Option<Result<Value, String>> {
    let program = renderer()?;
    let scratch = tempfile::tempdir().unwrap();
    let env_file = scratch.path().join(".env");
    std::fs::write(&env_file, dotenv).unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(file);
    let out = Command::new(&program[0])
        .args(&program[1..])
        .arg("--env-file")
        .arg(&env_file)
        .arg("-f")
        .arg(&path)
        .arg("config")
        .current_dir(scratch.path())
        .env_clear()
        .env("PATH", std::env::var_os("PATH").unwrap_or_default())
        .envs(shell.iter().copied())
        .output()
        .expect("the renderer runs");
    Some(if out.status.success() {
        Ok(serde_yaml::from_slice(&out.stdout).expect("the renderer prints YAML"))
    } else {
        Err(String::from_utf8_lossy(&out.stderr).into_owned())
    })
}

/// The services that run our image, by name.
pub(crate) fn ours(rendered: &Value) -> BTreeMap<String, &Value> {
    rendered["services"]
        .as_mapping()
        .expect("a rendered file has services")
        .iter()
        .filter(|(_, s)| string(&s["image"]) == IMAGE)
        .map(|(name, s)| (string(name), s))
        .collect()
}

/// What the container's process sees: the image's ENV under the service's.
pub(crate) fn container_environment(service: &Value) -> BTreeMap<String, String> {
    let mut env = dockerfile().runtime().env();
    match &service["environment"] {
        Value::Mapping(map) => {
            for (k, v) in map {
                match v {
                    // Named without a value and unset where compose ran.
                    Value::Null => env.remove(&string(k)),
                    v => env.insert(string(k), string(v)),
                };
            }
        }
        Value::Null => {}
        other => panic!("a rendered environment is a mapping, not {other:?}"),
    }
    env
}

/// The service's `command`/`entrypoint` if it has them, else the image's.
fn argv(service: &Value) -> Vec<String> {
    let runtime = dockerfile().runtime();
    let words = |v: &Value| match v {
        Value::Sequence(list) => list.iter().map(string).collect(),
        Value::String(s) => crate::dockerfile::shell_words(s),
        _ => Vec::new(),
    };
    let mut entrypoint = words(&service["entrypoint"]);
    if entrypoint.is_empty() {
        entrypoint = command_words(&runtime.last("ENTRYPOINT").expect("an ENTRYPOINT").args);
    }
    let mut command = words(&service["command"]);
    if command.is_empty() {
        command = command_words(runtime.last("CMD").map_or("[]", |i| &i.args));
    }
    entrypoint.into_iter().chain(command).collect()
}

/// The service's health check, else the image's, as argv.
fn healthcheck(service: &Value) -> Vec<String> {
    match &service["healthcheck"]["test"] {
        Value::Sequence(list) => {
            let words: Vec<String> = list.iter().map(string).collect();
            assert_eq!(words[0], "CMD", "a health check without a shell: {words:?}");
            words[1..].to_vec()
        }
        Value::Null => image_healthcheck(),
        other => panic!("healthcheck.test {other:?}"),
    }
}

/// Where the service's volumes are mounted in the container.
fn volume_targets(service: &Value) -> Vec<String> {
    let Some(volumes) = service["volumes"].as_sequence() else {
        return Vec::new();
    };
    volumes
        .iter()
        .map(|v| match v {
            Value::Mapping(_) => string(&v["target"]),
            short => string(short)
                .split(':')
                .nth(1)
                .unwrap_or_default()
                .to_string(),
        })
        .collect()
}

/// One service's process on this host, killed on drop.
pub(crate) struct Started {
    child: Child,
    pub(crate) base: String,
    log: PathBuf,
    _root: tempfile::TempDir,
}

impl Drop for Started {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Started {
    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

/// Start `service` as its container would run, with the database URL
/// mapped by `database`; returns once its health check passes.
pub(crate) fn start(name: &str, service: &Value, database: &dyn Fn(&str) -> String) -> Started {
    let root = tempfile::tempdir().unwrap();
    let port = free_port();
    let targets = volume_targets(service);
    let in_root = |value: &str| match targets.iter().find(|t| value.starts_with(t.as_str())) {
        Some(_) => format!("{}{value}", root.path().display()),
        None => value.to_string(),
    };
    let mut env = container_environment(service);
    for value in env.values_mut() {
        *value = in_root(value);
    }
    let bind = env
        .get_mut("CBC_TRANSFER_BIND")
        .expect("the image sets CBC_TRANSFER_BIND");
    let host = bind
        .rsplit_once(':')
        .expect("a bind address has a port")
        .0
        .to_string();
    *bind = format!("{host}:{port}");
    if let Some(url) = env.get_mut("CBC_TRANSFER_DB") {
        *url = database(url);
    }
    for target in &targets {
        std::fs::create_dir_all(in_root(target)).unwrap();
    }
    let workdir = dockerfile()
        .runtime()
        .last("WORKDIR")
        .map_or("/".into(), |i| in_root(&i.args));
    std::fs::create_dir_all(&workdir).unwrap();
    let argv = argv(service);
    assert_eq!(
        argv[0], "cbc-transfer",
        "{name} runs {argv:?}, not the binary"
    );
    let log = root.path().join("server.log");
    let child = Command::new(BIN)
        .args(&argv[1..])
        .env_clear()
        .envs(&env)
        .current_dir(&workdir)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("the binary starts");
    let mut started = Started {
        child,
        base: format!("http://127.0.0.1:{port}"),
        log,
        _root: root,
    };
    let probe: Vec<String> = healthcheck(service)
        .iter()
        .map(|w| w.replace(CONTAINER_AUTHORITY, &format!("127.0.0.1:{port}")))
        .collect();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(Some(status)) = started.child.try_wait() {
            panic!(
                "{name} exited ({status}) with the environment compose renders {env:?}:\n{}",
                started.log()
            );
        }
        let healthy = Command::new(BIN)
            .args(&probe[1..])
            .env_clear()
            .output()
            .is_ok_and(|o| o.status.success());
        if healthy {
            return started;
        }
        assert!(
            Instant::now() < deadline,
            "{name} did not become healthy by {probe:?} in 30 s:\n{}",
            started.log()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The rendered file, which must render.
pub(crate) fn rendered(file: &str, dotenv: &str, shell: &[(&str, &str)]) -> Option<Value> {
    render(file, dotenv, shell).map(|r| r.unwrap_or_else(|e| panic!("{file} does not render: {e}")))
}

/// The single file's database is a file in the volume (already moved
/// under the temporary directory).
fn file_database(path: &str) -> String {
    assert!(
        path.starts_with('/'),
        "compose.yaml gives the database {path}"
    );
    path.to_string()
}

async fn get(url: &str, token: Option<&str>) -> reqwest::Response {
    let mut request = reqwest::Client::new().get(url);
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    request.send().await.unwrap()
}

async fn ready_workers(started: &Started) -> String {
    let ready = get(&format!("{}/readyz", started.base), None).await;
    assert_eq!(ready.status(), 200, "{}", started.log());
    let body: serde_json::Value = ready.json().await.unwrap();
    assert_eq!(body["database"], "ok", "{body}");
    body["workers"].as_str().unwrap().to_string()
}

/// The README's way: the token in `.env`, nothing else set. An empty
/// number in `.env` falls back to compose's default.
#[tokio::test]
async fn compose_starts_with_only_the_token_in_dot_env() {
    let Some(file) = rendered(
        SINGLE,
        "CBC_TRANSFER_API_TOKEN=from-dot-env\nCBC_TRANSFER_THREADS=\n",
        &[],
    ) else {
        return;
    };
    let services = ours(&file);
    assert_eq!(services.keys().collect::<Vec<_>>(), ["cbc-transfer"]);
    let started = start("cbc-transfer", services["cbc-transfer"], &file_database);
    assert_eq!(ready_workers(&started).await, "1/1");
    let jobs = format!("{}/v1/jobs", started.base);
    assert_eq!(get(&jobs, None).await.status(), 401, "the API is open");
    assert_eq!(get(&jobs, Some("from-dot-env")).await.status(), 200);
}

/// Every optional variable set in the shell reaches the process.
#[tokio::test]
async fn compose_starts_with_every_optional_variable() {
    let shell = [
        ("CBC_TRANSFER_API_TOKEN", "api-from-shell"),
        ("CBC_TRANSFER_CONTROL_TOKEN", "control-from-shell"),
        ("CBC_TRANSFER_WORKERS", "2"),
        ("CBC_TRANSFER_THREADS", "1"),
    ];
    let Some(file) = rendered(SINGLE, "", &shell) else {
        return;
    };
    let started = start("cbc-transfer", ours(&file)["cbc-transfer"], &file_database);
    assert_eq!(ready_workers(&started).await, "2/2");
    let jobs = format!("{}/v1/jobs", started.base);
    assert_eq!(get(&jobs, Some("control-from-shell")).await.status(), 200);
    let write = reqwest::Client::new()
        .post(&jobs)
        .bearer_auth("control-from-shell")
        .json(&serde_json::json!({}))
        .send()
        .await
        .unwrap();
    assert!(
        [401, 403].contains(&write.status().as_u16()),
        "the control token wrote: {}",
        write.status()
    );
}

#[test]
fn compose_says_which_variable_is_missing() {
    let Some(single) = render(SINGLE, "", &[]) else {
        return;
    };
    let error = single.expect_err("compose.yaml renders without a token");
    assert!(error.contains("set a token"), "{error}");
    let cluster = render(CLUSTER, "", &[("CBC_TRANSFER_API_TOKEN", "t")]).unwrap();
    let error = cluster.expect_err("the cluster renders without a database password");
    assert!(error.contains("set a database password"), "{error}");
}

/// The cluster file: a throw-away Postgres with the postgres service's user,
/// password and database, then every service of ours started on it twice,
/// with only the required variables and with every optional one.
#[tokio::test]
async fn the_cluster_starts_on_the_database_its_postgres_service_defines() {
    let required = [
        ("CBC_TRANSFER_API_TOKEN", "api"),
        ("CBC_CLUSTER_DB_PASSWORD", "0123abcd"),
    ];
    let Some(file) = rendered(CLUSTER, "", &required) else {
        return;
    };
    let Some(cluster) = postgres::Cluster::start() else {
        return;
    };
    let pg = &file["services"]["postgres"]["environment"];
    let (user, password, db) = (
        string(&pg["POSTGRES_USER"]),
        string(&pg["POSTGRES_PASSWORD"]),
        string(&pg["POSTGRES_DB"]),
    );
    assert_eq!(password, "0123abcd");
    let admin = sqlx::PgPool::connect(&cluster.url("postgres"))
        .await
        .unwrap();
    for statement in [
        format!("CREATE ROLE {user} LOGIN PASSWORD '{password}'"),
        format!("CREATE DATABASE {db} OWNER {user}"),
    ] {
        sqlx::query(sqlx::AssertSqlSafe(statement))
            .execute(&admin)
            .await
            .unwrap();
    }
    admin.close().await;
    let socket = cluster.url("postgres");
    let socket = &socket[socket.find('?').unwrap()..];
    // The service's URL must name what the postgres service creates.
    let expected = format!("postgres://{user}:{password}@postgres/{db}");
    let database = |url: &str| {
        assert_eq!(
            url, expected,
            "the services' URL and the postgres service disagree"
        );
        format!("postgres://{user}:{password}@localhost/{db}{socket}")
    };
    let optional = [
        ("CBC_TRANSFER_CONTROL_TOKEN", "control"),
        ("CBC_TRANSFER_WORKERS", "2"),
        ("CBC_TRANSFER_THREADS", "1"),
    ];
    let every: Vec<(&str, &str)> = required.iter().chain(&optional).copied().collect();
    for (shell, trainer_workers) in [(&required[..], "1/1"), (&every[..], "2/2")] {
        let file = rendered(CLUSTER, "", shell).unwrap();
        let services = ours(&file);
        assert_eq!(services.keys().collect::<Vec<_>>(), ["control", "trainer"]);
        let trainer = start("trainer", services["trainer"], &database);
        let control = start("control", services["control"], &database);
        assert_eq!(ready_workers(&trainer).await, trainer_workers);
        assert_eq!(ready_workers(&control).await, "0/0", "the replica trains");
    }
}
