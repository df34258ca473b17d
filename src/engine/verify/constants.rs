//! Sound Lipschitz constants (∞-norm) with their provenance (docs/design.md §1.5):
//! derived by interval arithmetic with branch-and-bound subdivision, exact
//! for quadratics and linear maps, or declared by the user and tested by
//! sampled difference quotients.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use std::sync::atomic::{AtomicBool, Ordering as AtomicOrdering};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::engine::model::Model;
use crate::engine::model::system::{Barrier, Controller, Dynamics, children};
use crate::engine::model::{job::Job, problem::Problem};
use crate::engine::nn::mlp::EncloseWs;
use crate::engine::num::bound::Bound;
use crate::engine::num::interval::{Interval, inf_norm_rows, mul_up, sum_down};
use crate::engine::num::sets::BoxN;
use crate::engine::verify::certificate::{Assumption, Constant, Evidence, Provenance};
use crate::engine::verify::target::{Source, Target};

/// A map evaluated at many points at once (one simulator round trip for a
/// simulated target).
type BatchMap<'a> = &'a dyn Fn(&[Vec<f64>]) -> Vec<Vec<f64>>;

struct Node {
    upper: f64,
    b: BoxN,
}

impl PartialEq for Node {
    fn eq(&self, o: &Self) -> bool {
        self.upper == o.upper
    }
}
impl Eq for Node {}
impl PartialOrd for Node {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Node {
    fn cmp(&self, o: &Self) -> Ordering {
        self.upper.total_cmp(&o.upper)
    }
}

/// Branch and bound for `sup_b φ`: `upper(box)` is a sound bound of φ on a
/// box, `at(point)` a value of φ. The box with the largest bound is bisected
/// until the bound is within `rel_tol` of the best value found or `budget`
/// boxes were split. Returns `(sound upper bound, best value found)`: the
/// maximum of the bounds over a partition of `b` is a bound over `b`.
/// `cancel` is polled at every bisection; a cancelled search returns +∞,
/// which is sound and which the caller discards.
pub fn sup_bound(
    b: &BoxN,
    upper: &dyn Fn(&[Interval]) -> f64,
    at: &dyn Fn(&[f64]) -> f64,
    budget: usize,
    rel_tol: f64,
    cancel: &AtomicBool,
) -> (f64, f64) {
    let mut best = at(&b.center());
    let mut heap = BinaryHeap::new();
    heap.push(Node {
        upper: upper(&b.intervals()),
        b: b.clone(),
    });
    for _ in 0..budget {
        if cancel.load(AtomicOrdering::Relaxed) {
            return (f64::INFINITY, best);
        }
        let Some(top) = heap.peek() else { break };
        if top.upper <= best + rel_tol * best.abs().max(1e-12) {
            break;
        }
        let Some(top) = heap.pop() else { break };
        let (l, r) = top.b.bisect();
        for c in [l, r] {
            best = best.max(at(&c.center()));
            heap.push(Node {
                upper: upper(&c.intervals()),
                b: c,
            });
        }
    }
    let bound = heap.peek().map(|n| n.upper).unwrap_or(f64::INFINITY);
    (bound.max(best), best)
}

/// The hull of `f` over a box, tightened by splitting the box `2^n`-fold once.
fn image_hull(d: &Dynamics, b: &BoxN) -> Option<BoxN> {
    let n = d.n();
    let mut hull: Option<BoxN> = None;
    for c in children(b) {
        let mut out = vec![Interval::ZERO; n];
        d.enclose(&c.intervals(), &mut out).ok()?;
        let img = BoxN::from_intervals(&out);
        hull = Some(match hull {
            None => img,
            Some(h) => BoxN::new(
                (0..n).map(|j| h.lo[j].min(img.lo[j])).collect(),
                (0..n).map(|j| h.hi[j].max(img.hi[j])).collect(),
            ),
        });
    }
    hull
}

/// `image + W`, rounded outward.
fn plus_disturbance(image: &BoxN, w: Option<&BoxN>) -> BoxN {
    let Some(w) = w else {
        return image.clone();
    };
    let sum: Vec<Interval> = image
        .intervals()
        .into_iter()
        .zip(w.intervals())
        .map(|(a, b)| a + b)
        .collect();
    BoxN::from_intervals(&sum)
}

fn hull(a: &BoxN, b: &BoxN) -> BoxN {
    BoxN::new(
        (0..a.dim()).map(|j| a.lo[j].min(b.lo[j])).collect(),
        (0..a.dim()).map(|j| a.hi[j].max(b.hi[j])).collect(),
    )
}

const BUDGET: usize = 20_000;
const TOL: f64 = 1e-3;

/// Row-sum norm of columns `cols` of an interval Jacobian with `width` columns.
fn row_norm(jac: &[Interval], rows: usize, width: usize, cols: std::ops::Range<usize>) -> f64 {
    inf_norm_rows((0..rows).map(|i| cols.clone().map(move |j| jac[i * width + j].mag())))
}

fn point_row_norm(jac: &[f64], rows: usize, width: usize, cols: std::ops::Range<usize>) -> f64 {
    inf_norm_rows((0..rows).map(|i| cols.clone().map(move |j| jac[i * width + j])))
}

/// `(L_x, L_u)` of dynamics over `X × U`: `L_u` over the first `inputs`
/// columns after the state's (a family's program has its parameters after
/// them, and `xu` then holds Θ too, so both are suprema over the members).
fn dynamics_constants(
    d: &Dynamics,
    xu: &BoxN,
    inputs: usize,
    cancel: &AtomicBool,
) -> (Constant, Constant) {
    let (n, m) = (d.n(), d.m());
    let w = n + m;
    let exact = matches!(d, Dynamics::Linear { .. });
    let part = |cols: std::ops::Range<usize>| {
        let c2 = cols.clone();
        let upper = move |b: &[Interval]| {
            let mut out = vec![Interval::ZERO; n];
            let mut jac = vec![Interval::ZERO; n * w];
            match d.enclose_jacobian(b, &mut out, &mut jac) {
                Ok(()) => row_norm(&jac, n, w, cols.clone()),
                Err(_) => f64::INFINITY,
            }
        };
        let at = move |x: &[f64]| {
            let mut out = vec![0.0; n];
            let mut jac = vec![0.0; n * w];
            d.jacobian(x, &mut out, &mut jac);
            point_row_norm(&jac, n, w, c2.clone())
        };
        let (ub, _) = sup_bound(xu, &upper, &at, BUDGET, TOL, cancel);
        Constant {
            value: Bound::new(ub),
            provenance: if exact {
                Provenance::Exact
            } else {
                Provenance::Derived
            },
        }
    };
    (part(0..n), part(n..n + inputs))
}

/// `L_Δx = sup ‖∂f/∂x(x,u) − ∂f̂/∂x(x,v)‖` over `X × U × Û`.
fn mismatch_constant(
    f: &Dynamics,
    fh: &Dynamics,
    (x, u, v): (&BoxN, &BoxN, &BoxN),
    cancel: &AtomicBool,
) -> Constant {
    let (n, m, mh) = (f.n(), f.m(), fh.m());
    let b = x.product(u).product(v);
    let split = |p: &[Interval]| -> (Vec<Interval>, Vec<Interval>) {
        let xu = p[..n + m].to_vec();
        let mut xv = p[..n].to_vec();
        xv.extend_from_slice(&p[n + m..]);
        (xu, xv)
    };
    let upper = |p: &[Interval]| {
        let (xu, xv) = split(p);
        let mut o = vec![Interval::ZERO; n];
        let mut j1 = vec![Interval::ZERO; n * (n + m)];
        let mut j2 = vec![Interval::ZERO; n * (n + mh)];
        if f.enclose_jacobian(&xu, &mut o, &mut j1).is_err()
            || fh.enclose_jacobian(&xv, &mut o, &mut j2).is_err()
        {
            return f64::INFINITY;
        }
        let (j1, j2) = (&j1, &j2);
        inf_norm_rows(
            (0..n).map(|i| (0..n).map(move |j| (j1[i * (n + m) + j] - j2[i * (n + mh) + j]).mag())),
        )
    };
    let at = |p: &[f64]| {
        let mut xu = p[..n + m].to_vec();
        let mut xv = p[..n].to_vec();
        xv.extend_from_slice(&p[n + m..]);
        let mut o = vec![0.0; n];
        let mut j1 = vec![0.0; n * (n + m)];
        let mut j2 = vec![0.0; n * (n + mh)];
        f.jacobian(&xu, &mut o, &mut j1);
        fh.jacobian(&xv, &mut o, &mut j2);
        xu.clear();
        let (j1, j2) = (&j1, &j2);
        inf_norm_rows(
            (0..n).map(|i| (0..n).map(move |j| j1[i * (n + m) + j] - j2[i * (n + mh) + j])),
        )
    };
    let (ub, _) = sup_bound(&b, &upper, &at, BUDGET, TOL, cancel);
    let exact = matches!(f, Dynamics::Linear { .. }) && matches!(fh, Dynamics::Linear { .. });
    Constant {
        value: Bound::new(ub),
        provenance: if exact {
            Provenance::Exact
        } else {
            Provenance::Derived
        },
    }
}

fn controller_constant(k: &Controller, x: &BoxN, cancel: &AtomicBool) -> Constant {
    match k {
        Controller::Linear { gain, .. } => {
            // Saturation is 1-Lipschitz per coordinate: ‖G‖_∞ bounds sat(Gx + o).
            let v = inf_norm_rows(
                gain.row_iter()
                    .map(|row| row.iter().copied().collect::<Vec<_>>()),
            );
            Constant {
                value: Bound::new(v),
                provenance: Provenance::Exact,
            }
        }
        Controller::Mlp(net) => Constant {
            value: Bound::new(net.lipschitz_inf()),
            provenance: Provenance::Derived,
        },
        Controller::Expr { program, .. } => {
            let n = x.dim();
            let m = program.n_outputs();
            let wrt: Vec<usize> = (0..n).collect();
            let upper = |b: &[Interval]| {
                let mut o = vec![Interval::ZERO; m];
                let mut j = vec![Interval::ZERO; m * n];
                match program.jacobian_interval(b, &wrt, &mut o, &mut j) {
                    Ok(()) => row_norm(&j, m, n, 0..n),
                    Err(_) => f64::INFINITY,
                }
            };
            let at = |p: &[f64]| {
                let mut o = vec![0.0; m];
                let mut j = vec![0.0; m * n];
                program.jacobian(p, &wrt, &mut o, &mut j);
                point_row_norm(&j, m, n, 0..n)
            };
            Constant {
                value: Bound::new(sup_bound(x, &upper, &at, BUDGET, TOL, cancel).0),
                provenance: Provenance::Derived,
            }
        }
    }
}

/// `sup ‖∇B‖₁` over a box.
pub fn barrier_constant_on_box(b: &Barrier, over: &BoxN, cancel: &AtomicBool) -> Constant {
    match b {
        Barrier::Quadratic(q) => Constant {
            value: Bound::new(q.grad_l1_on_box(over)),
            provenance: Provenance::Exact,
        },
        Barrier::Mlp(net) => Constant {
            value: Bound::new(net.lipschitz_inf()),
            provenance: Provenance::Derived,
        },
        Barrier::Expr(_) => {
            let n = over.dim();
            let upper = |x: &[Interval]| {
                let mut g = vec![Interval::ZERO; n];
                let mut ws = EncloseWs::default();
                match b.enclose_gradient(x, &mut g, &mut ws) {
                    Ok(_) => g.iter().map(|v| v.mag()).sum(),
                    Err(_) => f64::INFINITY,
                }
            };
            let at = |x: &[f64]| {
                let iv: Vec<Interval> = x.iter().map(|v| Interval::point(*v)).collect();
                upper(&iv)
            };
            Constant {
                value: Bound::new(sup_bound(over, &upper, &at, BUDGET, TOL, cancel).0),
                provenance: Provenance::Derived,
            }
        }
    }
}

/// `f̂` at points `[x; v]` (`[x; v; θ]` for a family) through the target
/// (NaN rows after a failed call); `mh` inputs.
fn target_at(target: &Target, (n, mh): (usize, usize), points: &[Vec<f64>]) -> Vec<Vec<f64>> {
    at_points(n, points, |cols, out| {
        let (x, rest) = cols.split_at(n);
        let (v, theta) = rest.split_at(mh);
        target.eval_columns((x, v, theta), out, &mut Default::default());
    })
}

/// `f` at points `[x; u]` through the source (NaN rows after a failed call
/// of a simulated one).
fn source_at(source: &Source, n: usize, points: &[Vec<f64>]) -> Vec<Vec<f64>> {
    at_points(n, points, |cols, out| {
        source.eval_columns(cols.split_at(n), out, &mut Default::default());
    })
}

/// A map of `n` outputs evaluated column-wise (`eval`: the points' columns,
/// the outputs' columns), at points given and answered as rows.
fn at_points(
    n: usize,
    points: &[Vec<f64>],
    eval: impl FnOnce(&[&[f64]], &mut [&mut [f64]]),
) -> Vec<Vec<f64>> {
    let Some(width) = points.first().map(Vec::len) else {
        return Vec::new();
    };
    let cols: Vec<Vec<f64>> = (0..width)
        .map(|j| points.iter().map(|p| p[j]).collect())
        .collect();
    let col_refs: Vec<&[f64]> = cols.iter().map(Vec::as_slice).collect();
    let mut out = vec![vec![0.0; points.len()]; n];
    let mut out_refs: Vec<&mut [f64]> = out.iter_mut().map(Vec::as_mut_slice).collect();
    eval(&col_refs, &mut out_refs);
    (0..points.len())
        .map(|b| out.iter().map(|c| c[b]).collect())
        .collect()
}

/// The image of a simulated system `g` (`f` or `f̂`) over `X × U` under the
/// declared constants: `g(c) ± (L_x·r_x + L_u·r_u)` around the centre `c`
/// (rounded outward); `map` asks the simulator.
fn simulated_image(map: BatchMap, xv: &BoxN, n: usize, l_x: f64, l_u: f64) -> Option<BoxN> {
    let c = xv.center();
    let half = |range: std::ops::Range<usize>| {
        range
            .map(|j| (0.5 * (xv.hi[j] - xv.lo[j])).next_up())
            .fold(0.0, f64::max)
    };
    let spread = crate::engine::num::interval::sum_up(&[
        crate::engine::num::interval::mul_up(l_x, half(0..n)),
        crate::engine::num::interval::mul_up(l_u, half(n..xv.dim())),
    ]);
    let at = map(&[c]).pop()?;
    if !spread.is_finite() || at.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(BoxN::new(
        at.iter().map(|v| (v - spread).next_down()).collect(),
        at.iter().map(|v| (v + spread).next_up()).collect(),
    ))
}

/// All constants a transfer uses.
#[derive(Debug, Clone)]
pub struct Constants {
    pub l_x: Constant,
    pub l_u: Constant,
    pub l_xh: Constant,
    pub l_uh: Constant,
    pub l_dx: Constant,
    pub l_k: Constant,
    /// `sup ‖∇B‖₁` over `H`, a box containing `X` and the images of `f` and `f̂`.
    pub l_b_hull: Constant,
    /// `sup ‖∇B‖₁` over the sublevel set `{B ≤ 0}` (quadratic barriers).
    pub l_b_sublevel: Option<Constant>,
    pub hull: BoxN,
    /// Declared constants in use because nothing could be derived: the
    /// verdict is then conditional on them.
    pub assumptions: Vec<Assumption>,
    /// Declared constants that were not used, in words.
    pub warnings: Vec<String>,
}

impl Constants {
    /// The `L_B` the argument of docs/design.md §1.2 may use for this condition.
    pub fn l_b(&self, invariance: bool) -> Constant {
        match (&self.l_b_sublevel, invariance) {
            (Some(s), true) if s.value < self.l_b_hull.value => *s,
            _ => self.l_b_hull,
        }
    }

