//! The application: build (bind, open and migrate the database, recover
//! jobs), then run until a shutdown signal, then drain within a bound.

use std::fs::File;
use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use anyhow::Context;
use axum::http::HeaderValue;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, watch};

use crate::service::config::{Secret, Settings};
use crate::service::http::auth::Auth;
use crate::service::http::listener::ProblemListener;
use crate::service::http::observe;
use crate::service::http::state::{AppState, Shared};
use crate::service::metrics::Metrics;
use crate::service::run::deployment_sync;
use crate::service::run::snapshot::ControlSnapshot;
use crate::service::run::sweep::Sweep;
use crate::service::run::worker::{self, RunRegistry, WorkerContext};
use crate::service::store::Database;

pub struct Application {
    listener: TcpListener,
    local_addr: SocketAddr,
    state: AppState,
    settings: Settings,
    worker_context: Arc<WorkerContext>,
    shutdown_tx: watch::Sender<bool>,
    cors_origins: Vec<HeaderValue>,
    // Held for the application's lifetime: one server per SQLite file.
    _lock: Option<File>,
}

/// An exclusive lock on `<db>.lock` (SQLite only; its directories are
/// created first). It makes "every job marked running belongs to a dead
/// process" true at start-up, which is what lets a restart resume those jobs
/// at once instead of waiting for their leases.
fn lock_database(database: &Path) -> anyhow::Result<File> {
    if let Some(parent) = database.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let mut name = database.as_os_str().to_owned();
    name.push(".lock");
    let path = PathBuf::from(name);
    let file = File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    file.try_lock().map_err(|_| {
        anyhow::anyhow!(
            "another cbc-transfer server is using {} (lock {} is held)",
            database.display(),
            path.display()
        )
    })?;
    Ok(file)
}

impl Application {
    pub async fn build(settings: Settings) -> anyhow::Result<Application> {
        settings.check_tokens().map_err(anyhow::Error::msg)?;
        settings.check_exposure().map_err(anyhow::Error::msg)?;
        let cors_origins = observe::cors_origins(&settings.cors_origins)
            .map_err(|e| anyhow::anyhow!("CBC_TRANSFER_CORS_ORIGINS: {e}"))?;
        let lock = match settings.database.sqlite_file() {
            Some(file) => Some(lock_database(file)?),
            None => None,
        };
        let db = Database::open(&settings.database)
            .await
            .with_context(|| format!("opening the database {}", settings.database))?;
        let recovered = db.recover_orphans(settings.max_attempts).await?;
        if recovered != Default::default() {
            tracing::warn!(
                requeued = recovered.requeued,
                failed = recovered.failed,
                cancelled = recovered.cancelled,
                "recovered jobs left running by a previous process"
            );
        }

        let snapshot = Arc::new(
            if db.is_shared() {
                ControlSnapshot::shared(deployment_sync::STALE_AFTER)
            } else {
                ControlSnapshot::default()
            }
            .with_cache_capacity(settings.controller_cache),
        );
        deployment_sync::sync(&db, &snapshot)
            .await
            .context("loading the deployed controllers")?;

        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(settings.threads.max(1))
            .thread_name(|i| format!("cbc-train-{i}"))
            .start_handler(|_| lower_thread_priority())
            .build()
            .context("starting the training thread pool")?;
        let pool = Arc::new(pool);
        let runs = Arc::new(RunRegistry::default());
        let metrics = Arc::new(Metrics::new());
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let worker_context = Arc::new(WorkerContext {
            db: db.clone(),
            runs: runs.clone(),
            snapshot: snapshot.clone(),
            metrics: metrics.clone(),
            pool: pool.clone(),
            engine: settings.engine.clone(),
            limits: settings.limits.clone(),
            lease: settings.lease,
            shard_min_blocks: settings.shard_min_blocks,
        });
        let state = Arc::new(Shared {
            db,
            snapshot,
            runs,
            metrics,
            auth: Auth::new(
                settings.api_token.as_ref().map(Secret::expose),
                settings.control_token.as_ref().map(Secret::expose),
            ),
            limits: settings.limits.clone(),
            max_queued_jobs: settings.max_queued_jobs,
            simulators: settings.simulators.clone(),
            submissions: Semaphore::new(settings.max_concurrent_submissions.max(1)),
            checks: Semaphore::new(settings.max_concurrent_checks.max(1)),
            pool,
            idempotency_ttl: settings.idempotency_ttl,
            workers_expected: settings.workers,
            workers_alive: Arc::new(AtomicUsize::new(0)),
            shutdown: shutdown_rx,
        });

        let listener = TcpListener::bind(settings.bind)
            .await
            .with_context(|| format!("binding {}", settings.bind))?;
        let local_addr = listener.local_addr()?;
        Ok(Application {
            listener,
            local_addr,
            state,
            settings,
            worker_context,
            shutdown_tx,
            cors_origins,
            _lock: lock,
        })
    }

