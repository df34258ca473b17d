//! A box shrunk to the part of it that can meet the ellipsoid `{B ≤ 0}` of a
//! quadratic barrier (docs/design.md §1.4, "bound only where `R` is").
//!
//! In six dimensions most of a box that meets the ellipsoid lies outside
//! it, and a bound taken over the whole box pays for all of it. What the
//! certificate needs is a bound over `box ∩ {B ≤ 0}`, and any box that
//! contains that set will do: [`Quadratic::clip_by_planes`] cuts the box to
//! the ellipsoid's bounding box and to slabs between its supporting planes,
//! each holding the whole ellipsoid, so the box it returns always contains
//! `box ∩ {B ≤ 0}`. A cut by box QPs per face (a sound lower bound of `B`
//! on slabs of the box) was tried first: on the quadrotor it removed 4 %
//! more boxes than the planes but took about twice as long.

use crate::engine::num::interval::Interval;
use crate::engine::num::quadratic::Quadratic;
use crate::engine::num::sets::BoxN;

/// Rounds of supporting-plane cuts, each at the centre of the box the
/// last one left (a choice of effort: a round costs O(n²)).
const PLANE_ROUNDS: usize = 3;

/// Shrinks `b` to a box containing `b ∩ {lo ≤ a·x ≤ hi}` (one sweep of
/// bound propagation, in outward-rounded intervals); `false` when that set
/// is proven empty.
fn clip_to_slab(b: &mut BoxN, a: &[f64], lo: f64, hi: f64) -> bool {
    let n = b.dim();
    for j in 0..n {
        if a[j] == 0.0 {
            continue;
        }
        let rest = (0..n).filter(|&i| i != j).fold(Interval::ZERO, |s, i| {
            s + Interval::new(b.lo[i], b.hi[i]) * a[i]
        });
        // a_j·x_j = a·x − Σ_{i≠j} a_i·x_i ∈ [lo, hi] − rest.
        let x = (Interval::new(lo, hi) - rest) / Interval::point(a[j]);
        let (l, h) = (b.lo[j].max(x.lo()), b.hi[j].min(x.hi()));
        if l > h {
            return false;
        }
        (b.lo[j], b.hi[j]) = (l, h);
    }
    true
}

