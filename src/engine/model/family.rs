//! The target as a family of plants `x⁺ = f̂_θ(x, v)`, `θ ∈ Θ`
//! (docs/design.md §9): the parameters given as intervals are *variables*
//! of the compiled program, after the states and inputs (`[x, v, θ]`), so
//! that interval and derivative modes enclose over Θ with the same code.
//! A target with no interval is the one-member family and keeps exactly
//! the dynamics it always had ([`Family::single`]).
//!
//! Every point evaluation names its member: there is no "the" value of a
//! family, so nothing can silently use the nominal one.

use std::collections::BTreeMap;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::engine::expr::{DomainError, Program, Scratch};
use crate::engine::model::problem::Problem;
use crate::engine::model::spec::{BoxSpec, DynamicsSpec, LinearDynamicsSpec, ParamValue};
use crate::engine::model::system::{Dynamics, state_input_vars};
use crate::engine::num::interval::Interval;
use crate::engine::num::sets::BoxN;

/// One interval of Θ: a parameter of the expressions or an entry of `A`/`B`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FamilyParam {
    /// The parameter's name, or `A[i][j]` / `B[i][j]` (0-based, as the
    /// document's arrays).
    pub name: String,
    /// Its JSON pointer in the job document.
    pub path: String,
    pub lower: f64,
    pub upper: f64,
}

/// `f̂_θ` for every `θ ∈ Θ`; `Θ` has `p` dimensions (0 for one plant).
#[derive(Debug, Clone)]
pub struct Family {
    /// Over `[x, v, θ]`; for `p = 0` the target's dynamics as they always were.
    dynamics: Dynamics,
    n: usize,
    m: usize,
    params: Vec<FamilyParam>,
}

