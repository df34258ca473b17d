//! The adaptive part of the source check of condition (3) (docs/design.md
//! §1.6). A grid cell that the global bound `value at the centre + L·h/2`
//! cannot decide is bounded again by the mean-value form of
//! `g_ν(x) = B(f(x, k(x))) − ν·B(x)` over the cell — interval enclosures of
//! `∂f/∂x + ∂f/∂u·J_k` and of `∇B` over the cell and over its next-state
//! enclosure, the value at the centre enclosed too — and bisected where that
//! fails, along the coordinate whose term is largest, like the local pass.
//!
//! `ν` is the condition's own `1 − γ` plus, where the region is `S = {B ≤ 0}`,
//! any `μ ≥ 0`: on `S`, `−μ·B(x) ≥ 0`, so `g_{1−γ} ≤ g_{1−γ+μ}` there (the
//! S-procedure). Without it a box that straddles `∂S` would have to prove the
//! condition at its points outside `S` too, where `B(f)` is larger: for a
//! thin ellipsoid that asked for boxes of `η/L_B` on the whole boundary.
//! `μ` is chosen per box by a golden-section search (the bound is convex in
//! `ν`); every `ν` gives a sound bound, so the search itself needs no care.
//!
//! For a quadratic barrier `B(y) = (y−c_B)ᵀP(y−c_B) − r` the bound is of
//! second order instead: with `δ = x − c`, `e = f(c, k(c)) − c_B` and the
//! mean-value matrix `J ∈ [∂f/∂x + ∂f/∂u·J_k](box)` (`f(x) = f(c) + J·δ`),
//! `g_ν(x) − g_ν(c) = δᵀ[Jᵀ(P+Pᵀ)e − ν(P+Pᵀ)(c−c_B)] + δᵀ(JᵀPJ − νP)δ`
//! exactly. The linear coefficients are the gradient at the centre up to the
//! width of `[J]`, and `JᵀPJ − νP` keeps the cancellation of the closed
//! loop's contraction: for a near-linear loop and `ν` near `1 − λ` it is
//! nearly negative semidefinite. The first-order form loses both (the two
//! gradient enclosures over the box are subtracted as independent intervals),
//! which near the boundary of a thin ellipsoid asked for ~10¹⁰ boxes.

use std::sync::atomic::{AtomicU64, Ordering};

use crate::engine::model::Model;
use crate::engine::model::system::Barrier;
use crate::engine::nn::mlp::EncloseWs;
use crate::engine::num::interval::{Interval, mul_up};
use crate::engine::num::quadratic::Quadratic;
use crate::engine::num::sets::BoxN;

/// Bisections below grid-cell size one source check may make in all; past
/// it a box that fails is reported as it is (the check fails, soundly).
pub const SOURCE_SPLIT_BUDGET: u64 = 4_000_000;
/// Bisections below one cell per coordinate, at most: a box `2^-16` of its
/// cell that still fails is reported as failing.
const DEPTH_PER_DIMENSION: u32 = 16;
/// Bisections of one cell, at most. A controller that breaks (3) on a small
/// region makes the boxes along the region's edge fail without a witness at
/// their centres; without a cap per cell they took the whole budget (~60 s).
/// The cart-pole's cells need far fewer (88 k boxes for 18 k cells).
const CELL_BISECTIONS: u64 = 2048;

/// How one grid cell is refined: the condition, where it is checked, the
/// bisections left to the whole check.
pub struct Refiner<'a> {
    pub model: &'a Model,
    pub state: &'a BoxN,
    pub eta: f64,
    /// `1 − γ`, the condition's multiplier of `B(x)`.
    pub base: f64,
    /// `R = S`: boxes outside `S` drop out, and `μ > 0` is allowed.
    pub sublevel: bool,
    /// Whether next states must be shown to lie in `X` box by box.
    pub check_next: bool,
    pub budget: &'a AtomicU64,
}

