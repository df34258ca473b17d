//! Tape evaluators: one generic kernel for point lanes (`f32`/`f64`, values
//! plus forward-mode derivatives over a column of points) and one for
//! intervals (values plus forward-mode derivatives over one box).
//!
//! Batch and interval evaluation without derivatives run those kernels with
//! no derivative directions: the derivative loops are then empty and the
//! extra work per instruction is a few branches per column, while values and
//! derivatives can never disagree about what an instruction means. Only
//! single-point `eval` has its own scalar loop, because one-lane columns
//! cost more than the arithmetic; it is checked bit for bit against the
//! kernel.
//!
//! Register layout: register `r` owns a block of `1 + k` columns (`k` =
//! number of derivative directions) of `stride` lanes each; column 0 is the
//! value, column `1 + j` the derivative along `wrt[j]`.

use std::cell::RefCell;

use super::ops::{
    self, Fault, ONE, Real, iv_div, iv_pow, iv_powi, iv_powi_slope, iv_slope, iv_unary,
    slope_column, unary_column, zip1, zip2, zip3, zip4,
};
use super::tape::Op;
use super::{DomainError, Program};
use crate::engine::num::interval::Interval;

/// Reusable buffers for the batch evaluators.
///
/// Buffers grow on first use to what the program needs and are then reused,
/// so evaluating batches allocates nothing after the first call. One
/// `Scratch` can serve several programs (it grows to the largest).
#[derive(Clone)]
pub struct Scratch<T> {
    regs: Vec<T>,
    tmp: Vec<T>,
}

/// Sizes only: the buffers hold stale lanes of no interest to a reader.
impl<T> std::fmt::Debug for Scratch<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Scratch")
            .field("regs", &self.regs.len())
            .field("tmp", &self.tmp.len())
            .finish()
    }
}

impl<T> Scratch<T> {
    pub const fn new() -> Self {
        Scratch {
            regs: Vec::new(),
            tmp: Vec::new(),
        }
    }
}

impl<T> Default for Scratch<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Real> Scratch<T> {
    fn buffers(&mut self, regs: usize, tmp: usize) -> (&mut [T], &mut [T]) {
        if self.regs.len() < regs {
            self.regs.resize(regs, T::default());
        }
        if self.tmp.len() < tmp {
            self.tmp.resize(tmp, T::default());
        }
        (&mut self.regs[..regs], &mut self.tmp[..tmp])
    }
}

// The single-point entry points take no scratch argument; a per-thread
// buffer keeps them allocation-free after the first call on each thread.
thread_local! {
    static POINT: RefCell<Scratch<f64>> = const { RefCell::new(Scratch::new()) };
    static BOX: RefCell<Vec<Interval>> = const { RefCell::new(Vec::new()) };
}

/// Lanes processed per kernel pass, aimed at keeping all registers of one
/// pass (`n_regs * cols * lanes` values) within about 128 KiB of `f64`, i.e.
/// in L2, while staying long enough that per-instruction dispatch is
/// negligible and the inner loops vectorize. Batches are processed in passes
/// of this many points.
const WORKING_SET: usize = 16 * 1024;
const MIN_LANES: usize = 64;
const MAX_LANES: usize = 1024;

/// Shared access to every register block except the destination's.
struct Sources<'a, T> {
    lo: &'a [T],
    hi: &'a [T],
    dst: usize,
    block: usize,
}

impl<'a, T> Sources<'a, T> {
    fn get(&self, r: u32) -> &'a [T] {
        let r = r as usize;
        debug_assert_ne!(r, self.dst, "tape operand aliases its destination");
        if r < self.dst {
            &self.lo[r * self.block..][..self.block]
        } else {
            &self.hi[(r - self.dst - 1) * self.block..][..self.block]
        }
    }
}

