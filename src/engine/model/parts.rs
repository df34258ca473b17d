//! The dynamics, the source controller and the barrier, each checked and
//! built in one pass: a parsing function returns the typed value or records
//! every problem with its JSON pointer, and nothing it finds is dropped.
//! (Domain checks over the state set follow in `compiled::build`, once the
//! sets are valid.)

use nalgebra::{DMatrix, DVector};

use crate::engine::expr::Program;
use crate::engine::model::family::{self, Family};
use crate::engine::model::problem::Problem;
use crate::engine::model::spec::{
    BarrierSpec, ConditionSpec, ControllerSpec, DynamicsSpec, LinearControllerSpec,
    LinearDynamicsSpec, ParamValue, QuadraticSpec, SimulatorSpec,
};
use crate::engine::model::system::{Barrier, Controller, Dynamics, state_vars};
use crate::engine::nn::mlp::{Mlp, MlpWeights};
use crate::engine::num::quadratic::{FormError, Quadratic};
use crate::engine::num::sets::{BoxN, BoxSpec};

pub(super) fn push(
    problems: &mut Vec<Problem>,
    path: impl Into<String>,
    message: impl Into<String>,
) {
    problems.push(Problem {
        path: path.into(),
        message: message.into(),
    });
}

/// A `rows × cols` matrix of finite numbers; `false` (with the problems
/// recorded) otherwise.
pub(super) fn check_matrix(
    problems: &mut Vec<Problem>,
    path: &str,
    m: &[Vec<f64>],
    rows: usize,
    cols: usize,
) -> bool {
    let before = problems.len();
    if m.len() != rows {
        push(
            problems,
            path,
            format!("has {} rows, expected {rows}", m.len()),
        );
    }
    for (i, row) in m.iter().enumerate() {
        if row.len() != cols {
            let message = format!("has {} entries, expected {cols}", row.len());
            push(problems, format!("{path}/{i}"), message);
        }
        if row.iter().any(|v| !v.is_finite()) {
            push(problems, format!("{path}/{i}"), "entries must be finite");
        }
    }
    problems.len() == before
}

/// Dynamics as a job gives them: known (expressions or linear; for the
/// target a family of plants when some values are intervals), or only
/// through a simulator.
pub(super) enum ParsedDynamics {
    Known(Family),
    Simulated,
}

/// `x' = f(x, u)` with `n` states and `m` inputs, under `path`; intervals
/// among the values only where `family` allows them (the target).
pub(super) fn dynamics(
    problems: &mut Vec<Problem>,
    path: &str,
    d: &DynamicsSpec,
    (n, m): (usize, usize),
    family: bool,
) -> Option<ParsedDynamics> {
    if let Some(sim) = &d.simulator {
        if d.expressions.is_some() || d.linear.is_some() || !d.params.is_empty() {
            let message = "give `simulator` alone: not with `expressions`, `linear` or `params`";
            push(problems, path, message);
        }
        return check_simulator(problems, &format!("{path}/simulator"), sim)
            .then_some(ParsedDynamics::Simulated);
    }
    if !family {
        refuse_intervals(problems, path, d);
    }
    let known = match (&d.expressions, &d.linear) {
        (Some(_), Some(_)) => {
            push(
                problems,
                path,
                "give either `expressions` or `linear`, not both",
            );
            None
        }
        (None, None) => {
            let message = "needs `expressions`, `linear` or `simulator`";
            push(problems, path, message);
            None
        }
        (Some(exprs), None) => expression_dynamics(problems, path, d, exprs, (n, m)),
        (None, Some(lin)) => linear_dynamics(problems, path, d, lin, (n, m)),
    };
    known.map(ParsedDynamics::Known)
}

/// The source is the one system the certificate was made for: an interval
/// there is a problem at its path.
fn refuse_intervals(problems: &mut Vec<Problem>, path: &str, d: &DynamicsSpec) {
    let message = "an interval makes a family of plants, which only the target may be: the source is the one system its certificate holds for";
    for (k, v) in &d.params {
        if v.point().is_none() {
            push(problems, format!("{path}/params/{k}"), message);
        }
    }
    if let Some(lin) = &d.linear {
        for (label, matrix) in [("A", &lin.a), ("B", &lin.b)] {
            for (i, row) in matrix.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    if v.point().is_none() {
                        push(problems, format!("{path}/linear/{label}/{i}/{j}"), message);
                    }
                }
            }
        }
    }
}

