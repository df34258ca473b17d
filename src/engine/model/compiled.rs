//! The objects the engine evaluates — dynamics, controller, barrier and the
//! condition form — assembled from what `parts` parsed, once every
//! expression is known to be defined on the whole state set.

use crate::engine::expr::{DomainError, Program};
use crate::engine::model::family::Family;
use crate::engine::model::problem::Problem;
use crate::engine::model::spec::{ConditionSpec, JobSpec, RegionSpec};
use crate::engine::model::system::{Barrier, Controller, Dynamics, children};
use crate::engine::num::interval::Interval;
use crate::engine::num::sets::BoxN;

/// Where the condition must hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Region {
    /// `S = {x ∈ X : B(x) ≤ 0}`.
    Sublevel,
    StateSet,
}

/// `B(f(x,k(x))) − (1−γ)·B(x) ≤ −η` on `R` (source), `≤ 0` (target).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Condition {
    pub gamma: f64,
    pub region: Region,
}

impl Condition {
    pub fn from_spec(c: ConditionSpec) -> Condition {
        match c {
            ConditionSpec::Decrease => Condition {
                gamma: 0.0,
                region: Region::StateSet,
            },
            ConditionSpec::Invariance => Condition {
                gamma: 1.0,
                region: Region::Sublevel,
            },
            ConditionSpec::Contraction(k) => Condition {
                gamma: k.gamma,
                region: match k.region {
                    RegionSpec::Sublevel => Region::Sublevel,
                    RegionSpec::StateSet => Region::StateSet,
                },
            },
        }
    }

    /// The invariance form, where `L_B` over `S` suffices (first-crossing argument).
    pub fn is_invariance(&self) -> bool {
        self.gamma == 1.0 && self.region == Region::Sublevel
    }
}

#[derive(Debug, Clone)]
pub struct Model {
    /// `None` when the source is known only through a simulator
    /// (`spec.source.dynamics.simulator`): its check then rests on the
    /// declared `L_x`, `L_u` (docs/design.md §6).
    pub source: Option<Dynamics>,
    /// `None` when the target is known only through a simulator
    /// (`spec.target.dynamics.simulator`): it is then seen only at points.
    /// Otherwise the family of plants `f̂_θ`, `θ ∈ Θ` (one plant when no
    /// value is an interval).
    pub target: Option<Family>,
    /// `W`, added to every next state of the target (docs/design.md §9).
    pub disturbance: Option<BoxN>,
    pub controller: Controller,
    pub barrier: Barrier,
    pub condition: Condition,
}

/// Search a box for a domain error that survives subdivision: interval
/// arithmetic over a large box may flag `sqrt` of a negative interval that
/// no point of the box produces, so a flagged box is bisected up to
/// `depth` times before the error is believed.
fn domain_problem(
    b: &BoxN,
    depth: u32,
    check: &dyn Fn(&[Interval]) -> Result<(), DomainError>,
) -> Option<(DomainError, BoxN)> {
    match check(&b.intervals()) {
        Ok(()) => None,
        Err(e) if depth == 0 => Some((e, b.clone())),
        Err(_) => children(b).find_map(|c| domain_problem(&c, depth - 1, check)),
    }
}

fn push_domain(
    problems: &mut Vec<Problem>,
    path: &str,
    what: &str,
    found: Option<(DomainError, BoxN)>,
) {
    if let Some((e, b)) = found {
        problems.push(Problem {
            path: format!("{path}/{}", e.expression),
            message: format!(
                "{e}: the {what} is not defined everywhere on the box lower {:?}, upper {:?}",
                b.lo, b.hi
            ),
        });
    }
}

impl Model {
    /// The source's dynamics where only known dynamics can go: training,
    /// certification, the enclosure-based refinement of the source check.
    /// A simulated source is checked on its own path
    /// (`verify::source_check::check_through`) but not yet trained against:
    /// `engine::transfer` and the CLI's `verify` refuse one first.
    pub fn known_source(&self) -> &Dynamics {
        self.source
            .as_ref()
            .expect("a simulated source is refused before training and certification")
    }

    /// The expression programs of the job with their document paths and the
    /// bytes one thread's scratch for each takes (derivatives with respect to
    /// every state and input).
    pub fn expression_scratch(&self) -> Vec<(&'static str, f64)> {
        let dynamics = |path, d: Option<&Program>| d.map(|p| (path, p.scratch_bytes(p.n_vars())));
        let source = match &self.source {
            Some(Dynamics::Expr(p)) => Some(p),
            _ => None,
        };
        let controller = match &self.controller {
            Controller::Expr { program, .. } => Some((
                "/source/controller",
                program.scratch_bytes(program.n_vars()),
            )),
            _ => None,
        };
        let barrier = match &self.barrier {
            Barrier::Expr(p) => Some(("/barrier", p.scratch_bytes(p.n_vars()))),
            _ => None,
        };
        [
            dynamics("/source/dynamics", source),
            // A simulated target has no program here.
            dynamics(
                "/target/dynamics",
                self.target.as_ref().and_then(Family::program),
            ),
            controller,
            barrier,
        ]
        .into_iter()
        .flatten()
        .collect()
    }
}

