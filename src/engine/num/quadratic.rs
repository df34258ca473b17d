//! Exact computations for a quadratic barrier `B(x) = (x−c)ᵀP(x−c) − r`
//! (docs/design.md §1.5): vertex maxima, an exact box QP, gradient norms over the
//! sublevel set, ellipsoid extents and the generalised-eigenvalue check for
//! linear closed loops. These are what make 4-D cases possible.
//!
//! "Exact" means closed form with every rounding accounted for: values at
//! points are enclosed by interval arithmetic or by a rounding bound relative
//! to the magnitudes of their terms, `P⁻¹` enters only through
//! [`Quadratic::inverse_form_upper`], which bounds `gᵀP⁻¹g` from an
//! approximate inverse and its verified residual, and the one floating-point
//! solver result (the largest generalised eigenvalue) is widened by a slack
//! scaled by the condition of `P` and the size of the matrix.

use nalgebra::{DMatrix, DVector};

use crate::engine::num::interval::{Interval, inf_norm_rows, mul_up, sum_down, sum_up};
use crate::engine::num::sets::BoxN;

fn sqrt_up(x: f64) -> f64 {
    x.max(0.0).sqrt().next_up()
}

/// Why a matrix cannot be the `P` of a quadratic barrier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FormError {
    /// `P ≠ Pᵀ`. Every routine here reads one symmetric matrix — its value
    /// `yᵀPy`, its gradient `2Py = (P + Pᵀ)y`, its Cholesky factor (which
    /// reads a triangle) — so an asymmetric one would make them describe
    /// different forms; job validation passes `P`'s symmetric part.
    Asymmetric,
    /// Cholesky's recurrence in interval arithmetic does not prove `P`
    /// positive definite (it is not, or is too close to singular to tell).
    NotPositiveDefinite,
}

/// `B(x) = (x−c)ᵀP(x−c) − r` with `P` symmetric and proven positive definite
/// (built only by [`Quadratic::new`], which checks both).
#[derive(Debug, Clone)]
pub struct Quadratic {
    pub p: DMatrix<f64>,
    pub r: f64,
    pub c: DVector<f64>,
    p_inv: DMatrix<f64>,
    /// Lower Cholesky factor of `P`.
    l: DMatrix<f64>,
    /// `P` row-major, for the per-cell relevance test.
    p_rows: Vec<f64>,
    /// A verified upper bound of `‖P⁻¹‖_∞` (+∞ when it could not be verified).
    inverse_norm: f64,
}

impl Quadratic {
    /// `P` must be exactly symmetric and provably positive definite; both
    /// decisions are invariant under scaling `P` by a power of two, so a
    /// form is accepted at `P ~ 1e-12` exactly when it is at `P ~ 1`.
    pub fn new(p: DMatrix<f64>, r: f64, c: DVector<f64>) -> Result<Quadratic, FormError> {
        if p != p.transpose() {
            return Err(FormError::Asymmetric);
        }
        let n = c.len();
        let enclosed: Vec<Interval> = p.transpose().iter().map(|v| Interval::point(*v)).collect();
        if !proven_positive_definite(&enclosed, n) {
            return Err(FormError::NotPositiveDefinite);
        }
        let chol = p.clone().cholesky().ok_or(FormError::NotPositiveDefinite)?;
        let l = chol.l();
        let p_inv = chol.inverse();
        let p_rows = (0..n * n).map(|k| p[(k / n, k % n)]).collect();
        let inverse_norm = verified_inverse_norm(&p, &p_inv);
        Ok(Quadratic {
            p,
            r,
            c,
            p_inv,
            l,
            p_rows,
            inverse_norm,
        })
    }

    /// A rigorous upper bound of `gᵀP⁻¹g`. With `z = Z·g` for the computed
    /// inverse `Z` and the residual `ρ = g − P·z` (enclosed in intervals),
    /// `P⁻¹g = z + P⁻¹ρ`, so `gᵀP⁻¹g ≤ gᵀz + ‖g‖₁·‖P⁻¹‖_∞·‖ρ‖_∞`.
    pub fn inverse_form_upper(&self, g: &[f64]) -> f64 {
        let n = self.dim();
        let z: Vec<f64> = (0..n)
            .map(|i| (0..n).map(|j| self.p_inv[(i, j)] * g[j]).sum())
            .collect();
        let gz = (0..n).fold(Interval::ZERO, |s, i| s + Interval::point(g[i]) * z[i]);
        let residual = (0..n)
            .map(|i| {
                let pz = (0..n).fold(Interval::ZERO, |s, j| {
                    s + Interval::point(self.p[(i, j)]) * z[j]
                });
                (Interval::point(g[i]) - pz).mag()
            })
            .fold(0.0, f64::max);
        let g1 = sum_up(&g.iter().map(|v| v.abs()).collect::<Vec<_>>());
        let correction = if residual == 0.0 {
            0.0
        } else {
            mul_up(mul_up(g1, self.inverse_norm), residual)
        };
        sum_up(&[gz.hi(), correction])
    }

