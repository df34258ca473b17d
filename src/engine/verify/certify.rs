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
//! takes, see [`split_dims`]), down to single cells, and bisects cells
//! geometrically up to `max_depth · n` more times, each time along the
//! dimension that contributes most. The mean-value bound holds for any
//! box, so accepting a whole block is as sound as accepting each of its
//! cells; it is just cheaper. Every leaf is either
//! accepted (its bound below η) or a failure, and the certified bound is the
//! largest leaf bound.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use rayon::prelude::*;

use crate::engine::model::Region;
use crate::engine::model::job::Job;
use crate::engine::model::spec::MethodSpec;
use crate::engine::model::system::Barrier;
use crate::engine::nn::crown::CrownWs;
use crate::engine::nn::mlp::{EncloseWs, Mlp};
use crate::engine::num::bound::Bound;
use crate::engine::num::grid::Grid;
use crate::engine::num::interval::Interval;
use crate::engine::num::interval::{mul_up, sum_up};
use crate::engine::num::sets::BoxN;
use crate::engine::verify::certificate::{Constant, Tightening, TighteningStop};
use crate::engine::verify::constants::Constants;
use crate::engine::verify::map::{MapFrame, MapRaster};
use crate::engine::verify::source_check::{PointErrors, barrier_lower_near, sublevel_inside};
use crate::engine::verify::spread::{BoxJacobians, Form, LinearBound, RowSpread};
use crate::engine::verify::target::Target;
use crate::engine::verify::tightening::{StallRule, tightening_effort};

/// The backward form is computed for a row only where the affine form's
/// relaxation error could move the box's bound by this fraction of `η`.
const BACKWARD_FLOOR: f64 = 0.01;
/// Boxes evaluated together in one batched enclosure.
const BATCH: usize = 64;
/// The same for a simulated target, where each batch is one simulator
/// round trip: the simulator's `max_batch`, up to this many boxes.
const SIMULATED_BATCH: usize = 4096;
/// Boxes tightening may evaluate for a simulated target.
const SIMULATED_TIGHTENING_BOXES: u64 = 65_536;
/// Blocks above cell level are accepted only with this fraction of η to
/// spare, so that the reported bound is not pressed against η by coarse boxes.
const BLOCK_ACCEPT: f64 = 0.5;
/// Cells and sub-cells that may still be refined are accepted with this
/// fraction of η; only at the refinement limit does anything below η pass.
const CELL_ACCEPT: f64 = 0.97;

/// How the grid is cut into top-level blocks of `side` cells per dimension.
pub(crate) struct TopBlocks {
    per_dim: Vec<u64>,
    side: u64,
    pub(crate) total: u64,
}

/// One box to evaluate: a block of cells (`depth = 0`) or a sub-cell.
#[derive(Debug, Clone)]
struct Task {
    lo_idx: Vec<u64>,
    hi_idx: Vec<u64>,
    /// Geometric sub-box below cell size, with its refinement depth.
    sub: Option<(BoxN, u32)>,
}

// Bisections below cell size one local pass may make (the cost model counts
// the leaves tightening keeps from a third of it).
use crate::engine::model::job::SPLIT_BUDGET;
/// The weight count of a 2×64 network on a 4-D state with 2 inputs.
const REFERENCE_WEIGHTS: u64 = 4 * 64 + 64 * 64 + 64 * 2;

/// One shard of a local pass: a range of top-level block numbers and the
/// bisections below cell size it may make.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    pub number: u64,
    pub blocks: std::ops::Range<u64>,
    pub budget: u64,
}

/// A full local pass to be certified in shards.
pub struct ShardedPass<'p> {
    pub khat: &'p Mlp,
    pub plan: &'p [Shard],
    /// Whether a shard stops at its first failed leaf (a training check).
    pub stop_at_failure: bool,
}

/// Certifies the shards of a pass, possibly handing some to other
/// processes. Called from the engine's threads.
pub trait ShardRunner: Sync {
    /// Every shard of `pass` with its result, running `local` for the shards
    /// this process takes; `None` leaves the whole pass to the caller. A
    /// result missing, doubled or not of the plan makes the pass incomplete
    /// (`verify::shard::merge_shards`), never certified.
    fn run(
        &self,
        pass: &ShardedPass,
        local: &(dyn Fn(&Shard) -> LocalResult + Sync),
    ) -> Option<Vec<(Shard, LocalResult)>>;
}

/// The shared state of one local pass.
struct Pass<'p> {
    /// Set at the first failure when the pass only needs a yes or no.
    stop: Option<&'p AtomicBool>,
    cancel: &'p AtomicBool,
    splits: &'p AtomicU64,
    budget: u64,
    /// Record the leaves in a [`MapRaster`] (full passes only).
    map: bool,
    /// What the finished parts of the pass found. Each part merges its
    /// result here when it is done; parts never nest (see
    /// [`Certifier::run_tasks`]), so the pass holds one result per core
    /// plus this one, whatever the number of cells or boxes.
    results: std::sync::Mutex<LocalResult>,
}

impl Pass<'_> {
    fn absorb(&self, part: LocalResult) {
        let mut all = self.results.lock().unwrap_or_else(|e| e.into_inner());
        *all = std::mem::take(&mut *all).merge(part);
    }

    fn result(self) -> LocalResult {
        self.results.into_inner().unwrap_or_else(|e| e.into_inner())
    }
}

/// The local bound of one box, and each dimension's part of the worst row
/// (where a split helps most).
#[derive(Debug, Clone)]
struct BoxEval {
    delta: f64,
    /// The box's bound on `B(f̂) − B(f)`, see [`Certifier::barrier_bound`].
    bound: Bound,
    /// Its two parts: the global form (`L_B·δ` or the directional one; they
    /// bound the rise on `R` by the first-crossing argument) and the
    /// gradient form (a bound of the rise at every point of the box).
    global: f64,
    gradient: f64,
    /// The same bound with the box's `δ` replaced by the centre's own
    /// (still over the box's next-state enclosure): what refinement around
    /// the centre can at best reach, used to stop refining hopeless boxes —
    /// a heuristic for effort, never for soundness.
    centre_bound: Bound,
    next_ok: bool,
    /// Per dimension, its half-width's term in the worst row's bound in the
    /// form that decides it (all zero where the box could not be enclosed).
    contribution: Vec<f64>,
    /// The dimension with the largest of them: a sub-cell box's bisection.
    split: usize,
    /// The form that bounded the worst row (for the pass's counts).
    form: Form,
}

/// The two bounds from `E` and the global constants (docs/design.md §1.4).
#[derive(Debug, Clone, Copy)]
pub struct GlobalBounds {
    pub paper: Bound,
    pub mismatch: Bound,
    /// The network's Lipschitz constant (product of induced ∞-norms) they use.
    pub l_khat: f64,
}

impl GlobalBounds {
    /// The bound a global method reports (`mismatch` for `local`, whose
    /// own bound comes from the local pass).
    pub fn of(&self, method: MethodSpec) -> Bound {
        if method == MethodSpec::Paper {
            self.paper
        } else {
            self.mismatch
        }
    }
}

/// The bounds of one box, as [`Certifier::box_bound`] reports them.
#[derive(Debug, Clone, Copy)]
pub struct BoxBounds {
    /// `‖d(x)‖ ≤ delta` on the box.
    pub delta: f64,
    /// `L_B·δ` or the directional form: bounds `|B(f̂) − B(f)|` on `R`.
    pub global: f64,
    /// Bounds the rise `B(f̂) − B(f)` at every point of the box.
    pub gradient: f64,
    /// The bound at the box's centre alone: where it reaches η the box is
    /// failed instead of bisected.
    pub centre: f64,
}

/// What the local pass found. It serialises (see `verify::shard::encode`)
/// so that a shard certified elsewhere merges here exactly.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct LocalResult {
    /// The largest barrier-side bound over the leaves: the `local` bound.
    pub max_bound: Bound,
    /// The leaf with the largest barrier-side bound.
    pub worst: Option<WorstBox>,
    pub failed: u64,
    /// Failed leaves whose next-state enclosure left `X`.
    pub next_failed: u64,
    /// Failed leaves whose centre, in `R`, alone reaches η (no refinement
    /// can help).
    pub failed_at_centre: u64,
    pub refined: u64,
    /// Cells of the ε grid that were bisected below cell size: with the
    /// boxes below cell size (`by_depth[1..]`), what the refinement of one
    /// cell costs (for a simulated target, one simulated state per box).
    #[serde(default)]
    pub cells_refined: u64,
    pub boxes: u64,
    pub aborted: bool,
    /// The split budget ran out, so some failures were not refined further.
    pub budget_exhausted: bool,
    /// Boxes evaluated per bisection depth below cell size (0: blocks and
    /// cells), and boxes whose worst row the affine form bounded: what the
    /// benchmark reports of where a pass spends its work (absent in shard
    /// results written before they were counted).
    #[serde(default)]
    pub by_depth: Vec<u64>,
    #[serde(default)]
    pub affine_decided: u64,
    /// Boxes whose worst row the backward form bounded.
    #[serde(default)]
    pub backward_decided: u64,
    /// Cells of the ε grid that the pass decided: counted once per block or
    /// cell that was accepted, failed, shown irrelevant or bisected below
    /// cell size (whose halves partition it by construction). A full pass
    /// that did not stop early must count every cell of the grid exactly
    /// once, or its blocks did not partition the grid (see
    /// [`Self::check_cover`]).
    #[serde(default)]
    pub cells_decided: u64,
    /// Set by [`Self::check_cover`] where the count is not the grid's:
    /// (decided, grid cells). Such a pass is never complete.
    #[serde(skip)]
    pub cover_mismatch: Option<(u64, u64)>,
    /// The accepted leaves with the largest bounds (see [`TOP_LEAVES`]).
    top: Vec<Leaf>,
    /// The accepted leaf with the largest bound not in `top`.
    rest_worst: Option<Leaf>,
    /// Where leaves were accepted and failed (full passes only).
    pub map: Option<MapRaster>,
}

