//! Systems, controllers and barriers as the engine evaluates them: points,
//! batches, Jacobians, and interval enclosures over boxes.

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector};

use crate::engine::expr::{DomainError, ExprError, Program, Scratch};
use crate::engine::nn::mlp::{EncloseWs, Mlp};
use crate::engine::num::bound::Bound;
use crate::engine::num::interval::Interval;
use crate::engine::num::quadratic::Quadratic;
use crate::engine::num::sets::BoxN;

pub fn state_vars(n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("x{i}")).collect()
}

pub fn state_input_vars(n: usize, m: usize) -> Vec<String> {
    let mut v = state_vars(n);
    v.extend((1..=m).map(|i| format!("u{i}")));
    v
}

/// `x⁺ = f(x, u)`.
#[derive(Debug, Clone)]
pub enum Dynamics {
    /// Expressions in `x1..xn, u1..um`.
    Expr(Program),
    Linear {
        a: DMatrix<f64>,
        b: DMatrix<f64>,
    },
}

/// An affine map `f(x, u) = A x + B u + c`.
#[derive(Debug, Clone)]
pub struct Affine {
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub c: DVector<f64>,
}

impl Dynamics {
    pub fn from_expressions(
        exprs: &[String],
        params: &BTreeMap<String, f64>,
        n: usize,
        m: usize,
    ) -> Result<Dynamics, ExprError> {
        Program::compile(exprs, &state_input_vars(n, m), params).map(Dynamics::Expr)
    }

    pub fn n(&self) -> usize {
        match self {
            Dynamics::Expr(p) => p.n_outputs(),
            Dynamics::Linear { a, .. } => a.nrows(),
        }
    }

    pub fn m(&self) -> usize {
        match self {
            Dynamics::Expr(p) => p.n_vars() - p.n_outputs(),
            Dynamics::Linear { b, .. } => b.ncols(),
        }
    }

    /// `xu` is `[x; u]`.
    pub fn eval(&self, xu: &[f64], out: &mut [f64]) {
        match self {
            Dynamics::Expr(p) => p.eval(xu, out),
            Dynamics::Linear { a, b } => {
                let n = a.nrows();
                for i in 0..n {
                    let mut s = 0.0;
                    for j in 0..n {
                        s += a[(i, j)] * xu[j];
                    }
                    for j in 0..b.ncols() {
                        s += b[(i, j)] * xu[n + j];
                    }
                    out[i] = s;
                }
            }
        }
    }

    /// Values and the Jacobian `∂f/∂[x; u]` (`n × (n+m)`, row-major) at a point.
    pub fn jacobian(&self, xu: &[f64], out: &mut [f64], jac: &mut [f64]) {
        let (n, m) = (self.n(), self.m());
        match self {
            Dynamics::Expr(p) => {
                let wrt: Vec<usize> = (0..n + m).collect();
                p.jacobian(xu, &wrt, out, jac);
            }
            Dynamics::Linear { a, b } => {
                self.eval(xu, out);
                for i in 0..n {
                    for j in 0..n {
                        jac[i * (n + m) + j] = a[(i, j)];
                    }
                    for j in 0..m {
                        jac[i * (n + m) + n + j] = b[(i, j)];
                    }
                }
            }
        }
    }

    /// Batched values in f64: `xs` holds `n + m` columns, `out` `n` columns.
    /// Each point sees the same operations in the same order as [`Dynamics::eval`].
    pub fn eval_batch(&self, xs: &[&[f64]], out: &mut [&mut [f64]], scratch: &mut Scratch<f64>) {
        match self {
            Dynamics::Expr(p) => p.eval_batch(xs, out, scratch),
            Dynamics::Linear { a, b } => {
                let n = a.nrows();
                for (i, o) in out.iter_mut().enumerate() {
                    o.fill(0.0);
                    let coefficients = (0..n)
                        .map(|j| a[(i, j)])
                        .chain((0..b.ncols()).map(|j| b[(i, j)]));
                    for (c, x) in coefficients.zip(xs) {
                        for (o, x) in o.iter_mut().zip(x.iter()) {
                            *o += c * x;
                        }
                    }
                }
            }
        }
    }

