//! The store's own error. The HTTP floor maps it once (an unreachable
//! database or a full disk to a 503 that says so, anything else to a 500
//! whose detail stays in the log); the CLI's `backup` prints it.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DbError {
    /// The database cannot be reached now: the connection was refused or
    /// lost, the pool timed out, or the server is shutting down or starting
    /// up. Nothing was done; the same call may succeed later.
    #[error("the database is unreachable: {0}")]
    Unavailable(sqlx::Error),
    /// The database's disk is full (SQLite's `SQLITE_FULL`, Postgres's
    /// `disk_full`): the statement was rolled back, what is stored is intact,
    /// and writes succeed again once space is freed.
    #[error("the database's disk is full: {0}")]
    DiskFull(sqlx::Error),
    #[error("{0}")]
    Query(sqlx::Error),
    #[error("migrating the database failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The database was migrated by a newer release than this binary.
    #[error(
        "this database was migrated by {written_by} (schema version {applied}), which is newer \
         than this binary, cbc-transfer {binary} (schema versions up to {known}); run \
         {written_by} or later, or restore the backup taken before the upgrade"
    )]
    Downgrade {
        /// `cbc-transfer X.Y.Z`, or "a newer cbc-transfer" when the
        /// database does not say.
        written_by: String,
        applied: i64,
        binary: &'static str,
        known: i64,
    },
    #[error("creating the directory {path}: {source}")]
    Directory {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} already exists; refusing to overwrite it", .0.display())]
    BackupExists(PathBuf),
    #[error("no room for the backup at {}: its disk is full (nothing was left there)", .0.display())]
    BackupDiskFull(PathBuf),
    #[error("the backup path must be UTF-8")]
    BackupPathNotUtf8,
    #[error("stored {what} is unreadable: {message}")]
    Corrupt { what: &'static str, message: String },
}

/// Every query's error is classified once, here: whether it is worth trying
/// again (the database comes back, space is freed) or a fault of its own.
impl From<sqlx::Error> for DbError {
    fn from(error: sqlx::Error) -> DbError {
        match classify(&error) {
            Class::Unavailable => DbError::Unavailable(error),
            Class::DiskFull => DbError::DiskFull(error),
            Class::Other => DbError::Query(error),
        }
    }
}

enum Class {
    Unavailable,
    DiskFull,
    Other,
}

/// SQLite's primary result code for a full disk (extended codes keep it in
/// the low byte).
const SQLITE_FULL: i64 = 13;

fn classify(error: &sqlx::Error) -> Class {
    match error {
        sqlx::Error::Io(_)
        | sqlx::Error::Tls(_)
        | sqlx::Error::Protocol(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::WorkerCrashed
        | sqlx::Error::BeginFailed => Class::Unavailable,
        sqlx::Error::Database(e) => {
            let code = e.code().unwrap_or_default();
            if code.parse::<i64>().is_ok_and(|c| c & 0xff == SQLITE_FULL) || code == "53100" {
                Class::DiskFull
            } else if is_postgres_unavailable(&code) {
                Class::Unavailable
            } else {
                Class::Other
            }
        }
        _ => Class::Other,
    }
}

/// Postgres's SQLSTATEs for a connection that failed or a server that is
/// going away or not up yet: class 08 (connection exception), 57P01–57P03
/// (admin or crash shutdown, cannot connect now), 53300 (too many
/// connections).
fn is_postgres_unavailable(code: &str) -> bool {
    code.starts_with("08") || matches!(code, "57P01" | "57P02" | "57P03" | "53300")
}

impl DbError {
    pub(super) fn corrupt(what: &'static str, error: impl std::fmt::Display) -> DbError {
        DbError::Corrupt {
            what,
            message: error.to_string(),
        }
    }

    /// Whether the same call may succeed later without anyone changing it:
    /// the database comes back, or its disk has room again.
    pub fn is_transient(&self) -> bool {
        matches!(self, DbError::Unavailable(_) | DbError::DiskFull(_))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lost_connections_and_full_disks_are_transient_and_others_are_not() {
        let refused = std::io::Error::from(std::io::ErrorKind::ConnectionRefused);
        assert!(matches!(
            DbError::from(sqlx::Error::Io(refused)),
            DbError::Unavailable(_)
        ));
        assert!(DbError::from(sqlx::Error::PoolTimedOut).is_transient());
        assert!(!DbError::from(sqlx::Error::RowNotFound).is_transient());
        assert!(is_postgres_unavailable("08006"));
        assert!(is_postgres_unavailable("57P01"));
        assert!(!is_postgres_unavailable("23505"));
    }
}
