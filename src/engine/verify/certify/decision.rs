//! What the local pass does with an evaluated box: the pure accept-or-split
//! decision (`decide`), and how a failing block or box is split
//! (docs/design.md §1.4).

use crate::engine::num::bound::Bound;
use crate::engine::num::sets::BoxN;

/// Blocks above cell level are accepted only with this fraction of η to
/// spare, so that the reported bound is not pressed against η by coarse boxes.
pub(super) const BLOCK_ACCEPT: f64 = 0.5;
/// Cells and sub-cells that may still be refined are accepted with this
/// fraction of η; only at the refinement limit does anything below η pass.
const CELL_ACCEPT: f64 = 0.97;

/// One box to evaluate: a block of cells (`depth = 0`) or a sub-cell.
#[derive(Debug, Clone)]
pub(super) struct Task {
    pub(super) lo_idx: Vec<u64>,
    pub(super) hi_idx: Vec<u64>,
    /// Geometric sub-box below cell size, with its refinement depth.
    pub(super) sub: Option<(BoxN, u32)>,
}

/// What the local pass does with an evaluated box (see [`decide`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Decision {
    /// A leaf: its bound is below its acceptance threshold.
    Accept,
    /// A block of cells that failed: split it into smaller blocks or cells.
    SplitBlock,
    /// A box at or below cell size that failed but may pass when bisected,
    /// if the split budget allows.
    Bisect,
    /// A failed leaf: no refinement can help, or none is allowed.
    Fail,
}

/// The facts about one evaluated box that decide what happens to it.
#[derive(Debug, Clone, Copy)]
pub(super) struct BoxFacts {
    /// A block of more than one cell (not yet below cell size).
    pub(super) is_block: bool,
    /// Bisections below cell size that made this box, and the most allowed.
    pub(super) depth: u32,
    pub(super) max_depth: u32,
    pub(super) bound: Bound,
    /// The bound of the box's centre point alone: a lower bound of the bound
    /// of every box that contains it.
    pub(super) centre_bound: Bound,
    /// The centre may lie in `R`. When it provably does not, a centre at η
    /// says nothing: the sub-box around it may drop out of `R`.
    pub(super) centre_in_region: bool,
    pub(super) next_ok: bool,
    pub(super) eta: f64,
}

/// Accept a box only with headroom left where it can still be refined, so
/// that coarse boxes do not press the reported bound against η; split a
/// failing block always (that work is bounded by the cell count); bisect a
/// failing smaller box while its centre alone stays below η or lies outside `R`.
pub(super) fn decide(f: BoxFacts) -> Decision {
    let can_bisect = f.depth < f.max_depth;
    let headroom = if f.is_block {
        BLOCK_ACCEPT
    } else if can_bisect {
        CELL_ACCEPT
    } else {
        1.0
    };
    if f.next_ok && f.bound.is_below(headroom * f.eta) {
        Decision::Accept
    } else if f.is_block {
        Decision::SplitBlock
    } else if can_bisect && (f.centre_bound.is_below(f.eta) || !f.centre_in_region) {
        Decision::Bisect
    } else {
        Decision::Fail
    }
}

/// Split a box in two halves along dimension `j`.
pub(super) fn bisect_at(b: &BoxN, j: usize) -> (BoxN, BoxN) {
    let m = 0.5 * b.lo[j] + 0.5 * b.hi[j];
    let mut lo = b.clone();
    let mut hi = b.clone();
    lo.hi[j] = m;
    hi.lo[j] = m;
    (lo, hi)
}

/// The dimensions along which a failing block of cells `lo..=hi` is halved.
/// Candidates are those with more than one cell, best first: by decreasing
/// term of `contribution` (the worst row's part per half-width, so halving
/// a width removes about half its term), then by more cells (where no term
/// tells, as when the box could not be enclosed), then by index, so that the
/// choice is deterministic. It takes the fewest leading ones whose halving
/// the terms predict brings the bound (taken as proportional to the worst
/// row's `delta`) below `target`: one where the best alone may do, all where
/// none can — a block that must go down to cells then gets there without
/// evaluating the blocks in between. This only chooses work: every child is
/// evaluated on its own box.
pub(super) fn split_dims(
    lo: &[u64],
    hi: &[u64],
    contribution: &[f64],
    (delta, bound): (f64, Bound),
    target: f64,
) -> Vec<usize> {
    let cells = |j: usize| hi[j] - lo[j] + 1;
    // A NaN term says nothing about where to split.
    let term = |j: usize| {
        contribution
            .get(j)
            .copied()
            .filter(|c| !c.is_nan())
            .unwrap_or(0.0)
    };
    let mut dims: Vec<usize> = (0..lo.len()).filter(|&j| cells(j) > 1).collect();
    dims.sort_by(|&a, &b| {
        term(b)
            .total_cmp(&term(a))
            .then(cells(b).cmp(&cells(a)))
            .then(a.cmp(&b))
    });
    let mut left = delta;
    for (k, &j) in dims.iter().enumerate() {
        left -= 0.5 * term(j);
        // An unbounded δ or bound predicts nothing (NaN): all dimensions.
        if bound.get() * (left / delta) < target {
            dims.truncate(k + 1);
            break;
        }
    }
    dims
}

