//! The soundness torture test: small random jobs (1-D and 2-D; polynomial,
//! trigonometric and deliberately ill-conditioned expressions; declared
//! constants, some false; hidden oscillations between grid centres; exact
//! inverse networks with random perturbations; coupled barriers). Whenever
//! the engine says the bound holds, the source condition it verified and the
//! target condition it certified are checked at 10⁴ states of the region
//! with an evaluator written apart from the engine's: the expressions are
//! built here as trees and evaluated in double-double arithmetic
//! (`twofloat`, about 106 bits), so f64 cancellation cannot hide a violation
//! from it.
//!
//! Metamorphic: the same jobs rewritten in other coordinates — the states
//! scaled by `2^±20` (with `P`, the sets, `ε`, the dynamics, the controllers
//! and a declared `L_u` rescaled to match), permuted, reflected, translated,
//! and `P` written upper-triangular, lower-triangular or symmetric — describe
//! the same transfer, so the engine must reach the same verdict with the same
//! margin, and the double-double check must hold for the rewritten job too.
//! Powers of two and dyadic sets keep the rewriting exact: what changes is
//! only how the numbers are written, which is what validation and every
//! tolerance must not care about.

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::Verdict;
use cbc_transfer::engine::{self, EngineError, Job, Limits, Mlp, MlpWeights};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use twofloat::TwoFloat;

/// An expression in `x1..xn`, `u1..um`, rendered for the engine and
/// evaluated here independently.
#[derive(Clone, Debug)]
enum E {
    X(usize),
    U(usize),
    C(f64),
    /// A parameter of the target, `th{k+1}`: the case's `params[k]`.
    P(usize),
    Add(Box<E>, Box<E>),
    Sub(Box<E>, Box<E>),
    Mul(Box<E>, Box<E>),
    Sin(Box<E>),
}

fn add(a: E, b: E) -> E {
    E::Add(Box::new(a), Box::new(b))
}
fn sub(a: E, b: E) -> E {
    E::Sub(Box::new(a), Box::new(b))
}
fn mul(a: E, b: E) -> E {
    E::Mul(Box::new(a), Box::new(b))
}
fn sin(a: E) -> E {
    E::Sin(Box::new(a))
}

impl E {
    /// The expression as the job writes it: a parameter whose interval is
    /// a point is written as its number (so a one-plant case is written as
    /// it always was), else by its name.
    fn render(&self, params: &[[f64; 2]]) -> String {
        let go = |e: &E| e.render(params);
        match self {
            E::X(i) => format!("x{}", i + 1),
            E::U(i) => format!("u{}", i + 1),
            E::C(c) => format!("({c:?})"),
            E::P(k) if params[*k][0] == params[*k][1] => format!("({:?})", params[*k][0]),
            E::P(k) => format!("th{}", k + 1),
            E::Add(a, b) => format!("({} + {})", go(a), go(b)),
            E::Sub(a, b) => format!("({} - {})", go(a), go(b)),
            E::Mul(a, b) => format!("({} * {})", go(a), go(b)),
            E::Sin(a) => format!("sin({})", go(a)),
        }
    }

    /// The value at state `x`, input `u` and member `theta` of Θ.
    fn eval(&self, x: &[TwoFloat], u: &[TwoFloat], theta: &[TwoFloat]) -> TwoFloat {
        let go = |e: &E| e.eval(x, u, theta);
        match self {
            E::X(i) => x[*i],
            E::U(i) => u[*i],
            E::C(c) => TwoFloat::from(*c),
            E::P(k) => theta[*k],
            E::Add(a, b) => go(a) + go(b),
            E::Sub(a, b) => go(a) - go(b),
            E::Mul(a, b) => go(a) * go(b),
            E::Sin(a) => go(a).sin(),
        }
    }
}

