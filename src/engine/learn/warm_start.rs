//! The affine warm start (docs/design.md §1.7): before the first gradient
//! step, the affine controller `v = clamp(G·x + g, Û)` that best reproduces
//! the source's next states on relevant cell centres, fitted by Gauss–Newton
//! in f64. The network then starts as that map (`Network::start_affine`) and
//! training only has to learn what an affine map cannot.
//!
//! Why: where the exact inverse is affine or nearly so (a linear plant, an
//! actuator that lost strength), Adam from a random start fits it to a
//! noise floor with most ReLUs undecided on every cell, and the sound
//! bound pays each undecided ReLU's relaxation error (§1.4). Carried by
//! units that stay active on the whole state box, the fitted map costs the
//! bound nothing. Nothing here is trusted: the certificate check that follows
//! decides, as for any network.
//!
//! Hand-written because the problem is tiny (`m̂·(n+1)` unknowns) and
//! needs the clamp's slope per sample; the normal equations go to
//! nalgebra's Cholesky factorisation.

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::engine::learn::inverse::{self, InverseData};
use crate::engine::model::family::Family;
use crate::engine::model::job::Job;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::certify::Certifier;

/// Relevant cell centres the fit of a known target is made on.
const POINTS: usize = 4096;
/// Gauss–Newton steps at most; a control-affine `f̂` needs one.
const STEPS: usize = 20;
/// The fit stops when a step lowers the loss by less than this fraction.
const CONVERGED: f64 = 1e-12;
/// Unknowns above which the fit is skipped: its cost grows with their square.
const MAX_UNKNOWNS: usize = 400;

/// `v = G·x + g`: `gain` is `m̂ × n` row-major, `offset` has `m̂` entries.
#[derive(Debug, Clone, PartialEq)]
pub struct AffineMap {
    pub gain: Vec<f64>,
    pub offset: Vec<f64>,
}

/// What one training point asks of `v` at its state `x`.
enum Goal<'g> {
    /// `f̂_θ(x, v)` of member `theta` should reach the source's next state
    /// (less the disturbance's centre).
    NextState {
        target: &'g Family,
        theta: Vec<f64>,
        next: Vec<f64>,
    },
    /// `v` should be the simulator's best input (a simulated target).
    Input(Vec<f64>),
}

struct Point<'g> {
    /// The state, normalised to `[-1, 1]` per coordinate, with a trailing 1.
    features: Vec<f64>,
    x: Vec<f64>,
    goal: Goal<'g>,
}

impl Point<'_> {
    /// The residual at `v` and its Jacobian in `v` (`rows × m̂` row-major).
    fn residual(&self, v: &[f64], r: &mut Vec<f64>, jac: &mut Vec<f64>) {
        let mh = v.len();
        match &self.goal {
            Goal::Input(best) => {
                r.clear();
                r.extend(v.iter().zip(best).map(|(a, b)| a - b));
                jac.clear();
                jac.extend((0..mh * mh).map(|k| f64::from(u8::from(k / mh == k % mh))));
            }
            Goal::NextState {
                target,
                theta,
                next,
            } => {
                let n = self.x.len();
                let xv: Vec<f64> = self.x.iter().chain(v).copied().collect();
                r.resize(n, 0.0);
                let mut full = vec![0.0; n * (n + mh)];
                target.jacobian(&xv, theta, r, &mut full);
                for (ri, goal) in r.iter_mut().zip(next) {
                    *ri -= goal;
                }
                jac.clear();
                jac.extend(
                    (0..n).flat_map(|i| full[i * (n + mh) + n..(i + 1) * (n + mh)].to_vec()),
                );
            }
        }
    }
}

