//! The linear relaxation of a clamp over an interval of its input, for the
//! output affine form of [`crate::engine::nn::mlp::Mlp::enclose_batch`]
//! (docs/design.md §1.4, "affine form").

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
    let clamp = |z: f64| z.clamp(floor, ceil);
    let lambda = if hi > lo {
        ((clamp(hi) - clamp(lo)) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let kinks = [floor, ceil].into_iter().filter(|k| lo < *k && *k < hi);
    let (mut gap_lo, mut gap_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in [lo, hi].into_iter().chain(kinks) {
        let scaled = lambda * p;
        let g = clamp(p) - scaled;
        let err = f64::EPSILON * (scaled.abs() + g.abs());
        gap_lo = gap_lo.min((g - err).next_down());
        gap_hi = gap_hi.max((g + err).next_up());
    }
    Some(ClampRelaxation {
        lambda,
        gap_lo,
        gap_hi,
    })
}

#[cfg(test)]
mod tests {
    use super::clamp_relaxation;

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
}
