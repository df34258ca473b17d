//! The job document and what it compiles to: serde types (`spec`), validation
//! into a typed [`job::Job`] with every [`problem::Problem`] located by its
//! JSON pointer, and the compiled dynamics, controller, barrier and
//! condition (`system`, `compiled`), the plane the pictures show (`plane`), the plant a controller is made
//! for (`plant`: a declared `system` or a fingerprint), the interface of a target known
//! only through a simulator (`simulator`), and the check of a served
//! controller's weights against its job (`served`). Imports `num`, `expr` and `nn`.

pub mod compiled;
pub mod family;
pub mod job;
mod parts;
pub mod plane;
pub mod plant;
pub mod problem;
pub mod served;
pub mod simulator;
pub mod spec;
pub mod system;

pub use compiled::{Model, Region};