    /// Batched values and `∂f/∂u` in f32 for training: `xs` holds `n + m`
    /// columns, `out` `n` columns, `ju[i*m + k]` the column `∂f_i/∂u_k`.
    pub fn jacobian_u_batch(
        &self,
        xs: &[&[f32]],
        out: &mut [&mut [f32]],
        ju: &mut [&mut [f32]],
        scratch: &mut Scratch<f32>,
    ) {
        let (n, m) = (self.n(), self.m());
        match self {
            Dynamics::Expr(p) => {
                let wrt: Vec<usize> = (n..n + m).collect();
                p.jacobian_batch(xs, &wrt, out, ju, scratch);
            }
            Dynamics::Linear { a, b } => {
                let len = xs[0].len();
                for i in 0..n {
                    let o = &mut out[i];
                    o.fill(0.0);
                    for j in 0..n {
                        let c = a[(i, j)] as f32;
                        if c != 0.0 {
                            for k in 0..len {
                                o[k] += c * xs[j][k];
                            }
                        }
                    }
                    for j in 0..m {
                        let c = b[(i, j)] as f32;
                        if c != 0.0 {
                            for k in 0..len {
                                o[k] += c * xs[n + j][k];
                            }
                        }
                        ju[i * m + j].fill(c);
                    }
                }
            }
        }
    }

    /// Enclosures of the values and of `∂f/∂[x; u]` (`n × (n+m)`) over a box.
    pub fn enclose_jacobian(
        &self,
        xu: &[Interval],
        out: &mut [Interval],
        jac: &mut [Interval],
    ) -> Result<(), DomainError> {
        let (n, m) = (self.n(), self.m());
        match self {
            Dynamics::Expr(p) => {
                let wrt: Vec<usize> = (0..n + m).collect();
                p.jacobian_interval(xu, &wrt, out, jac)
            }
            Dynamics::Linear { a, b } => {
                for i in 0..n {
                    let mut s = Interval::ZERO;
                    for j in 0..n {
                        s = s + xu[j] * a[(i, j)];
                        jac[i * (n + m) + j] = Interval::point(a[(i, j)]);
                    }
                    for j in 0..m {
                        s = s + xu[n + j] * b[(i, j)];
                        jac[i * (n + m) + n + j] = Interval::point(b[(i, j)]);
                    }
                    out[i] = s;
                }
                Ok(())
            }
        }
    }

    /// Per output, a bound on `|computed f(x, u) − exact f(x, u)|` at every
    /// point of the box `xu` (see `Program::rounding_bound`; a linear row is
    /// an inner product of `n + m` terms).
    pub fn rounding_bound(&self, xu: &[Interval]) -> Result<Vec<f64>, DomainError> {
        match self {
            Dynamics::Expr(p) => p.rounding_bound(xu),
            Dynamics::Linear { a, b } => {
                let n = a.nrows();
                let coefficients = |i: usize| {
                    (0..n)
                        .map(move |j| a[(i, j)])
                        .chain((0..b.ncols()).map(move |j| b[(i, j)]))
                };
                Ok((0..n)
                    .map(|i| inner_product_error(coefficients(i), xu, 0.0))
                    .collect())
            }
        }
    }

    pub fn enclose(&self, xu: &[Interval], out: &mut [Interval]) -> Result<(), DomainError> {
        match self {
            Dynamics::Expr(p) => p.eval_interval(xu, out),
            Dynamics::Linear { .. } => {
                let (n, m) = (self.n(), self.m());
                let mut jac = vec![Interval::ZERO; n * (n + m)];
                self.enclose_jacobian(xu, out, &mut jac)
            }
        }
    }

    /// The affine form when the dynamics are affine (linear, or expressions
    /// that are affine by structure); coefficients read off at the origin.
    pub fn affine(&self) -> Option<Affine> {
        let (n, m) = (self.n(), self.m());
        match self {
            Dynamics::Linear { a, b } => Some(Affine {
                a: a.clone(),
                b: b.clone(),
                c: DVector::zeros(n),
            }),
            Dynamics::Expr(p) => {
                if !p.affine().iter().all(|a| *a) {
                    return None;
                }
                let zero = vec![0.0; n + m];
                let mut out = vec![0.0; n];
                let mut jac = vec![0.0; n * (n + m)];
                self.jacobian(&zero, &mut out, &mut jac);
                Some(Affine {
                    a: DMatrix::from_fn(n, n, |i, j| jac[i * (n + m) + j]),
                    b: DMatrix::from_fn(n, m, |i, j| jac[i * (n + m) + n + j]),
                    c: DVector::from_column_slice(&out),
                })
            }
        }
    }
}

/// The source controller `k: X → U`, always saturated to `U`.
#[derive(Debug, Clone)]
pub enum Controller {
    Linear {
        gain: DMatrix<f64>,
        offset: DVector<f64>,
        lo: Vec<f64>,
        hi: Vec<f64>,
    },
    Expr {
        program: Program,
        lo: Vec<f64>,
        hi: Vec<f64>,
    },
    Mlp(Mlp),
}