/// The leaf with the largest bound a pass met, accepted or failed.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct WorstBox {
    pub b: BoxN,
    /// `‖d‖ ≤ delta` on the box.
    pub delta: f64,
    pub bound: Bound,
}

/// What the local pass does with an evaluated box (see [`decide`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Decision {
    /// A leaf: its bound is below its acceptance threshold.
    Accept,
    /// A block of cells that failed: split it into smaller blocks or cells.
    SplitBlock,
    /// A box at or below cell size that failed but may pass when bisected,
    /// if the split budget allows.
    Bisect,
    /// A failed leaf: no refinement can help, or none is allowed.
    Fail,
}

/// The facts about one evaluated box that decide what happens to it.
#[derive(Debug, Clone, Copy)]
struct BoxFacts {
    /// A block of more than one cell (not yet below cell size).
    is_block: bool,
    /// Bisections below cell size that made this box, and the most allowed.
    depth: u32,
    max_depth: u32,
    bound: Bound,
    /// The bound of the box's centre point alone: a lower bound of the bound
    /// of every box that contains it.
    centre_bound: Bound,
    /// The centre may lie in `R`. When it provably does not, a centre at η
    /// says nothing: the sub-box around it may drop out of `R`.
    centre_in_region: bool,
    next_ok: bool,
    eta: f64,
}

/// Accept a box only with headroom left where it can still be refined, so
/// that coarse boxes do not press the reported bound against η; split a
/// failing block always (that work is bounded by the cell count); bisect a
/// failing smaller box while its centre alone stays below η or lies outside `R`.
fn decide(f: BoxFacts) -> Decision {
    let can_bisect = f.depth < f.max_depth;
    let headroom = if f.is_block {
        BLOCK_ACCEPT
    } else if can_bisect {
        CELL_ACCEPT
    } else {
        1.0
    };
    if f.next_ok && f.bound.is_below(headroom * f.eta) {
        Decision::Accept
    } else if f.is_block {
        Decision::SplitBlock
    } else if can_bisect && (f.centre_bound.is_below(f.eta) || !f.centre_in_region) {
        Decision::Bisect
    } else {
        Decision::Fail
    }
}

/// An accepted leaf of the local pass, kept for tightening.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Leaf {
    pub bound: Bound,
    pub delta: f64,
    /// The dimension whose bisection helps this box most.
    split: usize,
    pub b: BoxN,
}

impl PartialEq for Leaf {
    fn eq(&self, o: &Self) -> bool {
        self.bound == o.bound
    }
}
impl Eq for Leaf {}
impl PartialOrd for Leaf {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Leaf {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.bound.cmp(&o.bound)
    }
}

// Accepted leaves kept per pass for tightening: the largest bounds, up to
// this many (twice as many between prunings); every other leaf's bound is
// at most that of `LocalResult::rest_worst`. The cost model counts them
// (`model::job::pass_bytes`).
use crate::engine::model::job::{KEPT_LEAVES as TOP_LEAVES, PART_LEAVES};

impl LocalResult {
    fn keep_leaf(&mut self, leaf: Leaf) {
        self.top.push(leaf);
        if self.top.len() >= 2 * TOP_LEAVES {
            self.prune_leaves();
        }
    }

    /// Keep the [`TOP_LEAVES`] largest, remembering the largest dropped.
    /// A finished pass prunes once more, so that which leaves it keeps does
    /// not depend on the order its parts merged in.
    pub(crate) fn prune_leaves(&mut self) {
        if self.top.len() <= TOP_LEAVES {
            return;
        }
        self.top
            .select_nth_unstable_by(TOP_LEAVES, |a, b| b.bound.cmp(&a.bound));
        for dropped in self.top.drain(TOP_LEAVES..) {
            if self
                .rest_worst
                .as_ref()
                .is_none_or(|w| dropped.bound > w.bound)
            {
                self.rest_worst = Some(dropped);
            }
        }
    }

    /// A full pass that ran to its end must have decided each of the
    /// grid's `cells` once; where it did not (a defect in how blocks are
    /// laid out or split, never a property of the controller), it is marked
    /// incomplete, so that it cannot certify.
    pub(crate) fn check_cover(&mut self, cells: u64) {
        if !self.aborted && self.cells_decided != cells {
            self.cover_mismatch = Some((self.cells_decided, cells));
            self.aborted = true;
        }
    }

    fn note_worst(&mut self, w: WorstBox) {
        if self.worst.as_ref().is_none_or(|old| w.bound > old.bound) {
            self.worst = Some(w);
        }
    }

    pub(crate) fn merge(mut self, o: LocalResult) -> LocalResult {
        self.max_bound = self.max_bound.max(o.max_bound);
        if let Some(w) = o.worst {
            self.note_worst(w);
        }
        self.failed += o.failed;
        self.next_failed += o.next_failed;
        self.failed_at_centre += o.failed_at_centre;
        self.refined += o.refined;
        self.cells_refined += o.cells_refined;
        self.boxes += o.boxes;
        self.aborted |= o.aborted;
        self.budget_exhausted |= o.budget_exhausted;
        if self.by_depth.len() < o.by_depth.len() {
            self.by_depth.resize(o.by_depth.len(), 0);
        }
        for (a, b) in self.by_depth.iter_mut().zip(&o.by_depth) {
            *a += b;
        }
        self.affine_decided += o.affine_decided;
        self.backward_decided += o.backward_decided;
        self.cells_decided += o.cells_decided;
        self.top.extend(o.top);
        self.top.extend(o.rest_worst);
        // As in `keep_leaf`: prune at twice the kept count, so that merging
        // many small parts costs amortised O(1) per leaf.
        if self.top.len() >= 2 * TOP_LEAVES {
            self.prune_leaves();
        }
        self.map = match (self.map, o.map) {
            (Some(mut a), Some(b)) => {
                a.merge(b);
                Some(a)
            }
            (a, b) => a.or(b),
        };
        self
    }
}

/// The result of the pass over relevant cell centres.
#[derive(Debug, Clone, Default)]
pub struct CentrePass {
    pub e: f64,
    pub relevant: u64,
    pub worst_cell: Option<u64>,
}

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
    /// `f̂` as compiled dynamics or through a simulator.
    pub target: Target<'a>,
    /// Boxes per batched evaluation.
    batch: usize,
    /// Bound rows of `d` by the affine form as well as by the mean-value
    /// form (the default); off only to measure what it gains.
    affine: bool,
    /// The same for the backward form (on by default, and only with `affine`).
    backward: bool,
    /// Runs the shards of a full local pass, possibly on other processes.
    pub(crate) shards: Option<&'a dyn ShardRunner>,
}

/// Box `b` of a batch as [`Certifier::evaluate`] enclosed it: centres and
/// radii (`n × batch`), the computed `k̂` at the centres (`m̂ × batch`) and
/// its rounding bound.
struct BoxAt<'s> {
    centres: &'s [f64],
    radii: &'s [f64],
    batch: usize,
    b: usize,
    khat_centres: &'s [f64],
    khat_rounding: f64,
}

struct Scratch {
    enc: EncloseWs,
    crown: CrownWs,
    a: Vec<f64>,
    z: Vec<f64>,
    centres: Vec<f64>,
    radii: Vec<f64>,
    khat: Vec<f64>,
    grad: Vec<f64>,
    u: Vec<f64>,
    f: Vec<f64>,
    fh: Vec<f64>,
    /// `f − f̂` at the points of the last [`Certifier::mismatch_at`], `batch × n`.
    signed: Vec<f64>,
    expr: crate::engine::expr::Scratch<f64>,
}

impl Scratch {
    fn new() -> Scratch {
        Scratch {
            enc: EncloseWs::default(),
            crown: CrownWs::default(),
            a: Vec::new(),
            z: Vec::new(),
            centres: Vec::new(),
            radii: Vec::new(),
            khat: Vec::new(),
            grad: Vec::new(),
            u: Vec::new(),
            f: Vec::new(),
            fh: Vec::new(),
            signed: Vec::new(),
            expr: Default::default(),
        }
    }
}