/// The destination block, mutably, next to the other blocks. Possible
/// without copying because the register allocator never assigns an
/// instruction's destination to one of its operands.
fn split<T>(regs: &mut [T], block: usize, dst: u32) -> (&mut [T], Sources<'_, T>) {
    let dst = dst as usize;
    let (lo, rest) = regs.split_at_mut(dst * block);
    let (d, hi) = rest.split_at_mut(block);
    (d, Sources { lo, hi, dst, block })
}

/// Column geometry within a register block.
#[derive(Clone, Copy)]
struct Cols {
    stride: usize,
    lanes: usize,
}

impl Cols {
    fn get<T>(self, blk: &[T], j: usize) -> &[T] {
        &blk[j * self.stride..][..self.lanes]
    }

    fn get_mut<T>(self, blk: &mut [T], j: usize) -> &mut [T] {
        &mut blk[j * self.stride..][..self.lanes]
    }
}

// Forward mode is full of exact zeros and ones (seed directions, constant
// factors, derivatives of variables that an operand does not depend on).
// Interval `+`/`*` would widen those results by an ulp each time, so the
// helpers below compute them exactly; every other case goes to the
// outward-rounded operators.

fn add(p: Interval, q: Interval) -> Interval {
    if q == Interval::ZERO {
        p
    } else if p == Interval::ZERO {
        q
    } else {
        p + q
    }
}

fn sub(p: Interval, q: Interval) -> Interval {
    if q == Interval::ZERO {
        p
    } else if p == Interval::ZERO {
        -q
    } else {
        p - q
    }
}

fn mul(p: Interval, q: Interval) -> Interval {
    if p == Interval::ZERO || q == Interval::ZERO {
        Interval::ZERO
    } else if q == ONE {
        p
    } else if p == ONE {
        q
    } else if q.lo() == q.hi() {
        p * q.lo() // two products instead of four
    } else if p.lo() == p.hi() {
        q * p.lo()
    } else {
        p * q
    }
}

/// `p / q` for a divisor already known not to contain 0.
fn div(p: Interval, q: Interval) -> Interval {
    if q == ONE {
        p
    } else if p == Interval::ZERO && !q.contains_zero() {
        Interval::ZERO
    } else {
        p / q
    }
}

/// Chain rule `f'(a) * da` where a zero `da` wins over a NaN or infinite
/// `f'(a)`: the operand does not move in that direction, so neither does the
/// result (`d sqrt(x1) / d x2` is 0 at `x1 = 0`, not NaN). Interval mode
/// treats exact zeros the same way.
fn chain<T: Real>(s: T, da: T) -> T {
    let zero = T::from_f64(0.0);
    if da == zero { zero } else { s * da }
}

fn check_wrt(wrt: &[usize], n_vars: usize) {
    assert!(
        wrt.iter().all(|&v| v < n_vars),
        "wrt {wrt:?} names a variable index >= n_vars = {n_vars}"
    );
}

impl Program {
    /// Bytes of the registers one batched pass of this program holds with
    /// `k` derivative directions, in its widest mode (interval values and
    /// derivatives): what a thread's scratch for it grows to, whatever the
    /// batch size (batches run in passes of at most `MAX_LANES` lanes).
    pub fn scratch_bytes(&self, k: usize) -> f64 {
        let stride = (WORKING_SET / (self.n_regs * (1 + k)).max(1)).clamp(MIN_LANES, MAX_LANES);
        (self.n_regs * (1 + k) * stride) as f64 * std::mem::size_of::<Interval>() as f64
    }
}