impl Quadratic {
    /// A box containing `b ∩ {B ≤ 0}` from cuts that cost O(n²) each, or
    /// `None` when that set is proven empty: the ellipsoid's bounding box,
    /// then the slab `{lo ≤ a·x ≤ hi}` that holds the whole ellipsoid for
    /// `a = P(m − c)`, the normal of its supporting plane facing the box's
    /// centre `m` (`lo`, `hi`: [`Quadratic::linear_range_on_sublevel`],
    /// rounded outward), propagated onto each coordinate. The direction
    /// only decides how much is cut, never whether the cut is sound.
    pub fn clip_by_planes(&self, b: &BoxN) -> Option<BoxN> {
        let n = self.dim();
        let mut out = b.clone();
        let hull = self.sublevel_hull();
        for j in 0..n {
            let (l, h) = (out.lo[j].max(hull.lo[j]), out.hi[j].min(hull.hi[j]));
            if l > h {
                return None;
            }
            (out.lo[j], out.hi[j]) = (l, h);
        }
        for _ in 0..PLANE_ROUNDS {
            let m = out.center();
            let a: Vec<f64> = (0..n)
                .map(|i| (0..n).map(|k| self.p[(i, k)] * (m[k] - self.c[k])).sum())
                .collect();
            if a.iter().all(|v| *v == 0.0) {
                break;
            }
            let (lo, hi) = self.linear_range_on_sublevel(&a, 0.0);
            let before = out.clone();
            if !clip_to_slab(&mut out, &a, lo, hi) {
                return None;
            }
            if out == before {
                break;
            }
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use crate::engine::num::quadratic::Quadratic;
    use crate::engine::num::sets::BoxN;

    /// A random ellipsoid in `n` dimensions, condition up to ~10⁴.
    fn ellipsoid(n: usize, rng: &mut ChaCha8Rng) -> Quadratic {
        let a = DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
        let scales = DMatrix::from_diagonal(&DVector::from_fn(n, |_, _| {
            10f64.powf(rng.random_range(-2.0..2.0))
        }));
        let p = &a * a.transpose() * 0.1 + &scales;
        let c = DVector::from_fn(n, |_, _| rng.random_range(-0.2..0.2));
        Quadratic::new(p, 1.0, c).expect("positive definite")
    }

    /// A box near the ellipsoid's boundary: around a point of `∂S` scaled
    /// by 0.8..1.3, half-widths up to the ellipsoid's own.
    fn box_near_boundary(q: &Quadratic, rng: &mut ChaCha8Rng) -> BoxN {
        let n = q.dim();
        let half = q.sublevel_half_widths();
        let dir: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let y = DVector::from_vec(dir);
        let scale = (1.0 / (y.transpose() * &q.p * &y)[(0, 0)]).sqrt() * rng.random_range(0.8..1.3);
        let centre: Vec<f64> = (0..n).map(|j| q.c[j] + scale * y[j]).collect();
        let r: Vec<f64> = (0..n)
            .map(|j| half[j] * rng.random_range(0.01..0.6))
            .collect();
        BoxN::new(
            (0..n).map(|j| centre[j] - r[j]).collect(),
            (0..n).map(|j| centre[j] + r[j]).collect(),
        )
    }

    /// Points of `b ∩ {B ≤ 0}`: random ones, and points pushed onto `∂S`
    /// from inside along random rays (the cut's hardest case).
    fn points_inside(q: &Quadratic, b: &BoxN, rng: &mut ChaCha8Rng, count: usize) -> Vec<Vec<f64>> {
        let n = q.dim();
        let mut out = Vec::new();
        for _ in 0..200 * count {
            if out.len() >= count {
                break;
            }
            let x: Vec<f64> = (0..n)
                .map(|j| rng.random_range(b.lo[j]..=b.hi[j]))
                .collect();
            if q.value(&x) > 0.0 {
                continue;
            }
            // Walk towards the box's faces while staying in S and in b.
            let dir: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let (mut lo, mut hi) = (0.0, 1e3);
            for _ in 0..60 {
                let t = 0.5 * (lo + hi);
                let y: Vec<f64> = (0..n).map(|j| x[j] + t * dir[j]).collect();
                if b.contains(&y) && q.value(&y) <= 0.0 {
                    lo = t;
                } else {
                    hi = t;
                }
            }
            out.push(x.clone());
            out.push((0..n).map(|j| x[j] + lo * dir[j]).collect());
        }
        out
    }

    #[test]
    fn the_shrunk_box_holds_every_point_of_the_box_in_the_ellipsoid() {
        let mut rng = ChaCha8Rng::seed_from_u64(27);
        let (mut shrunk, mut empty, mut points) = (0, 0, 0);
        for case in 0..300 {
            let n = 2 + case % 5;
            let q = ellipsoid(n, &mut rng);
            let b = box_near_boundary(&q, &mut rng);
            let inside = points_inside(&q, &b, &mut rng, 40);
            {
                match q.clip_by_planes(&b) {
                    None => {
                        empty += 1;
                        assert!(inside.is_empty(), "a box with points of S was dropped");
                    }
                    Some(t) => {
                        assert!(b.contains_box(&t));
                        shrunk += usize::from(t != b);
                        for x in &inside {
                            assert!(t.contains(x), "{x:?} of S in {b:?} is outside {t:?}");
                        }
                        points += inside.len();
                    }
                }
            }
        }
        // The test means something only if boxes were shrunk and points checked.
        assert!(
            shrunk > 100 && empty > 0 && points > 10_000,
            "{shrunk} {empty} {points}"
        );
    }

    #[test]
    fn a_box_across_the_boundary_shrinks_to_the_ellipsoid() {
        // The unit disc and the box [0.5, 2] × [−0.25, 0.25]: its part in
        // the disc reaches x1 ≤ 1 only.
        let q = Quadratic::new(DMatrix::identity(2, 2), 1.0, DVector::zeros(2)).unwrap();
        let b = BoxN::new(vec![0.5, -0.25], vec![2.0, 0.25]);
        let t = q.clip_by_planes(&b).unwrap();
        assert!(t.hi[0] >= 1.0 && t.hi[0] < 1.05, "{t:?}");
        assert_eq!((t.lo[0], t.lo[1], t.hi[1]), (0.5, -0.25, 0.25));
        let inside = BoxN::new(vec![-0.5, -0.5], vec![0.5, 0.5]);
        assert_eq!(q.clip_by_planes(&inside), Some(inside));
        assert_eq!(
            q.clip_by_planes(&BoxN::new(vec![1.1, 1.1], vec![2.0, 2.0])),
            None
        );
    }
}
