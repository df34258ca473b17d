//! Training data for a simulated target, which gives no gradient of `f̂`
//! (ARCHITECTURE.md, "Training without gradients"): one smooth branch of
//! the inverse, followed by continuation, and a linear model of `f̂` in `u`
//! along it that training differentiates instead of the simulator.
//!
//! Per training point `x` (relevant cell centres) the goal is the source's
//! next state `y = f(x, k(x))`. Where several inputs reach it (an input that
//! enters as an angle wraps many times over a wide `Û`; a thrust `c·u²` has
//! two roots), a network can fit only one smooth branch, so the points are
//! never solved independently: the point nearest the centre of `X` is solved
//! first from many starts (the best, nearest the centre of `Û` among equals),
//! then the others in shells of growing distance from it, each started at
//! its nearest solved neighbour's input and moved by a trust-region
//! Gauss–Newton iteration with finite-difference Jacobians, whose steps are
//! too short to jump to another branch. Every iteration of a shell is one
//! batch of simulated states (`m̂ + 1` per point still moving).
//!
//! At the end each point keeps its input `u_p`, its miss
//! `r_p = f̂(x_p, u_p) − y_p` and `J_p = ∂f̂/∂u(x_p, u_p)`: training
//! minimises `½‖r_p + J_p·(k̂(x_p) − u_p)‖²`, the paper's loss `½‖d‖²` to
//! first order around the branch, with no simulator call per step.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::engine::model::job::Job;
use crate::engine::nn::network::{Network, Workspace};
use crate::engine::verify::certify::Certifier;

/// Training points per simulated job.
pub const POINTS: usize = 4096;
/// Shells of the continuation after the first point.
const SHELLS: usize = 8;
/// Gauss–Newton iterations per shell (points that converged stop earlier).
const STEPS: usize = 10;
/// Starts of the first point: the centre of `Û` and random inputs.
const FIRST_STARTS: usize = 64;
/// Trust radius (a fraction of `Û`'s width per input) of a continued
/// point's first step, and the largest any step may reach.
const CONTINUED_RADIUS: f64 = 1.0 / 64.0;
const MAX_RADIUS: f64 = 0.25;
/// The finite-difference step, as a fraction of `Û`'s width per input.
const FD_STEP: f64 = 1e-6;
/// A step below this fraction of `Û`'s width means the point converged.
const CONVERGED: f64 = 1e-10;

/// Training points and their branch (column-major like the network's
/// batches: coordinate `j` of point `p` at `j * len + p`).
pub struct InverseData {
    pub xs: Vec<f32>,
    /// `u_p` (`m̂ × len`).
    pub us: Vec<f32>,
    /// `r_p = f̂(x_p, u_p) − y_p` (`n × len`).
    pub miss: Vec<f32>,
    /// `J_p` (`(n·m̂) × len`): `∂f̂_i/∂u_k` at row `i * m̂ + k`.
    pub jac: Vec<f32>,
    pub len: usize,
}

/// One training point on its way to the branch.
#[derive(Clone)]
struct Point {
    x: Vec<f64>,
    goal: Vec<f64>,
    u: Vec<f64>,
    /// `f̂(x, u) − goal`.
    miss: Vec<f64>,
    /// `∂f̂/∂u` at `u`, `n × m̂` row-major.
    jac: Vec<f64>,
    /// The trust radius, a fraction of `Û`'s width.
    radius: f64,
    done: bool,
}

impl Point {
    fn miss_sq(&self) -> f64 {
        self.miss.iter().map(|r| r * r).sum()
    }
}

/// `f̂` at `rows` states and inputs (row-major) through the certifier's
/// target, row-major; `None` after a failed call (kept in the target).
fn simulate(cert: &Certifier, n: usize, xs: &[f64], us: &[f64]) -> Option<Vec<f64>> {
    let mh = cert.job.m_target();
    let rows = xs.len() / n.max(1);
    if rows == 0 {
        return Some(Vec::new());
    }
    let column = |flat: &[f64], dim: usize, j: usize| -> Vec<f64> {
        (0..rows).map(|r| flat[r * dim + j]).collect()
    };
    let x_cols: Vec<Vec<f64>> = (0..n).map(|j| column(xs, n, j)).collect();
    let v_cols: Vec<Vec<f64>> = (0..mh).map(|k| column(us, mh, k)).collect();
    // A family's branch is its nominal member's: the warm start is only
    // where training starts (over the members), never what is certified.
    let theta_cols: Vec<Vec<f64>> = cert.target.known().map_or(Vec::new(), |family| {
        family.nominal().iter().map(|t| vec![*t; rows]).collect()
    });
    let mut out = vec![vec![0.0; rows]; n];
    {
        let x: Vec<&[f64]> = x_cols.iter().map(Vec::as_slice).collect();
        let v: Vec<&[f64]> = v_cols.iter().map(Vec::as_slice).collect();
        let theta: Vec<&[f64]> = theta_cols.iter().map(Vec::as_slice).collect();
        let mut o: Vec<&mut [f64]> = out.iter_mut().map(Vec::as_mut_slice).collect();
        cert.target
            .eval_columns((&x, &v, &theta), &mut o, &mut Default::default());
    }
    if cert.target.failed() {
        return None;
    }
    Some((0..rows * n).map(|k| out[k % n][k / n]).collect())
}

