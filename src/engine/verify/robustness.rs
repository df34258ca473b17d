//! How far a certified controller holds (docs/design.md §9.4): the largest
//! scale `s` of the stated tolerances, `Θ_s = θ₀ + s·(Θ − θ₀)` and
//! `W_s = s·W`, for which a full local pass of the same network certifies.
//!
//! The families nest, so the truth is monotone in `s`, and bisection over
//! passes finds the edge; but each reported scale was certified by a pass
//! of its own (constants recomputed for its family), so the report never
//! rests on the bound being monotone. Each pass stops at its first failed
//! box: a failing scale costs little.

use std::sync::atomic::AtomicBool;

use crate::engine::model::family::scaled_disturbance;
use crate::engine::model::job::Job;
use crate::engine::nn::mlp::Mlp;
use crate::engine::verify::certificate::{Robustness, ScalePass};
use crate::engine::verify::certify::Certifier;
use crate::engine::verify::constants;
use crate::engine::verify::target::{Source, Target};

/// The largest scale searched above the stated tolerances.
pub const MAX_SCALE: f64 = 4.0;
/// Passes at most: the maximum first, then bisections.
const PASSES: usize = 5;

/// One pass at scale `s`: whether it certifies, its bound and boxes.
fn pass_at(job: &Job, khat: &Mlp, s: f64, cancel: &AtomicBool) -> ScalePass {
    let eta = job.spec().barrier.eta;
    let model = job.model();
    let family = model.target.as_ref().map(|f| f.scaled(s));
    let w = model.disturbance.as_ref().map(|w| scaled_disturbance(w, s));
    let failed = ScalePass {
        scale: s,
        certified: false,
        bound: None,
        boxes: 0,
    };
    let Some(family) = family.as_ref() else {
        return failed;
    };
    let Ok(consts) = constants::compute_for(
        job,
        (&Source::of(job.model(), None), &Target::Known(family)),
        w.as_ref(),
        cancel,
    ) else {
        return failed;
    };
    let cert = Certifier::for_family(job, &consts, Target::Known(family), w);
    let local = cert.local_pass(khat, true, cancel, &|_| {});
    let complete = local.failed == 0 && !local.aborted && local.cover_mismatch.is_none();
    ScalePass {
        scale: s,
        certified: complete && local.max_bound.is_below(eta),
        bound: crate::engine::verify::history::finite(local.max_bound.get()),
        boxes: local.boxes,
    }
}

/// The search: over `[1, MAX_SCALE]` when the stated family is certified
/// (`MAX_SCALE` tried first), else over `[0, 1]` (the share of the
/// tolerances the controller does hold for; the verdict is unchanged).
pub fn search(job: &Job, khat: &Mlp, certified: bool, cancel: &AtomicBool) -> Robustness {
    let (mut lo, mut hi) = if certified {
        (1.0, MAX_SCALE)
    } else {
        (0.0, 1.0)
    };
    let searched = [lo, hi];
    let mut found = if certified { Some(1.0) } else { None };
    let mut passes = Vec::new();
    let mut s = if certified { hi } else { lo };
    while passes.len() < PASSES {
        let p = pass_at(job, khat, s, cancel);
        if p.certified {
            lo = s;
            found = Some(found.map_or(s, |f: f64| f.max(s)));
        } else {
            hi = s;
        }
        passes.push(p);
        // The end tried first decides whether there is anything between.
        let done = if certified {
            lo == MAX_SCALE
        } else {
            found.is_none() || hi == 1.0 && lo == 1.0
        };
        if done {
            break;
        }
        s = 0.5 * (lo + hi);
    }
    let scale = found.unwrap_or(0.0);
    let statement = match found {
        Some(s) if s >= MAX_SCALE => {
            format!(
                "holds for every plant within {MAX_SCALE}× the stated tolerances (the largest scale searched)"
            )
        }
        Some(s) if s >= 1.0 => {
            format!("holds for every plant within {s}× the stated tolerances, not shown at {hi}×")
        }
        Some(s) => format!(
            "holds only within {s}× the stated tolerances (not for the family stated), not shown at {hi}×"
        ),
        None => "holds for no scale searched, not even the nominal plant alone".into(),
    };
    Robustness {
        scale,
        searched,
        passes,
        statement,
    }
}
