//! What no single controller removes from a target family (docs/design.md
//! §9.3), computed before training:
//!
//! ```text
//! μ(x) = min_{v ∈ Û} max_{θ,w} ‖f(x, k(x)) − f̂_θ(x, v) − w‖
//! ρ(x) = min_{v ∈ Û} max_{θ,w} B(f̂_θ(x, v) + w) − B(f(x, k(x)))
//! ```
//!
//! Both as sound *lower* bounds: the maximum over a finite set of members
//! (a subset of Θ × W: a lower bound of the maximum over all), the minimum
//! over `Û` by branch and bound on boxes of inputs, each box's value a lower
//! bound from interval enclosures (the minimum over a partition's leaves is
//! a lower bound of the minimum). Every bound the engine certifies with
//! bounds the rise, so `ρ(x) ≥ η` at a state of `R` proves that no
//! controller can be certified: the job is refused before training.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::engine::model::Region;
use crate::engine::model::family::{Family, FamilyInfo};
use crate::engine::model::job::Job;
use crate::engine::model::problem::Problem;
use crate::engine::nn::mlp::EncloseWs;
use crate::engine::num::interval::{Interval, sum_down};
use crate::engine::num::sets::BoxN;
use crate::engine::verify::certificate::{FamilyReport, Irreducible};
use crate::engine::verify::certify::Certifier;
use crate::engine::verify::precision::PointErrors;

/// Relevant centres screened with point values, and how many of the worst
/// are then bounded soundly.
const SCREENED: usize = 512;
const BOUNDED: usize = 8;
/// Bisections of the input box per bounded state.
const BISECTIONS: usize = 48;
/// Members of Θ (corners, with the midpoint) and of `W` (corners) used.
const THETA_MEMBERS: usize = 8;
const W_MEMBERS: usize = 4;

/// The refusal of a family whose rise no input removes exceeds `η`,
/// located at the family in the document: what is proven is that no
/// controller meets the engine's bound with this barrier, not that no
/// controller keeps the plant safe.
pub fn refusal(irreducible: &Irreducible, job: &Job) -> Vec<Problem> {
    if !irreducible.impossible {
        return Vec::new();
    }
    let parameters = job.model().target.as_ref().is_some_and(|t| t.p() > 0);
    let path = match (parameters, job.spec().target.disturbance.is_some()) {
        (true, true) => "/target",
        (false, true) => "/target/disturbance",
        _ => "/target/dynamics",
    };
    vec![Problem {
        path: path.into(),
        message: format!(
            "no controller can meet the engine's bound for this family: at x = {:?} (in R), whatever the input in the input set, some member raises B at least {:.6e} above the source's next state, which is more than eta = {:.6e} allows (the irreducible mismatch is at least {:.6e}, against eta/L_B = {:.6e}). This is a limit of the bound with this barrier, not a proof that no controller keeps the plant safe. Narrow the tolerances or the disturbance.",
            irreducible.rise_at,
            irreducible.rise.unwrap_or(f64::NAN),
            irreducible.eta,
            irreducible.mismatch,
            irreducible.allowance
        ),
    }]
}

/// The members examined: corners of Θ with its midpoint, times corners of `W`.
fn members(family: &Family, w: Option<&BoxN>, rng: &mut ChaCha8Rng) -> Vec<(Vec<f64>, Vec<f64>)> {
    let mut thetas = family.corners(THETA_MEMBERS - 1, rng);
    thetas.push(family.nominal());
    thetas.dedup();
    let ws: Vec<Vec<f64>> = match w {
        None => vec![vec![0.0; family.n()]],
        Some(w) if w.dim() < 3 => (0..1usize << w.dim()).map(|k| w.vertex(k)).collect(),
        Some(w) => (0..W_MEMBERS)
            .map(|_| rng.random_range(0..1usize << w.dim().min(62)))
            .map(|k| w.vertex(k))
            .collect(),
    };
    thetas
        .iter()
        .flat_map(|t| ws.iter().map(move |w| (t.clone(), w.clone())))
        .collect()
}

/// What one state needs: its next state under the source, that
/// enclosed, and an upper bound of `B` there.
struct State {
    x: Vec<f64>,
    next: Vec<Interval>,
    b_next: f64,
}

struct Search<'a> {
    job: &'a Job,
    family: &'a Family,
    members: Vec<(Vec<f64>, Vec<f64>)>,
}

