//! Workers: claim a job from the queue, run the engine on the CPU pool,
//! keep the lease alive, persist progress and checkpoints, store the result.
//!
//! The engine runs on a dedicated rayon pool of `threads` threads, never on
//! the async runtime; it talks back through channels (progress: a `watch`
//! holding the latest report; checkpoints and the result: one ordered
//! `mpsc`), so the async side only waits and writes to the database.

use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{Notify, mpsc, watch};
use tracing::Instrument;

use crate::engine::ShardRunner;
use crate::engine::Simulator;
use crate::engine::served_controller_problems;
use crate::engine::summarize;
use crate::engine::{self, Checkpoint, EngineError, Job, Limits, Outcome, Progress, RunControl};
use crate::service::metrics::Metrics;
use crate::service::run::retry::through_outage;
use crate::service::run::shards::{OwnerShards, ShardHelper};
use crate::service::run::snapshot::{ControlSnapshot, LoadedController};
use crate::service::store::{ClaimedJob, Database, JobStatus, NewController};
use crate::sim::HttpSimulator;

/// The transfer pipeline as the workers see it. The real one is
/// [`CbcEngine`]; tests substitute scripted engines to exercise the queue.
pub trait TransferEngine: Send + Sync + 'static {
    fn transfer(&self, job: &Job, run: &RunControl) -> Result<Outcome, EngineError>;
}

/// [`engine::transfer`].
pub struct CbcEngine;

impl TransferEngine for CbcEngine {
    fn transfer(&self, job: &Job, run: &RunControl) -> Result<Outcome, EngineError> {
        engine::transfer(job, run)
    }
}

/// The HTTP client of a job whose target is a simulator.
pub(crate) fn connect_simulator(job: &Job) -> Result<Option<HttpSimulator>, EngineError> {
    connect(
        &job.spec().target.dynamics.simulator,
        job.n(),
        job.m_target(),
    )
}

/// The HTTP client of a job whose source is a simulator.
pub(crate) fn connect_source_simulator(job: &Job) -> Result<Option<HttpSimulator>, EngineError> {
    connect(
        &job.spec().source.dynamics.simulator,
        job.n(),
        job.m_source(),
    )
}

fn connect(
    spec: &Option<crate::engine::SimulatorSpec>,
    n: usize,
    m: usize,
) -> Result<Option<HttpSimulator>, EngineError> {
    let Some(spec) = spec else {
        return Ok(None);
    };
    HttpSimulator::new(spec, n, m)
        .map(Some)
        .map_err(|e| EngineError::Internal(format!("cannot start the simulator client: {e}")))
}

/// Progress is written to the database at most this often between checkpoints.
const PROGRESS_FLUSH: Duration = Duration::from_secs(1);
/// An idle worker looks at the queue this often even without a wake-up.
const IDLE_POLL: Duration = Duration::from_millis(500);

/// Jobs running in this process: their cancel flags and latest progress.
#[derive(Default)]
pub struct RunRegistry {
    runs: Mutex<HashMap<String, RunHandle>>,
    /// Signalled on every submission so an idle worker claims at once.
    pub wake: Notify,
}

struct RunHandle {
    cancel: Arc<AtomicBool>,
    progress: watch::Receiver<Option<Progress>>,
}

impl RunRegistry {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, RunHandle>> {
        self.runs.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Stop a job running here now, rather than at the next heartbeat.
    pub fn signal_cancel(&self, id: &str) {
        if let Some(run) = self.lock().get(id) {
            run.cancel.store(true, Ordering::Relaxed);
        }
    }