fn expression_dynamics(
    problems: &mut Vec<Problem>,
    path: &str,
    d: &DynamicsSpec,
    exprs: &[String],
    (n, m): (usize, usize),
) -> Option<Family> {
    let before = problems.len();
    if exprs.len() != n {
        let message = format!(
            "has {} expressions, the state has dimension {n}",
            exprs.len()
        );
        push(problems, format!("{path}/expressions"), message);
    }
    for k in d.params.keys() {
        if is_reserved_name(k, n, m) {
            let message = "a parameter may not be named like a variable, a function or `pi`";
            push(problems, format!("{path}/params/{k}"), message);
        }
    }
    if problems.len() != before {
        return None;
    }
    family::expression_family(problems, path, d, exprs, (n, m))
}

fn linear_dynamics(
    problems: &mut Vec<Problem>,
    path: &str,
    d: &DynamicsSpec,
    lin: &LinearDynamicsSpec,
    (n, m): (usize, usize),
) -> Option<Family> {
    if !d.params.is_empty() {
        push(
            problems,
            format!("{path}/params"),
            "params apply to `expressions` only",
        );
    }
    // The shapes first (each entry's value is checked by `linear_family`).
    let shape = |matrix: &[Vec<ParamValue>]| -> Vec<Vec<f64>> {
        matrix.iter().map(|r| vec![0.0; r.len()]).collect()
    };
    let a_ok = check_matrix(problems, &format!("{path}/linear/A"), &shape(&lin.a), n, n);
    let b_ok = check_matrix(problems, &format!("{path}/linear/B"), &shape(&lin.b), n, m);
    if !(a_ok && b_ok) {
        return None;
    }
    match family::linear_family(problems, path, lin, (n, m))? {
        Some(family) => Some(family),
        None => {
            let entry = |v: &ParamValue| v.point().unwrap_or(f64::NAN);
            Some(Family::single_plant(Dynamics::Linear {
                a: DMatrix::from_fn(n, n, |i, j| entry(&lin.a[i][j])),
                b: DMatrix::from_fn(n, m, |i, j| entry(&lin.b[i][j])),
            }))
        }
    }
}

/// Largest `max_batch` and `concurrency` of a simulator, and its longest timeout.
const MAX_SIMULATOR_BATCH: usize = 1 << 20;
const MAX_SIMULATOR_CONCURRENCY: usize = 64;
const MAX_SIMULATOR_TIMEOUT_S: f64 = 3600.0;

fn check_simulator(problems: &mut Vec<Problem>, path: &str, sim: &SimulatorSpec) -> bool {
    let before = problems.len();
    if sim.origin().is_none() {
        let message =
            "must be an absolute http:// or https:// url with a host (scheme://host[:port]/path)";
        push(problems, format!("{path}/url"), message);
    }
    if !(1..=MAX_SIMULATOR_BATCH).contains(&sim.max_batch) {
        let message = format!("must be between 1 and {MAX_SIMULATOR_BATCH}");
        push(problems, format!("{path}/max_batch"), message);
    }
    if !(1..=MAX_SIMULATOR_CONCURRENCY).contains(&sim.concurrency) {
        let message = format!("must be between 1 and {MAX_SIMULATOR_CONCURRENCY}");
        push(problems, format!("{path}/concurrency"), message);
    }
    if !(sim.timeout_s > 0.0 && sim.timeout_s <= MAX_SIMULATOR_TIMEOUT_S) {
        let message = format!("must be a number of seconds in (0, {MAX_SIMULATOR_TIMEOUT_S}]");
        push(problems, format!("{path}/timeout_s"), message);
    }
    problems.len() == before
}

/// Names that variables and functions own in expressions.
fn is_reserved_name(name: &str, n: usize, m: usize) -> bool {
    const FUNCTIONS: &[&str] = &[
        "sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "atan", "min", "max", "pi",
    ];
    if FUNCTIONS.contains(&name) {
        return true;
    }
    let var = |prefix: &str, count: usize| {
        name.strip_prefix(prefix)
            .and_then(|d| d.parse::<usize>().ok())
            .is_some_and(|i| (1..=count).contains(&i))
    };
    var("x", n) || var("u", m)
}

/// Exactly one of the forms a section offers.
fn exactly_one(problems: &mut Vec<Problem>, path: &str, given: [bool; 3], names: &str) -> bool {
    let ok = given.iter().filter(|g| **g).count() == 1;
    if !ok {
        push(problems, path, format!("give exactly one of {names}"));
    }
    ok
}

