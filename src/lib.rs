//! cbc-transfer: transfer of certified safety controllers to changed systems.
//!
//! [`engine`] is the mathematics (usable from the CLI and tests alone);
//! the service is a thin shell around it.

// Numerical kernels index several arrays with one loop variable (rows of a
// Jacobian, columns of a batch); iterator chains would hide the algebra.
#![allow(clippy::needless_range_loop)]

pub mod engine;
pub mod export;
pub mod service;
pub mod sim;