impl Family {
    /// The one-member family of `dynamics`.
    pub fn single_plant(dynamics: Dynamics) -> Family {
        let (n, m) = (dynamics.n(), dynamics.m());
        Family {
            dynamics,
            n,
            m,
            params: Vec::new(),
        }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    /// The input dimension `m̂`.
    pub fn m(&self) -> usize {
        self.m
    }

    /// The dimension of Θ.
    pub fn p(&self) -> usize {
        self.params.len()
    }

    pub fn params(&self) -> &[FamilyParam] {
        &self.params
    }

    /// The dynamics of a one-member family.
    pub fn into_single(self) -> Option<Dynamics> {
        self.params.is_empty().then_some(self.dynamics)
    }

    /// The plant's dynamics when Θ has one member (`p = 0`), over `[x, v]`.
    pub fn single(&self) -> Option<&Dynamics> {
        self.params.is_empty().then_some(&self.dynamics)
    }

    /// Θ as intervals.
    pub fn theta(&self) -> Vec<Interval> {
        self.params
            .iter()
            .map(|q| Interval::new(q.lower, q.upper))
            .collect()
    }

    /// Θ as a box (empty for one plant).
    pub fn theta_box(&self) -> BoxN {
        BoxN::new(
            self.params.iter().map(|q| q.lower).collect(),
            self.params.iter().map(|q| q.upper).collect(),
        )
    }

    /// `θ₀`, the midpoints: the nominal member (for scaling and reports only).
    pub fn nominal(&self) -> Vec<f64> {
        self.theta().iter().map(|t| t.mid()).collect()
    }

    /// `θ₀ + s·(Θ − θ₀)`, rounded outward so that it contains the exact scaled box.
    pub fn scaled(&self, s: f64) -> Family {
        let params = self
            .params
            .iter()
            .map(|q| {
                let mid = Interval::point(0.5 * q.lower + 0.5 * q.upper);
                let lo = mid - (mid - Interval::point(q.lower)) * s;
                let hi = mid + (Interval::point(q.upper) - mid) * s;
                FamilyParam {
                    lower: lo.lo(),
                    upper: hi.hi(),
                    ..q.clone()
                }
            })
            .collect();
        Family {
            params,
            ..self.clone()
        }
    }

    /// A member for training: a corner of Θ with probability ½, else uniform.
    pub fn draw_member(&self, rng: &mut impl Rng) -> Vec<f64> {
        if self.params.is_empty() {
            return Vec::new();
        }
        let corner = rng.random_bool(0.5);
        self.params
            .iter()
            .map(|q| {
                if q.upper <= q.lower {
                    q.lower
                } else if corner {
                    if rng.random_bool(0.5) {
                        q.upper
                    } else {
                        q.lower
                    }
                } else {
                    rng.random_range(q.lower..=q.upper)
                }
            })
            .collect()
    }

    /// Corners of Θ: all of them when there are at most `limit`, else
    /// `limit` drawn by `rng` (a subset: a lower bound of any maximum).
    pub fn corners(&self, limit: usize, rng: &mut impl Rng) -> Vec<Vec<f64>> {
        let b = self.theta_box();
        let p = self.p();
        if p < usize::BITS as usize && (1usize << p) <= limit {
            return (0..1usize << p).map(|k| b.vertex(k)).collect();
        }
        (0..limit)
            .map(|_| {
                (0..p)
                    .map(|j| {
                        if rng.random_bool(0.5) {
                            b.hi[j]
                        } else {
                            b.lo[j]
                        }
                    })
                    .collect()
            })
            .collect()
    }

    fn xv_theta(&self, xv: &[f64], theta: &[f64]) -> Vec<f64> {
        xv.iter().chain(theta).copied().collect()
    }

    /// `f̂_θ(x, v)` of member `theta` at `xv = [x; v]`.
    pub fn eval(&self, xv: &[f64], theta: &[f64], out: &mut [f64]) {
        match self.single() {
            Some(d) => d.eval(xv, out),
            None => self.dynamics.eval(&self.xv_theta(xv, theta), out),
        }
    }

    /// `f̂_θ` and `∂f̂_θ/∂[x; v]` (`n × (n+m)`) of member `theta` at a point.
    pub fn jacobian(&self, xv: &[f64], theta: &[f64], out: &mut [f64], jac: &mut [f64]) {
        match (&self.dynamics, self.single()) {
            (_, Some(d)) => d.jacobian(xv, out, jac),
            (Dynamics::Expr(p), None) => {
                let wrt: Vec<usize> = (0..self.n + self.m).collect();
                p.jacobian(&self.xv_theta(xv, theta), &wrt, out, jac);
            }
            (Dynamics::Linear { .. }, None) => unreachable!("a family is compiled to a program"),
        }
    }

    /// Batched values: `cols` holds `n + m` columns, then `p` columns of θ.
    pub fn eval_batch(&self, cols: &[&[f64]], out: &mut [&mut [f64]], scratch: &mut Scratch<f64>) {
        self.dynamics.eval_batch(cols, out, scratch)
    }

    /// Batched values and `∂f̂/∂v` in f32 for training: `cols` holds
    /// `n + m` columns, then `p` columns of θ (one member per element).
    pub fn jacobian_u_batch(
        &self,
        cols: &[&[f32]],
        out: &mut [&mut [f32]],
        ju: &mut [&mut [f32]],
        scratch: &mut Scratch<f32>,
    ) {
        match (&self.dynamics, self.single()) {
            (_, Some(d)) => d.jacobian_u_batch(cols, out, ju, scratch),
            (Dynamics::Expr(p), None) => {
                let wrt: Vec<usize> = (self.n..self.n + self.m).collect();
                p.jacobian_batch(cols, &wrt, out, ju, scratch);
            }
            (Dynamics::Linear { .. }, None) => unreachable!("a family is compiled to a program"),
        }
    }

    /// Enclosures over `xv × Θ` of every member's values and `∂f̂/∂[x; v]`
    /// (`n × (n+m)`): what the local bound of docs/design.md §9.1 needs.
    pub fn enclose_jacobian(
        &self,
        xv: &[Interval],
        out: &mut [Interval],
        jac: &mut [Interval],
    ) -> Result<(), DomainError> {
        match (&self.dynamics, self.single()) {
            (_, Some(d)) => d.enclose_jacobian(xv, out, jac),
            (Dynamics::Expr(p), None) => {
                let wrt: Vec<usize> = (0..self.n + self.m).collect();
                p.jacobian_interval(&self.with_theta(xv), &wrt, out, jac)
            }
            (Dynamics::Linear { .. }, None) => unreachable!("a family is compiled to a program"),
        }
    }

    /// An enclosure over `xv × Θ` of every member's values.
    pub fn enclose(&self, xv: &[Interval], out: &mut [Interval]) -> Result<(), DomainError> {
        match self.single() {
            Some(d) => d.enclose(xv, out),
            None => self.dynamics.enclose(&self.with_theta(xv), out),
        }
    }

    /// An enclosure over `xv` of member `theta`'s values.
    pub fn enclose_member(
        &self,
        xv: &[Interval],
        theta: &[f64],
        out: &mut [Interval],
    ) -> Result<(), DomainError> {
        match self.single() {
            Some(d) => d.enclose(xv, out),
            None => {
                let mut all = xv.to_vec();
                all.extend(theta.iter().map(|t| Interval::point(*t)));
                self.dynamics.enclose(&all, out)
            }
        }
    }

    /// Per output, a bound on the rounding of a computed member value over
    /// `xv × Θ` (`Program::rounding_bound`).
    pub fn rounding_bound(&self, xv: &[Interval]) -> Result<Vec<f64>, DomainError> {
        match self.single() {
            Some(d) => d.rounding_bound(xv),
            None => self.dynamics.rounding_bound(&self.with_theta(xv)),
        }
    }

    fn with_theta(&self, xv: &[Interval]) -> Vec<Interval> {
        let mut all = xv.to_vec();
        all.extend(self.theta());
        all
    }

    /// The program over `[x, v, θ]` (the dynamics themselves for one plant)
    /// and the box `xv × Θ`: for constants that take a supremum over the
    /// members too (`verify::constants`).
    pub fn extended(&self, xv: &BoxN) -> (&Dynamics, BoxN) {
        (&self.dynamics, xv.product(&self.theta_box()))
    }

    /// The expression program, if any (for the scratch estimate).
    pub fn program(&self) -> Option<&Program> {
        match &self.dynamics {
            Dynamics::Expr(p) => Some(p),
            Dynamics::Linear { .. } => None,
        }
    }
}

/// `s·W`, rounded outward.
pub fn scaled_disturbance(w: &BoxN, s: f64) -> BoxN {
    let iv: Vec<Interval> = w.intervals().into_iter().map(|i| i * s).collect();
    BoxN::from_intervals(&iv)
}

/// The parameter values of a target's dynamics: the points (folded into
/// the program as constants) and the intervals (variables), each interval
/// checked (two finite numbers, lower ≤ upper; a degenerate one is a
/// point). `None` when one is invalid.
fn split_params(
    problems: &mut Vec<Problem>,
    path: &str,
    params: &BTreeMap<String, ParamValue>,
) -> Option<(BTreeMap<String, f64>, Vec<FamilyParam>)> {
    let before = problems.len();
    let mut points = BTreeMap::new();
    let mut intervals = Vec::new();
    for (name, value) in params {
        let at = format!("{path}/params/{name}");
        match interval_of(problems, &at, value) {
            Some(Ok(v)) => {
                points.insert(name.clone(), v);
            }
            Some(Err((lower, upper))) => intervals.push(FamilyParam {
                name: name.clone(),
                path: at,
                lower,
                upper,
            }),
            None => {}
        }
    }
    (problems.len() == before).then_some((points, intervals))
}

/// A point (`Ok`) or a proper interval (`Err((lo, hi))`); `None` with a
/// problem at `path` when it is neither.
pub(super) fn interval_of(
    problems: &mut Vec<Problem>,
    path: &str,
    value: &ParamValue,
) -> Option<Result<f64, (f64, f64)>> {
    let mut push = |message: String| {
        problems.push(Problem {
            path: path.into(),
            message,
        })
    };
    match value {
        ParamValue::Point(v) if v.is_finite() => Some(Ok(*v)),
        ParamValue::Point(_) => {
            push("must be finite".into());
            None
        }
        ParamValue::Interval(v) => match v.as_slice() {
            [lo, hi] if !(lo.is_finite() && hi.is_finite()) => {
                push("the ends of an interval must be finite".into());
                None
            }
            [lo, hi] if lo > hi => {
                push(format!(
                    "the interval [{lo}, {hi}] is empty: its lower end is above its upper end"
                ));
                None
            }
            [lo, hi] if lo == hi => Some(Ok(*lo)),
            [lo, hi] => Some(Err((*lo, *hi))),
            _ => {
                push(format!(
                    "an interval is written [lower, upper]: two numbers, not {}",
                    v.len()
                ));
                None
            }
        },
    }
}

/// The target's expressions with their parameters (some intervals).
pub(super) fn expression_family(
    problems: &mut Vec<Problem>,
    path: &str,
    d: &DynamicsSpec,
    exprs: &[String],
    (n, m): (usize, usize),
) -> Option<Family> {
    let (points, intervals) = split_params(problems, path, &d.params)?;
    let mut vars = state_input_vars(n, m);
    vars.extend(intervals.iter().map(|q| q.name.clone()));
    compile(problems, path, exprs, &vars, &points, intervals, (n, m))
}

fn compile(
    problems: &mut Vec<Problem>,
    path: &str,
    exprs: &[String],
    vars: &[String],
    points: &BTreeMap<String, f64>,
    params: Vec<FamilyParam>,
    (n, m): (usize, usize),
) -> Option<Family> {
    match Program::compile(exprs, vars, points) {
        Ok(p) if params.is_empty() => Some(Family::single_plant(Dynamics::Expr(p))),
        Ok(p) => Some(Family {
            dynamics: Dynamics::Expr(p),
            n,
            m,
            params,
        }),
        Err(e) => {
            problems.push(Problem {
                path: format!("{path}/expressions/{}", e.expression),
                message: e.to_string(),
            });
            None
        }
    }
}

/// A linear target whose entries may be intervals: with one it becomes the
/// program `Σ_j A_ij·x_j + Σ_k B_ik·u_k`, each entry a constant or (for an
/// interval) a variable; without one, `None` (the caller builds `Linear`).
pub(super) fn linear_family(
    problems: &mut Vec<Problem>,
    path: &str,
    lin: &LinearDynamicsSpec,
    (n, m): (usize, usize),
) -> Option<Option<Family>> {
    let before = problems.len();
    let mut points = BTreeMap::new();
    let mut params = Vec::new();
    let mut rows = vec![Vec::new(); n];
    for (label, matrix, offset) in [("A", &lin.a, 0), ("B", &lin.b, n)] {
        for (i, row) in matrix.iter().enumerate().take(n) {
            for (j, value) in row.iter().enumerate() {
                let at = format!("{path}/linear/{label}/{i}/{j}");
                let name = format!("{label}_{i}_{j}");
                let var = if offset == 0 {
                    format!("x{}", j + 1)
                } else {
                    format!("u{}", j + 1)
                };
                rows[i].push(format!("{name}*{var}"));
                match interval_of(problems, &at, value) {
                    Some(Ok(v)) => {
                        points.insert(name, v);
                    }
                    Some(Err((lower, upper))) => params.push((
                        name,
                        FamilyParam {
                            name: format!("{label}[{i}][{j}]"),
                            path: at,
                            lower,
                            upper,
                        },
                    )),
                    None => {}
                }
            }
        }
    }
    if problems.len() != before {
        return None;
    }
    if params.is_empty() {
        return Some(None);
    }
    let exprs: Vec<String> = rows
        .into_iter()
        .map(|r| {
            if r.is_empty() {
                "0".into()
            } else {
                r.join(" + ")
            }
        })
        .collect();
    let mut vars = state_input_vars(n, m);
    vars.extend(params.iter().map(|(name, _)| name.clone()));
    let params = params.into_iter().map(|(_, q)| q).collect();
    compile(problems, path, &exprs, &vars, &points, params, (n, m)).map(Some)
}

/// `target.disturbance`: a box of the state's dimension.
pub(super) fn disturbance(problems: &mut Vec<Problem>, w: &BoxSpec, n: usize) -> Option<BoxN> {
    let path = "/target/disturbance";
    let before = problems.len();
    if w.lower.len() != n || w.upper.len() != n {
        problems.push(Problem {
            path: path.into(),
            message: format!(
                "has {} lower and {} upper entries, the state has dimension {n}",
                w.lower.len(),
                w.upper.len()
            ),
        });
        return None;
    }
    for (j, (lo, hi)) in w.lower.iter().zip(&w.upper).enumerate() {
        if !(lo.is_finite() && hi.is_finite()) {
            problems.push(Problem {
                path: format!("{path}/lower/{j}"),
                message: "bounds must be finite".into(),
            });
        } else if lo > hi {
            problems.push(Problem {
                path: format!("{path}/lower/{j}"),
                message: format!(
                    "the interval [{lo}, {hi}] is empty: lower {lo} is above upper {hi}"
                ),
            });
        }
    }
    (problems.len() == before).then(|| BoxN::new(w.lower.clone(), w.upper.clone()))
}

/// The family as the certificate, `check` and `/control` state it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FamilyInfo {
    /// The intervals of Θ (empty for one plant).
    pub parameters: Vec<FamilyParam>,
    /// `W`, when the job has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disturbance: Option<BoxSpec>,
}