    pub fn to_json(&self, model: &Model) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        let mut put = |k: &str, c: &Constant| {
            m.insert(
                k.into(),
                serde_json::to_value(c).expect("constant serialises"),
            );
        };
        put("L_x", &self.l_x);
        put("L_u", &self.l_u);
        put("L_x_hat", &self.l_xh);
        put("L_u_hat", &self.l_uh);
        put("L_dx", &self.l_dx);
        put("L_k", &self.l_k);
        put("L_B", &self.l_b(model.condition.is_invariance()));
        put("L_B_hull", &self.l_b_hull);
        if let Some(s) = &self.l_b_sublevel {
            put("L_B_sublevel", s);
        }
        m
    }
}

/// Pairs drawn to test one declared constant: half far apart, half close.
const SAMPLED_PAIRS: usize = 8000;

/// What sampling saw of a declared constant: the evidence the certificate
/// keeps (the largest computed quotient, its rounding, its pair) and the
/// largest *proven* lower bound of an exact quotient, with its pair, which
/// is what refutes.
struct Sampled {
    evidence: Evidence,
    proven: (f64, [Vec<f64>; 2]),
}

/// The largest sampled difference quotient `‖g(p) − g(q)‖ / ‖p_V − q_V‖`
/// of `g` over a box, where `q` differs from `p` only in the coordinates
/// `vary`, and `p` is drawn from the whole box: a constant that must hold
/// for every value of the other coordinates is tested at random values of
/// them, never on a slice through the centre. Half the partners are drawn
/// anywhere, half within 1e-4 of the box's width (where a local slope
/// shows). An undefined quotient (NaN) counts as unbounded. `errors[i]`
/// bounds how far the computed `g_i` may lie from the exact one anywhere
/// in the box (0 for a simulator, whose answers are `f̂` by definition).
fn sampled_quotient(
    b: &BoxN,
    vary: std::ops::Range<usize>,
    seed: u64,
    g: BatchMap,
    errors: &[f64],
) -> Sampled {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = b.dim();
    let draw = |rng: &mut ChaCha8Rng, j: usize| {
        if b.hi[j] > b.lo[j] {
            rng.random_range(b.lo[j]..=b.hi[j])
        } else {
            b.lo[j]
        }
    };
    let mut pairs = Vec::with_capacity(SAMPLED_PAIRS);
    for k in 0..SAMPLED_PAIRS {
        let p: Vec<f64> = (0..n).map(|j| draw(&mut rng, j)).collect();
        let mut q = p.clone();
        for j in vary.clone() {
            q[j] = if k % 2 == 0 {
                draw(&mut rng, j)
            } else {
                let h = 1e-4 * (b.hi[j] - b.lo[j]);
                (p[j] + rng.random_range(-h..=h)).clamp(b.lo[j], b.hi[j])
            };
        }
        let den = vary
            .clone()
            .map(|j| (p[j] - q[j]).abs())
            .fold(0.0, f64::max);
        if den > 0.0 {
            pairs.push((p, q, den));
        }
    }
    let points: Vec<Vec<f64>> = pairs
        .iter()
        .flat_map(|(p, q, _)| [p.clone(), q.clone()])
        .collect();
    let values = g(&points);
    let mut best = Evidence {
        pairs: 0,
        max_quotient: 0.0,
        rounding: 0.0,
        witness: [b.lo.clone(), b.hi.clone()],
    };
    let mut proven = (0.0, [b.lo.clone(), b.hi.clone()]);
    for ((p, q, den), at) in pairs.into_iter().zip(values.chunks_exact(2)) {
        best.pairs += 1;
        let (quotient, lower) = quotient_with_lower_bound(&at[0], &at[1], den, errors);
        if quotient > best.max_quotient {
            best.max_quotient = quotient;
            best.rounding = (quotient - lower).max(0.0).next_up();
            best.witness = [p.clone(), q.clone()];
        }
        if lower > proven.0 {
            proven = (lower, [p, q]);
        }
    }
    Sampled {
        evidence: best,
        proven,
    }
}

