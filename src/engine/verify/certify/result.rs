//! What a local pass found: the largest bound, the worst box, the counts,
//! and the accepted leaves kept for tightening. It serialises so that a
//! shard certified elsewhere merges here exactly.

use crate::engine::num::bound::Bound;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::map::MapRaster;

// Accepted leaves kept per pass for tightening: the largest bounds, up to
// this many (twice as many between prunings); every other leaf's bound is
// at most that of `LocalResult::rest_worst`. The cost model counts them
// (`model::job::pass_bytes`).
use crate::engine::model::job::KEPT_LEAVES as TOP_LEAVES;

/// What the local pass found. It serialises (see `verify::shard::encode`)
/// so that a shard certified elsewhere merges here exactly.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct LocalResult {
    /// The largest barrier-side bound over the leaves: the `local` bound.
    pub max_bound: Bound,
    /// The leaf with the largest barrier-side bound.
    pub worst: Option<WorstBox>,
    pub failed: u64,
    /// Failed leaves whose next-state enclosure left `X`.
    pub next_failed: u64,
    /// Failed leaves whose centre, in `R`, alone reaches η (no refinement
    /// can help).
    pub failed_at_centre: u64,
    pub refined: u64,
    /// Cells of the ε grid that were bisected below cell size: with the
    /// boxes below cell size (`by_depth[1..]`), what the refinement of one
    /// cell costs (for a simulated target, one simulated state per box).
    #[serde(default)]
    pub cells_refined: u64,
    pub boxes: u64,
    pub aborted: bool,
    /// The split budget ran out, so some failures were not refined further.
    pub budget_exhausted: bool,
    /// Boxes evaluated per bisection depth below cell size (0: blocks and
    /// cells), and boxes whose worst row the affine form bounded: what the
    /// benchmark reports of where a pass spends its work (absent in shard
    /// results written before they were counted).
    #[serde(default)]
    pub by_depth: Vec<u64>,
    #[serde(default)]
    pub affine_decided: u64,
    /// Boxes whose worst row the backward form bounded.
    #[serde(default)]
    pub backward_decided: u64,
    /// Cells of the ε grid that the pass decided: counted once per block or
    /// cell that was accepted, failed, shown irrelevant or bisected below
    /// cell size (whose halves partition it by construction). A full pass
    /// that did not stop early must count every cell of the grid exactly
    /// once, or its blocks did not partition the grid (see
    /// [`Self::check_cover`]).
    #[serde(default)]
    pub cells_decided: u64,
    /// Set by [`Self::check_cover`] where the count is not the grid's:
    /// (decided, grid cells). Such a pass is never complete.
    #[serde(skip)]
    pub cover_mismatch: Option<(u64, u64)>,
    /// The accepted leaves with the largest bounds (see [`TOP_LEAVES`]).
    pub(super) top: Vec<Leaf>,
    /// The accepted leaf with the largest bound not in `top`.
    pub(super) rest_worst: Option<Leaf>,
    /// Where leaves were accepted and failed (full passes only).
    pub map: Option<MapRaster>,
}

/// The leaf with the largest bound a pass met, accepted or failed.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct WorstBox {
    pub b: BoxN,
    /// `‖d‖ ≤ delta` on the box.
    pub delta: f64,
    pub bound: Bound,
}

/// An accepted leaf of the local pass, kept for tightening.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Leaf {
    pub bound: Bound,
    pub delta: f64,
    /// The dimension whose bisection helps this box most.
    pub(super) split: usize,
    pub b: BoxN,
}

impl PartialEq for Leaf {
    fn eq(&self, o: &Self) -> bool {
        self.bound == o.bound
    }
}
impl Eq for Leaf {}
impl PartialOrd for Leaf {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Leaf {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.bound.cmp(&o.bound)
    }
}

impl LocalResult {
    pub(super) fn keep_leaf(&mut self, leaf: Leaf) {
        self.top.push(leaf);
        if self.top.len() >= 2 * TOP_LEAVES {
            self.prune_leaves();
        }
    }

    /// Keep the [`TOP_LEAVES`] largest, remembering the largest dropped.
    /// A finished pass prunes once more, so that which leaves it keeps does
    /// not depend on the order its parts merged in.
    pub(crate) fn prune_leaves(&mut self) {
        if self.top.len() <= TOP_LEAVES {
            return;
        }
        self.top
            .select_nth_unstable_by(TOP_LEAVES, |a, b| b.bound.cmp(&a.bound));
        for dropped in self.top.drain(TOP_LEAVES..) {
            if self
                .rest_worst
                .as_ref()
                .is_none_or(|w| dropped.bound > w.bound)
            {
                self.rest_worst = Some(dropped);
            }
        }
    }

    /// A full pass that ran to its end must have decided each of the
    /// grid's `cells` once; where it did not (a defect in how blocks are
    /// laid out or split, never a property of the controller), it is marked
    /// incomplete, so that it cannot certify.
    pub(crate) fn check_cover(&mut self, cells: u64) {
        if !self.aborted && self.cells_decided != cells {
            self.cover_mismatch = Some((self.cells_decided, cells));
            self.aborted = true;
        }
    }

    pub(super) fn note_worst(&mut self, w: WorstBox) {
        if self.worst.as_ref().is_none_or(|old| w.bound > old.bound) {
            self.worst = Some(w);
        }
    }

    pub(crate) fn merge(mut self, o: LocalResult) -> LocalResult {
        self.max_bound = self.max_bound.max(o.max_bound);
        if let Some(w) = o.worst {
            self.note_worst(w);
        }
        self.failed += o.failed;
        self.next_failed += o.next_failed;
        self.failed_at_centre += o.failed_at_centre;
        self.refined += o.refined;
        self.cells_refined += o.cells_refined;
        self.boxes += o.boxes;
        self.aborted |= o.aborted;
        self.budget_exhausted |= o.budget_exhausted;
        if self.by_depth.len() < o.by_depth.len() {
            self.by_depth.resize(o.by_depth.len(), 0);
        }
        for (a, b) in self.by_depth.iter_mut().zip(&o.by_depth) {
            *a += b;
        }
        self.affine_decided += o.affine_decided;
        self.backward_decided += o.backward_decided;
        self.cells_decided += o.cells_decided;
        self.top.extend(o.top);
        self.top.extend(o.rest_worst);
        // As in `keep_leaf`: prune at twice the kept count, so that merging
        // many small parts costs amortised O(1) per leaf.
        if self.top.len() >= 2 * TOP_LEAVES {
            self.prune_leaves();
        }
        self.map = match (self.map, o.map) {
            (Some(mut a), Some(b)) => {
                a.merge(b);
                Some(a)
            }
            (a, b) => a.or(b),
        };
        self
    }
}