/// One generated transfer, with what the independent check needs.
#[derive(Clone)]
struct Case {
    n: usize,
    family: Family,
    source: Vec<E>,
    target: Vec<E>,
    controller: Vec<E>,
    /// Θ: the target's parameters `th1, th2, …` as intervals (a point when
    /// both ends are equal).
    params: Vec<[f64; 2]>,
    /// `W`, added to the target's next state.
    disturbance: Option<[Vec<f64>; 2]>,
    /// `B = (x − c)ᵀP(x − c) − 1`, `P` symmetric.
    p: Vec<Vec<f64>>,
    centre: Vec<f64>,
    /// Written into the job as this (the form is the same).
    writing: Writing,
    state: [Vec<f64>; 2],
    initial: [Vec<f64>; 2],
    /// The unsafe set is the state set minus this box's interior.
    inner: [Vec<f64>; 2],
    eps: f64,
    eta: f64,
    /// Declared `(L_x, L_u)` of the source.
    lipschitz: Option<(f64, f64)>,
    khat: MlpWeights,
}

/// How `P` is written in the job document: the same quadratic form.
#[derive(Clone, Copy, Debug)]
enum Writing {
    Symmetric,
    Upper,
    Lower,
}

impl Case {
    fn doc(&self) -> Value {
        let n = self.n;
        let written: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| match (self.writing, i.cmp(&j)) {
                        (Writing::Symmetric, _) | (_, std::cmp::Ordering::Equal) => self.p[i][j],
                        (Writing::Upper, std::cmp::Ordering::Less)
                        | (Writing::Lower, std::cmp::Ordering::Greater) => 2.0 * self.p[i][j],
                        _ => 0.0,
                    })
                    .collect()
            })
            .collect();
        let boxed = |b: &[Vec<f64>; 2]| json!({"lower": b[0], "upper": b[1]});
        let inputs = json!({"lower": vec![-1.0; n], "upper": vec![1.0; n]});
        let mut doc = json!({
            "name": format!("torture {:?}", self.family),
            "state_set": boxed(&self.state),
            "initial_set": {"boxes": [boxed(&self.initial)]},
            "unsafe_set": {"outside": boxed(&self.inner)},
            "source": {
                "dynamics": {"expressions": self.source.iter().map(|e| e.render(&[])).collect::<Vec<_>>()},
                "input_set": inputs,
                "controller": {"expression": self.controller.iter().map(|e| e.render(&[])).collect::<Vec<_>>()}
            },
            "target": {
                "dynamics": {"expressions": self.target.iter().map(|e| e.render(&self.params)).collect::<Vec<_>>()},
                "input_set": inputs
            },
            "barrier": {
                "quadratic": {"P": written, "r": 1.0, "center": self.centre},
                "eta": self.eta
            },
            "eps": self.eps,
            "certification": {"max_depth": 3}
        });
        let intervals: serde_json::Map<String, Value> = (self.params.iter().enumerate())
            .filter(|(_, p)| p[0] < p[1])
            .map(|(k, p)| (format!("th{}", k + 1), json!(p)))
            .collect();
        if !intervals.is_empty() {
            doc["target"]["dynamics"]["params"] = Value::Object(intervals);
        }
        if let Some(w) = &self.disturbance {
            doc["target"]["disturbance"] = boxed(w);
        }
        if let Some((l_x, l_u)) = self.lipschitz {
            doc["source"]["lipschitz"] = json!({"u": l_u, "x": l_x});
        }
        doc
    }
}

/// The families of dynamics rows: what each does to the f64 evaluator.
#[derive(Clone, Copy, Debug)]
enum Family {
    Linear,
    Trigonometric,
    /// `c·((x + C) − C)`: the identity times `c` in the reals, 0 in f64 for
    /// `C = 1e16` and `|x| < 1`.
    Cancelling,
    /// The controller oscillates between grid centres, the target follows
    /// it through its own expression, and `L_u` is declared.
    HiddenOscillation,
}

