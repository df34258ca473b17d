//! The certification map: what the final local pass decided, where — kept
//! with the certificate so that a picture can show which part of the state
//! set is close to η and where a network fails.
//!
//! Its size is fixed whatever the number of cells: a raster of
//! [`MAP_PIXELS`]² pixels over two coordinates of the state set (the job's
//! `figures.axes`, `x1, x2` by default) (for more
//! than two dimensions the projection: each pixel holds the largest value
//! over all leaves whose projection meets it, the maximum over the other
//! coordinates) and at most [`MAP_FAILED_BOXES`] failed leaves.

use serde::{Deserialize, Serialize};

use crate::engine::num::sets::BoxN;

/// Pixels per side of the raster.
pub const MAP_PIXELS: usize = 64;
/// Failed leaves kept (the largest bounds); the raster counts all of them.
pub const MAP_FAILED_BOXES: usize = 256;

/// The stored map (certificate field `map`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CertificationMap {
    /// The two coordinates (0-based) the raster is drawn over.
    pub axes: [usize; 2],
    /// The state set's extent in those coordinates.
    pub lower: [f64; 2],
    pub upper: [f64; 2],
    pub columns: usize,
    pub rows: usize,
    /// Row by row from `lower[1]` up, each from `lower[0]` on: the largest
    /// bound ÷ η of the accepted leaves meeting the pixel, rounded up to
    /// 1/1000, as the pass accepted them (tightening lowers the worst ones
    /// further); `null` where no accepted leaf meets it (outside `R`).
    pub accepted: Vec<Option<f64>>,
    /// The number of failed leaves meeting each pixel, in the same order.
    pub failed: Vec<u32>,
    /// The failed leaves with the largest bounds, at most [`MAP_FAILED_BOXES`].
    pub failed_boxes: Vec<MapBox>,
    /// All failed leaves of the pass.
    pub failed_total: u64,
}

/// A leaf projected onto the map's two coordinates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapBox {
    pub lower: [f64; 2],
    pub upper: [f64; 2],
    /// Its bound ÷ η; `null` when the bound is unbounded or undefined.
    pub ratio: Option<f64>,
}

/// Where the raster lies: the state set's extent in the two coordinates.
#[derive(Debug, Clone)]
pub struct MapFrame {
    axes: [usize; 2],
    lower: [f64; 2],
    upper: [f64; 2],
    /// Pixels along each axis (1 along the second for a 1-D state).
    pixels: [usize; 2],
}

impl MapFrame {
    /// Over the two coordinates `axes` of the state set (`[0, 0]` for a 1-D
    /// state: one row of pixels along `x1`).
    pub fn new(state: &BoxN, axes: [usize; 2]) -> MapFrame {
        let [first, second] = axes;
        MapFrame {
            axes,
            lower: [state.lo[first], state.lo[second]],
            upper: [state.hi[first], state.hi[second]],
            pixels: [MAP_PIXELS, if first == second { 1 } else { MAP_PIXELS }],
        }
    }

    /// The pixels whose interior the box's projection meets on one axis.
    fn span(&self, k: usize, b: &BoxN) -> std::ops::Range<usize> {
        let (lo, hi) = (self.lower[k], self.upper[k]);
        let count = self.pixels[k];
        let scale = count as f64 / (hi - lo);
        let a = b.lo[self.axes[k]];
        let z = b.hi[self.axes[k]];
        let first = ((a - lo) * scale).floor().clamp(0.0, (count - 1) as f64) as usize;
        let last = (((z - lo) * scale).ceil() as usize).clamp(first + 1, count);
        first..last
    }

    fn project(&self, b: &BoxN) -> ([f64; 2], [f64; 2]) {
        let [i, j] = self.axes;
        ([b.lo[i], b.lo[j]], [b.hi[i], b.hi[j]])
    }
}

/// The map as one part of the pass builds it; parts merge.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MapRaster {
    /// `−∞` where no accepted leaf met the pixel.
    accepted: Vec<f64>,
    failed: Vec<u32>,
    failed_boxes: Vec<MapBox>,
    failed_total: u64,
}

/// A bound ÷ η for a picture: rounded up to 1/1000, unbounded as `None`.
fn display_ratio(bound: f64, eta: f64) -> Option<f64> {
    let ratio = bound / eta;
    ratio.is_finite().then(|| {
        let thousandths = (ratio * 1000.0).ceil();
        // The product may have rounded down onto an integer: never below the ratio.
        let rounded = thousandths / 1000.0;
        if rounded < ratio {
            (thousandths + 1.0) / 1000.0
        } else {
            rounded
        }
    })
}

/// Largest first, unbounded (`None`) before all.
fn worse_first(a: &MapBox, b: &MapBox) -> std::cmp::Ordering {
    let key = |m: &MapBox| m.ratio.unwrap_or(f64::INFINITY);
    key(b).total_cmp(&key(a))
}

impl MapRaster {
    pub fn new(frame: &MapFrame) -> MapRaster {
        let pixels = frame.pixels[0] * frame.pixels[1];
        MapRaster {
            accepted: vec![f64::NEG_INFINITY; pixels],
            failed: vec![0; pixels],
            failed_boxes: Vec::new(),
            failed_total: 0,
        }
    }

