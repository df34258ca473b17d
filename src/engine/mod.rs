//! The certificate engine: pure mathematics, no HTTP, no SQL.
//!
//! Flow: a JSON job document → [`job::Job`] (validated) → [`source_check`]
//! (the source certificate must hold) → [`train`] (Algorithm 1) interleaved
//! with [`certify`] → a [`certificate::Certificate`] and the controller's
//! [`mlp::MlpWeights`]. [`transfer`] runs the whole pipeline and is what the
//! CLI and the service call.

pub mod certificate;
pub mod certify;
pub mod constants;
pub mod expr;
pub mod gemm;
pub mod grid;
pub mod history;
pub mod interval;
pub mod job;
pub mod map;
pub mod mlp;
pub mod model;
pub mod network;
pub mod precision;
pub mod quadratic;
pub mod sets;
pub mod source_check;
pub mod spec;
pub mod system;
pub mod train;

pub use certificate::Certificate;
pub use job::{Job, Limits, Problem};
pub use mlp::{Mlp, MlpWeights};

use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

/// Which stage a transfer is in, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    SourceCheck,
    Training,
    Certifying,
}

/// A progress report; `E` and `bound` are known only after a certificate check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub phase: Phase,
    pub iteration: u64,
    pub max_iterations: u64,
    pub loss: Option<f64>,
    #[serde(rename = "E")]
    pub e: Option<f64>,
    pub bound: Option<f64>,
    pub eta: f64,
    pub elapsed_s: f64,
    /// Fraction of the current phase done, where it is known.
    pub fraction: Option<f64>,
}

/// Everything needed to continue training where it stopped: the f32
/// parameters, Adam's moments, the iteration and the best network so far.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Checkpoint {
    pub iteration: u64,
    pub params: Vec<f32>,
    pub adam_m: Vec<f32>,
    pub adam_v: Vec<f32>,
    pub rng_state: Vec<u8>,
    pub best: Option<BestSoFar>,
    pub elapsed_s: f64,
    /// The certificate checks so far (absent in checkpoints of 0.3.0).
    #[serde(default)]
    pub history: Vec<history::HistoryPoint>,
}

/// The best network seen at a certificate check, with its bound.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct BestSoFar {
    pub iteration: u64,
    pub params: Vec<f32>,
    pub bound: f64,
}

/// Hooks the caller gives a transfer: progress, checkpoints and cancellation.
/// All are called from the engine's worker threads.
pub struct RunControl<'a> {
    pub cancel: &'a AtomicBool,
    pub on_progress: &'a (dyn Fn(&Progress) + Sync),
    /// Called at every certificate check with a state to resume from.
    pub on_checkpoint: &'a (dyn Fn(&Checkpoint) + Sync),
    pub resume: Option<Checkpoint>,
}

/// How a transfer ended when it did not fail.
#[derive(Debug, Clone)]
pub enum Outcome {
    /// A certificate was computed; its `verdict` says whether it certifies.
    Finished {
        controller: MlpWeights,
        certificate: Box<Certificate>,
    },
    Cancelled,
}

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("invalid job: {}", job::summarize(.0))]
    Invalid(Vec<Problem>),
    #[error("source certificate does not hold: {0}")]
    SourceCheckFailed(String),
    #[error("internal error: {0}")]
    Internal(String),
}

/// Run a whole transfer: constants, source check, training with periodic
/// certificate checks, final certificate.
pub fn transfer(job: &Job, run: &RunControl) -> Result<Outcome, EngineError> {
    let started = std::time::Instant::now();
    let eta = job.spec.barrier.eta;
    let report = |phase, fraction: Option<f64>| {
        (run.on_progress)(&Progress {
            phase,
            iteration: 0,
            max_iterations: job.spec.training.max_iterations,
            loss: None,
            e: None,
            bound: None,
            eta,
            elapsed_s: started.elapsed().as_secs_f64(),
            fraction,
        })
    };
    report(Phase::SourceCheck, Some(0.0));
    let consts = constants::compute(job).map_err(EngineError::Invalid)?;
    let source = source_check::check(
        job,
        &consts,
        &|f| report(Phase::SourceCheck, Some(f)),
        run.cancel,
    );
    if run.cancel.load(std::sync::atomic::Ordering::Relaxed) {
        return Ok(Outcome::Cancelled);
    }
    if let Some(why) = source.failure() {
        return Err(EngineError::SourceCheckFailed(why));
    }
    train::Trainer::new(job, &consts, &source).run(run, started)
}