/// What the refinement of one cell shows.
#[derive(Debug, Clone)]
pub struct CellResult {
    /// Condition (3) holds on the cell's part of `R`.
    pub proven: bool,
    /// Every next state of the cell's part of `R` lies in `X` (as checked).
    pub next_inside: bool,
    /// The largest bound of a leaf (`B(f) − (1−γ)·B` plus the
    /// S-procedure's term), and that leaf: the failing box where the cell fails.
    pub bound: f64,
    pub worst: Option<BoxN>,
    /// Boxes bounded, and bisections made.
    pub boxes: u64,
    pub bisections: u64,
}

/// One box's enclosure.
struct BoxBound {
    /// Upper bound of `B(f(x, k(x))) − (1−γ)·B(x)` over the box's part of `R`.
    bound: f64,
    /// The centre lies in `R` and its condition value alone exceeds `−η`:
    /// a witness, no refinement can help.
    violated_at_centre: bool,
    next_inside: bool,
    /// The coordinate whose mean-value term is largest.
    split: usize,
}

/// Buffers of one thread.
#[derive(Default)]
pub struct RefineScratch {
    ws: EncloseWs,
    k_box: Vec<Interval>,
    jac_k: Vec<Interval>,
    f_box: Vec<Interval>,
    jac_f: Vec<Interval>,
    jac_cl: Vec<Interval>,
    grad_next: Vec<Interval>,
    grad_here: Vec<Interval>,
    slope: Vec<Interval>,
    q_grad: Vec<f64>,
    /// The quadratic form's parts: `Jᵀ(P+Pᵀ)e`, `(P+Pᵀ)(c−c_B)`, `JᵀPJ`.
    lin_next: Vec<Interval>,
    lin_here: Vec<Interval>,
    quad: Vec<Interval>,
    /// `P` row-major.
    p: Vec<f64>,
}