/// The signed enclosure `D_r = s_r ± (δ_r − |s_r|)` of `d` on a box from the
/// computed `s = f − f̂` at its centre and the box's row bounds `δ ≥ |s| + …`
/// (the subtraction is rounded up twice: exact when `δ ≤ 2|s|`, else within
/// an ulp).
fn signed_enclosure(s: &[f64], delta: &[f64]) -> Vec<Interval> {
    s.iter()
        .zip(delta)
        .map(|(s, d)| {
            let radius = (d - s.abs()).max(0.0).next_up().next_up();
            if radius.is_nan() {
                Interval::ENTIRE
            } else {
                Interval::new((s - radius).next_down(), (s + radius).next_up())
            }
        })
        .collect()
}

/// Whether a box whose lower bound of `B` is `lower` may meet `{B ≤ 0}`. A
/// NaN bound (B undefined somewhere) keeps the box: only a proof that
/// `B > 0` on all of it may drop it (`NaN <= 0.0` is false).
fn may_meet_sublevel(lower: f64) -> bool {
    lower.is_nan() || lower <= 0.0
}

/// Split a box in two halves along dimension `j`.
fn bisect_at(b: &BoxN, j: usize) -> (BoxN, BoxN) {
    let m = 0.5 * b.lo[j] + 0.5 * b.hi[j];
    let mut lo = b.clone();
    let mut hi = b.clone();
    lo.hi[j] = m;
    hi.lo[j] = m;
    (lo, hi)
}

/// The dimensions along which a failing block of cells `lo..=hi` is halved.
/// Candidates are those with more than one cell, best first: by decreasing
/// term of `contribution` (the worst row's part per half-width, so halving
/// a width removes about half its term), then by more cells (where no term
/// tells, as when the box could not be enclosed), then by index, so that the
/// choice is deterministic. It takes the fewest leading ones whose halving
/// the terms predict brings the bound (taken as proportional to the worst
/// row's `delta`) below `target`: one where the best alone may do, all where
/// none can — a block that must go down to cells then gets there without
/// evaluating the blocks in between. This only chooses work: every child is
/// evaluated on its own box.
fn split_dims(
    lo: &[u64],
    hi: &[u64],
    contribution: &[f64],
    (delta, bound): (f64, Bound),
    target: f64,
) -> Vec<usize> {
    let cells = |j: usize| hi[j] - lo[j] + 1;
    // A NaN term says nothing about where to split.
    let term = |j: usize| {
        contribution
            .get(j)
            .copied()
            .filter(|c| !c.is_nan())
            .unwrap_or(0.0)
    };
    let mut dims: Vec<usize> = (0..lo.len()).filter(|&j| cells(j) > 1).collect();
    dims.sort_by(|&a, &b| {
        term(b)
            .total_cmp(&term(a))
            .then(cells(b).cmp(&cells(a)))
            .then(a.cmp(&b))
    });
    let mut left = delta;
    for (k, &j) in dims.iter().enumerate() {
        left -= 0.5 * term(j);
        // An unbounded δ or bound predicts nothing (NaN): all dimensions.
        if bound.get() * (left / delta) < target {
            dims.truncate(k + 1);
            break;
        }
    }
    dims
}

/// The ε cells a task decides when it ends (accepted, failed, irrelevant or
/// bisected): all of a block's, none for a box below cell size (its cell
/// was counted when it was first bisected).
fn grid_cells(t: &Task) -> u64 {
    if t.sub.is_some() {
        return 0;
    }
    t.lo_idx
        .iter()
        .zip(&t.hi_idx)
        .map(|(lo, hi)| hi - lo + 1)
        .product()
}

