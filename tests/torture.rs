//! The soundness torture test: small random jobs (1-D and 2-D; polynomial,
//! trigonometric and deliberately ill-conditioned expressions; declared
//! constants, some false; hidden oscillations between grid centres; exact
//! inverse networks with random perturbations; target families with interval
//! coefficients and a disturbance box). Whenever the engine says the bound
//! holds, the source condition it verified and the target condition it
//! certified (for a family, at a member and a disturbance drawn per state) are
//! checked at 10⁴ states of the region with an evaluator
//! written apart from the engine's: the expressions are built here as trees
//! and evaluated in double-double arithmetic (`twofloat`, about 106 bits),
//! so f64 cancellation cannot hide a violation from it.

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::learn::train::Trainer;
use cbc_transfer::engine::verify::certificate::Verdict;
use cbc_transfer::engine::{
    Job, Limits, Mlp, MlpWeights,
    verify::{constants, source_check},
};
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
    /// A parameter of the target family (`th1`, `th2`, …).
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
    fn render(&self) -> String {
        match self {
            E::X(i) => format!("x{}", i + 1),
            E::U(i) => format!("u{}", i + 1),
            E::C(c) => format!("({c:?})"),
            E::P(i) => format!("th{}", i + 1),
            E::Add(a, b) => format!("({} + {})", a.render(), b.render()),
            E::Sub(a, b) => format!("({} - {})", a.render(), b.render()),
            E::Mul(a, b) => format!("({} * {})", a.render(), b.render()),
            E::Sin(a) => format!("sin({})", a.render()),
        }
    }

    fn eval(&self, x: &[TwoFloat], u: &[TwoFloat]) -> TwoFloat {
        self.eval_member(x, u, &[])
    }

    /// The value for the family's member `theta`.
    fn eval_member(&self, x: &[TwoFloat], u: &[TwoFloat], theta: &[f64]) -> TwoFloat {
        let ev = |e: &E| e.eval_member(x, u, theta);
        match self {
            E::X(i) => x[*i],
            E::U(i) => u[*i],
            E::C(c) => TwoFloat::from(*c),
            E::P(i) => TwoFloat::from(theta[*i]),
            E::Add(a, b) => ev(a) + ev(b),
            E::Sub(a, b) => ev(a) - ev(b),
            E::Mul(a, b) => ev(a) * ev(b),
            E::Sin(a) => ev(a).sin(),
        }
    }
}

