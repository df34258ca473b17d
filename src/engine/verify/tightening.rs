//! When tightening (`Certifier::tighten`) stops for lack of progress.
//!
//! What tightening is for is the reported bound, the maximum over the
//! leaves, so that is what the rule watches — not single bisections, whose
//! worst child is often as bad as its parent while the maximum still falls
//! once the leaves near it are all refined. The window is geometric in the
//! effort (the second half of the boxes spent so far), so a plateau of many
//! leaves at the same bound gets as much effort again as it took to reach
//! it, and the rule is deterministic: it depends on box counts, not time.

/// Boxes tightening always may evaluate before the rule can stop it (about
/// 0.1 s of one core for a 2×64 network): below this the first rounds of a
/// plateau would end it.
pub const MIN_TIGHTENING_BOXES: u64 = 16_384;

/// Tightening stops when, over the second half of its effort, the reported
/// maximum fell by less than this fraction.
pub const STALL_FRACTION: f64 = 0.01;

/// Tightening evaluates at most this many times the boxes of the pass it
/// tightens: it sharpens the reported bound, never the verdict, so it costs
/// a few passes at most (on the drone the bound still falls ~7 % per
/// doubling of the effort after eight passes' worth, but slowly: 1.4× the
/// sampled supremum at four passes, 1.11× at eight, 1.03× at fifteen).
pub const PASSES_OF_EFFORT: u64 = 4;

/// The boxes tightening may evaluate after a pass that evaluated `pass_boxes`.
pub fn tightening_effort(pass_boxes: u64) -> u64 {
    pass_boxes
        .saturating_mul(PASSES_OF_EFFORT)
        .max(MIN_TIGHTENING_BOXES)
}

/// The reported maximum at past box counts, from half the current count on.
#[derive(Debug)]
pub struct StallRule {
    history: std::collections::VecDeque<(u64, f64)>,
}

impl StallRule {
    /// `start` is the maximum before any box was evaluated.
    pub fn new(start: f64) -> StallRule {
        StallRule {
            history: [(0, start)].into(),
        }
    }

    /// Records the maximum `top` after `boxes` boxes; true when at least
    /// [`MIN_TIGHTENING_BOXES`] were spent and `top` is above
    /// `(1 − STALL_FRACTION)` times the maximum at half of `boxes`.
    pub fn stalled(&mut self, boxes: u64, top: f64) -> bool {
        self.history.push_back((boxes, top));
        // Later calls look back to half of a larger count: older entries go.
        while self.history.len() > 1 && self.history[1].0 <= boxes / 2 {
            self.history.pop_front();
        }
        let then = self.history[0].1;
        boxes >= MIN_TIGHTENING_BOXES && top > then * (1.0 - STALL_FRACTION)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_effort_is_a_few_passes_but_never_below_the_minimum() {
        assert_eq!(tightening_effort(0), MIN_TIGHTENING_BOXES);
        assert_eq!(tightening_effort(35_000), 140_000);
        assert_eq!(tightening_effort(u64::MAX), u64::MAX);
    }

    #[test]
    fn a_maximum_that_keeps_falling_is_never_stalled() {
        let mut rule = StallRule::new(1.0);
        // 2 % fewer per 10 000 boxes: ~10 % per halving of the effort.
        for k in 1..=200u64 {
            assert!(!rule.stalled(k * 10_000, 0.98f64.powi(k as i32)), "k = {k}");
        }
    }

    #[test]
    fn a_flat_maximum_stops_only_after_the_minimum_effort() {
        let mut rule = StallRule::new(1.0);
        let mut boxes = 0;
        let stopped_at = loop {
            boxes += 128;
            if rule.stalled(boxes, 1.0) {
                break boxes;
            }
        };
        assert_eq!(stopped_at, MIN_TIGHTENING_BOXES);
    }

    #[test]
    fn a_plateau_gets_as_much_effort_again_as_it_took_to_reach() {
        // Falls to 0.5 by 100 000 boxes, then stays there: it stops when the
        // second half of the effort starts within 1 % of the plateau's value
        // (at 99 000, where the maximum is 0.505).
        let mut rule = StallRule::new(1.0);
        let mut boxes = 0;
        let stopped_at = loop {
            boxes += 1000;
            let top = if boxes < 100_000 {
                1.0 - boxes as f64 * 5e-6
            } else {
                0.5
            };
            if rule.stalled(boxes, top) {
                break boxes;
            }
        };
        assert!((196_000..=200_000).contains(&stopped_at), "{stopped_at}");
    }
}
