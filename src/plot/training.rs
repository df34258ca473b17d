//! The training curve: loss, `E` and the bound at each certificate check
//! against iterations, with η as a line, on a log scale, and the
//! certificate's final bound at the last iteration: tightening after the
//! last check can lower it by orders of magnitude, and it is the bound
//! the certificate states.

use plotters::prelude::*;

use crate::engine::Certificate;
use crate::plot::{FONT, PlotError, render, text};

const LOSS: RGBColor = RGBColor(120, 120, 120);
const E: RGBColor = RGBColor(0, 110, 200);
const BOUND: RGBColor = RGBColor(200, 0, 90);
const ETA: RGBColor = RGBColor(0, 0, 0);
const FINAL: RGBColor = RGBColor(120, 0, 160);

/// The series and their colours (also what the SVG test looks for).
pub const SERIES: [&str; 4] = ["loss", "E", "bound", "η"];

/// The legend's text for the certificate's own bound.
pub fn final_label(bound: f64) -> String {
    format!("final bound {bound:.2e} (certificate)")
}

pub fn draw(certificate: &Certificate) -> Result<String, PlotError> {
    let history = &certificate.history;
    let eta = certificate.eta;
    let last = history.last().map_or(1, |p| p.iteration.max(1));
    let positive = |v: f64| (v > 0.0 && v.is_finite()).then_some(v);
    let final_bound = positive(certificate.bound);
    let values = history
        .iter()
        .flat_map(|p| {
            [
                p.loss.and_then(positive),
                p.e.and_then(positive),
                p.bound.and_then(positive),
            ]
        })
        .flatten()
        .chain([eta])
        .chain(final_bound);
    let (lo, hi) = values.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    render("training", |root| {
        let caption = if history.is_empty() {
            "Training: no history in this certificate".to_string()
        } else {
            format!("Training: {} certificate checks", history.len())
        };
        let mut chart = ChartBuilder::on(root)
            .caption(caption, (FONT, 16))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(70)
            .build_cartesian_2d(0u64..last, (lo / 2.0..hi * 2.0).log_scale())
            .map_err(text)?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .y_desc("value (log scale)")
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .label_style((FONT, 15))
            .draw()
            .map_err(text)?;
        let loss = history
            .iter()
            .filter_map(|p| Some((p.iteration, p.loss.and_then(positive)?)));
        let e = history
            .iter()
            .filter_map(|p| Some((p.iteration, p.e.and_then(positive)?)));
        let bound = history
            .iter()
            .filter_map(|p| Some((p.iteration, p.bound.and_then(positive)?)));
        let series: [(Vec<(u64, f64)>, RGBColor); 4] = [
            (loss.collect(), LOSS),
            (e.collect(), E),
            (bound.collect(), BOUND),
            (vec![(0, eta), (last, eta)], ETA),
        ];
        for (name, (points, colour)) in SERIES.iter().zip(series) {
            let marks = points.clone();
            chart
                .draw_series(LineSeries::new(points, colour.stroke_width(2)))
                .map_err(text)?
                .label(*name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 14, y)], colour.stroke_width(2))
                });
            if *name != "η" {
                chart
                    .draw_series(
                        marks
                            .into_iter()
                            .map(|p| Circle::new(p, 3, colour.filled())),
                    )
                    .map_err(text)?;
            }
        }
        if let Some(bound) = final_bound {
            chart
                .draw_series([TriangleMarker::new((last, bound), 7, FINAL.filled())])
                .map_err(text)?
                .label(final_label(bound))
                .legend(|(x, y)| TriangleMarker::new((x + 7, y), 6, FINAL.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 14))
            .draw()
            .map_err(text)?;
        Ok(())
    })
}
