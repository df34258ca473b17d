//! The state set (paper's Fig. 1): `X0`, `Xu` and the zero level set of `B`
//! on a plane, over the certification map coloured by bound ÷ η, with the
//! failed boxes and the worst box marked and a colour bar.

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use crate::engine::Certificate;
use crate::engine::CertificationMap;
use crate::engine::Job;
use crate::plot::{FONT, PlotError, Slice, contour, render, text};

/// Cells per side of the grid the level set is traced on.
const LEVEL_STEPS: usize = 160;
/// Width of the colour bar's area in pixels.
const BAR_WIDTH: u32 = 110;

const UNSAFE: RGBColor = RGBColor(120, 120, 120);
const INITIAL: RGBColor = RGBColor(0, 140, 60);
const LEVEL: RGBColor = RGBColor(20, 20, 200);
const FAILED: RGBColor = RGBColor(220, 0, 0);

pub(crate) type Chart<'a, 'b> =
    ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

pub fn draw(job: &Job, slice: &Slice, certificate: &Certificate) -> Result<String, PlotError> {
    render("state set", |root| {
        let (main, bar) = root.split_horizontally(crate::plot::SIZE.0 - BAR_WIDTH);
        let map_note = match &certificate.map {
            Some(_) => "map: max over the other coordinates".to_string(),
            None => "no map in this certificate".to_string(),
        };
        // A family's map holds for every member; the scale says how far.
        let robustness = certificate
            .family
            .as_ref()
            .and_then(|f| f.robustness.as_ref())
            .map_or(String::new(), |r| format!("; {}", r.statement));
        let caption = format!("State set{}; {map_note}{robustness}", slice.describe());
        let mut chart = plane_chart(&main, job, slice, caption)?;
        if let Some(map) = &certificate.map {
            draw_map(&mut chart, map)?;
        }
        draw_sets(&mut chart, job, slice)?;
        draw_level_set(&mut chart, job, slice)?;
        if let Some(map) = &certificate.map {
            draw_failures(&mut chart, map)?;
        }
        draw_worst(&mut chart, slice, certificate)?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 14))
            .draw()
            .map_err(text)?;
        if certificate.map.is_some() {
            colour_bar(&bar)?;
        }
        Ok(())
    })
}

/// A map pixel's rectangle in state coordinates.
fn pixel(map: &CertificationMap, p: usize) -> [(f64, f64); 2] {
    let (column, row) = (p % map.columns, p / map.columns);
    let w = (map.upper[0] - map.lower[0]) / map.columns as f64;
    let h = (map.upper[1] - map.lower[1]) / map.rows as f64;
    let x = map.lower[0] + column as f64 * w;
    let y = map.lower[1] + row as f64 * h;
    [(x, y), (x + w, y + h)]
}

/// The colour of a bound ÷ η below 1 (at or above it is a failure).
pub fn ratio_colour(ratio: f64) -> RGBColor {
    ViridisRGB.get_color(ratio.clamp(0.0, 1.0) as f32)
}

fn draw_map(chart: &mut Chart, map: &CertificationMap) -> Result<(), String> {
    let accepted =
        map.accepted.iter().enumerate().filter_map(|(p, r)| {
            r.map(|r| Rectangle::new(pixel(map, p), ratio_colour(r).filled()))
        });
    chart
        .draw_series(accepted)
        .map_err(text)?
        .label("accepted box (bound ÷ η)")
        .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], ratio_colour(0.5).filled()));
    let failed = (0..map.failed.len())
        .filter(|&p| map.failed[p] > 0)
        .map(|p| Rectangle::new(pixel(map, p), FAILED.mix(0.6).filled()));
    chart
        .draw_series(failed)
        .map_err(text)?
        .label(format!("failed boxes ({} in all)", map.failed_total))
        .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], FAILED.mix(0.6).filled()));
    Ok(())
}

