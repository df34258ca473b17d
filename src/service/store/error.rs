//! The store's own error. The HTTP floor maps it once (to a 500 whose
//! detail stays in the log); the CLI's `backup` prints it.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DbError {
    #[error("{0}")]
    Query(#[from] sqlx::Error),
    #[error("migrating the database failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("creating the directory {path}: {source}")]
    Directory {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} already exists; refusing to overwrite it", .0.display())]
    BackupExists(PathBuf),
    #[error("the backup path must be UTF-8")]
    BackupPathNotUtf8,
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
