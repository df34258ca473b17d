//! cbc-transfer: transfer of certified safety controllers to changed systems.
//!
//! [`engine`] is the mathematics (usable from the CLI and tests alone);
//! the service is a thin shell around it.

pub mod engine;
pub mod service;