fn generate(seed: u64) -> Case {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = rng.random_range(1..=2usize);
    let family = [
        Family::Linear,
        Family::Trigonometric,
        Family::Cancelling,
        Family::HiddenOscillation,
    ][rng.random_range(0..4)];
    let eps = if n == 1 { 0.004 } else { 0.04 };
    let diagonal: Vec<f64> = (0..n).map(|_| rng.random_range(1.0..1.2)).collect();
    let mut p: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| if i == j { diagonal[i] } else { 0.0 })
                .collect()
        })
        .collect();
    if n == 2 && rng.random_bool(0.5) {
        // A coupled form: what a triangular writing changes if misread.
        let q = rng.random_range(-0.2..0.2) * (diagonal[0] * diagonal[1]).sqrt();
        (p[0][1], p[1][0]) = (q, q);
    }
    let eta = rng.random_range(0.05..0.6);
    let (mut source, mut target, mut controller, mut inverse) = (vec![], vec![], vec![], vec![]);
    // The target's coefficients are parameters, points here ([`as_family`]
    // widens them).
    let mut params: Vec<[f64; 2]> = Vec::new();
    for i in 0..n {
        // Cancelling rows come close to the identity, where f64's loss of
        // `x` matters most to the source condition.
        let c = match family {
            Family::Cancelling => rng.random_range(0.5..1.0),
            _ => rng.random_range(0.2..0.8),
        };
        let big = [1e8, 1e12, 1e16][rng.random_range(0..3)];
        let b = rng.random_range(0.2..0.6);
        let b_hat = b * rng.random_range(0.7..1.3);
        let c_hat = c + rng.random_range(-0.05..0.05);
        let g = rng.random_range(-0.9..0.3);
        let state = |c: E| match family {
            Family::Cancelling => mul(c, sub(add(E::X(i), E::C(big)), E::C(big))),
            Family::Trigonometric => add(mul(c, E::X(i)), mul(E::C(0.1), sin(E::X(i)))),
            _ => mul(c, E::X(i)),
        };
        let (pc, pb) = (params.len(), params.len() + 1);
        match family {
            Family::HiddenOscillation => {
                let w = 2.0 * std::f64::consts::PI / eps * rng.random_range(1..4) as f64;
                let k = sin(mul(
                    E::C(w),
                    sub(E::X(i), E::C(rng.random_range(-2.0..2.0))),
                ));
                source.push(mul(E::X(i), add(E::C(c), mul(E::C(b), E::U(i)))));
                target.push(add(
                    mul(E::X(i), add(E::P(pc), mul(E::P(pb), k.clone()))),
                    mul(E::C(0.0), E::U(i)),
                ));
                params.extend([[c, c], [b, b]]);
                controller.push(k);
                inverse.push(vec![0.0; n]);
            }
            _ => {
                source.push(add(state(E::C(c)), mul(E::C(b), E::U(i))));
                target.push(add(state(E::P(pc)), mul(E::P(pb), E::U(i))));
                params.extend([[c_hat, c_hat], [b_hat, b_hat]]);
                controller.push(mul(E::C(g), E::X(i)));
                // The exact inverse, v = (b·g·x + (c − ĉ)·x)/b̂ (ignoring the
                // saturation), times a random factor near 1.
                let mut row = vec![0.0; n];
                row[i] = (b * g + c - c_hat) / b_hat * rng.random_range(0.9..1.1);
                inverse.push(row);
            }
        }
    }
    // Some declarations are true, some false; the engine must never let one
    // replace a derived constant.
    let lipschitz =
        (matches!(family, Family::HiddenOscillation) || rng.random_bool(0.3)).then(|| {
            let l_u = if rng.random_bool(0.5) {
                0.0
            } else {
                rng.random_range(0.0..1.5)
            };
            (rng.random_range(0.0..2.0), l_u)
        });
    // Dyadic ends, so that every rewriting below moves them exactly.
    let cube = |a: f64| [vec![-a; n], vec![a; n]];
    Case {
        n,
        family,
        source,
        target,
        controller,
        params,
        disturbance: None,
        p,
        centre: vec![0.0; n],
        writing: Writing::Symmetric,
        state: cube(2.0),
        initial: cube(0.125),
        inner: cube(1.875),
        eps,
        eta,
        lipschitz,
        khat: linear_network(&inverse),
    }
}

