//! Controllers: what a finished job stored (weights, certificate, its
//! verdict and assumptions), and how they are read and listed.

use super::{Database, DbError, Pools};
use crate::engine::{Assumption, Verdict};

pub struct NewController<'a> {
    pub id: &'a str,
    pub job_id: &'a str,
    pub verdict: Verdict,
    pub input_dim: usize,
    pub output_dim: usize,
    pub state_lower: &'a [f64],
    pub state_upper: &'a [f64],
    pub controller_sha256: &'a str,
    pub weights: &'a str,
    pub certificate: &'a str,
}

#[derive(Debug, Clone)]
pub struct ControllerRow {
    /// The paging cursor: SQLite's implicit `rowid`, a Postgres identity
    /// column of that name.
    pub cursor: i64,
    pub id: String,
    pub job_id: String,
    pub verdict: Verdict,
    /// From the certificate: what a `certified_under_assumptions` verdict
    /// rests on (empty otherwise, and in certificates older than the field).
    pub assumptions: Vec<Assumption>,
    pub input_dim: i64,
    pub output_dim: i64,
    pub state_lower: Vec<f64>,
    pub state_upper: Vec<f64>,
    pub controller_sha256: String,
    pub created_at: String,
}

/// A controller row as stored, before its JSON columns are read.
#[derive(sqlx::FromRow)]
struct StoredController {
    cursor: i64,
    id: String,
    job_id: String,
    verdict: String,
    assumptions: Option<String>,
    input_dim: i64,
    output_dim: i64,
    state_lower: String,
    state_upper: String,
    controller_sha256: String,
    created_at: String,
}

impl TryFrom<StoredController> for ControllerRow {
    type Error = DbError;

    fn try_from(row: StoredController) -> Result<ControllerRow, DbError> {
        let verdict = Verdict::parse(&row.verdict)
            .ok_or_else(|| DbError::corrupt("verdict", format!("{:?}", row.verdict)))?;
        let assumptions = match row.assumptions {
            Some(text) => {
                serde_json::from_str(&text).map_err(|e| DbError::corrupt("assumptions", e))?
            }
            None => Vec::new(),
        };
        let floats = |text: &str| -> Result<Vec<f64>, DbError> {
            serde_json::from_str(text).map_err(|e| DbError::corrupt("state set", e))
        };
        Ok(ControllerRow {
            cursor: row.cursor,
            verdict,
            assumptions,
            state_lower: floats(&row.state_lower)?,
            state_upper: floats(&row.state_upper)?,
            id: row.id,
            job_id: row.job_id,
            input_dim: row.input_dim,
            output_dim: row.output_dim,
            controller_sha256: row.controller_sha256,
            created_at: row.created_at,
        })
    }
}

/// Which controllers a listing keeps; `None` keeps all.
#[derive(Debug, Default)]
pub struct ControllerFilter<'a> {
    pub job_id: Option<&'a str>,
    pub verdict: Option<Verdict>,
    /// Created at or after, as stored: RFC 3339 UTC with milliseconds.
    pub created_after: Option<String>,
    /// Created strictly before, in the same form.
    pub created_before: Option<String>,
}

#[derive(Debug, Clone, Copy)]
pub enum ControllerDocument {
    Certificate,
    Weights,
}

impl Database {
    pub async fn controller(&self, id: &str) -> Result<Option<ControllerRow>, DbError> {
        let sql = format!(
            "SELECT {} FROM controllers WHERE id = $1",
            self.controller_columns()
        );
        let row: Option<StoredController> = on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(id)
                .fetch_optional(pool)
                .await?
        });
        row.map(ControllerRow::try_from).transpose()
    }

    /// Newest first (`before` is the previous page's last cursor), of
    /// those that pass `filter`.
    pub async fn list_controllers(
        &self,
        before: Option<i64>,
        filter: &ControllerFilter<'_>,
        limit: u32,
    ) -> Result<Vec<ControllerRow>, DbError> {
        // Timestamps are stored as fixed-width RFC 3339 UTC text, which
        // orders as the times do.
        let sql = format!(
            "SELECT {} FROM controllers
             WHERE ($1 IS NULL OR rowid < $1) AND ($2 IS NULL OR job_id = $2)
                   AND ($3 IS NULL OR verdict = $3)
                   AND ($5 IS NULL OR created_at >= $5) AND ($6 IS NULL OR created_at < $6)
             ORDER BY rowid DESC LIMIT $4",
            self.controller_columns()
        );
        let rows: Vec<StoredController> = on_reader!(self, |pool| {
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(before)
                .bind(filter.job_id)
                .bind(filter.verdict.map(Verdict::as_str))
                .bind(limit as i64)
                .bind(filter.created_after.as_deref())
                .bind(filter.created_before.as_deref())
                .fetch_all(pool)
                .await?
        });
        rows.into_iter().map(ControllerRow::try_from).collect()
    }

    /// `certificate` or `weights` text of a controller.
    pub async fn controller_document(
        &self,
        id: &str,
        document: ControllerDocument,
    ) -> Result<Option<String>, DbError> {
        let sql = match document {
            ControllerDocument::Certificate => "SELECT certificate FROM controllers WHERE id = $1",
            ControllerDocument::Weights => "SELECT weights FROM controllers WHERE id = $1",
        };
        Ok(on_reader!(self, |pool| {
            sqlx::query_scalar(sql)
                .bind(id)
                .fetch_optional(pool)
                .await?
        }))
    }
}
