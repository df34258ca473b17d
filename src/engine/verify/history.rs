//! The training history: loss, `E` and the bound at every certificate
//! check, kept in checkpoints (so that a resumed job keeps its past) and in
//! the certificate. Bounded: past [`MAX_POINTS`] every other point is
//! dropped, so a long run keeps its whole span at half the resolution.

use serde::{Deserialize, Serialize};

/// Points kept at most.
pub const MAX_POINTS: usize = 512;

/// One certificate check during training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HistoryPoint {
    pub iteration: u64,
    /// The mini-batch loss of the last iteration (`null` before the first).
    pub loss: Option<f64>,
    /// `E` of the check (on the sample, or on all relevant cells when the
    /// check went on to the full passes).
    /// `null` where it is not finite (JSON has no infinity).
    #[serde(rename = "E")]
    pub e: Option<f64>,
    /// The check's bound on `B(f̂) − B(f)` (at least η where the sample
    /// failed); `null` where it is unbounded.
    pub bound: Option<f64>,
}

/// A number as the history keeps it: `None` unless finite.
pub fn finite(value: f64) -> Option<f64> {
    value.is_finite().then_some(value)
}

/// Append a point, halving the history when it is full (the newest point is
/// always kept).
pub fn record(history: &mut Vec<HistoryPoint>, point: HistoryPoint) {
    if history.len() >= MAX_POINTS {
        let mut index = 0;
        history.retain(|_| {
            index += 1;
            index % 2 == 1
        });
    }
    history.push(point);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_history_stays_bounded_and_keeps_its_span() {
        let mut history = Vec::new();
        for iteration in 0..10 * MAX_POINTS as u64 {
            record(
                &mut history,
                HistoryPoint {
                    iteration,
                    loss: None,
                    e: finite(0.0),
                    bound: finite(f64::INFINITY),
                },
            );
            assert!(history.len() <= MAX_POINTS);
        }
        assert_eq!(history[0].iteration, 0);
        assert_eq!(
            history.last().unwrap().iteration,
            10 * MAX_POINTS as u64 - 1
        );
        assert!(history.windows(2).all(|w| w[0].iteration < w[1].iteration));
    }
}
