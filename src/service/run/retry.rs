//! The writes that end a piece of work (a job's verdict and controller, a
//! shard's result), carried through a database outage or a full disk.
//!
//! Without this, a run that finished while the database was away would drop
//! its result and wait for its lease to run out, and the job would train
//! again from its last checkpoint. Retrying is safe however long it takes:
//! each of these writes names its attempt, so once another run has taken the
//! work over, the retried write changes nothing.

use std::future::Future;
use std::time::{Duration, Instant};

use crate::service::store::DbError;

/// How long a finished result is kept trying; past it, the work is left to
/// its lease and done again.
pub const RETRY_FOR: Duration = Duration::from_secs(300);
const FIRST_DELAY: Duration = Duration::from_millis(200);
const MAX_DELAY: Duration = Duration::from_secs(5);

/// `write` until it succeeds, fails for a reason retrying cannot cure, or
/// [`RETRY_FOR`] has passed; `what` names it in the log.
pub async fn through_outage<T, F, Fut>(what: &str, mut write: F) -> Result<T, DbError>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, DbError>>,
{
    let started = Instant::now();
    let mut delay = FIRST_DELAY;
    loop {
        match write().await {
            Err(error) if error.is_transient() && started.elapsed() < RETRY_FOR => {
                tracing::warn!(%error, retry_in_ms = delay.as_millis() as u64, "{what} failed; retrying");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(MAX_DELAY);
            }
            result => return result,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    #[tokio::test]
    async fn a_transient_failure_is_retried_and_a_permanent_one_is_not() {
        let calls = Cell::new(0);
        let result = through_outage("a write", || {
            calls.set(calls.get() + 1);
            let n = calls.get();
            async move {
                if n < 3 {
                    Err(DbError::from(sqlx::Error::PoolTimedOut))
                } else {
                    Ok(n)
                }
            }
        })
        .await;
        assert_eq!(result.unwrap(), 3);

        calls.set(0);
        let result: Result<(), _> = through_outage("a write", || {
            calls.set(calls.get() + 1);
            async { Err(DbError::from(sqlx::Error::RowNotFound)) }
        })
        .await;
        assert!(result.is_err());
        assert_eq!(calls.get(), 1);
    }
}
