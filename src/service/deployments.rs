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

use crate::engine::MlpWeights;
use crate::engine::model::family::FamilyInfo;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::certificate::FamilyReport;
use crate::service::db::{Change, ChangeFeed, ControllerDocument, Database, not_found};
use crate::service::error::ServiceError;
use crate::service::snapshot::{ControlSnapshot, LoadedController};
use crate::service::worker::RunRegistry;

/// How often every process reads the deployments even without a notification.
pub const POLL: Duration = Duration::from_secs(1);
/// How old the last complete read may be before deployment queries get 503.
pub const STALE_AFTER: Duration = Duration::from_secs(5);

/// The controller, from the snapshot or (once) from the database.
/// Controllers never change once stored, so a cached one is never stale.
pub async fn load_controller(
    db: &Database,
    snapshot: &ControlSnapshot,
    id: &str,
) -> Result<Arc<LoadedController>, ServiceError> {
    if let Some(controller) = snapshot.controller(id) {
        return Ok(controller);
    }
    let row = db
        .controller(id)
        .await?
        .ok_or_else(|| not_found("controller", id))?;
    let weights_text = db
        .controller_document(id, ControllerDocument::Weights)
        .await?
        .ok_or_else(|| not_found("controller", id))?;
    let weights: MlpWeights = serde_json::from_str(&weights_text)
        .map_err(|e| ServiceError::Internal(format!("stored weights of {id} do not parse: {e}")))?;
    let family = stored_family(db, id).await?;
    let controller = Arc::new(
        LoadedController::from_weights(
            row.id,
            row.verdict,
            row.assumptions,
            BoxN::new(row.state_lower, row.state_upper),
            &weights,
        )?
        .with_family(family),
    );
    snapshot.insert_controller(controller.clone());
    Ok(controller)
}

/// The family a stored certificate holds for (`None` for one plant, and
/// for certificates written before families existed).
async fn stored_family(db: &Database, id: &str) -> Result<Option<FamilyInfo>, ServiceError> {
    let Some(text) = db
        .controller_document(id, ControllerDocument::Certificate)
        .await?
    else {
        return Ok(None);
    };
    #[derive(serde::Deserialize)]
    struct FamilyOnly {
        #[serde(default)]
        family: Option<FamilyReport>,
    }
    let parsed: FamilyOnly = serde_json::from_str(&text).map_err(|e| {
        ServiceError::Internal(format!("stored certificate of {id} does not parse: {e}"))
    })?;
    Ok(parsed.family.map(|f| f.family))
}

/// Read every deployment and apply those newer than the snapshot's;
/// returns how many changed.
pub async fn sync(db: &Database, snapshot: &ControlSnapshot) -> Result<usize, ServiceError> {
    let started = Instant::now();
    let mut changed = 0;
    for row in db.deployments().await? {
        if row.revision > snapshot.revision(&row.name) {
            let controller = load_controller(db, snapshot, &row.controller_id).await?;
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