impl Search<'_> {
    /// Point estimates of `μ(x)` and `ρ(x)` on a grid of inputs.
    fn estimate(&self, s: &State, inputs: &[Vec<f64>]) -> (f64, f64) {
        let n = self.job.n();
        let barrier = &self.job.model().barrier;
        let (mut mu, mut rho) = (f64::INFINITY, f64::INFINITY);
        let mut y = vec![0.0; n];
        for v in inputs {
            let xv: Vec<f64> = s.x.iter().chain(v).copied().collect();
            let (mut worst_mu, mut worst_rho) = (0.0f64, f64::NEG_INFINITY);
            for (theta, w) in &self.members {
                self.family.eval(&xv, theta, &mut y);
                let next: Vec<f64> = y.iter().zip(w).map(|(a, b)| a + b).collect();
                let miss = (0..n)
                    .map(|r| (s.next[r].mid() - next[r]).abs())
                    .fold(0.0, f64::max);
                worst_mu = worst_mu.max(miss);
                worst_rho = worst_rho.max(barrier.value(&next) - s.b_next);
            }
            mu = mu.min(worst_mu);
            rho = rho.min(worst_rho);
        }
        (mu, rho)
    }

    /// Lower bounds of `μ` and `ρ` over the inputs `V` at state `s`.
    fn lower(&self, s: &State, v: &BoxN) -> (f64, f64) {
        let n = self.job.n();
        let barrier = &self.job.model().barrier;
        let mut xv: Vec<Interval> = s.x.iter().map(|x| Interval::point(*x)).collect();
        xv.extend(v.intervals());
        let (mut mu, mut rho) = (0.0f64, f64::NEG_INFINITY);
        let mut y = vec![Interval::ZERO; n];
        let mut grad = vec![Interval::ZERO; n];
        for (theta, w) in &self.members {
            if self.family.enclose_member(&xv, theta, &mut y).is_err() {
                continue;
            }
            let next: Vec<Interval> = y
                .iter()
                .zip(w)
                .map(|(a, b)| *a + Interval::point(*b))
                .collect();
            for r in 0..n {
                let miss = s.next[r] - next[r];
                let mig = if miss.contains_zero() {
                    0.0
                } else {
                    miss.lo().abs().min(miss.hi().abs())
                };
                mu = mu.max(mig);
            }
            let value = match barrier {
                crate::engine::model::system::Barrier::Expr(_) => barrier.enclose_value(&next),
                _ => barrier.enclose_gradient(&next, &mut grad, &mut EncloseWs::default()),
            };
            if let Ok(b) = value {
                rho = rho.max(sum_down(&[b.lo(), -s.b_next]));
            }
        }
        (mu, rho)
    }

    /// Branch and bound over `Û` for the smallest lower bound of `pick`.
    fn min_over_inputs(&self, s: &State, pick: fn((f64, f64)) -> f64) -> f64 {
        let input = self.job.target_input();
        let mut heap = BinaryHeap::new();
        heap.push(Node {
            value: pick(self.lower(s, input)),
            b: input.clone(),
        });
        for _ in 0..BISECTIONS {
            let Some(top) = heap.pop() else { break };
            let (l, r) = top.b.bisect();
            for c in [l, r] {
                heap.push(Node {
                    value: pick(self.lower(s, &c)).max(top.value),
                    b: c,
                });
            }
        }
        heap.peek().map_or(f64::NEG_INFINITY, |n| n.value)
    }
}

/// A box of inputs by its lower bound, smallest first.
struct Node {
    value: f64,
    b: BoxN,
}