/// One generated transfer, with what the independent check needs.
struct Case {
    doc: Value,
    n: usize,
    source: Vec<E>,
    target: Vec<E>,
    controller: Vec<E>,
    /// Diagonal of `P` in `B = Σ p_i x_i² − 1`.
    p: Vec<f64>,
    eta: f64,
    khat: MlpWeights,
    /// The target family's parameter intervals `th1, th2, …` (empty for
    /// one plant) and the disturbance's radius per row (`W` a centred box;
    /// empty without one).
    theta: Vec<(f64, f64)>,
    w: Vec<f64>,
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
    let p: Vec<f64> = (0..n).map(|_| rng.random_range(1.0..1.2)).collect();
    let eta = rng.random_range(0.05..0.6);
    let (mut source, mut target, mut controller, mut inverse) = (vec![], vec![], vec![], vec![]);
    // Half the cases (but hidden oscillations) have a target family: each
    // row's ĉ and b̂ become intervals around the nominal ones.
    // Drawn from a generator of their own, so that a case without a family
    // is the case it always was.
    let mut family_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0fa3_11e5);
    let is_family = !matches!(family, Family::HiddenOscillation) && family_rng.random_bool(0.5);
    let mut theta: Vec<(f64, f64)> = Vec::new();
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
        match family {
            Family::HiddenOscillation => {
                let w = 2.0 * std::f64::consts::PI / eps * rng.random_range(1..4) as f64;
                let k = sin(mul(
                    E::C(w),
                    sub(E::X(i), E::C(rng.random_range(-2.0..2.0))),
                ));
                source.push(mul(E::X(i), add(E::C(c), mul(E::C(b), E::U(i)))));
                target.push(add(
                    mul(E::X(i), add(E::C(c), mul(E::C(b), k.clone()))),
                    mul(E::C(0.0), E::U(i)),
                ));
                controller.push(k);
                inverse.push(vec![0.0; n]);
            }
            _ => {
                source.push(add(state(E::C(c)), mul(E::C(b), E::U(i))));
                let (c_coef, b_coef) = if is_family {
                    // Narrow families mostly, so that many certify; wide
                    // ones, where only the enclosure over Θ keeps the
                    // engine from certifying what some member breaks.
                    let wide = family_rng.random_bool(0.3);
                    let dc = family_rng.random_range(0.0..if wide { 0.4 } else { 0.02 });
                    let db = family_rng.random_range(0.0..if wide { 0.6 } else { 0.05 });
                    theta.push((c_hat - dc, c_hat + dc));
                    theta.push((b_hat * (1.0 - db), b_hat * (1.0 + db)));
                    (E::P(theta.len() - 2), E::P(theta.len() - 1))
                } else {
                    (E::C(c_hat), E::C(b_hat))
                };
                target.push(add(state(c_coef), mul(b_coef, E::U(i))));
                controller.push(mul(E::C(g), E::X(i)));
                // The exact inverse, v = (b·g·x + (c − ĉ)·x)/b̂ (ignoring the
                // saturation), times a random factor near 1.
                let mut row = vec![0.0; n];
                row[i] = (b * g + c - c_hat) / b_hat * rng.random_range(0.9..1.1);
                inverse.push(row);
            }
        }
    }
    let mut doc = json!({
        "name": format!("torture {seed} {family:?}"),
        "state_set": {"lower": vec![-2.0; n], "upper": vec![2.0; n]},
        "initial_set": {"boxes": [{"lower": vec![-0.1; n], "upper": vec![0.1; n]}]},
        "unsafe_set": {"outside": {"lower": vec![-1.9; n], "upper": vec![1.9; n]}},
        "source": {
            "dynamics": {"expressions": source.iter().map(E::render).collect::<Vec<_>>()},
            "input_set": {"lower": vec![-1.0; n], "upper": vec![1.0; n]},
            "controller": {"expression": controller.iter().map(E::render).collect::<Vec<_>>()}
        },
        "target": {
            "dynamics": {"expressions": target.iter().map(E::render).collect::<Vec<_>>()},
            "input_set": {"lower": vec![-1.0; n], "upper": vec![1.0; n]}
        },
        "barrier": {
            "quadratic": {
                "P": (0..n).map(|i| (0..n).map(|j| if i == j { p[i] } else { 0.0 }).collect::<Vec<_>>()).collect::<Vec<_>>(),
                "r": 1.0
            },
            "eta": eta
        },
        "eps": eps,
        "certification": {"max_depth": 3}
    });
    if matches!(family, Family::HiddenOscillation) || rng.random_bool(0.3) {
        // Some declarations are true, some false; the engine must never
        // let one replace a derived constant.
        let l_u = if rng.random_bool(0.5) {
            0.0
        } else {
            rng.random_range(0.0..1.5)
        };
        doc["source"]["lipschitz"] = json!({"u": l_u, "x": rng.random_range(0.0..2.0)});
    }
    let params: serde_json::Map<String, Value> = theta
        .iter()
        .enumerate()
        .map(|(q, (lo, hi))| (format!("th{}", q + 1), json!([lo, hi])))
        .collect();
    if !params.is_empty() {
        doc["target"]["dynamics"]["params"] = Value::Object(params);
    }
    let w: Vec<f64> = if is_family && family_rng.random_bool(0.5) {
        (0..n).map(|_| family_rng.random_range(0.0..0.01)).collect()
    } else {
        Vec::new()
    };
    if !w.is_empty() {
        let lower: Vec<f64> = w.iter().map(|r| -r).collect();
        doc["target"]["disturbance"] = json!({"lower": lower, "upper": w});
    }
    Case {
        doc,
        n,
        source,
        target,
        controller,
        p,
        eta,
        khat: linear_network(&inverse),
        theta,
        w,
    }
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

fn barrier(p: &[f64], x: &[TwoFloat]) -> TwoFloat {
    p.iter()
        .zip(x)
        .fold(TwoFloat::from(-1.0), |s, (p, x)| s + *x * *x * *p)
}

