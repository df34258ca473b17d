//! A static bound on the rounding error of point evaluation over a box.
//!
//! The certificate uses f64 point values (`d(x_c)`, `B(f(x_c))`), and a
//! slack relative to the *result* is defeated by cancellation:
//! `(x1 + 1e16) − 1e16` is 0 in f64 for every `|x1| < 1`. Interval
//! evaluation at every point would be sound but several times slower than
//! the batched f64 kernels, so instead this runs a forward error analysis
//! of the tape once per box: for every register the interval `A` of its
//! exact values over the box (interval mode) and a bound `E` on
//! `|computed − exact|` at any point of the box. The computed value lies in
//! `W = A ± E`, and each instruction's error follows from its operands'
//! (`a_fl·b_fl − a·b = a_fl·(b_fl − b) + b·(a_fl − a)`, a mean-value bound
//! for functions) plus its own rounding, relative to the magnitude of `W`:
//! the *terms'* magnitude, which is what cancellation cannot hide.
//!
//! The bound holds for any evaluation of the tape that rounds each
//! instruction once (basic operations correctly rounded, libm functions
//! within [`LIBM_ULPS`] ulps), which is what the scalar and batch kernels
//! do; point inputs are taken as exact.

use super::ops::{Fault, Func, iv_div, iv_pow, iv_powi, iv_powi_slope, iv_slope, iv_unary};
use super::tape::Op;
use super::{DomainError, Program};
use crate::engine::num::interval::{Interval, LIBM_ULPS};

/// Unit roundoff of f64 (2⁻⁵³).
const UNIT: f64 = f64::EPSILON / 2.0;
/// Absolute error allowance per instruction for underflow to subnormals.
const TINY: f64 = 4.0 * f64::MIN_POSITIVE;

/// A register during the analysis: exact values, the error bound, and
/// whether the computed value is known to be non-negative (a square or an
/// absolute value is, whatever its rounding).
#[derive(Clone, Copy)]
struct Tracked {
    exact: Interval,
    error: f64,
    non_negative: bool,
}

impl Tracked {
    fn new(exact: Interval, error: f64) -> Tracked {
        Tracked {
            exact,
            error,
            non_negative: false,
        }
    }

    /// The interval that holds the computed value.
    fn computed(self) -> Interval {
        let w = widen(self.exact, self.error);
        if self.non_negative && w.lo() < 0.0 {
            Interval::new(0.0, w.hi().max(0.0))
        } else {
            w
        }
    }
}

fn widen(a: Interval, e: f64) -> Interval {
    if e == 0.0 {
        a
    } else {
        Interval::new((a.lo() - e).next_down(), (a.hi() + e).next_up())
    }
}

/// The error formulas are evaluated in f64 with at most a few roundings
/// each; a relative `4·EPSILON` (eight unit roundoffs) covers them.
fn inflate(e: f64) -> f64 {
    if e.is_nan() {
        f64::INFINITY
    } else {
        e * (1.0 + 4.0 * f64::EPSILON) + TINY
    }
}

/// `x·e` with `0·∞ = 0`: an exact operand does not propagate an unbounded slope.
fn times(x: f64, e: f64) -> f64 {
    if e == 0.0 { 0.0 } else { x * e }
}

/// Error of `a / b` given both operands' analyses and the quotient's
/// computed enclosure: `(a_fl − a)/b_fl + a·(b − b_fl)/(b·b_fl)`.
fn quotient_error(a: Tracked, b: Tracked, result: Interval) -> f64 {
    let (wb, ab) = (b.computed(), b.exact);
    let mig = |i: Interval| {
        if i.contains_zero() {
            0.0
        } else {
            i.lo().abs().min(i.hi().abs())
        }
    };
    let (mw, ma) = (mig(wb), mig(ab));
    if (a.error > 0.0 || b.error > 0.0) && (mw == 0.0 || ma == 0.0) {
        return f64::INFINITY;
    }
    let from_a = if a.error == 0.0 { 0.0 } else { a.error / mw };
    let from_b = if b.error == 0.0 {
        0.0
    } else {
        a.exact.mag() * b.error / (ma * mw)
    };
    inflate(from_a + from_b + UNIT * result.mag())
}