impl Refiner<'_> {
    /// Refine one cell depth first. After the first box that fails for good
    /// the remaining boxes are bounded once more and not split: the cell
    /// fails either way, and its report names the worst of them.
    pub fn refine(&self, cell: BoxN, s: &mut RefineScratch) -> CellResult {
        let n = cell.dim();
        let max_depth = DEPTH_PER_DIMENSION * n as u32;
        let mut out = CellResult {
            proven: true,
            next_inside: true,
            bound: f64::NEG_INFINITY,
            worst: None,
            boxes: 0,
            bisections: 0,
        };
        let mut splitting = true;
        let mut stack = vec![(cell, 0u32)];
        while let Some((b, depth)) = stack.pop() {
            if self.sublevel && self.outside_sublevel(&b, s) {
                continue;
            }
            let e = self.bound_box(&b, s);
            out.boxes += 1;
            // `sum_up` made an undefined bound +∞; `!(x <= y)` fails it.
            let holds = e.bound <= -self.eta;
            let next_ok = !self.check_next || e.next_inside;
            if !(holds && next_ok)
                && splitting
                && !e.violated_at_centre
                && depth < max_depth
                && out.bisections < CELL_BISECTIONS
                && self.take_bisection()
            {
                out.bisections += 1;
                let (left, right) = halves(&b, e.split);
                stack.push((right, depth + 1));
                stack.push((left, depth + 1));
                continue;
            }
            if !(holds && next_ok) {
                splitting = false;
            }
            out.proven &= holds;
            out.next_inside &= next_ok;
            if exceeds(e.bound, out.bound) {
                out.bound = e.bound;
                out.worst = Some(b);
            }
        }
        out
    }

    fn take_bisection(&self) -> bool {
        self.budget
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |left| {
                left.checked_sub(1)
            })
            .is_ok()
    }

    /// A sound proof that `B > 0` on the whole box.
    fn outside_sublevel(&self, b: &BoxN, s: &mut RefineScratch) -> bool {
        match &self.model.barrier {
            Barrier::Quadratic(q) => {
                let (c, r) = centre_radius(b);
                s.q_grad.resize(b.dim(), 0.0);
                q.lower_bound_on_box(&c, &r, &mut s.q_grad) > 0.0
            }
            other => other
                .enclose_value(&b.intervals())
                .is_ok_and(|v| v.lo() > 0.0),
        }
    }

    /// The mean-value bound of the condition over one box (an undefined
    /// enclosure anywhere makes it +∞).
    fn bound_box(&self, b: &BoxN, s: &mut RefineScratch) -> BoxBound {
        let unbounded = BoxBound {
            bound: f64::INFINITY,
            violated_at_centre: false,
            next_inside: false,
            split: widest(b),
        };
        self.enclose(b, s)
            .map_or(unbounded, |parts| self.decide(b, &parts, s))
    }

    /// Enclosures over the box: the closed loop's Jacobian (into
    /// `s.jac_cl`), `∇B` over the next states and over the box (into
    /// `s.grad_next`, `s.grad_here`), and the point values at the centre.
    fn enclose(&self, b: &BoxN, s: &mut RefineScratch) -> Result<Parts, ()> {
        let (n, m) = (b.dim(), self.model.controller.m());
        let model = self.model;
        let x = b.intervals();
        let (c, r) = centre_radius(b);
        let xc: Vec<Interval> = c.iter().map(|&v| Interval::point(v)).collect();
        resize(&mut s.k_box, m);
        resize(&mut s.jac_k, m * n);
        resize(&mut s.f_box, n);
        resize(&mut s.jac_f, n * (n + m));
        resize(&mut s.jac_cl, n * n);
        resize(&mut s.grad_next, n);
        resize(&mut s.grad_here, n);
        let err = |_| ();
        model
            .controller
            .enclose_jacobian(&x, &mut s.k_box, &mut s.jac_k, &mut s.ws)
            .map_err(err)?;
        let xu: Vec<Interval> = x.iter().chain(&s.k_box).copied().collect();
        model
            .known_source()
            .enclose_jacobian(&xu, &mut s.f_box, &mut s.jac_f)
            .map_err(err)?;
        for i in 0..n {
            for j in 0..n {
                let mut v = s.jac_f[i * (n + m) + j];
                for k in 0..m {
                    v = v + s.jac_f[i * (n + m) + n + k] * s.jac_k[k * n + j];
                }
                s.jac_cl[i * n + j] = v;
            }
        }
        // The centre's values, enclosed: k(c), f(c, k(c)), B there and at c.
        let mut k_c = vec![Interval::ZERO; m];
        let mut unused = vec![Interval::ZERO; m * n];
        model
            .controller
            .enclose_jacobian(&xc, &mut k_c, &mut unused, &mut s.ws)
            .map_err(err)?;
        let xu_c: Vec<Interval> = xc.iter().chain(&k_c).copied().collect();
        let mut f_c = vec![Interval::ZERO; n];
        model.known_source().enclose(&xu_c, &mut f_c).map_err(err)?;
        // Next states: f(c) + J·(x − c), intersected with the direct enclosure.
        let next: Vec<Interval> = (0..n)
            .map(|i| {
                let spread = (0..n).fold(f_c[i], |acc, j| {
                    acc + s.jac_cl[i * n + j] * Interval::new(-r[j], r[j])
                });
                intersect(spread, s.f_box[i])
            })
            .collect();
        model
            .barrier
            .enclose_gradient(&next, &mut s.grad_next, &mut s.ws)
            .map_err(err)?;
        model
            .barrier
            .enclose_gradient(&x, &mut s.grad_here, &mut s.ws)
            .map_err(err)?;
        if let Barrier::Quadratic(q) = &model.barrier {
            quadratic_parts(q, &f_c, &c, s);
        }
        Ok(Parts {
            b_next_c: model.barrier.enclose_value(&f_c).map_err(err)?,
            b_c: model.barrier.enclose_value(&xc).map_err(err)?,
            next,
            r,
        })
    }

    fn decide(&self, b: &BoxN, p: &Parts, s: &mut RefineScratch) -> BoxBound {
        let n = b.dim();
        // ∇(B∘F) over the box: J_clᵀ·∇B(next).
        resize(&mut s.slope, n);
        for j in 0..n {
            s.slope[j] = (0..n).fold(Interval::ZERO, |acc, i| {
                acc + s.jac_cl[i * n + j] * s.grad_next[i]
            });
        }
        let nu = self.best_multiplier(p, s);
        let (bound, split) = self.bound_at(nu, p, s);
        let centre_in_region = !self.sublevel || p.b_c.hi() <= 0.0;
        let at_centre = p.b_next_c - p.b_c * self.base;
        let next_inside = (0..n)
            .all(|i| self.state.lo[i] <= p.next[i].lo() && p.next[i].hi() <= self.state.hi[i]);
        BoxBound {
            bound,
            violated_at_centre: centre_in_region && at_centre.lo() > -self.eta,
            next_inside,
            split,
        }
    }

    /// The bound for multiplier `ν` and the coordinate of its largest term:
    /// `sup(B(f(c)) − ν·B(c)) + Σ_j |[∇(B∘F)]_j − ν·[∇B]_j|·r_j`, rounded up.
    fn bound_at(&self, nu: f64, p: &Parts, s: &RefineScratch) -> (f64, usize) {
        if matches!(self.model.barrier, Barrier::Quadratic(_)) {
            return quadratic_bound_at(nu, p, s);
        }
        // Each addition rounded to nearest, then up by an ulp: an upper
        // bound without a buffer (this runs ~45 times a box).
        let mut sum = (p.b_next_c - p.b_c * nu).hi();
        let mut split = (0, f64::NEG_INFINITY);
        for (j, &r) in p.r.iter().enumerate() {
            let t = mul_up((s.slope[j] - s.grad_here[j] * nu).mag(), r);
            if t > split.1 {
                split = (j, t);
            }
            sum = (sum + t).next_up();
        }
        (sum, split.0)
    }

    /// `1 − γ` outside `S`; on `S` the `ν ≥ 1 − γ` of the smallest bound,
    /// by golden-section search on `[1 − γ, 1 − γ + 4]` (the bound is convex
    /// in `ν`: a linear term plus magnitudes of affine intervals).
    fn best_multiplier(&self, p: &Parts, s: &RefineScratch) -> f64 {
        if !self.sublevel {
            return self.base;
        }
        let ratio = 0.5 * (5f64.sqrt() - 1.0);
        let (mut lo, mut hi) = (self.base, self.base + 4.0);
        let at = |nu: f64| self.bound_at(nu, p, s).0;
        let (mut a, mut b) = (hi - ratio * (hi - lo), lo + ratio * (hi - lo));
        let (mut fa, mut fb) = (at(a), at(b));
        for _ in 0..40 {
            if fa <= fb {
                hi = b;
                (b, fb) = (a, fa);
                a = hi - ratio * (hi - lo);
                fa = at(a);
            } else {
                lo = a;
                (a, fa) = (b, fb);
                b = lo + ratio * (hi - lo);
                fb = at(b);
            }
        }
        let best = 0.5 * (lo + hi);
        if at(best) <= at(self.base) {
            best
        } else {
            self.base
        }
    }
}

