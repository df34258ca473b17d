//! The source condition (3) and the next states of a source known only
//! through a simulator (docs/design.md §6, "the source behind a simulator").
//!
//! Nothing can be enclosed over a box of a black box: the only bound is the
//! grid's own, `g(c) + L·r` around the centre `c` of a box of radius `r`,
//! with `g(x) = B(f(x, k(x))) − (1−γ)·B(x)` and `L` from the declared `L_x`,
//! `L_u` (assumptions, sampled and refutable before this runs). A cell it
//! cannot decide is split into `2^n` halves, every coordinate at once (the
//! bound depends on the largest radius only), each half's centre simulated,
//! in rounds: one simulator step per round of a chunk of cells, so the
//! simulator's `max_batch` and `concurrency` are used, never one call a box.
//! A box whose centre alone breaks the condition inside the region is a
//! failure at once (the simulator's answer there is a witness).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crate::engine::expr::Scratch as ExprScratch;
use crate::engine::model::Region;
use crate::engine::model::job::Job;
use crate::engine::num::grid::Grid;
use crate::engine::num::interval::{mul_up, sum_up};
use crate::engine::num::sets::BoxN;
use crate::engine::verify::constants::Constants;
use crate::engine::verify::precision::PointErrors;
use crate::engine::verify::source_refine::exceeds;
use crate::engine::verify::target::Source;

/// Boxes below grid-cell size one check may simulate in all (a stated
/// budget of simulator states for refinement); past it a box that does not
/// close is reported as failing (the check fails, soundly).
pub const SIMULATED_SPLIT_BUDGET: u64 = 1 << 20;
/// Halvings of a cell, at most: a box `2^-12` of its cell that still fails
/// is reported as failing.
const MAX_DEPTH: u32 = 12;

/// What the bound of one box needs: `g`'s slope `L`, what every point value
/// adds (rounding), how far next states reach per unit of radius.
struct Bounds<'a> {
    eta: f64,
    nu: f64,
    lipschitz: f64,
    value_err: f64,
    step: f64,
    reach: f64,
    barrier_err: f64,
    sublevel: bool,
    check_next: bool,
    may_meet: MayMeet<'a>,
}

/// Whether a box (centre, radii) may meet the region `R`.
pub(super) type MayMeet<'a> = &'a (dyn Fn(&[f64], &[f64]) -> bool + Sync);

/// What the pass found, for `source_check` to report: the relevant cells,
/// those that fail (3), whether next states were shown in `X`, the worst
/// box and its bound, and how the bound was made.
pub(super) struct SimulatedPass {
    pub relevant: u64,
    pub failed: u64,
    pub next_ok: bool,
    pub worst: Option<(f64, BoxN)>,
    pub method: String,
}

/// One box to decide: its cell, the box, its centre and radii (each radius
/// rounded up to cover the box from the computed centre), its depth.
struct Pending {
    cell: u64,
    region: BoxN,
    centre: Vec<f64>,
    radius: Vec<f64>,
    depth: u32,
}

impl Pending {
    fn new(cell: u64, region: BoxN, depth: u32) -> Pending {
        let centre: Vec<f64> = (0..region.dim())
            .map(|j| 0.5 * region.lo[j] + 0.5 * region.hi[j])
            .collect();
        let radius = (0..region.dim())
            .map(|j| {
                (region.hi[j] - centre[j])
                    .max(centre[j] - region.lo[j])
                    .next_up()
            })
            .collect();
        Pending {
            cell,
            region,
            centre,
            radius,
            depth,
        }
    }
}

#[derive(Default)]
struct Acc {
    relevant: u64,
    failed_cells: Vec<u64>,
    next_bad: u64,
    boxes: u64,
    /// Boxes that still did not close at the depth or budget limit.
    unsplit: u64,
    worst: Option<(f64, BoxN)>,
}

impl Acc {
    fn keep_worst(&mut self, value: f64, p: &Pending) {
        if self.worst.as_ref().is_none_or(|w| exceeds(value, w.0)) {
            self.worst = Some((value, p.region.clone()));
        }
    }
}

