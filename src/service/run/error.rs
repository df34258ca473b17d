//! The run floor's own error; the HTTP floor maps it once.

use std::time::Duration;

use crate::engine::Problem;
use crate::engine::model::problem::summarize;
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
    /// States a controller was asked about that it cannot answer for, each
    /// located in the request.
    #[error("{}", summarize(.0))]
    InvalidStates(Vec<Problem>),
    /// The snapshot has not been brought up to date for too long.
    #[error(
        "this process last read the deployments from the database {}, and answers \
         deployment queries only within {:.0} s of that, so that it never serves a \
         controller a deployment no longer names",
        age_in_words(.age),
        .limit.as_secs_f64()
    )]
    Stale {
        age: Option<Duration>,
        limit: Duration,
    },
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

fn age_in_words(age: &Option<Duration>) -> String {
    age.map_or("never".to_string(), |a| {
        format!("{:.1} s ago", a.as_secs_f64())
    })
}
