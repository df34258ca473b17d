//! The background sweep: retention of ended jobs (`CBC_TRANSFER_RETENTION`)
//! and expiry of idempotency keys.

use std::sync::Arc;
use std::time::{Duration, SystemTime};

use tokio::sync::watch;

use crate::service::run::snapshot::ControlSnapshot;
use crate::service::store::{Database, ms_ago, stored_time};

/// How often the sweep runs: often enough for the shortest of the two
/// times, at most once a minute.
fn sweep_interval(retention: Option<Duration>, ttl: Duration) -> Duration {
    let shortest = retention.map_or(ttl, |r| r.min(ttl));
    (shortest / 4).clamp(Duration::from_millis(100), Duration::from_secs(60))
}

/// What the sweep deletes from and how old things may get.
pub struct Sweep {
    pub db: Database,
    /// Deleted controllers leave it too.
    pub snapshot: Arc<ControlSnapshot>,
    /// Ended, undeployed jobs older than this are deleted (`None`: kept).
    pub retention: Option<Duration>,
    /// Idempotency keys older than this are forgotten.
    pub idempotency_ttl: Duration,
}

impl Sweep {
    /// Sweep until `shutdown`.
    pub async fn run(self, mut shutdown: watch::Receiver<bool>) {
        let interval = sweep_interval(self.retention, self.idempotency_ttl);
        let mut tick = tokio::time::interval(interval);
        loop {
            tokio::select! {
                _ = tick.tick() => self.once().await,
                _ = shutdown.changed() => return,
            }
        }
    }

    async fn once(&self) {
        let cutoff = self.retention.map(|r| {
            let at = SystemTime::now()
                .checked_sub(r)
                .unwrap_or(SystemTime::UNIX_EPOCH);
            stored_time(at)
        });
        match self
            .db
            .sweep(cutoff.as_deref(), ms_ago(self.idempotency_ttl))
            .await
        {
            Ok(swept) => {
                self.snapshot.remove_controllers(&swept.controllers);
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
}

#[cfg(test)]
mod tests {
    use super::*;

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
