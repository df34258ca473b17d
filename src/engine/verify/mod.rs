//! Everything that proves: the Lipschitz constants and their provenance, the
//! source check, rounding bounds of point values, the E pass and the three
//! bounds with the top-down local pass, and the certificate document with
//! what pictures need of it (the certification map, the training history).
//! Imports `num`, `expr`, `nn` and `model`.

pub mod certificate;
pub mod certify;
pub mod check;
pub mod constants;
pub mod family;
pub mod history;
pub mod map;
pub mod precision;
pub mod robustness;
pub mod shard;
pub mod source_check;
mod source_refine;
mod source_simulated;
mod spread;
pub mod target;
pub mod tightening;
