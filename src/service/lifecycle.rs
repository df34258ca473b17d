//! The end of a job's and a controller's life: `DELETE` of both, the
//! background sweep (retention of ended jobs, expiry of idempotency keys),
//! and the `Idempotency-Key` of `POST /v1/jobs`.

use std::time::{Duration, SystemTime};

use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use tokio::sync::watch;

use crate::service::db::{DbError, Deletion, JobStatus, KeyRecord, ms_ago, not_found};
use crate::service::error::ServiceError;
use crate::service::state::AppState;

pub const IDEMPOTENCY_KEY: &str = "idempotency-key";
/// Longest key accepted (a UUID is 36 characters).
const MAX_KEY_LEN: usize = 255;

pub async fn delete_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    // Stop a run here at once; a run in another process stops at its
    // next heartbeat, which finds the row gone.
    if state.db.request_cancel(&id).await? == Some(JobStatus::Running) {
        state.runs.signal_cancel(&id);
    }
    let deletion = state.db.delete_job(&id).await;
    let controllers = deleted(deletion, "job", &id)?;
    state.snapshot.remove_controllers(&controllers);
    tracing::info!(job_id = %id, controllers = controllers.len(), "job deleted");
    Ok(StatusCode::NO_CONTENT.into_response())
}

pub async fn delete_controller(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    let deletion = state.db.delete_controller(&id).await;
    let controllers = deleted(deletion, "controller", &id)?;
    state.snapshot.remove_controllers(&controllers);
    tracing::info!(controller_id = %id, "controller deleted");
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// The controllers a delete took, or why it took nothing.
fn deleted(
    deletion: Result<Deletion, DbError>,
    what: &'static str,
    id: &str,
) -> Result<Vec<String>, ServiceError> {
    let names = match deletion {
        Ok(Deletion::Deleted { controllers }) => return Ok(controllers),
        Ok(Deletion::NotFound) => return Err(not_found(what, id)),
        Ok(Deletion::Deployed(names)) => names.join(", "),
        Err(e) if e.is_reference_conflict() => "a deployment made meanwhile".to_string(),
        Err(e) => return Err(e.into()),
    };
    Err(ServiceError::Conflict(format!(
        "{what} {id} is not deleted: its controller is deployed ({names}); \
         deploy another controller under that name first"
    )))
}

/// How often the sweep runs: often enough for the shortest of the two
/// times, at most once a minute.
fn sweep_interval(retention: Option<Duration>, ttl: Duration) -> Duration {
    let shortest = retention.map_or(ttl, |r| r.min(ttl));
    (shortest / 4).clamp(Duration::from_millis(100), Duration::from_secs(60))
}

/// Until `shutdown`: delete ended, undeployed jobs older than `retention`
/// (if set) and idempotency keys older than their time.
pub async fn run_sweeper(
    state: AppState,
    retention: Option<Duration>,
    mut shutdown: watch::Receiver<bool>,
) {
    let ttl = state.idempotency_ttl;
    let mut tick = tokio::time::interval(sweep_interval(retention, ttl));
    loop {
        tokio::select! {
            _ = tick.tick() => sweep_once(&state, retention, ttl).await,
            _ = shutdown.changed() => return,
        }
    }
}

async fn sweep_once(state: &AppState, retention: Option<Duration>, ttl: Duration) {
    let cutoff = retention.map(|r| {
        let at = SystemTime::now()
            .checked_sub(r)
            .unwrap_or(SystemTime::UNIX_EPOCH);
        stored_time(at)
    });
    match state.db.sweep(cutoff.as_deref(), ms_ago(ttl)).await {
        Ok(swept) => {
            state.snapshot.remove_controllers(&swept.controllers);
            if swept.jobs > 0 {
                tracing::info!(
                    jobs = swept.jobs,
                    controllers = swept.controllers.len(),
                    "retention: deleted ended jobs"
                );
            }
        }
        Err(error) => tracing::warn!(%error, "the retention sweep failed"),
    }
}

/// A time as the database stores it: RFC 3339 UTC with milliseconds.
fn stored_time(at: SystemTime) -> String {
    humantime::format_rfc3339_millis(at).to_string()
}

/// An RFC 3339 time (`Z` or a `±hh:mm` offset) as the database stores
/// times, for comparing with them; `what` names the parameter in the error.
pub fn parse_time(what: &str, text: &str) -> Result<String, ServiceError> {
    let bad = || {
        ServiceError::BadRequest(format!(
            "{what} must be an RFC 3339 time such as 2026-12-16T09:30:00Z, not {text:?}"
        ))
    };
    let (local, offset_s) = split_offset(text).ok_or_else(bad)?;
    let local = parse_local(&local).ok_or_else(bad)?;
    let utc = if offset_s >= 0 {
        local.checked_sub(Duration::from_secs(offset_s as u64))
    } else {
        local.checked_add(Duration::from_secs(offset_s.unsigned_abs()))
    };
    // Every stored time is after 1970: an earlier bound compares with them
    // exactly as the epoch does (and the epoch can be written).
    utc.map(|t| stored_time(t.max(SystemTime::UNIX_EPOCH)))
        .ok_or_else(bad)
}

/// Seconds in 400 Gregorian years, which repeat the calendar exactly.
const GREGORIAN_CYCLE_S: u64 = 146_097 * 86_400;

/// A zone-less RFC 3339 time; years before 1970 (which `humantime` does not
/// read) are read 400·k years later, where the calendar is the same, and
/// moved back.
fn parse_local(text: &str) -> Option<SystemTime> {
    let year: u64 = text.get(..4)?.parse().ok()?;
    let cycles = 1970u64.saturating_sub(year).div_ceil(400);
    let shifted = format!("{:04}{}", year + 400 * cycles, text.get(4..)?);
    let at = humantime::parse_rfc3339_weak(&shifted).ok()?;
    at.checked_sub(Duration::from_secs(cycles * GREGORIAN_CYCLE_S))
}

/// `text` without its zone, and the zone's offset east of UTC in seconds.
fn split_offset(text: &str) -> Option<(String, i64)> {
    if let Some(local) = text.strip_suffix(['Z', 'z']) {
        return Some((local.to_string(), 0));
    }
    let split = text.len().checked_sub(6)?;
    let (local, zone) = (text.get(..split)?, text.get(split..)?);
    let sign = match zone.as_bytes()[0] {
        b'+' => 1,
        b'-' => -1,
        _ => return None,
    };
    let (hours, minutes) = zone[1..].split_once(':')?;
    let (hours, minutes): (i64, i64) = (hours.parse().ok()?, minutes.parse().ok()?);
    (hours < 24 && minutes < 60).then(|| (local.to_string(), sign * (hours * 3600 + minutes * 60)))
}

/// The `Idempotency-Key` of a request, if it has one.
pub fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ServiceError> {
    let Some(value) = headers.get(IDEMPOTENCY_KEY) else {
        return Ok(None);
    };
    let key = value.to_str().ok().filter(|k| {
        (1..=MAX_KEY_LEN).contains(&k.len()) && k.bytes().all(|b| b.is_ascii_graphic())
    });
    match key {
        Some(key) => Ok(Some(key.to_string())),
        None => Err(ServiceError::BadRequest(format!(
            "the Idempotency-Key header must be 1–{MAX_KEY_LEN} visible ASCII characters"
        ))),
    }
}

/// What identifies a request body: the sha256 of its JSON value (so key
/// order and white space do not matter).
pub fn request_sha256(document: &serde_json::Value) -> String {
    hex::encode(Sha256::digest(document.to_string().as_bytes()))
}

/// The job a key already stands for, if its body is the same one.
pub fn replayed_job(record: KeyRecord, request_sha256: &str) -> Result<String, ServiceError> {
    if record.request_sha256 == request_sha256 {
        Ok(record.job_id)
    } else {
        Err(ServiceError::IdempotencyKeyReused {
            job_id: record.job_id,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_are_normalised_to_the_stored_form() {
        for (text, stored) in [
            ("2026-12-16T09:30:00Z", "2026-12-16T09:30:00.000Z"),
            ("2026-12-16T09:30:00.1234z", "2026-12-16T09:30:00.123Z"),
            ("2026-12-16T10:30:00+01:00", "2026-12-16T09:30:00.000Z"),
            ("2026-12-16T00:15:00-02:30", "2026-12-16T02:45:00.000Z"),
            // Before 1970: as early as any stored time can be, or after it.
            ("0089-09-11T12:19:15.0Z", "1970-01-01T00:00:00.000Z"),
            ("1969-12-31T23:00:00-05:00", "1970-01-01T04:00:00.000Z"),
            ("1600-02-29T00:00:00Z", "1970-01-01T00:00:00.000Z"),
        ] {
            assert_eq!(parse_time("t", text).unwrap(), stored, "{text}");
        }
        for bad in [
            "",
            "yesterday",
            "2026-12-16",
            "2026-12-16T09:30:00",
            "2026-12-16T09:30:00+25:00",
            "1700-02-29T00:00:00Z",
        ] {
            let error = parse_time("created_after", bad).unwrap_err().to_string();
            assert!(
                error.contains("created_after must be an RFC 3339 time"),
                "{error}"
            );
        }
    }

    #[test]
    fn the_sweep_runs_often_enough_for_the_shorter_time() {
        let day = Duration::from_secs(86_400);
        assert_eq!(sweep_interval(None, day), Duration::from_secs(60));
        assert_eq!(
            sweep_interval(Some(Duration::from_secs(2)), day),
            Duration::from_millis(500)
        );
        assert_eq!(
            sweep_interval(None, Duration::from_millis(10)),
            Duration::from_millis(100)
        );
    }
}
