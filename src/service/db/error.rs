//! The storage layer's own error, mapped once into
//! [`crate::service::ServiceError::Database`] (a 500 whose detail stays in
//! the log).

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DbError {
    #[error("{0}")]
    Query(#[from] sqlx::Error),
    #[error("migrating the database failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("creating the database directory {path}: {source}")]
    Directory {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("stored {what} is unreadable: {message}")]
    Corrupt { what: &'static str, message: String },
}

impl DbError {
    pub(super) fn corrupt(what: &'static str, error: impl std::fmt::Display) -> DbError {
        DbError::Corrupt {
            what,
            message: error.to_string(),
        }
    }
}