/// The computed quotient `max_i |a_i − c_i| / den` and a lower bound of the
/// exact one: each computed value is within `errors[i]` of the exact, the
/// subtraction and `den = |p_j − q_j|` of two doubles round by a relative
/// `u` at most, and the bound is rounded down. An undefined difference
/// (NaN) makes both unbounded: it refutes any declaration.
fn quotient_with_lower_bound(a: &[f64], c: &[f64], den: f64, errors: &[f64]) -> (f64, f64) {
    let mut num = Bound::ZERO;
    let mut num_lower: f64 = 0.0;
    for ((a, c), e) in a.iter().zip(c).zip(errors) {
        let d = (a - c).abs();
        if d.is_nan() {
            return (f64::INFINITY, f64::INFINITY);
        }
        num = num.max(Bound::new(d));
        let exact_at_least = sum_down(&[(d * (1.0 - f64::EPSILON)).next_down(), -mul_up(2.0, *e)]);
        num_lower = num_lower.max(exact_at_least);
    }
    let quotient = num.get() / den;
    let den_upper = (den * (1.0 + f64::EPSILON)).next_up();
    let lower = if num_lower > 0.0 {
        (num_lower / den_upper).next_down()
    } else {
        0.0
    };
    (quotient, lower)
}

/// What a declaration is reconciled with: its name in the certificate, its
/// JSON path, the box it holds over, the coordinates it is about, the map,
/// and the map's rounding bound per output over the box.
struct Declaration<'a> {
    name: &'static str,
    path: &'static str,
    domain: &'a BoxN,
    vary: std::ops::Range<usize>,
    map: BatchMap<'a>,
    errors: &'a [f64],
}

