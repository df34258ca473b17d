//! The service's subcommands: `serve`, `healthcheck`, `backup`. `main.rs`
//! parses these argument structs and calls the functions.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};

use crate::engine::Limits;
use crate::service::app::Application;
use crate::service::config::{Secret, Settings};
use crate::service::store::DatabaseLocation;
use crate::service::telemetry::{self, LogFormat};

#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "CBC_TRANSFER_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// A SQLite database file (created, with its directories, on first
    /// start; one process per file), or a postgres:// URL (a database any
    /// number of processes share).
    #[arg(
        long,
        env = "CBC_TRANSFER_DB",
        default_value = "./data/cbc-transfer.db"
    )]
    pub db: DatabaseLocation,
    /// Jobs trained at the same time.
    #[arg(long, env = "CBC_TRANSFER_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Train nothing (whatever --workers says): a replica that answers the
    /// API and /control from its snapshot of a shared (Postgres) database,
    /// which other processes train into.
    #[arg(long, env = "CBC_TRANSFER_CONTROL_ONLY")]
    pub control_only: bool,
    /// Threads of the training pool [default: the number of cores].
    #[arg(long, env = "CBC_TRANSFER_THREADS")]
    pub threads: Option<usize>,
    /// Largest grid (cells) a job may ask for.
    #[arg(long, env = "CBC_TRANSFER_MAX_CELLS")]
    pub max_cells: Option<u64>,
    /// Memory one job may need by the cost model (network weights and their
    /// copies, one mini-batch's activations), in MiB. With several workers
    /// the server may need this much per worker.
    #[arg(long, env = "CBC_TRANSFER_MAX_JOB_MEMORY_MIB", default_value_t = Limits::default().max_job_memory_bytes >> 20)]
    pub max_job_memory_mib: u64,
    /// Memory the certificate passes of one job may keep (the worst leaves
    /// kept for tightening; grows with the state's dimension, not the cells),
    /// in MiB.
    #[arg(long, env = "CBC_TRANSFER_MAX_PASS_MEMORY_MIB", default_value_t = Limits::default().max_pass_memory_bytes >> 20)]
    pub max_pass_memory_mib: u64,
    /// Multiply-adds of one training step ((3 × weights + 20 000) × batch_size); a
    /// cancel waits for at most one step.
    #[arg(long, env = "CBC_TRANSFER_MAX_STEP_WORK", default_value_t = Limits::default().max_step_work)]
    pub max_step_work: u64,
    /// Cells × network weights of one certificate pass.
    #[arg(long, env = "CBC_TRANSFER_MAX_PASS_WORK", default_value_t = Limits::default().max_pass_work)]
    pub max_pass_work: u64,
    /// Largest training.max_iterations a job may ask for.
    #[arg(long, env = "CBC_TRANSFER_MAX_ITERATIONS", default_value_t = Limits::default().max_iterations)]
    pub max_iterations: u64,
    /// Largest training.time_limit_s a job may ask for, in seconds.
    #[arg(long, env = "CBC_TRANSFER_MAX_TIME_LIMIT_S", default_value_t = Limits::default().max_time_limit_s)]
    pub max_time_limit_s: f64,
    /// Largest request body, in bytes.
    #[arg(long, env = "CBC_TRANSFER_MAX_BODY_BYTES", default_value_t = 4 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Simulator origins jobs may name, comma-separated `scheme://host:port`
    /// (a job naming any other gets 422); none by default.
    #[arg(long, env = "CBC_TRANSFER_SIMULATORS", value_delimiter = ',')]
    pub simulators: Vec<String>,
    /// Browser origins allowed cross-origin requests, comma-separated
    /// `scheme://host[:port]` as browsers send them; none by default (CORS off).
    #[arg(long, env = "CBC_TRANSFER_CORS_ORIGINS", value_delimiter = ',')]
    pub cors_origins: Vec<String>,
    /// Jobs allowed to wait in the queue; further submissions get 503.
    #[arg(long, env = "CBC_TRANSFER_MAX_QUEUED_JOBS", default_value_t = 64)]
    pub max_queued_jobs: usize,
    /// Bearer token that grants every request. With any token set, every
    /// route but /healthz and /readyz needs one.
    #[arg(long, env = "CBC_TRANSFER_API_TOKEN", hide_env_values = true)]
    pub api_token: Option<String>,
    /// A file holding the API token (a trailing newline is ignored), for
    /// secrets mounted by compose or Kubernetes.
    #[arg(long, env = "CBC_TRANSFER_API_TOKEN_FILE")]
    pub api_token_file: Option<PathBuf>,
    /// Bearer token for reads and control queries only.
    #[arg(long, env = "CBC_TRANSFER_CONTROL_TOKEN", hide_env_values = true)]
    pub control_token: Option<String>,
    /// A file holding the control token (a trailing newline is ignored).
    #[arg(long, env = "CBC_TRANSFER_CONTROL_TOKEN_FILE")]
    pub control_token_file: Option<PathBuf>,
    #[arg(
        long,
        env = "CBC_TRANSFER_LOG_FORMAT",
        value_enum,
        default_value = "text"
    )]
    pub log_format: LogFormat,
    /// Allow a non-loopback address without an API token.
    #[arg(long)]
    pub insecure_no_auth: bool,
    /// Bound on a graceful shutdown, in seconds.
    #[arg(long, env = "CBC_TRANSFER_SHUTDOWN_TIMEOUT_S", default_value_t = 10.0)]
    pub shutdown_timeout_s: f64,
    /// Bound on every request except event streams, in seconds.
    #[arg(long, env = "CBC_TRANSFER_REQUEST_TIMEOUT_S", default_value_t = 30.0)]
    pub request_timeout_s: f64,
    /// `POST /v1/checks` run at the same time (each may use every training
    /// thread for seconds); further checks get 503.
    #[arg(long, env = "CBC_TRANSFER_MAX_CONCURRENT_CHECKS", default_value_t = 2)]
    pub max_concurrent_checks: usize,
    /// Delete ended jobs (with their controllers) this long after they
    /// ended, unless one of their controllers is deployed, e.g. `30d` or
    /// `12h`; unset keeps every job.
    #[arg(long, env = "CBC_TRANSFER_RETENTION", value_parser = humantime::parse_duration)]
    pub retention: Option<Duration>,
    /// How long an `Idempotency-Key` of `POST /v1/jobs` is remembered.
    #[arg(long, env = "CBC_TRANSFER_IDEMPOTENCY_TTL", value_parser = humantime::parse_duration, default_value = "24h")]
    pub idempotency_ttl: Duration,
    /// Controllers kept loaded for `/v1/controllers/{id}/control`, least
    /// recently used evicted first (deployed ones stay loaded regardless).
    #[arg(long, env = "CBC_TRANSFER_CONTROLLER_CACHE", default_value_t = crate::service::run::snapshot::DEFAULT_CONTROLLER_CACHE)]
    pub controller_cache: std::num::NonZeroUsize,
    /// Lease of a running job, renewed by heartbeats; an expired lease
    /// means its worker is gone and the job is taken back.
    #[arg(long, env = "CBC_TRANSFER_LEASE_S", default_value_t = 30.0)]
    pub lease_s: f64,
    /// On Postgres, certify local passes of at least this many top-level
    /// blocks in shards that every process's idle workers take; 0: never.
    #[arg(long, env = "CBC_TRANSFER_SHARD_MIN_BLOCKS", default_value_t = crate::service::config::DEFAULT_SHARD_MIN_BLOCKS)]
    pub shard_min_blocks: u64,
}

