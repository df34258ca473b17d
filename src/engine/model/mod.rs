//! The job document and what it compiles to: serde types (`spec`), validation
//! into a typed [`job::Job`] with every [`problem::Problem`] located by its
//! JSON pointer, and the compiled dynamics, controller, barrier and
//! condition (`system`, `compiled`). Imports `num`, `expr` and `nn`.

pub mod compiled;
pub mod job;
pub mod problem;
pub mod spec;
pub mod system;

pub use compiled::{Condition, Model, Region};