impl Program {
    /// Evaluates all outputs at one point; `out.len() == n_outputs`.
    ///
    /// A scalar loop rather than the column kernel with one lane: slicing
    /// columns of length 1 costs more than the arithmetic. It computes the
    /// same IEEE operations in the same order as the batch kernel, so the two
    /// agree bit for bit (a property test checks this).
    pub fn eval(&self, x: &[f64], out: &mut [f64]) {
        assert_eq!(x.len(), self.n_vars, "one value per variable");
        assert_eq!(out.len(), self.n_outputs(), "one value slot per output");
        POINT.with_borrow_mut(|s| {
            let (r, _) = s.buffers(self.n_regs, 0);
            for inst in &self.tape {
                let (a, b) = (inst.a as usize, inst.b as usize);
                let c = |i: u32| self.consts[i as usize].value;
                r[inst.dst as usize] = match inst.op {
                    Op::Var(v) => x[v as usize],
                    Op::Const(i) => c(i),
                    Op::Neg => -r[a],
                    Op::Add => r[a] + r[b],
                    Op::Sub => r[a] - r[b],
                    Op::Mul => r[a] * r[b],
                    Op::Div => r[a] / r[b],
                    Op::Min => ops::min(r[a], r[b]),
                    Op::Max => ops::max(r[a], r[b]),
                    Op::Pow => ops::pow(r[a], r[b]),
                    Op::AddC(i) => r[a] + c(i),
                    Op::MulC(i) => r[a] * c(i),
                    Op::DivC(i) => r[a] / c(i),
                    Op::CSub(i) => c(i) - r[a],
                    Op::CDiv(i) => c(i) / r[a],
                    Op::Unary(f) => ops::unary(f, r[a]),
                    Op::Powi(n) => r[a].powi(n),
                };
            }
            for (o, &reg) in out.iter_mut().zip(&self.outputs) {
                *o = r[reg as usize];
            }
        });
    }

    /// Values and `jac[o * wrt.len() + k] = d out_o / d x_{wrt[k]}` at one
    /// point, by forward mode.
    pub fn jacobian(&self, x: &[f64], wrt: &[usize], out: &mut [f64], jac: &mut [f64]) {
        let k = wrt.len();
        assert_eq!(x.len(), self.n_vars, "one value per variable");
        assert_eq!(out.len(), self.n_outputs(), "one value slot per output");
        assert_eq!(
            jac.len(),
            self.n_outputs() * k,
            "n_outputs * wrt.len() Jacobian slots"
        );
        check_wrt(wrt, self.n_vars);
        let block = 1 + k;
        POINT.with_borrow_mut(|s| {
            let (regs, tmp) = s.buffers(self.n_regs * block, 2);
            self.run(
                regs,
                tmp,
                Cols {
                    stride: 1,
                    lanes: 1,
                },
                wrt,
                |v, d| d[0] = x[v],
            );
            for (o, &r) in self.outputs.iter().enumerate() {
                let b = &regs[r as usize * block..][..block];
                out[o] = b[0];
                jac[o * k..][..k].copy_from_slice(&b[1..]);
            }
        });
    }

    /// Evaluates a batch in structure-of-arrays form: `xs[v]` is the column
    /// of variable `v` and `out[o]` receives the column of output `o`, all
    /// of the same length.
    pub fn eval_batch<T: Real>(&self, xs: &[&[T]], out: &mut [&mut [T]], scratch: &mut Scratch<T>) {
        self.jacobian_batch(xs, &[], out, &mut [], scratch);
    }

