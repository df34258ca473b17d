//! The in-memory side of `/control`: built networks by controller id and
//! the controller behind each deployment name. A query clones one `Arc`
//! under a read lock held for nanoseconds and evaluates outside it, so it is
//! never blocked by training or by the database; swapping a deployment
//! replaces one `Arc`, so every query sees either the old or the new
//! controller, whole.

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use crate::engine::sets::BoxN;
use crate::engine::{Mlp, MlpWeights};
use crate::service::error::ServiceError;

pub struct LoadedController {
    pub id: String,
    pub certified: bool,
    pub state: BoxN,
    mlp: Mlp,
}

impl LoadedController {
    pub fn from_weights(
        id: String,
        certified: bool,
        state: BoxN,
        weights: &MlpWeights,
    ) -> Result<LoadedController, ServiceError> {
        let mlp = Mlp::from_weights(weights, None).map_err(|problems| {
            let list: Vec<String> = problems
                .iter()
                .map(|p| format!("{}: {}", p.path, p.message))
                .collect();
            ServiceError::Internal(format!(
                "stored weights of controller {id} are invalid: {}",
                list.join("; ")
            ))
        })?;
        Ok(LoadedController {
            id,
            certified,
            state,
            mlp,
        })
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
    ) -> Result<Vec<Vec<f64>>, ServiceError> {
        let mut problems = Vec::new();
        for (i, x) in states.iter().enumerate() {
            if x.len() != self.input_dim() {
                problems.push(crate::engine::Problem {
                    path: path_of(i),
                    message: format!(
                        "has {} components; the controller's state has {}",
                        x.len(),
                        self.input_dim()
                    ),
                });
            } else if !self.state.contains(x) {
                problems.push(crate::engine::Problem {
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
            return Err(ServiceError::Unprocessable {
                summary: crate::engine::job::summarize(&problems),
                problems,
            });
        }
        Ok(states.iter().map(|x| self.mlp.eval(x)).collect())
    }
}

#[derive(Default)]
pub struct ControlSnapshot {
    controllers: RwLock<HashMap<String, Arc<LoadedController>>>,
    deployments: RwLock<HashMap<String, Arc<LoadedController>>>,
}

impl ControlSnapshot {
    pub fn controller(&self, id: &str) -> Option<Arc<LoadedController>> {
        read(&self.controllers).get(id).cloned()
    }

    pub fn insert_controller(&self, controller: Arc<LoadedController>) {
        write(&self.controllers).insert(controller.id.clone(), controller);
    }

    pub fn deployment(&self, name: &str) -> Option<Arc<LoadedController>> {
        read(&self.deployments).get(name).cloned()
    }

    pub fn deploy(&self, name: &str, controller: Arc<LoadedController>) {
        self.insert_controller(controller.clone());
        write(&self.deployments).insert(name.to_string(), controller);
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