/// The fitted affine map, or `None` when the fit does not apply (too many
/// unknowns, no points, or a non-finite loss).
///
/// A known target's fit starts from the affine fit of one branch of its
/// inverse (`inverse::compute` through the compiled `f̂`), not from the
/// centre of `Û`: where `∂f̂/∂v` vanishes at the centre (a thrust `c·v·|v|`
/// at 0) Gauss–Newton from there cannot move, and where several inputs reach
/// the goal it would pick among them per point.
pub fn fit(job: &Job, cert: &Certifier, inverse: Option<&InverseData>) -> Option<AffineMap> {
    let (n, mh) = (job.n(), job.m_target());
    if mh * (n + 1) > MAX_UNKNOWNS {
        return None;
    }
    let input = job.target_input();
    // Start from the centre of Û, where a fresh network's output sits.
    let mut centre = DMatrix::<f64>::zeros(mh, n + 1);
    for (v, c) in input.center().iter().enumerate() {
        centre[(v, n)] = *c;
    }
    let theta = match inverse {
        Some(data) => solve(&input_points(job, data), centre, input)?,
        None => {
            let seed = job.spec().training.seed ^ 0x5eed_affe;
            let branch = inverse::compute(job, cert, &mut ChaCha8Rng::seed_from_u64(seed));
            let start = solve(&input_points(job, &branch), centre.clone(), input).unwrap_or(centre);
            solve(&next_state_points(job, cert), start, input)?
        }
    };
    Some(physical(&theta, job.state()))
}

/// Gauss–Newton from `theta` on `points`; `None` without points or with a
/// non-finite loss.
fn solve(points: &[Point], mut theta: DMatrix<f64>, input: &BoxN) -> Option<DMatrix<f64>> {
    if points.is_empty() {
        return None;
    }
    let mut loss = total_loss(points, &theta, input);
    for _ in 0..STEPS {
        let Some(step) = gauss_newton_step(points, &theta, input) else {
            break;
        };
        let Some((next, next_loss)) = line_search(points, &theta, &step, input, loss) else {
            break;
        };
        let gain = loss - next_loss;
        theta = next;
        loss = next_loss;
        if gain <= CONVERGED * loss.max(f64::MIN_POSITIVE) {
            break;
        }
    }
    loss.is_finite().then_some(theta)
}

/// The state normalised to `[-1, 1]` per coordinate, with a trailing 1.
fn features(job: &Job, x: &[f64]) -> Vec<f64> {
    let state = job.state();
    let (c, w) = (state.center(), state.widths());
    let mut f: Vec<f64> = (0..x.len())
        .map(|j| (x[j] - c[j]) / (0.5 * w[j]).max(1e-12))
        .collect();
    f.push(1.0);
    f
}

/// The points of a branch of the inverse, each asking for its input.
fn input_points<'j>(job: &Job, data: &InverseData) -> Vec<Point<'j>> {
    let (n, mh) = (job.n(), job.m_target());
    (0..data.len)
        .map(|p| {
            let x: Vec<f64> = (0..n)
                .map(|j| f64::from(data.xs[j * data.len + p]))
                .collect();
            let best = (0..mh)
                .map(|v| f64::from(data.us[v * data.len + p]))
                .collect();
            Point {
                features: features(job, &x),
                x,
                goal: Goal::Input(best),
            }
        })
        .collect()
}

/// Relevant cell centres of a known target, each asking for the source's
/// next state.
fn next_state_points<'j>(job: &Job, cert: &Certifier<'j>) -> Vec<Point<'j>> {
    let (n, m) = (job.n(), job.m_source());
    let Some(target) = cert.target.known() else {
        return Vec::new();
    };
    let model = job.model();
    let seed = job.spec().training.seed ^ 0x5eed_affe;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cells = cert.sample_cells(POINTS, &mut rng);
    let centre = cert.disturbance().map(BoxN::center);
    let mut xu = vec![0.0; n + m];
    cells
        .iter()
        .map(|cell| {
            let mut x = vec![0.0; n];
            cert.grid.center(*cell, &mut x);
            xu[..n].copy_from_slice(&x);
            model.controller.eval(&x, &mut xu[n..]);
            let mut next = vec![0.0; n];
            model.known_source().eval(&xu, &mut next);
            if let Some(c) = &centre {
                next.iter_mut().zip(c).for_each(|(y, c)| *y -= c);
            }
            // One member per point (none drawn for one plant): the least
            // squares is then over the family (docs/design.md §9.2).
            let theta = target.draw_member(&mut rng);
            Point {
                features: features(job, &x),
                x,
                goal: Goal::NextState {
                    target,
                    theta,
                    next,
                },
            }
        })
        .collect()
}