/// Point values and enclosures of one box (the gradients are in the scratch).
struct Parts {
    b_next_c: Interval,
    b_c: Interval,
    next: Vec<Interval>,
    r: Vec<f64>,
}

/// `a > b`, with an undefined `a` (NaN) counted as exceeding: a worst box
/// is never lost to a false comparison.
pub fn exceeds(a: f64, b: f64) -> bool {
    !matches!(
        a.partial_cmp(&b),
        Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
    )
}

fn resize(v: &mut Vec<Interval>, len: usize) {
    v.clear();
    v.resize(len, Interval::ZERO);
}

/// The box's computed centre and half-widths rounded up, so that
/// `c ± r` contains the box.
fn centre_radius(b: &BoxN) -> (Vec<f64>, Vec<f64>) {
    let c = b.center();
    let r = (0..b.dim())
        .map(|j| (b.hi[j] - c[j]).max(c[j] - b.lo[j]).next_up())
        .collect();
    (c, r)
}

/// Both enclosures hold, so their intersection does; rounding can make
/// them disjoint only when one is degenerate, and then the first is kept.
fn intersect(a: Interval, b: Interval) -> Interval {
    let (lo, hi) = (a.lo().max(b.lo()), a.hi().min(b.hi()));
    if lo <= hi { Interval::new(lo, hi) } else { a }
}

fn widest(b: &BoxN) -> usize {
    let w = b.widths();
    (0..b.dim())
        .max_by(|&i, &j| w[i].total_cmp(&w[j]))
        .unwrap_or(0)
}

