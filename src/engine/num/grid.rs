//! The ε grid over the state set (docs/design.md §1.3), never materialised: a cell is
//! an index, turned into its centre or box on demand, and work is spread over
//! chunks of indices with rayon.

use rayon::prelude::*;

use crate::engine::num::sets::BoxN;

#[derive(Debug, Clone)]
pub struct Grid {
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
    /// Side of a cell per dimension (`≤ ε`).
    pub h: Vec<f64>,
    pub counts: Vec<u64>,
    total: u64,
}

/// Cells per rayon task: large enough to amortise scheduling, small enough
/// to balance two cores.
pub const CHUNK: u64 = 4096;

impl Grid {
    pub fn new(state: &BoxN, eps: f64) -> Grid {
        let counts: Vec<u64> = state
            .widths()
            .iter()
            .map(|w| ((w / eps).ceil() as u64).max(1))
            .collect();
        let h = state
            .widths()
            .iter()
            .zip(&counts)
            .map(|(w, c)| w / *c as f64)
            .collect();
        let total = counts.iter().product();
        Grid {
            lo: state.lo.clone(),
            hi: state.hi.clone(),
            h,
            counts,
            total,
        }
    }

    pub fn dim(&self) -> usize {
        self.counts.len()
    }

    pub fn total(&self) -> u64 {
        self.total
    }

    /// Half-widths around the computed cell centres: a centre
    /// `lo + (i + ½)·h` is rounded twice, by up to an ulp of the coordinates'
    /// magnitude, which for a small `h` is far more than a relative slack on
    /// `h` would cover; `n·h` may also fall short of the width by a few ulps.
    /// So the slack is relative to `|lo| + |hi|` as well.
    pub fn radius(&self) -> Vec<f64> {
        (0..self.dim())
            .map(|j| {
                let magnitude = self.lo[j].abs() + self.hi[j].abs() + self.h[j];
                (0.5 * self.h[j] * (1.0 + 1e-12) + 4.0 * f64::EPSILON * magnitude).next_up()
            })
            .collect()
    }

    /// Multi-index of a cell, first coordinate fastest.
    pub fn index(&self, mut k: u64, out: &mut [u64]) {
        for (j, c) in self.counts.iter().enumerate() {
            out[j] = k % c;
            k /= c;
        }
    }

    pub fn linear(&self, idx: &[u64]) -> u64 {
        let mut k = 0;
        for j in (0..self.dim()).rev() {
            k = k * self.counts[j] + idx[j];
        }
        k
    }

    pub fn center_of(&self, idx: &[u64], out: &mut [f64]) {
        for j in 0..self.dim() {
            out[j] = self.lo[j] + (idx[j] as f64 + 0.5) * self.h[j];
        }
    }

    /// The centre of cell `k`: `center_of(index(k))` without the index
    /// buffer (this runs once per cell in every pass over the grid).
    pub fn center(&self, mut k: u64, out: &mut [f64]) {
        for (j, c) in self.counts.iter().enumerate() {
            out[j] = self.lo[j] + ((k % c) as f64 + 0.5) * self.h[j];
            k /= c;
        }
    }

    /// Call `f(cell, centre)` for each cell of `range` in order. The index
    /// is advanced like an odometer: a 64-bit division per dimension and
    /// cell (as in [`Grid::center`]) was most of the cost of a pass that
    /// only tests each cell for relevance.
    pub fn for_each_center(&self, range: std::ops::Range<u64>, mut f: impl FnMut(u64, &[f64])) {
        if range.is_empty() {
            return;
        }
        let n = self.dim();
        let mut idx = vec![0; n];
        self.index(range.start, &mut idx);
        let mut c = vec![0.0; n];
        self.center_of(&idx, &mut c);
        for cell in range {
            f(cell, &c);
            for j in 0..n {
                idx[j] += 1;
                if idx[j] < self.counts[j] {
                    c[j] = self.lo[j] + (idx[j] as f64 + 0.5) * self.h[j];
                    break;
                }
                idx[j] = 0;
                c[j] = self.lo[j] + 0.5 * self.h[j];
            }
        }
    }

    /// The closed box of cells `idx_lo ..= idx_hi` (per dimension).
    pub fn block(&self, idx_lo: &[u64], idx_hi: &[u64]) -> BoxN {
        let n = self.dim();
        let lo = (0..n)
            .map(|j| self.lo[j] + idx_lo[j] as f64 * self.h[j])
            .collect();
        let hi = (0..n)
            .map(|j| {
                if idx_hi[j] + 1 == self.counts[j] {
                    self.hi[j]
                } else {
                    self.lo[j] + (idx_hi[j] + 1) as f64 * self.h[j]
                }
            })
            .collect();
        BoxN::new(lo, hi)
    }

    pub fn cell(&self, k: u64) -> BoxN {
        let mut idx = vec![0; self.dim()];
        self.index(k, &mut idx);
        self.block(&idx, &idx)
    }

    /// Apply `f` to consecutive index ranges in parallel and collect the results.
    pub fn par_chunks<R: Send>(&self, f: impl Fn(std::ops::Range<u64>) -> R + Sync) -> Vec<R> {
        let chunks = self.total.div_ceil(CHUNK);
        (0..chunks)
            .into_par_iter()
            .map(|c| f(c * CHUNK..((c + 1) * CHUNK).min(self.total)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_radius_covers_every_cell_around_its_rounded_centre() {
        // h = 1e-4 at |x| ≈ 1e3: rounding the centre moves it by up to an ulp
        // of 1e3 (1.1e-13), more than a relative 1e-12 of h/2 (5e-17).
        let g = Grid::new(&BoxN::new(vec![1000.0], vec![1000.5]), 1e-4);
        let r = g.radius()[0];
        let mut c = [0.0];
        for k in (0..g.total()).step_by(97) {
            g.center(k, &mut c);
            let cell = g.cell(k);
            assert!(c[0] - r <= cell.lo[0] && cell.hi[0] <= c[0] + r, "cell {k}");
        }
    }

    #[test]
    fn centres_in_order_match_centres_by_index() {
        let g = Grid::new(&BoxN::new(vec![-1.0, 0.0, 2.0], vec![1.0, 0.5, 3.0]), 0.3);
        let mut expected = vec![0.0; 3];
        let mut seen = 0;
        g.for_each_center(5..g.total(), |cell, c| {
            g.center(cell, &mut expected);
            assert_eq!(c, expected.as_slice(), "cell {cell}");
            seen += 1;
        });
        assert_eq!(seen, g.total() - 5);
    }

    #[test]
    fn cells_cover_the_box_and_centres_are_within_half_a_step() {
        let g = Grid::new(&BoxN::new(vec![-1.0, 0.0], vec![1.0, 0.5]), 0.3);
        assert_eq!(g.counts, vec![7, 2]);
        assert_eq!(g.total(), 14);
        assert!(g.h.iter().all(|h| *h <= 0.3));
        let mut c = [0.0; 2];
        for k in 0..g.total() {
            g.center(k, &mut c);
            let cell = g.cell(k);
            assert!(cell.contains(&c));
            let mut idx = [0; 2];
            g.index(k, &mut idx);
            assert_eq!(g.linear(&idx), k);
        }
        assert_eq!(g.cell(13).hi, vec![1.0, 0.5]);
        let sizes: u64 = g.par_chunks(|r| r.end - r.start).iter().sum();
        assert_eq!(sizes, 14);
    }
}
