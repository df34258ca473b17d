//! The zero level set of a function on a plane, as line segments (marching
//! squares on a regular grid, linear interpolation along cell edges). This
//! is computation, not drawing: the segments are drawn by plotters.

/// A segment of the level set, in plane coordinates.
pub type Segment = [(f64, f64); 2];

/// Where `value` is zero on `[lower, upper]`, sampled on `steps × steps` cells.
pub fn zero_level(
    lower: [f64; 2],
    upper: [f64; 2],
    steps: usize,
    value: impl Fn(f64, f64) -> f64,
) -> Vec<Segment> {
    let at = |k: usize, i: usize| lower[k] + (upper[k] - lower[k]) * i as f64 / steps as f64;
    let grid: Vec<Vec<f64>> = (0..=steps)
        .map(|j| (0..=steps).map(|i| value(at(0, i), at(1, j))).collect())
        .collect();
    let mut segments = Vec::new();
    for j in 0..steps {
        for i in 0..steps {
            // Corners counter-clockwise from the lower left.
            let corners = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)];
            let crossings: Vec<(f64, f64)> = (0..4)
                .filter_map(|e| {
                    let (a, b) = (corners[e], corners[(e + 1) % 4]);
                    let (va, vb) = (grid[a.1][a.0], grid[b.1][b.0]);
                    ((va <= 0.0) != (vb <= 0.0)).then(|| {
                        let t = va / (va - vb);
                        let x = at(0, a.0) + t * (at(0, b.0) - at(0, a.0));
                        let y = at(1, a.1) + t * (at(1, b.1) - at(1, a.1));
                        (x, y)
                    })
                })
                .collect();
            // Two crossings: one segment; four (a saddle): two, paired in order.
            for pair in crossings.chunks_exact(2) {
                segments.push([pair[0], pair[1]]);
            }
        }
    }
    segments
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_unit_circle_is_found_on_the_circle() {
        let segments = zero_level([-2.0, -2.0], [2.0, 2.0], 40, |x, y| x * x + y * y - 1.0);
        assert!(segments.len() > 40);
        for (x, y) in segments.iter().flatten() {
            let r = (x * x + y * y).sqrt();
            assert!((r - 1.0).abs() < 0.02, "({x}, {y}) at radius {r}");
        }
        assert!(zero_level([2.0, 2.0], [3.0, 3.0], 10, |x, y| x * x + y * y - 1.0).is_empty());
    }
}