/// Enclosure of a saturated value and its slope: `clamp` has slope 1 inside,
/// 0 beyond a bound, and `[0, 1]` when the interval straddles one.
fn saturate(z: Interval, lo: f64, hi: f64) -> (Interval, Interval) {
    let value = Interval::new(z.lo().clamp(lo, hi), z.hi().clamp(lo, hi));
    let slope = if z.lo() >= lo && z.hi() <= hi {
        Interval::point(1.0)
    } else if z.hi() <= lo || z.lo() >= hi {
        Interval::ZERO
    } else {
        Interval::UNIT
    };
    (value, slope)
}

impl Controller {
    pub fn m(&self) -> usize {
        match self {
            Controller::Linear { gain, .. } => gain.nrows(),
            Controller::Expr { program, .. } => program.n_outputs(),
            Controller::Mlp(net) => net.output_dim(),
        }
    }

    pub fn eval(&self, x: &[f64], out: &mut [f64]) {
        match self {
            Controller::Linear {
                gain,
                offset,
                lo,
                hi,
            } => {
                for i in 0..gain.nrows() {
                    let mut s = offset[i];
                    for j in 0..gain.ncols() {
                        s += gain[(i, j)] * x[j];
                    }
                    out[i] = s.clamp(lo[i], hi[i]);
                }
            }
            Controller::Expr { program, lo, hi } => {
                program.eval(x, out);
                for i in 0..out.len() {
                    out[i] = out[i].clamp(lo[i], hi[i]);
                }
            }
            Controller::Mlp(net) => out.copy_from_slice(&net.eval(x)),
        }
    }

    /// A bound on `|computed k(x) − exact k(x)|` (every output) at every
    /// point of the box; the saturation is exact and 1-Lipschitz.
    pub fn rounding_bound(&self, x: &[Interval]) -> Result<f64, DomainError> {
        let worst = |v: Vec<f64>| {
            v.into_iter()
                .fold(Bound::ZERO, |acc, v| acc.max(Bound::new(v)))
                .get()
        };
        Ok(match self {
            Controller::Linear { gain, offset, .. } => worst(
                (0..gain.nrows())
                    .map(|i| {
                        inner_product_error((0..gain.ncols()).map(|j| gain[(i, j)]), x, offset[i])
                    })
                    .collect(),
            ),
            Controller::Expr { program, .. } => worst(program.rounding_bound(x)?),
            Controller::Mlp(net) => net.rounding_bound(x),
        })
    }

    /// Enclosures of `k` and of its Jacobian (`m × n`) over a box.
    pub fn enclose_jacobian(
        &self,
        x: &[Interval],
        out: &mut [Interval],
        jac: &mut [Interval],
        ws: &mut EncloseWs,
    ) -> Result<(), DomainError> {
        let n = x.len();
        match self {
            Controller::Linear {
                gain,
                offset,
                lo,
                hi,
            } => {
                for i in 0..gain.nrows() {
                    let mut s = Interval::point(offset[i]);
                    for j in 0..n {
                        s = s + x[j] * gain[(i, j)];
                    }
                    let (v, slope) = saturate(s, lo[i], hi[i]);
                    out[i] = v;
                    for j in 0..n {
                        jac[i * n + j] = slope * gain[(i, j)];
                    }
                }
                Ok(())
            }
            Controller::Expr { program, lo, hi } => {
                let wrt: Vec<usize> = (0..n).collect();
                let m = program.n_outputs();
                let mut raw = vec![Interval::ZERO; m];
                program.jacobian_interval(x, &wrt, &mut raw, jac)?;
                for i in 0..m {
                    let (v, slope) = saturate(raw[i], lo[i], hi[i]);
                    out[i] = v;
                    for j in 0..n {
                        jac[i * n + j] = slope * jac[i * n + j];
                    }
                }
                Ok(())
            }
            Controller::Mlp(net) => {
                enclose_mlp(net, x, out, jac, ws);
                Ok(())
            }
        }
    }
}

/// The rounding bound of `offset + Σ c_j·x_j` summed in f64 over the box:
/// `γ_{k+1}·(|offset| + Σ|c_j|·|x_j|)`, with `(k+2)·EPSILON` above `γ_{k+1}`.
fn inner_product_error(
    coefficients: impl Iterator<Item = f64>,
    x: &[Interval],
    offset: f64,
) -> f64 {
    let mut terms = offset.abs();
    let mut k = 1.0;
    for (c, v) in coefficients.zip(x) {
        terms += c.abs() * v.mag();
        k += 1.0;
    }
    (k + 2.0) * f64::EPSILON * terms * (1.0 + 4.0 * f64::EPSILON) + f64::MIN_POSITIVE
}

