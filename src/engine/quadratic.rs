//! Exact computations for a quadratic barrier `B(x) = (x−c)ᵀP(x−c) − r`
//! (DESIGN §1.5): vertex maxima, an exact box QP, gradient norms over the
//! sublevel set, ellipsoid extents and the generalised-eigenvalue check for
//! linear closed loops. These are what make 4-D cases possible.
//!
//! "Exact" means closed form evaluated in f64; every returned bound is moved
//! outward by [`SLACK`] (relative) to cover rounding, and the certificate says so.

use nalgebra::{DMatrix, DVector};

use crate::engine::sets::BoxN;

/// Relative slack added to every f64 result of this module.
pub const SLACK: f64 = 1e-10;

pub fn up(x: f64) -> f64 {
    x + SLACK * x.abs() + 1e-300
}

pub fn down(x: f64) -> f64 {
    x - SLACK * x.abs() - 1e-300
}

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
}

impl Quadratic {
    /// `P` must be symmetric positive definite (checked by job validation).
    pub fn new(p: DMatrix<f64>, r: f64, c: DVector<f64>) -> Option<Quadratic> {
        let chol = p.clone().cholesky()?;
        let l = chol.l();
        let p_inv = chol.inverse();
        let n = c.len();
        let p_rows = (0..n * n).map(|k| p[(k / n, k % n)]).collect();
        Some(Quadratic {
            p,
            r,
            c,
            p_inv,
            l,
            p_rows,
        })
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

    /// `∇B(x) = 2P(x − c)`.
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
        (up(best.0), best.1)
    }

    /// Exact minimum over a box by enumerating active sets: every coordinate
    /// at its lower end, its upper end, or free (then the free block solves
    /// the stationarity equations). The convex QP's minimiser is the best
    /// feasible candidate. `3^n` systems: used for `n ≤ 10`.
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
        (down(best.0), best.1)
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
                // A near-feasible point only lowers the minimum: the safe side.
                let tol = 1e-9 * (1.0 + b.hi[j].abs().max(b.lo[j].abs()));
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
        // Each term carries at most (n + 3) roundings of relative 2⁻⁵³.
        let slack = (n + 4) as f64 * f64::EPSILON * magnitude;
        (quad - self.r - lin - slack).next_down()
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
            let mut q = 0.0;
            for i in 0..n {
                for j in 0..n {
                    q += s[i] * self.p[(i, j)] * s[j];
                }
            }
            best = best.max(2.0 * (self.r * q).sqrt());
        }
        up(best)
    }

    /// `sup ‖∇B‖₁` over a box: `‖2P(y − c)‖₁` is convex in `y`, so a vertex attains it.
    pub fn grad_l1_on_box(&self, b: &BoxN) -> f64 {
        let mut g = vec![0.0; self.dim()];
        let mut best: f64 = 0.0;
        for k in 0..1usize << b.dim() {
            self.gradient(&b.vertex(k), &mut g);
            best = best.max(g.iter().map(|v| v.abs()).sum());
        }
        up(best)
    }

    /// The bounding box of the ellipsoid `{B ≤ 0}`: `c_j ± sqrt(r·(P⁻¹)_jj)`.
    pub fn sublevel_hull(&self) -> BoxN {
        let n = self.dim();
        let half: Vec<f64> = (0..n)
            .map(|j| up((self.r * self.p_inv[(j, j)]).sqrt()))
            .collect();
        BoxN::new(
            (0..n).map(|j| self.c[j] - half[j]).collect(),
            (0..n).map(|j| self.c[j] + half[j]).collect(),
        )
    }

    /// Range of `gᵀx + o` over the ellipsoid `{B ≤ 0}`: `gᵀc + o ± sqrt(r·gᵀP⁻¹g)`.
    pub fn linear_range_on_sublevel(&self, g: &[f64], o: f64) -> (f64, f64) {
        let n = self.dim();
        let gv = DVector::from_fn(n, |i, _| g[i]);
        let q = (gv.transpose() * &self.p_inv * &gv)[(0, 0)];
        let mid = gv.dot(&self.c) + o;
        let rad = up((self.r * q.max(0.0)).sqrt());
        (down(mid - rad), up(mid + rad))
    }

    /// `max { B(A(x−c) + c) − (1−γ)·B(x) : B(x) ≤ 0 }` for a linear closed
    /// loop that fixes the centre: with `y = x − c` the objective is
    /// `yᵀ(AᵀPA − (1−γ)P)y − γr`, whose maximum over `yᵀPy ≤ r` is
    /// `r·max(λ_max(L⁻¹(AᵀPA)L⁻ᵀ) − (1−γ), 0) − γr` with `P = LLᵀ`.
    pub fn max_linear_step_on_sublevel(&self, a_cl: &DMatrix<f64>, gamma: f64) -> f64 {
        let apa = a_cl.transpose() * &self.p * a_cl;
        let l_inv = self
            .l
            .clone()
            .try_inverse()
            .expect("Cholesky factor of a positive definite matrix is invertible");
        let m = &l_inv * apa * l_inv.transpose();
        let sym = (&m + m.transpose()) * 0.5;
        let lambda = sym
            .symmetric_eigenvalues()
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        // The eigen-solver's error is a few ulps of ‖M‖; SLACK covers it.
        let lambda = up(lambda) + SLACK * m.norm();
        up(self.r * (lambda - (1.0 - gamma)).max(0.0) - gamma * self.r)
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
        // cases/README.md: L_B over S = 9.480 (pendulum).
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
}