/// How wide [`as_family`] made a case.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Width {
    /// One plant, as [`generate`] made it.
    Point,
    /// Tolerances of at most 10⁻⁴ of the values: the verdict rarely moves.
    Narrow,
    /// Tolerances of 5–50 % and a disturbance of up to 5 % of `S`'s
    /// radius: wide enough to change what holds.
    Wide,
}

/// The case as a family, drawn from `seed` apart from [`generate`]'s own
/// draws (so that the one-plant cases stay what they were): 3 in 10 stay
/// one plant, 4 in 10 get narrow tolerances, 3 in 10 wide ones. Each
/// coefficient of the target becomes an interval around its value with
/// probability 0.7, and `W` a box around 0 with probability 0.6.
fn as_family(case: Case, seed: u64) -> Case {
    family_of(case, seed).0
}

fn family_of(mut case: Case, seed: u64) -> (Case, Width) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0fa3_1117);
    let (width, relative) = match rng.random_range(0..10) {
        0..3 => return (case, Width::Point),
        3..7 => (Width::Narrow, 10f64.powf(rng.random_range(-9.0..-4.0))),
        _ => (Width::Wide, rng.random_range(0.05..0.5)),
    };
    for p in &mut case.params {
        if rng.random_bool(0.7) {
            let half = relative * p[0].abs().max(0.1) * rng.random_range(0.2..1.0);
            *p = [p[0] - half, p[0] + half];
        }
    }
    if rng.random_bool(0.6) {
        let w = relative * rng.random_range(0.0..0.1);
        case.disturbance = Some([vec![-w; case.n], vec![w; case.n]]);
    }
    (case, width)
}

/// A ReLU network computing `v = A·x` exactly: `relu(Ax) − relu(−Ax)`,
/// clamped to `[−1, 1]`.
fn linear_network(a: &[Vec<f64>]) -> MlpWeights {
    let (m, n) = (a.len(), a[0].len());
    let mut hidden: Vec<Vec<f64>> = a.to_vec();
    hidden.extend(
        a.iter()
            .map(|row| row.iter().map(|v| -v).collect::<Vec<_>>()),
    );
    let out: Vec<Vec<f64>> = (0..m)
        .map(|i| {
            (0..2 * m)
                .map(|j| {
                    if j == i {
                        1.0
                    } else if j == i + m {
                        -1.0
                    } else {
                        0.0
                    }
                })
                .collect()
        })
        .collect();
    serde_json::from_value(json!({
        "input_dim": n, "output_dim": m, "activation": "relu",
        "layers": [
            {"weights": hidden, "biases": vec![0.0; 2 * m]},
            {"weights": out, "biases": vec![0.0; m]}
        ],
        "output_bounds": {"lower": vec![-1.0; m], "upper": vec![1.0; m]}
    }))
    .expect("a weights document")
}

/// New coordinates `x'_i = s·σ_i·x_{π(i)} + t_i`: a scale `s` (a power of
/// two), a permutation `π`, signs `σ` and a translation `t` (a multiple of
/// `s/8`), and how `P` is written.
#[derive(Clone, Debug)]
struct Rewrite {
    scale: f64,
    perm: Vec<usize>,
    sign: Vec<f64>,
    shift: Vec<f64>,
    writing: Writing,
}