/// The two halves of a box along coordinate `j`; their union is the box
/// whatever the rounding of the midpoint.
fn halves(b: &BoxN, j: usize) -> (BoxN, BoxN) {
    let mid = 0.5 * b.lo[j] + 0.5 * b.hi[j];
    let (mut left, mut right) = (b.clone(), b.clone());
    left.hi[j] = mid;
    right.lo[j] = mid;
    (left, right)
}

/// The `ν`-independent parts of the quadratic form over the box (see the
/// module's text), in interval arithmetic, into the scratch.
fn quadratic_parts(q: &Quadratic, f_c: &[Interval], c: &[f64], s: &mut RefineScratch) {
    let n = c.len();
    let sym = |i: usize, j: usize| Interval::point(q.p[(i, j)]) + Interval::point(q.p[(j, i)]);
    let e: Vec<Interval> = (0..n).map(|i| f_c[i] - Interval::point(q.c[i])).collect();
    let here: Vec<Interval> = (0..n)
        .map(|i| Interval::point(c[i]) - Interval::point(q.c[i]))
        .collect();
    let w: Vec<Interval> = (0..n)
        .map(|i| (0..n).fold(Interval::ZERO, |acc, k| acc + sym(i, k) * e[k]))
        .collect();
    resize(&mut s.lin_next, n);
    resize(&mut s.lin_here, n);
    resize(&mut s.quad, n * n);
    s.p.clear();
    s.p.extend((0..n * n).map(|ij| q.p[(ij / n, ij % n)]));
    for j in 0..n {
        s.lin_next[j] = (0..n).fold(Interval::ZERO, |acc, i| acc + s.jac_cl[i * n + j] * w[i]);
        s.lin_here[j] = (0..n).fold(Interval::ZERO, |acc, k| acc + sym(j, k) * here[k]);
    }
    // P·J, then Jᵀ·(P·J).
    let pj: Vec<Interval> = (0..n * n)
        .map(|ij| {
            let (i, j) = (ij / n, ij % n);
            (0..n).fold(Interval::ZERO, |acc, k| {
                acc + s.jac_cl[k * n + j] * q.p[(i, k)]
            })
        })
        .collect();
    for i in 0..n {
        for j in 0..n {
            s.quad[i * n + j] = (0..n).fold(Interval::ZERO, |acc, k| {
                acc + s.jac_cl[k * n + i] * pj[k * n + j]
            });
        }
    }
}

/// `sup g_ν(c) + Σ_j |a_j|·r_j + Σ_i max(0, M_ii)·r_i² + Σ_{i<j} |M_ij + M_ji|·r_i·r_j`
/// with `a = Jᵀ(P+Pᵀ)e − ν(P+Pᵀ)(c−c_B)`, `M = JᵀPJ − νP` (`ν ≥ 0`), rounded
/// up, and the coordinate with the largest share.
fn quadratic_bound_at(nu: f64, p: &Parts, s: &RefineScratch) -> (f64, usize) {
    let Parts { r, .. } = p;
    let n = r.len();
    let m = |i: usize, j: usize| s.quad[i * n + j] - Interval::point(s.p[i * n + j]) * nu;
    let mut sum = (p.b_next_c - p.b_c * nu).hi();
    let mut share = vec![0.0; n];
    for i in 0..n {
        let linear = mul_up((s.lin_next[i] - s.lin_here[i] * nu).mag(), r[i]);
        let diagonal = mul_up(m(i, i).hi().max(0.0), mul_up(r[i], r[i]));
        share[i] = (share[i] + linear + diagonal).next_up();
        for j in i + 1..n {
            let t = mul_up((m(i, j) + m(j, i)).mag(), mul_up(r[i], r[j]));
            share[i] = (share[i] + 0.5 * t).next_up();
            share[j] = (share[j] + 0.5 * t).next_up();
        }
    }
    let mut split = 0;
    for (j, &t) in share.iter().enumerate() {
        sum = (sum + t).next_up();
        if t > share[split] {
            split = j;
        }
    }
    (sum, split)
}
