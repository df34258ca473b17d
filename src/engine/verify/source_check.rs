//! The source certificate is checked before anything is trained (docs/design.md §1.6):
//! (1) `B ≤ −η` on `X0`, (2) `B > η` on `Xu`, (3) the source condition on `R`,
//! and that next states of `R` stay in `X`. Exact where a quadratic barrier
//! and a linear closed loop allow, otherwise on a sound grid.

use std::sync::atomic::{AtomicBool, Ordering};

use serde::{Deserialize, Serialize};

use crate::engine::expr::Scratch as ExprScratch;
use crate::engine::model::job::Job;
use crate::engine::model::problem::Problem;
use crate::engine::model::system::{Barrier, Controller};
use crate::engine::model::{Model, Region};
use crate::engine::num::grid::Grid;
use crate::engine::num::interval::Interval;
use crate::engine::num::interval::{mul_up, sum_down, sum_up};
use crate::engine::num::quadratic::Quadratic;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::constants::{Constants, sup_bound};
pub use crate::engine::verify::precision::PointErrors;
use crate::engine::verify::source_refine::{RefineScratch, Refiner, SOURCE_SPLIT_BUDGET, exceeds};
use crate::engine::verify::source_simulated::simulated_condition;
use crate::engine::verify::target::Source;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Worst {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    /// The bound of the checked quantity on this cell.
    pub value: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ConditionReport {
    pub passed: bool,
    /// The largest `η` this condition verifies (e.g. `−max B` over `X0`).
    pub verified_eta: f64,
    /// `verified_eta − η`.
    pub margin: f64,
    pub method: String,
    pub cells_checked: u64,
    pub cells_failed: u64,
    pub worst: Option<Worst>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SourceReport {
    pub passed: bool,
    pub initial: ConditionReport,
    #[serde(rename = "unsafe")]
    pub unsafe_: ConditionReport,
    pub condition: ConditionReport,
    pub next_states_in_state_set: bool,
    pub next_states_method: String,
}

impl SourceReport {
    /// The first failed condition in words: which, how many cells, where, what value.
    pub fn failure(&self) -> Option<String> {
        self.problems().into_iter().next().map(|p| p.message)
    }

    /// Every failed condition as a problem located in the job document: the
    /// part of it the condition is about (what the service answers with).
    pub fn problems(&self) -> Vec<Problem> {
        let mut problems = Vec::new();
        let conditions = [
            (
                "/initial_set",
                "(1) B <= -eta on the initial set",
                &self.initial,
            ),
            (
                "/unsafe_set",
                "(2) B > eta on the unsafe set",
                &self.unsafe_,
            ),
            (
                "/barrier/condition",
                "(3) the source condition",
                &self.condition,
            ),
        ];
        for (path, what, report) in conditions {
            if !report.passed {
                problems.push(Problem {
                    path: path.into(),
                    message: describe(what, report),
                });
            }
        }
        if !self.next_states_in_state_set {
            problems.push(Problem {
                path: "/state_set".into(),
                message: format!(
                    "next states of the region may leave the state set ({})",
                    self.next_states_method
                ),
            });
        }
        problems
    }
}

/// A failed condition in words: which, how many cells, where, what value.
fn describe(what: &str, r: &ConditionReport) -> String {
    let worst = r
        .worst
        .as_ref()
        .map(|w| {
            format!(
                "; worst cell lower {:?}, upper {:?} with value {:.6e}",
                w.lower, w.upper, w.value
            )
        })
        .unwrap_or_default();
    format!(
        "{what} fails ({}): verified eta {:.6e} < eta (margin {:.3e}); {} of {} cells fail{worst}",
        r.method, r.verified_eta, r.margin, r.cells_failed, r.cells_checked
    )
}

fn report(
    verified: f64,
    eta: f64,
    strict: bool,
    method: &str,
    cells: u64,
    failed: u64,
    worst: Option<Worst>,
) -> ConditionReport {
    let passed = if strict {
        verified > eta
    } else {
        verified >= eta
    };
    ConditionReport {
        passed,
        verified_eta: verified,
        margin: verified - eta,
        method: method.into(),
        cells_checked: cells,
        cells_failed: failed,
        worst,
    }
}

/// Sound `max B` over a box (`min` with `sign = -1`), and where it is attained.
fn barrier_extreme(
    b: &Barrier,
    over: &BoxN,
    sign: f64,
    cancel: &AtomicBool,
) -> (f64, Vec<f64>, &'static str) {
    if let Barrier::Quadratic(q) = b {
        return if sign > 0.0 {
            let (v, x) = q.max_over_box(over);
            (v, x, "exact: vertex maximum")
        } else if over.dim() <= 10 {
            let (v, x) = q.min_over_box(over);
            (v, x, "exact: box QP")
        } else {
            let mut g = vec![0.0; over.dim()];
            let c = over.center();
            let r = over.radius_about(&c);
            (
                q.lower_bound_near(&c, &r, &mut g),
                c,
                "sound: gradient lower bound",
            )
        };
    }
    let upper = |x: &[Interval]| match b.enclose_value(x) {
        Ok(v) if sign > 0.0 => v.hi(),
        Ok(v) => -v.lo(),
        Err(_) => f64::INFINITY,
    };
    let at = |x: &[f64]| sign * b.value(x);
    let (ub, _) = sup_bound(over, &upper, &at, 50_000, 1e-6, cancel);
    (sign * ub, over.center(), "sound: interval branch and bound")
}

/// The exact linear–quadratic path for (3), when it applies: affine source
/// dynamics, a linear controller unsaturated on the ellipsoid, a quadratic
/// barrier whose centre the closed loop fixes, and `R = S`.
fn exact_condition(model: &Model, job: &Job) -> Option<(f64, String)> {
    let Barrier::Quadratic(q) = &model.barrier else {
        return None;
    };
    let Controller::Linear {
        gain,
        offset,
        lo,
        hi,
    } = &model.controller
    else {
        return None;
    };
    if model.condition.region != Region::Sublevel {
        return None;
    }
    let aff = model.source.as_ref()?.affine()?;
    for i in 0..gain.nrows() {
        let g: Vec<f64> = (0..job.n()).map(|j| gain[(i, j)]).collect();
        let (a, b) = q.linear_range_on_sublevel(&g, offset[i]);
        if a < lo[i] || b > hi[i] {
            return None;
        }
    }
    let a_cl = &aff.a + &aff.b * gain;
    let fixed = &a_cl * &q.c + &aff.b * offset + &aff.c - &q.c;
    // Only a gate for this path (the residual's effect is bounded soundly
    // below), relative to the ellipsoid's extent so that it opens at every
    // scale of the states alike.
    let extent = q.sublevel_half_widths().into_iter().fold(0.0, f64::max);
    if fixed.amax() > 1e-9 * extent {
        return None;
    }
    let max = q.max_linear_step_on_sublevel(&a_cl, model.condition.gamma)?;
    let max = sum_up(&[max, fixed_point_residual_term(q, &a_cl, &aff, gain, offset)]);
    Some((
        -max,
        "exact: generalised eigenvalue on the ellipsoid {B <= 0} (linear closed loop, unsaturated there)".into(),
    ))
}

/// What the closed loop's residual at the barrier's centre adds to
/// `max B(next)`: with `res = A_cl·c + B·o + c_f − c` (enclosed in intervals),
/// `next − c = A_cl·y + res` for `y = x − c`, so
/// `B(next) = yᵀA_clᵀPA_cl·y − r + 2·resᵀP·A_cl·y + resᵀP·res`; the last two
/// are bounded by `2·Σ_j |(A_clᵀP·res)_j|·w_j + Σ|P_ij||res_i||res_j|` with
/// `w` the half-widths of the ellipsoid.
fn fixed_point_residual_term(
    q: &Quadratic,
    a_cl: &nalgebra::DMatrix<f64>,
    aff: &crate::engine::model::system::Affine,
    gain: &nalgebra::DMatrix<f64>,
    offset: &nalgebra::DVector<f64>,
) -> f64 {
    use crate::engine::num::interval::Interval;
    let n = q.dim();
    let (m, pt) = (gain.nrows(), Interval::point);
    let res: Vec<Interval> = (0..n)
        .map(|i| {
            let mut v = pt(aff.c[i]) - pt(q.c[i]);
            for j in 0..n {
                let mut a = pt(aff.a[(i, j)]);
                for k in 0..m {
                    a = a + pt(aff.b[(i, k)]) * gain[(k, j)];
                }
                v = v + a * q.c[j];
            }
            for k in 0..m {
                v = v + pt(aff.b[(i, k)]) * offset[k];
            }
            v
        })
        .collect();
    let p_res: Vec<Interval> = (0..n)
        .map(|i| (0..n).fold(Interval::ZERO, |s, j| s + res[j] * q.p[(i, j)]))
        .collect();
    let half = q.sublevel_half_widths();
    let mut terms = Vec::with_capacity(2 * n);
    for j in 0..n {
        let w = (0..n).fold(Interval::ZERO, |s, i| s + p_res[i] * a_cl[(i, j)]);
        terms.push(mul_up(2.0 * w.mag(), half[j]));
        terms.push(mul_up(res[j].mag(), p_res[j].mag()));
    }
    sum_up(&terms)
}

/// Sound lower bound of `B` over the cell `c ± r`, for the relevance test;
/// `b_err` bounds the rounding of `B` at points of the state set.
pub fn barrier_lower_near(
    b: &Barrier,
    q_grad: &mut [f64],
    c: &[f64],
    r: &[f64],
    l_b: f64,
    b_err: f64,
) -> f64 {
    match b {
        Barrier::Quadratic(q) => q.lower_bound_on_box(c, r, q_grad),
        _ => {
            let rmax = r.iter().copied().fold(0.0, f64::max);
            sum_down(&[b.value(c), -mul_up(l_b, rmax), -b_err])
        }
    }
}

/// Whether the ellipsoid `{B ≤ 0}` of a quadratic barrier lies in `X`.
pub fn sublevel_inside(q: &Quadratic, x: &BoxN) -> bool {
    x.contains_box(&q.sublevel_hull())
}

/// Check (1), (2), (3) and next states; `progress` receives the fraction done.
/// A cancelled check returns early with an incomplete report; callers test
/// the flag before they use it.
pub fn check(
    job: &Job,
    k: &Constants,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> SourceReport {
    check_through(job, k, &Source::of(job.model(), None), progress, cancel)
}

/// [`check`] with the source seen through `source`: a simulated one is
/// checked on the grid through its simulator with the declared `L_x`, `L_u`
/// (`source_simulated`). After a failed call the report is meaningless:
/// the caller reports [`Source::failure`] instead.
pub fn check_through(
    job: &Job,
    k: &Constants,
    source: &Source,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> SourceReport {
    let model = job.model();
    let eta = job.spec().barrier.eta;

    // (1) max B over X0 ≤ −η.
    let mut worst1: Option<(f64, &BoxN, &'static str)> = None;
    for b in job.initial() {
        let (v, _, how) = barrier_extreme(&model.barrier, b, 1.0, cancel);
        if worst1.is_none_or(|w| v > w.0) {
            worst1 = Some((v, b, how));
        }
    }
    let (max_b0, b0, how1) = worst1.expect("validation requires an initial box");
    let initial = report(
        -max_b0,
        eta,
        false,
        how1,
        job.initial().len() as u64,
        u64::from(-max_b0 < eta),
        Some(Worst {
            lower: b0.lo.clone(),
            upper: b0.hi.clone(),
            value: max_b0,
        }),
    );

    // (2) min B over Xu > η.
    let pieces = job.unsafe_set().pieces(job.state());
    let mut worst2: Option<(f64, BoxN, &'static str)> = None;
    for b in &pieces {
        let (v, _, how) = barrier_extreme(&model.barrier, b, -1.0, cancel);
        if worst2.as_ref().is_none_or(|w| v < w.0) {
            worst2 = Some((v, b.clone(), how));
        }
    }
    let unsafe_ = match worst2 {
        Some((v, b, how)) => report(
            v,
            eta,
            true,
            how,
            pieces.len() as u64,
            u64::from(v <= eta),
            Some(Worst {
                lower: b.lo,
                upper: b.hi,
                value: v,
            }),
        ),
        None => report(f64::INFINITY, eta, true, "empty unsafe set", 0, 0, None),
    };

    // On R = S every form keeps next states in S: B(f) ≤ (1−γ)·B(x) − η < 0.
    let sublevel = model.condition.region == Region::Sublevel;
    let quad_inside = match &model.barrier {
        Barrier::Quadratic(q) => sublevel_inside(q, job.state()),
        _ => false,
    };
    let next_by_sublevel = sublevel && quad_inside;

    // (3) exact, or the sound grid (which also encloses next states per cell).
    let (condition, grid_next_ok) = match exact_condition(model, job) {
        Some((verified, how)) => (
            report(
                verified,
                eta,
                false,
                &how,
                0,
                u64::from(verified < eta),
                None,
            ),
            None,
        ),
        None => {
            let (r, ok) = match source.known() {
                Some(_) => grid_condition(job, k, !next_by_sublevel, progress, cancel),
                None => simulated_report(job, k, source, !next_by_sublevel, progress, cancel),
            };
            (r, Some(ok))
        }
    };
    let (next_ok, next_how) = if next_by_sublevel {
        (
            true,
            "next states satisfy B <= -eta, and the ellipsoid {B <= 0} lies inside X".to_string(),
        )
    } else if let Some(ok) = grid_next_ok {
        let refined = match source.known() {
            Some(_) => "or per refined box its mean-value enclosure of f(x, k(x))",
            None => "or the same per refined box (a simulated source)",
        };
        (
            ok,
            format!("per cell: f(x_c, k(x_c)) ± (L_x + L_u L_k)·h/2 inside X, {refined}"),
        )
    } else {
        (
            false,
            "not shown: the ellipsoid {B <= 0} is not inside X".to_string(),
        )
    };
    let passed = initial.passed && unsafe_.passed && condition.passed && next_ok;
    SourceReport {
        passed,
        initial,
        unsafe_,
        condition,
        next_states_in_state_set: next_ok,
        next_states_method: next_how,
    }
}

/// The grid pass for (3): at each relevant cell centre, the condition's value
/// plus `L·h/2` with `L = L_B (L_x + L_u L_k) + (1−γ) L_B`; for invariance the
/// first-crossing argument lets `L_B` be taken over `{B ≤ 0}`. Also checks
/// that the next-state enclosure of each relevant cell lies in `X`. A cell
/// that fails either is refined (`source_refine`): the global `L` is far
/// from the local slope when `L_B` is large (a thin ellipsoid).
fn grid_condition(
    job: &Job,
    k: &Constants,
    check_next: bool,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> (ConditionReport, bool) {
    let model = job.model();
    let eta = job.spec().barrier.eta;
    let gamma = model.condition.gamma;
    let grid = Grid::new(job.state(), job.source_eps());
    let r = grid.radius();
    let rmax = r.iter().copied().fold(0.0, f64::max);
    let l_b = k.l_b(model.condition.is_invariance()).value.get();
    let l_b_rel = k.l_b_hull.value.get();
    let step = sum_up(&[
        k.l_x.value.get(),
        mul_up(k.l_u.value.get(), k.l_k.value.get()),
    ]);
    let lipschitz = sum_up(&[mul_up(l_b, step), mul_up(1.0 - gamma, l_b_rel)]);
    let points = PointErrors::new(job, k);
    // The computed next state is within `reach` of the exact one: its
    // rounding moves B(f) by at most L_B over the hull times that, on top of
    // B's own rounding there and at the centre.
    let reach = points.source.iter().copied().fold(0.0, f64::max);
    let next_rad = sum_up(&[mul_up(step, rmax), reach]);
    let value_err = sum_up(&[
        points.barrier_next,
        mul_up(l_b_rel, reach),
        mul_up(1.0 - gamma, points.barrier),
    ]);
    let cell_term = sum_up(&[value_err, mul_up(lipschitz, rmax)]);
    let n = job.n();
    let m = job.m_source();
    let sublevel = model.condition.region == Region::Sublevel;
    let total = grid.total();
    let done = std::sync::atomic::AtomicU64::new(0);
    let budget = std::sync::atomic::AtomicU64::new(SOURCE_SPLIT_BUDGET);
    let refiner = Refiner {
        model,
        state: job.state(),
        eta,
        base: 1.0 - gamma,
        sublevel,
        check_next,
        budget: &budget,
    };

    #[derive(Default)]
    struct Acc {
        relevant: u64,
        failed: u64,
        next_bad: u64,
        refined: u64,
        boxes: u64,
        bisections: u64,
        worst: Option<WorstCell>,
    }
    /// The cell (or refined box) with the largest value of the condition's left side.
    struct WorstCell {
        value: f64,
        region: BoxN,
    }
    let accs = grid.par_chunks(|range| {
        let mut acc = Acc::default();
        let mut scratch = RefineScratch::default();
        let mut c = vec![0.0; n];
        let mut u = vec![0.0; m];
        let mut g = vec![0.0; n];
        let len = range.end - range.start;
        if cancel.load(Ordering::Relaxed) {
            return acc;
        }
        // The relevant cells of the chunk, their centres as n + m columns
        // (state, then k(x)), so that f is evaluated over them in one batch.
        let mut cells = Vec::new();
        let mut columns: Vec<Vec<f64>> = vec![Vec::new(); n + m];
        grid.for_each_center(range, |cell, c| {
            if sublevel
                && barrier_lower_near(&model.barrier, &mut g, c, &r, l_b_rel, points.barrier) > 0.0
            {
                return;
            }
            cells.push(cell);
            model.controller.eval(c, &mut u);
            for (col, v) in columns.iter_mut().zip(c.iter().chain(&u)) {
                col.push(*v);
            }
        });
        let batch = cells.len();
        if batch > 0 {
            let mut next = vec![vec![0.0; batch]; n];
            {
                let xu: Vec<&[f64]> = columns.iter().map(|c| c.as_slice()).collect();
                let mut out: Vec<&mut [f64]> = next.iter_mut().map(|c| c.as_mut_slice()).collect();
                model
                    .known_source()
                    .eval_batch(&xu, &mut out, &mut ExprScratch::default());
            }
            let mut fx = vec![0.0; n];
            for (b, &cell) in cells.iter().enumerate() {
                for j in 0..n {
                    c[j] = columns[j][b];
                    fx[j] = next[j][b];
                }
                let b_here = model.barrier.value(&c);
                // sum_up turns an undefined value (NaN) into +∞: the cell fails.
                let bound = sum_up(&[
                    model.barrier.value(&fx),
                    -((1.0 - gamma) * b_here),
                    cell_term,
                ]);
                let next_bad = (0..n).any(|j| {
                    fx[j] - next_rad < job.state().lo[j] || fx[j] + next_rad > job.state().hi[j]
                });
                let (bound, region, proven, next_inside) =
                    if bound > -eta || (check_next && next_bad) {
                        let r = refiner.refine(grid.cell(cell), &mut scratch);
                        acc.refined += 1;
                        acc.boxes += r.boxes;
                        acc.bisections += r.bisections;
                        (r.bound, r.worst, r.proven, r.next_inside)
                    } else {
                        (bound, None, true, !next_bad)
                    };
                acc.failed += u64::from(!proven);
                acc.next_bad += u64::from(!next_inside);
                if acc.worst.as_ref().is_none_or(|w| exceeds(bound, w.value)) {
                    acc.worst = Some(WorstCell {
                        value: bound,
                        region: region.unwrap_or_else(|| grid.cell(cell)),
                    });
                }
            }
            acc.relevant = batch as u64;
        }
        let d = done.fetch_add(len, Ordering::Relaxed) + len;
        if cell_chunk_boundary(d) {
            progress(d as f64 / total as f64);
        }
        acc
    });
    let mut all = Acc::default();
    for a in accs {
        all.relevant += a.relevant;
        all.failed += a.failed;
        all.next_bad += a.next_bad;
        all.refined += a.refined;
        all.boxes += a.boxes;
        all.bisections += a.bisections;
        if let Some(w) = a.worst
            && all.worst.as_ref().is_none_or(|x| exceeds(w.value, x.value))
        {
            all.worst = Some(w);
        }
    }
    let (verified, worst) = verified_margin(all.worst.map(|w| (w.value, w.region)));
    let mut how = format!(
        "sound grid: h = {:.3e}, value at the centre + L·h/2 with L = {lipschitz:.6}",
        rmax * 2.0
    );
    if all.refined > 0 {
        how += &format!(
            "; {} cells refined by the mean-value bound over the box ({} boxes, {} bisections)",
            all.refined, all.boxes, all.bisections
        );
    }
    (
        report(verified, eta, false, &how, all.relevant, all.failed, worst),
        all.next_bad == 0,
    )
}

/// The margin a grid pass verified (its worst cell's value, negated; +∞
/// when no cell was relevant) and that cell, as the report shows it.
fn verified_margin(worst: Option<(f64, BoxN)>) -> (f64, Option<Worst>) {
    match worst {
        Some((v, region)) => (
            -v,
            Some(Worst {
                lower: region.lo,
                upper: region.hi,
                value: v,
            }),
        ),
        None => (f64::INFINITY, None),
    }
}

/// The grid pass for (3) through a simulated source (`source_simulated`),
/// as a report.
fn simulated_report(
    job: &Job,
    k: &Constants,
    source: &Source,
    check_next: bool,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> (ConditionReport, bool) {
    let model = job.model();
    let sublevel = model.condition.region == Region::Sublevel;
    let (l_b_rel, b_err) = (k.l_b_hull.value.get(), PointErrors::new(job, k).barrier);
    let may_meet = |c: &[f64], r: &[f64]| {
        let mut g = vec![0.0; c.len()];
        !(sublevel && barrier_lower_near(&model.barrier, &mut g, c, r, l_b_rel, b_err) > 0.0)
    };
    let pass = simulated_condition(job, k, (source, &may_meet), check_next, progress, cancel);
    let (verified, worst) = verified_margin(pass.worst);
    let eta = job.spec().barrier.eta;
    let condition = report(
        verified,
        eta,
        false,
        &pass.method,
        pass.relevant,
        pass.failed,
        worst,
    );
    (condition, pass.next_ok)
}

/// Report progress about every 2^22 cells.
fn cell_chunk_boundary(done: u64) -> bool {
    done % (1 << 22) < crate::engine::num::grid::CHUNK
}