/// A network of the given shape, its weight problems under `path`; built
/// from `built` (the same weights, possibly with other output bounds).
fn network(
    problems: &mut Vec<Problem>,
    path: &str,
    w: &MlpWeights,
    shape: (usize, usize),
    built: &MlpWeights,
) -> Option<Mlp> {
    let before = problems.len();
    let (inputs, outputs) = shape;
    if w.input_dim != inputs || w.output_dim != outputs {
        let message = format!(
            "maps R^{} to R^{}, expected R^{inputs} to R^{outputs}",
            w.input_dim, w.output_dim
        );
        push(problems, path, message);
    }
    for p in w.problems() {
        push(problems, format!("{path}{}", p.path), p.message);
    }
    if problems.len() != before {
        return None;
    }
    match Mlp::from_weights(built, None) {
        Ok(net) => Some(net),
        Err(found) => {
            for p in found {
                let message = format!("{} (after saturation to the input set)", p.message);
                push(problems, format!("{path}{}", p.path), message);
            }
            None
        }
    }
}

/// The source controller, saturated to `U` (`input`; `None` when the input
/// set itself is invalid, which is reported where it is checked).
pub(super) fn source_controller(
    problems: &mut Vec<Problem>,
    ctl: &ControllerSpec,
    n: usize,
    m: usize,
    input: Option<&BoxN>,
) -> Option<Controller> {
    let forms = [
        ctl.linear.is_some(),
        ctl.expression.is_some(),
        ctl.mlp.is_some(),
    ];
    let one = exactly_one(
        problems,
        "/source/controller",
        forms,
        "`linear`, `expression` or `mlp`",
    );
    if let Some(l) = ctl.lipschitz
        && !(l.is_finite() && l >= 0.0)
    {
        push(
            problems,
            "/source/controller/lipschitz",
            "must be a finite number >= 0",
        );
    }
    let controller = if let Some(lin) = &ctl.linear {
        linear_controller(problems, lin, n, m, input?)
    } else if let Some(exprs) = &ctl.expression {
        expression_controller(problems, exprs, &ctl.params, n, m, input?)
    } else {
        let w = ctl.mlp.as_ref()?;
        let saturated = MlpWeights {
            output_bounds: Some(saturated_bounds(w, input?)),
            ..w.clone()
        };
        let path = "/source/controller/mlp";
        network(problems, path, w, (n, m), &saturated).map(Controller::Mlp)
    };
    controller.filter(|_| one)
}

fn linear_controller(
    problems: &mut Vec<Problem>,
    lin: &LinearControllerSpec,
    n: usize,
    m: usize,
    input: &BoxN,
) -> Option<Controller> {
    let gain_ok = check_matrix(problems, "/source/controller/linear/gain", &lin.gain, m, n);
    let offset = match &lin.offset {
        Some(o) if o.len() != m => {
            let message = format!("has {} entries, the input has dimension {m}", o.len());
            push(problems, "/source/controller/linear/offset", message);
            None
        }
        Some(o) => Some(DVector::from_column_slice(o)),
        None => Some(DVector::zeros(m)),
    };
    Some(Controller::Linear {
        gain: gain_ok.then(|| DMatrix::from_fn(m, n, |i, j| lin.gain[i][j]))?,
        offset: offset?,
        lo: input.lo.clone(),
        hi: input.hi.clone(),
    })
}

fn expression_controller(
    problems: &mut Vec<Problem>,
    exprs: &[String],
    params: &std::collections::BTreeMap<String, f64>,
    n: usize,
    m: usize,
    input: &BoxN,
) -> Option<Controller> {
    if exprs.len() != m {
        let message = format!(
            "has {} expressions, the input has dimension {m}",
            exprs.len()
        );
        push(problems, "/source/controller/expression", message);
        return None;
    }
    match Program::compile(exprs, &state_vars(n), params) {
        Ok(program) => Some(Controller::Expr {
            program,
            lo: input.lo.clone(),
            hi: input.hi.clone(),
        }),
        Err(e) => {
            let path = format!("/source/controller/expression/{}", e.expression);
            push(problems, path, e.to_string());
            None
        }
    }
}

/// The source controller is saturated to U whatever its own bounds say.
fn saturated_bounds(w: &MlpWeights, input: &BoxN) -> BoxSpec {
    match &w.output_bounds {
        Some(b) => BoxSpec {
            lower: b
                .lower
                .iter()
                .zip(&input.lo)
                .map(|(a, c)| a.max(*c))
                .collect(),
            upper: b
                .upper
                .iter()
                .zip(&input.hi)
                .map(|(a, c)| a.min(*c))
                .collect(),
        },
        None => BoxSpec {
            lower: input.lo.clone(),
            upper: input.hi.clone(),
        },
    }
}

