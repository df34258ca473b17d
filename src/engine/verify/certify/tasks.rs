//! The local pass's worker: boxes taken from a stack in batches, evaluated,
//! decided, and accepted, failed or split back onto the stack.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crate::engine::model::job::PART_LEAVES;
use crate::engine::nn::mlp::Mlp;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::map::MapRaster;
use crate::engine::verify::spread::Form;

use super::Certifier;
use super::decision::{
    BLOCK_ACCEPT, BoxFacts, Decision, Task, bisect_at, decide, grid_cells, split_block, split_dims,
};
use super::evaluation::{BoxEval, Scratch};
use super::result::{Leaf, LocalResult, WorstBox};

/// The shared state of one local pass.
pub(super) struct Pass<'p> {
    /// Set at the first failure when the pass only needs a yes or no.
    pub(super) stop: Option<&'p AtomicBool>,
    pub(super) cancel: &'p AtomicBool,
    pub(super) splits: &'p AtomicU64,
    pub(super) budget: u64,
    /// Record the leaves in a [`MapRaster`] (full passes only).
    pub(super) map: bool,
    /// What the finished parts of the pass found. Each part merges its
    /// result here when it is done; parts never nest (see
    /// [`Certifier::run_tasks`]), so the pass holds one result per core
    /// plus this one, whatever the number of cells or boxes.
    pub(super) results: std::sync::Mutex<LocalResult>,
}

impl Pass<'_> {
    pub(super) fn absorb(&self, part: LocalResult) {
        let mut all = self.results.lock().unwrap_or_else(|e| e.into_inner());
        *all = std::mem::take(&mut *all).merge(part);
    }

    pub(super) fn result(self) -> LocalResult {
        self.results.into_inner().unwrap_or_else(|e| e.into_inner())
    }
}

