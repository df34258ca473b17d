//! Closed-loop trajectories from `X0` (the paper's Fig. 4/5): the target
//! under `k̂` (what the certificate is about), the target under the source
//! controller `k` (what goes wrong without a transfer) and the source under
//! `k`, projected onto the plane over the zero level set of `B`.

use plotters::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::engine::{Job, Mlp};
use crate::plot::{FONT, PlotError, Slice, render, state, text};

/// Steps simulated from each start (fewer when a trajectory leaves `X`).
pub const STEPS: usize = 150;
/// Random starts in `X0`, besides the corners of its boxes.
const RANDOM_STARTS: usize = 8;
/// Corners drawn at most (a box in many dimensions has too many).
const MAX_CORNERS: usize = 16;

/// The three closed loops, in the order they are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Loop {
    SourceUnderK,
    TargetUnderK,
    TargetUnderKhat,
}

impl Loop {
    pub const ALL: [Loop; 3] = [
        Loop::SourceUnderK,
        Loop::TargetUnderK,
        Loop::TargetUnderKhat,
    ];

    pub fn label(self) -> &'static str {
        match self {
            Loop::SourceUnderK => "source under k",
            Loop::TargetUnderK => "target under k (no transfer)",
            Loop::TargetUnderKhat => "target under k̂ (transferred)",
        }
    }

    /// The source loop is drawn first and wider, so that it shows beneath.
    fn width(self) -> u32 {
        if self == Loop::SourceUnderK { 5 } else { 2 }
    }

    fn colour(self) -> RGBColor {
        match self {
            Loop::SourceUnderK => RGBColor(170, 170, 170),
            Loop::TargetUnderK => RGBColor(230, 120, 0),
            Loop::TargetUnderKhat => RGBColor(200, 0, 90),
        }
    }
}

/// Corners of the boxes of `X0`, then random points of them (seeded).
pub fn starts(job: &Job) -> Vec<Vec<f64>> {
    let mut out: Vec<Vec<f64>> = job
        .initial()
        .iter()
        .flat_map(|b| (0..1usize << b.dim().min(8)).map(move |k| b.vertex(k)))
        .take(MAX_CORNERS)
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for k in 0..RANDOM_STARTS {
        let b = &job.initial()[k % job.initial().len()];
        out.push(
            (0..b.dim())
                .map(|j| rng.random_range(b.lo[j]..=b.hi[j]))
                .collect(),
        );
    }
    out
}

/// One step of a closed loop (the target's loops only where [`loops`] has
/// them); a target family's member is `member` (θ, and `w` added).
fn step(job: &Job, khat: &Mlp, which: Loop, x: &[f64], member: (&[f64], &[f64])) -> Vec<f64> {
    let model = job.model();
    let target = || {
        model
            .target
            .as_ref()
            .expect("target loops are drawn only for a target with known dynamics")
    };
    let mut xu = x.to_vec();
    let dynamics = match which {
        Loop::TargetUnderKhat => {
            xu.extend(khat.eval(x));
            target()
        }
        Loop::SourceUnderK | Loop::TargetUnderK => {
            let mut u = vec![0.0; job.m_source()];
            model.controller.eval(x, &mut u);
            if which == Loop::TargetUnderK {
                let input = job.target_input();
                u = (0..input.dim())
                    .map(|j| u[j].clamp(input.lo[j], input.hi[j]))
                    .collect();
            }
            xu.extend(u);
            if which == Loop::SourceUnderK {
                let mut next = vec![0.0; job.n()];
                model.known_source().eval(&xu, &mut next);
                return next;
            }
            target()
        }
    };
    let mut next = vec![0.0; job.n()];
    dynamics.eval(&xu, member.0, &mut next);
    next.iter_mut().zip(member.1).for_each(|(y, w)| *y += w);
    next
}

/// A trajectory until [`STEPS`] or the first state outside `X` (kept, so
/// that an escape shows). For a target family, each trajectory follows one
/// member drawn with `seed` (corners half the time) and a disturbance drawn
/// anew at each step: a picture of some members, never a claim about all.
pub fn simulate(job: &Job, khat: &Mlp, which: Loop, start: &[f64], seed: u64) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let theta = job
        .model()
        .target
        .as_ref()
        .map(|t| t.draw_member(&mut rng))
        .unwrap_or_default();
    let disturbance = job.model().disturbance.as_ref();
    let mut path = vec![start.to_vec()];
    for _ in 0..STEPS {
        let x = path.last().expect("a path starts with its start");
        let w: Vec<f64> = disturbance.map_or_else(Vec::new, |w| {
            (0..w.dim())
                .map(|j| rng.random_range(w.lo[j]..=w.hi[j]))
                .collect()
        });
        let next = step(job, khat, which, x, (&theta, &w));
        let inside = next.iter().all(|v| v.is_finite()) && job.state().contains(&next);
        if next.iter().all(|v| v.is_finite()) {
            path.push(next);
        }
        if !inside {
            break;
        }
    }
    path
}

/// The loops that can be run: `k` on the target only when it has as many
/// inputs as the source; none on a target known only through a simulator
/// (its dynamics are not in the job).
pub fn loops(job: &Job) -> Vec<Loop> {
    let simulated = job.model().target.is_none();
    Loop::ALL
        .into_iter()
        .filter(|l| *l == Loop::SourceUnderK || !simulated)
        .filter(|l| *l != Loop::TargetUnderK || job.m_source() == job.m_target())
        .collect()
}

pub fn draw(job: &Job, slice: &Slice, khat: &Mlp) -> Result<String, PlotError> {
    render("trajectories", |root| {
        let caption = format!(
            "Closed-loop trajectories from X0 ({STEPS} steps); B = 0{}",
            slice.describe()
        );
        let mut chart = state::plane_chart(root, job, slice, caption)?;
        let [i, j] = slice.axes;
        state::draw_level_set(&mut chart, job, slice)?;
        let starts = starts(job);
        for which in loops(job) {
            let (colour, width) = (which.colour(), which.width());
            let paths = starts.iter().enumerate().map(|(k, s)| {
                let path = simulate(job, khat, which, s, k as u64);
                PathElement::new(
                    path.iter().map(|x| (x[i], x[j])).collect::<Vec<_>>(),
                    colour.stroke_width(width),
                )
            });
            chart
                .draw_series(paths)
                .map_err(text)?
                .label(which.label())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 14, y)], colour.stroke_width(2))
                });
        }
        chart
            .draw_series(
                starts
                    .iter()
                    .map(|s| Circle::new((s[i], s[j]), 3, BLACK.filled())),
            )
            .map_err(text)?
            .label("starts (corners and random points of X0)")
            .legend(|(x, y)| Circle::new((x + 7, y), 3, BLACK.filled()));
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