    /// `B` at a point, enclosed.
    fn value_enclosed(&self, x: &[f64]) -> Interval {
        let n = self.dim();
        let y: Vec<Interval> = (0..n)
            .map(|j| Interval::point(x[j]) - Interval::point(self.c[j]))
            .collect();
        let mut value = Interval::point(-self.r);
        for i in 0..n {
            let row = (0..n).fold(Interval::ZERO, |s, j| s + y[j] * self.p[(i, j)]);
            value = value + y[i] * row;
        }
        value
    }

    /// `∇B = (P + Pᵀ)(x − c) = 2P(x − c)` at a point (`P` is symmetric), enclosed.
    fn gradient_enclosed(&self, x: &[f64]) -> Vec<Interval> {
        let n = self.dim();
        (0..n)
            .map(|i| {
                (0..n).fold(Interval::ZERO, |s, j| {
                    s + (Interval::point(x[j]) - Interval::point(self.c[j])) * self.p[(i, j)]
                }) * 2.0
            })
            .collect()
    }

    pub fn dim(&self) -> usize {
        self.c.len()
    }

    pub fn value(&self, x: &[f64]) -> f64 {
        let n = self.dim();
        let mut s = 0.0;
        for i in 0..n {
            let yi = x[i] - self.c[i];
            let mut row = 0.0;
            for j in 0..n {
                row += self.p[(i, j)] * (x[j] - self.c[j]);
            }
            s += yi * row;
        }
        s - self.r
    }

    /// A bound on `|computed value(x) − exact B(x)|` over the box `x`:
    /// `y_j = x_j − c_j` is rounded once, then `Σ_i y_i·(Σ_j p_ij·y_j) − r`
    /// has `n + 3` roundings per term, relative to `Σ|p_ij||y_i||y_j| + r`.
    pub fn rounding_bound(&self, x: &[crate::engine::num::interval::Interval]) -> f64 {
        let n = self.dim();
        let y: Vec<f64> = (0..n)
            .map(|j| (x[j] - crate::engine::num::interval::Interval::point(self.c[j])).mag())
            .collect();
        let mut magnitude = self.r.abs();
        for i in 0..n {
            for j in 0..n {
                magnitude += self.p_rows[i * n + j].abs() * y[i] * y[j];
            }
        }
        (n as f64 + 4.0) * f64::EPSILON * magnitude * (1.0 + 4.0 * f64::EPSILON) + f64::MIN_POSITIVE
    }

    /// `∇B(x) = (P + Pᵀ)(x − c) = 2P(x − c)` (`P` is symmetric).
    pub fn gradient(&self, x: &[f64], out: &mut [f64]) {
        let n = self.dim();
        for i in 0..n {
            let mut row = 0.0;
            for j in 0..n {
                row += self.p[(i, j)] * (x[j] - self.c[j]);
            }
            out[i] = 2.0 * row;
        }
    }

    /// Exact maximum over a box: a convex function peaks at a vertex.
    pub fn max_over_box(&self, b: &BoxN) -> (f64, Vec<f64>) {
        let mut best = (f64::NEG_INFINITY, b.lo.clone());
        for k in 0..1usize << b.dim() {
            let v = b.vertex(k);
            let val = self.value(&v);
            if val > best.0 {
                best = (val, v);
            }
        }
        (
            sum_up(&[best.0, self.rounding_bound(&b.intervals())]),
            best.1,
        )
    }