impl Rewrite {
    fn random(n: usize, rng: &mut ChaCha8Rng) -> Rewrite {
        let scale = 2f64.powi([-20, 0, 20][rng.random_range(0..3)]);
        let mut perm: Vec<usize> = (0..n).collect();
        if n == 2 && rng.random_bool(0.5) {
            perm.swap(0, 1);
        }
        let sign = (0..n)
            .map(|_| if rng.random_bool(0.5) { -1.0 } else { 1.0 })
            .collect();
        let shift = (0..n)
            .map(|_| {
                if rng.random_bool(0.3) {
                    0.0
                } else {
                    scale * f64::from(rng.random_range(-24..=24)) / 8.0
                }
            })
            .collect();
        let writing = [Writing::Symmetric, Writing::Upper, Writing::Lower][rng.random_range(0..3)];
        Rewrite {
            scale,
            perm,
            sign,
            shift,
            writing,
        }
    }

    /// The old coordinate `x_j` in the new ones: `(x'_i − t_i)/(s·σ_i)`, `π(i) = j`.
    fn old_state(&self, j: usize) -> E {
        let i = self
            .perm
            .iter()
            .position(|&k| k == j)
            .expect("a permutation");
        mul(
            E::C(1.0 / (self.scale * self.sign[i])),
            sub(E::X(i), E::C(self.shift[i])),
        )
    }

    fn substitute(&self, e: &E) -> E {
        let go = |a: &E| Box::new(self.substitute(a));
        match e {
            E::X(j) => self.old_state(*j),
            E::U(_) | E::C(_) | E::P(_) => e.clone(),
            E::Add(a, b) => E::Add(go(a), go(b)),
            E::Sub(a, b) => E::Sub(go(a), go(b)),
            E::Mul(a, b) => E::Mul(go(a), go(b)),
            E::Sin(a) => E::Sin(go(a)),
        }
    }

    /// Dynamics rows in the new coordinates: `f'_i = s·σ_i·f_{π(i)}(x) + t_i`.
    fn dynamics(&self, f: &[E]) -> Vec<E> {
        (0..f.len())
            .map(|i| {
                let row = self.substitute(&f[self.perm[i]]);
                add(
                    mul(E::C(self.scale * self.sign[i]), row),
                    E::C(self.shift[i]),
                )
            })
            .collect()
    }

    /// A box in the new coordinates (exact: dyadic ends, power-of-two scale).
    fn boxed(&self, b: &[Vec<f64>; 2]) -> [Vec<f64>; 2] {
        let end =
            |i: usize, k: usize| self.scale * self.sign[i] * b[k][self.perm[i]] + self.shift[i];
        let n = b[0].len();
        let (a, c): (Vec<f64>, Vec<f64>) = (0..n).map(|i| (end(i, 0), end(i, 1))).unzip();
        [
            a.iter().zip(&c).map(|(a, c)| a.min(*c)).collect(),
            a.iter().zip(&c).map(|(a, c)| a.max(*c)).collect(),
        ]
    }

    /// `k̂'(x') = k̂(x)`: the first layer reads the old coordinates.
    fn network(&self, w: &MlpWeights) -> MlpWeights {
        let mut w = w.clone();
        let first = &mut w.layers[0];
        for (row, bias) in first.weights.iter_mut().zip(first.biases.iter_mut()) {
            let old = row.clone();
            for (i, v) in row.iter_mut().enumerate() {
                *v = old[self.perm[i]] / (self.scale * self.sign[i]);
            }
            *bias -= row.iter().zip(&self.shift).map(|(v, t)| v * t).sum::<f64>();
        }
        w
    }

    fn apply(&self, case: &Case) -> Case {
        let n = case.n;
        let p = (0..n)
            .map(|i| {
                (0..n)
                    .map(|k| {
                        case.p[self.perm[i]][self.perm[k]] * self.sign[i] * self.sign[k]
                            / (self.scale * self.scale)
                    })
                    .collect()
            })
            .collect();
        let centre = (0..n)
            .map(|i| self.scale * self.sign[i] * case.centre[self.perm[i]] + self.shift[i])
            .collect();
        Case {
            n,
            family: case.family,
            source: self.dynamics(&case.source),
            target: self.dynamics(&case.target),
            controller: case.controller.iter().map(|k| self.substitute(k)).collect(),
            params: case.params.clone(),
            // `w` moves with the states, without the translation.
            disturbance: case.disturbance.as_ref().map(|w| {
                let moved = Rewrite {
                    shift: vec![0.0; n],
                    ..self.clone()
                };
                moved.boxed(w)
            }),
            p,
            centre,
            writing: self.writing,
            state: self.boxed(&case.state),
            initial: self.boxed(&case.initial),
            inner: self.boxed(&case.inner),
            eps: case.eps * self.scale,
            eta: case.eta,
            // ‖f(x, u) − f(x, v)‖ scales with the states; in `x` both sides do.
            lipschitz: case.lipschitz.map(|(l_x, l_u)| (l_x, l_u * self.scale)),
            khat: self.network(&case.khat),
        }
    }
}

