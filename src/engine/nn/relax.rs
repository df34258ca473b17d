//! Linear relaxations of a clamp (a ReLU is `clamp(·, 0, ∞)`) over an
//! interval of its input: one slope with a gap, for the output affine form
//! of [`crate::engine::nn::mlp::Mlp::enclose_batch`], and a lower and an
//! upper line, for the backward bound of `crate::engine::nn::crown`
//! (docs/design.md §1.4, "affine form", "backward form").

/// `clamp(z, floor, ceil) − λ·z ∈ [gap_lo, gap_hi]` for every `z` in the
/// interval it was made for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClampRelaxation {
    pub lambda: f64,
    pub gap_lo: f64,
    pub gap_hi: f64,
}

/// A relaxation of `clamp(·, floor, ceil)` on `[lo, hi]`, or `None` when the
/// interval is not finite.
///
/// Any `λ ∈ [0, 1]` gives a sound relaxation, so the rounding of `λ` does
/// not matter; the chord slope `(clamp(hi) − clamp(lo))/(hi − lo)` is the
/// tightest for a single kink (it is DeepPoly's `u/(u − l)` for a ReLU).
/// `g(z) = clamp(z) − λz` is piecewise linear with kinks at `floor` and
/// `ceil`, so its extremes on `[lo, hi]` are at the ends or at a kink inside.
/// Each candidate `clamp(p) − λp` is computed with two roundings (of `λp`
/// and of the difference), each within a relative `u`; widening by
/// `EPSILON·(|λp| + |g|)` (that is `2u`) and one ulp outward covers both.
pub fn clamp_relaxation(lo: f64, hi: f64, floor: f64, ceil: f64) -> Option<ClampRelaxation> {
    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return None;
    }
    let lambda = chord(lo, hi, floor, ceil);
    let (gap_lo, gap_hi) = gap(lo, hi, floor, ceil, lambda);
    Some(ClampRelaxation {
        lambda,
        gap_lo,
        gap_hi,
    })
}