impl FamilyInfo {
    pub fn new(family: Option<&Family>, w: Option<&BoxN>) -> FamilyInfo {
        FamilyInfo {
            parameters: family.map(|f| f.params.clone()).unwrap_or_default(),
            disturbance: w.map(|w| BoxSpec {
                lower: w.lo.clone(),
                upper: w.hi.clone(),
            }),
        }
    }

    /// One plant and no disturbance.
    pub fn is_single(&self) -> bool {
        self.parameters.is_empty() && self.disturbance.is_none()
    }

    /// In words, e.g. `R ∈ [1.14, 1.26], L ∈ [0.52, 0.58], w ∈ [-1e-4, 1e-4] × …`.
    pub fn describe(&self) -> String {
        let mut parts: Vec<String> = self
            .parameters
            .iter()
            .map(|q| format!("{} ∈ [{}, {}]", q.name, q.lower, q.upper))
            .collect();
        if let Some(w) = &self.disturbance {
            let sides: Vec<String> = w
                .lower
                .iter()
                .zip(&w.upper)
                .map(|(l, u)| format!("[{l}, {u}]"))
                .collect();
            parts.push(format!("w ∈ {}", sides.join(" × ")));
        }
        if parts.is_empty() {
            "one plant".into()
        } else {
            parts.join(", ")
        }
    }
}