/// Split a block of cells in two along each of `dims` (by cells, so that
/// blocks stay aligned with the grid): the children partition its cells.
fn split_block(t: &Task, dims: &[usize]) -> Vec<Task> {
    let mut out = vec![t.clone()];
    for &j in dims {
        let (lo, hi) = (t.lo_idx[j], t.hi_idx[j]);
        let mid = lo + (hi - lo + 1).div_ceil(2);
        out = out
            .into_iter()
            .flat_map(|c| {
                let (mut low, mut high) = (c.clone(), c);
                low.hi_idx[j] = mid - 1;
                high.lo_idx[j] = mid;
                [low, high]
            })
            .collect();
    }
    out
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
            point: PointErrors::new(job, consts),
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
            shards: None,
            batch: match &job.spec().target.dynamics.simulator {
                Some(sim) if target.known().is_none() => sim.max_batch.clamp(1, SIMULATED_BATCH),
                _ => BATCH,
            },
            target,
        }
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

    /// The same certifier without the backward form of
    /// [`crate::engine::verify::spread`] (the mean-value and the affine form
    /// only), so that the benchmark can show what it gains.
    pub fn without_backward(self) -> Certifier<'a> {
        Certifier {
            backward: false,
            ..self
        }
    }

    /// A bound on `B(f̂(x,k̂(x))) − B(f(x,k(x)))` over a box where
    /// `|d_i| ≤ delta[i]`: `L_B·max δ_i` (docs/design.md §1.2), and for invariance
    /// with `B = (x−c)ᵀP(x−c) − r` also the directional form
    /// `sup_{B(y)≤0} |∇B(y)·d| = 2·sqrt(r·dᵀPd) ≤ 2·sqrt(r·Σ|P_ij|δ_iδ_j)`
    /// (Cauchy–Schwarz in the `P` inner product; the first-crossing argument
    /// of §1.2 holds with it unchanged), whichever is smaller. The directional
    /// form wins where `d` is small in some coordinates, as when only the
    /// actuated rows of `f` change.
    pub fn barrier_bound(&self, delta: &[f64], next: &[Interval], d: &[Interval]) -> Bound {
        self.global_barrier_bound(delta)
            .min(self.gradient_bound(delta, next, d))
    }

    /// The mean-value form on the box's own next states: the segment from
    /// `f` to `f̂ = f − d` lies in `Y ± δ` for `Y` an enclosure of
    /// `f(x, k(x))` over the box, so `B(f̂) − B(f) = −∇B(ξ)·d ≤
    /// sup(−[∇B](Y ± δ)·D)` with `D ∋ d` the signed enclosure of `d` on the
    /// box. It needs no first-crossing argument (any condition form), bounds
    /// only the rise that matters (not its absolute value) and, on small
    /// boxes, tends to the actual `−∇B(f)·d` instead of a supremum over `S`:
    /// this is what lets refinement bring the reported bound near the truth.
    fn gradient_bound(&self, delta: &[f64], next: &[Interval], d: &[Interval]) -> Bound {
        let widened: Vec<Interval> = next
            .iter()
            .zip(delta)
            .map(|(y, d)| Interval::new((y.lo() - d).next_down(), (y.hi() + d).next_up()))
            .collect();
        let mut grad = vec![Interval::ZERO; delta.len()];
        let ok = self.job.model().barrier.enclose_gradient(
            &widened,
            &mut grad,
            &mut EncloseWs::default(),
        );
        if ok.is_err() {
            return Bound::INFINITY;
        }
        let rise = grad
            .iter()
            .zip(d)
            .fold(Interval::ZERO, |s, (g, d)| s - *g * *d);
        Bound::new(rise.hi()).max(Bound::ZERO)
    }

    /// `L_B·max δ_i`, or the directional form; see [`Certifier::barrier_bound`].
    fn global_barrier_bound(&self, delta: &[f64]) -> Bound {
        let inf = Bound::new(mul_up(
            self.l_b.value.get(),
            Bound::sup(delta.iter().copied()).get(),
        ));
        let Some((abs_p, r)) = &self.directional else {
            return inf;
        };
        if !inf.is_finite() {
            return inf;
        }
        let n = delta.len();
        let mut q = 0.0;
        for i in 0..n {
            for j in 0..n {
                q += abs_p[i * n + j] * delta[i] * delta[j];
            }
        }
        // Non-negative terms: two roundings per product and the sum's are
        // within a relative (n² + 2)·u; a relative (n² + 2)·EPSILON covers them.
        let q = mul_up(q, 1.0 + (n * n + 2) as f64 * f64::EPSILON);
        let directional = 2.0 * mul_up(*r, q).sqrt().next_up();
        inf.min(Bound::new(directional))
    }

    /// How [`Certifier::barrier_bound`] bounds a box, for the certificate.
    pub fn bound_form(&self) -> &'static str {
        if self.directional.is_some() {
            "per box min(L_B·max_i δ_i, 2·sqrt(r·Σ_ij |P_ij|·δ_i·δ_j), Σ_i |[∇B](Y ± δ)_i|·δ_i), δ_i the box's bound on |d_i|, Y an enclosure of f(x, k(x)) over the box"
        } else {
            "per box min(L_B·max_i δ_i, Σ_i |[∇B](Y ± δ)_i|·δ_i), δ_i the box's bound on |d_i|, Y an enclosure of f(x, k(x)) over the box"
        }
    }

    pub fn checks_next_states(&self) -> bool {
        self.check_next
    }

    pub fn next_states_method(&self) -> &'static str {
        if self.check_next {
            "per box: the interval enclosure of f̂(x, k̂(x)) lies inside X"
        } else {
            "implied: B(f̂) <= -eta + bound < 0, and the ellipsoid {B <= 0} lies inside X"
        }
    }

    /// Whether a box `c ± r` may meet the region `R`.
    fn relevant(&self, c: &[f64], r: &[f64], grad: &mut Vec<f64>) -> bool {
        if self.job.model().condition.region == Region::StateSet {
            return true;
        }
        grad.resize(c.len(), 0.0);
        may_meet_sublevel(barrier_lower_near(
            &self.job.model().barrier,
            grad,
            c,
            r,
            self.consts.l_b_hull.value.get(),
            self.point.barrier,
        ))
    }

    /// Bounds on `|d_i(x)|` at points `xs` (`n × batch`), into `out` as
    /// `batch × n`: the computed `|f_i − f̂_i|` plus the rounding bounds of
    /// both point values ([`PointErrors`]), and twice `L_û` times that of
    /// `k̂` — once because the computed `k̂(x)` is not the exact one the
    /// mean-value bound is about, once because the served controller is the
    /// computed one.
    fn mismatch_at(&self, khat: &Mlp, xs: &[f64], batch: usize, s: &mut Scratch, out: &mut [f64]) {
        if batch == 0 {
            return;
        }
        let (n, m, mh) = (self.job.n(), self.job.m_source(), self.job.m_target());
        let model = self.job.model();
        s.khat.resize(mh * batch, 0.0);
        khat.eval_batch(xs, batch, &mut s.a, &mut s.z, &mut s.khat);
        // k(x), then f and f̂ evaluated column-wise over the whole batch.
        s.u.resize(m * batch, 0.0);
        let mut x = vec![0.0; n];
        let mut u = vec![0.0; m];
        for b in 0..batch {
            for j in 0..n {
                x[j] = xs[j * batch + b];
            }
            model.controller.eval(&x, &mut u);
            for j in 0..m {
                s.u[j * batch + b] = u[j];
            }
        }
        s.f.resize(n * batch, 0.0);
        s.fh.resize(n * batch, 0.0);
        let x_rows = xs[..n * batch].chunks_exact(batch);
        let xu: Vec<&[f64]> = x_rows.clone().chain(s.u.chunks_exact(batch)).collect();
        let x_cols: Vec<&[f64]> = x_rows.collect();
        let v_cols: Vec<&[f64]> = s.khat.chunks_exact(batch).collect();
        let mut f: Vec<&mut [f64]> = s.f.chunks_exact_mut(batch).collect();
        model.source.eval_batch(&xu, &mut f, &mut s.expr);
        let mut fh: Vec<&mut [f64]> = s.fh.chunks_exact_mut(batch).collect();
        self.target
            .eval_columns(&x_cols, &v_cols, &mut fh, &mut s.expr);
        let khat_err = self
            .point
            .khat(khat, self.job.state(), self.consts.l_uh.value.get());
        let row_err: Vec<f64> = (0..n)
            .map(|i| sum_up(&[self.point.source[i], self.point.target[i], khat_err]))
            .collect();
        // |f − f̂| computed is within a relative u of the exact difference of
        // the two computed values; the sum with the error bound rounds once.
        let widen = 1.0 + 2.0 * f64::EPSILON;
        s.signed.resize(n * batch, 0.0);
        for b in 0..batch {
            for i in 0..n {
                let (f, fh) = (s.f[i * batch + b], s.fh[i * batch + b]);
                s.signed[b * n + i] = f - fh;
                let v = ((f - fh).abs() + row_err[i]) * widen;
                out[b * n + i] = if v.is_nan() { f64::INFINITY } else { v };
            }
        }
    }

    /// `‖d(x)‖` at points `xs` (`n × batch`), widened for rounding.
    fn mismatch_norm_at(
        &self,
        khat: &Mlp,
        xs: &[f64],
        batch: usize,
        s: &mut Scratch,
        out: &mut [f64],
    ) {
        let n = self.job.n();
        let mut rows = vec![0.0; n * batch];
        self.mismatch_at(khat, xs, batch, s, &mut rows);
        for (o, r) in out.iter_mut().zip(rows.chunks_exact(n)) {
            *o = Bound::sup(r.iter().copied()).get();
        }
    }

    /// `E`: the largest `‖d‖` over relevant ε-cell centres, and their count.
    pub fn centre_pass(&self, khat: &Mlp, cancel: &AtomicBool) -> CentrePass {
        let n = self.job.n();
        let parts = self.grid.par_chunks(|range| {
            let mut s = Scratch::new();
            let mut cells = Vec::new();
            let mut res = CentrePass::default();
            if cancel.load(Ordering::Relaxed) {
                return res;
            }
            s.centres.clear();
            let mut g = std::mem::take(&mut s.grad);
            // A simulated target's centres are computed as the local pass
            // computes a cell's (the midpoint of its box), so that the
            // simulator's answers serve both (verify::target's reuse).
            let simulated = self.target.known().is_none();
            self.grid.for_each_center(range, |cell, c| {
                if self.relevant(c, &self.radius, &mut g) {
                    cells.push(cell);
                    if simulated {
                        let b = self.grid.cell(cell);
                        s.centres
                            .extend((0..n).map(|j| 0.5 * b.lo[j] + 0.5 * b.hi[j]));
                    } else {
                        s.centres.extend_from_slice(c);
                    }
                }
            });
            s.grad = g;
            let batch = cells.len();
            if batch == 0 {
                return res;
            }
            // centres were pushed point by point; transpose to n × batch.
            let mut xs = vec![0.0; n * batch];
            for b in 0..batch {
                for j in 0..n {
                    xs[j * batch + b] = s.centres[b * n + j];
                }
            }
            let mut d = vec![0.0; batch];
            self.mismatch_norm_at(khat, &xs, batch, &mut s, &mut d);
            res.relevant = batch as u64;
            for (b, v) in d.iter().enumerate() {
                if *v > res.e {
                    res.e = *v;
                    res.worst_cell = Some(cells[b]);
                }
            }
            res
        });
        parts.into_iter().fold(CentrePass::default(), |mut a, p| {
            a.relevant += p.relevant;
            if p.e > a.e {
                a.e = p.e;
                a.worst_cell = p.worst_cell;
            }
            a
        })
    }

    /// The mean-value bound `δ` of a batch of boxes (and whether their next
    /// states are enclosed in `X`, when that must be checked).
    fn evaluate(&self, khat: &Mlp, boxes: &[BoxN], s: &mut Scratch) -> Vec<BoxEval> {
        let (n, m, mh) = (self.job.n(), self.job.m_source(), self.job.m_target());
        let model = self.job.model();
        let batch = boxes.len();
        s.centres.resize(n * batch, 0.0);
        s.radii.resize(n * batch, 0.0);
        for (b, bx) in boxes.iter().enumerate() {
            for j in 0..n {
                let c = 0.5 * bx.lo[j] + 0.5 * bx.hi[j];
                s.centres[j * batch + b] = c;
                s.radii[j * batch + b] = (bx.hi[j] - c).max(c - bx.lo[j]).next_up();
            }
        }
        let centres = std::mem::take(&mut s.centres);
        let mut d_centre = vec![0.0; n * batch];
        self.mismatch_at(khat, &centres, batch, s, &mut d_centre);
        let signed = std::mem::take(&mut s.signed);
        let radii = std::mem::take(&mut s.radii);
        khat.enclose_batch(&centres, &radii, batch, &mut s.enc);
        // k̂ at the centres as computed (by mismatch_at) and its rounding bound.
        let khat_centres = std::mem::take(&mut s.khat);
        let khat_rounding = khat.rounding_bound(&self.job.state().intervals());

        let mut out = Vec::with_capacity(batch);
        let mut k_iv = vec![Interval::ZERO; m];
        let mut jk = vec![Interval::ZERO; m * n];
        let mut xu = vec![Interval::ZERO; n + m];
        let mut xv = vec![Interval::ZERO; n + mh];
        let mut fo = vec![Interval::ZERO; n];
        let mut fho = vec![Interval::ZERO; n];
        let mut jf = vec![Interval::ZERO; n * (n + m)];
        let mut jfh = vec![Interval::ZERO; n * (n + mh)];
        let mut ctl_ws = EncloseWs::default();
        // Per dimension: this row's `|J_d|_rj h_j/2`, and that of the worst row.
        let mut contribution = vec![0.0; n];
        let mut worst_row = vec![0.0; n];
        let mut rows = vec![0.0; n];
        for (b, bx) in boxes.iter().enumerate() {
            let iv = bx.intervals();
            let ok = model
                .controller
                .enclose_jacobian(&iv, &mut k_iv, &mut jk, &mut ctl_ws)
                .is_ok();
            xu[..n].copy_from_slice(&iv);
            xu[n..].copy_from_slice(&k_iv);
            xv[..n].copy_from_slice(&iv);
            for v in 0..mh {
                xv[n + v] = Interval::new(s.enc.out_lo[v * batch + b], s.enc.out_hi[v * batch + b]);
            }
            let known = self.target.known();
            let ok = ok
                && model.source.enclose_jacobian(&xu, &mut fo, &mut jf).is_ok()
                && known.is_none_or(|t| t.enclose_jacobian(&xv, &mut fho, &mut jfh).is_ok());
            if !ok {
                out.push(BoxEval {
                    delta: f64::INFINITY,
                    bound: Bound::INFINITY,
                    global: f64::INFINITY,
                    gradient: f64::INFINITY,
                    centre_bound: Bound::ZERO,
                    next_ok: false,
                    contribution: vec![0.0; n],
                    split: 0,
                    form: Form::MeanValue,
                });
                continue;
            }
            let mut delta: f64 = 0.0;
            worst_row.fill(0.0);
            let radius: Vec<f64> = (0..n).map(|j| radii[j * batch + b]).collect();
            // A simulated f̂ has no Jacobian: its change over the box is
            // bounded by the declared constants instead (docs/design.md §6).
            let simulated = match known {
                Some(_) => None,
                None => Some(self.simulated_spread(&s.enc, b, batch, &radii)),
            };
            let km = b * mh * n..(b + 1) * mh * n;
            let rho: Vec<f64> = (0..mh)
                .map(|v| {
                    let form = b * mh + v;
                    let off = s.enc.out_cst[form] - khat_centres[v * batch + b];
                    if self.affine {
                        sum_up(&[off.abs(), khat_rounding, s.enc.out_err[form]])
                    } else {
                        f64::INFINITY
                    }
                })
                .collect();
            let at = BoxAt {
                centres: &centres,
                radii: &radii,
                batch,
                b,
                khat_centres: &khat_centres,
                khat_rounding,
            };
            let lines = self.backward_lines(khat, &at, &jfh, &rho, &s.enc, &mut s.crown);
            let jac = BoxJacobians {
                jf: &jf,
                jk: &jk,
                jfh: &jfh,
                khat_mid: &s.enc.jac_mid[km.clone()],
                khat_rad: &s.enc.jac_rad[km.clone()],
                khat_coef: &s.enc.out_coef[km],
                khat_rho: &rho,
                radius: &radius,
                relax_share: &s.enc.relax_share[b * n..(b + 1) * n],
                crown: &lines,
            };
            let mut form = Form::MeanValue;
            for r in 0..n {
                // |d_r(x)| ≤ |d_r(x_c)| + (a bound of |d_r(x) − d_r(x_c)|).
                let spread = match &simulated {
                    Some((spread, per_dim)) => {
                        let row = jac.source_row(r, &mut contribution);
                        for (c, p) in contribution.iter_mut().zip(per_dim) {
                            *c += p;
                        }
                        RowSpread {
                            spread: sum_up(&[row, *spread]),
                            form: Form::MeanValue,
                        }
                    }
                    None => jac.row_spread(r, &mut contribution),
                };
                rows[r] = sum_up(&[d_centre[b * n + r], spread.spread]);
                if rows[r] > delta {
                    delta = rows[r];
                    form = spread.form;
                    worst_row.copy_from_slice(&contribution);
                }
            }
            if let Some((spread, _)) = &simulated {
                for (j, y) in fho.iter_mut().enumerate() {
                    let c = s.fh[j * batch + b];
                    *y = Interval::new((c - spread).next_down(), (c + spread).next_up());
                }
            }
            let next_ok = !self.check_next
                || (0..n).all(|j| {
                    fho[j].lo() >= self.job.state().lo[j] && fho[j].hi() <= self.job.state().hi[j]
                });
            let split = (0..n)
                .max_by(|a, b| worst_row[*a].total_cmp(&worst_row[*b]))
                .unwrap_or(0);
            if rows.iter().any(|v| v.is_nan()) {
                delta = f64::INFINITY;
            }
            let centre = &d_centre[b * n..(b + 1) * n];
            let signed = &signed[b * n..(b + 1) * n];
            let global = self.global_barrier_bound(&rows);
            let gradient = self.gradient_bound(&rows, &fo, &signed_enclosure(signed, &rows));
            out.push(BoxEval {
                delta,
                bound: global.min(gradient),
                global: global.get(),
                gradient: gradient.get(),
                centre_bound: self.barrier_bound(
                    centre,
                    &self.centre_next(&s.f, b, batch),
                    &signed_enclosure(signed, centre),
                ),
                next_ok,
                contribution: worst_row.clone(),
                split,
                form,
            });
        }
        s.centres = centres;
        s.radii = radii;
        s.signed = signed;
        s.khat = khat_centres;
        out
    }

    /// The next state `f(c, k(c))` of box `b`'s centre alone, as computed
    /// (`f`, `n × batch`) widened by its rounding bound: the bound at the
    /// centre that no box containing it can beat, so that only it may stop
    /// bisection (with the box's own next states it is as loose as the box).
    fn centre_next(&self, f: &[f64], b: usize, batch: usize) -> Vec<Interval> {
        (0..self.job.n())
            .map(|j| {
                let (y, e) = (f[j * batch + b], self.point.source[j]);
                Interval::new((y - e).next_down(), (y + e).next_up())
            })
            .collect()
    }

    /// The network's backward lines (docs/design.md §1.4, "backward form")
    /// for the rows of `f̂` whose `∂f̂_r/∂v` is a non-zero point `w` over
    /// the box (`jfh`, `n × (n + m̂)`), each with an enclosure of `w·k̂(c)`
    /// for the exact network: the computed `k̂(c)` within its rounding bound.
    /// Only for rows where the affine form's relaxation term `Σ_v |w_v|·ρ_v`
    /// could move the barrier-side bound by [`BACKWARD_FLOOR`] of `η`
    /// (through `L_B`): elsewhere the backward pass would cost as much as
    /// the forward one for nothing (a choice of effort, never of soundness).
    fn backward_lines<'w>(
        &self,
        khat: &Mlp,
        at: &BoxAt,
        jfh: &[Interval],
        rho: &[f64],
        enc: &EncloseWs,
        ws: &'w mut CrownWs,
    ) -> Vec<Option<LinearBound<'w>>> {
        let (n, mh) = (self.job.n(), self.job.m_target());
        let mut lines = vec![None; n];
        if !(self.affine && self.backward) {
            return lines;
        }
        let floor = BACKWARD_FLOOR * self.job.spec().barrier.eta / self.l_b.value.get();
        let (mut dirs, mut rows) = (Vec::new(), Vec::new());
        for r in 0..n {
            let w = &jfh[r * (n + mh) + n..(r + 1) * (n + mh)];
            let relaxation: f64 = w.iter().zip(rho).map(|(w, p)| w.mag() * p).sum();
            // A NaN either way computes the lines.
            let matters = relaxation.partial_cmp(&floor) != Some(std::cmp::Ordering::Less);
            if matters && w.iter().all(|v| v.lo() == v.hi()) && w.iter().any(|v| v.lo() != 0.0) {
                dirs.extend(w.iter().map(|v| v.lo()));
                rows.push(r);
            }
        }
        if rows.is_empty() {
            return lines;
        }
        khat.crown(enc, at.centres, at.radii, at.batch, at.b, &dirs, ws);
        let ws = &*ws;
        for (i, r) in rows.into_iter().enumerate() {
            let centre = (0..mh).fold(Interval::ZERO, |s, v| {
                let k = at.khat_centres[v * at.batch + at.b];
                let k = Interval::new(
                    (k - at.khat_rounding).next_down(),
                    (k + at.khat_rounding).next_up(),
                );
                s + k * dirs[i * mh + v]
            });
            lines[r] = Some(LinearBound {
                lower_coef: &ws.lower_coef[i * n..(i + 1) * n],
                lower_cst: ws.lower_cst[i],
                upper_coef: &ws.upper_coef[i * n..(i + 1) * n],
                upper_cst: ws.upper_cst[i],
                centre,
            });
        }
        lines
    }

    /// For a simulated target, how far `f̂(x, k̂(x))` may be from its value at
    /// the box's centre: `L_x̂·max_j r_j + L_û·max_v Σ_j |[J_k̂]_vj|·r_j`, with
    /// `[J_k̂]` the network's Jacobian enclosure on the box (its own
    /// `L_k̂,cell`, not the global one), rounded up. Also each dimension's
    /// share (`L_x̂·r_j + L_û·max_v |[J_k̂]_vj|·r_j`), to choose a bisection.
    fn simulated_spread(
        &self,
        enc: &EncloseWs,
        b: usize,
        batch: usize,
        radii: &[f64],
    ) -> (f64, Vec<f64>) {
        let (n, mh) = (self.job.n(), self.job.m_target());
        let (l_x, l_u) = (self.consts.l_xh.value.get(), self.consts.l_uh.value.get());
        let r = |j: usize| radii[j * batch + b];
        let jac_mag = |v: usize, j: usize| {
            let k = (b * mh + v) * n + j;
            (enc.jac_mid[k].abs() + enc.jac_rad[k]).next_up()
        };
        let k_spread = Bound::sup((0..mh).map(|v| {
            let terms: Vec<f64> = (0..n).map(|j| mul_up(jac_mag(v, j), r(j))).collect();
            sum_up(&terms)
        }));
        let spread = sum_up(&[
            mul_up(l_x, Bound::sup((0..n).map(r)).get()),
            mul_up(l_u, k_spread.get()),
        ]);
        let shares: Vec<f64> = (0..n)
            .map(|j| l_x * r(j) + l_u * Bound::sup((0..mh).map(|v| jac_mag(v, j))).get() * r(j))
            .collect();
        (spread, shares)
    }

    /// The local bounds of one box: `δ` with `‖d(x)‖ ≤ δ` for every `x` in
    /// it, and its bound on `B(f̂) − B(f)`.
    pub fn box_bound(&self, khat: &Mlp, b: &BoxN) -> BoxBounds {
        let ev = &self.evaluate(khat, std::slice::from_ref(b), &mut Scratch::new())[0];
        BoxBounds {
            delta: ev.delta,
            global: ev.global,
            gradient: ev.gradient,
            centre: ev.centre_bound.get(),
        }
    }

    fn task_box(&self, t: &Task) -> BoxN {
        match &t.sub {
            Some((b, _)) => b.clone(),
            None => self.grid.block(&t.lo_idx, &t.hi_idx),
        }
    }

    /// Run the local bound depth-first from the given tasks and merge what
    /// it finds into `pass.results`. With `stop`, any failure aborts the
    /// whole pass early (used during training). Work handed to other cores
    /// is spawned into `scope`, not joined: a joined half would wait in this
    /// frame, and in a deeply refined region the frames (each with its
    /// result and scratch) nested until the stack overflowed.
    fn run_tasks<'s>(
        &'s self,
        khat: &'s Mlp,
        tasks: Vec<Task>,
        pass: &'s Pass,
        scope: &rayon::Scope<'s>,
    ) {
        let (stop, cancel) = (pass.stop, pass.cancel);
        let mut res = LocalResult::default();
        let mut s = Scratch::new();
        let mut stack = tasks;
        let eta = self.job.spec().barrier.eta;
        let mut grad = Vec::new();
        while !stack.is_empty() {
            if cancel.load(Ordering::Relaxed)
                || stop.is_some_and(|s| s.load(Ordering::Relaxed))
                || self.target.failed()
            {
                res.aborted = true;
                break;
            }
            // A deeply refined cell must not pin one core: hand half of a
            // large stack to rayon, which runs it on this core after this part
            // unless an idle core takes it first.
            if stack.len() >= 4 * self.batch {
                let half = stack.split_off(stack.len() / 2);
                scope.spawn(move |scope| self.run_tasks(khat, half, pass, scope));
            }
            let take = stack.len().min(self.batch);
            let batch: Vec<Task> = stack.split_off(stack.len() - take);
            let mut boxes = Vec::with_capacity(take);
            let mut kept = Vec::with_capacity(take);
            for t in batch {
                let b = self.task_box(&t);
                let c = b.center();
                let r = b.radius_about(&c);
                if self.relevant(&c, &r, &mut grad) {
                    boxes.push(b);
                    kept.push(t);
                } else {
                    res.cells_decided += grid_cells(&t);
                }
            }
            if boxes.is_empty() {
                continue;
            }
            res.boxes += boxes.len() as u64;
            let evals = self.evaluate(khat, &boxes, &mut s);
            for ((t, b), ev) in kept.into_iter().zip(boxes).zip(evals) {
                let depth = t.sub.as_ref().map(|(_, d)| *d).unwrap_or(0);
                if res.by_depth.len() <= depth as usize {
                    res.by_depth.resize(depth as usize + 1, 0);
                }
                res.by_depth[depth as usize] += 1;
                res.affine_decided += u64::from(ev.form == Form::Affine);
                res.backward_decided += u64::from(ev.form == Form::Backward);
                let facts = BoxFacts {
                    is_block: t.sub.is_none() && t.lo_idx != t.hi_idx,
                    depth,
                    max_depth: self.max_bisections,
                    bound: ev.bound,
                    centre_bound: ev.centre_bound,
                    centre_in_region: ev.centre_bound.is_below(eta)
                        || self.relevant(&b.center(), &vec![0.0; b.dim()], &mut grad),
                    next_ok: ev.next_ok,
                    eta,
                };
                let mut decision = decide(facts);
                // Bisections below cell size draw on the budget; past it a
                // failing box is a failed leaf as it is: its δ still bounds
                // ‖d‖ on it, so the bound stays sound.
                if decision == Decision::Bisect
                    && pass.splits.fetch_add(1, Ordering::Relaxed) >= pass.budget
                {
                    res.budget_exhausted = true;
                    decision = Decision::Fail;
                }
                let (delta, bound) = (ev.delta, ev.bound);
                if decision != Decision::SplitBlock {
                    res.cells_decided += grid_cells(&t);
                }
                match decision {
                    Decision::Accept => {
                        if pass.map {
                            self.map_of(&mut res)
                                .accept(&self.map_frame, &b, bound.get() / eta);
                        }
                        res.note_worst(WorstBox {
                            b: b.clone(),
                            delta,
                            bound,
                        });
                        res.max_bound = res.max_bound.max(bound);
                        res.keep_leaf(Leaf {
                            bound,
                            delta,
                            split: ev.split,
                            b,
                        });
                        if res.top.len() >= PART_LEAVES {
                            pass.absorb(std::mem::take(&mut res));
                        }
                        continue;
                    }
                    Decision::SplitBlock => {
                        let dims = split_dims(
                            &t.lo_idx,
                            &t.hi_idx,
                            &ev.contribution,
                            (ev.delta, ev.bound),
                            BLOCK_ACCEPT * eta,
                        );
                        stack.extend(split_block(&t, &dims));
                        continue;
                    }
                    Decision::Bisect => {
                        res.refined += 1;
                        res.cells_refined += u64::from(depth == 0);
                        let (lo, hi) = bisect_at(&b, ev.split);
                        stack.extend([lo, hi].map(|c| Task {
                            lo_idx: t.lo_idx.clone(),
                            hi_idx: t.hi_idx.clone(),
                            sub: Some((c, depth + 1)),
                        }));
                        continue;
                    }
                    Decision::Fail => {}
                }
                if pass.map {
                    self.map_of(&mut res)
                        .fail(&self.map_frame, &b, bound.get(), eta);
                }
                res.failed += 1;
                res.next_failed += u64::from(!ev.next_ok);
                res.failed_at_centre +=
                    u64::from(!ev.centre_bound.is_below(eta) && facts.centre_in_region);
                res.max_bound = res.max_bound.max(bound);
                res.note_worst(WorstBox { b, delta, bound });
                if let Some(stop) = stop {
                    stop.store(true, Ordering::Relaxed);
                }
            }
        }
        pass.absorb(res);
    }

    fn map_of<'r>(&self, res: &'r mut LocalResult) -> &'r mut MapRaster {
        res.map
            .get_or_insert_with(|| MapRaster::new(&self.map_frame))
    }

    /// The top-level blocks: aligned blocks of up to `2^k` cells per
    /// dimension, with `k` chosen so that there are enough blocks to keep the
    /// cores busy. They are numbered, never listed: [`Self::top_block`]
    /// builds one from its number.
    pub(crate) fn top_block_layout(&self) -> TopBlocks {
        let min_count = *self.grid.counts.iter().min().unwrap_or(&1);
        let mut k = 0u32;
        // A simulated target starts at cells: the centre pass has simulated
        // every relevant cell centre already (verify::target reuses those
        // answers), while a block's centre would be one more state each.
        let simulated = self.target.known().is_none();
        while !simulated && k < 5 && (min_count >> (k + 1)) >= 8 {
            k += 1;
        }
        let side = 1u64 << k;
        let per_dim: Vec<u64> = self.grid.counts.iter().map(|c| c.div_ceil(side)).collect();
        TopBlocks {
            total: per_dim.iter().product(),
            side,
            per_dim,
        }
    }

    fn top_block(&self, layout: &TopBlocks, mut number: u64) -> Task {
        let n = self.job.n();
        let (mut lo, mut hi) = (vec![0u64; n], vec![0u64; n]);
        for j in 0..n {
            let i = number % layout.per_dim[j];
            number /= layout.per_dim[j];
            lo[j] = i * layout.side;
            hi[j] = ((i + 1) * layout.side).min(self.grid.counts[j]) - 1;
        }
        Task {
            lo_idx: lo,
            hi_idx: hi,
            sub: None,
        }
    }

    /// After the verdict, bisect the worst accepted leaves to bring the
    /// reported bound down to what the network really does: acceptance
    /// stops refining a box as soon as it is below its threshold (half of η
    /// for blocks, 97 % for cells), so without this the reported bound sits
    /// at those thresholds, not at the truth. A child's bound is the smaller
    /// of its own and its parent's (both hold on it), so the maximum never
    /// rises; the leaves still partition the region, so the result is as
    /// sound as the pass. Stops when the reported maximum stopped falling
    /// ([`StallRule`]: by less than 1 % over the second half of the effort,
    /// after a fixed minimum), at the budget (a few times the pass's own
    /// boxes, [`tightening_effort`]), or when the unkept leaves decide.
    pub fn tighten(&self, khat: &Mlp, res: &mut LocalResult, cancel: &AtomicBool) -> Tightening {
        let started = std::time::Instant::now();
        let mut heap: std::collections::BinaryHeap<Leaf> = std::mem::take(&mut res.top).into();
        let floor = res.rest_worst.as_ref().map_or(Bound::ZERO, |l| l.bound);
        // Through a simulator every box is a simulated state: tightening
        // (which only sharpens the reported bound, never the verdict) gets a
        // fixed share there instead of a third of the split budget.
        let budget = match self.target.known() {
            Some(_) => Self::split_budget(khat) / 3,
            None => SIMULATED_TIGHTENING_BOXES,
        }
        .min(tightening_effort(res.boxes));
        let mut t = Tightening {
            before: res.max_bound.get(),
            ..Tightening::default()
        };
        let (mut s1, mut s2) = (Scratch::new(), Scratch::new());
        let mut stall = StallRule::new(t.before);
        let mut grad = Vec::new();
        t.stopped = loop {
            if cancel.load(Ordering::Relaxed) {
                break TighteningStop::Cancelled;
            }
            if t.boxes >= budget {
                break TighteningStop::Budget;
            }
            if heap.peek().is_none_or(|l| l.bound <= floor) {
                break TighteningStop::UnkeptLeaves;
            }
            // One batch of children per core.
            let mut parents = Vec::with_capacity(BATCH);
            while parents.len() < self.batch && heap.peek().is_some_and(|l| l.bound > floor) {
                parents.extend(heap.pop());
            }
            // A child that cannot meet R needs no bound, as in the pass;
            // keeping it would pin the maximum to states outside R.
            let (owners, children): (Vec<usize>, Vec<BoxN>) = parents
                .iter()
                .enumerate()
                .flat_map(|(i, p)| {
                    let (lo, hi) = bisect_at(&p.b, p.split);
                    [(i, lo), (i, hi)]
                })
                .filter(|(_, b)| self.box_relevant(b, &mut grad))
                .unzip();
            let (first, second) = children.split_at(children.len().div_ceil(2));
            let (mut evals, rest) = rayon::join(
                || self.evaluate(khat, first, &mut s1),
                || self.evaluate(khat, second, &mut s2),
            );
            evals.extend(rest);
            t.boxes += children.len() as u64;
            t.bisections += parents.len() as u64;
            for ((owner, child), ev) in owners.into_iter().zip(children).zip(evals) {
                let parent = &parents[owner];
                let bound = ev.bound.min(parent.bound);
                heap.push(Leaf {
                    bound,
                    delta: ev.delta.min(parent.delta),
                    split: ev.split,
                    b: child,
                });
            }
            let top = heap.peek().map_or(floor, |l| l.bound.max(floor));
            if stall.stalled(t.boxes, top.get()) {
                break TighteningStop::StoppedFalling;
            }
        };
        let worst = match (heap.peek(), &res.rest_worst) {
            (Some(top), Some(rest)) if rest.bound > top.bound => rest,
            (Some(top), _) => top,
            (None, Some(rest)) => rest,
            (None, None) => return t,
        };
        res.max_bound = worst.bound;
        res.worst = Some(WorstBox {
            b: worst.b.clone(),
            delta: worst.delta,
            bound: worst.bound,
        });
        res.top = heap.into_vec();
        t.after = res.max_bound.get();
        t.seconds = started.elapsed().as_secs_f64();
        t
    }

    /// Whether the box `b` may meet `R` (the pass's test on sub-boxes).
    fn box_relevant(&self, b: &BoxN, grad: &mut Vec<f64>) -> bool {
        let c = b.center();
        self.relevant(&c, &b.radius_about(&c), grad)
    }

    /// The splits a local pass of `khat` may make (see [`SPLIT_BUDGET`]).
    pub fn split_budget(khat: &Mlp) -> u64 {
        let weights: u64 = khat.layers().iter().map(|l| (l.rows * l.cols) as u64).sum();
        (SPLIT_BUDGET * REFERENCE_WEIGHTS / weights.max(1)).clamp(1000, SPLIT_BUDGET)
    }

    /// The full local pass over `R`; `progress` receives the fraction of
    /// top-level blocks done. It runs as the shards of `shard_plan`, each
    /// with its own share of the split budget, here or (through
    /// [`Self::shards`]) wherever a runner sends them: the merged result is
    /// the same either way (see `verify::shard`).
    pub fn local_pass(
        &self,
        khat: &Mlp,
        stop_at_failure: bool,
        cancel: &AtomicBool,
        progress: &(dyn Fn(f64) + Sync),
    ) -> LocalResult {
        self.run_plan(khat, stop_at_failure, cancel, progress)
    }

    /// The local pass over the top-level blocks of one shard, with the
    /// shard's split budget; `done` receives each chunk's block count.
    pub(crate) fn local_blocks(
        &self,
        khat: &Mlp,
        shard: &Shard,
        stop: Option<&AtomicBool>,
        cancel: &AtomicBool,
        done: &(dyn Fn(u64) + Sync),
    ) -> LocalResult {
        let splits = AtomicU64::new(0);
        let pass = Pass {
            stop,
            cancel,
            splits: &splits,
            budget: shard.budget,
            map: true,
            results: Default::default(),
        };
        // Tasks start with many blocks so that batches of boxes stay full;
        // a chunk's blocks are built when it starts, so the blocks of the
        // whole grid never exist at once.
        let layout = self.top_block_layout();
        let chunk = 4 * self.batch as u64;
        let blocks = shard.blocks.clone();
        (0..(blocks.end - blocks.start).div_ceil(chunk))
            .into_par_iter()
            .for_each(|c| {
                let first = blocks.start + c * chunk;
                let numbers = first..(first + chunk).min(blocks.end);
                let count = numbers.end - numbers.start;
                let tasks = numbers.map(|k| self.top_block(&layout, k)).collect();
                rayon::scope(|scope| self.run_tasks(khat, tasks, &pass, scope));
                done(count);
            });
        let mut result = pass.result();
        result.prune_leaves();
        result
    }

    /// The local bound on a sample of cells (indices of the ε grid).
    /// Stops at the first failed leaf (the answer is then "does not pass").
    pub fn local_on_cells(&self, khat: &Mlp, cells: &[u64], cancel: &AtomicBool) -> LocalResult {
        let n = self.job.n();
        let stop = AtomicBool::new(false);
        let splits = AtomicU64::new(0);
        let pass = Pass {
            stop: Some(&stop),
            cancel,
            splits: &splits,
            budget: Self::split_budget(khat),
            map: false,
            results: Default::default(),
        };
        cells.par_chunks(self.batch).for_each(|chunk| {
            let tasks = chunk
                .iter()
                .map(|c| {
                    let mut idx = vec![0; n];
                    self.grid.index(*c, &mut idx);
                    Task {
                        lo_idx: idx.clone(),
                        hi_idx: idx,
                        sub: None,
                    }
                })
                .collect();
            rayon::scope(|scope| self.run_tasks(khat, tasks, &pass, scope));
        });
        pass.result()
    }

    /// `E` over a list of cells.
    pub fn e_on_cells(&self, khat: &Mlp, cells: &[u64]) -> f64 {
        let n = self.job.n();
        let mut s = Scratch::new();
        let batch = cells.len();
        let mut xs = vec![0.0; n * batch];
        let mut c = vec![0.0; n];
        for (b, cell) in cells.iter().enumerate() {
            self.grid.center(*cell, &mut c);
            for j in 0..n {
                xs[j * batch + b] = c[j];
            }
        }
        let mut d = vec![0.0; batch];
        self.mismatch_norm_at(khat, &xs, batch, &mut s, &mut d);
        Bound::sup(d.iter().copied()).get()
    }

    /// The number of ε cells that may meet the region `R`.
    /// `None` when cancelled: the flag is polled per chunk of cells, so a
    /// count over 10⁸ cells stops within a chunk's time.
    pub fn count_relevant(&self, cancel: &AtomicBool) -> Option<u64> {
        let counts = self.grid.par_chunks(|range| {
            if cancel.load(Ordering::Relaxed) {
                return 0;
            }
            let mut grad = Vec::new();
            let mut count = 0;
            self.grid.for_each_center(range, |_, c| {
                count += u64::from(self.relevant(c, &self.radius, &mut grad));
            });
            count
        });
        (!cancel.load(Ordering::Relaxed)).then(|| counts.into_iter().sum())
    }

    /// Random relevant cells, drawn by rejection from the whole grid.
    pub fn sample_cells(&self, count: usize, rng: &mut impl rand::Rng) -> Vec<u64> {
        let n = self.job.n();
        let mut out = Vec::with_capacity(count);
        let mut c = vec![0.0; n];
        let mut grad = Vec::new();
        let mut idx = vec![0u64; n];
        let mut tries = 0usize;
        while out.len() < count && tries < count * 10_000 {
            tries += 1;
            for j in 0..n {
                idx[j] = rng.random_range(self.sample_lo[j]..=self.sample_hi[j]);
            }
            let cell = self.grid.linear(&idx);
            self.grid.center_of(&idx, &mut c);
            if self.relevant(&c, &self.radius, &mut grad) {
                out.push(cell);
            }
        }
        out
    }

    /// The `paper` and `mismatch` bounds from `E` and the global constants.
    pub fn global_bounds(&self, khat: &Mlp, e: f64) -> GlobalBounds {
        let k = self.consts;
        // Cells reach a little past h/2 around their rounded centres.
        let half = Bound::sup(self.radius.iter().copied()).get();
        let l_kh = khat.lipschitz_inf();
        let l_b = self.l_b.value.get();
        let dagger = sum_up(&[
            k.l_x.value.get(),
            mul_up(k.l_u.value.get(), k.l_k.value.get()),
            k.l_xh.value.get(),
            mul_up(k.l_uh.value.get(), l_kh),
        ]);
        let paper = mul_up(l_b, sum_up(&[mul_up(dagger, half), e]));
        let slope = sum_up(&[
            k.l_dx.value.get(),
            mul_up(k.l_u.value.get(), k.l_k.value.get()),
            mul_up(k.l_uh.value.get(), l_kh),
        ]);
        let mismatch = mul_up(l_b, sum_up(&[mul_up(slope, half), e]));
        GlobalBounds {
            paper: Bound::new(paper),
            mismatch: Bound::new(mismatch),
            l_khat: l_kh,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{BoxFacts, Decision, Task, decide, may_meet_sublevel, split_block, split_dims};
    use crate::engine::num::bound::Bound;

    fn block(lo: &[u64], hi: &[u64]) -> Task {
        Task {
            lo_idx: lo.to_vec(),
            hi_idx: hi.to_vec(),
            sub: None,
        }
    }

    /// Every cell of `t`, as index vectors.
    fn cells(t: &Task) -> Vec<Vec<u64>> {
        let mut out = vec![vec![]];
        for (lo, hi) in t.lo_idx.iter().zip(&t.hi_idx) {
            out = out
                .into_iter()
                .flat_map(|c| {
                    (*lo..=*hi).map(move |i| {
                        let mut c = c.clone();
                        c.push(i);
                        c
                    })
                })
                .collect();
        }
        out
    }

    /// The children's cells, sorted, and whether each lies in the parent.
    fn partition(parent: &Task, children: &[Task]) {
        let mut split: Vec<Vec<u64>> = children.iter().flat_map(cells).collect();
        split.sort();
        let mut whole = cells(parent);
        whole.sort();
        assert_eq!(split, whole);
        assert!(children.iter().all(|c| c.sub.is_none()));
    }

    #[test]
    fn a_failing_block_splits_in_two_along_the_dimension_that_contributes_most() {
        let parent = block(&[4, 0, 8, 2], &[7, 0, 12, 3]);
        // Dimension 1 contributes most but has one cell; dimension 2 is next,
        // and halving it is predicted to bring 1.0 below 0.8.
        let terms = [0.1, 0.9, 0.5, 0.2];
        let dims = split_dims(
            &parent.lo_idx,
            &parent.hi_idx,
            &terms,
            (1.0, Bound::new(1.0)),
            0.8,
        );
        assert_eq!(dims, [2]);
        let children = split_block(&parent, &dims);
        assert_eq!(children.len(), 2);
        for c in &children {
            for j in [0, 1, 3] {
                assert_eq!(
                    (c.lo_idx[j], c.hi_idx[j]),
                    (parent.lo_idx[j], parent.hi_idx[j])
                );
            }
        }
        assert_eq!((children[0].lo_idx[2], children[0].hi_idx[2]), (8, 10));
        assert_eq!((children[1].lo_idx[2], children[1].hi_idx[2]), (11, 12));
        partition(&parent, &children);
        assert_eq!(cells(&parent).len(), 4 * 5 * 2);
    }

    #[test]
    fn a_block_that_one_halving_cannot_save_splits_along_more_dimensions() {
        let parent = block(&[4, 0, 8, 2], &[7, 0, 12, 3]);
        let terms = [0.1, 0.9, 0.5, 0.2];
        let (lo, hi) = (&parent.lo_idx, &parent.hi_idx);
        // 1.0 − 0.25 − 0.1 = 0.65 < 0.7: the two best.
        assert_eq!(
            split_dims(lo, hi, &terms, (1.0, Bound::new(1.0)), 0.7),
            [2, 3]
        );
        // Not even all three reach 0.5: all of them.
        let all = split_dims(lo, hi, &terms, (1.0, Bound::new(1.0)), 0.5);
        assert_eq!(all, [2, 3, 0]);
        let children = split_block(&parent, &all);
        assert_eq!(children.len(), 8);
        partition(&parent, &children);
        // An unbounded box predicts nothing: all of them.
        let unbounded = (f64::INFINITY, Bound::INFINITY);
        assert_eq!(split_dims(lo, hi, &terms, unbounded, 0.5).len(), 3);
    }

    #[test]
    fn a_block_without_a_deciding_term_splits_where_it_has_most_cells() {
        let (lo, hi) = ([0, 0, 0], [1, 5, 3]);
        let one = (1.0, Bound::new(0.1));
        assert_eq!(split_dims(&lo, &hi, &[0.0; 3], one, 0.5), [1]);
        assert_eq!(split_dims(&lo, &hi, &[f64::NAN, 0.0, 0.0], one, 0.5), [1]);
        assert_eq!(split_dims(&lo, &hi, &[1e-9, 0.0, 0.0], one, 0.5), [0]);
        assert_eq!(split_dims(&lo, &hi, &[], one, 0.5), [1]);
        assert_eq!(
            split_dims(&lo, &hi, &[0.0; 3], (1.0, Bound::new(1.0)), 0.5),
            [1, 2, 0]
        );
        assert!(split_dims(&[3, 3], &[3, 3], &[1.0, 2.0], one, 0.5).is_empty());
    }

    fn cell(bound: f64) -> BoxFacts {
        BoxFacts {
            is_block: false,
            depth: 0,
            max_depth: 8,
            bound: Bound::new(bound),
            centre_bound: Bound::new(0.1),
            centre_in_region: true,
            next_ok: true,
            eta: 1.0,
        }
    }

    #[test]
    fn a_box_is_accepted_only_below_its_headroom() {
        assert_eq!(decide(cell(0.96)), Decision::Accept);
        // Refinable: 3 % of η must be left.
        assert_eq!(decide(cell(0.98)), Decision::Bisect);
        let deepest = BoxFacts {
            depth: 8,
            ..cell(0.98)
        };
        assert_eq!(decide(deepest), Decision::Accept);
        assert_eq!(
            decide(BoxFacts {
                bound: Bound::new(1.0),
                ..deepest
            }),
            Decision::Fail
        );
        // A block needs half of η to spare, and always splits otherwise.
        let block = BoxFacts {
            is_block: true,
            ..cell(0.6)
        };
        assert_eq!(decide(block), Decision::SplitBlock);
        assert_eq!(
            decide(BoxFacts {
                bound: Bound::new(0.4),
                ..block
            }),
            Decision::Accept
        );
        assert_eq!(
            decide(BoxFacts {
                centre_bound: Bound::new(2.0),
                ..block
            }),
            Decision::SplitBlock
        );
    }

    #[test]
    fn a_box_is_never_accepted_when_its_bound_is_undefined_or_its_next_states_leave() {
        assert_eq!(decide(cell(f64::NAN)), Decision::Bisect);
        assert_eq!(
            decide(BoxFacts {
                depth: 8,
                ..cell(f64::NAN)
            }),
            Decision::Fail
        );
        assert_eq!(
            decide(BoxFacts {
                next_ok: false,
                ..cell(0.0)
            }),
            Decision::Bisect
        );
        let leaving = BoxFacts {
            next_ok: false,
            depth: 8,
            ..cell(0.0)
        };
        assert_eq!(decide(leaving), Decision::Fail);
    }

    #[test]
    fn a_box_whose_centre_reaches_eta_is_not_refined() {
        let hopeless = BoxFacts {
            centre_bound: Bound::new(1.0),
            ..cell(1.5)
        };
        assert_eq!(decide(hopeless), Decision::Fail);
        let undefined_centre = BoxFacts {
            centre_bound: Bound::new(f64::NAN),
            ..cell(1.5)
        };
        assert_eq!(decide(undefined_centre), Decision::Fail);
    }

    #[test]
    fn a_box_whose_centre_reaches_eta_outside_the_region_is_refined() {
        let outside = BoxFacts {
            centre_bound: Bound::new(1.0),
            centre_in_region: false,
            ..cell(1.5)
        };
        assert_eq!(decide(outside), Decision::Bisect);
        let at_the_limit = BoxFacts {
            depth: 8,
            ..outside
        };
        assert_eq!(decide(at_the_limit), Decision::Fail);
    }

    #[test]
    fn an_undefined_lower_bound_keeps_a_cell_relevant() {
        assert!(may_meet_sublevel(f64::NAN));
        assert!(may_meet_sublevel(-1.0) && may_meet_sublevel(0.0));
        assert!(!may_meet_sublevel(1e-300));
    }
}