    fn for_pixels(frame: &MapFrame, b: &BoxN, mut visit: impl FnMut(usize)) {
        let columns = frame.pixels[0];
        for row in frame.span(1, b) {
            for column in frame.span(0, b) {
                visit(row * columns + column);
            }
        }
    }

    /// An accepted leaf with its bound ÷ η (finite: a leaf is accepted
    /// only with its bound below η).
    pub fn accept(&mut self, frame: &MapFrame, b: &BoxN, ratio: f64) {
        Self::for_pixels(frame, b, |p| {
            self.accepted[p] = self.accepted[p].max(ratio);
        });
    }

    pub fn fail(&mut self, frame: &MapFrame, b: &BoxN, bound: f64, eta: f64) {
        Self::for_pixels(frame, b, |p| self.failed[p] += 1);
        self.failed_total += 1;
        let (lower, upper) = frame.project(b);
        self.failed_boxes.push(MapBox {
            lower,
            upper,
            ratio: display_ratio(bound, eta),
        });
        if self.failed_boxes.len() >= 2 * MAP_FAILED_BOXES {
            self.keep_worst();
        }
    }

    fn keep_worst(&mut self) {
        self.failed_boxes.sort_by(worse_first);
        self.failed_boxes.truncate(MAP_FAILED_BOXES);
    }

    pub fn merge(&mut self, other: MapRaster) {
        for (a, b) in self.accepted.iter_mut().zip(other.accepted) {
            *a = a.max(b);
        }
        for (a, b) in self.failed.iter_mut().zip(other.failed) {
            *a += b;
        }
        self.failed_total += other.failed_total;
        self.failed_boxes.extend(other.failed_boxes);
        if self.failed_boxes.len() >= 2 * MAP_FAILED_BOXES {
            self.keep_worst();
        }
    }

    /// The stored form; accepted values are already ratios to η.
    pub fn finish(mut self, frame: &MapFrame) -> CertificationMap {
        self.keep_worst();
        CertificationMap {
            axes: frame.axes,
            lower: frame.lower,
            upper: frame.upper,
            columns: frame.pixels[0],
            rows: frame.pixels[1],
            accepted: self
                .accepted
                .iter()
                .map(|&r| (r > f64::NEG_INFINITY).then(|| display_ratio(r, 1.0))?)
                .collect(),
            failed: self.failed,
            failed_boxes: self.failed_boxes,
            failed_total: self.failed_total,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_square() -> MapFrame {
        MapFrame::new(
            &BoxN::new(vec![0.0, 0.0, -1.0], vec![1.0, 2.0, 1.0]),
            [0, 1],
        )
    }

    #[test]
    fn a_box_colours_exactly_the_pixels_it_meets_with_the_maximum() {
        let frame = unit_square();
        let mut raster = MapRaster::new(&frame);
        // The lower-left quarter in x1, x2, whatever x3.
        let quarter = BoxN::new(vec![0.0, 0.0, -1.0], vec![0.5, 1.0, 0.0]);
        raster.accept(&frame, &quarter, 0.25);
        raster.accept(
            &frame,
            &BoxN::new(vec![0.0, 0.0, 0.0], vec![0.5, 1.0, 1.0]),
            0.5,
        );
        let map = raster.finish(&frame);
        let coloured: Vec<usize> = (0..map.accepted.len())
            .filter(|&p| map.accepted[p].is_some())
            .collect();
        assert_eq!(coloured.len(), 32 * 32);
        assert!(coloured.iter().all(|p| p % 64 < 32 && p / 64 < 32));
        // The projection keeps the larger value over x3.
        assert_eq!(map.accepted[0], Some(0.5));
    }

    #[test]
    fn displayed_ratios_round_up_and_undefined_ones_are_unbounded() {
        assert_eq!(display_ratio(0.1234, 1.0), Some(0.124));
        assert_eq!(display_ratio(0.5, 1.0), Some(0.5));
        assert_eq!(display_ratio(f64::NAN, 1.0), None);
        assert_eq!(display_ratio(1.0, 0.0), None);
        for k in 1..100_000 {
            let ratio = k as f64 / 99_991.0;
            assert!(display_ratio(ratio, 1.0).unwrap() >= ratio, "{ratio}");
        }
    }

    #[test]
    fn failed_boxes_are_capped_worst_first_and_all_counted() {
        let frame = unit_square();
        let (mut a, mut b) = (MapRaster::new(&frame), MapRaster::new(&frame));
        let cell = BoxN::new(vec![0.9, 1.9, 0.0], vec![1.0, 2.0, 0.1]);
        for k in 0..MAP_FAILED_BOXES {
            a.fail(&frame, &cell, 1.0 + k as f64, 1.0);
            b.fail(&frame, &cell, 1.0 + k as f64 + 0.5, 1.0);
        }
        b.fail(&frame, &cell, f64::INFINITY, 1.0);
        a.merge(b);
        let map = a.finish(&frame);
        assert_eq!(map.failed_total, 2 * MAP_FAILED_BOXES as u64 + 1);
        assert_eq!(map.failed_boxes.len(), MAP_FAILED_BOXES);
        assert_eq!(map.failed_boxes[0].ratio, None);
        assert_eq!(
            map.failed_boxes[1].ratio,
            Some(MAP_FAILED_BOXES as f64 + 0.5)
        );
        assert_eq!(*map.failed.last().unwrap(), 2 * MAP_FAILED_BOXES as u32 + 1);
    }
}