    /// Exact minimum over a box by enumerating active sets: every coordinate
    /// at its lower end, its upper end, or free (then the free block solves
    /// the stationarity equations). The convex QP's minimiser is the best
    /// feasible candidate. `3^n` systems: used for `n ≤ 10`. The returned
    /// value is a rigorous lower bound whatever the solver's rounding: by
    /// convexity `B(x) ≥ B(x̃) + ∇B(x̃)ᵀ(x − x̃)` for the best candidate `x̃`,
    /// minimised over the box coordinate by coordinate, all in intervals.
    pub fn min_over_box(&self, b: &BoxN) -> (f64, Vec<f64>) {
        let n = self.dim();
        let mut best = (f64::INFINITY, b.center());
        let mut code = vec![0u8; n];
        let total = 3usize.pow(n as u32);
        for k in 0..total {
            let mut t = k;
            for slot in code.iter_mut() {
                *slot = (t % 3) as u8;
                t /= 3;
            }
            if let Some(x) = self.candidate(b, &code) {
                let val = self.value(&x);
                if val < best.0 {
                    best = (val, x);
                }
            }
        }
        (self.lower_bound_from(b, &best.1), best.1)
    }

    /// `min_{x ∈ b} B(x̃) + ∇B(x̃)ᵀ(x − x̃)`, rounded down.
    fn lower_bound_from(&self, b: &BoxN, x: &[f64]) -> f64 {
        let g = self.gradient_enclosed(x);
        let mut terms = vec![self.value_enclosed(x).lo()];
        for j in 0..self.dim() {
            let to = |end: f64| (g[j] * (Interval::point(end) - Interval::point(x[j]))).lo();
            terms.push(to(b.lo[j]).min(to(b.hi[j])));
        }
        sum_down(&terms)
    }

    fn candidate(&self, b: &BoxN, code: &[u8]) -> Option<Vec<f64>> {
        let n = self.dim();
        let mut x = vec![0.0; n];
        let free: Vec<usize> = (0..n).filter(|&j| code[j] == 0).collect();
        for j in 0..n {
            match code[j] {
                1 => x[j] = b.lo[j],
                2 => x[j] = b.hi[j],
                _ => {}
            }
        }
        if !free.is_empty() {
            // P_FF (x_F − c_F) = −P_FX (x_X − c_X)
            let f = free.len();
            let pff = DMatrix::from_fn(f, f, |a, c| self.p[(free[a], free[c])]);
            let rhs = DVector::from_fn(f, |a, _| {
                -(0..n)
                    .filter(|j| code[*j] != 0)
                    .map(|j| self.p[(free[a], j)] * (x[j] - self.c[j]))
                    .sum::<f64>()
            });
            let sol = pff.cholesky()?.solve(&rhs);
            for (a, &j) in free.iter().enumerate() {
                let v = sol[a] + self.c[j];
                // Any point of the box gives a sound bound (the convexity
                // bound at it); the tolerance, relative to the box's width so
                // that it means the same at every scale, only decides which
                // active sets are tried.
                let tol = 1e-9 * (b.hi[j] - b.lo[j]);
                if v < b.lo[j] - tol || v > b.hi[j] + tol {
                    return None;
                }
                x[j] = v.clamp(b.lo[j], b.hi[j]);
            }
        }
        Some(x)
    }

    /// A cheap sound lower bound of `B` over the box `center ± radius`:
    /// `B(x_c + δ) = B(x_c) + ∇B(x_c)ᵀδ + δᵀPδ ≥ B(x_c) − Σ_j |∇B(x_c)_j| r_j`.
    /// `grad` receives `∇B(x_c)`. One pass computes `P(x_c − c)` for both
    /// terms (this runs for every cell of a grid), and the rounding slack is
    /// relative to the magnitudes of the terms, not to the result, which
    /// cancels near the boundary of `{B ≤ 0}`.
    pub fn lower_bound_near(&self, center: &[f64], radius: &[f64], grad: &mut [f64]) -> f64 {
        let n = self.dim();
        let (mut quad, mut lin, mut magnitude) = (0.0, 0.0, self.r);
        for i in 0..n {
            let row = &self.p_rows[i * n..(i + 1) * n];
            let (mut py, mut abs_py) = (0.0, 0.0);
            for (j, p) in row.iter().enumerate() {
                let y = center[j] - self.c[j];
                py += p * y;
                abs_py += (p * y).abs();
            }
            let yi = center[i] - self.c[i];
            grad[i] = 2.0 * py;
            quad += yi * py;
            lin += 2.0 * py.abs() * radius[i];
            magnitude += yi.abs() * abs_py + 2.0 * abs_py * radius[i];
        }
        // Each term carries at most (n + 3) roundings of relative 2⁻⁵³; a
        // product that underflows errs by up to 2⁻¹⁰⁷⁵ absolutely instead,
        // which the floor of `MIN_POSITIVE` covers for `n² < 2⁵²`.
        let slack = (n + 4) as f64 * f64::EPSILON * magnitude + f64::MIN_POSITIVE;
        (quad - self.r - lin - slack).next_down()
    }