/// The misses of `points` at the inputs `us` (one per point, row-major).
fn misses(cert: &Certifier, points: &[&Point], us: &[f64]) -> Option<Vec<Vec<f64>>> {
    let n = cert.job.n();
    let xs: Vec<f64> = points.iter().flat_map(|p| p.x.iter().copied()).collect();
    let next = simulate(cert, n, &xs, us)?;
    Some(
        points
            .iter()
            .zip(next.chunks_exact(n))
            .map(|(p, y)| y.iter().zip(&p.goal).map(|(a, g)| a - g).collect())
            .collect(),
    )
}

/// `∂f̂/∂u` of every point at its input by forward differences (backward
/// at the upper end of `Û`): `m̂` simulated states per point, one batch.
fn jacobians(job: &Job, cert: &Certifier, points: &mut [&mut Point]) -> Option<()> {
    let (n, mh) = (job.n(), job.m_target());
    let input = job.target_input();
    let mut shifted = Vec::with_capacity(points.len() * mh * mh);
    let mut steps = Vec::with_capacity(points.len() * mh);
    for p in points.iter() {
        for k in 0..mh {
            let mut h = FD_STEP * (input.hi[k] - input.lo[k]);
            if p.u[k] + h > input.hi[k] {
                h = -h;
            }
            let mut u = p.u.clone();
            u[k] += h;
            steps.push(u[k] - p.u[k]);
            shifted.extend(u);
        }
    }
    let refs: Vec<&Point> = points
        .iter()
        .flat_map(|p| std::iter::repeat_n(&**p, mh))
        .collect();
    let shifted_misses = misses(cert, &refs, &shifted)?;
    for (i, p) in points.iter_mut().enumerate() {
        for k in 0..mh {
            let (row, h) = (&shifted_misses[i * mh + k], steps[i * mh + k]);
            for r in 0..n {
                p.jac[r * mh + k] = if h == 0.0 {
                    0.0
                } else {
                    (row[r] - p.miss[r]) / h
                };
            }
        }
    }
    Some(())
}

/// The Gauss–Newton step of a point, shortened to its trust radius (in
/// units of `Û`'s widths, ∞-norm), as the input it leads to inside `Û`.
fn trial_input(job: &Job, p: &Point) -> Vec<f64> {
    let (n, mh) = (job.n(), job.m_target());
    let input = job.target_input();
    let j = DMatrix::from_row_slice(n, mh, &p.jac);
    // The least-squares step of least norm (an SVD solve): where J is
    // rank-deficient — more inputs than states, or a thrust at zero — it
    // moves only along directions that change the next state.
    let largest = j.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let step = j
        .svd(true, true)
        .solve(&-DVector::from_column_slice(&p.miss), 1e-12 * largest)
        .ok()
        .filter(|s| s.iter().all(|v| v.is_finite()))
        .unwrap_or_else(|| DVector::zeros(mh));
    let widths = input.widths();
    let longest = (0..mh)
        .map(|k| step[k].abs() / widths[k].max(f64::MIN_POSITIVE))
        .fold(0.0, f64::max);
    let scale = if longest > p.radius {
        p.radius / longest
    } else {
        1.0
    };
    (0..mh)
        .map(|k| (p.u[k] + scale * step[k]).clamp(input.lo[k], input.hi[k]))
        .collect()
}

