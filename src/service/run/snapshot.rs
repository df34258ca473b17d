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

use crate::engine::num::sets::BoxN;
use crate::engine::verify::certificate::{Assumption, Verdict};
use crate::engine::{Mlp, MlpWeights, Problem};
use crate::service::run::RunError;
use crate::service::store::{ControllerDocument, Database, DeploymentName};

pub struct LoadedController {
    pub id: String,
    pub verdict: Verdict,
    /// What a `certified_under_assumptions` verdict rests on.
    pub assumptions: Vec<Assumption>,
    pub state: BoxN,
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
        let tail = serde_json::to_vec(&AnswerTail {
            certified: verdict == Verdict::Certified,
            verdict,
            assumptions: assumptions.iter().map(|a| a.constant.as_str()).collect(),
            controller_id: &id,
        })
        .expect("the answer's tail serialises");
        // `{"certified":…}` without its opening brace: it follows the outputs.
        let answer_tail = tail[1..].to_vec();
        Ok(LoadedController {
            id,
            verdict,
            assumptions,
            state,
            mlp,
            answer_tail,
        })
    }

    /// The JSON body of the `/control` answer for one state.
    pub fn answer_one(&self, u: &[f64]) -> Vec<u8> {
        self.answer(br#"{"u":"#, u, u.len())
    }

    /// The JSON body of the `/control` answer for a batch of states.
    pub fn answer_batch(&self, us: &[Vec<f64>]) -> Vec<u8> {
        let numbers = us.iter().map(|u| u.len() + 1).sum();
        self.answer(br#"{"us":"#, us, numbers)
    }

    /// `head`, the outputs, then the controller's precomputed fields.
    /// `numbers` sizes the buffer: a shortest round-trip f64 and its
    /// separator take at most 25 bytes.
    fn answer<T: Serialize + ?Sized>(&self, head: &[u8], outputs: &T, numbers: usize) -> Vec<u8> {
        let mut body = Vec::with_capacity(head.len() + 25 * numbers + 3 + self.answer_tail.len());
        body.extend_from_slice(head);
        serde_json::to_writer(&mut body, outputs).expect("floats serialise into memory");
        body.push(b',');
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

/// A deployment as this process holds it: the controller and the revision
/// of the row it was read from, so that a late reader never replaces a newer
/// swap with an older one.
struct Deployed {
    revision: i64,
    controller: Arc<LoadedController>,
}

/// Controllers the cache keeps by default (`CBC_TRANSFER_CONTROLLER_CACHE`).
pub const DEFAULT_CONTROLLER_CACHE: NonZeroUsize = NonZeroUsize::new(64).unwrap();

pub struct ControlSnapshot {
    /// Recently used controllers by id; deployed ones are held by
    /// `deployments` as well, so an eviction never affects them.
    controllers: Mutex<lru::LruCache<String, Arc<LoadedController>>>,
    deployments: RwLock<HashMap<DeploymentName, Deployed>>,
    /// Set when other processes change deployments too (a shared store):
    /// deployment queries are answered only while the last complete read
    /// of the deployments began less than this long ago.
    stale_after: Option<Duration>,
    synced_at: RwLock<Option<Instant>>,
}

impl Default for ControlSnapshot {
    fn default() -> ControlSnapshot {
        ControlSnapshot {
            controllers: Mutex::new(lru::LruCache::new(DEFAULT_CONTROLLER_CACHE)),
            deployments: RwLock::default(),
            stale_after: None,
            synced_at: RwLock::default(),
        }
    }
}

impl ControlSnapshot {
    /// A snapshot of a store other processes change as well.
    pub fn shared(stale_after: Duration) -> ControlSnapshot {
        ControlSnapshot {
            stale_after: Some(stale_after),
            ..ControlSnapshot::default()
        }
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
        let controller = Arc::new(LoadedController::from_weights(
            row.id,
            row.verdict,
            row.assumptions,
            BoxN::new(row.state_lower, row.state_upper),
            &weights,
        )?);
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

    /// The controller behind `name`, if this snapshot is fresh enough to say.
    pub fn deployment(
        &self,
        name: &DeploymentName,
    ) -> Result<Option<Arc<LoadedController>>, RunError> {
        if let Some(limit) = self.stale_after {
            let age = read(&self.synced_at).map(|at| at.elapsed());
            if age.is_none_or(|age| age > limit) {
                return Err(RunError::Stale { age, limit });
            }
        }
        Ok(read(&self.deployments)
            .get(name)
            .map(|d| d.controller.clone()))
    }

    /// The revision held for `name` (0: none).
    pub fn revision(&self, name: &DeploymentName) -> i64 {
        read(&self.deployments).get(name).map_or(0, |d| d.revision)
    }

    /// Swap `name` to `controller`, unless a newer revision is held already.
    pub fn deploy(&self, name: &DeploymentName, revision: i64, controller: Arc<LoadedController>) {
        self.insert_controller(controller.clone());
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::nn::mlp::LayerWeights;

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
        assert_eq!(deployed.id, "a");
        snapshot.remove_controllers(&["c".into(), "d".into()]);
        assert_eq!(snapshot.cached_controllers(), 0);
    }
}
