//! The network service around the engine (docs/design.md §3): HTTP API
//! (axum), storage and job queue on SQLite or Postgres (sqlx), workers that
//! run the engine on a dedicated CPU pool, and an in-memory snapshot that
//! answers `/control`.
//!
//! Start with [`Application::build`] and [`Application::run_until_stopped`];
//! [`cli`] wraps them for the binary.

mod api;
pub mod app;
pub mod auth;
mod checks;
pub mod cli;
pub mod config;
pub mod db;
mod deployment_api;
mod deployments;
pub mod error;
mod inspect;
mod json;
mod lifecycle;
mod listener;
mod metrics;
mod observe;
mod pages;
pub mod routes;
mod shards;
mod snapshot;
mod state;
pub mod telemetry;
pub mod worker;

pub use app::Application;
pub use config::{Secret, Settings};
pub use error::ServiceError;
pub use worker::{CbcEngine, TransferEngine};