/// `clamp(θ·φ, Û)` and, per output, whether the clamp is inactive (slope 1).
fn controller(theta: &DMatrix<f64>, features: &[f64], input: &BoxN) -> (Vec<f64>, Vec<bool>) {
    let phi = DVector::from_column_slice(features);
    let z = theta * phi;
    let v = (0..z.len())
        .map(|k| z[k].clamp(input.lo[k], input.hi[k]))
        .collect();
    let free = (0..z.len())
        .map(|k| z[k] > input.lo[k] && z[k] < input.hi[k])
        .collect();
    (v, free)
}

fn total_loss(points: &[Point], theta: &DMatrix<f64>, input: &BoxN) -> f64 {
    let (mut r, mut jac) = (Vec::new(), Vec::new());
    points
        .iter()
        .map(|p| {
            let (v, _) = controller(theta, &p.features, input);
            p.residual(&v, &mut r, &mut jac);
            0.5 * r.iter().map(|e| e * e).sum::<f64>()
        })
        .sum()
}

/// The Gauss–Newton step `Δθ` (Levenberg-damped a little, so that inputs
/// clamped on every point do not make the system singular).
fn gauss_newton_step(points: &[Point], theta: &DMatrix<f64>, input: &BoxN) -> Option<DMatrix<f64>> {
    let (mh, k) = (theta.nrows(), theta.ncols());
    let p = mh * k;
    let mut normal = DMatrix::<f64>::zeros(p, p);
    let mut rhs = DVector::<f64>::zeros(p);
    let (mut r, mut jac) = (Vec::new(), Vec::new());
    for pt in points {
        let (v, free) = controller(theta, &pt.features, input);
        pt.residual(&v, &mut r, &mut jac);
        // Unknown (a, i) is θ[a, i]; ∂r/∂θ[a, i] = J[:, a]·free_a·φ_i.
        let rows = r.len();
        let col = |a: usize| -> Vec<f64> {
            (0..rows)
                .map(|row| if free[a] { jac[row * mh + a] } else { 0.0 })
                .collect()
        };
        let cols: Vec<Vec<f64>> = (0..mh).map(col).collect();
        for a in 0..mh {
            let jr: f64 = cols[a].iter().zip(&r).map(|(j, e)| j * e).sum();
            for b in 0..mh {
                let jj: f64 = cols[a].iter().zip(&cols[b]).map(|(x, y)| x * y).sum();
                if jj == 0.0 {
                    continue;
                }
                for i in 0..k {
                    for l in 0..k {
                        normal[(a * k + i, b * k + l)] += jj * pt.features[i] * pt.features[l];
                    }
                }
            }
            for i in 0..k {
                rhs[a * k + i] -= jr * pt.features[i];
            }
        }
    }
    let damping = 1e-10 * normal.trace().max(1e-300) / p as f64;
    for d in 0..p {
        normal[(d, d)] += damping;
    }
    let delta = normal.cholesky()?.solve(&rhs);
    delta
        .iter()
        .all(|d| d.is_finite())
        .then(|| DMatrix::from_row_slice(mh, k, delta.as_slice()))
}

/// The full step, or the first of its halvings that lowers the loss.
fn line_search(
    points: &[Point],
    theta: &DMatrix<f64>,
    step: &DMatrix<f64>,
    input: &BoxN,
    loss: f64,
) -> Option<(DMatrix<f64>, f64)> {
    let mut scale = 1.0;
    for _ in 0..12 {
        let next = theta + step * scale;
        let next_loss = total_loss(points, &next, input);
        if next_loss < loss {
            return Some((next, next_loss));
        }
        scale *= 0.5;
    }
    None
}

/// `θ` over normalised states as `G·x + g` over the states themselves.
fn physical(theta: &DMatrix<f64>, state: &BoxN) -> AffineMap {
    let (mh, n) = (theta.nrows(), theta.ncols() - 1);
    let (c, w) = (state.center(), state.widths());
    let mut gain = vec![0.0; mh * n];
    let mut offset = vec![0.0; mh];
    for v in 0..mh {
        offset[v] = theta[(v, n)];
        for j in 0..n {
            let g = theta[(v, j)] / (0.5 * w[j]).max(1e-12);
            gain[v * n + j] = g;
            offset[v] -= g * c[j];
        }
    }
    AffineMap { gain, offset }
}
