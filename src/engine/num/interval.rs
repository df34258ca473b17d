//! Closed intervals of `f64` with outward rounding.
//!
//! Written by hand because the certificate needs intervals that are cheap
//! (`Copy`, two floats, no allocation), that widen outward after every
//! rounded operation, and whose transcendental functions are enclosed with a
//! stated slack; no maintained crate offers that combination without a C
//! dependency (MPFR/arb).
//!
//! Rounding: `+ - * /` and `sqrt` are correctly rounded in IEEE 754, so moving
//! each end one ulp outward encloses the exact result. The standard library's
//! transcendental functions are accurate to well under [`LIBM_ULPS`] ulps on
//! the platforms we build for; their ends are moved that many ulps outward.

use std::fmt;
use std::ops::{Add, Div, Mul, Neg, Sub};

use crate::engine::num::bound::Bound;

/// Outward slack, in ulps, applied to the ends of transcendental functions.
pub const LIBM_ULPS: u32 = 4;

#[derive(Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Interval {
    lo: f64,
    hi: f64,
}

impl fmt::Debug for Interval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{:e}, {:e}]", self.lo, self.hi)
    }
}

fn down(x: f64) -> f64 {
    if x.is_finite() { x.next_down() } else { x }
}

fn up(x: f64) -> f64 {
    if x.is_finite() { x.next_up() } else { x }
}

fn down_n(mut x: f64, n: u32) -> f64 {
    for _ in 0..n {
        x = down(x);
    }
    x
}

fn up_n(mut x: f64, n: u32) -> f64 {
    for _ in 0..n {
        x = up(x);
    }
    x
}

/// `‖A‖_∞ = max_i Σ_j |a_ij|` of a matrix given row by row, each addition
/// rounded up, so the result is an upper bound of the exact norm; a NaN
/// entry makes it +∞. The one place the engine computes this norm: of
/// weights, Jacobian enclosures (by their magnitudes) and gains.
pub fn inf_norm_rows<R: IntoIterator<Item = f64>>(rows: impl IntoIterator<Item = R>) -> f64 {
    let row_sum = |row: R| row.into_iter().fold(0.0f64, |acc, v| up(acc + v.abs()));
    Bound::sup(rows.into_iter().map(row_sum)).get()
}

/// `Σ terms` rounded upward: a naive sum of `k` terms is within
/// `(k − 1)·u·Σ|t|` of the exact one (`u = EPSILON/2`), so adding
/// `k·EPSILON·Σ|t|` covers it with a factor of two to spare. The slack is
/// relative to the magnitudes of the terms, never to the result, which
/// cancellation can make arbitrarily small. NaN gives +∞.
pub fn sum_up(terms: &[f64]) -> f64 {
    let (sum, slack) = sum_and_slack(terms);
    let bound = sum + slack;
    if bound.is_nan() {
        f64::INFINITY
    } else {
        up(bound)
    }
}

/// `Σ terms` rounded downward (see [`sum_up`]). NaN gives −∞.
pub fn sum_down(terms: &[f64]) -> f64 {
    let (sum, slack) = sum_and_slack(terms);
    let bound = sum - slack;
    if bound.is_nan() {
        f64::NEG_INFINITY
    } else {
        down(bound)
    }
}

fn sum_and_slack(terms: &[f64]) -> (f64, f64) {
    let (sum, magnitude) = terms
        .iter()
        .fold((0.0, 0.0), |(s, m), t| (s + t, m + t.abs()));
    let k = terms.len() as f64;
    (sum, k * f64::EPSILON * magnitude + f64::MIN_POSITIVE)
}

/// `a·b` rounded upward (one rounding to nearest, then one ulp up).
pub fn mul_up(a: f64, b: f64) -> f64 {
    let p = a * b;
    if p.is_nan() { f64::INFINITY } else { up(p) }
}

