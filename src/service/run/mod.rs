//! What runs beside the requests: workers that claim jobs and run the
//! engine on the training pool ([`worker`]), sharded certification on a
//! shared store ([`shards`]), the in-memory controllers `/control` answers
//! from ([`snapshot`]) kept in step with the deployments table
//! ([`deployment_sync`]), and the retention sweep ([`sweep`]). Errors are
//! [`RunError`]; nothing here knows HTTP.

pub mod deployment_sync;
mod error;
pub mod shards;
pub mod snapshot;
pub mod sweep;
pub mod worker;

pub use error::RunError;