/// Up to `steps` trust-region Gauss–Newton iterations on every point not yet
/// done; each iteration is two batches (the Jacobians, then the trials).
fn refine(job: &Job, cert: &Certifier, points: &mut [Point], steps: usize) -> Option<()> {
    let mh = job.m_target();
    let widths = job.target_input().widths();
    for _ in 0..steps {
        let mut active: Vec<&mut Point> = points.iter_mut().filter(|p| !p.done).collect();
        if active.is_empty() {
            break;
        }
        jacobians(job, cert, &mut active)?;
        let trials: Vec<Vec<f64>> = active.iter().map(|p| trial_input(job, p)).collect();
        let flat: Vec<f64> = trials.concat();
        let refs: Vec<&Point> = active.iter().map(|p| &**p).collect();
        let trial_misses = misses(cert, &refs, &flat)?;
        for ((p, u), miss) in active.iter_mut().zip(trials).zip(trial_misses) {
            let moved = (0..mh)
                .map(|k| (u[k] - p.u[k]).abs() / widths[k].max(f64::MIN_POSITIVE))
                .fold(0.0, f64::max);
            let better = miss.iter().map(|r| r * r).sum::<f64>() < p.miss_sq();
            if better {
                p.u = u;
                p.miss = miss;
                p.radius = (2.0 * p.radius).min(MAX_RADIUS);
            } else {
                p.radius *= 0.25;
            }
            p.done = moved <= CONVERGED || p.radius <= CONVERGED || p.miss_sq() == 0.0;
        }
    }
    // The Jacobians training uses are those at the final inputs.
    let mut all: Vec<&mut Point> = points.iter_mut().collect();
    jacobians(job, cert, &mut all)
}

/// A point at `x` with its goal and the input `u` to start from.
fn point(x: &[f64], goal: &[f64], u: Vec<f64>, radius: f64) -> Point {
    let (n, mh) = (x.len(), u.len());
    Point {
        x: x.to_vec(),
        goal: goal.to_vec(),
        u,
        miss: vec![0.0; n],
        jac: vec![0.0; n * mh],
        radius,
        done: false,
    }
}

/// Set every point's miss at its current input (one batch).
fn evaluate(cert: &Certifier, points: &mut [Point]) -> Option<()> {
    let us: Vec<f64> = points.iter().flat_map(|p| p.u.iter().copied()).collect();
    let refs: Vec<&Point> = points.iter().collect();
    let found = misses(cert, &refs, &us)?;
    for (p, miss) in points.iter_mut().zip(found) {
        p.miss = miss;
    }
    Some(())
}

/// The first point's input: Gauss–Newton from the centre of `Û` and from
/// random inputs; of the starts that end within a small tolerance of the
/// best miss, the one nearest the centre of `Û` (in units of its widths).
fn first_input(
    job: &Job,
    cert: &Certifier,
    x: &[f64],
    goal: &[f64],
    rng: &mut ChaCha8Rng,
) -> Option<Vec<f64>> {
    let input = job.target_input();
    let centre = input.center();
    let mut starts = vec![point(x, goal, centre.clone(), MAX_RADIUS)];
    for _ in 1..FIRST_STARTS {
        let u = (0..input.dim())
            .map(|k| rng.random_range(input.lo[k]..=input.hi[k]))
            .collect();
        starts.push(point(x, goal, u, MAX_RADIUS));
    }
    evaluate(cert, &mut starts)?;
    refine(job, cert, &mut starts, 4 * STEPS)?;
    let size = |p: &Point| p.miss.iter().fold(0.0f64, |a, r| a.max(r.abs()));
    let best = starts.iter().map(size).fold(f64::INFINITY, f64::min);
    let scale = goal.iter().fold(1.0f64, |a, g| a.max(g.abs()));
    let tolerance = best + 1e-9 * scale;
    let distance = |p: &Point| -> f64 {
        (0..input.dim())
            .map(|k| ((p.u[k] - centre[k]) / input.widths()[k].max(f64::MIN_POSITIVE)).powi(2))
            .sum()
    };
    starts
        .iter()
        .filter(|p| size(p) <= tolerance)
        .min_by(|a, b| distance(a).total_cmp(&distance(b)))
        .map(|p| p.u.clone())
}

/// The branch at `len` random relevant cell centres (see the module's
/// comment). After a failed simulator call the data is meaningless: the
/// caller checks `cert.target.failure()`.
pub fn compute(job: &Job, cert: &Certifier, rng: &mut ChaCha8Rng) -> InverseData {
    let (n, m, mh) = (job.n(), job.m_source(), job.m_target());
    let cells = cert.sample_cells(POINTS, rng);
    let mut xs = vec![vec![0.0; n]; cells.len()];
    let mut goals = vec![vec![0.0; n]; cells.len()];
    let mut xu = vec![0.0; n + m];
    for (cell, (x, goal)) in cells.iter().zip(xs.iter_mut().zip(&mut goals)) {
        cert.grid.center(*cell, x);
        xu[..n].copy_from_slice(x);
        job.model().controller.eval(x, &mut xu[n..]);
        job.model().known_source().eval(&xu, goal);
        // Aim at f − w_c: the disturbance only shifts every next state.
        if let Some(w) = cert.disturbance() {
            for (g, c) in goal.iter_mut().zip(w.center()) {
                *g -= c;
            }
        }
    }
    let solved = follow_branch(job, cert, &xs, &goals, rng).unwrap_or_else(|| {
        xs.iter()
            .zip(&goals)
            .map(|(x, g)| point(x, g, job.target_input().center(), 0.0))
            .collect()
    });
    let len = solved.len();
    let mut data = InverseData {
        xs: vec![0.0; n * len],
        us: vec![0.0; mh * len],
        miss: vec![0.0; n * len],
        jac: vec![0.0; n * mh * len],
        len,
    };
    for (p, pt) in solved.iter().enumerate() {
        for j in 0..n {
            data.xs[j * len + p] = pt.x[j] as f32;
            data.miss[j * len + p] = pt.miss[j] as f32;
        }
        for k in 0..mh {
            data.us[k * len + p] = pt.u[k] as f32;
        }
        for (row, v) in pt.jac.iter().enumerate() {
            data.jac[row * len + p] = *v as f32;
        }
    }
    data
}