/// The constants policy (ARCHITECTURE.md, "Constants"): a derived or exact
/// constant is always the one used; a declared one below it is a warning
/// and changes nothing. Only where nothing could be derived (the derived
/// bound is +∞) is a declared constant used, as an assumption with its
/// sampled evidence. A declaration that sampling refutes is a problem, with
/// the witness pair.
fn reconcile(
    derived: Constant,
    declared: Option<f64>,
    d: Declaration,
    out: &mut Reconciled,
) -> Constant {
    let Some(value) = declared else {
        return derived;
    };
    let Sampled { evidence, proven } = sampled_quotient(d.domain, d.vary, 7, d.map, d.errors);
    // A refutation is an excess that the rounding of the computed values
    // cannot explain (an undefined quotient is one): the exact quotient of
    // the pair is proven above the declaration.
    if proven.0 > value {
        let (lower, [a, c]) = proven;
        let quotient = if lower.is_finite() {
            format!("is at least {lower:.9} (after its rounding)")
        } else {
            "is undefined or unbounded".into()
        };
        out.problems.push(Problem {
            path: d.path.into(),
            message: format!(
                "declared Lipschitz constant {value} is too small: between {a:?} and {c:?} the difference quotient {quotient}"
            ),
        });
        return derived;
    }
    let excess_within_rounding = evidence.max_quotient > value;
    if excess_within_rounding {
        out.warnings.push(format!(
            "{} (at {}): the largest sampled quotient {:.12} exceeds the declared {value} by less than its rounding {:.3e}: not a refutation",
            d.name, d.path, evidence.max_quotient, evidence.rounding
        ));
    }
    if derived.value.get().is_finite() {
        if value < derived.value.get() {
            out.warnings.push(format!(
                "{} (at {}): declared {value} < derived {}; the derived one is used",
                d.name,
                d.path,
                derived.value.get()
            ));
        }
        return derived;
    }
    out.assumptions.push(Assumption {
        constant: d.name.into(),
        path: d.path.into(),
        value,
        evidence,
        excess_within_rounding,
    });
    Constant {
        value: Bound::new(value),
        provenance: Provenance::Declared,
    }
}