    /// Batched forward mode: like [`Program::eval_batch`], and
    /// `jac[o * wrt.len() + k]` receives the column of
    /// `d out_o / d x_{wrt[k]}`.
    pub fn jacobian_batch<T: Real>(
        &self,
        xs: &[&[T]],
        wrt: &[usize],
        out: &mut [&mut [T]],
        jac: &mut [&mut [T]],
        scratch: &mut Scratch<T>,
    ) {
        let k = wrt.len();
        assert_eq!(xs.len(), self.n_vars, "one column per variable");
        assert_eq!(out.len(), self.n_outputs(), "one column per output");
        assert_eq!(
            jac.len(),
            self.n_outputs() * k,
            "n_outputs * wrt.len() Jacobian columns"
        );
        check_wrt(wrt, self.n_vars);
        let Some(n) = out.first().map(|c| c.len()) else {
            return;
        };
        assert!(
            xs.iter().all(|c| c.len() == n)
                && out.iter().all(|c| c.len() == n)
                && jac.iter().all(|c| c.len() == n),
            "all batch columns must have the same length"
        );
        let stride = (WORKING_SET / (self.n_regs * (1 + k)).max(1)).clamp(MIN_LANES, MAX_LANES);
        let block = (1 + k) * stride;
        let (regs, tmp) = scratch.buffers(self.n_regs * block, 2 * stride);
        let mut start = 0;
        while start < n {
            let lanes = stride.min(n - start);
            let cols = Cols { stride, lanes };
            let range = start..start + lanes;
            self.run(regs, tmp, cols, wrt, |v, d| {
                d.copy_from_slice(&xs[v][range.clone()])
            });
            for (o, &r) in self.outputs.iter().enumerate() {
                let b = &regs[r as usize * block..][..block];
                out[o][range.clone()].copy_from_slice(cols.get(b, 0));
                for j in 0..k {
                    jac[o * k + j][range.clone()].copy_from_slice(cols.get(b, 1 + j));
                }
            }
            start += lanes;
        }
    }

    /// Encloses every output over the box `x` (one interval per variable;
    /// an interval with a NaN end or `lo > hi` is read as the whole line).
    pub fn eval_interval(&self, x: &[Interval], out: &mut [Interval]) -> Result<(), DomainError> {
        self.jacobian_interval(x, &[], out, &mut [])
    }

    /// Encloses the outputs and their Jacobian with respect to `wrt` over the
    /// box, by forward mode in interval arithmetic. Where a function is not
    /// differentiable (`abs` at 0, ties of `min`/`max`) the enclosure covers
    /// the one-sided derivatives, so it remains valid for mean-value and
    /// Lipschitz arguments.
    pub fn jacobian_interval(
        &self,
        x: &[Interval],
        wrt: &[usize],
        out: &mut [Interval],
        jac: &mut [Interval],
    ) -> Result<(), DomainError> {
        let k = wrt.len();
        assert_eq!(x.len(), self.n_vars, "one interval per variable");
        assert_eq!(out.len(), self.n_outputs(), "one interval slot per output");
        assert_eq!(
            jac.len(),
            self.n_outputs() * k,
            "n_outputs * wrt.len() Jacobian slots"
        );
        check_wrt(wrt, self.n_vars);
        let block = 1 + k;
        BOX.with_borrow_mut(|regs| {
            if regs.len() < self.n_regs * block {
                regs.resize(self.n_regs * block, Interval::ZERO);
            }
            self.run_interval(regs, x, wrt)?;
            for (o, &r) in self.outputs.iter().enumerate() {
                let b = &regs[r as usize * block..][..block];
                out[o] = b[0];
                jac[o * k..][..k].copy_from_slice(&b[1..]);
            }
            Ok(())
        })
    }

