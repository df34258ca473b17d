//! Everything an [`crate::service::Application`] is built from. The CLI
//! ([`crate::service::cli::ServeArgs`]) fills it from flags and environment;
//! tests build it directly.

use std::fmt;
use std::net::SocketAddr;
use std::num::NonZeroUsize;
use std::sync::Arc;
use std::time::Duration;

use crate::engine;
use crate::service::run::snapshot::DEFAULT_CONTROLLER_CACHE;
use crate::service::run::worker::{CbcEngine, TransferEngine};
use crate::service::store::DatabaseLocation;

/// A token that never appears in logs or debug output.
#[derive(Clone)]
pub struct Secret(String);

impl Secret {
    pub fn new(value: impl Into<String>) -> Secret {
        Secret(value.into())
    }

    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Secret(…)")
    }
}

/// How long idempotency keys are kept unless configured otherwise.
pub const DEFAULT_IDEMPOTENCY_TTL: Duration = Duration::from_secs(24 * 3600);

/// Top-level blocks from which a local pass is sharded: small enough that
/// the case studies (1 764 to 50 625 blocks) are.
pub const DEFAULT_SHARD_MIN_BLOCKS: u64 = 1000;

#[derive(Clone)]
pub struct Settings {
    pub bind: SocketAddr,
    pub database: DatabaseLocation,
    /// Jobs trained at the same time (0: a `/control` replica that trains
    /// nothing).
    pub workers: usize,
    /// Threads of the CPU pool shared by all running jobs.
    pub threads: usize,
    pub limits: engine::Limits,
    pub max_body_bytes: usize,
    /// Jobs allowed to wait in the queue; submissions beyond are refused (503).
    pub max_queued_jobs: usize,
    /// Job submissions validated at the same time; beyond that 503.
    pub max_concurrent_submissions: usize,
    pub api_token: Option<Secret>,
    pub control_token: Option<Secret>,
    pub insecure_no_auth: bool,
    pub shutdown_timeout: Duration,
    /// Time without a heartbeat after which a running job is taken back.
    pub lease: Duration,
    /// Bound on every request except the event stream.
    pub request_timeout: Duration,
    /// Deaths of the server counted against one job before it is failed
    /// (which count: [`crate::service::store::Database::recover_orphans`]).
    pub max_attempts: u32,
    /// Simulator origins (`scheme://host:port`) jobs may name
    /// (`CBC_TRANSFER_SIMULATORS`); a job naming any other is refused.
    pub simulators: Vec<String>,
    /// Browser origins (`scheme://host[:port]`) allowed cross-origin
    /// requests (`CBC_TRANSFER_CORS_ORIGINS`); none by default: CORS off.
    pub cors_origins: Vec<String>,
    /// `POST /v1/checks` run at the same time; beyond that 503.
    pub max_concurrent_checks: usize,
    /// Ended jobs none of whose controllers is deployed are deleted, with
    /// their controllers, this long after they ended (`None`: kept for good).
    pub retention: Option<Duration>,
    /// How long an `Idempotency-Key` of `POST /v1/jobs` is remembered.
    pub idempotency_ttl: Duration,
    /// Controllers kept loaded for `/v1/controllers/{id}/control` (deployed
    /// ones are held besides).
    pub controller_cache: NonZeroUsize,
    /// The pipeline the workers run; tests substitute a scripted one.
    pub engine: Arc<dyn TransferEngine>,
    /// On Postgres, local passes of at least this many top-level blocks
    /// are certified in shards by every process (`None`: never sharded).
    pub shard_min_blocks: Option<u64>,
}

impl fmt::Debug for Settings {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Settings")
            .field("bind", &self.bind)
            .field("database", &self.database.to_string())
            .field("workers", &self.workers)
            .field("threads", &self.threads)
            .field("max_cells", &self.limits.max_cells)
            .field("max_body_bytes", &self.max_body_bytes)
            .field("max_queued_jobs", &self.max_queued_jobs)
            .field("api_token_set", &self.api_token.is_some())
            .field("control_token_set", &self.control_token.is_some())
            .field("insecure_no_auth", &self.insecure_no_auth)
            .field("shutdown_timeout", &self.shutdown_timeout)
            .field("lease", &self.lease)
            .finish_non_exhaustive()
    }
}

impl Settings {
    /// Defaults for everything but where to listen and where the database is.
    pub fn new(bind: SocketAddr, database: impl Into<DatabaseLocation>) -> Settings {
        Settings {
            bind,
            database: database.into(),
            workers: 1,
            threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
            limits: engine::Limits::default(),
            max_body_bytes: 4 * 1024 * 1024,
            max_queued_jobs: 64,
            max_concurrent_submissions: 8,
            api_token: None,
            control_token: None,
            insecure_no_auth: false,
            shutdown_timeout: Duration::from_secs(10),
            lease: Duration::from_secs(30),
            request_timeout: Duration::from_secs(30),
            max_attempts: 3,
            simulators: Vec::new(),
            cors_origins: Vec::new(),
            max_concurrent_checks: 2,
            retention: None,
            idempotency_ttl: DEFAULT_IDEMPOTENCY_TTL,
            controller_cache: DEFAULT_CONTROLLER_CACHE,
            engine: Arc::new(CbcEngine),
            shard_min_blocks: Some(DEFAULT_SHARD_MIN_BLOCKS),
        }
    }

    /// A token nobody can present (empty, blank, or with whitespace around it,
    /// which HTTP strips) is a configuration mistake, never "no auth".
    pub fn check_tokens(&self) -> Result<(), String> {
        for (name, token) in [
            ("CBC_TRANSFER_API_TOKEN", &self.api_token),
            ("CBC_TRANSFER_CONTROL_TOKEN", &self.control_token),
        ] {
            let Some(token) = token else { continue };
            let text = token.expose();
            if text.trim().is_empty() {
                return Err(format!(
                    "{name} is set but empty or blank; set a real token or leave it unset"
                ));
            }
            if text.trim() != text || text.chars().any(char::is_control) {
                return Err(format!(
                    "{name} begins or ends with whitespace or holds control characters, \
                     which no client can send in an Authorization header"
                ));
            }
        }
        Ok(())
    }

    /// Without a token anyone who can reach the port may submit jobs and
    /// deploy controllers, so that is allowed on loopback only, or when the
    /// operator says so explicitly.
    pub fn check_exposure(&self) -> Result<(), String> {
        let secured = self.api_token.is_some() || self.control_token.is_some();
        if !secured && !self.bind.ip().is_loopback() {
            if self.insecure_no_auth {
                tracing::warn!(
                    bind = %self.bind,
                    "INSECURE: no token and a non-loopback address; \
                     anyone who can reach this port can submit jobs and deploy controllers"
                );
            } else {
                return Err(format!(
                    "refusing to listen on {} without CBC_TRANSFER_API_TOKEN; \
                     set a token, bind a loopback address, or pass --insecure-no-auth",
                    self.bind
                ));
            }
        }
        Ok(())
    }
}