    /// Fresher than the database, which is written at most once a second.
    pub fn latest_progress(&self, id: &str) -> Option<Progress> {
        self.lock()
            .get(id)
            .and_then(|run| run.progress.borrow().clone())
    }
}

/// What the workers share.
pub struct WorkerContext {
    pub db: Database,
    pub runs: Arc<RunRegistry>,
    pub snapshot: Arc<ControlSnapshot>,
    pub metrics: Arc<Metrics>,
    pub pool: Arc<rayon::ThreadPool>,
    pub engine: Arc<dyn TransferEngine>,
    pub limits: Limits,
    pub lease: Duration,
    /// On a shared store, local passes of at least this many top-level
    /// blocks are certified in shards by every process (`None`: never).
    pub shard_min_blocks: Option<u64>,
}

impl WorkerContext {
    /// What an idle worker needs to certify other jobs' shards.
    fn shard_helper(&self) -> ShardHelper<'_> {
        ShardHelper {
            db: &self.db,
            pool: &self.pool,
            lease: self.lease,
            limits: &self.limits,
        }
    }
}

enum EngineEvent {
    Checkpoint(Box<Checkpoint>),
    Done(Result<Outcome, EngineError>),
}

/// Why a run was asked to stop before the engine finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StopReason {
    Cancel,
    Shutdown,
    LostLease,
}

