//! Training data for a simulated target, which gives no gradient of `f̂`
//! (ARCHITECTURE.md, "Training without gradients"): per training point `x`,
//! the input `u* ∈ Û` whose simulated next state best reaches the source's
//! `f(x, k(x))`, found by a shrinking grid search whose candidates for all
//! points go to the simulator in one batch per round. `k̂` is then fitted to
//! `u*` by plain regression, with no simulator call per training step.

use rand_chacha::ChaCha8Rng;

use crate::engine::model::job::Job;
use crate::engine::verify::certify::Certifier;

/// Training points per simulated job.
pub const POINTS: usize = 4096;
/// Rounds of the grid search; each shrinks the search box around the best
/// candidate to one grid spacing on each side.
const ROUNDS: usize = 6;
/// In the first round, the weight of the (normalised) squared distance from
/// the source's input against the spread of the candidates' misses.
const BRANCH_PREFERENCE: f64 = 0.25;
/// Candidates per round for all input dimensions together.
const CANDIDATES: usize = 16;

/// Training points (`n × len`, column-major like the network's batches) and
/// their best inputs (`mh × len`).
pub struct InverseData {
    pub xs: Vec<f32>,
    pub us: Vec<f32>,
    pub len: usize,
}

/// Candidates per input dimension: at most [`CANDIDATES`] in all, but never
/// fewer than 3 per dimension (so past 2 inputs a round asks for `3^mh`).
fn per_dimension(mh: usize) -> usize {
    let mut g = 3usize;
    while (g + 1).pow(mh as u32) <= CANDIDATES {
        g += 1;
    }
    g
}

/// The grid point `index` of `g^mh` points over `[lo, hi]` per dimension.
fn candidate(index: usize, g: usize, lo: &[f64], hi: &[f64], out: &mut [f64]) {
    let mut rest = index;
    for k in 0..lo.len() {
        let step = rest % g;
        rest /= g;
        out[k] = lo[k] + (hi[k] - lo[k]) * step as f64 / (g - 1) as f64;
    }
}

/// `u*` at `len` random relevant cell centres. After a failed simulator call
/// the data is meaningless: the caller checks `cert.target.failure()`.
pub fn compute(job: &Job, cert: &Certifier, rng: &mut ChaCha8Rng) -> InverseData {
    let (n, m, mh) = (job.n(), job.m_source(), job.m_target());
    let cells = cert.sample_cells(POINTS, rng);
    let len = cells.len();
    let mut points = vec![vec![0.0; n]; len];
    let mut goals = vec![vec![0.0; n]; len];
    let mut xu = vec![0.0; n + m];
    for (cell, (p, goal)) in cells.iter().zip(points.iter_mut().zip(&mut goals)) {
        cert.grid.center(*cell, p);
        xu[..n].copy_from_slice(p);
        job.model().controller.eval(p, &mut xu[n..]);
        job.model().source.eval(&xu, goal);
        // Aim at f − w_c: the disturbance only shifts every next state.
        if let Some(w) = cert.disturbance() {
            for (g, c) in goal.iter_mut().zip(w.center()) {
                *g -= c;
            }
        }
    }
    let g = per_dimension(mh);
    let count = g.pow(mh as u32);
    let mut lo = vec![job.target_input().lo.clone(); len];
    let mut hi = vec![job.target_input().hi.clone(); len];
    let mut best = vec![vec![0.0; mh]; len];
    let mut u = vec![0.0; mh];
    // Where several inputs reach the goal (a pendulum's sin, say), the first
    // round prefers the one nearest the source's input, so that u* is one
    // smooth branch a network can fit; later rounds only refine it.
    let reference: Vec<Vec<f64>> = points
        .iter()
        .map(|p| {
            let mut k = vec![0.0; m];
            job.model().controller.eval(p, &mut k);
            (0..mh)
                .map(|i| match k.get(i) {
                    Some(v) if m == mh => {
                        v.clamp(job.target_input().lo[i], job.target_input().hi[i])
                    }
                    _ => 0.5 * (job.target_input().lo[i] + job.target_input().hi[i]),
                })
                .collect()
        })
        .collect();
    for round in 0..ROUNDS {
        let total = len * count;
        let mut x_cols = vec![vec![0.0; total]; n];
        let mut v_cols = vec![vec![0.0; total]; mh];
        for p in 0..len {
            for c in 0..count {
                candidate(c, g, &lo[p], &hi[p], &mut u);
                for j in 0..n {
                    x_cols[j][p * count + c] = points[p][j];
                }
                for k in 0..mh {
                    v_cols[k][p * count + c] = u[k];
                }
            }
        }
        let mut next = vec![vec![0.0; total]; n];
        {
            let x: Vec<&[f64]> = x_cols.iter().map(Vec::as_slice).collect();
            let v: Vec<&[f64]> = v_cols.iter().map(Vec::as_slice).collect();
            let mut out: Vec<&mut [f64]> = next.iter_mut().map(Vec::as_mut_slice).collect();
            cert.target
                .eval_columns((&x, &v, &[]), &mut out, &mut Default::default());
        }
        if cert.target.failed() {
            break;
        }
        for p in 0..len {
            let miss = |c: usize| -> f64 {
                (0..n)
                    .map(|i| (next[i][p * count + c] - goals[p][i]).powi(2))
                    .sum()
            };
            let misses: Vec<f64> = (0..count).map(miss).collect();
            let weight = if round == 0 {
                let (lo_miss, hi_miss) = misses
                    .iter()
                    .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(*v), b.max(*v)));
                BRANCH_PREFERENCE * (hi_miss - lo_miss)
            } else {
                0.0
            };
            let score = |c: usize| -> f64 {
                let mut u = vec![0.0; mh];
                candidate(c, g, &lo[p], &hi[p], &mut u);
                let distance: f64 = (0..mh)
                    .map(|k| {
                        let width = job.target_input().hi[k] - job.target_input().lo[k];
                        ((u[k] - reference[p][k]) / width).powi(2)
                    })
                    .sum();
                misses[c] + weight * distance
            };
            let winner = (0..count)
                .min_by(|a, b| score(*a).total_cmp(&score(*b)))
                .unwrap_or(0);
            candidate(winner, g, &lo[p], &hi[p], &mut best[p]);
            for k in 0..mh {
                let spacing = (hi[p][k] - lo[p][k]) / (g - 1) as f64;
                let (full_lo, full_hi) = (job.target_input().lo[k], job.target_input().hi[k]);
                lo[p][k] = (best[p][k] - spacing).max(full_lo);
                hi[p][k] = (best[p][k] + spacing).min(full_hi);
            }
        }
    }
    let mut data = InverseData {
        xs: vec![0.0; n * len],
        us: vec![0.0; mh * len],
        len,
    };
    for p in 0..len {
        for j in 0..n {
            data.xs[j * len + p] = points[p][j] as f32;
        }
        for k in 0..mh {
            data.us[k * len + p] = best[p][k] as f32;
        }
    }
    data
}

#[cfg(test)]
mod tests {
    use super::{candidate, per_dimension};

    #[test]
    fn the_candidate_grid_spans_the_box_within_its_budget() {
        assert_eq!(per_dimension(1), 16);
        assert_eq!(per_dimension(2), 4);
        assert_eq!(per_dimension(6), 3);
        let mut u = [0.0; 2];
        candidate(0, 4, &[-1.0, 0.0], &[1.0, 2.0], &mut u);
        assert_eq!(u, [-1.0, 0.0]);
        candidate(15, 4, &[-1.0, 0.0], &[1.0, 2.0], &mut u);
        assert_eq!(u, [1.0, 2.0]);
    }
}
