//! Sharded certification on a shared store (docs/design.md §8): the job's
//! owner hands the shards of a large local pass to the shard queue
//! ([`OwnerShards`]), certifies shards itself too and merges the results;
//! idle workers of every process certify queued shards
//! ([`ShardHelper::certify_a_shard`]).
//!
//! A shard's claim has a lease that a heartbeat renews; a process that dies
//! mid-shard loses the lease and the shard is claimed again, and the result
//! of a claim that lost its lease is never written (attempt fencing). The
//! pass is named by its network's SHA-256, so a run that resumes after its
//! owner died reaches the same pass and reuses the shards already done.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tokio::sync::watch;
use tracing::Instrument;

use crate::engine::Limits;
use crate::engine::verify::certify::{Certifier, LocalResult};
use crate::engine::verify::constants::{self, Constants};
use crate::engine::verify::shard::{self, Shard, ShardRunner, ShardedPass};
use crate::engine::{Job, Mlp, MlpWeights};
use crate::service::store::{ClaimedShard, Database, NewShard, ShardKey};

/// How often the owner looks whether the other processes' shards are in.
const POLL: Duration = Duration::from_millis(100);

/// The owner's side: runs on the engine thread of the job's run.
pub struct OwnerShards {
    pub db: Database,
    pub runtime: tokio::runtime::Handle,
    pub job_id: String,
    pub lease: Duration,
    /// Passes with fewer top-level blocks run here alone.
    pub min_blocks: u64,
    pub cancel: Arc<AtomicBool>,
}

impl ShardRunner for OwnerShards {
    fn run(
        &self,
        pass: &ShardedPass,
        local: &(dyn Fn(&Shard) -> LocalResult + Sync),
    ) -> Option<Vec<(Shard, LocalResult)>> {
        let blocks = pass.plan.last()?.blocks.end;
        if blocks < self.min_blocks {
            return None;
        }
        self.runtime.block_on(self.share(pass, local))
    }
}

impl OwnerShards {
    /// Queue the pass's shards, certify them with the other processes, and
    /// read the results back; `None` (run the pass here) when the shards
    /// could not be queued.
    async fn share(
        &self,
        pass: &ShardedPass<'_>,
        local: &(dyn Fn(&Shard) -> LocalResult + Sync),
    ) -> Option<Vec<(Shard, LocalResult)>> {
        let weights = pass.khat.to_weights();
        let kind = if pass.stop_at_failure {
            "check"
        } else {
            "final"
        };
        let name = format!("{}-{kind}", weights.sha256());
        let network = serde_json::to_string(&weights).expect("weights serialise");
        let rows: Vec<NewShard> = pass
            .plan
            .iter()
            .map(|s| NewShard {
                job_id: &self.job_id,
                pass: &name,
                number: s.number as i64,
                blocks: (s.blocks.start as i64, s.blocks.end as i64),
                budget: s.budget as i64,
                stop_at_failure: pass.stop_at_failure,
                network: &network,
            })
            .collect();
        if let Err(error) = self.db.insert_shards(&rows).await {
            tracing::warn!(%error, "could not queue the shards; certifying the pass here");
            return None;
        }
        tracing::info!(pass = %name, shards = rows.len(), "certifying in shards");
        if !self.certify_until_done(&name, local).await {
            return Some(Vec::new());
        }
        let results = self.read_results(&name).await;
        if let Err(error) = self.db.delete_pass(&self.job_id, &name).await {
            tracing::warn!(%error, "could not delete the merged shards");
        }
        Some(results)
    }

