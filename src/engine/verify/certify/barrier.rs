//! The barrier side of a box: its bound on the rise `B(f̂) − B(f)` from the
//! rows' bounds of `d` (docs/design.md §1.2), and whether a box may meet `R`.

use crate::engine::model::Region;
use crate::engine::model::system::Barrier;
use crate::engine::nn::mlp::EncloseWs;
use crate::engine::num::bound::Bound;
use crate::engine::num::interval::Interval;
use crate::engine::num::interval::mul_up;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::source_check::barrier_lower_near;

use super::Certifier;

/// The dimension from which boxes meeting `S` are shrunk to their part in
/// it: below, a box that meets the ellipsoid mostly lies in it.
const SHRINK_FROM_DIM: usize = 5;

/// The signed enclosure `D_r = s_r ± (δ_r − |s_r|)` of `d` on a box from the
/// computed `s = f − f̂` at its centre and the box's row bounds `δ ≥ |s| + …`
/// (the subtraction is rounded up twice: exact when `δ ≤ 2|s|`, else within
/// an ulp).
pub(super) fn signed_enclosure(s: &[f64], delta: &[f64]) -> Vec<Interval> {
    s.iter()
        .zip(delta)
        .map(|(s, d)| {
            let radius = (d - s.abs()).max(0.0).next_up().next_up();
            if radius.is_nan() {
                Interval::ENTIRE
            } else {
                Interval::new((s - radius).next_down(), (s + radius).next_up())
            }
        })
        .collect()
}

/// Whether a box whose lower bound of `B` is `lower` may meet `{B ≤ 0}`. A
/// NaN bound (B undefined somewhere) keeps the box: only a proof that
/// `B > 0` on all of it may drop it (`NaN <= 0.0` is false).
fn may_meet_sublevel(lower: f64) -> bool {
    lower.is_nan() || lower <= 0.0
}