impl Interval {
    pub const ENTIRE: Interval = Interval {
        lo: f64::NEG_INFINITY,
        hi: f64::INFINITY,
    };
    pub const ZERO: Interval = Interval { lo: 0.0, hi: 0.0 };
    pub const UNIT: Interval = Interval { lo: 0.0, hi: 1.0 };
    /// What arithmetic on infinities may leave behind; only tests build it
    /// directly, to see that every consumer reads it as the whole line.
    #[cfg(test)]
    pub(crate) const NAN_ENDS: Interval = Interval {
        lo: f64::NAN,
        hi: f64::NAN,
    };

    /// An interval from its ends; `lo > hi` or a NaN end gives [`Interval::ENTIRE`]
    /// so that a degenerate computation can never shrink an enclosure.
    pub fn new(lo: f64, hi: f64) -> Self {
        if lo <= hi {
            Interval { lo, hi }
        } else {
            Interval::ENTIRE
        }
    }

    /// The lower end.
    pub const fn lo(self) -> f64 {
        self.lo
    }

    /// The upper end.
    pub const fn hi(self) -> f64 {
        self.hi
    }

    pub const fn point(x: f64) -> Self {
        Interval { lo: x, hi: x }
    }

    /// `[m - r, m + r]`, rounded outward.
    pub fn centered(m: f64, r: f64) -> Self {
        Interval::new(down(m - r), up(m + r))
    }

    /// Widen by a few ulps of slack on both ends (for results of libm calls).
    fn libm(lo: f64, hi: f64) -> Self {
        Interval::new(down_n(lo, LIBM_ULPS), up_n(hi, LIBM_ULPS))
    }

    pub fn mid(self) -> f64 {
        0.5 * self.lo + 0.5 * self.hi
    }

    pub fn width(self) -> f64 {
        self.hi - self.lo
    }

    /// `max(|lo|, |hi|)`: the magnitude, an upper bound of `|x|` over the interval.
    pub fn mag(self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }

    pub fn contains(self, x: f64) -> bool {
        self.lo <= x && x <= self.hi
    }

    pub fn contains_zero(self) -> bool {
        self.lo <= 0.0 && self.hi >= 0.0
    }

    pub fn is_finite(self) -> bool {
        self.lo.is_finite() && self.hi.is_finite()
    }

    pub fn hull(self, other: Interval) -> Interval {
        Interval::new(self.lo.min(other.lo), self.hi.max(other.hi))
    }

    pub fn sqr(self) -> Interval {
        let a = self.lo * self.lo;
        let b = self.hi * self.hi;
        if self.contains_zero() {
            Interval::new(0.0, up(a.max(b)))
        } else {
            Interval::new(down(a.min(b)), up(a.max(b)))
        }
    }

    /// Integer power, tight for even exponents.
    pub fn powi(self, n: i32) -> Interval {
        match n {
            0 => Interval::point(1.0),
            1 => self,
            2 => self.sqr(),
            n if n < 0 => Interval::point(1.0) / self.powi(-n),
            n => {
                let half = self.powi(n / 2).sqr();
                if n % 2 == 0 { half } else { half * self }
            }
        }
    }

    /// `sqrt`; the caller must have checked `lo >= 0` (negative parts are
    /// not real and give [`Interval::ENTIRE`]).
    pub fn sqrt(self) -> Interval {
        if self.lo < 0.0 {
            return Interval::ENTIRE;
        }
        Interval::new(down(self.lo.sqrt()).max(0.0), up(self.hi.sqrt()))
    }

    pub fn exp(self) -> Interval {
        Interval::libm(self.lo.exp(), self.hi.exp()).clamp_lo(0.0)
    }

    /// Natural logarithm; requires `lo > 0` (else [`Interval::ENTIRE`]).
    pub fn ln(self) -> Interval {
        if self.lo <= 0.0 {
            return Interval::ENTIRE;
        }
        Interval::libm(self.lo.ln(), self.hi.ln())
    }

    pub fn abs(self) -> Interval {
        if self.lo >= 0.0 {
            self
        } else if self.hi <= 0.0 {
            -self
        } else {
            Interval::new(0.0, self.mag())
        }
    }