impl ServeArgs {
    pub fn settings(&self) -> anyhow::Result<Settings> {
        let positive = |name: &str, v: f64| -> anyhow::Result<Duration> {
            if v.is_finite() && v > 0.0 {
                Ok(Duration::from_secs_f64(v))
            } else {
                bail!("{name} must be a positive number of seconds, not {v}")
            }
        };
        let mut settings = Settings::new(self.bind, self.db.clone());
        settings.workers = if self.control_only { 0 } else { self.workers };
        if self.control_only && !self.db.is_shared() {
            bail!(
                "--control-only needs a postgres:// database: a SQLite file has one process, \
                 which must also train"
            );
        }
        if let Some(threads) = self.threads {
            settings.threads = threads.max(1);
        }
        if !(self.max_time_limit_s.is_finite() && self.max_time_limit_s > 0.0) {
            bail!(
                "the largest time limit must be a positive number of seconds, not {}",
                self.max_time_limit_s
            );
        }
        settings.limits = Limits {
            max_cells: self.max_cells.unwrap_or(settings.limits.max_cells),
            max_job_memory_bytes: self.max_job_memory_mib.saturating_mul(1 << 20),
            max_pass_memory_bytes: self.max_pass_memory_mib.saturating_mul(1 << 20),
            max_step_work: self.max_step_work,
            max_pass_work: self.max_pass_work,
            max_iterations: self.max_iterations,
            max_time_limit_s: self.max_time_limit_s,
        };
        settings.max_body_bytes = self.max_body_bytes;
        settings.max_queued_jobs = self.max_queued_jobs;
        settings.max_concurrent_checks = self.max_concurrent_checks;
        if self.retention.is_some_and(|r| r.is_zero()) || self.idempotency_ttl.is_zero() {
            bail!("the retention and the idempotency key time must be positive durations");
        }
        settings.retention = self.retention;
        settings.idempotency_ttl = self.idempotency_ttl;
        settings.controller_cache = self.controller_cache;
        settings.simulators = self
            .simulators
            .iter()
            .filter(|s| !s.trim().is_empty())
            .map(|s| {
                crate::engine::model::spec::origin_of(s.trim()).with_context(|| {
                    format!("CBC_TRANSFER_SIMULATORS: {s:?} is not scheme://host:port")
                })
            })
            .collect::<anyhow::Result<_>>()?;
        settings.cors_origins = self.cors_origins.clone();
        settings.api_token = token(
            "CBC_TRANSFER_API_TOKEN",
            self.api_token.as_deref(),
            self.api_token_file.as_deref(),
        )?;
        settings.control_token = token(
            "CBC_TRANSFER_CONTROL_TOKEN",
            self.control_token.as_deref(),
            self.control_token_file.as_deref(),
        )?;
        settings.insecure_no_auth = self.insecure_no_auth;
        settings.shutdown_timeout = positive("the shutdown timeout", self.shutdown_timeout_s)?;
        settings.request_timeout = positive("the request timeout", self.request_timeout_s)?;
        settings.lease = positive("the lease", self.lease_s)?;
        settings.shard_min_blocks = (self.shard_min_blocks > 0).then_some(self.shard_min_blocks);
        Ok(settings)
    }
}