/// Check (3) (and, with `check_next`, that next states stay in `X`) over the
/// grid at `source_check.eps` through the simulated `source`. After a failed
/// simulator call every answer is NaN, so the check fails; the caller reports
/// the call (`Source::failure`) instead of the verdict.
/// `may_meet` tells the boxes that may meet the region `R`.
pub(super) fn simulated_condition(
    job: &Job,
    k: &Constants,
    (source, may_meet): (&Source, MayMeet),
    check_next: bool,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> SimulatedPass {
    let model = job.model();
    let grid = Grid::new(job.state(), job.source_eps());
    let points = PointErrors::new(job, k);
    let nu = 1.0 - model.condition.gamma;
    let l_b_rel = k.l_b_hull.value.get();
    let step = sum_up(&[
        k.l_x.value.get(),
        mul_up(k.l_u.value.get(), k.l_k.value.get()),
    ]);
    let reach = points.source.iter().copied().fold(0.0, f64::max);
    let b = Bounds {
        sublevel: model.condition.region == Region::Sublevel,
        eta: job.spec().barrier.eta,
        nu,
        lipschitz: sum_up(&[
            mul_up(k.l_b(model.condition.is_invariance()).value.get(), step),
            mul_up(nu, l_b_rel),
        ]),
        value_err: sum_up(&[
            points.barrier_next,
            mul_up(l_b_rel, reach),
            mul_up(nu, points.barrier),
        ]),
        step,
        reach,
        barrier_err: points.barrier,
        check_next,
        may_meet,
    };
    let budget = AtomicU64::new(SIMULATED_SPLIT_BUDGET);
    let done = AtomicU64::new(0);
    let accs = grid.par_chunks(|range| {
        let len = range.end - range.start;
        let mut acc = Acc::default();
        if !cancel.load(Ordering::Relaxed) {
            decide_chunk(job, &grid, range, &b, source, &budget, &mut acc);
        }
        let d = done.fetch_add(len, Ordering::Relaxed) + len;
        progress(d as f64 / grid.total() as f64);
        acc
    });
    summarize(accs, &b, &grid)
}

/// The chunk's relevant cells, then rounds of simulated centres until every
/// box is accepted, failed, or split into the next round.
fn decide_chunk(
    job: &Job,
    grid: &Grid,
    range: std::ops::Range<u64>,
    b: &Bounds,
    source: &Source,
    budget: &AtomicU64,
    acc: &mut Acc,
) {
    let mut round: Vec<Pending> = range
        .map(|cell| Pending::new(cell, grid.cell(cell), 0))
        .filter(|p| relevant(b, p))
        .collect();
    acc.relevant = round.len() as u64;
    let mut failed = Vec::new();
    while !round.is_empty() {
        let next = simulate(job, &round, source);
        let mut children = Vec::new();
        for (p, fx) in round.into_iter().zip(next.chunks_exact(job.n())) {
            match decide(job, b, &p, fx) {
                Decision::Accept(value) => acc.keep_worst(value, &p),
                Decision::Split { value, next_bad } => {
                    let halves = 1u64 << job.n();
                    let granted = p.depth < MAX_DEPTH
                        && budget
                            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |left| {
                                left.checked_sub(halves)
                            })
                            .is_ok();
                    if granted {
                        acc.boxes += halves;
                        children.extend(halve(&p).filter(|c| relevant(b, c)));
                    } else {
                        acc.unsplit += 1;
                        fail(acc, &mut failed, (b, value, next_bad), &p);
                    }
                }
                Decision::Fail { value, next_bad } => {
                    fail(acc, &mut failed, (b, value, next_bad), &p)
                }
            }
        }
        round = children;
    }
    failed.sort_unstable();
    failed.dedup();
    acc.failed_cells = failed;
}

/// A box left undecided: its cell fails (3) when its bound does, and the
/// next states when they were not shown inside `X`.
fn fail(
    acc: &mut Acc,
    failed: &mut Vec<u64>,
    (b, value, next_bad): (&Bounds, f64, bool),
    p: &Pending,
) {
    if exceeds(value, -b.eta) {
        failed.push(p.cell);
    }
    acc.next_bad += u64::from(next_bad);
    acc.keep_worst(value, p);
}

/// Whether a box may meet the region `R` (on `R = S`, a box where `B > 0`
/// everywhere cannot).
fn relevant(b: &Bounds, p: &Pending) -> bool {
    (b.may_meet)(&p.centre, &p.radius)
}

