//! Pages of a listing: the `limit` and `cursor` parameters, and the cursor
//! of the next page.

use crate::service::http::error::ServiceError;

const MAX_PAGE: u32 = 100;
const DEFAULT_PAGE: u32 = 20;

pub fn page_limit(limit: Option<u32>) -> Result<u32, ServiceError> {
    let limit = limit.unwrap_or(DEFAULT_PAGE);
    if (1..=MAX_PAGE).contains(&limit) {
        Ok(limit)
    } else {
        Err(ServiceError::BadRequest(format!(
            "limit must be between 1 and {MAX_PAGE}"
        )))
    }
}

pub fn parse_cursor(cursor: Option<String>) -> Result<Option<i64>, ServiceError> {
    // An empty `cursor=` is what a client sends for "from the start".
    cursor
        .filter(|c| !c.is_empty())
        .map(|c| {
            c.parse::<i64>()
                .map_err(|_| ServiceError::BadRequest(format!("invalid cursor {c:?}")))
        })
        .transpose()
}

/// Rows are fetched one more than the page holds: the extra one tells that
/// another page exists, and the page's last row is its cursor.
pub fn next_cursor<T>(rows: &mut Vec<T>, limit: u32, key: impl Fn(&T) -> i64) -> Option<String> {
    if rows.len() > limit as usize {
        rows.truncate(limit as usize);
        rows.last().map(|r| key(r).to_string())
    } else {
        None
    }
}
