//! What a caller hands a transfer (hooks for progress, checkpoints and
//! cancellation) and what it gets back.

use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

use crate::engine::model::simulator::SimulatorStats;
use crate::engine::nn::mlp::MlpWeights;
use crate::engine::verify::certificate::Certificate;
use crate::engine::verify::source_check::SourceReport;

/// Which stage a transfer is in, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    SourceCheck,
    Training,
    Certifying,
}

impl Phase {
    /// The name the API and the CLI give it (its serde name).
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::SourceCheck => "source_check",
            Phase::Training => "training",
            Phase::Certifying => "certifying",
        }
    }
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
    /// For a simulated target: calls, states and waiting so far.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulator: Option<SimulatorStats>,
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
    pub history: Vec<crate::engine::verify::history::HistoryPoint>,
    /// The source check's report, so that a resumed run does not redo it
    /// (checkpoints written before it existed have none).
    #[serde(default)]
    pub source: Option<KeptSourceReport>,
}

/// A source-check report with the engine version that computed it: a
/// resumed run reuses it only from the same version, so an upgrade that
/// changes the check (a soundness fix, say) always runs it again.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct KeptSourceReport {
    pub engine_version: String,
    pub report: SourceReport,
}

impl KeptSourceReport {
    pub fn new(report: &SourceReport) -> KeptSourceReport {
        KeptSourceReport {
            engine_version: ENGINE_VERSION.to_string(),
            report: report.clone(),
        }
    }

    /// The report, if this engine may reuse it.
    pub fn reusable(&self) -> Option<&SourceReport> {
        (self.engine_version == ENGINE_VERSION).then_some(&self.report)
    }
}

/// The version of the engine that writes checkpoints (the crate's).
pub const ENGINE_VERSION: &str = env!("CARGO_PKG_VERSION");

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
    /// The simulator of a job whose target is known only through one.
    pub simulator: Option<&'a dyn crate::engine::model::simulator::Simulator>,
    /// Runs the shards of full local passes elsewhere too (the service on
    /// Postgres); `None` runs them all here.
    pub shards: Option<&'a dyn crate::engine::verify::shard::ShardRunner>,
}

impl<'a> RunControl<'a> {
    /// A run that reports nothing, keeps no checkpoint, starts afresh and
    /// certifies every shard here: set what a caller needs beyond that with
    /// struct update syntax (`RunControl { resume, ..RunControl::quiet(&c) }`).
    pub fn quiet(cancel: &'a AtomicBool) -> RunControl<'a> {
        RunControl {
            cancel,
            on_progress: &|_| {},
            on_checkpoint: &|_| {},
            resume: None,
            simulator: None,
            shards: None,
        }
    }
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
