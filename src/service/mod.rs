//! The network service around the engine (docs/design.md §3). Its folders
//! are floors, lowest first: [`store`] (SQLite or Postgres, the job queue),
//! [`run`] (workers that run the engine, sharded certification, the
//! `/control` snapshot and its sync, the retention sweep) and [`http`]
//! (axum: routes, handlers, the one mapping of errors to problem+json). A
//! floor imports only the floors below it; [`metrics`] sits between `store`
//! and `run`, since every floor above the store counts into it. At the top,
//! [`app`] builds and runs the whole, from [`config`]; [`cli`] wraps it for
//! the binary, [`telemetry`] sets up logging.
//!
//! Start with [`Application::build`] and [`Application::run_until_stopped`].

pub mod app;
pub mod cli;
pub mod config;
pub mod http;
mod metrics;
mod run;
pub mod store;
pub mod telemetry;

pub use app::Application;
pub use config::{Secret, Settings};
pub use http::error::ServiceError;
pub use run::worker::{CbcEngine, TransferEngine};
