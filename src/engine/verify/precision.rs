//! Rounding bounds of the point values that enter a certificate.
//!
//! Every f64 point value that a bound or a pass/fail decision uses —
//! `f(x_c, k(x_c))`, `f̂(x_c, k̂(x_c))`, `B(x_c)`, `B(f(x_c))` — is enclosed by
//! adding a bound on its rounding error that holds over the whole box its
//! points come from. The bounds are computed once per job (once per network
//! for `k̂`) by a forward error analysis over the box, so the batched f64
//! passes keep their speed; see `Program::rounding_bound`, `Mlp::rounding_bound`.

use crate::engine::model::family::Family;
use crate::engine::model::job::Job;
use crate::engine::nn::mlp::Mlp;
use crate::engine::num::interval::{Interval, mul_up, sum_up};
use crate::engine::num::sets::BoxN;
use crate::engine::verify::constants::Constants;

#[derive(Debug, Clone)]
pub struct PointErrors {
    /// Per row of `f` over `X × U`, with the rounding of `k(x)` carried
    /// through `L_u`.
    pub source: Vec<f64>,
    /// Per row of `f̂` over `X × Û` (at the computed `k̂(x)`, which lies in `Û`).
    pub target: Vec<f64>,
    /// `B` over the state set.
    pub barrier: f64,
    /// `B` over the hull of next states, widened by their own rounding.
    pub barrier_next: f64,
}

/// `a·b` rounded up, with `a·0 = 0` even for an unbounded `a`.
fn times(a: f64, b: f64) -> f64 {
    if b == 0.0 { 0.0 } else { mul_up(a, b) }
}

fn or_unbounded<T>(r: Result<T, crate::engine::expr::DomainError>, unbounded: T) -> T {
    r.unwrap_or(unbounded)
}

impl PointErrors {
    pub fn new(job: &Job, consts: &Constants) -> PointErrors {
        Self::for_target(job, consts, job.model().target.as_ref())
    }

    /// For the family `target` (a scaled one in the robustness search):
    /// its rows' rounding over `X × Û × Θ`.
    pub fn for_target(job: &Job, consts: &Constants, target: Option<&Family>) -> PointErrors {
        let model = job.model();
        let x = job.state().intervals();
        let xu = job.state().product(job.source_input()).intervals();
        let xv = job.state().product(job.target_input()).intervals();
        let n = job.n();
        let k_err = or_unbounded(model.controller.rounding_bound(&x), f64::INFINITY);
        let k_effect = times(consts.l_u.value.get(), k_err);
        // A simulator's answer is the system by definition: it has no
        // rounding to bound (the rounding of `k(x)` still enters through `L_u`).
        let own = match &model.source {
            Some(known) => or_unbounded(known.rounding_bound(&xu), vec![f64::INFINITY; n]),
            None => vec![0.0; n],
        };
        let source: Vec<f64> = own.into_iter().map(|e| sum_up(&[e, k_effect])).collect();
        let target = match target {
            Some(known) => or_unbounded(known.rounding_bound(&xv), vec![f64::INFINITY; n]),
            None => vec![0.0; n],
        };
        let reach = source.iter().copied().fold(0.0, f64::max);
        let next = widen(&consts.hull, reach);
        PointErrors {
            barrier: or_unbounded(model.barrier.rounding_bound(&x), f64::INFINITY),
            barrier_next: or_unbounded(model.barrier.rounding_bound(&next), f64::INFINITY),
            source,
            target,
        }
    }

    /// Twice `L_û` times the rounding bound of `k̂` over the state set (see
    /// `Certifier::mismatch_at` for why twice).
    pub fn khat(&self, khat: &Mlp, state: &BoxN, l_uh: f64) -> f64 {
        times(2.0 * l_uh, khat.rounding_bound(&state.intervals()))
    }
}

fn widen(b: &BoxN, e: f64) -> Vec<Interval> {
    b.intervals()
        .into_iter()
        .map(|i| {
            if e.is_finite() {
                Interval::new((i.lo() - e).next_down(), (i.hi() + e).next_up())
            } else {
                Interval::ENTIRE
            }
        })
        .collect()
}