    pub fn tanh(self) -> Interval {
        Interval::libm(self.lo.tanh(), self.hi.tanh()).clamp(-1.0, 1.0)
    }

    pub fn atan(self) -> Interval {
        Interval::libm(self.lo.atan(), self.hi.atan())
    }

    pub fn min(self, other: Interval) -> Interval {
        Interval::new(self.lo.min(other.lo), self.hi.min(other.hi))
    }

    pub fn max(self, other: Interval) -> Interval {
        Interval::new(self.lo.max(other.lo), self.hi.max(other.hi))
    }

    /// ReLU.
    pub fn relu(self) -> Interval {
        Interval::new(self.lo.max(0.0), self.hi.max(0.0))
    }

    /// Intersect with `[a, b]`, keeping the result non-empty; used where a
    /// function's range is known (`tanh ∈ [-1, 1]`), never to clip an enclosure
    /// of an unknown quantity.
    fn clamp(self, a: f64, b: f64) -> Interval {
        Interval::new(self.lo.max(a), self.hi.min(b))
    }

    fn clamp_lo(self, a: f64) -> Interval {
        Interval::new(self.lo.max(a), self.hi)
    }

    pub fn sin(self) -> Interval {
        self.periodic(f64::sin, std::f64::consts::FRAC_PI_2)
    }

    pub fn cos(self) -> Interval {
        self.periodic(f64::cos, 0.0)
    }

    /// Enclosure of a sine-like function whose maxima lie at `peak + 2πk`
    /// and minima at `peak + π + 2πk`. The end values are evaluated with libm
    /// slack; whether an extremum lies inside is decided with a relative
    /// tolerance in the conservative direction (a near-miss counts as inside).
    fn periodic(self, f: fn(f64) -> f64, peak: f64) -> Interval {
        use std::f64::consts::{PI, TAU};
        if !self.is_finite() || self.width() >= TAU {
            return Interval::new(-1.0, 1.0);
        }
        let contains_point = |p: f64| {
            // smallest p + 2πk >= lo - tol
            let tol = 1e-9 * (1.0 + self.lo.abs().max(self.hi.abs()));
            let k = ((self.lo - tol - p) / TAU).ceil();
            p + k * TAU <= self.hi + tol
        };
        let a = f(self.lo);
        let b = f(self.hi);
        let mut r = Interval::libm(a.min(b), a.max(b));
        if contains_point(peak) {
            r.hi = 1.0;
        }
        if contains_point(peak + PI) {
            r.lo = -1.0;
        }
        r.clamp(-1.0, 1.0)
    }

    /// `tan`; an interval that may contain a pole gives [`Interval::ENTIRE`].
    pub fn tan(self) -> Interval {
        use std::f64::consts::{FRAC_PI_2, PI};
        if !self.is_finite() || self.width() >= PI {
            return Interval::ENTIRE;
        }
        let tol = 1e-9 * (1.0 + self.mag());
        let k = ((self.lo - tol - FRAC_PI_2) / PI).ceil();
        if FRAC_PI_2 + k * PI <= self.hi + tol {
            return Interval::ENTIRE;
        }
        Interval::libm(self.lo.tan(), self.hi.tan())
    }
}

impl Neg for Interval {
    type Output = Interval;
    fn neg(self) -> Interval {
        Interval {
            lo: -self.hi,
            hi: -self.lo,
        }
    }
}

impl Add for Interval {
    type Output = Interval;
    fn add(self, o: Interval) -> Interval {
        Interval::new(down(self.lo + o.lo), up(self.hi + o.hi))
    }
}

impl Sub for Interval {
    type Output = Interval;
    fn sub(self, o: Interval) -> Interval {
        Interval::new(down(self.lo - o.hi), up(self.hi - o.lo))
    }
}

