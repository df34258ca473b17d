//! What is computed at cell centres and from global constants: `E`, the
//! relevant cells (counted and sampled), and the `paper` / `mismatch` bounds.

use std::sync::atomic::{AtomicBool, Ordering};

use crate::engine::model::spec::MethodSpec;
use crate::engine::nn::mlp::Mlp;
use crate::engine::num::bound::Bound;
use crate::engine::num::interval::{mul_up, sum_up};

use super::Certifier;
use super::evaluation::Scratch;

/// The result of the pass over relevant cell centres.
#[derive(Debug, Clone, Default)]
pub struct CentrePass {
    pub e: f64,
    pub relevant: u64,
    pub worst_cell: Option<u64>,
}

/// The two bounds from `E` and the global constants (docs/design.md §1.4).
#[derive(Debug, Clone, Copy)]
pub struct GlobalBounds {
    pub paper: Bound,
    pub mismatch: Bound,
    /// The network's Lipschitz constant (product of induced ∞-norms) they use.
    pub l_khat: f64,
}

impl GlobalBounds {
    /// The bound a global method reports (`mismatch` for `local`, whose
    /// own bound comes from the local pass).
    pub fn of(&self, method: MethodSpec) -> Bound {
        if method == MethodSpec::Paper {
            self.paper
        } else {
            self.mismatch
        }
    }
}

impl Certifier<'_> {
    /// `E`: the largest `‖d‖` over relevant ε-cell centres, and their count.
    pub fn centre_pass(&self, khat: &Mlp, cancel: &AtomicBool) -> CentrePass {
        let n = self.job.n();
        let parts = self.grid.par_chunks(|range| {
            let mut s = Scratch::new();
            let mut cells = Vec::new();
            let mut res = CentrePass::default();
            if cancel.load(Ordering::Relaxed) {
                return res;
            }
            s.centres.clear();
            let mut g = std::mem::take(&mut s.grad);
            // A simulated target's centres are computed as the local pass
            // computes a cell's (the midpoint of its box), so that the
            // simulator's answers serve both (verify::target's reuse).
            let simulated = self.target.known().is_none();
            self.grid.for_each_center(range, |cell, c| {
                if self.relevant(c, &self.radius, &mut g) {
                    cells.push(cell);
                    if simulated {
                        let b = self.grid.cell(cell);
                        s.centres
                            .extend((0..n).map(|j| 0.5 * b.lo[j] + 0.5 * b.hi[j]));
                    } else {
                        s.centres.extend_from_slice(c);
                    }
                }
            });
            s.grad = g;
            let batch = cells.len();
            if batch == 0 {
                return res;
            }
            // centres were pushed point by point; transpose to n × batch.
            let mut xs = vec![0.0; n * batch];
            for b in 0..batch {
                for j in 0..n {
                    xs[j * batch + b] = s.centres[b * n + j];
                }
            }
            let mut d = vec![0.0; batch];
            self.mismatch_norm_at(khat, &xs, batch, &mut s, &mut d);
            res.relevant = batch as u64;
            for (b, v) in d.iter().enumerate() {
                if *v > res.e {
                    res.e = *v;
                    res.worst_cell = Some(cells[b]);
                }
            }
            res
        });
        parts.into_iter().fold(CentrePass::default(), |mut a, p| {
            a.relevant += p.relevant;
            if p.e > a.e {
                a.e = p.e;
                a.worst_cell = p.worst_cell;
            }
            a
        })
    }

    /// `E` over a list of cells.
    pub fn e_on_cells(&self, khat: &Mlp, cells: &[u64]) -> f64 {
        let n = self.job.n();
        let mut s = Scratch::new();
        let batch = cells.len();
        let mut xs = vec![0.0; n * batch];
        let mut c = vec![0.0; n];
        for (b, cell) in cells.iter().enumerate() {
            self.grid.center(*cell, &mut c);
            for j in 0..n {
                xs[j * batch + b] = c[j];
            }
        }
        let mut d = vec![0.0; batch];
        self.mismatch_norm_at(khat, &xs, batch, &mut s, &mut d);
        Bound::sup(d.iter().copied()).get()
    }

    /// The number of ε cells that may meet the region `R`.
    /// `None` when cancelled: the flag is polled per chunk of cells, so a
    /// count over 10⁸ cells stops within a chunk's time.
    pub fn count_relevant(&self, cancel: &AtomicBool) -> Option<u64> {
        let counts = self.grid.par_chunks(|range| {
            if cancel.load(Ordering::Relaxed) {
                return 0;
            }
            let mut grad = Vec::new();
            let mut count = 0;
            self.grid.for_each_center(range, |_, c| {
                count += u64::from(self.relevant(c, &self.radius, &mut grad));
            });
            count
        });
        (!cancel.load(Ordering::Relaxed)).then(|| counts.into_iter().sum())
    }

    /// Random relevant cells, drawn by rejection from the whole grid.
    pub fn sample_cells(&self, count: usize, rng: &mut impl rand::Rng) -> Vec<u64> {
        let n = self.job.n();
        let mut out = Vec::with_capacity(count);
        let mut c = vec![0.0; n];
        let mut grad = Vec::new();
        let mut idx = vec![0u64; n];
        let mut tries = 0usize;
        while out.len() < count && tries < count * 10_000 {
            tries += 1;
            for j in 0..n {
                idx[j] = rng.random_range(self.sample_lo[j]..=self.sample_hi[j]);
            }
            let cell = self.grid.linear(&idx);
            self.grid.center_of(&idx, &mut c);
            if self.relevant(&c, &self.radius, &mut grad) {
                out.push(cell);
            }
        }
        out
    }

    /// The `paper` and `mismatch` bounds from `E` and the global constants.
    pub fn global_bounds(&self, khat: &Mlp, e: f64) -> GlobalBounds {
        let k = self.consts;
        // Cells reach a little past h/2 around their rounded centres.
        let half = Bound::sup(self.radius.iter().copied()).get();
        let l_kh = khat.lipschitz_inf();
        let l_b = self.l_b.value.get();
        let dagger = sum_up(&[
            k.l_x.value.get(),
            mul_up(k.l_u.value.get(), k.l_k.value.get()),
            k.l_xh.value.get(),
            mul_up(k.l_uh.value.get(), l_kh),
        ]);
        let paper = mul_up(l_b, sum_up(&[mul_up(dagger, half), e]));
        let slope = sum_up(&[
            k.l_dx.value.get(),
            mul_up(k.l_u.value.get(), k.l_k.value.get()),
            mul_up(k.l_uh.value.get(), l_kh),
        ]);
        let mismatch = mul_up(l_b, sum_up(&[mul_up(slope, half), e]));
        GlobalBounds {
            paper: Bound::new(paper),
            mismatch: Bound::new(mismatch),
            l_khat: l_kh,
        }
    }
}
