//! The certificate engine: pure mathematics, no HTTP, no SQL.
//!
//! Flow: a JSON job document → [`Job`] (validated, `model`) →
//! `verify::source_check` (the source certificate must hold) →
//! `learn::train` (Algorithm 1) interleaved with `verify::certify` → a
//! [`Certificate`] and the controller's [`MlpWeights`]. This file is the
//! front door: [`transfer`] runs the whole pipeline, [`check`] the checks
//! before training, [`verify`] a controller's certificate again; the CLI,
//! the service, tests and benches name nothing of the folders below.
//!
//! The folders are layers, each importing only those below it:
//! `num` < `expr` < `nn` < `model` < `verify` < `learn` < this file.
//! `tests/layers.rs` enforces the rule over the source text.

pub(crate) mod expr;
pub(crate) mod learn;
pub(crate) mod model;
pub(crate) mod nn;
pub(crate) mod num;
pub(crate) mod verify;

// The front door: what the outside (the service, the CLI, tests, benches
// and examples) names of the engine is here, never a path through one of
// its folders (`tests/layers.rs` checks it).
pub use learn::run::{
    BestSoFar, Checkpoint, KeptSourceReport, Outcome, Phase, Progress, RunControl,
};
pub use model::family::FamilyInfo;
pub use model::job::{Job, Limits, SECTIONS};
pub use model::plant::Plant;
pub use model::problem::{Problem, summarize};
pub use model::served::served_controller_problems;
pub use model::simulator::{Simulator, SimulatorError, SimulatorStats};
pub use model::spec::{CertificationSpec, ParamValue, SimulatorSpec, TrainingSpec, origin_of};
pub use model::system::{Barrier, Dynamics};
pub use nn::mlp::{LayerWeights, Mlp, MlpWeights};
pub use num::sets::{BoxN, BoxSpec};
pub use verify::certificate;
pub use verify::certificate::{Assumption, Certificate, FamilyReport, Provenance, Verdict};
pub use verify::certify::LocalResult;
pub use verify::check::CheckReport;
pub use verify::history::HistoryPoint;
pub use verify::map::{CertificationMap, MAP_FAILED_BOXES};
pub use verify::shard::{
    Shard, ShardDecodeError, ShardRunner, ShardedPass, decode as decode_shard,
    encode as encode_shard,
};
pub use verify::source_check::{ConditionReport, SourceReport};

use std::sync::atomic::{AtomicBool, Ordering};

/// The inner parts that white-box tests and the kernel benches measure
/// directly — the local pass's box bounds, the warm start's fit, interval
/// products, the evaluators' kernels. Not the engine's interface: nothing
/// in `src/` outside the engine names it (`tests/layers.rs` checks it).
#[doc(hidden)]
pub mod internals {
    pub use super::expr::{Program, Scratch};
    pub use super::learn::train::Trainer;
    pub use super::learn::warm_start;
    pub use super::nn::mlp::{EncloseWs, Layer};
    pub use super::num::gemm::sgemm;
    pub use super::num::grid::Grid;
    pub use super::num::interval::Interval;
    pub use super::verify::certify::Certifier;
    pub use super::verify::target::{Source, Target};
    pub use super::verify::{constants, robustness, source_check};
}

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("invalid job: {}", model::problem::summarize(.0))]
    Invalid(Vec<Problem>),
    /// Each failed condition, located in the job document.
    #[error("source certificate does not hold: {}", model::problem::summarize(.0))]
    SourceCheckFailed(Vec<Problem>),
    /// No controller can meet the engine's bound with this barrier: the rise
    /// of `B` that no input removes exceeds what `η` allows (a target family
    /// too wide, docs/design.md §9.3). Not a proof that no safe controller exists.
    #[error("no controller can meet the engine's bound for this target: {}", model::problem::summarize(.0))]
    Impossible(Vec<Problem>),
    #[error("internal error: {0}")]
    Internal(String),
    /// The caller's cancel flag was set before the checks ended.
    #[error("cancelled")]
    Cancelled,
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
    let kept = run.resume.as_ref().and_then(|c| c.source.as_ref());
    let progress = |f| report(Phase::SourceCheck, Some(f));
    let before = match prepare(job, run.simulator, None, run.cancel, kept, &progress) {
        Err(EngineError::Cancelled) => return Ok(Outcome::Cancelled),
        prepared => prepared?,
    };
    source_holds(&before.source)?;
    let Before {
        target,
        consts,
        source,
        ..
    } = before;
    let trainer =
        learn::train::Trainer::with_target(job, &consts, &source, target).with_shards(run.shards);
    if let Some(irreducible) = trainer.irreducible() {
        possible(verify::family::refusal(irreducible, job))?;
    }
    let outcome = trainer.run(run, started);
    simulator_failure(&trainer.certifier().target)?;
    Ok(outcome)
}

/// Check a job without training (what `cbc-transfer check` and `POST
/// /v1/checks` answer): the constants through its source and target
/// (`source_simulator`, `simulator` when they are one), the relevant cells, the source certificate and the
/// family's irreducible mismatch. A source certificate that does not hold
/// or an impossible transfer is in the report, refused by
/// [`CheckReport::refusal`]; declared constants that do not hold are
/// `Invalid`, a failed simulator call `Simulator`, a set `cancel` `Cancelled`.
pub fn check(
    job: &Job,
    simulator: Option<&dyn Simulator>,
    source_simulator: Option<&dyn Simulator>,
    cancel: &AtomicBool,
) -> Result<CheckReport, EngineError> {
    let started = std::time::Instant::now();
    let Before {
        consts,
        source,
        source_simulator,
        ..
    } = prepare(job, simulator, source_simulator, cancel, None, &|_| {})?;
    let relevant = verify::certify::Certifier::new(job, &consts)
        .count_relevant(cancel)
        .ok_or(EngineError::Cancelled)?;
    let family = verify::family::report(job, &consts);
    let mut report = CheckReport::new(job, &consts, relevant, source, family, started.elapsed());
    report.source_simulator = source_simulator;
    Ok(report)
}