/// The ε cells a task decides when it ends (accepted, failed, irrelevant or
/// bisected): all of a block's, none for a box below cell size (its cell
/// was counted when it was first bisected).
pub(super) fn grid_cells(t: &Task) -> u64 {
    if t.sub.is_some() {
        return 0;
    }
    t.lo_idx
        .iter()
        .zip(&t.hi_idx)
        .map(|(lo, hi)| hi - lo + 1)
        .product()
}

/// Split a block of cells in two along each of `dims` (by cells, so that
/// blocks stay aligned with the grid): the children partition its cells.
pub(super) fn split_block(t: &Task, dims: &[usize]) -> Vec<Task> {
    let mut out = vec![t.clone()];
    for &j in dims {
        let (lo, hi) = (t.lo_idx[j], t.hi_idx[j]);
        let mid = lo + (hi - lo + 1).div_ceil(2);
        out = out
            .into_iter()
            .flat_map(|c| {
                let (mut low, mut high) = (c.clone(), c);
                low.hi_idx[j] = mid - 1;
                high.lo_idx[j] = mid;
                [low, high]
            })
            .collect();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::{BoxFacts, Decision, Task, decide, split_block, split_dims};
    use crate::engine::num::bound::Bound;

    fn block(lo: &[u64], hi: &[u64]) -> Task {
        Task {
            lo_idx: lo.to_vec(),
            hi_idx: hi.to_vec(),
            sub: None,
        }
    }

    /// Every cell of `t`, as index vectors.
    fn cells(t: &Task) -> Vec<Vec<u64>> {
        let mut out = vec![vec![]];
        for (lo, hi) in t.lo_idx.iter().zip(&t.hi_idx) {
            out = out
                .into_iter()
                .flat_map(|c| {
                    (*lo..=*hi).map(move |i| {
                        let mut c = c.clone();
                        c.push(i);
                        c
                    })
                })
                .collect();
        }
        out
    }

    /// The children's cells, sorted, and whether each lies in the parent.
    fn partition(parent: &Task, children: &[Task]) {
        let mut split: Vec<Vec<u64>> = children.iter().flat_map(cells).collect();
        split.sort();
        let mut whole = cells(parent);
        whole.sort();
        assert_eq!(split, whole);
        assert!(children.iter().all(|c| c.sub.is_none()));
    }

    #[test]
    fn a_failing_block_splits_in_two_along_the_dimension_that_contributes_most() {
        let parent = block(&[4, 0, 8, 2], &[7, 0, 12, 3]);
        // Dimension 1 contributes most but has one cell; dimension 2 is next,
        // and halving it is predicted to bring 1.0 below 0.8.
        let terms = [0.1, 0.9, 0.5, 0.2];
        let dims = split_dims(
            &parent.lo_idx,
            &parent.hi_idx,
            &terms,
            (1.0, Bound::new(1.0)),
            0.8,
        );
        assert_eq!(dims, [2]);
        let children = split_block(&parent, &dims);
        assert_eq!(children.len(), 2);
        for c in &children {
            for j in [0, 1, 3] {
                assert_eq!(
                    (c.lo_idx[j], c.hi_idx[j]),
                    (parent.lo_idx[j], parent.hi_idx[j])
                );
            }
        }
        assert_eq!((children[0].lo_idx[2], children[0].hi_idx[2]), (8, 10));
        assert_eq!((children[1].lo_idx[2], children[1].hi_idx[2]), (11, 12));
        partition(&parent, &children);
        assert_eq!(cells(&parent).len(), 4 * 5 * 2);
    }

    #[test]
    fn a_block_that_one_halving_cannot_save_splits_along_more_dimensions() {
        let parent = block(&[4, 0, 8, 2], &[7, 0, 12, 3]);
        let terms = [0.1, 0.9, 0.5, 0.2];
        let (lo, hi) = (&parent.lo_idx, &parent.hi_idx);
        // 1.0 − 0.25 − 0.1 = 0.65 < 0.7: the two best.
        assert_eq!(
            split_dims(lo, hi, &terms, (1.0, Bound::new(1.0)), 0.7),
            [2, 3]
        );
        // Not even all three reach 0.5: all of them.
        let all = split_dims(lo, hi, &terms, (1.0, Bound::new(1.0)), 0.5);
        assert_eq!(all, [2, 3, 0]);
        let children = split_block(&parent, &all);
        assert_eq!(children.len(), 8);
        partition(&parent, &children);
        // An unbounded box predicts nothing: all of them.
        let unbounded = (f64::INFINITY, Bound::INFINITY);
        assert_eq!(split_dims(lo, hi, &terms, unbounded, 0.5).len(), 3);
    }

    #[test]
    fn a_block_without_a_deciding_term_splits_where_it_has_most_cells() {
        let (lo, hi) = ([0, 0, 0], [1, 5, 3]);
        let one = (1.0, Bound::new(0.1));
        assert_eq!(split_dims(&lo, &hi, &[0.0; 3], one, 0.5), [1]);
        assert_eq!(split_dims(&lo, &hi, &[f64::NAN, 0.0, 0.0], one, 0.5), [1]);
        assert_eq!(split_dims(&lo, &hi, &[1e-9, 0.0, 0.0], one, 0.5), [0]);
        assert_eq!(split_dims(&lo, &hi, &[], one, 0.5), [1]);
        assert_eq!(
            split_dims(&lo, &hi, &[0.0; 3], (1.0, Bound::new(1.0)), 0.5),
            [1, 2, 0]
        );
        assert!(split_dims(&[3, 3], &[3, 3], &[1.0, 2.0], one, 0.5).is_empty());
    }

    fn cell(bound: f64) -> BoxFacts {
        BoxFacts {
            is_block: false,
            depth: 0,
            max_depth: 8,
            bound: Bound::new(bound),
            centre_bound: Bound::new(0.1),
            centre_in_region: true,
            next_ok: true,
            eta: 1.0,
        }
    }

    #[test]
    fn a_box_is_accepted_only_below_its_headroom() {
        assert_eq!(decide(cell(0.96)), Decision::Accept);
        // Refinable: 3 % of η must be left.
        assert_eq!(decide(cell(0.98)), Decision::Bisect);
        let deepest = BoxFacts {
            depth: 8,
            ..cell(0.98)
        };
        assert_eq!(decide(deepest), Decision::Accept);
        assert_eq!(
            decide(BoxFacts {
                bound: Bound::new(1.0),
                ..deepest
            }),
            Decision::Fail
        );
        // A block needs half of η to spare, and always splits otherwise.
        let block = BoxFacts {
            is_block: true,
            ..cell(0.6)
        };
        assert_eq!(decide(block), Decision::SplitBlock);
        assert_eq!(
            decide(BoxFacts {
                bound: Bound::new(0.4),
                ..block
            }),
            Decision::Accept
        );
        assert_eq!(
            decide(BoxFacts {
                centre_bound: Bound::new(2.0),
                ..block
            }),
            Decision::SplitBlock
        );
    }

    #[test]
    fn a_box_is_never_accepted_when_its_bound_is_undefined_or_its_next_states_leave() {
        assert_eq!(decide(cell(f64::NAN)), Decision::Bisect);
        assert_eq!(
            decide(BoxFacts {
                depth: 8,
                ..cell(f64::NAN)
            }),
            Decision::Fail
        );
        assert_eq!(
            decide(BoxFacts {
                next_ok: false,
                ..cell(0.0)
            }),
            Decision::Bisect
        );
        let leaving = BoxFacts {
            next_ok: false,
            depth: 8,
            ..cell(0.0)
        };
        assert_eq!(decide(leaving), Decision::Fail);
    }

    #[test]
    fn a_box_whose_centre_reaches_eta_is_not_refined() {
        let hopeless = BoxFacts {
            centre_bound: Bound::new(1.0),
            ..cell(1.5)
        };
        assert_eq!(decide(hopeless), Decision::Fail);
        let undefined_centre = BoxFacts {
            centre_bound: Bound::new(f64::NAN),
            ..cell(1.5)
        };
        assert_eq!(decide(undefined_centre), Decision::Fail);
    }

    #[test]
    fn a_box_whose_centre_reaches_eta_outside_the_region_is_refined() {
        let outside = BoxFacts {
            centre_bound: Bound::new(1.0),
            centre_in_region: false,
            ..cell(1.5)
        };
        assert_eq!(decide(outside), Decision::Bisect);
        let at_the_limit = BoxFacts {
            depth: 8,
            ..outside
        };
        assert_eq!(decide(at_the_limit), Decision::Fail);
    }
}