/// A token given directly or in a file; blank tokens are refused later, by
/// [`Settings::check_tokens`], whichever way they came.
fn token(name: &str, value: Option<&str>, file: Option<&Path>) -> anyhow::Result<Option<Secret>> {
    match (value, file) {
        (Some(_), Some(_)) => bail!("set {name} or {name}_FILE, not both"),
        (Some(value), None) => Ok(Some(Secret::new(value))),
        (None, Some(path)) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {name}_FILE {}", path.display()))?;
            // Editors and `echo` end files with a newline that is not part of the token.
            Ok(Some(Secret::new(text.trim_end_matches(['\n', '\r']))))
        }
        (None, None) => Ok(None),
    }
}

/// Run the server until SIGTERM or SIGINT.
pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    telemetry::init(args.log_format);
    let settings = args.settings()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("cbc-http")
        .build()
        .context("starting the async runtime")?;
    let result = runtime.block_on(async {
        let app = Application::build(settings).await?;
        app.run_until_stopped(shutdown_signal()).await
    });
    // Threads still busy after a timed-out drain must not hold the exit.
    runtime.shutdown_timeout(Duration::from_millis(500));
    result
}

/// SIGINT (Ctrl-C) or, on Unix, SIGTERM.
pub async fn shutdown_signal() {
    let interrupt = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => tracing::info!("SIGINT received"),
        () = terminate => tracing::info!("SIGTERM received"),
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct HealthcheckArgs {
    /// The liveness URL to GET (plain HTTP).
    #[arg(long, default_value = "http://127.0.0.1:8080/healthz")]
    pub url: String,
}

/// GET the URL; succeed only on a 2xx status. For container health checks,
/// so it needs no HTTP client library: one HTTP/1.1 request over TCP.
pub fn healthcheck(args: HealthcheckArgs) -> anyhow::Result<()> {
    let rest = args
        .url
        .strip_prefix("http://")
        .with_context(|| format!("{}: only http:// URLs are supported", args.url))?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    let address = if authority.contains(':') {
        authority.to_string()
    } else {
        format!("{authority}:80")
    };
    let timeout = Duration::from_secs(5);
    let socket = address
        .to_socket_addrs()
        .with_context(|| format!("resolving {address}"))?
        .next()
        .with_context(|| format!("{address} resolves to no address"))?;
    let mut stream = TcpStream::connect_timeout(&socket, timeout)
        .with_context(|| format!("connecting to {address}"))?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {authority}\r\nConnection: close\r\n\r\n"
    )?;
    let mut response = Vec::new();
    stream.take(64 * 1024).read_to_end(&mut response)?;
    let text = String::from_utf8_lossy(&response);
    let status_line = text.lines().next().unwrap_or_default();
    let status: u16 = status_line
        .split_whitespace()
        .nth(1)
        .and_then(|code| code.parse().ok())
        .with_context(|| format!("not an HTTP response: {status_line:?}"))?;
    if !(200..300).contains(&status) {
        bail!("{} answered {status_line}", args.url);
    }
    println!("{status_line}");
    Ok(())
}

#[derive(Debug, Clone, clap::Args)]
pub struct BackupArgs {
    /// Where to write the copy (must not exist).
    pub path: PathBuf,
    /// The live database to copy (a SQLite file).
    #[arg(
        long,
        env = "CBC_TRANSFER_DB",
        default_value = "./data/cbc-transfer.db"
    )]
    pub db: DatabaseLocation,
}

/// A consistent copy of the SQLite database, safe while the server runs.
/// Restore by stopping the server and copying the file over the database.
pub fn backup(args: BackupArgs) -> anyhow::Result<()> {
    let Some(db) = args.db.sqlite_file() else {
        bail!(
            "backup copies a SQLite file; back up a Postgres database with pg_dump \
             (or your provider's snapshots)"
        );
    };
    if !db.exists() {
        bail!("no database at {}", db.display());
    }
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime
        .block_on(crate::service::store::backup(db, &args.path))
        .with_context(|| format!("backing up {} to {}", db.display(), args.path.display()))?;
    println!("backed up {} to {}", db.display(), args.path.display());
    Ok(())
}
