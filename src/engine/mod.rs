//! The certificate engine: pure mathematics, no HTTP, no SQL.
//!
//! Flow: a JSON job document → [`Job`] (validated, `model`) →
//! `verify::source_check` (the source certificate must hold) →
//! `learn::train` (Algorithm 1) interleaved with `verify::certify` → a
//! [`Certificate`] and the controller's [`MlpWeights`]. [`transfer`] runs the
//! whole pipeline and is what the CLI and the service call.
//!
//! The folders are layers, each importing only those below it:
//! `num` < `expr` < `nn` < `model` < `verify` < `learn` < this file.
//! `tests/layers.rs` enforces the rule over the source text.

pub mod expr;
pub mod learn;
pub mod model;
pub mod nn;
pub mod num;
pub mod verify;

pub use learn::run::{
    BestSoFar, Checkpoint, KeptSourceReport, Outcome, Phase, Progress, RunControl,
};
pub use model::job::{Job, Limits};
pub use model::problem::Problem;
pub use nn::mlp::{Mlp, MlpWeights};
pub use verify::certificate::Certificate;

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("invalid job: {}", model::problem::summarize(.0))]
    Invalid(Vec<Problem>),
    /// Each failed condition, located in the job document.
    #[error("source certificate does not hold: {}", model::problem::summarize(.0))]
    SourceCheckFailed(Vec<Problem>),
    /// No controller can be certified (a target family too wide, docs/design.md §9.3).
    #[error("the transfer is impossible: {}", model::problem::summarize(.0))]
    Impossible(Vec<Problem>),
    #[error("internal error: {0}")]
    Internal(String),
    /// The simulated target could not be asked: the job fails, no verdict.
    #[error("{0}")]
    Simulator(#[from] model::simulator::SimulatorError),
}

/// Run a whole transfer: constants, source check, training with periodic
/// certificate checks, final certificate.
pub fn transfer(job: &Job, run: &RunControl) -> Result<Outcome, EngineError> {
    let started = std::time::Instant::now();
    let eta = job.spec().barrier.eta;
    let report = |phase, fraction: Option<f64>| {
        (run.on_progress)(&Progress {
            phase,
            iteration: 0,
            max_iterations: job.spec().training.max_iterations,
            loss: None,
            e: None,
            bound: None,
            eta,
            elapsed_s: started.elapsed().as_secs_f64(),
            fraction,
            simulator: None,
        })
    };
    if job.model().source.is_none() {
        return Err(EngineError::Invalid(vec![source_simulator_refused()]));
    }
    report(Phase::SourceCheck, Some(0.0));
    let target = match (&job.model().target, run.simulator) {
        (Some(known), _) => verify::target::Target::Known(known),
        (None, Some(sim)) => verify::target::Target::simulated(sim),
        (None, None) => return Err(model::simulator::SimulatorError::NotConnected.into()),
    };
    // Declared constants of a simulated target are sampled through it
    // before anything else: a refuted one ends the job before training.
    let source = verify::target::Source::of(job.model(), None);
    let consts = verify::constants::compute_with(job, (&source, &target), run.cancel);
    if run.cancel.load(std::sync::atomic::Ordering::Relaxed) {
        return Ok(Outcome::Cancelled);
    }
    simulator_failure(&target)?;
    let consts = consts.map_err(EngineError::Invalid)?;
    let kept = run.resume.as_ref().and_then(|c| c.source.as_ref());
    let source = match kept.and_then(|k| k.reusable()) {
        Some(report) => report.clone(),
        None => verify::source_check::check(
            job,
            &consts,
            &|f| report(Phase::SourceCheck, Some(f)),
            run.cancel,
        ),
    };
    if run.cancel.load(std::sync::atomic::Ordering::Relaxed) {
        return Ok(Outcome::Cancelled);
    }
    let problems = source.problems();
    if !problems.is_empty() {
        return Err(EngineError::SourceCheckFailed(problems));
    }
    let trainer =
        learn::train::Trainer::with_target(job, &consts, &source, target).with_shards(run.shards);
    if let Some(irreducible) = trainer.irreducible() {
        let problems = verify::family::refusal(irreducible, job);
        if !problems.is_empty() {
            return Err(EngineError::Impossible(problems));
        }
    }
    let outcome = trainer.run(run, started);
    simulator_failure(&trainer.certifier().target)?;
    Ok(outcome)
}

/// What a transfer answers a job whose source is a simulator: its source
/// certificate can be checked, but training and certification against a
/// source seen only at points are not built yet.
pub fn source_simulator_refused() -> Problem {
    Problem {
        path: "/source/dynamics/simulator".into(),
        message: "a source behind a simulator is checked (`cbc-transfer check`, POST /v1/checks) but cannot be trained against or certified yet: give the source as `expressions` or `linear` to run the transfer".into(),
    }
}

/// The first failed simulator call, as the error that ends the job.
fn simulator_failure(target: &verify::target::Target) -> Result<(), EngineError> {
    match target.failure() {
        Some(e) => Err(e.clone().into()),
        None => Ok(()),
    }
}
