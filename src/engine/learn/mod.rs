//! Training (the paper's Algorithm 1) with its certificate checks and
//! checkpoints, and the run-control types a caller hands a transfer.
//! Imports every folder below it.

pub mod run;
pub mod train;