    /// A sound lower bound of `B` over the box `center ± radius` that
    /// decides whether the box meets `{B ≤ 0}` as the box QP would: where
    /// the cheap first-order bound ([`Quadratic::lower_bound_near`]) is not
    /// positive although `B(center) > 0`, projected coordinate descent finds
    /// the box's minimiser `x̃` approximately, and the convexity bound at `x̃`
    /// (rigorous whatever the descent's accuracy) replaces it when larger.
    /// `grad` receives `∇B(center)`.
    pub fn lower_bound_on_box(&self, center: &[f64], radius: &[f64], grad: &mut [f64]) -> f64 {
        let first = self.lower_bound_near(center, radius, grad);
        if first > 0.0 || self.value(center) <= 0.0 {
            return first;
        }
        // Rounded outward, so the box bounded is never smaller than the one asked about.
        let b = BoxN::new(
            center
                .iter()
                .zip(radius)
                .map(|(c, r)| (c - r).next_down())
                .collect(),
            center
                .iter()
                .zip(radius)
                .map(|(c, r)| (c + r).next_up())
                .collect(),
        );
        let minimiser = self.descend_on_box(&b, center);
        first.max(self.lower_bound_from(&b, &minimiser))
    }

    /// Projected coordinate descent for `min_{x ∈ b} B(x)` from `start`:
    /// each step minimises `B` exactly along one coordinate and clamps to the
    /// box; `P(x − c)` is updated by a column per step. An approximation —
    /// callers bound the minimum from its result by convexity.
    fn descend_on_box(&self, b: &BoxN, start: &[f64]) -> Vec<f64> {
        const SWEEPS: usize = 8;
        let n = self.dim();
        let mut x = start.to_vec();
        let mut py: Vec<f64> = (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| self.p_rows[i * n + j] * (x[j] - self.c[j]))
                    .sum()
            })
            .collect();
        for _ in 0..SWEEPS {
            for i in 0..n {
                let pii = self.p_rows[i * n + i];
                let step = (x[i] - py[i] / pii).clamp(b.lo[i], b.hi[i]) - x[i];
                if step == 0.0 {
                    continue;
                }
                x[i] += step;
                for (k, v) in py.iter_mut().enumerate() {
                    *v += self.p_rows[k * n + i] * step;
                }
            }
        }
        x
    }

    /// `sup ‖∇B‖₁` over the ellipsoid `{B ≤ 0}`: `max_s 2·sqrt(r·sᵀPs)` over
    /// sign vectors `s` (the dual of the ∞-norm is the 1-norm).
    pub fn grad_l1_on_sublevel(&self) -> f64 {
        let n = self.dim();
        let mut best: f64 = 0.0;
        for k in 0..1usize << n.saturating_sub(1) {
            let s: Vec<f64> = (0..n)
                .map(|j| if k >> j & 1 == 1 { -1.0 } else { 1.0 })
                .collect();
            // Products with signs are exact; only the sum rounds.
            let terms: Vec<f64> = (0..n * n)
                .map(|k| s[k / n] * self.p_rows[k] * s[k % n])
                .collect();
            best = best.max(2.0 * sqrt_up(mul_up(self.r, sum_up(&terms))));
        }
        best
    }

    /// `sup ‖∇B‖₁` over a box: `‖2P(y − c)‖₁` is convex in `y`, so a vertex attains it.
    pub fn grad_l1_on_box(&self, b: &BoxN) -> f64 {
        let mut best: f64 = 0.0;
        for k in 0..1usize << b.dim() {
            let g = self.gradient_enclosed(&b.vertex(k));
            best = best.max(sum_up(&g.iter().map(|v| v.mag()).collect::<Vec<_>>()));
        }
        best
    }

    /// The bounding box of the ellipsoid `{B ≤ 0}`: `c_j ± sqrt(r·(P⁻¹)_jj)`.
    pub fn sublevel_hull(&self) -> BoxN {
        let half = self.sublevel_half_widths();
        let n = self.dim();
        BoxN::new(
            (0..n).map(|j| sum_down(&[self.c[j], -half[j]])).collect(),
            (0..n).map(|j| sum_up(&[self.c[j], half[j]])).collect(),
        )
    }

    /// `sup_{B ≤ 0} |x_j − c_j| = sqrt(r·(P⁻¹)_jj)`, rounded up.
    pub fn sublevel_half_widths(&self) -> Vec<f64> {
        let n = self.dim();
        (0..n)
            .map(|j| {
                let e: Vec<f64> = (0..n).map(|i| f64::from(u8::from(i == j))).collect();
                sqrt_up(mul_up(self.r, self.inverse_form_upper(&e)))
            })
            .collect()
    }

    /// Range of `gᵀx + o` over the ellipsoid `{B ≤ 0}`: `gᵀc + o ± sqrt(r·gᵀP⁻¹g)`.
    pub fn linear_range_on_sublevel(&self, g: &[f64], o: f64) -> (f64, f64) {
        let n = self.dim();
        let mid = (0..n).fold(Interval::point(o), |s, i| {
            s + Interval::point(g[i]) * self.c[i]
        });
        let rad = sqrt_up(mul_up(self.r, self.inverse_form_upper(g)));
        (sum_down(&[mid.lo(), -rad]), sum_up(&[mid.hi(), rad]))
    }

    /// `max { B(A(x−c) + c) − (1−γ)·B(x) : B(x) ≤ 0 }` for a linear closed
    /// loop that fixes the centre: with `y = x − c` the objective is
    /// `yᵀ(AᵀPA − (1−γ)P)y − γr`, whose maximum over `yᵀPy ≤ r` is
    /// `r·max(λ − (1−γ), 0) − γr` with `λ` the largest generalised
    /// eigenvalue of `(AᵀPA, P)`. `None` when no bound of `λ` could be
    /// proven (the caller then checks on a grid).
    pub fn max_linear_step_on_sublevel(&self, a_cl: &DMatrix<f64>, gamma: f64) -> Option<f64> {
        let lambda = self.pencil_eigenvalue_bound(a_cl)?;
        let excess = sum_up(&[lambda, -sum_down(&[1.0, -gamma])]).max(0.0);
        Some(sum_up(&[mul_up(self.r, excess), mul_up(-gamma, self.r)]))
    }

    /// A proven upper bound `μ` of the largest generalised eigenvalue of
    /// `(AᵀPA, P)`. The eigenvalue solver's estimate (of
    /// `L⁻¹AᵀPAL⁻ᵀ`, `P = LLᵀ`) is only a guess: `μ` is accepted once
    /// `μP − AᵀPA`, enclosed in intervals, is proven positive definite by
    /// interval Cholesky — then `yᵀAᵀPAy < μ·yᵀPy` for every `y ≠ 0`,
    /// whatever the solver's or the factor's errors. The slack above the
    /// guess starts at `2⁻⁴⁰` of `M`'s size (a pencil, like `M`, is
    /// unchanged when the states are scaled) and grows 16-fold per try.
    fn pencil_eigenvalue_bound(&self, a_cl: &DMatrix<f64>) -> Option<f64> {
        let n = self.dim();
        let apa = a_cl.transpose() * &self.p * a_cl;
        let l_inv = self.l.clone().try_inverse()?;
        let m = &l_inv * &apa * l_inv.transpose();
        let sym = (&m + m.transpose()) * 0.5;
        let guess = sym
            .symmetric_eigenvalues()
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        if !guess.is_finite() {
            return None;
        }
        let enclosed_apa = self.enclose_congruence(a_cl);
        let size = sym.amax().max(guess.abs());
        let mut slack = (size * 2f64.powi(-40)).max(f64::MIN_POSITIVE);
        for _ in 0..12 {
            let mu = sum_up(&[guess, slack]);
            let q: Vec<Interval> = (0..n * n)
                .map(|k| Interval::point(self.p_rows[k]) * mu - enclosed_apa[k])
                .collect();
            if proven_positive_definite(&q, n) {
                return Some(mu);
            }
            slack *= 16.0;
        }
        None
    }

    /// `AᵀPA` in interval arithmetic, row-major.
    fn enclose_congruence(&self, a: &DMatrix<f64>) -> Vec<Interval> {
        let n = self.dim();
        let pa: Vec<Interval> = (0..n * n)
            .map(|k| {
                let (i, j) = (k / n, k % n);
                (0..n).fold(Interval::ZERO, |s, t| {
                    s + Interval::point(self.p_rows[i * n + t]) * a[(t, j)]
                })
            })
            .collect();
        (0..n * n)
            .map(|k| {
                let (i, j) = (k / n, k % n);
                (0..n).fold(Interval::ZERO, |s, t| s + pa[t * n + j] * a[(t, i)])
            })
            .collect()
    }
}