impl Certifier<'_> {
    /// A bound on `B(f̂(x,k̂(x))) − B(f(x,k(x)))` over a box where
    /// `|d_i| ≤ delta[i]`: `L_B·max δ_i` (docs/design.md §1.2), and for invariance
    /// with `B = (x−c)ᵀP(x−c) − r` also the directional form
    /// `sup_{B(y)≤0} |∇B(y)·d| = 2·sqrt(r·dᵀPd) ≤ 2·sqrt(r·Σ|P_ij|δ_iδ_j)`
    /// (Cauchy–Schwarz in the `P` inner product; the first-crossing argument
    /// of §1.2 holds with it unchanged), whichever is smaller. The directional
    /// form wins where `d` is small in some coordinates, as when only the
    /// actuated rows of `f` change.
    pub fn barrier_bound(&self, delta: &[f64], next: &[Interval], d: &[Interval]) -> Bound {
        self.global_barrier_bound(delta)
            .min(self.gradient_bound(delta, next, d))
    }

    /// The mean-value form on the box's own next states: the segment from
    /// `f` to `f̂ = f − d` lies in `Y ± δ` for `Y` an enclosure of
    /// `f(x, k(x))` over the box, so `B(f̂) − B(f) = −∇B(ξ)·d ≤
    /// sup(−[∇B](Y ± δ)·D)` with `D ∋ d` the signed enclosure of `d` on the
    /// box. It needs no first-crossing argument (any condition form), bounds
    /// only the rise that matters (not its absolute value) and, on small
    /// boxes, tends to the actual `−∇B(f)·d` instead of a supremum over `S`:
    /// this is what lets refinement bring the reported bound near the truth.
    pub(super) fn gradient_bound(&self, delta: &[f64], next: &[Interval], d: &[Interval]) -> Bound {
        let widened: Vec<Interval> = next
            .iter()
            .zip(delta)
            .map(|(y, d)| Interval::new((y.lo() - d).next_down(), (y.hi() + d).next_up()))
            .collect();
        let mut grad = vec![Interval::ZERO; delta.len()];
        let ok = self.job.model().barrier.enclose_gradient(
            &widened,
            &mut grad,
            &mut EncloseWs::default(),
        );
        if ok.is_err() {
            return Bound::INFINITY;
        }
        let rise = grad
            .iter()
            .zip(d)
            .fold(Interval::ZERO, |s, (g, d)| s - *g * *d);
        Bound::new(rise.hi()).max(Bound::ZERO)
    }

    /// `L_B·max δ_i`, or the directional form; see [`Certifier::barrier_bound`].
    pub(super) fn global_barrier_bound(&self, delta: &[f64]) -> Bound {
        let inf = Bound::new(mul_up(
            self.l_b.value.get(),
            Bound::sup(delta.iter().copied()).get(),
        ));
        let Some((abs_p, r)) = &self.directional else {
            return inf;
        };
        if !inf.is_finite() {
            return inf;
        }
        let n = delta.len();
        let mut q = 0.0;
        for i in 0..n {
            for j in 0..n {
                q += abs_p[i * n + j] * delta[i] * delta[j];
            }
        }
        // Non-negative terms: two roundings per product and the sum's are
        // within a relative (n² + 2)·u; a relative (n² + 2)·EPSILON covers them.
        let q = mul_up(q, 1.0 + (n * n + 2) as f64 * f64::EPSILON);
        let directional = 2.0 * mul_up(*r, q).sqrt().next_up();
        inf.min(Bound::new(directional))
    }

    /// How [`Certifier::barrier_bound`] bounds a box, for the certificate.
    pub fn bound_form(&self) -> &'static str {
        if self.directional.is_some() {
            "per box min(L_B·max_i δ_i, 2·sqrt(r·Σ_ij |P_ij|·δ_i·δ_j), Σ_i |[∇B](Y ± δ)_i|·δ_i), δ_i the box's bound on |d_i|, Y an enclosure of f(x, k(x)) over the box"
        } else {
            "per box min(L_B·max_i δ_i, Σ_i |[∇B](Y ± δ)_i|·δ_i), δ_i the box's bound on |d_i|, Y an enclosure of f(x, k(x)) over the box"
        }
    }

    pub fn checks_next_states(&self) -> bool {
        self.check_next
    }

    pub fn next_states_method(&self) -> &'static str {
        if self.check_next {
            "per box: the interval enclosure of f̂(x, k̂(x)) lies inside X"
        } else {
            "implied: B(f̂) <= -eta + bound < 0, and the ellipsoid {B <= 0} lies inside X"
        }
    }

    /// Whether a box `c ± r` may meet the region `R`.
    pub(super) fn relevant(&self, c: &[f64], r: &[f64], grad: &mut Vec<f64>) -> bool {
        if self.job.model().condition.region == Region::StateSet {
            return true;
        }
        grad.resize(c.len(), 0.0);
        may_meet_sublevel(barrier_lower_near(
            &self.job.model().barrier,
            grad,
            c,
            r,
            self.consts.l_b_hull.value.get(),
            self.point.barrier,
        ))
    }

    /// The box over which `b` is bounded: `b` itself, or for `R = S` with a
    /// quadratic barrier a box that contains `b ∩ S` and may be much
    /// smaller (`Quadratic::clip_by_planes`); `None` where `b` provably
    /// misses `R`. Any box containing `b ∩ R` may stand for `b`: the rise
    /// only has to be bounded on `R`. Only in [`SHRINK_FROM_DIM`] or more
    /// dimensions, and only for boxes whose centre lies outside `S` (most
    /// of such a box is outside; on the quadrotor, cutting boxes with
    /// their centre inside too removed 0.2 % more boxes): a choice of
    /// effort, the box itself is always a sound choice.
    pub(super) fn region_box(&self, b: BoxN) -> Option<BoxN> {
        match &self.job.model().barrier {
            Barrier::Quadratic(q)
                if self.shrink
                    && self.job.n() >= SHRINK_FROM_DIM
                    && self.job.model().condition.region == Region::Sublevel
                    && q.value(&b.center()) > 0.0 =>
            {
                q.clip_by_planes(&b)
            }
            _ => Some(b),
        }
    }

    /// Whether the box `b` may meet `R` (the pass's test on sub-boxes).
    pub(super) fn box_relevant(&self, b: &BoxN, grad: &mut Vec<f64>) -> bool {
        let c = b.center();
        self.relevant(&c, &b.radius_about(&c), grad)
    }
}

#[cfg(test)]
mod tests {
    use super::may_meet_sublevel;

    #[test]
    fn an_undefined_lower_bound_keeps_a_cell_relevant() {
        assert!(may_meet_sublevel(f64::NAN));
        assert!(may_meet_sublevel(-1.0) && may_meet_sublevel(0.0));
        assert!(!may_meet_sublevel(1e-300));
    }
}