/// What the engine said about a case: `None` where it refused the job or
/// its source check failed (nothing was claimed), else whether it certified.
fn engine_verdict(case: &Case) -> Option<(Job, bool)> {
    let job = Job::from_json(&case.doc, &Limits::default()).ok()?;
    let consts = constants::compute(&job).ok()?;
    let report = source_check::check(&job, &consts, &|_| {}, &AtomicBool::new(false));
    if !report.passed {
        return None;
    }
    let mlp = Mlp::from_weights(&case.khat, None).expect("valid network");
    let trainer = Trainer::new(&job, &consts, &report);
    let certificate = trainer.certificate(&mlp, json!({}), &AtomicBool::new(false));
    let holds = certificate.verdict != Verdict::NotCertified;
    Some((job, holds))
}

/// Check the source condition and the target condition at 10⁴ states of
/// `S = {B ≤ 0}` in double-double; returns the first violation.
fn violation(case: &Case, job: &Job, seed: u64) -> Option<String> {
    let n = case.n;
    let mlp = Mlp::from_weights(&case.khat, None).expect("valid network");
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let lo = job.state().lo.clone();
    let mut checked = 0;
    while checked < 10_000 {
        let x: Vec<f64> = (0..n)
            .map(|j| rng.random_range(lo[j] * 0.5..-lo[j] * 0.5))
            .collect();
        let xd: Vec<TwoFloat> = x.iter().map(|v| TwoFloat::from(*v)).collect();
        if barrier(&case.p, &xd) > TwoFloat::from(0.0) {
            continue;
        }
        checked += 1;
        // The source controller, saturated to U = [−1, 1].
        let u: Vec<TwoFloat> = case
            .controller
            .iter()
            .map(|k| {
                let v = k.eval(&xd, &[]);
                if v > TwoFloat::from(1.0) {
                    TwoFloat::from(1.0)
                } else if v < TwoFloat::from(-1.0) {
                    TwoFloat::from(-1.0)
                } else {
                    v
                }
            })
            .collect();
        let next: Vec<TwoFloat> = case.source.iter().map(|f| f.eval(&xd, &u)).collect();
        let b_next = barrier(&case.p, &next);
        if b_next > TwoFloat::from(-case.eta) {
            return Some(format!(
                "source condition verified, but B(f(x)) = {:e} > -eta at x = {x:?}",
                b_next.hi()
            ));
        }
        // The served controller is the f64 network, evaluated as served.
        let v: Vec<TwoFloat> = mlp.eval(&x).iter().map(|v| TwoFloat::from(*v)).collect();
        // A family: a member and a disturbance per state, a corner of Θ
        // and of W half the time.
        let corner = rng.random_bool(0.5);
        let mut pick = |r: (f64, f64)| match corner {
            true if rng.random_bool(0.5) => r.1,
            true => r.0,
            false if r.0 < r.1 => rng.random_range(r.0..=r.1),
            false => r.0,
        };
        let theta: Vec<f64> = case.theta.iter().map(|r| pick(*r)).collect();
        let w: Vec<f64> = case.w.iter().map(|r| pick((-r, *r))).collect();
        let next_hat: Vec<TwoFloat> = case
            .target
            .iter()
            .enumerate()
            .map(|(i, f)| {
                f.eval_member(&xd, &v, &theta) + TwoFloat::from(w.get(i).copied().unwrap_or(0.0))
            })
            .collect();
        let b_hat = barrier(&case.p, &next_hat);
        if b_hat > TwoFloat::from(0.0) {
            return Some(format!(
                "certified, but B(f̂_θ(x, k̂(x)) + w) = {:e} > 0 at x = {x:?}, θ = {theta:?}, w = {w:?}",
                b_hat.hi()
            ));
        }
    }
    None
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn whatever_the_engine_certifies_holds_at_dense_samples(seed in any::<u64>()) {
        let case = generate(seed);
        if let Some((job, true)) = engine_verdict(&case)
            && let Some(why) = violation(&case, &job, seed)
        {
            prop_assert!(false, "seed {seed}: {why}\njob: {}", case.doc);
        }
    }
}

/// The generator must produce jobs that the engine certifies, or the
/// property above checks nothing.
#[test]
fn the_generator_yields_certified_jobs_in_every_dimension() {
    let (mut certified, mut families) = ([0, 0], 0);
    for seed in 0..40 {
        let case = generate(seed);
        if let Some((_, true)) = engine_verdict(&case) {
            certified[case.n - 1] += 1;
            families += usize::from(!case.theta.is_empty());
        }
    }
    assert!(
        certified.iter().all(|c| *c >= 3) && families >= 3,
        "certified per dimension: {certified:?}, of them families: {families}"
    );
}