/// The barrier with its η, condition and declared constant checked.
pub(super) fn barrier(problems: &mut Vec<Problem>, bar: &BarrierSpec, n: usize) -> Option<Barrier> {
    let forms = [
        bar.quadratic.is_some(),
        bar.expression.is_some(),
        bar.mlp.is_some(),
    ];
    let one = exactly_one(
        problems,
        "/barrier",
        forms,
        "`quadratic`, `expression` or `mlp`",
    );
    if !(bar.eta.is_finite() && bar.eta > 0.0) {
        push(problems, "/barrier/eta", "must be a finite number > 0");
    }
    if let ConditionSpec::Contraction(k) = bar.condition
        && !(0.0..=1.0).contains(&k.gamma)
    {
        push(
            problems,
            "/barrier/condition/contraction/gamma",
            "must lie in [0, 1]",
        );
    }
    if let Some(l) = bar.lipschitz
        && !(l.is_finite() && l > 0.0)
    {
        push(
            problems,
            "/barrier/lipschitz",
            "must be a finite number > 0",
        );
    }
    let barrier = if let Some(q) = &bar.quadratic {
        quadratic(problems, q, n).map(Barrier::Quadratic)
    } else if let Some(e) = &bar.expression {
        match Program::compile(std::slice::from_ref(e), &state_vars(n), &bar.params) {
            Ok(p) => Some(Barrier::Expr(p)),
            Err(e) => {
                push(problems, "/barrier/expression", e.to_string());
                None
            }
        }
    } else {
        let w = bar.mlp.as_ref()?;
        network(problems, "/barrier/mlp", w, (n, 1), w).map(Barrier::Mlp)
    };
    barrier.filter(|_| one)
}

fn quadratic(problems: &mut Vec<Problem>, q: &QuadraticSpec, n: usize) -> Option<Quadratic> {
    let path = "/barrier/quadratic/P";
    let symmetric = if check_matrix(problems, path, &q.p, n, n) {
        symmetric_part(problems, path, &q.p, n)
    } else {
        None
    };
    let r_ok = q.r.is_finite() && q.r > 0.0;
    if !r_ok {
        push(
            problems,
            "/barrier/quadratic/r",
            "must be a finite number > 0",
        );
    }
    let center = match &q.center {
        Some(c) if c.len() != n || c.iter().any(|v| !v.is_finite()) => {
            push(
                problems,
                "/barrier/quadratic/center",
                format!("must be {n} finite numbers"),
            );
            None
        }
        Some(c) => Some(DVector::from_column_slice(c)),
        None => Some(DVector::zeros(n)),
    };
    let p = symmetric?;
    let centre_or_origin = center.clone().unwrap_or_else(|| DVector::zeros(n));
    match Quadratic::new(p, q.r, centre_or_origin) {
        Ok(built) => Some(built).filter(|_| r_ok && center.is_some()),
        Err(FormError::NotPositiveDefinite) => {
            let message = "P must be positive definite: Cholesky's recurrence in interval \
                 arithmetic does not prove it (P is indefinite, singular, or too close to \
                 singular to tell in double precision)";
            push(problems, path, message);
            None
        }
        Err(FormError::Asymmetric) => {
            push(problems, path, "P must be symmetric");
            None
        }
    }
}

/// `B = (x−c)ᵀP(x−c) − r` depends on `P` only through its symmetric part
/// `S = (P + Pᵀ)/2`, so a triangular `P` (or any other way of writing the
/// same form) is read as `S`, once, here: nothing downstream sees `P`.
/// `S` must be exact — `P[i][j] + P[j][i]` a double whose half is one — so
/// that the form checked is the form written; otherwise the entry pair is a
/// problem that says how to write it.
fn symmetric_part(
    problems: &mut Vec<Problem>,
    path: &str,
    p: &[Vec<f64>],
    n: usize,
) -> Option<DMatrix<f64>> {
    let mut s = DMatrix::from_fn(n, n, |i, j| p[i][j]);
    let before = problems.len();
    for i in 0..n {
        for j in 0..i {
            let (a, b) = (p[i][j], p[j][i]);
            match exact_mean(a, b) {
                Some(mean) => {
                    s[(i, j)] = mean;
                    s[(j, i)] = mean;
                }
                None => {
                    let message = format!(
                        "P[{i}][{j}] = {a:?} and P[{j}][{i}] = {b:?}: the barrier depends only on \
                         their mean, which is not exactly a double; write P symmetric (both \
                         entries equal, e.g. {:?})",
                        0.5 * a + 0.5 * b
                    );
                    push(problems, format!("{path}/{i}/{j}"), message);
                }
            }
        }
    }
    (problems.len() == before).then_some(s)
}