/// The chord slope `(clamp(hi) − clamp(lo))/(hi − lo)` in `[0, 1]` (0 on a
/// single point).
fn chord(lo: f64, hi: f64, floor: f64, ceil: f64) -> f64 {
    let clamp = |z: f64| z.clamp(floor, ceil);
    if hi > lo {
        ((clamp(hi) - clamp(lo)) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Bounds of `clamp(z) − λz` over `[lo, hi]` (finite, `lo ≤ hi`), rounded
/// outward: its extremes are at the ends or at a kink inside.
fn gap(lo: f64, hi: f64, floor: f64, ceil: f64, lambda: f64) -> (f64, f64) {
    let clamp = |z: f64| z.clamp(floor, ceil);
    let kinks = [floor, ceil].into_iter().filter(|k| lo < *k && *k < hi);
    let (mut gap_lo, mut gap_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in [lo, hi].into_iter().chain(kinks) {
        let scaled = lambda * p;
        let g = clamp(p) - scaled;
        let err = f64::EPSILON * (scaled.abs() + g.abs());
        gap_lo = gap_lo.min((g - err).next_down());
        gap_hi = gap_hi.max((g + err).next_up());
    }
    (gap_lo, gap_hi)
}

/// A line `slope·z + offset` on one side of a unit over an interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    pub slope: f64,
    pub offset: f64,
}

/// `lower.slope·z + lower.offset ≤ clamp(z, floor, ceil) ≤ upper.slope·z +
/// upper.offset` for every `z` of the interval they were made for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitBounds {
    pub lower: Line,
    pub upper: Line,
}

/// Two lines around `clamp(·, floor, ceil)` on `[lo, hi]` for a backward
/// (CROWN) bound, or `None` when the interval is not finite. A decided unit
/// is its own exact line. Where a single kink lies inside, the side on
/// which the unit is convex takes the chord and the other side slope 0 or
/// 1, whichever leaves the smaller area (for a ReLU: 1 iff `hi ≥ −lo`);
/// with both kinks inside, both take the chord. Any slope is sound, because
/// each offset is the outward-rounded extreme of `clamp(z) − slope·z` at the
/// ends and kinks (see [`clamp_relaxation`]); the rules only make it tight.
pub fn unit_bounds(lo: f64, hi: f64, floor: f64, ceil: f64) -> Option<UnitBounds> {
    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return None;
    }
    let exact = |slope: f64, offset: f64| {
        let line = Line { slope, offset };
        Some(UnitBounds {
            lower: line,
            upper: line,
        })
    };
    if lo >= floor && hi <= ceil {
        return exact(1.0, 0.0);
    }
    if hi <= floor || lo >= ceil {
        return exact(0.0, lo.clamp(floor, ceil));
    }
    let chord = chord(lo, hi, floor, ceil);
    let step = |identity: bool| if identity { 1.0 } else { 0.0 };
    let (lower, upper) = match (lo < floor, hi > ceil) {
        (true, false) => (step(hi - floor >= floor - lo), chord),
        (false, true) => (chord, step(ceil - lo >= hi - ceil)),
        _ => (chord, chord),
    };
    Some(UnitBounds {
        lower: Line {
            slope: lower,
            offset: gap(lo, hi, floor, ceil, lower).0,
        },
        upper: Line {
            slope: upper,
            offset: gap(lo, hi, floor, ceil, upper).1,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::{clamp_relaxation, unit_bounds};

    /// Dense points of `[lo, hi]` (and its ends) all satisfy the relaxation.
    fn holds(lo: f64, hi: f64, floor: f64, ceil: f64) -> bool {
        let r = clamp_relaxation(lo, hi, floor, ceil).expect("finite");
        (0..=10_000).all(|i| {
            let z = if i == 10_000 {
                hi
            } else {
                lo + (hi - lo) * i as f64 / 10_000.0
            };
            let g = z.clamp(floor, ceil) - r.lambda * z;
            r.gap_lo <= g && g <= r.gap_hi
        })
    }

    #[test]
    fn the_relaxation_holds_on_every_kind_of_interval() {
        // A ReLU straddled, a clamp straddled on one side and on both, an
        // interval inside, one below the floor, one above the ceiling.
        let cases = [
            (-1.0, 3.0, 0.0, f64::INFINITY),
            (-0.5, 0.2, -0.3, 0.3),
            (-2.0, 5.0, -0.3, 0.3),
            (-0.1, 0.1, -0.3, 0.3),
            (-4.0, -1.0, -0.3, 0.3),
            (1e8, 1e8 + 3.0, -0.3, 0.3),
            (0.25, 0.25, -0.3, 0.3),
        ];
        for (lo, hi, floor, ceil) in cases {
            assert!(
                holds(lo, hi, floor, ceil),
                "[{lo}, {hi}] clamp {floor}..{ceil}"
            );
        }
    }

    #[test]
    fn the_relu_relaxation_is_the_chord() {
        // relu on [−1, 3]: λ = 3/4, relu(z) − 3z/4 ∈ [0, 3/4], both ends reached.
        let r = clamp_relaxation(-1.0, 3.0, 0.0, f64::INFINITY).unwrap();
        assert_eq!(r.lambda, 0.75);
        assert!(r.gap_lo <= 0.0 && r.gap_lo > -1e-15);
        assert!(r.gap_hi >= 0.75 && r.gap_hi < 0.75 + 1e-15);
        // Inside the clamp it is the identity.
        let inside = clamp_relaxation(-0.1, 0.2, -1.0, 1.0).unwrap();
        assert_eq!(inside.lambda, 1.0);
        assert!(inside.gap_hi - inside.gap_lo < 1e-15);
    }

    #[test]
    fn an_unbounded_interval_has_no_relaxation() {
        assert_eq!(clamp_relaxation(f64::NEG_INFINITY, 1.0, 0.0, 1.0), None);
        assert_eq!(clamp_relaxation(f64::NAN, 1.0, 0.0, 1.0), None);
        assert_eq!(clamp_relaxation(2.0, 1.0, 0.0, 1.0), None);
    }

    /// Both lines of [`unit_bounds`] hold at dense points of `[lo, hi]` (and
    /// its kinks), and
    /// each touches the unit somewhere (within `tol`): a line moved inward
    /// by more than that, or given a slope the unit does not support, is
    /// caught.
    fn lines_hold_and_touch(lo: f64, hi: f64, floor: f64, ceil: f64) -> bool {
        let u = unit_bounds(lo, hi, floor, ceil).expect("finite");
        let (mut above, mut below) = (f64::INFINITY, f64::INFINITY);
        let grid = (0..10_000).map(|i| lo + (hi - lo) * f64::from(i) / 10_000.0);
        let kinks = [floor, ceil].into_iter().filter(|k| lo < *k && *k < hi);
        for z in grid.chain([hi]).chain(kinks) {
            let y = z.clamp(floor, ceil);
            let up = u.upper.slope * z + u.upper.offset;
            let down = u.lower.slope * z + u.lower.offset;
            let tol = 1e-14 * (1.0 + z.abs());
            if !(down - tol <= y && y <= up + tol) {
                return false;
            }
            above = above.min(up - y);
            below = below.min(y - down);
        }
        let tol = 1e-12 * (1.0 + lo.abs().max(hi.abs()));
        above <= tol && below <= tol
    }

    #[test]
    fn the_backward_lines_hold_and_touch_on_every_kind_of_interval() {
        // A ReLU straddled mostly above and mostly below; a clamp straddled at
        // its floor, at its ceiling, at both; decided inside and outside.
        let cases = [
            (-1.0, 3.0, 0.0, f64::INFINITY),
            (-3.0, 1.0, 0.0, f64::INFINITY),
            (-0.5, 0.2, -0.3, 0.3),
            (-0.2, 0.9, -0.3, 0.3),
            (-2.0, 5.0, -0.3, 0.3),
            (-0.1, 0.1, -0.3, 0.3),
            (-4.0, -1.0, -0.3, 0.3),
            (1e8, 1e8 + 3.0, -0.3, 0.3),
        ];
        for (lo, hi, floor, ceil) in cases {
            assert!(
                lines_hold_and_touch(lo, hi, floor, ceil),
                "[{lo}, {hi}] clamp {floor}..{ceil}"
            );
        }
    }

    #[test]
    fn the_relu_takes_the_chord_above_and_the_longer_side_below() {
        let up = unit_bounds(-1.0, 3.0, 0.0, f64::INFINITY).unwrap();
        assert_eq!((up.upper.slope, up.lower.slope), (0.75, 1.0));
        assert!(up.upper.offset >= 0.75 && up.upper.offset < 0.75 + 1e-15);
        let down = unit_bounds(-3.0, 1.0, 0.0, f64::INFINITY).unwrap();
        assert_eq!((down.upper.slope, down.lower.slope), (0.25, 0.0));
        assert!(down.lower.offset <= 0.0 && down.lower.offset > -1e-15);
    }
}
