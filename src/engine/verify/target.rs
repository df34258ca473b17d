//! How the certifier sees the target `f̂`: as compiled dynamics (values and
//! interval Jacobians), or only at points through a simulator, with the
//! declared `L_x̂`, `L_û` in place of a Jacobian (docs/design.md §6).
//!
//! A simulator call either answers every row or fails. The first failure is
//! kept and stops every pass that checks [`Target::failed`]; the caller turns
//! it into an error, so no verdict is computed from a partial answer.

use std::sync::OnceLock;

use crate::engine::model::family::Family;
use crate::engine::model::simulator::{Simulator, SimulatorError, SimulatorStats};

/// A target seen only at points; the certifier bounds it between points
/// with the declared `L_x̂`, `L_û` of the job's constants.
pub struct Simulated<'a> {
    pub sim: &'a dyn Simulator,
    failure: OnceLock<SimulatorError>,
}

/// Columns of a batch, one slice per coordinate.
pub type Columns<'c> = &'c [&'c [f64]];

pub enum Target<'a> {
    /// Compiled: one plant, or a family `f̂_θ`, `θ ∈ Θ`.
    Known(&'a Family),
    Simulated(Simulated<'a>),
    /// The job's target is a simulator but the caller connected none: every
    /// evaluation fails with [`SimulatorError::NotConnected`].
    Unconnected(OnceLock<SimulatorError>),
}

impl<'a> Target<'a> {
    pub fn simulated(sim: &'a dyn Simulator) -> Target<'a> {
        Target::Simulated(Simulated {
            sim,
            failure: OnceLock::new(),
        })
    }

    /// The job's own target: its compiled dynamics, or a simulator not yet connected.
    pub fn of_job(model: &'a crate::engine::model::Model) -> Target<'a> {
        match &model.target {
            Some(known) => Target::Known(known),
            None => Target::unconnected(),
        }
    }

    pub fn unconnected() -> Target<'a> {
        Target::Unconnected(OnceLock::new())
    }

    pub fn known(&self) -> Option<&'a Family> {
        match self {
            Target::Known(d) => Some(d),
            _ => None,
        }
    }

    /// Whether a simulator call failed (every later pass should stop).
    pub fn failed(&self) -> bool {
        self.failure().is_some()
    }

    /// The first failed call, if any.
    pub fn failure(&self) -> Option<&SimulatorError> {
        match self {
            Target::Known(_) => None,
            Target::Simulated(s) => s.failure.get(),
            Target::Unconnected(f) => f.get(),
        }
    }

    pub fn stats(&self) -> Option<SimulatorStats> {
        match self {
            Target::Simulated(s) => Some(s.sim.stats()),
            _ => None,
        }
    }

    /// `f̂_θ` at a batch of points: `x` holds `n` columns, `v` `mh` columns,
    /// `theta` one column per parameter of a family (none otherwise: each
    /// point names its member), each `batch` long; `out` receives `n`
    /// columns. After a failed call `out` is NaN (which every bound treats
    /// as unbounded) and the failure is kept.
    pub fn eval_columns(
        &self,
        (x, v, theta): (Columns<'_>, Columns<'_>, Columns<'_>),
        out: &mut [&mut [f64]],
        scratch: &mut crate::engine::expr::Scratch<f64>,
    ) {
        let (sim, failure) = match self {
            Target::Known(d) => {
                assert_eq!(theta.len(), d.p(), "one column per parameter of the family");
                let cols: Vec<&[f64]> = x.iter().chain(v).chain(theta).copied().collect();
                d.eval_batch(&cols, out, scratch);
                return;
            }
            Target::Simulated(s) => (Some(s.sim), &s.failure),
            Target::Unconnected(f) => (None, f),
        };
        let batch = x.first().map_or(0, |c| c.len());
        let n = out.len();
        let answer = match (sim, failure.get()) {
            (Some(sim), None) => {
                let rows = |cols: &[&[f64]]| -> Vec<f64> {
                    (0..batch)
                        .flat_map(|b| cols.iter().map(move |c| c[b]))
                        .collect()
                };
                match sim.step(&rows(x), &rows(v), batch) {
                    Ok(next) if next.len() == batch * n => Some(next),
                    Ok(next) => {
                        let _ = failure.set(SimulatorError::WrongLength {
                            expected: batch * n,
                            got: next.len(),
                        });
                        None
                    }
                    Err(e) => {
                        let _ = failure.set(e);
                        None
                    }
                }
            }
            (None, None) => {
                let _ = failure.set(SimulatorError::NotConnected);
                None
            }
            (_, Some(_)) => None,
        };
        for (i, col) in out.iter_mut().enumerate() {
            for (b, o) in col.iter_mut().enumerate() {
                *o = answer.as_ref().map_or(f64::NAN, |next| next[b * n + i]);
            }
        }
    }
}