/// `(a + b)/2` when it is exactly a double (the sum rounds to nothing and
/// halving it does not underflow), else `None`.
fn exact_mean(a: f64, b: f64) -> Option<f64> {
    if a == b {
        return Some(a);
    }
    let sum = a + b;
    // Knuth's two-sum: the rounding error of `a + b`, exactly.
    let b_virtual = sum - a;
    let error = (a - (sum - b_virtual)) + (b - b_virtual);
    let mean = 0.5 * sum;
    (sum.is_finite() && error == 0.0 && 2.0 * mean == sum).then_some(mean)
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn controller(doc: serde_json::Value, input: &BoxN) -> (Option<Controller>, Vec<String>) {
        let spec: ControllerSpec = serde_json::from_value(doc).unwrap();
        let mut problems = Vec::new();
        let built = source_controller(&mut problems, &spec, 1, 1, Some(input));
        (built, problems.into_iter().map(|p| p.path).collect())
    }

    fn one_neuron(bounds: Option<serde_json::Value>) -> serde_json::Value {
        let mut w = json!({"input_dim": 1, "output_dim": 1, "activation": "relu",
            "layers": [{"weights": [[1.0]], "biases": [0.0]}]});
        if let Some(b) = bounds {
            w["output_bounds"] = b;
        }
        json!({ "mlp": w })
    }

    #[test]
    fn a_network_whose_bounds_miss_the_input_set_is_a_located_problem() {
        // Before one pass did both, this network passed validation and was
        // then dropped while building, leaving an invalid job with no problem.
        let input = BoxN::new(vec![-1.0], vec![1.0]);
        let far = one_neuron(Some(json!({"lower": [5.0], "upper": [6.0]})));
        let (built, paths) = controller(far, &input);
        assert!(built.is_none());
        assert_eq!(paths, ["/source/controller/mlp/output_bounds"]);

        let (built, paths) = controller(one_neuron(None), &input);
        assert!(built.is_some() && paths.is_empty(), "{paths:?}");
    }

    fn quadratic_barrier(p: serde_json::Value) -> (Option<Barrier>, Vec<Problem>) {
        let spec: BarrierSpec =
            serde_json::from_value(json!({"quadratic": {"P": p, "r": 1.0}, "eta": 0.1})).unwrap();
        let mut problems = Vec::new();
        (barrier(&mut problems, &spec, 2), problems)
    }

    /// An upper- or lower-triangular `P` writes the same form as its
    /// symmetric part, at any scale: all three read as one matrix.
    #[test]
    fn a_triangular_p_is_read_as_its_symmetric_part() {
        for s in [1.0, 2f64.powi(-40)] {
            let want = DMatrix::from_row_slice(2, 2, &[2.0 * s, 0.5 * s, 0.5 * s, 1.0 * s]);
            for p in [
                json!([[2.0 * s, 1.0 * s], [0.0, 1.0 * s]]),
                json!([[2.0 * s, 0.0], [1.0 * s, 1.0 * s]]),
                json!([[2.0 * s, 0.5 * s], [0.5 * s, 1.0 * s]]),
            ] {
                let (built, problems) = quadratic_barrier(p.clone());
                assert!(problems.is_empty(), "{p}: {problems:?}");
                let Some(Barrier::Quadratic(q)) = built else {
                    panic!("{p}: not a quadratic barrier")
                };
                assert_eq!(q.p, want, "{p}");
            }
        }
    }

    /// A pair whose mean is not a double would change the form if rounded:
    /// refused at its entry, with the way to write it.
    #[test]
    fn an_asymmetric_p_whose_mean_rounds_is_refused_at_its_entry() {
        let a = 1.0 + f64::EPSILON;
        let (built, problems) = quadratic_barrier(json!([[2.0, 1.0], [a, 2.0]]));
        assert!(built.is_none());
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].path, "/barrier/quadratic/P/1/0");
        assert!(
            problems[0].message.contains("write P symmetric"),
            "{}",
            problems[0].message
        );
    }

    #[test]
    fn every_problem_of_a_quadratic_barrier_at_once() {
        let spec: BarrierSpec = serde_json::from_value(json!({
            "quadratic": {"P": [[1.0, 0.0], [0.0, -1.0]], "r": -1.0, "center": [0.0]},
            "eta": 0.0
        }))
        .unwrap();
        let mut problems = Vec::new();
        assert!(barrier(&mut problems, &spec, 2).is_none());
        let paths: Vec<&str> = problems.iter().map(|p| p.path.as_str()).collect();
        assert_eq!(
            paths,
            [
                "/barrier/eta",
                "/barrier/quadratic/r",
                "/barrier/quadratic/center",
                "/barrier/quadratic/P"
            ]
        );
    }
}