/// Rounding bounds of the maps whose declared constants are sampled, per
/// output over their domains (+∞ where none could be computed: then only a
/// NaN quotient refutes).
struct MapErrors {
    source: Vec<f64>,
    target: Vec<f64>,
    controller: Vec<f64>,
}

impl MapErrors {
    fn of(job: &Job, source: &Source, target: &Target) -> MapErrors {
        let model = job.model();
        let (n, m) = (job.n(), job.m_source());
        let xu = job.state().product(job.source_input()).intervals();
        let xv = job.state().product(job.target_input()).intervals();
        let unbounded = |len| vec![f64::INFINITY; len];
        MapErrors {
            // A simulator's answer is the system by definition: nothing to bound.
            source: match source.known() {
                Some(s) => s.rounding_bound(&xu).unwrap_or_else(|_| unbounded(n)),
                None => vec![0.0; n],
            },
            target: match target.known() {
                Some(t) => t.rounding_bound(&xv).unwrap_or_else(|_| unbounded(n)),
                None => vec![0.0; n],
            },
            controller: vec![
                model
                    .controller
                    .rounding_bound(&job.state().intervals())
                    .unwrap_or(f64::INFINITY);
                m
            ],
        }
    }
}

/// What reconciling the declared constants found.
#[derive(Default)]
struct Reconciled {
    problems: Vec<Problem>,
    warnings: Vec<String>,
    assumptions: Vec<Assumption>,
}