    /// Claim and certify this pass's shards until every one is done; false
    /// when the run was stopped first.
    async fn certify_until_done(
        &self,
        name: &str,
        local: &(dyn Fn(&Shard) -> LocalResult + Sync),
    ) -> bool {
        loop {
            if self.cancel.load(Ordering::Relaxed) {
                return false;
            }
            match self
                .db
                .claim_shard(self.lease, Some((&self.job_id, name)))
                .await
            {
                Ok(Some(claim)) => {
                    let renewal = keep_lease(&self.db, &claim.key, self.lease);
                    let result = local(&shard_of(&claim));
                    let lost = renewal.stop();
                    if !self.cancel.load(Ordering::Relaxed) && !lost {
                        store(&self.db, &claim.key, &result).await;
                    }
                }
                Ok(None) => match self.db.pass_progress(&self.job_id, name).await {
                    Ok(p) if p.done == p.total => return true,
                    Ok(_) => tokio::time::sleep(POLL).await,
                    Err(error) => {
                        tracing::warn!(%error, "reading the pass's progress failed");
                        tokio::time::sleep(POLL).await;
                    }
                },
                Err(error) => {
                    tracing::warn!(%error, "claiming a shard failed");
                    tokio::time::sleep(POLL).await;
                }
            }
        }
    }

    /// The stored results; an unreadable one is left out, which leaves the
    /// pass incomplete (never certified).
    async fn read_results(&self, name: &str) -> Vec<(Shard, LocalResult)> {
        let rows = match self.db.shard_results(&self.job_id, name).await {
            Ok(rows) => rows,
            Err(error) => {
                tracing::error!(%error, "reading the shard results failed");
                return Vec::new();
            }
        };
        rows.into_iter()
            .filter_map(|row| {
                let shard = Shard {
                    number: row.number as u64,
                    blocks: row.blocks_start as u64..row.blocks_end as u64,
                    budget: row.budget as u64,
                };
                shard::decode(&row.result)
                    .inspect_err(|error| tracing::error!(%error, shard = row.number))
                    .ok()
                    .map(|result| (shard, result))
            })
            .collect()
    }
}

fn shard_of(claim: &ClaimedShard) -> Shard {
    Shard {
        number: claim.key.number as u64,
        blocks: claim.blocks_start as u64..claim.blocks_end as u64,
        budget: claim.budget as u64,
    }
}

async fn store(db: &Database, key: &ShardKey, result: &LocalResult) {
    match db.finish_shard(key, &shard::encode(result)).await {
        Ok(true) => tracing::debug!(shard = key.number, "shard certified"),
        Ok(false) => tracing::warn!(shard = key.number, "shard claimed again; result dropped"),
        Err(error) => tracing::warn!(%error, "storing a shard result failed"),
    }
}

/// Renews a claimed shard's lease every quarter lease until stopped.
struct Renewal {
    task: tokio::task::JoinHandle<()>,
    lost: Arc<AtomicBool>,
}

impl Renewal {
    /// Stop renewing; whether the lease was lost meanwhile.
    fn stop(self) -> bool {
        self.lost.load(Ordering::Relaxed)
    }
}

/// Dropped, even with the future that held it: renew no longer.
impl Drop for Renewal {
    fn drop(&mut self) {
        self.task.abort();
    }
}

fn keep_lease(db: &Database, key: &ShardKey, lease: Duration) -> Renewal {
    let lost = Arc::new(AtomicBool::new(false));
    let (db, key, flag) = (db.clone(), key.clone(), lost.clone());
    let task = tokio::spawn(async move {
        let mut tick = tokio::time::interval(lease / 4);
        tick.tick().await;
        loop {
            tick.tick().await;
            match db.renew_shard(&key, lease).await {
                Ok(true) => {}
                Ok(false) => {
                    flag.store(true, Ordering::Relaxed);
                    return;
                }
                Err(error) => tracing::warn!(%error, "renewing a shard's lease failed"),
            }
        }
    });
    Renewal { task, lost }
}

/// What a worker keeps of the last job it certified a shard of: the job and
/// its constants, which every shard of it needs.
pub struct PreparedJob {
    id: String,
    job: Job,
    consts: Constants,
}

/// An idle worker's side: what it needs to certify any job's queued shards.
pub struct ShardHelper<'a> {
    pub db: &'a Database,
    pub pool: &'a rayon::ThreadPool,
    pub lease: Duration,
    pub limits: &'a Limits,
}

