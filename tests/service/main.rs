//! Every test that runs the service, as one test binary: the crate is linked
//! once for all of them (each binary used to link it again) and they share
//! `support` (an application in this process, the real binary, a throw-away
//! PostgreSQL, and a small client of the API). Modules by what they run
//! against:
//! - `router`: the router through `oneshot`, no socket (auth, 404/405, problems);
//! - by resource, an application in this process on a real port and SQLite:
//!   `jobs`, `controllers`, `deployments`, `assumptions` (a verdict under
//!   assumptions through all of them), `errors`, `auth`, `restarts`, `ops`,
//!   `lifecycle` (checks, deletes, retention, idempotency), `plants`
//!   (deployments bound to their plant), `flow` (the real engine), `openapi`
//!   (the spec against the code), `contract` (its examples against its
//!   schemas and the validator) and `generated_jobs` (documents made from
//!   the job schema against the validator);
//! - `process`, `cli_client`, `export`, `firmware`, `browser`, `blackbox`: the
//!   real binary (and a C compiler, ONNX Runtime, Chromium, simulator
//!   processes);
//! - `postgres_cluster`: several processes on a throw-away PostgreSQL;
//! - `faults`: the parts around the service fail (Postgres restarts, a node
//!   frozen past its lease, a full disk, the last release's data, load).

mod support;

mod assumptions;
mod auth;
mod blackbox;
mod browser;
mod cli_client;
mod contract;
mod controllers;
mod deployments;
mod errors;
mod export;
mod faults;
mod firmware;
mod flow;
mod generated_jobs;
mod jobs;
mod lifecycle;
mod openapi;
mod ops;
mod plants;
mod postgres_cluster;
mod process;
mod restarts;
mod router;
