//! The meaning of every operation, defined once for points and once for
//! intervals.
//!
//! The constant folder and the tape kernels both call these functions, so a
//! subexpression folded at compile time has exactly the value (and, in
//! interval mode, at least the enclosure) that evaluating it at run time
//! would have produced.

use std::fmt;
use std::ops::{Add, Div, Mul, Neg, Sub};

use crate::engine::num::interval::Interval;

/// A floating-point lane type for the point evaluators (`f32` and `f64`).
///
/// The batch kernels are generic over this trait rather than over a trait
/// object so that every per-instruction loop is monomorphized and can be
/// vectorized.
pub trait Real:
    Copy
    + Send
    + Sync
    + Default
    + PartialOrd
    + fmt::Debug
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    fn sin(self) -> Self;
    fn cos(self) -> Self;
    fn tan(self) -> Self;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    fn tanh(self) -> Self;
    fn atan(self) -> Self;
    fn powi(self, n: i32) -> Self;
    fn powf(self, y: Self) -> Self;
}

macro_rules! impl_real {
    ($t:ty) => {
        impl Real for $t {
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            fn to_f64(self) -> f64 {
                self as f64
            }
            fn sin(self) -> Self {
                <$t>::sin(self)
            }
            fn cos(self) -> Self {
                <$t>::cos(self)
            }
            fn tan(self) -> Self {
                <$t>::tan(self)
            }
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            fn tanh(self) -> Self {
                <$t>::tanh(self)
            }
            fn atan(self) -> Self {
                <$t>::atan(self)
            }
            fn powi(self, n: i32) -> Self {
                <$t>::powi(self, n)
            }
            fn powf(self, y: Self) -> Self {
                <$t>::powf(self, y)
            }
        }
    };
}

impl_real!(f32);
impl_real!(f64);

/// One-argument functions of the language.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(super) enum Func {
    Sin,
    Cos,
    Tan,
    Exp,
    Log,
    Sqrt,
    Abs,
    Tanh,
    Atan,
}

pub(super) fn zip1<T: Copy>(out: &mut [T], a: &[T], f: impl Fn(T) -> T) {
    for (o, &x) in out.iter_mut().zip(a) {
        *o = f(x);
    }
}

pub(super) fn zip2<T: Copy>(out: &mut [T], a: &[T], b: &[T], f: impl Fn(T, T) -> T) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = f(x, y);
    }
}

pub(super) fn zip3<T: Copy>(out: &mut [T], a: &[T], b: &[T], c: &[T], f: impl Fn(T, T, T) -> T) {
    for (((o, &x), &y), &z) in out.iter_mut().zip(a).zip(b).zip(c) {
        *o = f(x, y, z);
    }
}

pub(super) fn zip4<T: Copy>(
    out: &mut [T],
    a: &[T],
    b: &[T],
    c: &[T],
    d: &[T],
    f: impl Fn(T, T, T, T) -> T,
) {
    for ((((o, &x), &y), &z), &w) in out.iter_mut().zip(a).zip(b).zip(c).zip(d) {
        *o = f(x, y, z, w);
    }
}

/// `out = f(a)` elementwise. The match is outside the loop so that each
/// arm is a tight loop over one function.
pub(super) fn unary_column<T: Real>(f: Func, out: &mut [T], a: &[T]) {
    match f {
        Func::Sin => zip1(out, a, T::sin),
        Func::Cos => zip1(out, a, T::cos),
        Func::Tan => zip1(out, a, T::tan),
        Func::Exp => zip1(out, a, T::exp),
        Func::Log => zip1(out, a, T::ln),
        Func::Sqrt => zip1(out, a, T::sqrt),
        Func::Abs => zip1(out, a, T::abs),
        Func::Tanh => zip1(out, a, T::tanh),
        Func::Atan => zip1(out, a, T::atan),
    }
}

pub(super) fn unary<T: Real>(f: Func, x: T) -> T {
    let mut out = [x];
    unary_column(f, &mut out, &[x]);
    out[0]
}

/// `out = f'(a)` given `v = f(a)`; reusing `v` saves a second libm call for
/// `tan`, `exp`, `sqrt` and `tanh`.
pub(super) fn slope_column<T: Real>(f: Func, out: &mut [T], a: &[T], v: &[T]) {
    let one = T::from_f64(1.0);
    let half = T::from_f64(0.5);
    match f {
        Func::Sin => zip1(out, a, T::cos),
        Func::Cos => zip1(out, a, |x| -x.sin()),
        Func::Tan => zip1(out, v, |y| one + y * y),
        Func::Exp => out.copy_from_slice(v),
        Func::Log => zip1(out, a, |x| one / x),
        Func::Sqrt => zip1(out, v, |y| half / y),
        Func::Abs => zip1(out, a, sign),
        Func::Tanh => zip1(out, v, |y| one - y * y),
        Func::Atan => zip1(out, a, |x| one / (one + x * x)),
    }
}

/// The derivative of `abs` at a point: the sign, with 0 at 0 (any value in
/// `[-1, 1]` is a valid subgradient there, and 0 lies in the interval-mode
/// `[-1, 1]`).
fn sign<T: Real>(x: T) -> T {
    let zero = T::from_f64(0.0);
    if x > zero {
        T::from_f64(1.0)
    } else if x < zero {
        T::from_f64(-1.0)
    } else {
        zero
    }
}

