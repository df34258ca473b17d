//! Every test that runs the service, as one test binary: the crate is linked
//! once for all of them (each binary used to link it again) and they share
//! `support`. Modules by what they run against:
//! - `router`: the router through `oneshot`, no socket (auth, 404/405, problems);
//! - `api`, `flow`, `lifecycle`, `ops`: an application in this process on a
//!   real port and SQLite;
//! - `process`, `cli_client`, `export`, `firmware`, `browser`, `blackbox`: the real binary
//!   (and a C compiler, ONNX Runtime, Chromium, simulator processes);
//! - `postgres_cluster`: several processes on a throw-away PostgreSQL.

mod support;

mod api;
mod blackbox;
mod browser;
mod cli_client;
mod export;
mod firmware;
mod flow;
mod lifecycle;
mod ops;
mod postgres_cluster;
mod process;
mod router;