/// Enclosures of a network's outputs and Jacobian over one box.
fn enclose_mlp(
    net: &Mlp,
    x: &[Interval],
    out: &mut [Interval],
    jac: &mut [Interval],
    ws: &mut EncloseWs,
) {
    let n = x.len();
    let c: Vec<f64> = x.iter().map(|i| i.mid()).collect();
    let r: Vec<f64> = x
        .iter()
        .zip(&c)
        .map(|(i, m)| (i.hi() - m).max(m - i.lo()).next_up())
        .collect();
    net.enclose_batch(&c, &r, 1, ws);
    for i in 0..net.output_dim() {
        out[i] = Interval::new(ws.out_lo[i], ws.out_hi[i]);
        for j in 0..n {
            let (mid, rad) = (ws.jac_mid[i * n + j], ws.jac_rad[i * n + j]);
            jac[i * n + j] = Interval::new((mid - rad).next_down(), (mid + rad).next_up());
        }
    }
}

/// The barrier `B: X → R`.
#[derive(Debug, Clone)]
pub enum Barrier {
    Quadratic(Quadratic),
    Expr(Program),
    Mlp(Mlp),
}

impl Barrier {
    pub fn value(&self, x: &[f64]) -> f64 {
        match self {
            Barrier::Quadratic(q) => q.value(x),
            Barrier::Expr(p) => {
                let mut out = [0.0];
                p.eval(x, &mut out);
                out[0]
            }
            Barrier::Mlp(net) => net.eval(x)[0],
        }
    }

    /// A bound on `|computed B(x) − exact B(x)|` at every point of the box.
    pub fn rounding_bound(&self, x: &[Interval]) -> Result<f64, DomainError> {
        Ok(match self {
            Barrier::Quadratic(q) => q.rounding_bound(x),
            Barrier::Expr(p) => p.rounding_bound(x)?[0],
            Barrier::Mlp(net) => net.rounding_bound(x),
        })
    }

    /// Enclosure of `B` over a box; unlike [`Barrier::enclose_gradient`] it
    /// exists where `B` is continuous but not differentiable (`sqrt` at 0).
    pub fn enclose_value(&self, x: &[Interval]) -> Result<Interval, DomainError> {
        match self {
            Barrier::Expr(p) => {
                let mut out = [Interval::ZERO];
                p.eval_interval(x, &mut out)?;
                Ok(out[0])
            }
            _ => {
                let mut grad = vec![Interval::ZERO; x.len()];
                self.enclose_gradient(x, &mut grad, &mut EncloseWs::default())
            }
        }
    }

    /// Enclosure of `B` and of `∇B` over a box.
    pub fn enclose_gradient(
        &self,
        x: &[Interval],
        grad: &mut [Interval],
        ws: &mut EncloseWs,
    ) -> Result<Interval, DomainError> {
        let n = x.len();
        match self {
            Barrier::Quadratic(q) => {
                let y: Vec<Interval> = (0..n).map(|j| x[j] - Interval::point(q.c[j])).collect();
                let mut value = Interval::point(-q.r);
                for i in 0..n {
                    let mut row = Interval::ZERO;
                    for j in 0..n {
                        row = row + y[j] * q.p[(i, j)];
                    }
                    grad[i] = row * 2.0;
                    value = value + y[i] * row;
                }
                Ok(value)
            }
            Barrier::Expr(p) => {
                let wrt: Vec<usize> = (0..n).collect();
                let mut out = [Interval::ZERO];
                p.jacobian_interval(x, &wrt, &mut out, grad)?;
                Ok(out[0])
            }
            Barrier::Mlp(net) => {
                let mut out = [Interval::ZERO];
                enclose_mlp(net, x, &mut out, grad, ws);
                Ok(out[0])
            }
        }
    }
}

/// Split a box into `2^n` equal children (bit `j` of the child index picks
/// the upper half in dimension `j`).
pub fn children(b: &BoxN) -> impl Iterator<Item = BoxN> + '_ {
    let n = b.dim();
    let mid = b.center();
    (0..1usize << n).map(move |k| {
        let mut c = b.clone();
        for j in 0..n {
            if k >> j & 1 == 1 {
                c.lo[j] = mid[j];
            } else {
                c.hi[j] = mid[j];
            }
        }
        c
    })
}