/// `(x − c)ᵀP(x − c) − 1` in double-double.
fn barrier(case: &Case, x: &[TwoFloat]) -> TwoFloat {
    let y: Vec<TwoFloat> = x
        .iter()
        .zip(&case.centre)
        .map(|(x, c)| *x - TwoFloat::from(*c))
        .collect();
    let mut value = TwoFloat::from(-1.0);
    for (i, row) in case.p.iter().enumerate() {
        for (j, p) in row.iter().enumerate() {
            value += y[i] * y[j] * *p;
        }
    }
    value
}

/// What the engine said about a case.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Said {
    /// Validation refused the job.
    Invalid,
    /// A declared constant was refuted.
    Refuted,
    /// The source certificate does not hold.
    SourceFails,
    /// A verdict on `k̂`, with its margin.
    Decided { holds: bool, margin: f64 },
}

fn engine_says(case: &Case) -> (Said, Option<Job>) {
    let Ok(job) = Job::from_json(&case.doc(), &Limits::default()) else {
        return (Said::Invalid, None);
    };
    let mlp = Mlp::from_weights(&case.khat, None).expect("valid network");
    let certificate = match engine::verify(&job, &mlp, json!({}), None, &AtomicBool::new(false)) {
        Ok(certificate) => certificate,
        Err(EngineError::Invalid(_)) => return (Said::Refuted, Some(job)),
        Err(EngineError::SourceCheckFailed(_)) => return (Said::SourceFails, Some(job)),
        Err(e) => panic!("{e}"),
    };
    let said = Said::Decided {
        holds: certificate.verdict != Verdict::NotCertified,
        margin: certificate.margin,
    };
    (said, Some(job))
}

/// The engine's bound on the rise when it certified the case.
fn engine_bound(case: &Case) -> Option<f64> {
    match engine_says(case).0 {
        Said::Decided {
            holds: true,
            margin,
        } => Some(case.eta - margin),
        _ => None,
    }
}

/// A member of Θ × W: a corner half the time (every parameter and every
/// `w_i` at one of its ends), else uniform.
fn member(case: &Case, rng: &mut ChaCha8Rng) -> (Vec<TwoFloat>, Vec<TwoFloat>) {
    let corner = rng.random_bool(0.5);
    let mut pick = |lo: f64, hi: f64| {
        let v = match (corner, lo < hi) {
            (_, false) => lo,
            (true, true) => [lo, hi][rng.random_range(0..2)],
            (false, true) => rng.random_range(lo..=hi),
        };
        TwoFloat::from(v)
    };
    let theta = case.params.iter().map(|p| pick(p[0], p[1])).collect();
    let w = match &case.disturbance {
        Some([lo, hi]) => lo.iter().zip(hi).map(|(l, h)| pick(*l, *h)).collect(),
        None => vec![TwoFloat::from(0.0); case.n],
    };
    (theta, w)
}