impl ShardHelper<'_> {
    /// Certify one queued shard of any job, if there is one; whether there was.
    pub async fn certify_a_shard(
        &self,
        prepared: &mut Option<Arc<PreparedJob>>,
        mut shutdown: watch::Receiver<bool>,
    ) -> bool {
        let claim = match self.db.claim_shard(self.lease, None).await {
            Ok(Some(claim)) => claim,
            Ok(None) => return false,
            Err(error) => {
                tracing::warn!(%error, "claiming a shard failed");
                return false;
            }
        };
        let span =
            tracing::info_span!("shard", job_id = %claim.key.job_id, shard = claim.key.number);
        certify_claimed(self, prepared, claim, &mut shutdown)
            .instrument(span)
            .await;
        true
    }
}

async fn certify_claimed(
    ctx: &ShardHelper<'_>,
    prepared: &mut Option<Arc<PreparedJob>>,
    claim: ClaimedShard,
    shutdown: &mut watch::Receiver<bool>,
) {
    let (job, khat) = match prepare(ctx, prepared, &claim).await {
        Ok(ready) => ready,
        Err(message) => {
            // Left to its lease: the owner claims it again.
            tracing::warn!(%message, "cannot certify this shard");
            return;
        }
    };
    let cancel = Arc::new(AtomicBool::new(false));
    let (started_tx, started) = tokio::sync::oneshot::channel();
    let (done_tx, done) = tokio::sync::oneshot::channel();
    let (flag, shard, stop) = (cancel.clone(), shard_of(&claim), claim.stop_at_failure);
    ctx.pool.spawn(move || {
        let _ = started_tx.send(());
        let certifier = Certifier::new(&job.job, &job.consts);
        let _ = done_tx.send(certifier.certify_shard(&khat, &shard, stop, &flag));
    });
    // The lease is renewed only once the pool runs the shard: while every
    // pool thread waits (an owner waiting for its shards holds one), the
    // lease runs out and another process, or the owner itself, takes it.
    let certified = async {
        started.await.ok()?;
        let renewal = keep_lease(ctx.db, &claim.key, ctx.lease);
        let result = done.await.ok();
        Some((result, renewal.stop()))
    };
    let (result, lost) = tokio::select! {
        outcome = certified => outcome.unwrap_or((None, false)),
        _ = shutdown.changed() => {
            cancel.store(true, Ordering::Relaxed);
            (None, false)
        }
    };
    match result {
        Some(result) if !lost && !cancel.load(Ordering::Relaxed) => {
            store(ctx.db, &claim.key, &result).await
        }
        _ => tracing::info!("shard not finished here; it will be claimed again"),
    }
}

/// The claimed shard's job (from `prepared` when it is the same job) and network.
async fn prepare(
    ctx: &ShardHelper<'_>,
    prepared: &mut Option<Arc<PreparedJob>>,
    claim: &ClaimedShard,
) -> Result<(Arc<PreparedJob>, Arc<Mlp>), String> {
    let weights: MlpWeights = serde_json::from_str(&claim.network).map_err(|e| e.to_string())?;
    let khat = Mlp::from_weights(&weights, None).map_err(|p| format!("{p:?}"))?;
    if let Some(job) = prepared.as_ref().filter(|p| p.id == claim.key.job_id) {
        return Ok((job.clone(), Arc::new(khat)));
    }
    let document = ctx
        .db
        .job_document(&claim.key.job_id)
        .await
        .map_err(|e| e.to_string())?
        .ok_or("the job is gone")?;
    let document: serde_json::Value = serde_json::from_str(&document).map_err(|e| e.to_string())?;
    let limits = ctx.limits.clone();
    let id = claim.key.job_id.clone();
    let job = tokio::task::spawn_blocking(move || {
        let job = Job::from_json(&document, &limits)
            .map_err(|p| crate::engine::model::problem::summarize(&p))?;
        let consts =
            constants::compute(&job).map_err(|p| crate::engine::model::problem::summarize(&p))?;
        Ok::<_, String>(PreparedJob { id, job, consts })
    })
    .await
    .map_err(|e| e.to_string())??;
    let job = Arc::new(job);
    *prepared = Some(job.clone());
    Ok((job, Arc::new(khat)))
}
