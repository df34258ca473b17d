//! How the certifier sees the target `f̂`: as compiled dynamics (values and
//! interval Jacobians), or only at points through a simulator, with the
//! declared `L_x̂`, `L_û` in place of a Jacobian (docs/design.md §6).
//!
//! A simulator call either answers every row or fails. The first failure is
//! kept and stops every pass that checks [`Target::failed`]; the caller turns
//! it into an error, so no verdict is computed from a partial answer.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};

use crate::engine::model::family::Family;
use crate::engine::model::simulator::{Simulator, SimulatorError, SimulatorStats};

/// Memory for states already simulated (keys and answers together).
const SEEN_BYTES: usize = 128 << 20;

/// A target seen only at points; the certifier bounds it between points
/// with the declared `L_x̂`, `L_û` of the job's constants.
pub struct Simulated<'a> {
    pub sim: &'a dyn Simulator,
    failure: OnceLock<SimulatorError>,
    seen: Seen,
}

/// Next states already simulated, by the exact bits of the state and the
/// input: a point asked again — a cell centre that the centre pass and the
/// local pass of the same network both evaluate, the sample check's cells
/// in the full pass after it — is answered from here instead of the
/// simulator. Only the same state and input (bit for bit) reuse an answer,
/// so what a bound rests on is exactly what the simulator said for that
/// point; a simulator is a function of `(x, u)` (docs/design.md §6). Full,
/// it keeps what it has and asks the simulator for the rest.
struct Seen {
    map: Mutex<NextStates>,
    reused: AtomicU64,
}

/// Next state by the bits of `(x, u)`.
type NextStates = HashMap<Box<[u64]>, Box<[f64]>>;

impl Seen {
    fn new() -> Seen {
        Seen {
            map: Mutex::new(HashMap::new()),
            reused: AtomicU64::new(0),
        }
    }
}

