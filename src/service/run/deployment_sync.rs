//! Keeping the `/control` snapshot in step with the deployments table.
//!
//! On SQLite this process makes every change, and applies it as it makes
//! it. On Postgres any process may swap a deployment: each process reads
//! the deployments again when a trigger's notification arrives
//! (`LISTEN cbc_deployments`, milliseconds after the commit) and every
//! [`POLL`] regardless, for notifications lost while its connection was
//! down. A process whose last complete read began more than [`STALE_AFTER`]
//! ago refuses deployment queries (503) rather than risk answering with a
//! controller the deployment no longer names: that is the bound on how long
//! a replaced controller can still be served anywhere.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::watch;

use crate::service::run::RunError;
use crate::service::run::snapshot::ControlSnapshot;
use crate::service::run::worker::RunRegistry;
use crate::service::store::{Change, ChangeFeed, Database};

/// How often every process reads the deployments even without a notification.
pub const POLL: Duration = Duration::from_secs(1);
/// How old the last complete read may be before deployment queries get 503.
pub const STALE_AFTER: Duration = Duration::from_secs(5);

/// Read every deployment and apply those newer than the snapshot's;
/// returns how many changed.
pub async fn sync(db: &Database, snapshot: &ControlSnapshot) -> Result<usize, RunError> {
    let started = Instant::now();
    let mut changed = 0;
    for row in db.deployments().await? {
        if row.revision > snapshot.revision(&row.name) {
            let controller = snapshot.load(db, &row.controller_id).await?;
            snapshot.deploy(&row.name, row.revision, controller);
            changed += 1;
        }
    }
    snapshot.mark_synced(started);
    Ok(changed)
}

/// Follow other processes' changes until `shutdown` (returns at once on
/// SQLite). New jobs queued anywhere wake this process's idle workers.
pub async fn follow_changes(
    db: Database,
    snapshot: Arc<ControlSnapshot>,
    runs: Arc<RunRegistry>,
    mut shutdown: watch::Receiver<bool>,
) {
    if !db.is_shared() {
        return;
    }
    let mut feed: Option<ChangeFeed> = None;
    let mut poll = tokio::time::interval(POLL);
    loop {
        if feed.is_none() {
            feed = db
                .change_feed()
                .await
                .inspect_err(|error| tracing::warn!(%error, "cannot listen for changes; polling"))
                .ok()
                .flatten();
        }
        let change = async {
            match feed.as_mut() {
                Some(feed) => feed.next().await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            change = change => match change {
                Ok(Change::JobQueued) => {
                    runs.wake.notify_one();
                    continue;
                }
                Ok(Change::Deployment) => {}
                Err(error) => {
                    tracing::warn!(%error, "lost the change feed; polling until it is back");
                    feed = None;
                }
            },
            _ = poll.tick() => {}
            _ = shutdown.changed() => return,
        }
        match sync(&db, &snapshot).await {
            Ok(0) => {}
            Ok(changed) => tracing::info!(changed, "deployments changed elsewhere"),
            Err(error) => tracing::warn!(%error, "reading the deployments failed"),
        }
    }
}
