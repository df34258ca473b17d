//! Where the store lives: a SQLite file (the default, one process) or a
//! Postgres URL (any number of processes on one database).

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use sqlx::postgres::PgConnectOptions;

#[derive(Debug, Clone)]
pub enum DatabaseLocation {
    Sqlite(PathBuf),
    // Boxed: the options are large, and a location is moved around rarely.
    Postgres(Box<PgConnectOptions>),
}

impl DatabaseLocation {
    /// `Some` for the embedded store, which one process owns.
    pub fn sqlite_file(&self) -> Option<&Path> {
        match self {
            DatabaseLocation::Sqlite(path) => Some(path),
            DatabaseLocation::Postgres(_) => None,
        }
    }

    /// Whether other processes may share this store.
    pub fn is_shared(&self) -> bool {
        matches!(self, DatabaseLocation::Postgres(_))
    }
}

/// A `postgres://` or `postgresql://` URL names a Postgres database (its
/// errors say what is wrong with it); anything else is a SQLite file path.
impl FromStr for DatabaseLocation {
    type Err = String;

    fn from_str(text: &str) -> Result<DatabaseLocation, String> {
        if text.starts_with("postgres://") || text.starts_with("postgresql://") {
            PgConnectOptions::from_str(text)
                .map(|options| DatabaseLocation::Postgres(Box::new(options)))
                .map_err(|e| format!("not a usable Postgres URL: {e}"))
        } else if text.contains("://") {
            Err(format!(
                "{text:?} looks like a URL but not a postgres:// one; \
                 give a postgres:// URL or a SQLite file path"
            ))
        } else if text.is_empty() {
            Err("the database path is empty".into())
        } else {
            Ok(DatabaseLocation::Sqlite(PathBuf::from(text)))
        }
    }
}

impl From<PathBuf> for DatabaseLocation {
    fn from(path: PathBuf) -> DatabaseLocation {
        DatabaseLocation::Sqlite(path)
    }
}

/// For logs and errors: never the password.
impl fmt::Display for DatabaseLocation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DatabaseLocation::Sqlite(path) => write!(f, "{}", path.display()),
            DatabaseLocation::Postgres(options) => write!(
                f,
                "postgres database {:?} on {}:{}",
                options.get_database().unwrap_or("(default)"),
                options.get_host(),
                options.get_port()
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_path_or_a_postgres_url() {
        let sqlite: DatabaseLocation = "./data/cbc.db".parse().unwrap();
        assert_eq!(sqlite.sqlite_file(), Some(Path::new("./data/cbc.db")));
        let pg: DatabaseLocation = "postgres://cbc:secret@db.internal:6543/cbc"
            .parse()
            .unwrap();
        assert!(pg.is_shared());
        let shown = pg.to_string();
        assert!(
            shown.contains("db.internal:6543") && !shown.contains("secret"),
            "{shown}"
        );
        assert!("mysql://x/y".parse::<DatabaseLocation>().is_err());
        assert!("".parse::<DatabaseLocation>().is_err());
        let bad = "postgres://x:notaport/db".parse::<DatabaseLocation>();
        assert!(bad.unwrap_err().contains("Postgres URL"));
    }
}