fn unary_error(f: Func, a: Tracked) -> Result<(Interval, f64), Fault> {
    let exact = iv_unary(f, a.exact)?;
    // Computed operands may stray outside the function's domain where the
    // exact ones do not (sqrt of a rounded −0.0…1): the error is then unbounded.
    let error = || -> Result<f64, Fault> {
        let wa = a.computed();
        let range = iv_unary(f, wa)?;
        let propagated = if a.error == 0.0 {
            0.0
        } else if f == Func::Sqrt {
            // |√a − √b| ≤ √|a − b| holds up to a = 0, where the slope does not.
            let holder = a.error.sqrt().next_up();
            iv_slope(f, wa, range).map_or(holder, |s| holder.min(s.mag() * a.error))
        } else {
            iv_slope(f, wa, range)?.mag() * a.error
        };
        let own = match f {
            Func::Abs => 0.0,
            Func::Sqrt => UNIT * range.mag(),
            _ => f64::from(LIBM_ULPS) * f64::EPSILON * range.mag(),
        };
        Ok(inflate(propagated + own))
    };
    Ok((exact, error().unwrap_or(f64::INFINITY)))
}

impl Program {
    /// For each output, a bound on `|eval(x) − exact(x)|` valid at every
    /// point `x` of the box (see the module documentation). Fails where
    /// interval evaluation over the box fails.
    pub fn rounding_bound(&self, x: &[Interval]) -> Result<Vec<f64>, DomainError> {
        assert_eq!(x.len(), self.n_vars, "one interval per variable");
        let mut regs = vec![Tracked::new(Interval::ZERO, 0.0); self.n_regs];
        for (idx, inst) in self.tape.iter().enumerate() {
            let fail = |fault: Fault, operand: Interval| DomainError {
                expression: self.owner[idx] as usize,
                operation: fault.name().to_string(),
                operand,
            };
            let constant = |i: u32| {
                let c = self.consts[i as usize];
                let error = (c.enclosure.lo() - c.value)
                    .abs()
                    .max((c.enclosure.hi() - c.value).abs());
                Tracked::new(c.enclosure, error)
            };
            let a = regs[inst.a as usize];
            let b = regs[inst.b as usize];
            regs[inst.dst as usize] = match inst.op {
                Op::Var(v) => Tracked::new(x[v as usize], 0.0),
                Op::Const(i) => constant(i),
                Op::Neg => Tracked::new(-a.exact, a.error),
                Op::Add => sum(a, b, false),
                Op::Sub => sum(a, b, true),
                Op::AddC(i) => sum(a, constant(i), false),
                Op::CSub(i) => sum(constant(i), a, true),
                Op::Mul => product(a, b),
                Op::MulC(i) => product(constant(i), a),
                Op::Div => quotient(a, b).map_err(|f| fail(f, b.exact))?,
                Op::DivC(i) => quotient(a, constant(i)).map_err(|f| fail(f, a.exact))?,
                Op::CDiv(i) => quotient(constant(i), a).map_err(|f| fail(f, a.exact))?,
                Op::Min | Op::Max => {
                    let exact = if inst.op == Op::Min {
                        a.exact.min(b.exact)
                    } else {
                        a.exact.max(b.exact)
                    };
                    Tracked::new(exact, a.error.max(b.error))
                }
                Op::Unary(f) => {
                    let (exact, error) = unary_error(f, a).map_err(|e| fail(e, a.exact))?;
                    Tracked {
                        non_negative: matches!(f, Func::Abs | Func::Sqrt | Func::Exp),
                        ..Tracked::new(exact, error)
                    }
                }
                Op::Powi(n) => Tracked {
                    non_negative: n % 2 == 0,
                    ..power_int(a, n).map_err(|e| fail(e, a.exact))?
                },
                Op::Pow => power(a, b).map_err(|e| fail(e, a.exact))?,
            };
        }
        Ok(self
            .outputs
            .iter()
            .map(|&r| regs[r as usize].error)
            .collect())
    }
}

fn sum(a: Tracked, b: Tracked, subtract: bool) -> Tracked {
    let (exact, computed) = if subtract {
        (a.exact - b.exact, a.computed() - b.computed())
    } else {
        (a.exact + b.exact, a.computed() + b.computed())
    };
    Tracked::new(exact, inflate(a.error + b.error + UNIT * computed.mag()))
}

fn product(a: Tracked, b: Tracked) -> Tracked {
    let computed = a.computed() * b.computed();
    let error =
        times(a.computed().mag(), b.error) + times(b.exact.mag(), a.error) + UNIT * computed.mag();
    Tracked::new(a.exact * b.exact, inflate(error))
}