/// Check the source condition and the target condition at 10⁴ states of
/// `S = {B ≤ 0}` in double-double, each for a member of Θ × W drawn anew:
/// `B(f̂_θ(x, k̂(x)) + w) ≤ 0`, and the rise over the source's next state
/// at most the certificate's `bound` (what the engine claims to have
/// bounded over every member). Returns the first violation.
fn violation(case: &Case, seed: u64, bound: f64) -> Option<String> {
    let n = case.n;
    let mlp = Mlp::from_weights(&case.khat, None).expect("valid network");
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let [lo, hi] = &case.state;
    let mut checked = 0;
    while checked < 10_000 {
        // The middle half of the state set, where S lies.
        let x: Vec<f64> = (0..n)
            .map(|j| {
                let (mid, quarter) = (0.5 * (lo[j] + hi[j]), 0.25 * (hi[j] - lo[j]));
                rng.random_range(mid - quarter..mid + quarter)
            })
            .collect();
        let xd: Vec<TwoFloat> = x.iter().map(|v| TwoFloat::from(*v)).collect();
        if barrier(case, &xd) > TwoFloat::from(0.0) {
            continue;
        }
        checked += 1;
        // The source controller, saturated to U = [−1, 1].
        let u: Vec<TwoFloat> = case
            .controller
            .iter()
            .map(|k| {
                let v = k.eval(&xd, &[], &[]);
                if v > TwoFloat::from(1.0) {
                    TwoFloat::from(1.0)
                } else if v < TwoFloat::from(-1.0) {
                    TwoFloat::from(-1.0)
                } else {
                    v
                }
            })
            .collect();
        let next: Vec<TwoFloat> = case.source.iter().map(|f| f.eval(&xd, &u, &[])).collect();
        let b_next = barrier(case, &next);
        if b_next > TwoFloat::from(-case.eta) {
            return Some(format!(
                "source condition verified, but B(f(x)) = {:e} > -eta at x = {x:?}",
                b_next.hi()
            ));
        }
        // The served controller is the f64 network, evaluated as served.
        let v: Vec<TwoFloat> = mlp.eval(&x).iter().map(|v| TwoFloat::from(*v)).collect();
        let (theta, w) = member(case, &mut rng);
        let next_hat: Vec<TwoFloat> = (case.target.iter().zip(&w))
            .map(|(f, w)| f.eval(&xd, &v, &theta) + *w)
            .collect();
        let b_hat = barrier(case, &next_hat);
        let member = || {
            let theta: Vec<f64> = theta.iter().map(|t| t.hi()).collect();
            let w: Vec<f64> = w.iter().map(|t| t.hi()).collect();
            format!("at x = {x:?}, theta = {theta:?}, w = {w:?}")
        };
        if b_hat > TwoFloat::from(0.0) {
            return Some(format!(
                "certified, but B(f̂_θ(x, k̂(x)) + w) = {:e} > 0 {}",
                b_hat.hi(),
                member()
            ));
        }
        let rise = (b_hat - b_next).hi();
        if rise > bound {
            return Some(format!(
                "certified with bound {bound:e}, but the rise B(f̂_θ(x, k̂(x)) + w) − B(f(x, k(x))) = {rise:e} {}",
                member()
            ));
        }
    }
    None
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn whatever_the_engine_certifies_holds_at_dense_samples(seed in any::<u64>()) {
        let case = as_family(generate(seed), seed);
        if let Some(bound) = engine_bound(&case)
            && let Some(why) = violation(&case, seed, bound)
        {
            prop_assert!(false, "seed {seed}: {why}\njob: {}", case.doc());
        }
    }
}

