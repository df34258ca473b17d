//! A box shrunk to the part of it that can meet the ellipsoid `{B ≤ 0}` of a
//! quadratic barrier (docs/design.md §1.4, "bound only where `R` is").
//!
//! In six dimensions most of a box that meets the ellipsoid lies outside
//! it, and a bound taken over the whole box pays for all of it. What the
//! certificate needs is a bound over `box ∩ {B ≤ 0}`, and any box that
//! contains that set will do: [`Quadratic::extent_in_box`] cuts slabs off
//! each face that the box QP's sound lower bound proves to lie wholly in
//! `{B > 0}`, so the box it returns always contains `box ∩ {B ≤ 0}`.

use crate::engine::num::interval::{mul_up, sum_up};
use crate::engine::num::quadratic::Quadratic;
use crate::engine::num::sets::BoxN;

/// Halvings of a face's slab per coordinate and side: the cut is found to
/// 1/2⁵ of the box's width (a choice of effort; every cut is proven).
const CUT_STEPS: u32 = 5;

impl Quadratic {
    /// A sound upper bound of `B` over the box `center ± radius`:
    /// `B(c + δ) = B(c) + ∇B(c)ᵀδ + δᵀPδ ≤ B(c) + Σ|∇B(c)_j| r_j + Σ|P_ij| r_i r_j`,
    /// with a rounding slack relative to the magnitudes of the terms.
    pub fn upper_bound_on_box(&self, center: &[f64], radius: &[f64]) -> f64 {
        let n = self.dim();
        let (mut quad, mut lin, mut second, mut magnitude) = (0.0, 0.0, 0.0, self.r.abs());
        for i in 0..n {
            let yi = center[i] - self.c[i];
            let (mut py, mut abs_py) = (0.0, 0.0);
            for j in 0..n {
                let p = self.p[(i, j)];
                let y = center[j] - self.c[j];
                py += p * y;
                abs_py += (p * y).abs();
                second += p.abs() * radius[i] * radius[j];
            }
            quad += yi * py;
            lin += 2.0 * py.abs() * radius[i];
            magnitude += yi.abs() * abs_py + 2.0 * abs_py * radius[i];
        }
        // As in `lower_bound_near`: (n + 3) roundings a term, and the
        // non-negative second-order sum within a relative (n² + 2)·u.
        let second = mul_up(second, 1.0 + (n * n + 2) as f64 * f64::EPSILON);
        let slack = (n + 4) as f64 * f64::EPSILON * (magnitude + second);
        sum_up(&[quad, -self.r, lin, second, slack])
    }

    /// A box containing `b ∩ {B ≤ 0}`, or `None` when that set is proven
    /// empty. A box that lies wholly inside the ellipsoid comes back as it
    /// is. Otherwise, for each coordinate and side, the slab between the
    /// face and a cut is dropped where the sound lower bound of `B` over it
    /// ([`Quadratic::lower_bound_on_box`], the box QP's convexity bound) is
    /// positive; the cut is moved inward by bisection. Every slab tested is
    /// enclosed outward, so no point of the ellipsoid in `b` is ever cut.
    pub fn extent_in_box(&self, b: &BoxN) -> Option<BoxN> {
        let centre = b.center();
        if self.upper_bound_on_box(&centre, &b.radius_about(&centre)) <= 0.0 {
            return Some(b.clone());
        }
        let mut out = b.clone();
        let mut grad = vec![0.0; self.dim()];
        for j in 0..self.dim() {
            for upper in [true, false] {
                // The slab of `out` between the cut `t` and the face on this side.
                let mut misses = |t: f64, out: &BoxN| {
                    let mut slab = out.clone();
                    if upper {
                        slab.lo[j] = t;
                    } else {
                        slab.hi[j] = t;
                    }
                    let c = slab.center();
                    let r = slab.radius_about(&c);
                    self.lower_bound_on_box(&c, &r, &mut grad) > 0.0
                };
                let face = if upper { out.hi[j] } else { out.lo[j] };
                let far = if upper { out.lo[j] } else { out.hi[j] };
                if !misses(face, &out) {
                    continue;
                }
                if misses(far, &out) {
                    return None;
                }
                // `cut`: proven (its slab misses); `kept`: not proven.
                let (mut cut, mut kept) = (face, far);
                for _ in 0..CUT_STEPS {
                    let mid = 0.5 * cut + 0.5 * kept;
                    if misses(mid, &out) {
                        cut = mid;
                    } else {
                        kept = mid;
                    }
                }
                if upper {
                    out.hi[j] = cut;
                } else {
                    out.lo[j] = cut;
                }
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
            match q.extent_in_box(&b) {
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
        let t = q.extent_in_box(&b).unwrap();
        assert!(t.hi[0] >= 1.0 && t.hi[0] < 1.05, "{t:?}");
        assert_eq!((t.lo[0], t.lo[1], t.hi[1]), (0.5, -0.25, 0.25));
        let inside = BoxN::new(vec![-0.5, -0.5], vec![0.5, 0.5]);
        assert_eq!(q.extent_in_box(&inside), Some(inside));
        assert_eq!(
            q.extent_in_box(&BoxN::new(vec![1.1, 1.1], vec![2.0, 2.0])),
            None
        );
    }

    #[test]
    fn the_upper_bound_is_above_every_value_on_the_box() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for case in 0..200 {
            let q = ellipsoid(2 + case % 5, &mut rng);
            let b = box_near_boundary(&q, &mut rng);
            let c = b.center();
            let upper = q.upper_bound_on_box(&c, &b.radius_about(&c));
            for k in 0..1usize << b.dim() {
                assert!(q.value(&b.vertex(k)) <= upper);
            }
        }
    }
}
