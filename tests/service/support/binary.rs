//! The real `cbc-transfer serve` as a child process on a free loopback port,
//! for the tests that need the binary itself (signals, the CLI client, the
//! exports). Token variables of the test's own environment never leak in.

use std::ffi::OsStr;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub const BIN: &str = env!("CARGO_BIN_EXE_cbc-transfer");

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

pub struct Server {
    pub child: Child,
    pub base: String,
    /// Where its log goes, when the test reads it (else the test's stderr).
    pub log: Option<PathBuf>,
}

/// Start the server on `db` (a SQLite path or a Postgres URL) and `port`
/// with extra settings `envs`; returns once it listens. The bind, database
/// and thread settings given here win over `envs`.
pub fn start_with(db: impl AsRef<OsStr>, port: u16, envs: &[(&str, &str)]) -> Server {
    start(db.as_ref(), port, envs, None)
}

/// As [`start_with`], with the server's log written to `log` for the test
/// to read (at `RUST_LOG=warn` unless `envs` says otherwise).
pub fn start_logged(db: impl AsRef<OsStr>, port: u16, envs: &[(&str, &str)], log: &Path) -> Server {
    start(db.as_ref(), port, envs, Some(log))
}

fn start(db: &OsStr, port: u16, envs: &[(&str, &str)], log: Option<&Path>) -> Server {
    let stderr = match log {
        Some(path) => Stdio::from(std::fs::File::create(path).expect("the log file")),
        None => Stdio::inherit(),
    };
    let child = Command::new(BIN)
        .arg("serve")
        .env_remove("CBC_TRANSFER_API_TOKEN")
        .env_remove("CBC_TRANSFER_CONTROL_TOKEN")
        .envs(envs.iter().copied())
        .env("CBC_TRANSFER_BIND", format!("127.0.0.1:{port}"))
        .env("CBC_TRANSFER_DB", db)
        .env("CBC_TRANSFER_THREADS", "2")
        .env("CBC_TRANSFER_SHUTDOWN_TIMEOUT_S", "10")
        .env("RUST_LOG", "warn")
        .envs(envs.iter().copied().filter(|(k, _)| *k == "RUST_LOG"))
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .expect("the binary starts");
    let base = format!("http://127.0.0.1:{port}");
    let started = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the server did not start listening"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    Server {
        child,
        base,
        log: log.map(Path::to_path_buf),
    }
}

impl Server {
    /// Freeze the process (SIGSTOP): to the database and its clients it is
    /// a node cut off, whose connections stay open and say nothing.
    pub fn freeze(&self) {
        self.kill_with(libc::SIGSTOP);
    }

    /// Let a frozen process run on (SIGCONT).
    pub fn thaw(&self) {
        self.kill_with(libc::SIGCONT);
    }

    fn kill_with(&self, signal: libc::c_int) {
        // SAFETY: kill has no memory-safety preconditions; the pid is our child's.
        let sent = unsafe { libc::kill(self.child.id() as libc::pid_t, signal) };
        assert_eq!(sent, 0, "kill({}, {signal})", self.child.id());
    }

    /// Its log so far (empty when it logs to the test's stderr).
    pub fn log_text(&self) -> String {
        self.log
            .as_ref()
            .map(|p| std::fs::read_to_string(p).unwrap_or_default())
            .unwrap_or_default()
    }
}

/// A failing test must not leave its server running (it would hold the
/// test harness's output open), frozen or not.
impl Drop for Server {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
