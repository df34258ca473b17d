//! Figures as SVG, drawn with `plotters` on its SVG backend: the state set
//! with `X0`, `Xu`, the zero level set of `B` and the certification map
//! ([`state`]); closed-loop trajectories from `X0` ([`trajectory`]); the
//! training curve ([`training`]). The CLI writes them to files and the
//! service serves them; both call [`figures`].

pub mod contour;
pub mod state;
pub mod training;
pub mod trajectory;

use plotters::prelude::*;

use crate::engine::Certificate;
use crate::engine::{Job, Mlp};

/// Every figure's size in pixels: readable at 800 px wide.
pub const SIZE: (u32, u32) = (800, 640);
const FONT: &str = "sans-serif";

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("drawing the {figure} figure failed: {detail}")]
    Drawing {
        figure: &'static str,
        detail: String,
    },
}

/// One figure: its file name and its SVG text.
#[derive(Debug, Clone)]
pub struct Figure {
    pub file_name: &'static str,
    pub svg: String,
}

/// The file names of [`figures`], in order.
pub const FIGURE_FILES: [&str; 3] = ["state-set.svg", "trajectories.svg", "training.svg"];

/// All figures of a finished job.
pub fn figures(job: &Job, khat: &Mlp, certificate: &Certificate) -> Result<Vec<Figure>, PlotError> {
    let slice = Slice::new(job);
    let svgs = [
        state::draw(job, &slice, certificate)?,
        trajectory::draw(job, &slice, khat)?,
        training::draw(certificate)?,
    ];
    Ok(FIGURE_FILES
        .into_iter()
        .zip(svgs)
        .map(|(file_name, svg)| Figure { file_name, svg })
        .collect())
}

/// The plane a figure shows: two coordinates, the others fixed at the
/// centre of the first box of `X0` (where the trajectories start).
#[derive(Debug, Clone)]
pub struct Slice {
    pub axes: [usize; 2],
    pub base: Vec<f64>,
    labels: Vec<String>,
}

impl Slice {
    pub fn new(job: &Job) -> Slice {
        Slice {
            axes: job.plane().axes(),
            base: job.initial()[0].center(),
            labels: (0..job.n())
                .map(|j| job.plane().label(j).to_string())
                .collect(),
        }
    }

    /// The state at plane coordinates `(a, b)`.
    pub fn point(&self, a: f64, b: f64) -> Vec<f64> {
        let mut x = self.base.clone();
        x[self.axes[0]] = a;
        x[self.axes[1]] = b;
        x
    }

    /// Whether a box meets the plane (its other coordinates hold the base).
    pub fn meets(&self, lo: &[f64], hi: &[f64]) -> bool {
        (0..self.base.len())
            .filter(|j| !self.axes.contains(j))
            .all(|j| lo[j] <= self.base[j] && self.base[j] <= hi[j])
    }

    /// The name of the plane's `k`-th axis.
    pub fn label(&self, k: usize) -> &str {
        &self.labels[self.axes[k]]
    }

    /// Where the other coordinates are fixed, for captions.
    pub fn describe(&self) -> String {
        let fixed: Vec<String> = (0..self.base.len())
            .filter(|j| !self.axes.contains(j))
            .map(|j| format!("{} = {:.3}", self.labels[j], self.base[j]))
            .collect();
        if fixed.is_empty() {
            String::new()
        } else {
            format!(" (slice at {})", fixed.join(", "))
        }
    }
}

/// Render into an SVG string; `paint` draws on the whole area.
fn render(
    figure: &'static str,
    paint: impl FnOnce(&DrawingArea<SVGBackend, plotters::coord::Shift>) -> Result<(), String>,
) -> Result<String, PlotError> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        let drawn = root
            .fill(&WHITE)
            .map_err(|e| e.to_string())
            .and_then(|()| paint(&root))
            .and_then(|()| root.present().map_err(|e| e.to_string()));
        drawn.map_err(|detail| PlotError::Drawing { figure, detail })?;
    }
    Ok(svg)
}

/// A plotters error as text (its error types are generic over the backend).
fn text(e: impl std::fmt::Display) -> String {
    e.to_string()
}
