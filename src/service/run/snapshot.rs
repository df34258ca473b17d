//! The in-memory side of `/control`: built networks by controller id and
//! the controller behind each deployment name. A query clones one `Arc`
//! under a read lock held for nanoseconds and evaluates outside it, so it is
//! never blocked by training or by the database; swapping a deployment
//! replaces one `Arc`, so every query sees either the old or the new
//! controller, whole. Controllers that no deployment names are kept in a
//! bounded LRU cache (loaded again from the database when evicted), so the
//! memory does not grow with the number of controllers ever queried.

use std::collections::HashMap;
use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::engine::BoxN;
use crate::engine::FamilyInfo;
use crate::engine::served_controller_problems;
use crate::engine::summarize;
use crate::engine::{Assumption, FamilyReport, Verdict};
use crate::engine::{Job, Limits, Mlp, MlpWeights, Problem};
use crate::service::run::RunError;
use crate::service::store::{ControllerDocument, Database, DeploymentName};

pub struct LoadedController {
    pub id: String,
    pub verdict: Verdict,
    /// What a `certified_under_assumptions` verdict rests on.
    pub assumptions: Vec<Assumption>,
    pub state: BoxN,
    /// The family of plants (and disturbance) the certificate holds for;
    /// `None` for one plant.
    pub family: Option<FamilyInfo>,
    mlp: Mlp,
    /// The end of every `/control` answer, which depends on the controller
    /// only: serialised once here rather than at every query.
    answer_tail: Vec<u8>,
}

/// What every `/control` answer says about the controller that gave it.
#[derive(Serialize)]
struct AnswerTail<'a> {
    /// True for a plain `certified` only, so that a client that reads just
    /// this flag never takes a conditional verdict for a proof.
    certified: bool,
    verdict: Verdict,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    assumptions: Vec<&'a str>,
    /// The plants the answer is certified for, when they are a family.
    #[serde(skip_serializing_if = "Option::is_none")]
    family: Option<&'a FamilyInfo>,
    controller_id: &'a str,
}

impl LoadedController {
    pub fn from_weights(
        id: String,
        verdict: Verdict,
        assumptions: Vec<Assumption>,
        state: BoxN,
        weights: &MlpWeights,
    ) -> Result<LoadedController, RunError> {
        let mlp = Mlp::from_weights(weights, None).map_err(|problems| {
            let list: Vec<String> = problems
                .iter()
                .map(|p| format!("{}: {}", p.path, p.message))
                .collect();
            RunError::InvalidWeights {
                id: id.clone(),
                detail: list.join("; "),
            }
        })?;
        let mut loaded = LoadedController {
            id,
            verdict,
            assumptions,
            state,
            family: None,
            mlp,
            answer_tail: Vec::new(),
        };
        loaded.answer_tail = loaded.tail();
        Ok(loaded)
    }

    /// The same controller, its answers carrying the family it is certified for.
    pub fn with_family(mut self, family: Option<FamilyInfo>) -> LoadedController {
        self.family = family.filter(|f| !f.is_single());
        self.answer_tail = self.tail();
        self
    }

    /// `{"certified":…}` without its opening brace: it follows the outputs.
    fn tail(&self) -> Vec<u8> {
        let tail = serde_json::to_vec(&AnswerTail {
            certified: self.verdict == Verdict::Certified,
            verdict: self.verdict,
            assumptions: self
                .assumptions
                .iter()
                .map(|a| a.constant.as_str())
                .collect(),
            family: self.family.as_ref(),
            controller_id: &self.id,
        })
        .expect("the answer's tail serialises");
        tail[1..].to_vec()
    }