    pub fn port(&self) -> u16 {
        self.local_addr.port()
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The routes with their layers, as `run_until_stopped` serves them (no
    /// workers run): for driving requests through `oneshot` in tests.
    pub fn router(&self) -> axum::Router {
        let router = crate::service::http::router(
            self.state.clone(),
            self.settings.max_body_bytes,
            self.settings.request_timeout,
        );
        // Outside every route's own layers: a preflight is answered before
        // authorisation (browsers send it without credentials).
        match observe::cors(&self.cors_origins) {
            Some(cors) => router.layer(cors),
            None => router,
        }
    }

    /// Serve until `shutdown` completes; then stop accepting, hand running
    /// jobs back to the queue (they checkpoint and resume at next start) and
    /// return, within the configured shutdown timeout.
    pub async fn run_until_stopped(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let app = self.router();
        let Application {
            listener,
            local_addr,
            state,
            settings,
            worker_context,
            shutdown_tx,
            cors_origins: _,
            _lock,
        } = self;
        tracing::info!(addr = %local_addr, workers = settings.workers, threads = settings.threads, "listening");

        let mut tasks = tokio::task::JoinSet::new();
        for index in 0..settings.workers {
            let ctx = worker_context.clone();
            let stop = shutdown_tx.subscribe();
            let alive = state.workers_alive.clone();
            tasks.spawn(async move {
                alive.fetch_add(1, Ordering::Relaxed);
                // Decrements even if the worker panics, so /readyz notices.
                let _alive = AliveGuard(alive);
                worker::run_worker(ctx, index, stop).await;
            });
        }
        tasks.spawn(worker::run_reaper(
            state.db.clone(),
            (settings.lease / 2).max(Duration::from_millis(100)),
            settings.max_attempts,
            shutdown_tx.subscribe(),
        ));

        let sweep = Sweep {
            db: state.db.clone(),
            snapshot: state.snapshot.clone(),
            retention: settings.retention,
            idempotency_ttl: settings.idempotency_ttl,
        };
        tasks.spawn(sweep.run(shutdown_tx.subscribe()));

        tasks.spawn(deployment_sync::follow_changes(
            state.db.clone(),
            state.snapshot.clone(),
            state.runs.clone(),
            shutdown_tx.subscribe(),
        ));

        let mut stop_serving = shutdown_tx.subscribe();
        let server =
            axum::serve(ProblemListener(listener), app).with_graceful_shutdown(async move {
                let _ = stop_serving.wait_for(|stopping| *stopping).await;
            });
        let mut server = tokio::spawn(server.into_future());

        let server_error = tokio::select! {
            () = shutdown => None,
            result = &mut server => Some(result),
        };
        tracing::info!("shutting down");
        let _ = shutdown_tx.send(true);

        let drain = async {
            if server_error.is_none() {
                let _ = (&mut server).await;
            }
            while tasks.join_next().await.is_some() {}
        };
        if tokio::time::timeout(settings.shutdown_timeout, drain)
            .await
            .is_err()
        {
            tracing::warn!(
                timeout_s = settings.shutdown_timeout.as_secs_f64(),
                "shutdown timed out; unfinished jobs resume from their last checkpoint at the next start"
            );
            tasks.abort_all();
            server.abort();
        }
        if tokio::time::timeout(Duration::from_secs(2), state.db.close())
            .await
            .is_err()
        {
            tracing::warn!("database connections still busy at exit");
        }
        tracing::info!("stopped");
        match server_error {
            Some(Ok(Err(e))) => Err(anyhow::Error::new(e).context("the HTTP server failed")),
            Some(Err(e)) => Err(anyhow::Error::new(e).context("the HTTP server task failed")),
            _ => Ok(()),
        }
    }
}

struct AliveGuard(Arc<AtomicUsize>);

impl Drop for AliveGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Training threads yield the CPU to the HTTP runtime, so that `/control`
/// answers do not queue behind certificate passes (docs/design.md §4: p99 ≤ 5 ms
/// while a job trains). On Linux the nice value is per thread.
fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid and setpriority have no memory-safety preconditions;
        // a failure (e.g. a seccomp filter) only leaves the priority as it was.
        let failed = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, TRAINING_NICE) != 0
        };
        if failed {
            tracing::debug!("could not lower the priority of a training thread");
        }
    }
}

/// The nice value of training threads (0 is the default, 19 the lowest).
#[cfg(target_os = "linux")]
const TRAINING_NICE: libc::c_int = 10;