fn draw_sets(chart: &mut Chart, job: &Job, slice: &Slice) -> Result<(), String> {
    let [i, j] = slice.axes;
    let unsafe_pieces = job.unsafe_set().pieces(job.state());
    let unsafe_boxes = unsafe_pieces
        .iter()
        .filter(|b| slice.meets(&b.lo, &b.hi))
        .map(|b| {
            Rectangle::new(
                [(b.lo[i], b.lo[j]), (b.hi[i], b.hi[j])],
                UNSAFE.mix(0.45).filled(),
            )
        });
    chart
        .draw_series(unsafe_boxes)
        .map_err(text)?
        .label("Xu (unsafe)")
        .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], UNSAFE.mix(0.45).filled()));
    let initial = job
        .initial()
        .iter()
        .filter(|b| slice.meets(&b.lo, &b.hi))
        .map(|b| {
            Rectangle::new(
                [(b.lo[i], b.lo[j]), (b.hi[i], b.hi[j])],
                INITIAL.stroke_width(3),
            )
        });
    chart
        .draw_series(initial)
        .map_err(text)?
        .label("X0 (initial)")
        .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], INITIAL.stroke_width(3)));
    Ok(())
}

/// The zero level set of `B` on the plane.
/// Axes over the slice's two coordinates of `X`, labelled, with a mesh:
/// the frame the state-set and trajectory figures share.
pub(crate) fn plane_chart<'a, 'b>(
    area: &'a DrawingArea<SVGBackend<'b>, Shift>,
    job: &Job,
    slice: &Slice,
    caption: String,
) -> Result<Chart<'a, 'b>, String> {
    let [i, j] = slice.axes;
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 16))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(60)
        .build_cartesian_2d(
            job.state().lo[i]..job.state().hi[i],
            job.state().lo[j]..job.state().hi[j],
        )
        .map_err(text)?;
    chart
        .configure_mesh()
        .x_desc(slice.label(0))
        .y_desc(slice.label(1))
        .label_style((FONT, 15))
        .draw()
        .map_err(text)?;
    Ok(chart)
}

pub fn draw_level_set(chart: &mut Chart, job: &Job, slice: &Slice) -> Result<(), String> {
    let [i, j] = slice.axes;
    let segments = contour::zero_level(
        [job.state().lo[i], job.state().lo[j]],
        [job.state().hi[i], job.state().hi[j]],
        LEVEL_STEPS,
        |a, b| job.model().barrier.value(&slice.point(a, b)),
    );
    chart
        .draw_series(
            segments
                .into_iter()
                .map(|s| PathElement::new(s.to_vec(), LEVEL.stroke_width(3))),
        )
        .map_err(text)?
        .label("B = 0")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], LEVEL.stroke_width(3)));
    Ok(())
}

fn draw_failures(chart: &mut Chart, map: &CertificationMap) -> Result<(), String> {
    let boxes = map.failed_boxes.iter().map(|b| {
        Rectangle::new(
            [(b.lower[0], b.lower[1]), (b.upper[0], b.upper[1])],
            FAILED.stroke_width(1),
        )
    });
    chart.draw_series(boxes).map_err(text)?;
    Ok(())
}

fn draw_worst(chart: &mut Chart, slice: &Slice, certificate: &Certificate) -> Result<(), String> {
    let Some(w) = &certificate.worst_cell else {
        return Ok(());
    };
    let [i, j] = slice.axes;
    let corners = [(w.lower[i], w.lower[j]), (w.upper[i], w.upper[j])];
    let label = format!("worst box (bound ÷ η = {:.3})", w.bound / certificate.eta);
    chart
        .draw_series([
            Rectangle::new(corners, BLACK.stroke_width(3)),
            Rectangle::new(corners, MAGENTA.mix(0.5).filled()),
        ])
        .map_err(text)?
        .label(label)
        .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], BLACK.stroke_width(3)));
    Ok(())
}

/// bound ÷ η from 0 to 1 (a failed box is at 1 or above).
fn colour_bar(area: &DrawingArea<SVGBackend, Shift>) -> Result<(), String> {
    let mut bar = ChartBuilder::on(area)
        .margin_top(40)
        .margin_bottom(56)
        .margin_right(8)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..1.0, 0.0..1.0)
        .map_err(text)?;
    bar.configure_mesh()
        .disable_x_mesh()
        .disable_y_mesh()
        .disable_x_axis()
        .y_desc("bound ÷ η")
        .label_style((FONT, 14))
        .draw()
        .map_err(text)?;
    let steps = 100;
    bar.draw_series((0..steps).map(|k| {
        let (a, b) = (k as f64 / steps as f64, (k + 1) as f64 / steps as f64);
        Rectangle::new([(0.0, a), (1.0, b)], ratio_colour(a).filled())
    }))
    .map_err(text)?;
    Ok(())
}