fn quotient(a: Tracked, b: Tracked) -> Result<Tracked, Fault> {
    let exact = iv_div(a.exact, b.exact)?;
    let computed = iv_div(a.computed(), b.computed());
    let error = computed.map_or(f64::INFINITY, |c| quotient_error(a, b, c));
    Ok(Tracked::new(exact, error))
}

/// `x^n` by `powi`: any product tree of `|n|` factors (and a reciprocal for
/// negative `n`) has a relative error below `(|n| + 1)` unit roundoffs;
/// `(|n| + 2)·EPSILON` leaves a factor of two on top.
fn power_int(a: Tracked, n: i32) -> Result<Tracked, Fault> {
    let exact = iv_powi(a.exact, n)?;
    let wa = a.computed();
    let error = iv_powi(wa, n).map_or(f64::INFINITY, |computed| {
        let propagated = times(iv_powi_slope(wa, n).mag(), a.error);
        let own = (f64::from(n.unsigned_abs()) + 2.0) * f64::EPSILON * computed.mag();
        inflate(propagated + own)
    });
    Ok(Tracked::new(exact, error))
}

/// `a^b = exp(b·ln a)` by `powf`: slopes `b·a^(b−1)` and `a^b·ln a`.
fn power(a: Tracked, b: Tracked) -> Result<Tracked, Fault> {
    let exact = iv_pow(a.exact, b.exact)?;
    let (wa, wb) = (a.computed(), b.computed());
    let error = iv_pow(wa, wb).map_or(f64::INFINITY, |computed| {
        let slope_a = (computed * wb / wa).mag();
        let slope_b = (computed * wa.ln()).mag();
        let own = f64::from(LIBM_ULPS) * f64::EPSILON * computed.mag();
        inflate(times(slope_a, a.error) + times(slope_b, b.error) + own)
    });
    Ok(Tracked::new(exact, error))
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;

    fn program(src: &str) -> Program {
        let vars = ["x1".to_string(), "u1".to_string()];
        Program::compile(&[src.to_string()], &vars, &BTreeMap::new()).unwrap()
    }

    fn bound(src: &str, x: Interval, u: Interval) -> f64 {
        program(src).rounding_bound(&[x, u]).unwrap()[0]
    }

    #[test]
    fn cancellation_of_large_terms_is_bounded_by_their_magnitude() {
        let unit = Interval::new(-1.0, 1.0);
        let e = bound("(x1 + 1e16) - 1e16 + 0.1*u1", unit, unit);
        // Each of the two large operations may round by half an ulp of 1e16 (= 1).
        assert!(e >= 1.0, "{e}");
        assert!(e < 4.0, "{e}");
    }

    #[test]
    fn benign_expressions_get_a_bound_of_a_few_ulps() {
        let x = Interval::new(-3.2, 3.2);
        let u = Interval::new(-10.0, 10.0);
        let e = bound("x1 + 0.01*(9.8*sin(x1) + u1/2)", x, u);
        assert!(e > 0.0 && e < 1e-14, "{e}");
    }

    #[test]
    fn the_bound_holds_at_points_against_exact_rational_arithmetic() {
        // (x1 + c) - c is exactly x1 in the reals; the computed value must lie
        // within the bound of it at every sampled point.
        let p = program("(x1 + 12345.678) - 12345.678 + x1*u1/3");
        let dom = [Interval::new(-2.0, 2.0), Interval::new(-1.0, 1.0)];
        let e = p.rounding_bound(&dom).unwrap()[0];
        for k in 0..2000 {
            let x1 = -2.0 + 4.0 * (k as f64 * 0.618_033_988_75).fract();
            let u1 = -1.0 + 2.0 * (k as f64 * 0.414_213_562_37).fract();
            let mut out = [0.0];
            p.eval(&[x1, u1], &mut out);
            // x1*u1/3 in f64 has at most two roundings of relative UNIT.
            let exact = x1 + x1 * u1 / 3.0;
            let slack = 4.0 * UNIT * (x1 * u1).abs();
            assert!((out[0] - exact).abs() <= e + slack, "at {x1}, {u1}");
        }
    }

    #[test]
    fn division_near_zero_gives_an_unbounded_error_not_a_small_one() {
        // The exact denominator is at least 1e-300, the computed one may be 0.
        let e = bound("1/(x1 + 1e-300)", Interval::new(0.0, 1.0), Interval::ZERO);
        assert!(e.is_infinite(), "{e}");
    }
}