/// Random families, on fixed seeds: whatever the engine certifies for a
/// family holds, at dense samples, for the members drawn (corners of Θ × W
/// half the time), its rise within the certificate's bound. Narrow and wide
/// families must each be both certified and not among these seeds, or this
/// checks too little (an engine that enclosed the nominal member `θ₀` only
/// fails it: wide families it certifies have members that rise past its bound).
#[test]
fn what_the_engine_certifies_for_a_random_family_holds_for_every_member_drawn() {
    let mut seen = std::collections::BTreeMap::<(&str, bool), usize>::new();
    for seed in 0..40u64 {
        let (case, width) = family_of(generate(2000 + seed), 2000 + seed);
        let bound = engine_bound(&case);
        let kind = match width {
            Width::Point => "point",
            Width::Narrow => "narrow",
            Width::Wide => "wide",
        };
        *seen.entry((kind, bound.is_some())).or_default() += 1;
        if let Some(bound) = bound
            && let Some(why) = violation(&case, seed, bound)
        {
            panic!("seed {}: {why}\njob: {}", 2000 + seed, case.doc());
        }
    }
    eprintln!("families (width, certified): {seen:?}");
    for kind in ["narrow", "wide"] {
        for certified in [true, false] {
            assert!(
                seen.get(&(kind, certified)).is_some_and(|n| *n >= 2),
                "too few {kind} families with certified = {certified}: {seen:?}"
            );
        }
    }
}

/// The generator must produce jobs that the engine certifies, or the
/// property above checks nothing.
#[test]
fn the_generator_yields_certified_jobs_in_every_dimension() {
    let mut certified = [0, 0];
    for seed in 0..40 {
        let case = generate(seed);
        if engine_bound(&case).is_some() {
            certified[case.n - 1] += 1;
        }
    }
    assert!(
        certified.iter().all(|c| *c >= 3),
        "certified per dimension: {certified:?}"
    );
}

/// How far two margins of the same transfer written in two coordinate
/// systems may differ: each is `η − bound`, and the bounds differ only by
/// the rounding of the point values and enclosures the rewriting moves
/// (relative ~1e-15 of the magnitudes; the translated states are up to 3×
/// larger than the untranslated ones).
fn margin_tolerance(eta: f64) -> f64 {
    1e-9 * eta
}

/// Every rewriting of a job into other coordinates gets the untransformed
/// job's verdict, with its margin, and what it certifies holds in
/// double-double. Seeds are fixed (so that CI sees the same jobs); each
/// job is rewritten three ways, each way drawn from every kind of rewriting.
#[test]
fn rewriting_a_job_in_other_coordinates_changes_nothing() {
    let (mut decided, mut coupled_triangular, mut scaled) = (0, 0, 0);
    let mut widest: f64 = 0.0;
    for seed in 0..24u64 {
        let case = generate(1000 + seed);
        let (said, _) = engine_says(&case);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for _ in 0..3 {
            let rewrite = Rewrite::random(case.n, &mut rng);
            let moved = rewrite.apply(&case);
            let (moved_said, _) = engine_says(&moved);
            let context = || {
                format!(
                    "seed {}: {rewrite:?}\noriginal: {said:?}\nrewritten: {moved_said:?}\njob: {}",
                    1000 + seed,
                    moved.doc()
                )
            };
            match (said, moved_said) {
                (
                    Said::Decided { holds, margin },
                    Said::Decided {
                        holds: h,
                        margin: m,
                    },
                ) => {
                    assert!(
                        (margin - m).abs() <= margin_tolerance(case.eta),
                        "margins differ by {:e}: {}",
                        (margin - m).abs(),
                        context()
                    );
                    assert_eq!(holds, h, "{}", context());
                    widest = widest.max((margin - m).abs() / case.eta);
                    if h && let Some(why) = violation(&moved, seed, moved.eta - m) {
                        panic!("{why}: {}", context());
                    }
                    decided += 1;
                }
                (a, b) => assert_eq!(a, b, "{}", context()),
            }
            if case.p.len() == 2
                && case.p[0][1] != 0.0
                && !matches!(rewrite.writing, Writing::Symmetric)
            {
                coupled_triangular += 1;
            }
            scaled += usize::from(rewrite.scale != 1.0);
        }
    }
    eprintln!(
        "{decided} rewritings decided, {coupled_triangular} coupled forms written triangular, \
         {scaled} scaled; largest margin difference {widest:e} η"
    );
    assert!(
        decided >= 12 && coupled_triangular >= 6 && scaled >= 24,
        "too few rewritings test anything: {decided} decided, {coupled_triangular} coupled forms written triangular, {scaled} scaled"
    );
}
