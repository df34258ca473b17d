//! After the verdict: the worst accepted leaves bisected again until the
//! reported maximum stops falling (docs/design.md §1.4).

use std::sync::atomic::{AtomicBool, Ordering};

use crate::engine::nn::mlp::Mlp;
use crate::engine::num::bound::Bound;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::certificate::{Tightening, TighteningStop};
use crate::engine::verify::tightening::{StallRule, tightening_effort};

use super::BATCH;
use super::Certifier;
use super::decision::bisect_at;
use super::evaluation::Scratch;
use super::result::{Leaf, LocalResult, WorstBox};

/// Boxes tightening may evaluate for a simulated target.
const SIMULATED_TIGHTENING_BOXES: u64 = 65_536;

impl Certifier<'_> {
    /// After the verdict, bisect the worst accepted leaves to bring the
    /// reported bound down to what the network really does: acceptance
    /// stops refining a box as soon as it is below its threshold (half of η
    /// for blocks, 97 % for cells), so without this the reported bound sits
    /// at those thresholds, not at the truth. A child's bound is the smaller
    /// of its own and its parent's (both hold on it), so the maximum never
    /// rises; the leaves still partition the region, so the result is as
    /// sound as the pass. Stops when the reported maximum stopped falling
    /// ([`StallRule`]: by less than 1 % over the second half of the effort,
    /// after a fixed minimum), at the budget (a few times the pass's own
    /// boxes, [`tightening_effort`]), or when the unkept leaves decide.
    pub fn tighten(&self, khat: &Mlp, res: &mut LocalResult, cancel: &AtomicBool) -> Tightening {
        let started = std::time::Instant::now();
        let mut heap: std::collections::BinaryHeap<Leaf> = std::mem::take(&mut res.top).into();
        let floor = res.rest_worst.as_ref().map_or(Bound::ZERO, |l| l.bound);
        // Through a simulator every box is a simulated state: tightening
        // (which only sharpens the reported bound, never the verdict) gets a
        // fixed share there instead of a third of the split budget.
        let budget = match self.target.known() {
            Some(_) => Self::split_budget(khat) / 3,
            None => SIMULATED_TIGHTENING_BOXES,
        }
        .min(tightening_effort(res.boxes));
        let mut t = Tightening {
            before: res.max_bound.get(),
            ..Tightening::default()
        };
        let (mut s1, mut s2) = (Scratch::new(), Scratch::new());
        let mut stall = StallRule::new(t.before);
        let mut grad = Vec::new();
        t.stopped = loop {
            if cancel.load(Ordering::Relaxed) {
                break TighteningStop::Cancelled;
            }
            if t.boxes >= budget {
                break TighteningStop::Budget;
            }
            if heap.peek().is_none_or(|l| l.bound <= floor) {
                break TighteningStop::UnkeptLeaves;
            }
            // One batch of children per core.
            let mut parents = Vec::with_capacity(BATCH);
            while parents.len() < self.batch && heap.peek().is_some_and(|l| l.bound > floor) {
                parents.extend(heap.pop());
            }
            // A child that cannot meet R needs no bound, as in the pass;
            // keeping it would pin the maximum to states outside R.
            let (owners, children): (Vec<usize>, Vec<BoxN>) = parents
                .iter()
                .enumerate()
                .flat_map(|(i, p)| {
                    let (lo, hi) = bisect_at(&p.b, p.split);
                    [(i, lo), (i, hi)]
                })
                .filter(|(_, b)| self.box_relevant(b, &mut grad))
                .filter_map(|(i, b)| Some((i, self.region_box(b)?)))
                .unzip();
            let (first, second) = children.split_at(children.len().div_ceil(2));
            let (mut evals, rest) = rayon::join(
                || self.evaluate(khat, first, &mut s1),
                || self.evaluate(khat, second, &mut s2),
            );
            evals.extend(rest);
            t.boxes += children.len() as u64;
            t.bisections += parents.len() as u64;
            for ((owner, child), ev) in owners.into_iter().zip(children).zip(evals) {
                let parent = &parents[owner];
                let bound = ev.bound.min(parent.bound);
                heap.push(Leaf {
                    bound,
                    delta: ev.delta.min(parent.delta),
                    split: ev.split,
                    b: child,
                });
            }
            let top = heap.peek().map_or(floor, |l| l.bound.max(floor));
            if stall.stalled(t.boxes, top.get()) {
                break TighteningStop::StoppedFalling;
            }
        };
        let worst = match (heap.peek(), &res.rest_worst) {
            (Some(top), Some(rest)) if rest.bound > top.bound => rest,
            (Some(top), _) => top,
            (None, Some(rest)) => rest,
            (None, None) => return t,
        };
        res.max_bound = worst.bound;
        res.worst = Some(WorstBox {
            b: worst.b.clone(),
            delta: worst.delta,
            bound: worst.bound,
        });
        res.top = heap.into_vec();
        t.after = res.max_bound.get();
        t.seconds = started.elapsed().as_secs_f64();
        t
    }
}
