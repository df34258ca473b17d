//! Certification of a trained controller (docs/design.md §1.2–§1.4, §1.8).
//!
//! With `d(x) = f(x,k(x)) − f̂(x,k̂(x))`, the target condition holds on `R`
//! when `B(f̂) − B(f) < η` there, which `L_B·‖d(x)‖ < η` implies. Three
//! sound bounds are computed: `paper` and `mismatch` from `E` (the largest
//! `‖d‖` at relevant ε-cell centres) and global constants, and `local`, a
//! bound of each `|d_i|` per box — the smallest of the mean-value form (an
//! interval Jacobian of the whole map `d`), the affine form (the
//! network's output affine form composed with the dynamics) and the
//! backward form (the network's backward lines along a row of `∂f̂/∂v`
//! that is a point), see `verify::spread` — turned into a bound on `B(f̂) − B(f)` by
//! [`Certifier::barrier_bound`].
//!
//! The local pass runs top-down: it starts from aligned blocks of ε cells,
//! halves a block that fails by cells along the dimension that contributes
//! most to the bound that decided (or the few more its terms predict it
//! takes, see `decision::split_dims`), down to single cells, and bisects cells
//! geometrically up to `max_depth · n` more times, each time along the
//! dimension that contributes most. The mean-value bound holds for any
//! box, so accepting a whole block is as sound as accepting each of its
//! cells; it is just cheaper. Every leaf is either
//! accepted (its bound below η) or a failure, and the certified bound is the
//! largest leaf bound.
//!
//! The steps live in their own files, each calling only those before it:
//! `barrier` (a box's bound on the rise, whether it meets `R`), `evaluation`
//! (a batch of boxes), `decision` (accept, split, bisect or fail), `result`
//! (what a pass found), `tasks` (the worker that runs boxes from a stack),
//! `pass` (the top-level blocks and the shards of `verify::shard`'s plan),
//! `tighten` (after the verdict) and `centres` (`E`, relevant cells, the
//! global bounds).

mod barrier;
mod centres;
mod decision;
mod evaluation;
mod pass;
pub(crate) mod result;
mod tasks;
mod tighten;

use crate::engine::model::Region;
use crate::engine::model::job::Job;
use crate::engine::model::system::Barrier;
use crate::engine::num::grid::Grid;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::certificate::Constant;
use crate::engine::verify::constants::Constants;
use crate::engine::verify::map::MapFrame;
use crate::engine::verify::shard::ShardRunner;
use crate::engine::verify::source_check::{PointErrors, sublevel_inside};
use crate::engine::verify::target::Target;

pub use centres::{CentrePass, GlobalBounds};
pub use evaluation::BoxBounds;
pub use result::{Leaf, LocalResult, WorstBox};

/// Boxes evaluated together in one batched enclosure.
const BATCH: usize = 64;
/// The same for a simulated target, where each batch is one simulator
/// round trip: the simulator's `max_batch`, up to this many boxes.
const SIMULATED_BATCH: usize = 4096;

pub struct Certifier<'a> {
    pub job: &'a Job,
    pub consts: &'a Constants,
    pub grid: Grid,
    pub l_b: Constant,
    radius: Vec<f64>,
    /// Next states need a per-box check (they are implied for invariance
    /// with the ellipsoid inside `X`).
    check_next: bool,
    /// Bisections allowed below a cell: `max_depth · n`, the resolution of
    /// `max_depth` rounds of splitting every dimension.
    max_bisections: u32,
    /// The raster of the certification map.
    pub map_frame: MapFrame,
    /// Index ranges of the cells that can be relevant (the cells meeting the
    /// bounding box of `{B ≤ 0}` for a quadratic barrier); sampling draws here.
    sample_lo: Vec<u64>,
    sample_hi: Vec<u64>,
    /// For `"invariance"` with a quadratic barrier: `|P|` (row-major) and
    /// `r`, for the directional bound of [`Certifier::barrier_bound`].
    directional: Option<(Vec<f64>, f64)>,
    /// Rounding bounds of the point values of `f`, `k`, `f̂` and `B`.
    point: PointErrors,
    /// `f̂` as compiled dynamics (one plant or a family) or through a simulator.
    pub target: Target<'a>,
    /// `W`, added to every next state of the target (docs/design.md §9).
    disturbance: Option<BoxN>,
    /// Boxes per batched evaluation.
    batch: usize,
    /// Bound rows of `d` by the affine form as well as by the mean-value
    /// form (the default); off only to measure what it gains.
    affine: bool,
    /// The same for the backward form (on by default, and only with `affine`).
    backward: bool,
    /// Bound a box meeting `S` over a box around its part in `S` only
    /// ([`Certifier::region_box`]; on by default, off only to measure it).
    shrink: bool,
    /// Runs the shards of a full local pass, possibly on other processes.
    pub(crate) shards: Option<&'a dyn ShardRunner>,
}