    /// The JSON body of the `/control` answer for one state; `age`, for an
    /// answer through a deployment, is the age of the snapshot it came from.
    pub fn answer_one(&self, u: &[f64], age: Option<Duration>) -> Vec<u8> {
        self.answer(br#"{"u":"#, u, u.len(), age)
    }

    /// The JSON body of the `/control` answer for a batch of states.
    pub fn answer_batch(&self, us: &[Vec<f64>], age: Option<Duration>) -> Vec<u8> {
        let numbers = us.iter().map(|u| u.len() + 1).sum();
        self.answer(br#"{"us":"#, us, numbers, age)
    }

    /// `head`, the outputs, the snapshot's age, then the controller's
    /// precomputed fields. `numbers` sizes the buffer: a shortest
    /// round-trip f64 and its separator take at most 25 bytes.
    fn answer<T: Serialize + ?Sized>(
        &self,
        head: &[u8],
        outputs: &T,
        numbers: usize,
        age: Option<Duration>,
    ) -> Vec<u8> {
        let capacity = head.len() + 25 * numbers + 40 + self.answer_tail.len();
        let mut body = Vec::with_capacity(capacity);
        body.extend_from_slice(head);
        serde_json::to_writer(&mut body, outputs).expect("floats serialise into memory");
        body.push(b',');
        if let Some(age) = age {
            body.extend_from_slice(format!(r#""snapshot_age_s":{},"#, age_seconds(age)).as_bytes());
        }
        body.extend_from_slice(&self.answer_tail);
        body
    }

    pub fn input_dim(&self) -> usize {
        self.state.dim()
    }

    /// The control for each state, after checking every state is a point of
    /// X with the right dimension (all problems are reported, with paths).
    pub fn control(
        &self,
        states: &[Vec<f64>],
        path_of: impl Fn(usize) -> String,
    ) -> Result<Vec<Vec<f64>>, RunError> {
        let mut problems = Vec::new();
        for (i, x) in states.iter().enumerate() {
            if x.len() != self.input_dim() {
                problems.push(Problem {
                    path: path_of(i),
                    message: format!(
                        "has {} components; the controller's state has {}",
                        x.len(),
                        self.input_dim()
                    ),
                });
            } else if !self.state.contains(x) {
                problems.push(Problem {
                    path: path_of(i),
                    message: format!(
                        "lies outside the state set X = [{:?}, {:?}]; the certificate says nothing there",
                        self.state.lo, self.state.hi
                    ),
                });
            }
            // A long batch of bad states would make a huge error body.
            if problems.len() >= 20 {
                break;
            }
        }
        if !problems.is_empty() {
            return Err(RunError::InvalidStates(problems));
        }
        Ok(states.iter().map(|x| self.mlp.eval(x)).collect())
    }
}

/// A snapshot's age as `/control` reports it: seconds, to the millisecond.
pub fn age_seconds(age: Duration) -> f64 {
    (age.as_millis() as f64) / 1000.0
}

/// The controller behind a deployment name, and how old the snapshot it
/// was read from is.
pub struct Served {
    pub controller: Arc<LoadedController>,
    /// Since the last complete read of the deployments began (zero where
    /// this process makes every change itself, on SQLite).
    pub age: Duration,
}

/// A deployment as this process holds it: the controller (`None` once
/// undeployed) and the revision of the row it was read from, so that a late
/// reader never replaces a newer change with an older one.
struct Deployed {
    revision: i64,
    controller: Option<Arc<LoadedController>>,
}

/// Controllers the cache keeps by default (`CBC_TRANSFER_CONTROLLER_CACHE`).
pub const DEFAULT_CONTROLLER_CACHE: NonZeroUsize = NonZeroUsize::new(64).unwrap();

pub struct ControlSnapshot {
    /// Recently used controllers by id; deployed ones are held by
    /// `deployments` as well, so an eviction never affects them.
    controllers: Mutex<lru::LruCache<String, Arc<LoadedController>>>,
    deployments: RwLock<HashMap<DeploymentName, Deployed>>,
    /// Set when other processes change deployments too (a shared store):
    /// then the snapshot is as old as its last complete read of them.
    shared: bool,
    /// Deployment queries are refused once the snapshot is older than this
    /// (`None`, the default: answered at any age, saying how old).
    max_age: Option<Duration>,
    /// When the last complete read of the deployments began.
    synced_at: RwLock<Option<Instant>>,
    created: Instant,
}

impl Default for ControlSnapshot {
    fn default() -> ControlSnapshot {
        ControlSnapshot {
            controllers: Mutex::new(lru::LruCache::new(DEFAULT_CONTROLLER_CACHE)),
            deployments: RwLock::default(),
            shared: false,
            max_age: None,
            synced_at: RwLock::default(),
            created: Instant::now(),
        }
    }
}

/// The job a stored controller was trained for, read again: what its
/// weights are checked against.
async fn stored_job(db: &Database, job_id: &str) -> Result<Job, RunError> {
    let unreadable = |detail: String| RunError::UnreadableJob {
        id: job_id.to_string(),
        detail,
    };
    let text = db
        .job_document(job_id)
        .await?
        .ok_or_else(|| RunError::not_found("job", job_id))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| unreadable(e.to_string()))?;
    Job::from_json(&doc, &Limits::none()).map_err(|problems| unreadable(summarize(&problems)))
}

impl ControlSnapshot {
    /// A snapshot of a store other processes change as well.
    pub fn shared() -> ControlSnapshot {
        ControlSnapshot {
            shared: true,
            ..ControlSnapshot::default()
        }
    }

    /// The same snapshot, refusing deployment queries once older than `max_age`.
    pub fn with_max_age(self, max_age: Option<Duration>) -> ControlSnapshot {
        ControlSnapshot { max_age, ..self }
    }

    /// How long ago the last complete read of the deployments began (since
    /// the snapshot was made, before the first); `None` where this process
    /// makes every change itself, so the snapshot is never behind.
    pub fn age(&self) -> Option<Duration> {
        self.shared
            .then(|| read(&self.synced_at).unwrap_or(self.created).elapsed())
    }

    /// The same snapshot with a cache of `capacity` controllers.
    pub fn with_cache_capacity(self, capacity: NonZeroUsize) -> ControlSnapshot {
        ControlSnapshot {
            controllers: Mutex::new(lru::LruCache::new(capacity)),
            ..self
        }
    }

    pub fn controller(&self, id: &str) -> Option<Arc<LoadedController>> {
        lock(&self.controllers).get(id).cloned()
    }

    /// The controller, from the cache or (once) from the database.
    /// Controllers never change once stored, so a cached one is never stale.
    pub async fn load(&self, db: &Database, id: &str) -> Result<Arc<LoadedController>, RunError> {
        if let Some(controller) = self.controller(id) {
            return Ok(controller);
        }
        let row = db
            .controller(id)
            .await?
            .ok_or_else(|| RunError::not_found("controller", id))?;
        let weights_text = db
            .controller_document(id, ControllerDocument::Weights)
            .await?
            .ok_or_else(|| RunError::not_found("controller", id))?;
        let weights: MlpWeights =
            serde_json::from_str(&weights_text).map_err(|source| RunError::UnreadableWeights {
                id: id.to_string(),
                source,
            })?;
        // The sha only says the weights are the ones certified, not that
        // they fit the job: a decision rests on every field, so each is
        // checked against the job they were trained for.
        let job = stored_job(db, &row.job_id).await?;
        let misfits = served_controller_problems(&job, &weights);
        if !misfits.is_empty() {
            return Err(RunError::WeightsDoNotFitJob {
                id: id.to_string(),
                problems: misfits,
            });
        }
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
        self.insert_controller(controller.clone());
        Ok(controller)
    }

    /// Cache `controller`, evicting the least recently used one when full.
    pub fn insert_controller(&self, controller: Arc<LoadedController>) {
        lock(&self.controllers).put(controller.id.clone(), controller);
    }

    /// Forget deleted controllers.
    pub fn remove_controllers(&self, ids: &[String]) {
        let mut cache = lock(&self.controllers);
        for id in ids {
            cache.pop(id);
        }
    }

    /// Controllers in the cache now.
    pub fn cached_controllers(&self) -> usize {
        lock(&self.controllers).len()
    }

    /// The controller behind `name` as this snapshot holds it, unless the
    /// snapshot is older than the operator allows. While the database is
    /// out of reach the last controller read keeps answering: every deployed
    /// controller is certified, and no answer would leave the plant without
    /// an input at all.
    pub fn deployment(&self, name: &DeploymentName) -> Result<Option<Served>, RunError> {
        let age = self.age().unwrap_or_default();
        if let Some(limit) = self.max_age
            && age > limit
        {
            return Err(RunError::Stale { age, limit });
        }
        Ok(read(&self.deployments).get(name).and_then(|d| {
            d.controller
                .clone()
                .map(|controller| Served { controller, age })
        }))
    }

    /// The revision held for `name` (0: none).
    pub fn revision(&self, name: &DeploymentName) -> i64 {
        read(&self.deployments).get(name).map_or(0, |d| d.revision)
    }

    /// Swap `name` to `controller`, unless a newer revision is held already.
    pub fn deploy(&self, name: &DeploymentName, revision: i64, controller: Arc<LoadedController>) {
        self.insert_controller(controller.clone());
        self.apply(name, revision, Some(controller));
    }

    /// Serve nothing under `name` from `revision` on (unless a newer one is
    /// held already). The name's revision is kept, so that an older read
    /// cannot bring the controller back.
    pub fn undeploy(&self, name: &DeploymentName, revision: i64) {
        self.apply(name, revision, None);
    }

    fn apply(
        &self,
        name: &DeploymentName,
        revision: i64,
        controller: Option<Arc<LoadedController>>,
    ) {
        let mut deployments = write(&self.deployments);
        if deployments.get(name).is_none_or(|d| d.revision < revision) {
            deployments.insert(
                name.clone(),
                Deployed {
                    revision,
                    controller,
                },
            );
        }
    }

    /// A complete read of the deployments that began at `started` is applied.
    pub fn mark_synced(&self, started: Instant) {
        let mut synced_at = write(&self.synced_at);
        if synced_at.is_none_or(|at| at < started) {
            *synced_at = Some(started);
        }
    }
}

// A panic while holding these locks cannot leave a map half-updated (every
// critical section is a single insert or get), so poisoning is ignored.
fn read<T>(lock: &RwLock<T>) -> std::sync::RwLockReadGuard<'_, T> {
    lock.read().unwrap_or_else(|e| e.into_inner())
}

fn write<T>(lock: &RwLock<T>) -> std::sync::RwLockWriteGuard<'_, T> {
    lock.write().unwrap_or_else(|e| e.into_inner())
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

/// The family a stored certificate holds for (`None` for one plant, and
/// for certificates written before families existed).
async fn stored_family(db: &Database, id: &str) -> Result<Option<FamilyInfo>, RunError> {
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
    let parsed: FamilyOnly =
        serde_json::from_str(&text).map_err(|source| RunError::UnreadableCertificate {
            id: id.to_string(),
            source,
        })?;
    Ok(parsed.family.map(|f| f.family))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::LayerWeights;

    fn controller(id: &str) -> Arc<LoadedController> {
        let weights = MlpWeights {
            input_dim: 1,
            output_dim: 1,
            activation: "relu".into(),
            layers: vec![LayerWeights {
                weights: vec![vec![1.0]],
                biases: vec![0.0],
            }],
            output_bounds: None,
        };
        let state = BoxN::new(vec![-1.0], vec![1.0]);
        let loaded =
            LoadedController::from_weights(id.into(), Verdict::Certified, vec![], state, &weights);
        Arc::new(loaded.expect("valid weights"))
    }

    #[test]
    fn the_cache_keeps_the_most_recently_used_and_deployments_outlive_it() {
        let snapshot =
            ControlSnapshot::default().with_cache_capacity(NonZeroUsize::new(2).unwrap());
        let name = DeploymentName::parse("prod").unwrap();
        snapshot.deploy(&name, 1, controller("a"));
        snapshot.insert_controller(controller("b"));
        assert!(
            snapshot.controller("a").is_some(),
            "a is now the most recent"
        );
        snapshot.insert_controller(controller("c"));
        assert_eq!(snapshot.cached_controllers(), 2);
        assert!(snapshot.controller("b").is_none(), "b was the least recent");
        snapshot.insert_controller(controller("d"));
        assert!(snapshot.controller("a").is_none());
        let deployed = snapshot.deployment(&name).unwrap().expect("still deployed");
        assert_eq!(deployed.controller.id, "a");
        assert_eq!(
            deployed.age,
            Duration::ZERO,
            "SQLite's snapshot is never behind"
        );
        snapshot.remove_controllers(&["c".into(), "d".into()]);
        assert_eq!(snapshot.cached_controllers(), 0);
    }

    #[test]
    fn a_shared_snapshot_answers_at_any_age_unless_a_maximum_is_set() {
        let name = DeploymentName::parse("prod").unwrap();
        let old = Instant::now() - Duration::from_secs(60);
        for max_age in [None, Some(Duration::from_secs(10))] {
            let snapshot = ControlSnapshot::shared().with_max_age(max_age);
            snapshot.deploy(&name, 1, controller("a"));
            snapshot.mark_synced(old);
            match snapshot.deployment(&name) {
                Ok(Some(served)) => {
                    assert!(max_age.is_none());
                    assert!(served.age >= Duration::from_secs(60));
                }
                Err(RunError::Stale { age, limit }) => {
                    assert_eq!(Some(limit), max_age);
                    assert!(age >= Duration::from_secs(60));
                }
                Ok(None) => panic!("deployed"),
                Err(e) => panic!("{e}"),
            }
            snapshot.mark_synced(Instant::now());
            let served = snapshot.deployment(&name).unwrap().unwrap();
            assert!(served.age < Duration::from_secs(10));
        }
    }

    #[test]
    fn an_undeploy_is_not_undone_by_an_older_revision() {
        let snapshot = ControlSnapshot::default();
        let name = DeploymentName::parse("prod").unwrap();
        snapshot.deploy(&name, 1, controller("a"));
        snapshot.undeploy(&name, 2);
        assert!(snapshot.deployment(&name).unwrap().is_none());
        assert_eq!(snapshot.revision(&name), 2);
        snapshot.deploy(&name, 1, controller("a"));
        assert!(snapshot.deployment(&name).unwrap().is_none(), "a late read");
        snapshot.deploy(&name, 3, controller("b"));
        let served = snapshot.deployment(&name).unwrap().unwrap();
        assert_eq!(served.controller.id, "b");
    }
}
