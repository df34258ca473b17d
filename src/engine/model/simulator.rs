//! A target known only through a simulator (docs/design.md §6).
//!
//! The engine sees `f̂` only at points, through [`Simulator::step`]; how the
//! points travel (HTTP, batching, retries, concurrency) is the caller's
//! business (`crate::sim` outside the engine). A call either answers every
//! row or fails: the engine never computes a verdict from a partial answer.

use serde::{Deserialize, Serialize};

/// Why the simulator could not answer: which call, and what came back.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum SimulatorError {
    /// A call failed on every attempt; `last` is what the last attempt got.
    #[error(
        "simulator call {call} ({rows} states) to {url} failed after {attempts} attempts: {last}"
    )]
    Failed {
        call: u64,
        rows: usize,
        url: String,
        attempts: u32,
        last: String,
    },
    /// A simulator answered with the wrong number of values.
    #[error("the simulator answered {got} numbers where {expected} were asked for")]
    WrongLength { expected: usize, got: usize },
    /// The job names a simulator, but the caller gave the transfer none.
    #[error("the job's target is a simulator, but none was connected")]
    NotConnected,
}

/// What a transfer asked of the simulator so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SimulatorStats {
    /// HTTP calls answered (retries not counted).
    pub calls: u64,
    /// Failed attempts that were retried.
    pub retries: u64,
    /// States simulated (rows of answered calls).
    pub states: u64,
    /// Seconds spent waiting for answers, summed over concurrent calls'
    /// wall time as the engine saw it.
    pub wait_s: f64,
    /// States answered from states already simulated (the same state and
    /// input), without a call.
    #[serde(default)]
    pub reused: u64,
}

/// `x⁺ = f̂(x, u)` for a batch of states, as the simulator answers it.
pub trait Simulator: Send + Sync {
    /// `x` holds `rows` states (`rows × n`, row-major), `u` the inputs
    /// (`rows × m`); the answer holds `rows × n` next states in order.
    fn step(&self, x: &[f64], u: &[f64], rows: usize) -> Result<Vec<f64>, SimulatorError>;

    fn stats(&self) -> SimulatorStats;
}
