//! Boxes, unions of boxes, and "the state set minus the interior of a box".

use serde::{Deserialize, Serialize};

use crate::engine::num::interval::Interval;

/// An axis-aligned box `[lo, hi]` in `R^n`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxN {
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
}

impl BoxN {
    pub fn new(lo: Vec<f64>, hi: Vec<f64>) -> BoxN {
        debug_assert_eq!(lo.len(), hi.len());
        BoxN { lo, hi }
    }

    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    pub fn center(&self) -> Vec<f64> {
        self.lo
            .iter()
            .zip(&self.hi)
            .map(|(a, b)| 0.5 * a + 0.5 * b)
            .collect()
    }

    /// Half-widths about `c` (the box's rounded [`Self::center`]) that cover
    /// the box: `max(hi − c, c − lo)` rounded up. A slack relative to the
    /// width does not do: the centre of a box a few ulps wide is off by an
    /// ulp of its coordinates, more than the width's own share.
    pub fn radius_about(&self, c: &[f64]) -> Vec<f64> {
        (0..self.dim())
            .map(|j| (self.hi[j] - c[j]).max(c[j] - self.lo[j]).next_up())
            .collect()
    }

    pub fn widths(&self) -> Vec<f64> {
        self.lo.iter().zip(&self.hi).map(|(a, b)| b - a).collect()
    }

    pub fn contains(&self, x: &[f64]) -> bool {
        x.iter()
            .zip(self.lo.iter().zip(&self.hi))
            .all(|(v, (a, b))| *a <= *v && *v <= *b)
    }

    pub fn contains_box(&self, other: &BoxN) -> bool {
        (0..self.dim()).all(|j| self.lo[j] <= other.lo[j] && other.hi[j] <= self.hi[j])
    }

    pub fn intervals(&self) -> Vec<Interval> {
        self.lo
            .iter()
            .zip(&self.hi)
            .map(|(a, b)| Interval::new(*a, *b))
            .collect()
    }

    pub fn from_intervals(iv: &[Interval]) -> BoxN {
        BoxN::new(
            iv.iter().map(|i| i.lo()).collect(),
            iv.iter().map(|i| i.hi()).collect(),
        )
    }

    /// The box's `2^n` vertices, as the bits of `k` choose lower or upper ends.
    pub fn vertex(&self, k: usize) -> Vec<f64> {
        (0..self.dim())
            .map(|j| {
                if k >> j & 1 == 1 {
                    self.hi[j]
                } else {
                    self.lo[j]
                }
            })
            .collect()
    }

    /// Cartesian product `self × other`.
    pub fn product(&self, other: &BoxN) -> BoxN {
        BoxN::new(
            self.lo.iter().chain(&other.lo).copied().collect(),
            self.hi.iter().chain(&other.hi).copied().collect(),
        )
    }

    /// Split in two along the widest coordinate.
    pub fn bisect(&self) -> (BoxN, BoxN) {
        let j = (0..self.dim())
            .max_by(|&a, &b| (self.hi[a] - self.lo[a]).total_cmp(&(self.hi[b] - self.lo[b])))
            .unwrap_or(0);
        let m = 0.5 * self.lo[j] + 0.5 * self.hi[j];
        let mut left = self.clone();
        let mut right = self.clone();
        left.hi[j] = m;
        right.lo[j] = m;
        (left, right)
    }
}

/// The unsafe set of a job.
#[derive(Debug, Clone, PartialEq)]
pub enum UnsafeSet {
    Boxes(Vec<BoxN>),
    /// `X` minus the interior of the box; the box's boundary is unsafe.
    Outside(BoxN),
}

impl UnsafeSet {
    /// Closed boxes whose union is exactly the unsafe set within `state`:
    /// for `Outside`, the `2n` slabs `{x ∈ X : x_j ≤ lo_j}` and `{x ∈ X : x_j ≥ hi_j}`
    /// (empty slabs omitted).
    pub fn pieces(&self, state: &BoxN) -> Vec<BoxN> {
        match self {
            UnsafeSet::Boxes(b) => b.clone(),
            UnsafeSet::Outside(inner) => {
                let mut out = Vec::new();
                for j in 0..state.dim() {
                    if inner.lo[j] >= state.lo[j] {
                        let mut s = state.clone();
                        s.hi[j] = inner.lo[j];
                        out.push(s);
                    }
                    if inner.hi[j] <= state.hi[j] {
                        let mut s = state.clone();
                        s.lo[j] = inner.hi[j];
                        out.push(s);
                    }
                }
                out
            }
        }
    }

    pub fn contains(&self, x: &[f64]) -> bool {
        match self {
            UnsafeSet::Boxes(b) => b.iter().any(|b| b.contains(x)),
            UnsafeSet::Outside(inner) => x
                .iter()
                .zip(inner.lo.iter().zip(&inner.hi))
                .any(|(v, (a, b))| *v <= *a || *v >= *b),
        }
    }
}

/// A box as the job document and the weights file write it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoxSpec {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_radius_about_the_rounded_centre_covers_a_box_a_few_ulps_wide() {
        let lo = 1.0f64;
        let hi = lo + 3.0 * f64::EPSILON;
        let b = BoxN::new(vec![lo, -1e6], vec![hi, 1e6]);
        let c = b.center();
        let r = b.radius_about(&c);
        for j in 0..2 {
            // Differences of nearby floats are exact (Sterbenz).
            assert!(
                c[j] - b.lo[j] <= r[j] && b.hi[j] - c[j] <= r[j],
                "coordinate {j}"
            );
        }
        // What a slack relative to the width gives misses the box here.
        let relative = 0.5 * (hi - lo) * (1.0 + 1e-12);
        assert!(c[0] - lo > relative || hi - c[0] > relative);
    }

    #[test]
    fn outside_pieces_cover_the_complement_of_the_interior() {
        let x = BoxN::new(vec![-3.0, -3.0], vec![3.0, 3.0]);
        let u = UnsafeSet::Outside(BoxN::new(vec![-2.0, -2.0], vec![2.0, 2.0]));
        let pieces = u.pieces(&x);
        assert_eq!(pieces.len(), 4);
        for p in [[2.5, 0.0], [0.0, -2.0], [-3.0, 3.0], [2.0, 2.0]] {
            assert!(u.contains(&p));
            assert!(pieces.iter().any(|b| b.contains(&p)), "{p:?}");
        }
        for p in [[0.0, 0.0], [1.99, -1.99]] {
            assert!(!u.contains(&p));
            assert!(!pieces.iter().any(|b| b.contains(&p)), "{p:?}");
        }
    }
}