impl PartialEq for Node {
    fn eq(&self, o: &Self) -> bool {
        self.value.total_cmp(&o.value) == Ordering::Equal
    }
}
impl Eq for Node {}
impl PartialOrd for Node {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Node {
    fn cmp(&self, o: &Self) -> Ordering {
        o.value.total_cmp(&self.value)
    }
}

/// The grid of inputs a screened state is estimated on.
fn input_grid(input: &BoxN, rng: &mut ChaCha8Rng) -> Vec<Vec<f64>> {
    let mh = input.dim();
    let per: usize = match mh {
        1 => 33,
        2 => 9,
        _ => 0,
    };
    if per == 0 {
        return (0..64)
            .map(|_| {
                (0..mh)
                    .map(|j| rng.random_range(input.lo[j]..=input.hi[j]))
                    .collect()
            })
            .collect();
    }
    let at = |j: usize, i: usize| {
        input.lo[j] + (input.hi[j] - input.lo[j]) * i as f64 / (per - 1) as f64
    };
    (0..per.pow(mh as u32))
        .map(|k| {
            (0..mh)
                .map(|j| at(j, k / per.pow(j as u32) % per))
                .collect()
        })
        .collect()
}

/// The irreducible mismatch of the job's family under disturbance `w`, or
/// `None` for one plant without a disturbance (nothing to report) or a
/// simulated target.
pub fn irreducible(job: &Job, cert: &Certifier, w: Option<&BoxN>) -> Option<Irreducible> {
    let family = cert.target.known()?;
    if family.p() == 0 && w.is_none() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(job.spec().training.seed ^ 0x1ee7_f00d);
    let search = Search {
        job,
        family,
        members: members(family, w, &mut rng),
    };
    let states = screened_states(job, cert, &mut rng);
    let inputs = input_grid(job.target_input(), &mut rng);
    let mut estimates: Vec<(f64, f64, usize)> = states
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let (mu, rho) = search.estimate(s, &inputs);
            (mu, rho, k)
        })
        .collect();
    let mut chosen = Vec::new();
    estimates.sort_by(|a, b| b.1.total_cmp(&a.1));
    chosen.extend(estimates.iter().take(BOUNDED).map(|e| e.2));
    estimates.sort_by(|a, b| b.0.total_cmp(&a.0));
    chosen.extend(estimates.iter().take(BOUNDED).map(|e| e.2));
    chosen.sort_unstable();
    chosen.dedup();
    let eta = job.spec().barrier.eta;
    let mut out = Irreducible {
        mismatch: 0.0,
        mismatch_at: Vec::new(),
        rise: None,
        rise_at: Vec::new(),
        eta,
        allowance: eta / cert.l_b.value.get(),
        members: search.members.len(),
        states: chosen.len(),
        impossible: false,
    };
    for k in chosen {
        let s = &states[k];
        let mu = search.min_over_inputs(s, |(mu, _)| mu);
        let rho = search.min_over_inputs(s, |(_, rho)| rho);
        if mu > out.mismatch {
            out.mismatch = mu;
            out.mismatch_at.clone_from(&s.x);
        }
        if rho.is_finite() && out.rise.is_none_or(|r| rho > r) {
            out.rise = Some(rho);
            out.rise_at.clone_from(&s.x);
        }
    }
    out.impossible = out.rise.is_some_and(|r| r >= eta);
    Some(out)
}

/// Random relevant centres that provably lie in `R` (for the sublevel
/// region: `B ≤ 0` on the point's enclosure), with their source next states.
fn screened_states(job: &Job, cert: &Certifier, rng: &mut ChaCha8Rng) -> Vec<State> {
    let (n, m) = (job.n(), job.m_source());
    let model = job.model();
    let point = PointErrors::new(job, cert.consts);
    let mut x = vec![0.0; n];
    let mut xu = vec![0.0; n + m];
    let mut f = vec![0.0; n];
    let mut grad = vec![Interval::ZERO; n];
    let mut ws = EncloseWs::default();
    let bound_of = |b: &[Interval], grad: &mut [Interval], ws: &mut EncloseWs| match &model.barrier
    {
        crate::engine::model::system::Barrier::Expr(_) => model.barrier.enclose_value(b),
        _ => model.barrier.enclose_gradient(b, grad, ws),
    };
    let mut out = Vec::new();
    for cell in cert.sample_cells(SCREENED, rng) {
        cert.grid.center(cell, &mut x);
        let at: Vec<Interval> = x.iter().map(|v| Interval::point(*v)).collect();
        if model.condition.region == Region::Sublevel
            && !bound_of(&at, &mut grad, &mut ws).is_ok_and(|b| b.hi() <= 0.0)
        {
            continue;
        }
        xu[..n].copy_from_slice(&x);
        model.controller.eval(&x, &mut xu[n..]);
        model.known_source().eval(&xu, &mut f);
        let next: Vec<Interval> = (0..n)
            .map(|r| Interval::centered(f[r], point.source[r]))
            .collect();
        let Ok(b) = bound_of(&next, &mut grad, &mut ws) else {
            continue;
        };
        out.push(State {
            x: x.clone(),
            next,
            b_next: b.hi(),
        });
    }
    out
}

/// What `check` reports of a job's family: Θ, `W` and the irreducible
/// mismatch (`None` for one plant without a disturbance).
pub fn report(
    job: &Job,
    consts: &crate::engine::verify::constants::Constants,
) -> Option<FamilyReport> {
    let model = job.model();
    let family = FamilyInfo::new(model.target.as_ref(), model.disturbance.as_ref());
    if family.is_single() {
        return None;
    }
    let cert = Certifier::new(job, consts);
    Some(FamilyReport {
        family,
        irreducible: irreducible(job, &cert, model.disturbance.as_ref()),
        robustness: None,
    })
}