impl<'a> Certifier<'a> {
    pub fn new(job: &'a Job, consts: &'a Constants) -> Certifier<'a> {
        Self::with_target(job, consts, Target::of_job(job.model()))
    }

    pub fn with_target(job: &'a Job, consts: &'a Constants, target: Target<'a>) -> Certifier<'a> {
        let model = job.model();
        let invariance = model.condition.is_invariance();
        let quad_inside = match &model.barrier {
            Barrier::Quadratic(q) => sublevel_inside(q, job.state()),
            _ => false,
        };
        let grid = Grid::new(job.state(), job.spec().eps);
        let (mut sample_lo, mut sample_hi): (Vec<u64>, Vec<u64>) =
            grid.counts.iter().map(|c| (0, c - 1)).unzip();
        if let (Barrier::Quadratic(q), Region::Sublevel) = (&model.barrier, model.condition.region)
        {
            let hull = q.sublevel_hull();
            for j in 0..grid.dim() {
                let cell = |v: f64| {
                    (((v - grid.lo[j]) / grid.h[j]).floor().max(0.0) as u64).min(grid.counts[j] - 1)
                };
                // One cell of slack on each side absorbs rounding in the division.
                sample_lo[j] = cell(hull.lo[j]).saturating_sub(1);
                sample_hi[j] = (cell(hull.hi[j]) + 1).min(grid.counts[j] - 1);
            }
        }
        let directional = match &model.barrier {
            Barrier::Quadratic(q) if invariance => {
                let n = q.dim();
                let abs_p = (0..n * n).map(|k| q.p[(k / n, k % n)].abs()).collect();
                Some((abs_p, q.r))
            }
            _ => None,
        };
        Certifier {
            point: PointErrors::for_target(job, consts, target.known()),
            disturbance: model.disturbance.clone(),
            map_frame: MapFrame::new(job.state(), job.plane().axes()),
            directional,
            sample_lo,
            sample_hi,
            job,
            consts,
            radius: grid.radius(),
            grid,
            l_b: consts.l_b(invariance),
            check_next: !(invariance && quad_inside),
            max_bisections: job.spec().certification.max_depth * job.n() as u32,
            affine: true,
            backward: true,
            shrink: true,
            shards: None,
            batch: match &job.spec().target.dynamics.simulator {
                Some(sim) if target.known().is_none() => sim.max_batch.clamp(1, SIMULATED_BATCH),
                _ => BATCH,
            },
            target,
        }
    }

    /// The same certifier for another family and disturbance (a scaled one
    /// of the robustness search): its point errors follow the family.
    pub fn for_family(
        job: &'a Job,
        consts: &'a Constants,
        target: Target<'a>,
        disturbance: Option<BoxN>,
    ) -> Certifier<'a> {
        Certifier {
            disturbance,
            ..Self::with_target(job, consts, target)
        }
    }

    /// `W`, when the target has one.
    pub fn disturbance(&self) -> Option<&BoxN> {
        self.disturbance.as_ref()
    }

    /// The same certifier with the affine form of [`crate::engine::verify::spread`]
    /// switched off, so that the benchmark can show what it gains.
    pub fn mean_value_only(self) -> Certifier<'a> {
        Certifier {
            affine: false,
            backward: false,
            ..self
        }
    }

    /// The same certifier bounding each box over the whole box, not over a
    /// box around its part in `S`, so that the benchmark can show what that gains.
    pub fn without_shrinking(self) -> Certifier<'a> {
        Certifier {
            shrink: false,
            ..self
        }
    }

    /// The same certifier without the backward form of
    /// [`crate::engine::verify::spread`] (the mean-value and the affine form
    /// only), so that the benchmark can show what it gains.
    pub fn without_backward(self) -> Certifier<'a> {
        Certifier {
            backward: false,
            ..self
        }
    }
}