/// What `parts` parsed: the dynamics (none for a simulated system), the
/// source controller and the barrier.
pub struct Parts {
    pub source: Option<Dynamics>,
    pub target: Option<Family>,
    pub disturbance: Option<BoxN>,
    pub controller: Controller,
    pub barrier: Barrier,
}

/// Build the model from its parsed parts; `problems` receives every domain
/// error over the state set.
pub fn build(
    spec: &JobSpec,
    state: &BoxN,
    (source_input, target_input): (&BoxN, &BoxN),
    parts: Parts,
    problems: &mut Vec<Problem>,
) -> Option<Model> {
    let n = state.dim();
    let (m, mh) = (source_input.dim(), target_input.dim());
    let depth = if n + m.max(mh) <= 4 { 6 } else { 3 };
    if let Some(Dynamics::Expr(p)) = &parts.source {
        let b = state.product(source_input);
        let found = domain_problem(&b, depth, &|xu| {
            let mut out = vec![Interval::ZERO; n];
            let mut jac = vec![Interval::ZERO; n * (n + m)];
            p.jacobian_interval(xu, &(0..n + m).collect::<Vec<_>>(), &mut out, &mut jac)
        });
        push_domain(problems, "/source/dynamics/expressions", "dynamics", found);
    }
    // Over every member of a family: the box is bisected, Θ taken whole.
    if let Some(family) = parts.target.as_ref().filter(|f| f.program().is_some()) {
        let b = state.product(target_input);
        let found = domain_problem(&b, depth, &|xv| {
            let mut out = vec![Interval::ZERO; n];
            let mut jac = vec![Interval::ZERO; n * (n + mh)];
            family.enclose_jacobian(xv, &mut out, &mut jac)
        });
        let what = if family.p() > 0 {
            "dynamics (for some member of the family)"
        } else {
            "dynamics"
        };
        push_domain(problems, "/target/dynamics/expressions", what, found);
    }

    domain_checks(
        state,
        depth,
        &parts,
        spec.barrier.lipschitz.is_none(),
        problems,
    );
    Some(Model {
        source: parts.source,
        target: parts.target,
        disturbance: parts.disturbance,
        controller: parts.controller,
        barrier: parts.barrier,
        condition: Condition::from_spec(spec.barrier.condition),
    })
}

/// Expressions of the controller and the barrier must be defined on the
/// whole state set. Without a declared constant, `L_B` must be derived from
/// an enclosure of the barrier's gradient; with one, the value is enough
/// (the declaration is then an assumption of the verdict).
fn domain_checks(
    state: &BoxN,
    depth: u32,
    parts: &Parts,
    barrier_needs_gradient: bool,
    problems: &mut Vec<Problem>,
) {
    let n = state.dim();
    if let Controller::Expr { program, .. } = &parts.controller {
        let m = program.n_outputs();
        let found = domain_problem(state, depth, &|x| {
            let mut out = vec![Interval::ZERO; m];
            let mut jac = vec![Interval::ZERO; m * n];
            program.jacobian_interval(x, &(0..n).collect::<Vec<_>>(), &mut out, &mut jac)
        });
        push_domain(
            problems,
            "/source/controller/expression",
            "controller",
            found,
        );
    }
    if let Barrier::Expr(p) = &parts.barrier {
        let found = domain_problem(state, depth, &|x| {
            let mut out = [Interval::ZERO];
            if barrier_needs_gradient {
                let mut jac = vec![Interval::ZERO; n];
                p.jacobian_interval(x, &(0..n).collect::<Vec<_>>(), &mut out, &mut jac)
            } else {
                p.eval_interval(x, &mut out)
            }
        });
        if let Some((e, b)) = found {
            let hint = if barrier_needs_gradient {
                " (where only the gradient has no enclosure, a declared barrier.lipschitz is used instead, as an assumption)"
            } else {
                ""
            };
            problems.push(Problem {
                path: "/barrier/expression".into(),
                message: format!(
                    "{e}: the barrier is not defined everywhere on the box lower {:?}, upper {:?}{hint}",
                    b.lo, b.hi
                ),
            });
        }
    }
}