/// The continuation: the first point, then shells of growing distance from
/// it, each point started at its nearest solved neighbour's input.
fn follow_branch(
    job: &Job,
    cert: &Certifier,
    xs: &[Vec<f64>],
    goals: &[Vec<f64>],
    rng: &mut ChaCha8Rng,
) -> Option<Vec<Point>> {
    let state = job.state();
    let (centre, widths) = (state.center(), state.widths());
    let distance = |a: &[f64], b: &[f64]| -> f64 {
        a.iter()
            .zip(b)
            .zip(&widths)
            .map(|((a, b), w)| ((a - b) / w.max(f64::MIN_POSITIVE)).powi(2))
            .sum()
    };
    let first = (0..xs.len())
        .min_by(|a, b| distance(&xs[*a], &centre).total_cmp(&distance(&xs[*b], &centre)))?;
    let u0 = first_input(job, cert, &xs[first], &goals[first], rng)?;
    let mut solved = vec![point(&xs[first], &goals[first], u0, CONTINUED_RADIUS)];
    evaluate(cert, &mut solved)?;
    let mut order: Vec<usize> = (0..xs.len()).filter(|i| *i != first).collect();
    order.sort_by(|a, b| distance(&xs[*a], &xs[first]).total_cmp(&distance(&xs[*b], &xs[first])));
    for shell in order.chunks(order.len().div_ceil(SHELLS).max(1)) {
        let mut fresh: Vec<Point> = shell
            .iter()
            .map(|&i| {
                let nearest = solved
                    .iter()
                    .min_by(|a, b| distance(&a.x, &xs[i]).total_cmp(&distance(&b.x, &xs[i])))
                    .expect("the first point is solved");
                point(&xs[i], &goals[i], nearest.u.clone(), CONTINUED_RADIUS)
            })
            .collect();
        evaluate(cert, &mut fresh)?;
        refine(job, cert, &mut fresh, STEPS)?;
        solved.extend(fresh);
    }
    Some(solved)
}

/// One half of a mini-batch for a simulated target: `size` random points of
/// the data, the loss `½‖r_p + J_p·(k̂(x_p) − u_p)‖²` and, in `ws.grad`, its
/// share of the gradient of the mean over `total`. `xs`, `v` and `dv` are
/// the half's buffers (`n`, `m̂` and `m̂` rows of `size`).
pub fn half_loss(
    net: &Network,
    data: &InverseData,
    (size, total): (usize, usize),
    rng: &mut ChaCha8Rng,
    (xs, v, dv): (&mut [f32], &mut [f32], &mut [f32]),
    ws: &mut Workspace,
) -> f64 {
    let len = data.len.max(1);
    let n = data.xs.len() / len;
    let mh = data.us.len() / len;
    let picks: Vec<usize> = (0..size).map(|_| rng.random_range(0..len)).collect();
    for (b, &p) in picks.iter().enumerate() {
        for j in 0..n {
            xs[j * size + b] = data.xs[j * data.len + p];
        }
    }
    net.forward(&xs[..n * size], size, ws, &mut v[..mh * size]);
    let scale = 1.0 / total as f32;
    let mut loss = 0.0f64;
    dv[..mh * size].fill(0.0);
    let mut r = vec![0.0f32; n];
    for (b, &p) in picks.iter().enumerate() {
        let at = |row: usize| row * data.len + p;
        for (i, ri) in r.iter_mut().enumerate() {
            *ri = data.miss[at(i)];
            for k in 0..mh {
                *ri += data.jac[at(i * mh + k)] * (v[k * size + b] - data.us[at(k)]);
            }
            loss += 0.5 * f64::from(*ri) * f64::from(*ri);
        }
        for k in 0..mh {
            let g: f32 = (0..n).map(|i| data.jac[at(i * mh + k)] * r[i]).sum();
            dv[k * size + b] = scale * g;
        }
    }
    net.backward(&dv[..mh * size], size, ws);
    loss
}