/// `x^y` for a non-constant or non-integer exponent means `exp(y ln x)`, so a
/// negative base is NaN even where `powf` would return a value (e.g. an
/// integer-valued `y` computed at run time); this keeps the point modes in
/// step with interval mode, which rejects bases that are not positive.
pub(super) fn pow<T: Real>(x: T, y: T) -> T {
    if x < T::from_f64(0.0) {
        T::from_f64(f64::NAN)
    } else {
        x.powf(y)
    }
}

/// `min` keeps `a` unless `b` is strictly smaller; the derivative rules
/// (point and interval) use the same tie-break, which is what lets the
/// interval Jacobian contain the point Jacobian at ties.
pub(super) fn min<T: PartialOrd>(a: T, b: T) -> T {
    if b < a { b } else { a }
}

/// See [`min`].
pub(super) fn max<T: PartialOrd>(a: T, b: T) -> T {
    if b > a { b } else { a }
}

/// Why an interval operation has no finite enclosure.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Fault {
    Sqrt,
    SqrtSlope,
    Log,
    Division,
    Tan,
    Power,
    NegativePower,
}

impl Fault {
    /// The `DomainError::operation` vocabulary.
    pub(super) fn name(self) -> &'static str {
        match self {
            Fault::Sqrt => "sqrt",
            Fault::SqrtSlope => "sqrt derivative",
            Fault::Log => "log",
            Fault::Division => "division",
            Fault::Tan => "tan",
            Fault::Power => "power",
            Fault::NegativePower => "negative power",
        }
    }
}

pub(super) const ONE: Interval = Interval::point(1.0);

pub(super) fn iv_unary(f: Func, a: Interval) -> Result<Interval, Fault> {
    Ok(match f {
        Func::Sin => a.sin(),
        Func::Cos => a.cos(),
        Func::Tan => {
            // `Interval::tan` answers ENTIRE when a pole may be inside (or
            // the operand is unbounded); either way there is no enclosure.
            let r = a.tan();
            if !r.is_finite() {
                return Err(Fault::Tan);
            }
            r
        }
        Func::Exp => a.exp(),
        Func::Log if a.lo() > 0.0 => a.ln(),
        Func::Log => return Err(Fault::Log),
        Func::Sqrt if a.lo() >= 0.0 => a.sqrt(),
        Func::Sqrt => return Err(Fault::Sqrt),
        Func::Abs => a.abs(),
        Func::Tanh => a.tanh(),
        Func::Atan => a.atan(),
    })
}

/// Enclosure of `f'` over `a`, given `v` an enclosure of `f(a)`.
pub(super) fn iv_slope(f: Func, a: Interval, v: Interval) -> Result<Interval, Fault> {
    Ok(match f {
        Func::Sin => a.cos(),
        Func::Cos => -a.sin(),
        Func::Tan => ONE + v.sqr(),
        Func::Exp => v,
        Func::Log => ONE / a,
        Func::Sqrt => {
            if a.lo() <= 0.0 || v.contains_zero() {
                return Err(Fault::SqrtSlope);
            }
            Interval::point(0.5) / v
        }
        Func::Abs if a.lo() > 0.0 => ONE,
        Func::Abs if a.hi() < 0.0 => -ONE,
        Func::Abs => Interval::new(-1.0, 1.0),
        Func::Tanh => {
            // tanh' = 1 - tanh^2 lies in (0, 1]; intersecting is sound and
            // removes the rounding overshoot.
            let s = ONE - v.sqr();
            Interval::new(s.lo().max(0.0), s.hi().min(1.0))
        }
        Func::Atan => ONE / (ONE + a.sqr()),
    })
}

pub(super) fn iv_div(a: Interval, b: Interval) -> Result<Interval, Fault> {
    if b.contains_zero() {
        Err(Fault::Division)
    } else {
        Ok(a / b)
    }
}

pub(super) fn iv_powi(a: Interval, n: i32) -> Result<Interval, Fault> {
    if n < 0 && a.contains_zero() {
        Err(Fault::NegativePower)
    } else {
        Ok(a.powi(n))
    }
}

/// `d/dx x^n = n x^(n-1)`; `a` has already passed [`iv_powi`].
pub(super) fn iv_powi_slope(a: Interval, n: i32) -> Interval {
    if n == 0 {
        Interval::ZERO
    } else {
        a.powi(n - 1) * f64::from(n)
    }
}

pub(super) fn iv_pow(a: Interval, b: Interval) -> Result<Interval, Fault> {
    if a.lo() <= 0.0 {
        Err(Fault::Power)
    } else {
        Ok((b * a.ln()).exp())
    }
}

/// `[-1, 1]`-style text for messages: plain decimals where they are short,
/// scientific notation otherwise.
pub(super) struct Num(pub f64);

impl fmt::Display for Num {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let a = self.0.abs();
        if a == 0.0 || !a.is_finite() || (1e-4..1e15).contains(&a) {
            write!(f, "{}", self.0)
        } else {
            write!(f, "{:e}", self.0)
        }
    }
}