impl Certifier<'_> {
    pub(super) fn task_box(&self, t: &Task) -> BoxN {
        match &t.sub {
            Some((b, _)) => b.clone(),
            None => self.grid.block(&t.lo_idx, &t.hi_idx),
        }
    }

    /// Run the local bound depth-first from the given tasks and merge what
    /// it finds into `pass.results`. With `stop`, any failure aborts the
    /// whole pass early (used during training). Work handed to other cores
    /// is spawned into `scope`, not joined: a joined half would wait in this
    /// frame, and in a deeply refined region the frames (each with its
    /// result and scratch) nested until the stack overflowed.
    pub(super) fn run_tasks<'s>(
        &'s self,
        khat: &'s Mlp,
        tasks: Vec<Task>,
        pass: &'s Pass,
        scope: &rayon::Scope<'s>,
    ) {
        let (stop, cancel) = (pass.stop, pass.cancel);
        let mut res = LocalResult::default();
        let mut s = Scratch::new();
        let mut stack = tasks;
        let mut grad = Vec::new();
        while !stack.is_empty() {
            if cancel.load(Ordering::Relaxed)
                || stop.is_some_and(|s| s.load(Ordering::Relaxed))
                || self.target.failed()
            {
                res.aborted = true;
                break;
            }
            // A deeply refined cell must not pin one core: hand half of a
            // large stack to rayon, which runs it on this core after this part
            // unless an idle core takes it first.
            if stack.len() >= 4 * self.batch {
                let half = stack.split_off(stack.len() / 2);
                scope.spawn(move |scope| self.run_tasks(khat, half, pass, scope));
            }
            let take = stack.len().min(self.batch);
            let batch: Vec<Task> = stack.split_off(stack.len() - take);
            let (kept, boxes) = self.relevant_tasks(batch, &mut res, &mut grad);
            if boxes.is_empty() {
                continue;
            }
            res.boxes += boxes.len() as u64;
            let evals = self.evaluate(khat, &boxes, &mut s);
            for ((t, b), ev) in kept.into_iter().zip(boxes).zip(evals) {
                self.settle((t, b, ev), pass, &mut res, &mut stack, &mut grad);
            }
        }
        pass.absorb(res);
    }

    /// The tasks of `batch` whose boxes may meet `R`, with the boxes they
    /// are bounded over (see [`Certifier::region_box`]); the others' cells
    /// are decided (irrelevant).
    fn relevant_tasks(
        &self,
        batch: Vec<Task>,
        res: &mut LocalResult,
        grad: &mut Vec<f64>,
    ) -> (Vec<Task>, Vec<BoxN>) {
        let mut boxes = Vec::with_capacity(batch.len());
        let mut kept = Vec::with_capacity(batch.len());
        for t in batch {
            let b = self.task_box(&t);
            let c = b.center();
            let r = b.radius_about(&c);
            match self
                .relevant(&c, &r, grad)
                .then(|| self.region_box(b))
                .flatten()
            {
                Some(b) => {
                    boxes.push(b);
                    kept.push(t);
                }
                None => res.cells_decided += grid_cells(&t),
            }
        }
        (kept, boxes)
    }

    /// What becomes of an evaluated box: accepted into `res`, split or
    /// bisected onto `stack`, or a failed leaf.
    fn settle(
        &self,
        (t, b, ev): (Task, BoxN, BoxEval),
        pass: &Pass,
        res: &mut LocalResult,
        stack: &mut Vec<Task>,
        grad: &mut Vec<f64>,
    ) {
        let eta = self.job.spec().barrier.eta;
        let depth = t.sub.as_ref().map(|(_, d)| *d).unwrap_or(0);
        if res.by_depth.len() <= depth as usize {
            res.by_depth.resize(depth as usize + 1, 0);
        }
        res.by_depth[depth as usize] += 1;
        res.affine_decided += u64::from(ev.form == Form::Affine);
        res.backward_decided += u64::from(ev.form == Form::Backward);
        let facts = BoxFacts {
            is_block: t.sub.is_none() && t.lo_idx != t.hi_idx,
            depth,
            max_depth: self.max_bisections,
            bound: ev.bound,
            centre_bound: ev.centre_bound,
            centre_in_region: ev.centre_bound.is_below(eta)
                || self.relevant(&b.center(), &vec![0.0; b.dim()], grad),
            next_ok: ev.next_ok,
            eta,
        };
        let mut decision = decide(facts);
        // Bisections below cell size draw on the budget; past it a
        // failing box is a failed leaf as it is: its δ still bounds
        // ‖d‖ on it, so the bound stays sound.
        if decision == Decision::Bisect
            && pass.splits.fetch_add(1, Ordering::Relaxed) >= pass.budget
        {
            res.budget_exhausted = true;
            decision = Decision::Fail;
        }
        let (delta, bound) = (ev.delta, ev.bound);
        if decision != Decision::SplitBlock {
            res.cells_decided += grid_cells(&t);
        }
        match decision {
            Decision::Accept => {
                if pass.map {
                    self.map_of(res)
                        .accept(&self.map_frame, &b, bound.get() / eta);
                }
                res.note_worst(WorstBox {
                    b: b.clone(),
                    delta,
                    bound,
                });
                res.max_bound = res.max_bound.max(bound);
                res.keep_leaf(Leaf {
                    bound,
                    delta,
                    split: ev.split,
                    b,
                });
                if res.top.len() >= PART_LEAVES {
                    pass.absorb(std::mem::take(res));
                }
            }
            Decision::SplitBlock => {
                let dims = split_dims(
                    &t.lo_idx,
                    &t.hi_idx,
                    &ev.contribution,
                    (ev.delta, ev.bound),
                    BLOCK_ACCEPT * eta,
                );
                stack.extend(split_block(&t, &dims));
            }
            Decision::Bisect => {
                res.refined += 1;
                res.cells_refined += u64::from(depth == 0);
                let (lo, hi) = bisect_at(&b, ev.split);
                stack.extend([lo, hi].map(|c| Task {
                    lo_idx: t.lo_idx.clone(),
                    hi_idx: t.hi_idx.clone(),
                    sub: Some((c, depth + 1)),
                }));
            }
            Decision::Fail => {
                if pass.map {
                    self.map_of(res).fail(&self.map_frame, &b, bound.get(), eta);
                }
                res.failed += 1;
                res.next_failed += u64::from(!ev.next_ok);
                res.failed_at_centre +=
                    u64::from(!ev.centre_bound.is_below(eta) && facts.centre_in_region);
                res.max_bound = res.max_bound.max(bound);
                res.note_worst(WorstBox { b, delta, bound });
                if let Some(stop) = pass.stop {
                    stop.store(true, Ordering::Relaxed);
                }
            }
        }
    }

    fn map_of<'r>(&self, res: &'r mut LocalResult) -> &'r mut MapRaster {
        res.map
            .get_or_insert_with(|| MapRaster::new(&self.map_frame))
    }
}
