//! A throw-away PostgreSQL cluster for one test: `initdb` into a temporary
//! directory, `pg_ctl start` listening on a Unix socket in it only (no TCP
//! port, so parallel tests never collide), stopped and deleted on drop.
//! As root (CI), the server runs as the `postgres` user, since PostgreSQL
//! refuses to run as root.
//!
//! The binaries come from `CBC_TRANSFER_PG_BIN`, else the newest
//! `/usr/lib/postgresql/*/bin` (Debian's packages). Without them the test
//! is skipped with a message, unless `CBC_TRANSFER_REQUIRE_POSTGRES` is set
//! (CI sets it), when it fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub struct Cluster {
    bin: PathBuf,
    dir: tempfile::TempDir,
    run_as: Option<String>,
    running: bool,
}

/// The server's options: its socket in the cluster's directory only, and
/// no durability (a throw-away cluster; `-m immediate` still loses the
/// connections, which is what the tests need).
fn server_options(dir: &Path) -> String {
    format!(
        "-k {} -c listen_addresses='' -c fsync=off -c synchronous_commit=off",
        path_str(dir)
    )
}

fn postgres_bin() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("CBC_TRANSFER_PG_BIN") {
        return Some(PathBuf::from(dir));
    }
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .filter_map(|entry| {
            let entry = entry.ok()?;
            let version = entry.file_name().to_str()?.parse().ok()?;
            let bin = entry.path().join("bin");
            bin.join("initdb").exists().then_some((version, bin))
        })
        .collect();
    versions.sort();
    versions.pop().map(|(_, bin)| bin)
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

impl Cluster {
    /// `None` (after saying why) when PostgreSQL is not installed and not required.
    pub fn start() -> Option<Cluster> {
        let Some(bin) = postgres_bin() else {
            assert!(
                std::env::var_os("CBC_TRANSFER_REQUIRE_POSTGRES").is_none(),
                "CBC_TRANSFER_REQUIRE_POSTGRES is set but no PostgreSQL server binaries were \
                 found (install the postgresql package or set CBC_TRANSFER_PG_BIN)"
            );
            eprintln!(
                "SKIPPED: no PostgreSQL server binaries (see tests/service/support/postgres.rs)"
            );
            return None;
        };
        let dir = tempfile::Builder::new()
            .prefix("cbc-pg-test-")
            .tempdir()
            .expect("a temporary directory");
        let run_as = is_root().then(|| "postgres".to_string());
        if run_as.is_some() {
            let uid = id("-u");
            let gid = id("-g");
            std::os::unix::fs::chown(dir.path(), Some(uid), Some(gid)).expect("chown to postgres");
        }
        let mut cluster = Cluster {
            bin,
            dir,
            run_as,
            running: false,
        };
        let data = cluster.data();
        cluster.run(
            "initdb",
            &[
                "-D",
                path_str(&data),
                "-U",
                "postgres",
                "--auth=trust",
                "-E",
                "UTF8",
                "--no-sync",
            ],
        );
        cluster.start_again();
        Some(cluster)
    }

    /// Start the server (again, after [`Cluster::stop`]); returns once it
    /// accepts connections.
    pub fn start_again(&mut self) {
        self.start_server(&["start"]);
    }

    /// `pg_ctl restart -m immediate`: every connection is cut as in a
    /// crash, and the server recovers and accepts connections again.
    pub fn restart_immediately(&mut self) {
        self.start_server(&["-m", "immediate", "restart"]);
    }

    /// `pg_ctl … -w <action>` with the server's options and a log file (the
    /// server must not inherit pg_ctl's output, which `run` reads to its end).
    fn start_server(&mut self, action: &[&str]) {
        let data = self.data();
        let options = server_options(self.dir.path());
        let log = self.dir.path().join("server.log");
        let mut args = vec![
            "-D",
            path_str(&data),
            "-l",
            path_str(&log),
            "-o",
            &options,
            "-w",
        ];
        args.extend_from_slice(action);
        self.run("pg_ctl", &args);
        self.running = true;
    }

    fn data(&self) -> PathBuf {
        self.dir.path().join("data")
    }

    fn run(&self, program: &str, args: &[&str]) -> Output {
        let program = self.bin.join(program);
        let mut command = match &self.run_as {
            Some(user) => {
                let mut command = Command::new("runuser");
                command.args(["-u", user, "--"]).arg(&program);
                command
            }
            None => Command::new(&program),
        };
        let output = command
            .args(args)
            .current_dir(self.dir.path())
            .output()
            .unwrap_or_else(|e| panic!("running {}: {e}", program.display()));
        assert!(
            output.status.success(),
            "{} {args:?} failed: {}{}",
            program.display(),
            String::from_utf8_lossy(&output.stdout),
            String::from_utf8_lossy(&output.stderr)
        );
        output
    }

    /// The URL of `database` on this cluster.
    pub fn url(&self, database: &str) -> String {
        format!(
            "postgres://postgres@localhost/{database}?host={}",
            path_str(self.dir.path())
        )
    }

    /// A new, empty database.
    pub async fn create_database(&self, name: &str) -> String {
        let pool = sqlx::PgPool::connect(&self.url("postgres"))
            .await
            .expect("connecting to the test cluster");
        sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
            .execute(&pool)
            .await
            .expect("CREATE DATABASE");
        pool.close().await;
        self.url(name)
    }

    /// Stop the server now (as a crash would: no checkpoint, connections cut).
    pub fn stop(&mut self) {
        if self.running {
            self.running = false;
            let data = self.data();
            self.run(
                "pg_ctl",
                &["-D", path_str(&data), "-m", "immediate", "-w", "stop"],
            );
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if self.running {
            self.running = false;
            let data = self.data();
            let _ = self.run_quietly(&["-D", path_str(&data), "-m", "immediate", "stop"]);
        }
    }
}

impl Cluster {
    /// `pg_ctl` without asserting (a drop during a panic must not panic).
    fn run_quietly(&self, args: &[&str]) -> std::io::Result<Output> {
        let program = self.bin.join("pg_ctl");
        match &self.run_as {
            Some(user) => Command::new("runuser")
                .args(["-u", user, "--"])
                .arg(&program)
                .args(args)
                .output(),
            None => Command::new(&program).args(args).output(),
        }
    }
}

fn id(flag: &str) -> u32 {
    let output = Command::new("id")
        .args([flag, "postgres"])
        .output()
        .expect("id runs");
    assert!(
        output.status.success(),
        "running as root needs a `postgres` user to run the test cluster"
    );
    String::from_utf8_lossy(&output.stdout)
        .trim()
        .parse()
        .expect("a numeric id")
}

fn path_str(path: &Path) -> &str {
    path.to_str().expect("temporary paths are UTF-8")
}