    /// Runs the tape over `cols.lanes` points. `tmp` holds two columns of
    /// derivative factors; `load(v, column)` fills the values of variable v.
    fn run<T: Real>(
        &self,
        regs: &mut [T],
        tmp: &mut [T],
        cols: Cols,
        wrt: &[usize],
        load: impl Fn(usize, &mut [T]),
    ) {
        let k = wrt.len();
        let block = (1 + k) * cols.stride;
        let zero = T::from_f64(0.0);
        let one = T::from_f64(1.0);
        let (t1, t2) = tmp.split_at_mut(cols.stride);
        let (t1, t2) = (&mut t1[..cols.lanes], &mut t2[..cols.lanes]);
        let c = |i: u32| T::from_f64(self.consts[i as usize].value);
        for inst in &self.tape {
            let (d, src) = split(regs, block, inst.dst);
            let (dv, dd) = d.split_at_mut(cols.stride);
            let dv = &mut dv[..cols.lanes];
            match inst.op {
                Op::Var(v) => {
                    load(v as usize, dv);
                    for (j, &w) in wrt.iter().enumerate() {
                        cols.get_mut(dd, j)
                            .fill(if w == v as usize { one } else { zero });
                    }
                }
                Op::Const(i) => {
                    dv.fill(c(i));
                    for j in 0..k {
                        cols.get_mut(dd, j).fill(zero);
                    }
                }
                Op::Neg => {
                    let a = src.get(inst.a);
                    zip1(dv, cols.get(a, 0), |x| -x);
                    for j in 0..k {
                        zip1(cols.get_mut(dd, j), cols.get(a, 1 + j), |x| -x);
                    }
                }
                Op::Add => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    for j in 0..=k {
                        let o = if j == 0 {
                            &mut *dv
                        } else {
                            cols.get_mut(dd, j - 1)
                        };
                        zip2(o, cols.get(a, j), cols.get(b, j), |x, y| x + y);
                    }
                }
                Op::Sub => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    for j in 0..=k {
                        let o = if j == 0 {
                            &mut *dv
                        } else {
                            cols.get_mut(dd, j - 1)
                        };
                        zip2(o, cols.get(a, j), cols.get(b, j), |x, y| x - y);
                    }
                }
                Op::Mul => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    let (a0, b0) = (cols.get(a, 0), cols.get(b, 0));
                    zip2(dv, a0, b0, |x, y| x * y);
                    for j in 0..k {
                        let (aj, bj) = (cols.get(a, 1 + j), cols.get(b, 1 + j));
                        zip4(cols.get_mut(dd, j), aj, b0, a0, bj, |da, y, x, db| {
                            da * y + x * db
                        });
                    }
                }
                Op::Div => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    let b0 = cols.get(b, 0);
                    zip2(dv, cols.get(a, 0), b0, |x, y| x / y);
                    for j in 0..k {
                        let (aj, bj) = (cols.get(a, 1 + j), cols.get(b, 1 + j));
                        zip4(cols.get_mut(dd, j), aj, dv, bj, b0, |da, q, db, y| {
                            (da - q * db) / y
                        });
                    }
                }
                // The derivative follows the branch the value took.
                Op::Min => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    let (a0, b0) = (cols.get(a, 0), cols.get(b, 0));
                    zip2(dv, a0, b0, ops::min);
                    for j in 0..k {
                        let (aj, bj) = (cols.get(a, 1 + j), cols.get(b, 1 + j));
                        zip4(cols.get_mut(dd, j), a0, b0, aj, bj, |x, y, da, db| {
                            if y < x { db } else { da }
                        });
                    }
                }
                Op::Max => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    let (a0, b0) = (cols.get(a, 0), cols.get(b, 0));
                    zip2(dv, a0, b0, ops::max);
                    for j in 0..k {
                        let (aj, bj) = (cols.get(a, 1 + j), cols.get(b, 1 + j));
                        zip4(cols.get_mut(dd, j), a0, b0, aj, bj, |x, y, da, db| {
                            if y > x { db } else { da }
                        });
                    }
                }
                Op::Pow => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    let (a0, b0) = (cols.get(a, 0), cols.get(b, 0));
                    zip2(dv, a0, b0, ops::pow);
                    if k > 0 {
                        // d(a^b) = (v b / a) da + (v ln a) db
                        zip3(t1, dv, b0, a0, |v, y, x| v * y / x);
                        zip2(t2, dv, a0, |v, x| v * x.ln());
                    }
                    for j in 0..k {
                        let (aj, bj) = (cols.get(a, 1 + j), cols.get(b, 1 + j));
                        zip4(cols.get_mut(dd, j), t1, aj, t2, bj, |p, da, q, db| {
                            p * da + q * db
                        });
                    }
                }
                Op::AddC(i) => {
                    let (a, c) = (src.get(inst.a), c(i));
                    zip1(dv, cols.get(a, 0), |x| x + c);
                    for j in 0..k {
                        cols.get_mut(dd, j).copy_from_slice(cols.get(a, 1 + j));
                    }
                }
                Op::MulC(i) => {
                    let (a, c) = (src.get(inst.a), c(i));
                    for j in 0..=k {
                        let o = if j == 0 {
                            &mut *dv
                        } else {
                            cols.get_mut(dd, j - 1)
                        };
                        zip1(o, cols.get(a, j), |x| x * c);
                    }
                }
                Op::DivC(i) => {
                    let (a, c) = (src.get(inst.a), c(i));
                    for j in 0..=k {
                        let o = if j == 0 {
                            &mut *dv
                        } else {
                            cols.get_mut(dd, j - 1)
                        };
                        zip1(o, cols.get(a, j), |x| x / c);
                    }
                }
                Op::CSub(i) => {
                    let (a, c) = (src.get(inst.a), c(i));
                    zip1(dv, cols.get(a, 0), |x| c - x);
                    for j in 0..k {
                        zip1(cols.get_mut(dd, j), cols.get(a, 1 + j), |x| -x);
                    }
                }
                Op::CDiv(i) => {
                    let (a, c) = (src.get(inst.a), c(i));
                    let a0 = cols.get(a, 0);
                    zip1(dv, a0, |x| c / x);
                    if k > 0 {
                        zip2(t1, dv, a0, |q, x| -(q / x));
                    }
                    for j in 0..k {
                        zip2(cols.get_mut(dd, j), t1, cols.get(a, 1 + j), chain);
                    }
                }
                Op::Unary(f) => {
                    let a = src.get(inst.a);
                    let a0 = cols.get(a, 0);
                    unary_column(f, dv, a0);
                    if k > 0 {
                        slope_column(f, t1, a0, dv);
                    }
                    for j in 0..k {
                        zip2(cols.get_mut(dd, j), t1, cols.get(a, 1 + j), chain);
                    }
                }
                Op::Powi(n) => {
                    let a = src.get(inst.a);
                    let a0 = cols.get(a, 0);
                    zip1(dv, a0, |x| x.powi(n));
                    if k > 0 {
                        if n == 0 {
                            t1.fill(zero);
                        } else {
                            let nf = T::from_f64(f64::from(n));
                            zip1(t1, a0, |x| nf * x.powi(n - 1));
                        }
                    }
                    for j in 0..k {
                        zip2(cols.get_mut(dd, j), t1, cols.get(a, 1 + j), chain);
                    }
                }
            }
        }
    }

    /// The interval counterpart of [`Program::run`] for one box; the
    /// derivative formulas are the same, evaluated in the same order.
    fn run_interval(
        &self,
        regs: &mut [Interval],
        x: &[Interval],
        wrt: &[usize],
    ) -> Result<(), DomainError> {
        let k = wrt.len();
        let block = 1 + k;
        let zero = Interval::ZERO;
        for (idx, inst) in self.tape.iter().enumerate() {
            let fail = |fault: Fault, operand: Interval| DomainError {
                expression: self.owner[idx] as usize,
                operation: fault.name().to_string(),
                operand,
            };
            let c = |i: u32| self.consts[i as usize].enclosure;
            let (d, src) = split(regs, block, inst.dst);
            match inst.op {
                Op::Var(v) => {
                    let xi = x[v as usize];
                    d[0] = Interval::new(xi.lo(), xi.hi());
                    for (j, &w) in wrt.iter().enumerate() {
                        d[1 + j] = if w == v as usize { ONE } else { zero };
                    }
                }
                Op::Const(i) => {
                    d[0] = c(i);
                    d[1..].fill(zero);
                }
                Op::Neg => {
                    for (o, &v) in d.iter_mut().zip(src.get(inst.a)) {
                        *o = -v;
                    }
                }
                Op::Add => {
                    for ((o, &p), &q) in d.iter_mut().zip(src.get(inst.a)).zip(src.get(inst.b)) {
                        *o = add(p, q);
                    }
                }
                Op::Sub => {
                    for ((o, &p), &q) in d.iter_mut().zip(src.get(inst.a)).zip(src.get(inst.b)) {
                        *o = sub(p, q);
                    }
                }
                Op::Mul => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    d[0] = mul(a[0], b[0]);
                    for j in 1..block {
                        d[j] = add(mul(a[j], b[0]), mul(a[0], b[j]));
                    }
                }
                Op::Div => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    d[0] = iv_div(a[0], b[0]).map_err(|f| fail(f, b[0]))?;
                    for j in 1..block {
                        d[j] = div(sub(a[j], mul(d[0], b[j])), b[0]);
                    }
                }
                Op::Min | Op::Max => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    let (p, q) = (a[0], b[0]);
                    // Same tie-break as the point rule: `a` unless `b` is
                    // strictly better; undecided over the box -> both.
                    let (only_a, only_b) = if inst.op == Op::Min {
                        d[0] = p.min(q);
                        (p.hi() <= q.lo(), q.hi() < p.lo())
                    } else {
                        d[0] = p.max(q);
                        (p.lo() >= q.hi(), q.lo() > p.hi())
                    };
                    for j in 1..block {
                        d[j] = if only_a {
                            a[j]
                        } else if only_b {
                            b[j]
                        } else {
                            a[j].hull(b[j])
                        };
                    }
                }
                Op::Pow => {
                    let (a, b) = (src.get(inst.a), src.get(inst.b));
                    d[0] = iv_pow(a[0], b[0]).map_err(|f| fail(f, a[0]))?;
                    if k > 0 {
                        let t1 = d[0] * b[0] / a[0];
                        let t2 = d[0] * a[0].ln();
                        for j in 1..block {
                            d[j] = add(mul(t1, a[j]), mul(t2, b[j]));
                        }
                    }
                }
                Op::AddC(i) => {
                    let a = src.get(inst.a);
                    d[0] = add(a[0], c(i));
                    d[1..].copy_from_slice(&a[1..]);
                }
                Op::MulC(i) => {
                    let c = c(i);
                    for (o, &v) in d.iter_mut().zip(src.get(inst.a)) {
                        *o = mul(v, c);
                    }
                }
                Op::DivC(i) => {
                    let c = c(i);
                    if c.contains_zero() {
                        return Err(fail(Fault::Division, c));
                    }
                    for (o, &v) in d.iter_mut().zip(src.get(inst.a)) {
                        *o = div(v, c);
                    }
                }
                Op::CSub(i) => {
                    let a = src.get(inst.a);
                    d[0] = sub(c(i), a[0]);
                    for j in 1..block {
                        d[j] = -a[j];
                    }
                }
                Op::CDiv(i) => {
                    let a = src.get(inst.a);
                    d[0] = iv_div(c(i), a[0]).map_err(|f| fail(f, a[0]))?;
                    if k > 0 {
                        let s = -(d[0] / a[0]);
                        for j in 1..block {
                            d[j] = mul(s, a[j]);
                        }
                    }
                }
                Op::Unary(f) => {
                    let a = src.get(inst.a);
                    d[0] = iv_unary(f, a[0]).map_err(|e| fail(e, a[0]))?;
                    // An operand constant along every direction (exact zero
                    // derivatives) gives zero derivatives even where f' is
                    // unbounded, e.g. d sqrt(x1) / d x2 with x1 touching 0.
                    if a[1..].iter().any(|&da| da != zero) {
                        let s = iv_slope(f, a[0], d[0]).map_err(|e| fail(e, a[0]))?;
                        for j in 1..block {
                            d[j] = mul(s, a[j]);
                        }
                    } else {
                        d[1..].fill(zero);
                    }
                }
                Op::Powi(n) => {
                    let a = src.get(inst.a);
                    d[0] = iv_powi(a[0], n).map_err(|e| fail(e, a[0]))?;
                    if k > 0 {
                        let s = iv_powi_slope(a[0], n);
                        for j in 1..block {
                            d[j] = mul(s, a[j]);
                        }
                    }
                }
            }
        }
        Ok(())
    }
}