/// `f(c, k(c))` at every box centre of a round, in one simulator step.
fn simulate(job: &Job, round: &[Pending], source: &Source) -> Vec<f64> {
    let (n, m, rows) = (job.n(), job.m_source(), round.len());
    let controller = &job.model().controller;
    let mut x: Vec<Vec<f64>> = vec![Vec::with_capacity(rows); n];
    let mut u: Vec<Vec<f64>> = vec![Vec::with_capacity(rows); m];
    let mut k = vec![0.0; m];
    for p in round {
        controller.eval(&p.centre, &mut k);
        for (col, v) in x.iter_mut().zip(&p.centre) {
            col.push(*v);
        }
        for (col, v) in u.iter_mut().zip(&k) {
            col.push(*v);
        }
    }
    let mut next = vec![vec![0.0; rows]; n];
    {
        let xs: Vec<&[f64]> = x.iter().map(Vec::as_slice).collect();
        let us: Vec<&[f64]> = u.iter().map(Vec::as_slice).collect();
        let mut out: Vec<&mut [f64]> = next.iter_mut().map(Vec::as_mut_slice).collect();
        source.eval_columns((&xs, &us), &mut out, &mut ExprScratch::default());
    }
    (0..rows)
        .flat_map(|r| next.iter().map(move |col| col[r]))
        .collect()
}

enum Decision {
    Accept(f64),
    Split { value: f64, next_bad: bool },
    Fail { value: f64, next_bad: bool },
}

/// The bound of `g` on the box and whether its next states stay in `X`; a
/// centre inside the region whose own value (or next state) breaks the
/// condition fails at once, whatever smaller boxes would say.
fn decide(job: &Job, b: &Bounds, p: &Pending, fx: &[f64]) -> Decision {
    let barrier = &job.model().barrier;
    let rmax = p.radius.iter().copied().fold(0.0, f64::max);
    let b_here = barrier.value(&p.centre);
    // sum_up turns an undefined value (NaN) into +∞: the box fails.
    let at_centre = sum_up(&[barrier.value(fx), -(b.nu * b_here), b.value_err]);
    let bound = sum_up(&[at_centre, mul_up(b.lipschitz, rmax)]);
    let state = job.state();
    let outside =
        |rad: f64| (0..job.n()).any(|j| fx[j] - rad < state.lo[j] || fx[j] + rad > state.hi[j]);
    let next_bad = b.check_next && outside(sum_up(&[mul_up(b.step, rmax), b.reach]));
    if !exceeds(bound, -b.eta) && !next_bad {
        return Decision::Accept(bound);
    }
    // The centre is in the region for sure (or the region is all of X).
    let centre_in_region = !b.sublevel || sum_up(&[b_here, b.barrier_err]) <= 0.0;
    let centre_next_bad = b.check_next && outside(b.reach);
    if centre_in_region && (exceeds(at_centre, -b.eta) || centre_next_bad) {
        return Decision::Fail {
            value: at_centre.max(bound),
            next_bad: centre_next_bad,
        };
    }
    Decision::Split {
        value: bound,
        next_bad,
    }
}

/// The `2^n` halves of a box, every coordinate cut at its computed centre
/// (so that the halves cover the box exactly).
fn halve(p: &Pending) -> impl Iterator<Item = Pending> + '_ {
    let n = p.centre.len();
    (0..1u64 << n).map(move |corner| {
        let (mut lo, mut hi) = (p.region.lo.clone(), p.region.hi.clone());
        for j in 0..n {
            if corner >> j & 1 == 1 {
                lo[j] = p.centre[j];
            } else {
                hi[j] = p.centre[j];
            }
        }
        Pending::new(p.cell, BoxN::new(lo, hi), p.depth + 1)
    })
}

fn summarize(accs: Vec<Acc>, b: &Bounds, grid: &Grid) -> SimulatedPass {
    let (mut relevant, mut failed, mut next_bad, mut boxes, mut unsplit) = (0, 0, 0, 0, 0);
    let mut worst: Option<(f64, BoxN)> = None;
    for a in accs {
        relevant += a.relevant;
        failed += a.failed_cells.len() as u64;
        next_bad += a.next_bad;
        boxes += a.boxes;
        unsplit += a.unsplit;
        if let Some(w) = a.worst
            && worst.as_ref().is_none_or(|x| exceeds(w.0, x.0))
        {
            worst = Some(w);
        }
    }
    let mut how = format!(
        "through the source's simulator, on the declared L_x, L_u: grid h = {:.3e}, value at the centre + L·r with L = {:.6}",
        2.0 * grid.radius().iter().copied().fold(0.0, f64::max),
        b.lipschitz
    );
    if boxes > 0 {
        how += &format!(
            "; {boxes} boxes below cell size simulated (at most {SIMULATED_SPLIT_BUDGET}, {MAX_DEPTH} halvings a cell)"
        );
    }
    if unsplit > 0 {
        how += &format!("; {unsplit} boxes did not close at that limit");
    }
    SimulatedPass {
        relevant,
        failed,
        next_ok: next_bad == 0,
        worst,
        method: how,
    }
}