impl CheckReport {
    /// Why a job whose checks ran may not be run: its source certificate
    /// does not hold, or no controller can be certified for its family.
    pub fn refusal(&self) -> Result<(), EngineError> {
        source_holds(&self.source)?;
        possible(self.impossible.clone())
    }
}

/// Recompute the certificate of `controller` for `job` (no training): the
/// constants through the job's target (`simulator` when it is one, asked
/// again), the source certificate, then every bound of the final pass.
/// `training` is what the certificate records of how `controller` was
/// trained.
pub fn verify(
    job: &Job,
    controller: &Mlp,
    training: serde_json::Value,
    simulator: Option<&dyn Simulator>,
    cancel: &AtomicBool,
) -> Result<Certificate, EngineError> {
    if job.model().source.is_none() {
        return Err(EngineError::Invalid(vec![source_simulator_refused()]));
    }
    let before = prepare(job, simulator, None, cancel, None, &|_| {})?;
    source_holds(&before.source)?;
    let trainer =
        learn::train::Trainer::with_target(job, &before.consts, &before.source, before.target);
    let certificate = trainer.certificate(controller, training, cancel);
    simulator_failure(&trainer.certifier().target)?;
    Ok(certificate)
}

/// A job as a process that certifies shards of its passes holds it: its
/// constants computed once, for every shard it is given.
pub struct ShardJob {
    job: Job,
    consts: verify::constants::Constants,
}

impl ShardJob {
    /// The job's constants through its own dynamics (a helper never asks
    /// a simulator: the owner's passes hand it what they need).
    pub fn new(job: Job) -> Result<ShardJob, Vec<Problem>> {
        let consts = verify::constants::compute(&job)?;
        Ok(ShardJob { job, consts })
    }

    /// One shard of a full local pass of `khat`, as the owner's
    /// [`ShardRunner`] plan describes it.
    pub fn certify(
        &self,
        khat: &Mlp,
        shard: &Shard,
        stop_at_failure: bool,
        cancel: &AtomicBool,
    ) -> LocalResult {
        verify::certify::Certifier::new(&self.job, &self.consts).certify_shard(
            khat,
            shard,
            stop_at_failure,
            cancel,
        )
    }
}

/// What every run of a job starts with: its target, its constants, and
/// its source certificate (which may not hold).
struct Before<'a> {
    target: verify::target::Target<'a>,
    consts: verify::constants::Constants,
    source: verify::source_check::SourceReport,
    /// What a simulated source was asked for its check.
    source_simulator: Option<SimulatorStats>,
}

/// The checks `transfer`, `check` and `verify` share. A source report
/// `kept` from an earlier attempt of the same job is used as it is.
fn prepare<'a>(
    job: &'a Job,
    simulator: Option<&'a dyn Simulator>,
    source_simulator: Option<&'a dyn Simulator>,
    cancel: &AtomicBool,
    kept: Option<&KeptSourceReport>,
    progress: &(dyn Fn(f64) + Sync),
) -> Result<Before<'a>, EngineError> {
    let target = match (&job.model().target, simulator) {
        (Some(known), _) => verify::target::Target::Known(known),
        (None, Some(sim)) => verify::target::Target::simulated(sim),
        (None, None) => return Err(model::simulator::SimulatorError::NotConnected.into()),
    };
    // Declared constants of a simulated target are sampled through it
    // before anything else: a refuted one ends the job before training.
    let source_view = verify::target::Source::of(job.model(), source_simulator);
    let consts = verify::constants::compute_with(job, (&source_view, &target), cancel);
    if cancel.load(Ordering::Relaxed) {
        return Err(EngineError::Cancelled);
    }
    simulator_failure(&target)?;
    source_simulator_failure(&source_view)?;
    let consts = consts.map_err(EngineError::Invalid)?;
    let source = match kept.and_then(|k| k.reusable()) {
        Some(report) => report.clone(),
        None => verify::source_check::check_through(job, &consts, &source_view, progress, cancel),
    };
    if cancel.load(Ordering::Relaxed) {
        return Err(EngineError::Cancelled);
    }
    source_simulator_failure(&source_view)?;
    Ok(Before {
        target,
        consts,
        source,
        source_simulator: source_view.stats(),
    })
}

/// The failed conditions of the source certificate, as the error that ends
/// the job.
fn source_holds(source: &verify::source_check::SourceReport) -> Result<(), EngineError> {
    let problems = source.problems();
    match problems.is_empty() {
        true => Ok(()),
        false => Err(EngineError::SourceCheckFailed(problems)),
    }
}

/// The family's refusal (`verify::family::refusal`), as the error that
/// ends the job.
fn possible(refusal: Vec<Problem>) -> Result<(), EngineError> {
    match refusal.is_empty() {
        true => Ok(()),
        false => Err(EngineError::Impossible(refusal)),
    }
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

/// [`simulator_failure`] for a source behind a simulator.
fn source_simulator_failure(source: &verify::target::Source) -> Result<(), EngineError> {
    match source.failure() {
        Some(e) => Err(e.clone().into()),
        None => Ok(()),
    }
}