impl Mul for Interval {
    type Output = Interval;
    fn mul(self, o: Interval) -> Interval {
        // 0 * inf would be NaN; an exact zero factor gives an exact zero.
        if (self.lo == 0.0 && self.hi == 0.0) || (o.lo == 0.0 && o.hi == 0.0) {
            return Interval::ZERO;
        }
        let p = [
            self.lo * o.lo,
            self.lo * o.hi,
            self.hi * o.lo,
            self.hi * o.hi,
        ];
        if p.iter().any(|v| v.is_nan()) {
            return Interval::ENTIRE;
        }
        let lo = p.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = p.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Interval::new(down(lo), up(hi))
    }
}

impl Mul<f64> for Interval {
    type Output = Interval;
    fn mul(self, c: f64) -> Interval {
        if c == 0.0 {
            return Interval::ZERO;
        }
        let (a, b) = (self.lo * c, self.hi * c);
        if a.is_nan() || b.is_nan() {
            return Interval::ENTIRE;
        }
        Interval::new(down(a.min(b)), up(a.max(b)))
    }
}

impl Div for Interval {
    type Output = Interval;
    /// Division; a divisor that contains 0 gives [`Interval::ENTIRE`] (callers
    /// that must report it check [`Interval::contains_zero`] first).
    fn div(self, o: Interval) -> Interval {
        if o.contains_zero() {
            return Interval::ENTIRE;
        }
        let q = [
            self.lo / o.lo,
            self.lo / o.hi,
            self.hi / o.lo,
            self.hi / o.hi,
        ];
        if q.iter().any(|v| v.is_nan()) {
            return Interval::ENTIRE;
        }
        let lo = q.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = q.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Interval::new(down(lo), up(hi))
    }
}

impl From<f64> for Interval {
    fn from(x: f64) -> Self {
        Interval::point(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sample(i: Interval, t: f64) -> f64 {
        i.lo + (i.hi - i.lo) * t
    }

    fn iv() -> impl Strategy<Value = Interval> {
        (-10.0f64..10.0, 0.0f64..5.0).prop_map(|(a, w)| Interval::new(a, a + w))
    }

    proptest! {
        #[test]
        fn ops_enclose_samples(a in iv(), b in iv(), s in 0.0f64..1.0, t in 0.0f64..1.0) {
            let (x, y) = (sample(a, s), sample(b, t));
            prop_assert!((a + b).contains(x + y));
            prop_assert!((a - b).contains(x - y));
            prop_assert!((a * b).contains(x * y));
            if !b.contains_zero() { prop_assert!((a / b).contains(x / y)); }
            prop_assert!(a.sin().contains(x.sin()));
            prop_assert!(a.cos().contains(x.cos()));
            prop_assert!(a.exp().contains(x.exp()));
            prop_assert!(a.sqr().contains(x * x));
            prop_assert!(a.powi(3).contains(x * x * x));
            prop_assert!(a.abs().contains(x.abs()));
            prop_assert!(a.tanh().contains(x.tanh()));
            prop_assert!(a.atan().contains(x.atan()));
            if a.lo > 0.0 {
                prop_assert!(a.ln().contains(x.ln()));
                prop_assert!(a.sqrt().contains(x.sqrt()));
            }
            let ta = a.tan();
            if ta.is_finite() { prop_assert!(ta.contains(x.tan())); }
        }
    }

    #[test]
    fn sin_finds_interior_extrema() {
        let r = Interval::new(1.0, 2.0).sin();
        assert_eq!(r.hi, 1.0);
        assert!(r.lo <= 1.0f64.sin());
        let r = Interval::new(4.0, 5.0).sin();
        assert_eq!(r.lo, -1.0);
    }

    #[test]
    fn division_by_zero_containing_interval_is_entire() {
        let r = Interval::new(1.0, 2.0) / Interval::new(-1.0, 1.0);
        assert!(!r.is_finite());
    }

    #[test]
    fn tan_over_pole_is_entire() {
        assert!(!Interval::new(1.5, 1.7).tan().is_finite());
    }
}