/// Derive every constant of the job, reconcile declared ones, and report
/// refuted declarations as problems (with their JSON path and witness).
pub fn compute(job: &Job) -> Result<Constants, Vec<Problem>> {
    let source = Source::of(job.model(), None);
    compute_with(
        job,
        (&source, &Target::of_job(job.model())),
        &AtomicBool::new(false),
    )
}

/// Nothing can be derived about a simulated target.
const UNBOUNDED: Constant = Constant {
    value: crate::engine::num::bound::Bound::INFINITY,
    provenance: Provenance::Derived,
};

/// [`compute`] for a source and a target seen through `source` and
/// `target`: for a simulated one the declarations are sampled through its
/// simulator (in one batch each). After a failed simulator call the result
/// is meaningless; the caller checks [`Target::failure`] and
/// [`Source::failure`] first.
pub fn compute_with(
    job: &Job,
    (source, target): (&Source, &Target),
    cancel: &AtomicBool,
) -> Result<Constants, Vec<Problem>> {
    compute_for(
        job,
        (source, target),
        job.model().disturbance.as_ref(),
        cancel,
    )
}

/// [`compute_with`] for the family `target` holds and the disturbance `w`
/// (a scaled family of the robustness search, docs/design.md §9.4). The
/// target's constants are suprema over `X × Û × Θ` (§9.1) and the hull
/// holds every member's image plus `W`.
pub fn compute_for(
    job: &Job,
    (source, target): (&Source, &Target),
    w: Option<&BoxN>,
    cancel: &AtomicBool,
) -> Result<Constants, Vec<Problem>> {
    let model = job.model();
    let x = job.state();
    let xu = x.product(job.source_input());
    let known = target.known();
    // `X × Û`, times Θ for a family (the declarations are sampled there too).
    let xv = match known {
        Some(t) => t.extended(&x.product(job.target_input())).1,
        None => x.product(job.target_input()),
    };
    let (l_x, l_u) = source.known().map_or((UNBOUNDED, UNBOUNDED), |f| {
        dynamics_constants(f, &xu, job.m_source(), cancel)
    });
    let (l_xh, l_uh) = known.map_or((UNBOUNDED, UNBOUNDED), |t| {
        dynamics_constants(t.extended(&xv).0, &xv, job.m_target(), cancel)
    });
    let l_dx = known.zip(source.known()).map_or(UNBOUNDED, |(t, f)| {
        let (dynamics, _) = t.extended(&xv);
        let v_theta = job.target_input().product(&t.theta_box());
        mismatch_constant(f, dynamics, (x, job.source_input(), &v_theta), cancel)
    });
    let l_k = controller_constant(&model.controller, x, cancel);
    let n = job.n();
    let (m, mh) = (job.m_source(), job.m_target());
    let source_map = |ps: &[Vec<f64>]| source_at(source, n, ps);
    let target_map = |ps: &[Vec<f64>]| target_at(target, (n, mh), ps);
    let controller_map = |ps: &[Vec<f64>]| {
        ps.iter()
            .map(|p| {
                let mut o = vec![0.0; m];
                model.controller.eval(p, &mut o);
                o
            })
            .collect()
    };
    let src_l = job.spec().source.lipschitz.clone().unwrap_or_default();
    let tgt_l = job.spec().target.lipschitz.clone().unwrap_or_default();
    let mut found = Reconciled::default();
    let errors = MapErrors::of(job, source, target);
    let declare = |name, path, domain, vary, map, errors| Declaration {
        name,
        path,
        domain,
        vary,
        map,
        errors,
    };
    let l_x = reconcile(
        l_x,
        src_l.x,
        declare(
            "L_x",
            "/source/lipschitz/x",
            &xu,
            0..n,
            &source_map,
            &errors.source,
        ),
        &mut found,
    );
    let l_u = reconcile(
        l_u,
        src_l.u,
        declare(
            "L_u",
            "/source/lipschitz/u",
            &xu,
            n..n + m,
            &source_map,
            &errors.source,
        ),
        &mut found,
    );
    let l_xh = reconcile(
        l_xh,
        tgt_l.x,
        declare(
            "L_x_hat",
            "/target/lipschitz/x",
            &xv,
            0..n,
            &target_map,
            &errors.target,
        ),
        &mut found,
    );
    let l_uh = reconcile(
        l_uh,
        tgt_l.u,
        declare(
            "L_u_hat",
            "/target/lipschitz/u",
            &xv,
            n..n + mh,
            &target_map,
            &errors.target,
        ),
        &mut found,
    );
    let l_k = reconcile(
        l_k,
        job.spec().source.controller.lipschitz,
        declare(
            "L_k",
            "/source/controller/lipschitz",
            x,
            0..n,
            &controller_map,
            &errors.controller,
        ),
        &mut found,
    );

    // ‖∂f/∂x − ∂f̂/∂x‖ ≤ L_x + L_x̂: all that is known of the mismatch when
    // either system is simulated, and as conditional as their declarations.
    let l_dx = match (known, source.known()) {
        (Some(_), Some(_)) => l_dx,
        _ => Constant {
            value: crate::engine::num::bound::Bound::new(crate::engine::num::interval::sum_up(&[
                l_x.value.get(),
                l_xh.value.get(),
            ])),
            provenance: Provenance::Declared,
        },
    };
    let mut h = x.clone();
    let images = [
        match source.known() {
            Some(f) => image_hull(f, &xu),
            None => simulated_image(&source_map, &xu, n, l_x.value.get(), l_u.value.get()),
        },
        match known {
            Some(t) => image_hull(t.extended(&xv).0, &xv),
            None => simulated_image(&target_map, &xv, n, l_xh.value.get(), l_uh.value.get()),
        }
        .map(|image| plus_disturbance(&image, w)),
    ];
    for image in images {
        match image {
            Some(img) => h = hull(&h, &img),
            None => found.problems.push(Problem {
                path: "/".into(),
                message:
                    "the image of the dynamics over the state and input sets could not be enclosed"
                        .into(),
            }),
        }
    }
    let barrier_map = |ps: &[Vec<f64>]| ps.iter().map(|p| vec![model.barrier.value(p)]).collect();
    let barrier_errors = [model
        .barrier
        .rounding_bound(&h.intervals())
        .unwrap_or(f64::INFINITY)];
    let l_b_hull = reconcile(
        barrier_constant_on_box(&model.barrier, &h, cancel),
        job.spec().barrier.lipschitz,
        declare(
            "L_B_hull",
            "/barrier/lipschitz",
            &h,
            0..n,
            &barrier_map,
            &barrier_errors,
        ),
        &mut found,
    );
    let l_b_sublevel = match &model.barrier {
        Barrier::Quadratic(q) => Some(Constant {
            value: Bound::new(q.grad_l1_on_sublevel()),
            provenance: Provenance::Exact,
        }),
        _ => None,
    };
    if !found.problems.is_empty() {
        return Err(found.problems);
    }
    Ok(Constants {
        l_x,
        l_u,
        l_xh,
        l_uh,
        l_dx,
        l_k,
        l_b_hull,
        l_b_sublevel,
        hull: h,
        assumptions: found.assumptions,
        warnings: found.warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `g(x) = (1 + 1e-11)·x` declared 1-Lipschitz: computed exactly (a
    /// simulator's answer, no rounding to allow for) the excess refutes;
    /// with values that may be off by 1e-9, pairs 1e-4 apart cannot tell
    /// 1e-11 from rounding, so the excess is reported, not taken for a proof.
    #[test]
    fn a_quotient_refutes_only_beyond_its_rounding() {
        let b = BoxN::new(vec![0.0], vec![1.0]);
        let slope = 1.0 + 1e-11;
        let g = |ps: &[Vec<f64>]| ps.iter().map(|p| vec![slope * p[0]]).collect();
        let exact = sampled_quotient(&b, 0..1, 7, &g, &[0.0]);
        assert!(exact.proven.0 > 1.0, "{:?}", exact.proven);
        assert!(exact.evidence.max_quotient > 1.0 && exact.evidence.rounding < 1e-14);
        let rounded = sampled_quotient(&b, 0..1, 7, &g, &[1e-9]);
        assert!(rounded.proven.0 < 1.0, "{:?}", rounded.proven);
        let e = &rounded.evidence;
        assert!(
            e.max_quotient > 1.0 && e.max_quotient - e.rounding <= 1.0,
            "{e:?}"
        );
    }

    /// The lower bound never exceeds the exact quotient, here where the
    /// computed values are off by exactly their bound.
    #[test]
    fn the_lower_bound_of_a_quotient_is_below_the_exact_one() {
        let (err, den) = (1e-6, 1e-3);
        // Exact values 0 and 1e-3 (quotient 1), computed 1e-6 apart from them.
        let (quotient, lower) = quotient_with_lower_bound(&[-err], &[1e-3 + err], den, &[err]);
        assert!(
            quotient > 1.0 && lower <= 1.0 && lower > 0.99,
            "{quotient} {lower}"
        );
        let undefined = quotient_with_lower_bound(&[f64::NAN], &[0.0], den, &[0.0]);
        assert_eq!(undefined, (f64::INFINITY, f64::INFINITY));
    }
}
