//! The members of a target family a mini-batch is trained on
//! (docs/design.md §9.2): every element under the corners of Θ (all, or
//! eight drawn) and one uniform draw, aimed inward by the members' spread,
//! with the mean of their misses as its loss (`"mean"`) or the largest
//! (`"worst"`).

use rand::Rng;

use crate::engine::model::family::Family;
use crate::engine::num::quadratic::Quadratic;

/// Corners of Θ each element is evaluated at (all of them up to this
/// many), besides one uniform draw per element.
const CORNERS: usize = 8;

/// The member sets of a half batch of `size` elements: each `p × size`
/// (column `q` of θ for element `b` at `q·size + b`): the corners of Θ (all
/// of them up to [`CORNERS`], else that many drawn), each the same for
/// every element, and one uniform draw per element. For one plant a single
/// empty set, and `rng` is not touched, so that training draws what it
/// always drew.
pub fn sets(family: &Family, size: usize, rng: &mut impl Rng) -> Vec<Vec<f32>> {
    let p = family.p();
    if p == 0 {
        return vec![Vec::new()];
    }
    let mut sets: Vec<Vec<f32>> = family
        .corners(CORNERS, rng)
        .into_iter()
        .map(|corner| {
            let mut set = vec![0.0f32; p * size];
            for (q, t) in corner.into_iter().enumerate() {
                set[q * size..(q + 1) * size].fill(t as f32);
            }
            set
        })
        .collect();
    let mut drawn = vec![0.0f32; p * size];
    for b in 0..size {
        for (q, t) in family.draw_member(rng).into_iter().enumerate() {
            drawn[q * size + b] = t as f32;
        }
    }
    sets.push(drawn);
    sets
}

/// Each member set's values `f̂` (`n` columns) and `∂f̂/∂v` (`n·m̂`
/// columns) for one half batch, and the loss over them.
#[derive(Debug, Default)]
pub struct Members {
    fh: Vec<Vec<Vec<f32>>>,
    ju: Vec<Vec<Vec<f32>>>,
}

impl Members {
    /// Keep set `k`'s values.
    pub fn store(&mut self, k: usize, (fh, ju): (&[Vec<f32>], &[Vec<f32>]), size: usize) {
        if self.fh.len() <= k {
            self.fh.resize_with(k + 1, Vec::new);
            self.ju.resize_with(k + 1, Vec::new);
        }
        let copy = |to: &mut Vec<Vec<f32>>, from: &[Vec<f32>]| {
            to.resize_with(from.len(), Vec::new);
            for (t, f) in to.iter_mut().zip(from) {
                t.clear();
                t.extend_from_slice(&f[..size]);
            }
        };
        copy(&mut self.fh[k], fh);
        copy(&mut self.ju[k], ju);
    }

    /// Move each element's aim (`targets`, `n × size`) inward
    /// (docs/design.md §9.2): by row `r`, the half-spread `h_r` of the
    /// `sets` members' values plus `W`'s radius, against the sign of
    /// `∂B/∂y_r` at the aim, at most to where `B` along that row is least
    /// (`|∂_r B|/(2P_rr)` for a quadratic `B`). Aimed at the centre, half of
    /// the members would raise `B` by about `|∂_r B|·h_r`; aimed there,
    /// every member's next state lies on the side where `B` falls. Only for
    /// a quadratic barrier (elsewhere the aim stays).
    pub fn aim_inward(
        &self,
        sets: usize,
        targets: &mut [f32],
        (quadratic, w_radius): (Option<&Quadratic>, &[f64]),
        size: usize,
    ) {
        let Some(q) = quadratic else { return };
        let n = q.dim();
        let mut y = vec![0.0; n];
        for b in 0..size {
            for (i, v) in y.iter_mut().enumerate() {
                *v = f64::from(targets[i * size + b]) - q.c[i];
            }
            for r in 0..n {
                let grad: f64 = (0..n).map(|j| (q.p[(r, j)] + q.p[(j, r)]) * y[j]).sum();
                let (lo, hi) = (0..sets).fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), k| {
                    let v = self.fh[k][r][b];
                    (lo.min(v), hi.max(v))
                });
                let half = 0.5 * f64::from(hi - lo) + w_radius.get(r).copied().unwrap_or(0.0);
                let reach = grad.abs() / (2.0 * q.p[(r, r)]).max(f64::MIN_POSITIVE);
                let shift = half.min(reach);
                if shift.is_finite() {
                    targets[r * size + b] -= (grad.signum() * shift) as f32;
                }
            }
        }
    }

    /// The loss of the first `sets` sets against `targets` and its gradient
    /// in `v` into `dv` (`m̂ × size`, scaled by `scale`): the mean over the
    /// sets, or each element's worst set.
    pub fn loss(
        &self,
        (sets, worst): (usize, bool),
        targets: &[f32],
        dv: &mut [f32],
        (scale, size): (f32, usize),
    ) -> f64 {
        let n = self.fh.first().map_or(0, Vec::len);
        let mh = self.ju.first().map_or(0, |j| j.len() / n.max(1));
        let miss = |k: usize, b: usize| -> f32 {
            (0..n)
                .map(|i| (self.fh[k][i][b] - targets[i * size + b]).powi(2))
                .sum()
        };
        let mut loss = 0.0f64;
        dv.fill(0.0);
        for b in 0..size {
            let (chosen, weight): (Vec<usize>, f32) = if worst {
                // A NaN miss is the worst: training should see it.
                let k = (0..sets)
                    .max_by(|x, y| miss(*x, b).total_cmp(&miss(*y, b)))
                    .unwrap_or(0);
                (vec![k], 1.0)
            } else {
                ((0..sets).collect(), 1.0 / sets as f32)
            };
            for k in chosen {
                for i in 0..n {
                    let r = self.fh[k][i][b] - targets[i * size + b];
                    loss += f64::from(weight) * 0.5 * f64::from(r) * f64::from(r);
                    for v in 0..mh {
                        dv[v * size + b] += weight * scale * r * self.ju[k][i * mh + v][b];
                    }
                }
            }
        }
        loss
    }
}