/// Whether every symmetric matrix whose entries lie in the intervals `a`
/// (row-major `n × n`; only the lower triangle is read) is positive
/// definite: Cholesky's recurrence run in interval arithmetic contains the
/// exact recurrence of each of them, so pivots whose enclosures stay above
/// 0 prove it. (A floating-point factorisation that succeeds proves
/// nothing near singularity, and an absolute threshold on its pivots would
/// depend on the scale of `P`.)
fn proven_positive_definite(a: &[Interval], n: usize) -> bool {
    let mut l = vec![Interval::ZERO; n * n];
    for j in 0..n {
        let pivot = (0..j).fold(a[j * n + j], |s, k| s - l[j * n + k].sqr());
        if !(pivot.lo() > 0.0 && pivot.is_finite()) {
            return false;
        }
        let root = pivot.sqrt();
        l[j * n + j] = root;
        for i in j + 1..n {
            let s = (0..j).fold(a[i * n + j], |s, k| s - l[i * n + k] * l[j * n + k]);
            l[i * n + j] = s / root;
        }
    }
    true
}

/// A verified upper bound of `‖P⁻¹‖_∞` from an approximate inverse `Z`:
/// with `θ = ‖I − P·Z‖_∞ < 1` (enclosed in intervals),
/// `‖P⁻¹‖_∞ ≤ ‖Z‖_∞ / (1 − θ)`. +∞ when `θ ≥ 1` (P too ill-conditioned to verify).
fn verified_inverse_norm(p: &DMatrix<f64>, z: &DMatrix<f64>) -> f64 {
    let n = p.nrows();
    let residual_rows = (0..n).map(|i| {
        (0..n).map(move |j| {
            let pz = (0..n).fold(Interval::ZERO, |s, k| {
                s + Interval::point(p[(i, k)]) * z[(k, j)]
            });
            (Interval::point(f64::from(u8::from(i == j))) - pz).mag()
        })
    });
    let theta = inf_norm_rows(residual_rows);
    let z_norm = inf_norm_rows((0..n).map(|i| (0..n).map(move |j| z[(i, j)])));
    if theta < 1.0 {
        (z_norm / (1.0 - theta).next_down()).next_up()
    } else {
        f64::INFINITY
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pendulum() -> Quadratic {
        Quadratic::new(
            DMatrix::from_row_slice(
                2,
                2,
                &[
                    9.422186946060691,
                    3.875479232178473,
                    3.875479232178473,
                    5.294363426255716,
                ],
            ),
            1.0,
            DVector::zeros(2),
        )
        .unwrap()
    }

    #[test]
    fn only_a_symmetric_positive_definite_matrix_is_a_form() {
        let form =
            |p: &[f64]| Quadratic::new(DMatrix::from_row_slice(2, 2, p), 1.0, DVector::zeros(2));
        assert_eq!(
            form(&[2.0, 1.0, 0.0, 2.0]).err(),
            Some(FormError::Asymmetric)
        );
        assert_eq!(
            form(&[1.0, 2.0, 2.0, 1.0]).err(),
            Some(FormError::NotPositiveDefinite)
        );
        // Singular: f64 Cholesky may pass or fail on rounding; intervals refuse it.
        assert_eq!(
            form(&[1.0, 1.0, 1.0, 1.0]).err(),
            Some(FormError::NotPositiveDefinite)
        );
        assert!(form(&[1.0, 0.5, 0.5, 1.0]).is_ok());
    }

    /// The decision and every closed form scale with `P`: a form that is
    /// accepted at `P ~ 1` is accepted at `P ~ 1e-12` and `1e12` (powers of
    /// two, so that the scaled matrices are exact), with the same extents
    /// up to the scale. An absolute threshold on pivots or on asymmetry
    /// would not be.
    #[test]
    fn positive_definiteness_is_decided_alike_at_every_scale() {
        for b in [1.0 - 2f64.powi(-30), 1.0, 1.0 + 2f64.powi(-30)] {
            let unit = [1.0, b, b, 1.0];
            let at_unit =
                Quadratic::new(DMatrix::from_row_slice(2, 2, &unit), 1.0, DVector::zeros(2));
            for k in [-40, 40] {
                let s = 2f64.powi(k);
                let p = DMatrix::from_row_slice(2, 2, &unit.map(|v| v * s));
                let scaled = Quadratic::new(p, 1.0, DVector::zeros(2));
                assert_eq!(scaled.is_ok(), at_unit.is_ok(), "b = {b}, scale 2^{k}");
                if let (Ok(a), Ok(c)) = (&at_unit, &scaled) {
                    let (ha, hc) = (a.sublevel_half_widths(), c.sublevel_half_widths());
                    let ratio = hc[0] / ha[0] * s.sqrt();
                    assert!((ratio - 1.0).abs() < 1e-9, "b = {b}: {ratio}");
                }
            }
            assert_eq!(at_unit.is_ok(), b < 1.0, "b = {b}");
        }
    }

    /// The step bound contains the exact largest generalised eigenvalue and
    /// is close to it, for a loop that rotates as well as contracts.
    #[test]
    fn the_step_bound_contains_the_exact_eigenvalue() {
        let p = DMatrix::from_row_slice(2, 2, &[2.0, 0.5, 0.5, 1.0]);
        let q = Quadratic::new(p.clone(), 1.0, DVector::zeros(2)).unwrap();
        let a = DMatrix::from_row_slice(2, 2, &[0.6, -0.3, 0.2, 0.7]);
        let apa = a.transpose() * &p * &a;
        // max over the unit circle of yᵀAᵀPAy / yᵀPy, densely.
        let sampled = (0..100_000)
            .map(|k| {
                let t = std::f64::consts::PI * k as f64 / 100_000.0;
                let y = DVector::from_column_slice(&[t.cos(), t.sin()]);
                (y.transpose() * &apa * &y)[0] / (y.transpose() * &p * &y)[0]
            })
            .fold(f64::NEG_INFINITY, f64::max);
        // γ = 1: the bound is r·max(λ, 0) − r.
        let bound = q.max_linear_step_on_sublevel(&a, 1.0).unwrap() + 1.0;
        assert!(bound >= sampled, "{bound} < {sampled}");
        assert!(bound - sampled < 1e-9, "{bound} vs {sampled}");
    }

    #[test]
    fn box_qp_matches_dense_sampling() {
        let q = pendulum();
        let b = BoxN::new(vec![0.2, -0.7], vec![0.6, 0.1]);
        let (min, _) = q.min_over_box(&b);
        let mut sampled = f64::INFINITY;
        for i in 0..=400 {
            for j in 0..=400 {
                let x = [0.2 + 0.4 * i as f64 / 400.0, -0.7 + 0.8 * j as f64 / 400.0];
                sampled = sampled.min(q.value(&x));
            }
        }
        assert!(min <= sampled);
        assert!(sampled - min < 1e-4, "{min} vs {sampled}");
    }

    #[test]
    fn case_study_constants_match_the_reference() {
        let q = pendulum();
        // docs/design.md §1.4: L_B over S = 9.480 (pendulum).
        assert!((q.grad_l1_on_sublevel() - 9.480).abs() < 5e-3);
        let x0 = BoxN::new(
            vec![-std::f64::consts::PI / 15.0; 2],
            vec![std::f64::consts::PI / 15.0; 2],
        );
        // (1): max B on X0 = -0.014465 (so eta 0.0132 passes).
        assert!((q.max_over_box(&x0).0 + 0.014465).abs() < 1e-5);
        // (2): min B on the slab x1 >= pi/6.
        let slab = BoxN::new(
            vec![std::f64::consts::FRAC_PI_6, -std::f64::consts::FRAC_PI_4],
            vec![std::f64::consts::FRAC_PI_4, std::f64::consts::FRAC_PI_4],
        );
        let (min, _) = q.min_over_box(&slab);
        assert!(min > 0.0132);
    }

    #[test]
    fn lower_bound_near_is_below_the_true_minimum() {
        let q = pendulum();
        let mut g = [0.0; 2];
        let lb = q.lower_bound_near(&[0.3, -0.1], &[0.05, 0.05], &mut g);
        let (min, _) = q.min_over_box(&BoxN::new(vec![0.25, -0.15], vec![0.35, -0.05]));
        assert!(lb <= min);
    }

    /// The box minimum must be a lower bound even where the computed value
    /// cancels to exactly 0: with `r = fl(a²)` rounded *up*, `B(a) = a² − r`
    /// is negative but computes as 0, so a slack relative to the result
    /// (what `min_over_box` once returned: `0 − 1e-10·|0| − 1e-300`) stays
    /// above the true minimum. The convexity bound in intervals does not.
    #[test]
    fn the_box_minimum_is_below_the_truth_where_the_value_cancels() {
        let a = (1..1000)
            .map(|k| 1.0 + k as f64 * 2f64.powi(-28))
            .find(|a: &f64| a.mul_add(*a, -(a * a)) < 0.0)
            .expect("some a whose square rounds up");
        let q = Quadratic::new(DMatrix::from_element(1, 1, 1.0), a * a, DVector::zeros(1)).unwrap();
        assert_eq!(q.value(&[a]), 0.0, "the computed value cancels");
        // a² − fl(a²) is exact in f64 (an error-free product).
        let truth = a.mul_add(a, -(a * a));
        let (min, at) = q.min_over_box(&BoxN::new(vec![a], vec![a + 1.0]));
        assert_eq!(at, vec![a]);
        assert!(min <= truth, "{min:e} above the true minimum {truth:e}");
        assert!(min > -1e-12, "{min:e}: sound but needlessly loose");
    }

    /// `P = [[1, b], [b, 1]]` with `b = 1 − k·2⁻²⁶` has condition ~2²⁶, so the
    /// Cholesky inverse is off by ~1e-8 relative on its diagonal and by
    /// O(1) on `gᵀP⁻¹g` for `g = (1, 1)`, where `P⁻¹`'s entries of ~2²⁵
    /// cancel to `2/(1 + b)`. A relative slack of 1e-10 on the computed
    /// inverse (the old `up`) misses both on some of these `P`; the
    /// verified inverse's residual term covers them. The exact values are
    /// closed forms correctly rounded in f64, so they are compared within 4 ulps.
    #[test]
    fn extents_of_an_ill_conditioned_ellipsoid_contain_the_exact_ones() {
        for k in 1..=16 {
            let b = 1.0 - k as f64 * 2f64.powi(-26);
            let p = DMatrix::from_row_slice(2, 2, &[1.0, b, b, 1.0]);
            let q = Quadratic::new(p, 1.0, DVector::zeros(2)).unwrap();
            // 1 − b² is exact: b has 27 significant bits.
            let half = (1.0 / (1.0 - b * b)).sqrt();
            let hull = q.sublevel_hull();
            let below = 1.0 - 4.0 * f64::EPSILON;
            assert!(
                hull.hi[0] >= half * below && hull.lo[1] <= -half * below,
                "k = {k}: {hull:?} vs ±{half}"
            );
            let along = (2.0 / (1.0 + b)).sqrt();
            let (lo, hi) = q.linear_range_on_sublevel(&[1.0, 1.0], 0.0);
            assert!(
                hi >= along * below && lo <= -along * below,
                "k = {k}: [{lo}, {hi}] vs ±{along}"
            );
            assert!(hi.is_finite(), "k = {k}: the inverse was not verified");
        }
    }

    /// Boxes of a grid around the ellipsoid's boundary: the box bound never
    /// exceeds the exact box minimum (3^n active sets), and it decides like
    /// it — a box is counted as meeting `{B ≤ 0}` exactly when the exact
    /// minimum is ≤ 0, up to a margin of 1e-9 — while the first-order bound
    /// counts boxes that do not.
    #[test]
    fn the_box_bound_decides_relevance_as_the_box_qp_does() {
        let q = pendulum();
        let h = 0.02;
        let (mut exact, mut first_order, mut ours) = (0, 0, 0);
        let mut g = [0.0; 2];
        for i in 0..60 {
            for j in 0..100 {
                let c = [-0.6 + h * (i as f64 + 0.5), -1.0 + h * (j as f64 + 0.5)];
                let r = [0.5 * h; 2];
                let cell = BoxN::new(
                    vec![c[0] - r[0], c[1] - r[1]],
                    vec![c[0] + r[0], c[1] + r[1]],
                );
                let (min, _) = q.min_over_box(&cell);
                let bound = q.lower_bound_on_box(&c, &r, &mut g);
                assert!(bound <= min + 1e-12, "{c:?}: {bound} > {min}");
                if min.abs() > 1e-9 {
                    assert_eq!(bound <= 0.0, min <= 0.0, "{c:?}: {bound} vs {min}");
                }
                exact += u32::from(min <= 0.0);
                first_order += u32::from(q.lower_bound_near(&c, &r, &mut g) <= 0.0);
                ours += u32::from(bound <= 0.0);
            }
        }
        assert!(first_order > exact, "{first_order} vs {exact}");
        assert!(ours.abs_diff(exact) <= 2, "{ours} vs {exact}");
    }
}
