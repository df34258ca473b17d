//! State shared by the handlers.

use std::sync::Arc;
use std::sync::atomic::AtomicUsize;
use std::time::Duration;

use tokio::sync::{Semaphore, watch};

use crate::engine::Limits;
use crate::service::http::auth::Auth;
use crate::service::metrics::Metrics;
use crate::service::run::snapshot::ControlSnapshot;
use crate::service::run::worker::RunRegistry;
use crate::service::store::Database;

pub type AppState = Arc<Shared>;

pub struct Shared {
    pub db: Database,
    pub snapshot: Arc<ControlSnapshot>,
    pub runs: Arc<RunRegistry>,
    pub metrics: Arc<Metrics>,
    pub auth: Auth,
    pub limits: Limits,
    pub max_queued_jobs: usize,
    /// Simulator origins jobs may name (`CBC_TRANSFER_SIMULATORS`).
    pub simulators: Vec<String>,
    /// Submissions being validated; a full semaphore means 503.
    pub submissions: Semaphore,
    /// `POST /v1/checks` running; a full semaphore means 503.
    pub checks: Semaphore,
    /// The training pool (nice 10), which checks run on too.
    pub pool: Arc<rayon::ThreadPool>,
    pub idempotency_ttl: Duration,
    pub workers_expected: usize,
    pub workers_alive: Arc<AtomicUsize>,
    /// Turns true at shutdown; event streams end on it.
    pub shutdown: watch::Receiver<bool>,
}
