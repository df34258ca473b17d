//! The members of a target family a mini-batch is trained on
//! (docs/design.md §9.2): one member per element (`"mean"`: a corner of Θ
//! with probability ½, else uniform), or several for every element, of
//! which each keeps the one it misses most (`"worst"`).

use rand::Rng;

use crate::engine::model::family::Family;
use crate::engine::model::spec::FamilyLoss;

/// Corners of Θ each element is evaluated at under the worst-case loss
/// (all of them up to this many), besides one uniform draw per element.
const WORST_CORNERS: usize = 8;

/// The member sets of a half batch of `size` elements: each `p × size`
/// (column `q` of θ for element `b` at `q·size + b`). For one plant a
/// single empty set, and `rng` is not touched, so that training draws what
/// it always drew.
pub fn sets(family: &Family, loss: FamilyLoss, size: usize, rng: &mut impl Rng) -> Vec<Vec<f32>> {
    let p = family.p();
    if p == 0 {
        return vec![Vec::new()];
    }
    let drawn = |rng: &mut _| {
        let mut set = vec![0.0f32; p * size];
        for b in 0..size {
            for (q, t) in family.draw_member(rng).into_iter().enumerate() {
                set[q * size + b] = t as f32;
            }
        }
        set
    };
    match loss {
        FamilyLoss::Mean => vec![drawn(rng)],
        FamilyLoss::Worst => {
            let mut sets: Vec<Vec<f32>> = family
                .corners(WORST_CORNERS, rng)
                .into_iter()
                .map(|corner| {
                    let mut set = vec![0.0f32; p * size];
                    for (q, t) in corner.into_iter().enumerate() {
                        set[q * size..(q + 1) * size].fill(t as f32);
                    }
                    set
                })
                .collect();
            sets.push(drawn(rng));
            sets
        }
    }
}

/// Per element, the member set with the largest miss `‖f̂ − target‖²` so
/// far, with its values and `∂f̂/∂v`.
#[derive(Debug, Default)]
pub struct Worst {
    fh: Vec<Vec<f32>>,
    ju: Vec<Vec<f32>>,
    miss: Vec<f32>,
}

impl Worst {
    /// Take set `k`'s values `fh` (`n` columns) and `ju` where they miss
    /// `targets` (`n × size`) more than the sets before (all of set 0).
    pub fn keep(
        &mut self,
        k: usize,
        (fh, ju): (&[Vec<f32>], &[Vec<f32>]),
        targets: &[f32],
        size: usize,
    ) {
        let n = fh.len();
        let miss = |b: usize| -> f32 {
            (0..n)
                .map(|i| (fh[i][b] - targets[i * size + b]).powi(2))
                .sum()
        };
        if k == 0 {
            self.fh = fh.iter().map(|c| c[..size].to_vec()).collect();
            self.ju = ju.iter().map(|c| c[..size].to_vec()).collect();
            self.miss = (0..size).map(miss).collect();
            return;
        }
        for b in 0..size {
            let m = miss(b);
            // A NaN miss is the worst: training should see it.
            if m > self.miss[b] || m.is_nan() {
                self.miss[b] = m;
                for (kept, c) in self.fh.iter_mut().zip(fh) {
                    kept[b] = c[b];
                }
                for (kept, c) in self.ju.iter_mut().zip(ju) {
                    kept[b] = c[b];
                }
            }
        }
    }

    /// Write the kept values back for the loss.
    pub fn restore(&self, fh: &mut [Vec<f32>], ju: &mut [Vec<f32>], size: usize) {
        for (out, kept) in fh.iter_mut().zip(&self.fh) {
            out[..size].copy_from_slice(&kept[..size]);
        }
        for (out, kept) in ju.iter_mut().zip(&self.ju) {
            out[..size].copy_from_slice(&kept[..size]);
        }
    }
}
