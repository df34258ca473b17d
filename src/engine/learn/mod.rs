//! Training (the paper's Algorithm 1) with its certificate checks and
//! checkpoints, the affine start it begins from (`warm_start`), the
//! regression data of a simulated target (`inverse`), and
//! the run-control types a caller hands a transfer.
//! Imports every folder below it.

pub mod inverse;
pub mod members;
pub mod run;
pub mod train;
pub mod warm_start;
