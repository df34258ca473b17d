//! The real `cbc-transfer serve` as a child process on a free loopback port,
//! for the tests that need the binary itself (signals, the CLI client, the
//! exports). Token variables of the test's own environment never leak in.

use std::ffi::OsStr;
use std::net::TcpListener;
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
}

/// Start the server on `db` (a SQLite path or a Postgres URL) and `port`
/// with extra settings `envs`; returns once it listens. The bind, database
/// and thread settings given here win over `envs`.
pub fn start_with(db: impl AsRef<OsStr>, port: u16, envs: &[(&str, &str)]) -> Server {
    let child = Command::new(BIN)
        .arg("serve")
        .env_remove("CBC_TRANSFER_API_TOKEN")
        .env_remove("CBC_TRANSFER_CONTROL_TOKEN")
        .envs(envs.iter().copied())
        .env("CBC_TRANSFER_BIND", format!("127.0.0.1:{port}"))
        .env("CBC_TRANSFER_DB", db.as_ref())
        .env("CBC_TRANSFER_THREADS", "2")
        .env("CBC_TRANSFER_SHUTDOWN_TIMEOUT_S", "10")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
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
    Server { child, base }
}

/// A failing test must not leave its server running (it would hold the
/// test harness's output open).
impl Drop for Server {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
