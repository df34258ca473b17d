//! The run floor's own error; the HTTP floor maps it once.

use std::time::Duration;

use crate::engine::Problem;
use crate::engine::summarize;
use crate::service::store::DbError;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{what} {id} does not exist")]
    NotFound { what: &'static str, id: String },
    /// Weights that do not make a network (stored ones, or the engine's).
    #[error("stored weights of controller {id} are invalid: {detail}")]
    InvalidWeights { id: String, detail: String },
    #[error("stored weights of {id} do not parse: {source}")]
    UnreadableWeights {
        id: String,
        source: serde_json::Error,
    },
    /// Stored weights that make a network but not one for their job (a
    /// dimension, the normalisation, an output clamp outside `Û`), each
    /// problem located in the weights document.
    #[error("the stored weights of controller {id} do not fit its job: {}", summarize(.problems))]
    WeightsDoNotFitJob { id: String, problems: Vec<Problem> },
    /// A stored job document that no longer reads as a job.
    #[error("stored job {id} does not read as a job: {detail}")]
    UnreadableJob { id: String, detail: String },
    #[error("stored certificate of {id} does not parse: {source}")]
    UnreadableCertificate {
        id: String,
        source: serde_json::Error,
    },
    /// States a controller was asked about that it cannot answer for, each
    /// located in the request.
    #[error("{}", summarize(.0))]
    InvalidStates(Vec<Problem>),
    /// The snapshot is older than the operator allows for deployment queries.
    #[error(
        "this process last read the deployments from the database {:.1} s ago, longer than \
         the {:.1} s its operator allows for answering deployment queries (the database is \
         out of reach, or reading it fails)",
        .age.as_secs_f64(),
        .limit.as_secs_f64()
    )]
    Stale { age: Duration, limit: Duration },
    #[error(transparent)]
    Store(#[from] DbError),
}

impl RunError {
    pub fn not_found(what: &'static str, id: &str) -> RunError {
        RunError::NotFound {
            what,
            id: id.to_string(),
        }
    }
}