/// One worker: claim, run, repeat, until `shutdown` turns true.
pub async fn run_worker(
    ctx: Arc<WorkerContext>,
    index: usize,
    mut shutdown: watch::Receiver<bool>,
) {
    tracing::debug!(worker = index, "worker started");
    let mut prepared = None;
    while !*shutdown.borrow() {
        match ctx.db.claim_next(ctx.lease).await {
            Ok(Some(claim)) => {
                if let Some(wait_ms) = claim.queue_wait_ms {
                    ctx.metrics
                        .queue_wait(Duration::from_millis(wait_ms.max(0) as u64));
                }
                let span = tracing::info_span!("job", job_id = %claim.id, attempt = claim.attempt);
                run_claimed(&ctx, claim, shutdown.clone())
                    .instrument(span)
                    .await;
            }
            Ok(None) => {
                // Idle: help with other jobs' shards before waiting.
                if ctx.shard_min_blocks.is_some()
                    && ctx.db.is_shared()
                    && ctx
                        .shard_helper()
                        .certify_a_shard(&mut prepared, shutdown.clone())
                        .await
                {
                    continue;
                }
                tokio::select! {
                    _ = ctx.runs.wake.notified() => {}
                    _ = tokio::time::sleep(IDLE_POLL) => {}
                    _ = shutdown.changed() => {}
                }
            }
            Err(error) => {
                tracing::error!(%error, "claiming a job failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
    tracing::debug!(worker = index, "worker stopped");
}

async fn run_claimed(ctx: &WorkerContext, claim: ClaimedJob, shutdown: watch::Receiver<bool>) {
    let job = match parse_claimed(ctx, &claim) {
        Ok(job) => job,
        Err((message, problems)) => {
            // The document was valid at submission; limits may have changed since.
            let error = format!("the stored job document no longer validates: {message}");
            let (id, attempt) = (&claim.id, claim.attempt);
            finish(ctx, id, attempt, JobStatus::Failed, Some(&error), &problems).await;
            return;
        }
    };
    let resume = read_checkpoint(&claim);
    tracing::info!(
        resume_from = resume.as_ref().map(|c| c.iteration),
        "job started"
    );
    let (mut run, events) = Run::start(ctx, &claim, job, resume);
    let result = run.supervise(events, shutdown).await;
    run.conclude(result).await;
}

/// The claimed job, or why its stored document no longer validates (in
/// words, and located where validation locates it).
fn parse_claimed(
    ctx: &WorkerContext,
    claim: &ClaimedJob,
) -> Result<Job, (String, Vec<engine::Problem>)> {
    let doc = serde_json::from_str(&claim.spec).map_err(|e| (e.to_string(), Vec::new()))?;
    Job::from_json(&doc, &ctx.limits).map_err(|p| (engine::summarize(&p), p))
}

fn read_checkpoint(claim: &ClaimedJob) -> Option<Checkpoint> {
    let text = claim.checkpoint.as_deref()?;
    serde_json::from_str(text)
        .inspect_err(|e| tracing::warn!(error = %e, "unreadable checkpoint; starting over"))
        .ok()
}

/// One claimed job while the engine runs it on the pool: what the async side
/// keeps to follow it, keep its lease and write its progress.
struct Run<'c> {
    ctx: &'c WorkerContext,
    id: String,
    attempt: i64,
    job: Arc<Job>,
    cancel: Arc<AtomicBool>,
    progress: watch::Receiver<Option<Progress>>,
    /// The progress last written, so an unchanged report is not written again.
    flushed: Option<Progress>,
    /// The iteration the metrics have counted up to.
    counted_iteration: u64,
    stop: Option<StopReason>,
    /// When the worker claimed the job, for the run-duration histogram.
    started: Instant,
}

impl<'c> Run<'c> {
    /// Register the run and hand the job to the engine pool.
    fn start(
        ctx: &'c WorkerContext,
        claim: &ClaimedJob,
        job: Job,
        resume: Option<Checkpoint>,
    ) -> (Run<'c>, mpsc::UnboundedReceiver<EngineEvent>) {
        let cancel = Arc::new(AtomicBool::new(claim.cancel_requested));
        let (progress_tx, progress) = watch::channel::<Option<Progress>>(None);
        let (event_tx, events) = mpsc::unbounded_channel::<EngineEvent>();
        let handle = RunHandle {
            cancel: cancel.clone(),
            progress: progress.clone(),
        };
        ctx.runs.lock().insert(claim.id.clone(), handle);
        let counted_iteration = resume.as_ref().map(|c| c.iteration).unwrap_or(0);
        let job = Arc::new(job);
        let shards = ctx
            .shard_min_blocks
            .filter(|_| ctx.db.is_shared())
            .map(|min_blocks| OwnerShards {
                db: ctx.db.clone(),
                runtime: tokio::runtime::Handle::current(),
                job_id: claim.id.clone(),
                lease: ctx.lease,
                min_blocks,
                cancel: cancel.clone(),
            });
        let thread = EngineThread {
            shards,
            job: job.clone(),
            engine: ctx.engine.clone(),
            cancel: cancel.clone(),
            resume,
            span: tracing::Span::current(),
        };
        ctx.pool.spawn(move || thread.run(progress_tx, event_tx));
        let run = Run {
            ctx,
            id: claim.id.clone(),
            attempt: claim.attempt,
            job,
            cancel,
            progress,
            flushed: None,
            counted_iteration,
            stop: None,
            started: Instant::now(),
        };
        (run, events)
    }

    /// Follow the engine until its result: save checkpoints and progress,
    /// keep the lease, turn a cancel, a lost lease or a shutdown into a stop.
    async fn supervise(
        &mut self,
        mut events: mpsc::UnboundedReceiver<EngineEvent>,
        mut shutdown: watch::Receiver<bool>,
    ) -> Result<Outcome, EngineError> {
        let mut heartbeat = tokio::time::interval(self.ctx.lease / 4);
        let mut flush = tokio::time::interval(PROGRESS_FLUSH);
        let result = loop {
            tokio::select! {
                event = events.recv() => match event {
                    Some(EngineEvent::Checkpoint(checkpoint)) => self.save(Some(&checkpoint)).await,
                    Some(EngineEvent::Done(result)) => break result,
                    None => break Err(EngineError::Internal("the engine thread ended without a result".into())),
                },
                _ = heartbeat.tick() => self.heartbeat().await,
                _ = flush.tick() => {
                    let progress = self.progress.borrow().clone();
                    if progress.is_some() && progress != self.flushed {
                        self.save(None).await;
                    }
                }
                _ = shutdown.changed(), if self.stop.is_none() => {
                    tracing::info!("shutting down: stopping the run at its next cancellation point");
                    self.request_stop(StopReason::Shutdown);
                }
            }
        };
        // Checkpoints sent just before the result are still in the channel.
        while let Ok(EngineEvent::Checkpoint(checkpoint)) = events.try_recv() {
            self.save(Some(&checkpoint)).await;
        }
        result
    }

    fn request_stop(&mut self, reason: StopReason) {
        self.cancel.store(true, Ordering::Relaxed);
        if reason == StopReason::Cancel {
            self.stop.get_or_insert(reason);
        } else {
            self.stop = Some(reason);
        }
    }

    async fn heartbeat(&mut self) {
        match self
            .ctx
            .db
            .heartbeat(&self.id, self.attempt, self.ctx.lease)
            .await
        {
            Ok(Some(true)) => self.request_stop(StopReason::Cancel),
            Ok(Some(false)) => {}
            Ok(None) => {
                tracing::warn!("lost the lease on this job; stopping this run");
                self.request_stop(StopReason::LostLease);
            }
            Err(error) => tracing::warn!(%error, "heartbeat failed"),
        }
    }

    /// Whether a checkpoint may still be resumed from. The engine checkpoints
    /// whenever it stops early, since it cannot tell a shutdown (which
    /// resumes) from a cancel (which never does); writing a large network's
    /// checkpoint as JSON took longer than the cancel itself.
    fn resumable(&self) -> bool {
        !self.cancel.load(Ordering::Relaxed) || self.stop == Some(StopReason::Shutdown)
    }

    fn count_iterations(&mut self, progress: &Progress) {
        if progress.iteration > self.counted_iteration {
            let new = progress.iteration - self.counted_iteration;
            self.ctx.metrics.training_iterations(new);
            self.counted_iteration = progress.iteration;
        }
    }

    /// Write the latest progress, and the checkpoint when it may be resumed.
    async fn save(&mut self, checkpoint: Option<&Checkpoint>) {
        let Some(progress) = self.progress.borrow().clone() else {
            return;
        };
        self.count_iterations(&progress);
        let progress_text = serde_json::to_string(&progress).expect("progress serialises");
        let checkpoint_text = checkpoint
            .filter(|_| self.resumable())
            .map(|c| serde_json::to_string(c).expect("checkpoints serialise"));
        let saved = self.ctx.db.save_progress(
            &self.id,
            self.attempt,
            &progress_text,
            checkpoint_text.as_deref(),
        );
        match saved.await {
            Ok(true) => self.flushed = Some(progress),
            Ok(false) => {
                // Fenced: another run claimed the job after this one's lease
                // ran out (this process was stopped, or cut off).
                tracing::warn!(
                    "this run's write was refused: another run holds the job now; stopping this run"
                );
                self.request_stop(StopReason::LostLease);
            }
            Err(error) => tracing::warn!(%error, "saving progress failed"),
        }
    }

    /// Record how the run ended: its controller, a cancel, a hand-back to
    /// the queue at shutdown, or a failure.
    async fn conclude(mut self, result: Result<Outcome, EngineError>) {
        let (ctx, id, attempt) = (self.ctx, self.id.clone(), self.attempt);
        ctx.runs.lock().remove(&id);
        let final_progress = self.progress.borrow().clone();
        if let Some(p) = &final_progress {
            self.count_iterations(p);
            if let Some(stats) = &p.simulator {
                ctx.metrics.simulator(stats);
            }
        }
        ctx.metrics
            .job_run(run_outcome(&result, self.stop), self.started.elapsed());
        match result {
            Ok(Outcome::Finished {
                controller,
                certificate,
            }) => {
                let finished = FinishedRun {
                    weights: controller,
                    certificate: *certificate,
                    final_progress,
                };
                store_controller(ctx, &id, attempt, &self.job, finished).await;
            }
            Ok(Outcome::Cancelled) => match self.stop {
                Some(StopReason::Shutdown) => hand_back(ctx, &id, attempt).await,
                Some(StopReason::LostLease) => {}
                _ => finish(ctx, &id, attempt, JobStatus::Cancelled, None, &[]).await,
            },
            Err(error) => {
                tracing::warn!(%error, "job failed");
                let message = error.to_string();
                let problems = match &error {
                    EngineError::Invalid(problems)
                    | EngineError::SourceCheckFailed(problems)
                    | EngineError::Impossible(problems) => problems.as_slice(),
                    _ => &[],
                };
                finish(
                    ctx,
                    &id,
                    attempt,
                    JobStatus::Failed,
                    Some(&message),
                    problems,
                )
                .await;
            }
        }
    }
}

/// What the engine's pool thread owns for one run.
struct EngineThread {
    job: Arc<Job>,
    /// Shares the run's large local passes with other processes.
    shards: Option<OwnerShards>,
    engine: Arc<dyn TransferEngine>,
    cancel: Arc<AtomicBool>,
    resume: Option<Checkpoint>,
    /// The job's span, so the engine's log lines carry the job id.
    span: tracing::Span,
}

impl EngineThread {
    /// Run the transfer, reporting progress, checkpoints and the result; a
    /// panic becomes an internal error of this job instead of a lost thread.
    fn run(
        self,
        progress_tx: watch::Sender<Option<Progress>>,
        event_tx: mpsc::UnboundedSender<EngineEvent>,
    ) {
        let _entered = self.span.enter();
        let checkpoint_tx = event_tx.clone();
        let on_progress = move |p: &Progress| {
            progress_tx.send_replace(Some(p.clone()));
        };
        let on_checkpoint = move |c: &Checkpoint| {
            let _ = checkpoint_tx.send(EngineEvent::Checkpoint(Box::new(c.clone())));
        };
        // A simulated target's client lives on this thread for the run.
        let simulator = match connect_simulator(&self.job) {
            Ok(s) => s,
            Err(e) => {
                let _ = event_tx.send(EngineEvent::Done(Err(e)));
                return;
            }
        };
        let run = RunControl {
            cancel: &self.cancel,
            on_progress: &on_progress,
            on_checkpoint: &on_checkpoint,
            resume: self.resume,
            simulator: simulator.as_ref().map(|s| s as &dyn Simulator),
            shards: self.shards.as_ref().map(|s| s as &dyn ShardRunner),
        };
        let transfer = AssertUnwindSafe(|| self.engine.transfer(&self.job, &run));
        let result = std::panic::catch_unwind(transfer).unwrap_or_else(|panic| {
            let message = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(EngineError::Internal(format!(
                "the engine panicked: {message}"
            )))
        });
        let _ = event_tx.send(EngineEvent::Done(result));
    }
}

/// How a run ended, as the run-duration histogram labels it.
fn run_outcome(result: &Result<Outcome, EngineError>, stop: Option<StopReason>) -> &'static str {
    match (result, stop) {
        (Ok(Outcome::Finished { certificate, .. }), _) => {
            JobStatus::from(certificate.verdict).as_str()
        }
        (Ok(Outcome::Cancelled), Some(StopReason::Shutdown)) => "handed_back",
        (Ok(Outcome::Cancelled), Some(StopReason::LostLease)) => "lost_lease",
        (Ok(Outcome::Cancelled), _) => JobStatus::Cancelled.as_str(),
        (Err(_), _) => JobStatus::Failed.as_str(),
    }
}

async fn hand_back(ctx: &WorkerContext, id: &str, attempt: i64) {
    match through_outage("handing the job back", || ctx.db.hand_back(id, attempt)).await {
        Err(error) => {
            tracing::error!(%error, "could not hand the job back; it will be recovered at start")
        }
        Ok(_) => {
            tracing::info!("job handed back to the queue; it resumes from its last checkpoint")
        }
    }
}

async fn finish(
    ctx: &WorkerContext,
    id: &str,
    attempt: i64,
    status: JobStatus,
    error: Option<&str>,
    problems: &[engine::Problem],
) {
    // Located problems of a job that failed because of its document.
    let problems = (!problems.is_empty())
        .then(|| serde_json::to_string(problems).expect("problems serialise"));
    let write = || {
        ctx.db
            .finish_job(id, attempt, status, error, problems.as_deref())
    };
    match through_outage("recording the end of the job", write).await {
        Ok(()) => {
            ctx.metrics.job_finished(status);
            tracing::info!(status = status.as_str(), "job ended");
        }
        Err(e) => tracing::error!(error = %e, "recording the end of the job failed"),
    }
}

/// What a run that reached a verdict hands to the store.
struct FinishedRun {
    weights: engine::MlpWeights,
    certificate: engine::Certificate,
    final_progress: Option<Progress>,
}

async fn store_controller(
    ctx: &WorkerContext,
    id: &str,
    attempt: i64,
    job: &Job,
    finished: FinishedRun,
) {
    let FinishedRun {
        weights,
        certificate,
        final_progress,
    } = finished;
    let verdict = certificate.verdict;
    let controller_id = uuid::Uuid::new_v4().to_string();
    let misfits = served_controller_problems(job, &weights);
    if !misfits.is_empty() {
        let message = format!(
            "the engine returned weights that do not fit the job: {}",
            summarize(&misfits)
        );
        finish(ctx, id, attempt, JobStatus::Failed, Some(&message), &[]).await;
        return;
    }
    let loaded = match LoadedController::from_weights(
        controller_id.clone(),
        verdict,
        certificate.assumptions.clone(),
        job.state().clone(),
        &weights,
    ) {
        Ok(loaded) => loaded.with_family(certificate.family.as_ref().map(|f| f.family.clone())),
        Err(error) => {
            let message = format!("the engine returned unusable weights: {error}");
            finish(ctx, id, attempt, JobStatus::Failed, Some(&message), &[]).await;
            return;
        }
    };
    let weights_text = serde_json::to_string(&weights).expect("weights serialise");
    let certificate_text = serde_json::to_string(&certificate).expect("certificates serialise");
    // The job resource reports the final certificate's bound and E, not
    // those of the last check before tightening.
    let final_progress = final_progress.map(|p| Progress {
        bound: Some(certificate.bound),
        e: Some(certificate.e),
        ..p
    });
    let progress_text =
        final_progress.map(|p| serde_json::to_string(&p).expect("progress serialises"));
    let record = NewController {
        id: &controller_id,
        job_id: id,
        verdict,
        input_dim: weights.input_dim,
        output_dim: weights.output_dim,
        state_lower: &job.state().lo,
        state_upper: &job.state().hi,
        controller_sha256: &certificate.controller_sha256,
        weights: &weights_text,
        certificate: &certificate_text,
    };
    let write = || {
        ctx.db
            .finish_with_controller(attempt, &record, progress_text.as_deref())
    };
    match through_outage("storing the controller", write).await {
        Ok(true) => {
            ctx.snapshot.insert_controller(Arc::new(loaded));
            let status = JobStatus::from(verdict);
            ctx.metrics.job_finished(status);
            ctx.metrics.certification_cells(
                certificate.cells.relevant,
                certificate.cells.boxes_evaluated,
            );
            tracing::info!(
                status = status.as_str(),
                controller_id = %controller_id,
                bound = certificate.bound,
                margin = certificate.margin,
                "job ended"
            );
        }
        Ok(false) => tracing::warn!("another run owns the job now; this result is dropped"),
        Err(error) => tracing::error!(
            %error,
            "storing the controller failed; the job runs again from its last checkpoint once its lease runs out"
        ),
    }
}

/// Take back jobs whose lease expired, until `shutdown`.
///
/// After the database was out of reach, nothing is taken back for one
/// `lease`: every run's heartbeats failed too, so their leases ran out
/// without any process having died, and the runs still alive renew them
/// within a quarter lease of the database's return. Taking them back at
/// once would only make every job run again from its last checkpoint.
pub async fn run_reaper(
    db: Database,
    lease: Duration,
    max_attempts: u32,
    mut shutdown: watch::Receiver<bool>,
) {
    let mut tick = tokio::time::interval((lease / 2).max(Duration::from_millis(100)));
    let mut unreachable_at: Option<Instant> = None;
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = shutdown.changed() => return,
        }
        if unreachable_at.is_some_and(|at| at.elapsed() < lease) {
            if db.check_ready().await.is_err() {
                unreachable_at = Some(Instant::now());
            }
            continue;
        }
        match db.reap_expired(max_attempts).await {
            Ok(r) if r != Default::default() => {
                tracing::warn!(?r, "took back jobs with expired leases")
            }
            Ok(_) => {}
            Err(error) => {
                if error.is_transient() {
                    unreachable_at = Some(Instant::now());
                }
                tracing::warn!(%error, "lease reaper failed");
            }
        }
    }
}