/// The key of row `b`: the bits of its state and input.
fn key(x: &[&[f64]], v: &[&[f64]], b: usize) -> Box<[u64]> {
    x.iter().chain(v).map(|c| c[b].to_bits()).collect()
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
            seen: Seen::new(),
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

    /// The simulator's counts, with the states answered from those it had
    /// already simulated.
    pub fn stats(&self) -> Option<SimulatorStats> {
        match self {
            Target::Simulated(s) => Some(SimulatorStats {
                reused: s.seen.reused.load(Ordering::Relaxed),
                ..s.sim.stats()
            }),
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
        let (batch, n) = (x.first().map_or(0, |c| c.len()), out.len());
        let answer = match self {
            Target::Known(d) => {
                assert_eq!(theta.len(), d.p(), "one column per parameter of the family");
                let cols: Vec<&[f64]> = x.iter().chain(v).chain(theta).copied().collect();
                d.eval_batch(&cols, out, scratch);
                return;
            }
            Target::Simulated(s) if s.failure.get().is_none() => s.step_reusing(x, v, batch, n),
            Target::Simulated(_) => None,
            Target::Unconnected(f) => {
                let _ = f.set(SimulatorError::NotConnected);
                None
            }
        };
        for (i, col) in out.iter_mut().enumerate() {
            for (b, o) in col.iter_mut().enumerate() {
                *o = answer.as_ref().map_or(f64::NAN, |next| next[b * n + i]);
            }
        }
    }
}

/// How the engine sees the source `f`: its compiled dynamics, or (when the
/// job's source is a simulator) through that simulator as a [`Target`]
/// seen only at points — the same reuse of answers and the same kept first
/// failure. Only the source check asks a simulated source (docs/design.md §6).
pub enum Source<'a> {
    Known(&'a crate::engine::model::system::Dynamics),
    Simulated(Target<'a>),
}

impl<'a> Source<'a> {
    /// The job's source: its dynamics, or `sim` (an unconnected simulator,
    /// whose every answer fails, when there is none).
    pub fn of(model: &'a crate::engine::model::Model, sim: Option<&'a dyn Simulator>) -> Self {
        match (&model.source, sim) {
            (Some(known), _) => Source::Known(known),
            (None, Some(sim)) => Source::Simulated(Target::simulated(sim)),
            (None, None) => Source::Simulated(Target::unconnected()),
        }
    }

    pub fn known(&self) -> Option<&'a crate::engine::model::system::Dynamics> {
        match self {
            Source::Known(d) => Some(d),
            Source::Simulated(_) => None,
        }
    }

    /// The first failed simulator call, if any.
    pub fn failure(&self) -> Option<&SimulatorError> {
        match self {
            Source::Known(_) => None,
            Source::Simulated(t) => t.failure(),
        }
    }

    /// A simulated source's counts (with the states it answered again).
    pub fn stats(&self) -> Option<SimulatorStats> {
        match self {
            Source::Known(_) => None,
            Source::Simulated(t) => t.stats(),
        }
    }

    /// `f` at a batch of points: `x` holds `n` columns, `u` `m`, each
    /// `batch` long; `out` receives `n` columns (NaN after a failed call).
    pub fn eval_columns(
        &self,
        (x, u): (Columns<'_>, Columns<'_>),
        out: &mut [&mut [f64]],
        scratch: &mut crate::engine::expr::Scratch<f64>,
    ) {
        match self {
            Source::Known(d) => {
                let cols: Vec<&[f64]> = x.iter().chain(u).copied().collect();
                d.eval_batch(&cols, out, scratch);
            }
            Source::Simulated(t) => t.eval_columns((x, u, &[]), out, scratch),
        }
    }
}

impl Simulated<'_> {
    /// The next states of `batch` rows (row-major), those seen before from
    /// [`Seen`], the others in one step of the simulator; `None` (and the
    /// failure kept) when that step fails.
    fn step_reusing(&self, x: &[&[f64]], v: &[&[f64]], batch: usize, n: usize) -> Option<Vec<f64>> {
        let mut next = vec![f64::NAN; batch * n];
        let mut missing = Vec::new();
        {
            let map = self.seen.map.lock().unwrap_or_else(|e| e.into_inner());
            for b in 0..batch {
                match map.get(&key(x, v, b)) {
                    Some(found) => next[b * n..(b + 1) * n].copy_from_slice(found),
                    None => missing.push(b),
                }
            }
        }
        let reused = (batch - missing.len()) as u64;
        self.seen.reused.fetch_add(reused, Ordering::Relaxed);
        if missing.is_empty() {
            return Some(next);
        }
        let rows = |cols: &[&[f64]]| -> Vec<f64> {
            missing
                .iter()
                .flat_map(|&b| cols.iter().map(move |c| c[b]))
                .collect()
        };
        let answer = match self.sim.step(&rows(x), &rows(v), missing.len()) {
            Ok(answer) if answer.len() == missing.len() * n => answer,
            Ok(answer) => {
                let _ = self.failure.set(SimulatorError::WrongLength {
                    expected: missing.len() * n,
                    got: answer.len(),
                });
                return None;
            }
            Err(e) => {
                let _ = self.failure.set(e);
                return None;
            }
        };
        let entry = 8 * (x.len() + v.len() + n) + 64;
        let mut map = self.seen.map.lock().unwrap_or_else(|e| e.into_inner());
        for (&b, row) in missing.iter().zip(answer.chunks_exact(n)) {
            next[b * n..(b + 1) * n].copy_from_slice(row);
            if (map.len() + 1) * entry <= SEEN_BYTES {
                map.insert(key(x, v, b), row.into());
            }
        }
        Some(next)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Mutex;

    use super::Target;
    use crate::engine::model::simulator::{Simulator, SimulatorError, SimulatorStats};

    /// `x⁺ = x + u` in one dimension, counting the states it is asked.
    #[derive(Default)]
    struct Shift {
        asked: Mutex<u64>,
    }

    impl Simulator for Shift {
        fn step(&self, x: &[f64], u: &[f64], rows: usize) -> Result<Vec<f64>, SimulatorError> {
            *self.asked.lock().unwrap() += rows as u64;
            Ok(x.iter().zip(u).map(|(a, b)| a + b).collect())
        }

        fn stats(&self) -> SimulatorStats {
            SimulatorStats {
                states: *self.asked.lock().unwrap(),
                ..SimulatorStats::default()
            }
        }
    }

    fn ask(target: &Target, x: &[f64], v: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; x.len()];
        target.eval_columns((&[x], &[v], &[]), &mut [&mut out], &mut Default::default());
        out
    }

    #[test]
    fn a_state_asked_again_is_reused_only_under_the_same_input() {
        let sim = Shift::default();
        let target = Target::simulated(&sim);
        assert_eq!(ask(&target, &[1.0, 2.0], &[0.5, 0.5]), [1.5, 2.5]);
        // The same states under other inputs are new points: simulated.
        assert_eq!(ask(&target, &[1.0, 2.0], &[0.25, 0.5]), [1.25, 2.5]);
        let stats = target.stats().unwrap();
        assert_eq!((stats.states, stats.reused), (3, 1));
        // A state and input seen before, bit for bit, is not asked again.
        assert_eq!(ask(&target, &[2.0, 1.0], &[0.5, 0.5]), [2.5, 1.5]);
        let stats = target.stats().unwrap();
        assert_eq!((stats.states, stats.reused), (3, 3));
        // -0.0 and 0.0 are different bits: asked, though equal as numbers.
        assert_eq!(ask(&target, &[1.0], &[-0.0]), [1.0]);
        assert_eq!(ask(&target, &[1.0], &[0.0]), [1.0]);
        assert_eq!(target.stats().unwrap().states, 5);
    }
}
