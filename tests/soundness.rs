//! Inputs that once ended in a false `certified`, and the constants policy:
//! a declared constant never replaces a derived one, a point value never
//! escapes its rounding bound, and a verdict that rests on a declared
//! constant says so.

mod common;

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::{self, EngineError, Job, Limits, internals::constants};
use cbc_transfer::engine::{Certificate, Verdict};
use serde_json::{Value, json};

fn one_dimensional(source: &str, target: &str, controller: Value, barrier: Value) -> Value {
    json!({
        "name": "soundness",
        "state_set": {"lower": [-2.0], "upper": [2.0]},
        "initial_set": {"boxes": [{"lower": [-0.1], "upper": [0.1]}]},
        "unsafe_set": {"outside": {"lower": [-1.9], "upper": [1.9]}},
        "source": {
            "dynamics": {"expressions": [source]},
            "input_set": {"lower": [-1.0], "upper": [1.0]},
            "controller": controller
        },
        "target": {
            "dynamics": {"expressions": [target]},
            "input_set": {"lower": [-1.0], "upper": [1.0]}
        },
        "barrier": barrier,
        "eps": 0.01,
        "network": {"hidden": [8]},
        "training": {"max_iterations": 300, "check_every": 100, "batch_size": 256}
    })
}

fn parse(doc: &Value) -> Job {
    Job::from_json(doc, &Limits::default()).unwrap_or_else(|p| panic!("{p:?}"))
}

fn transfer(job: &Job) -> Result<Certificate, EngineError> {
    common::try_transfer(job, None).map(|(_, certificate)| certificate)
}

/// Repro 1: `k = sin(w(x1 − φ))` is −1 at every grid centre but +1 between
/// them; `L_u = 0` declared on the source. In truth `f(0.99) = 1.089`: the
/// closed loop leaves `S`. Tested on a slice through the centre of `X`
/// (`x1 = 0`, where `f` does not depend on `u`), the declaration used to pass.
fn declared_constant_job() -> Value {
    let mut doc = one_dimensional(
        "x1*(0.5 + 0.6*u1)",
        "x1*(0.5 + 0.6*sin(w*(x1 - phi))) + 0*u1",
        json!({"expression": ["sin(w*(x1 - phi))"],
               "params": {"w": 628.3185307179587, "phi": -1.9925}}),
        json!({"quadratic": {"P": [[1.0]], "r": 1.0}, "eta": 0.5}),
    );
    doc["target"]["dynamics"]["params"] = json!({"w": 628.3185307179587, "phi": -1.9925});
    doc["source"]["lipschitz"] = json!({"u": 0.0});
    doc
}

#[test]
fn a_declared_constant_below_the_derived_one_is_refuted_and_never_used() {
    let job = parse(&declared_constant_job());
    let problems =
        constants::compute(&job).expect_err("sampling over the whole domain refutes L_u = 0");
    assert!(
        problems
            .iter()
            .any(|p| p.path == "/source/lipschitz/u" && p.message.contains("too small")),
        "{problems:?}"
    );
    assert!(matches!(transfer(&job), Err(EngineError::Invalid(_))));
}

#[test]
fn a_true_declared_constant_below_the_derived_one_is_only_a_warning() {
    // 0.6·|x1| ≤ 1.2 is the truth over X × U; declaring 1.5 (above) is
    // accepted silently, declaring it where the derived one is smaller than
    // the declaration does nothing either: the derived constant is used.
    let mut doc = declared_constant_job();
    doc["source"]["lipschitz"] = json!({"u": 1.25});
    let job = parse(&doc);
    let consts = constants::compute(&job).expect("1.25 holds");
    assert_eq!(consts.l_u.provenance, engine::Provenance::Derived);
    assert!(consts.l_u.value.get() >= 1.2, "{}", consts.l_u.value.get());
    assert!(consts.assumptions.is_empty());
    // With the derived L_u = 1.2 the source condition fails, as it should.
    assert!(matches!(
        transfer(&job),
        Err(EngineError::SourceCheckFailed(_))
    ));
}

/// Repro 2: `(x1 + 1e16) − 1e16` is `x1` in the reals and 0 in f64 for every
/// `|x1| < 1`, so a relative slack on the computed value saw `B(f(x)) = −0.8`
/// where the truth is `B(x)`, up to 0 on `S`: (3) fails in the reals.
#[test]
fn cancellation_in_point_values_cannot_pass_the_source_check() {
    let f = "(x1 + 1e16) - 1e16 + 0.1*u1";
    let doc = one_dimensional(
        f,
        f,
        json!({"expression": ["0*x1"]}),
        json!({"quadratic": {"P": [[1.0]], "r": 0.8}, "eta": 0.4}),
    );
    let job = parse(&doc);
    match transfer(&job) {
        Err(EngineError::SourceCheckFailed(problems)) => {
            assert_eq!(problems[0].path, "/barrier/condition", "{problems:?}");
            assert!(problems[0].message.contains("(3)"), "{problems:?}");
        }
        other => panic!("expected a failed source check, got {other:?}"),
    }
}

/// `B = sqrt(x1²) − 1` has no derivable `L_B` (the slope of `sqrt` at 0 has
/// no enclosure), so the declared one is used — as an assumption. The job is
/// the shipped example (the service tests deploy it), with `l_b` declared.
fn assumed_barrier_job(l_b: f64) -> Value {
    let mut doc: Value =
        serde_json::from_str(include_str!("../examples/declared-barrier-constant.json"))
            .expect("the example parses");
    doc["barrier"]["lipschitz"] = json!(l_b);
    doc
}

#[test]
fn a_verdict_that_rests_on_a_declared_constant_is_conditional() {
    let job = parse(&assumed_barrier_job(1.0));
    let certificate = transfer(&job).expect("the transfer runs");
    assert_eq!(
        certificate.verdict,
        Verdict::CertifiedUnderAssumptions,
        "{:?}",
        certificate.reason
    );
    let [a] = certificate.assumptions.as_slice() else {
        panic!("one assumption: {:?}", certificate.assumptions)
    };
    assert_eq!(
        (a.constant.as_str(), a.path.as_str()),
        ("L_B_hull", "/barrier/lipschitz")
    );
    // |x| has slope 1 exactly: whatever the f64 quotients show above it lies
    // within their rounding, and the assumption says whether one did.
    let e = &a.evidence;
    assert!(
        e.pairs > 1000 && e.max_quotient - e.rounding <= 1.0,
        "{e:?}"
    );
    assert_eq!(a.excess_within_rounding, e.max_quotient > 1.0);
    let text = serde_json::to_value(&certificate).unwrap();
    assert_eq!(text["verdict"], "certified_under_assumptions");
}

#[test]
fn a_false_declared_constant_where_nothing_is_derived_is_refuted_with_its_witness() {
    let job = parse(&assumed_barrier_job(0.5));
    let problems = constants::compute(&job).expect_err("|x| has slope 1, not 0.5");
    assert!(problems[0].path == "/barrier/lipschitz" && problems[0].message.contains("between"));
}

/// The exact path for (3) on a linear closed loop `next = g·x + o` that
/// almost fixes the barrier's centre `c = 1`: the residual
/// `res = g·c + o − c ≈ 1.9e-12` is inside the path's tolerance, and
/// `g = 1 − 5e-13` makes the eigenvalue part `r·(g² − 1) ≈ −1e-12`. In the
/// reals the boundary point `x = 2` maps to `2 + 1.4e-12`, outside `S`, so (3)
/// is false for every η > 0; `B(next) = (g·y + res)² − r` exceeds the
/// eigenvalue part by the cross term `2·res·g·y ≈ 3.8e-12`, while `res²` alone
/// adds ~4e-24 and would pass η = 1e-13.
#[test]
fn the_exact_invariance_check_counts_the_residual_cross_term() {
    let (g, o) = (1.0 - 5e-13, 2.4e-12);
    assert!(((g + o) - 1.0 - 1.9e-12f64).abs() < 1e-15);
    let linear = json!({"A": [[0.0]], "B": [[1.0]]});
    let doc = json!({
        "name": "near-fixed centre",
        "state_set": {"lower": [-1.0], "upper": [3.0]},
        "initial_set": {"boxes": [{"lower": [0.9], "upper": [1.1]}]},
        "unsafe_set": {"outside": {"lower": [-0.5], "upper": [2.5]}},
        "source": {
            "dynamics": {"linear": linear},
            "input_set": {"lower": [-10.0], "upper": [10.0]},
            "controller": {"linear": {"gain": [[g]], "offset": [o]}}
        },
        "target": {"dynamics": {"linear": linear}, "input_set": {"lower": [-10.0], "upper": [10.0]}},
        "barrier": {"quadratic": {"P": [[1.0]], "r": 1.0, "center": [1.0]}, "eta": 1e-13},
        "eps": 0.01,
        "network": {"hidden": [8]},
        "training": {"max_iterations": 100, "check_every": 100, "batch_size": 256}
    });
    let job = parse(&doc);
    let consts = constants::compute(&job).expect("constants");
    let report = cbc_transfer::engine::internals::source_check::check(
        &job,
        &consts,
        &|_| {},
        &AtomicBool::new(false),
    );
    let condition = &report.condition;
    assert!(condition.method.starts_with("exact"), "{condition:?}");
    assert!(!condition.passed, "{condition:?}");
    assert!(condition.margin < -2e-12, "{condition:?}");
}

/// A contracting 1-D job whose target equals the source under `k̂ = 0`, so
/// `d = 0` and a certificate's bound is rounding alone.
fn contracting_job(barrier: Value) -> Job {
    parse(&one_dimensional(
        "0.5*x1 + 0.1*u1",
        "0.5*x1 + 0.12*u1",
        json!({"expression": ["0*x1"]}),
        barrier,
    ))
}

/// `L_B·max δ` is a bound, so it must be rounded up: for a `δ` where the
/// product rounds down to nearest, the nearest product lies below the exact
/// one. An expression barrier has no directional form, and the gradient form
/// on `next = [−2, 2]` is twice as large, so the global product decides.
#[test]
fn the_lipschitz_bound_of_a_box_is_rounded_up() {
    use cbc_transfer::engine::internals::Certifier;
    use cbc_transfer::engine::internals::Interval;
    let job = contracting_job(json!({"expression": "x1^2 - 1", "eta": 0.5}));
    let consts = constants::compute(&job).expect("constants");
    let certifier = Certifier::new(&job, &consts);
    let l_b = certifier.l_b.value.get();
    let delta = (1..1000)
        .map(|k| 0.1 + k as f64 * 1e-3)
        .find(|d: &f64| l_b.mul_add(*d, -(l_b * d)) > 0.0)
        .expect("some δ whose product with L_B rounds down");
    let next = [Interval::new(-2.0, 2.0)];
    let d = [Interval::new(-delta, delta)];
    let bound = certifier.barrier_bound(&[delta], &next, &d).get();
    assert!(
        (bound / (l_b * delta) - 1.0).abs() < 1e-15,
        "the global form decides: {bound} vs L_B = {l_b}"
    );
    assert!(
        l_b.mul_add(delta, -bound) <= 0.0,
        "{bound:e} is below L_B·δ = {l_b:e}·{delta:e}"
    );
}

/// The margin `η − bound` is what a client reads as room to spare, so it is
/// rounded down. Across these η at least one `η − bound` rounds up to nearest
/// (checked, so the test can fail), and the certificate's margin must stay
/// at or below the exact difference `s + e` (`s`, `e` by the error-free sum).
#[test]
fn the_margin_of_a_certificate_is_rounded_down() {
    use cbc_transfer::engine::internals::Trainer;
    use cbc_transfer::engine::internals::source_check;
    let zero = serde_json::from_value(json!({
        "input_dim": 1, "output_dim": 1, "activation": "relu",
        "layers": [{"weights": [[0.0]], "biases": [0.0]}, {"weights": [[0.0]], "biases": [0.0]}],
        "output_bounds": {"lower": [-1.0], "upper": [1.0]},
    }))
    .expect("weights");
    let khat = cbc_transfer::engine::Mlp::from_weights(&zero, None).expect("network");
    let cancel = AtomicBool::new(false);
    let mut rounded_up = 0;
    for k in 0..8 {
        let eta = 0.3 + 0.05 * k as f64 + 1e-9;
        let job = contracting_job(json!({"quadratic": {"P": [[1.0]], "r": 1.0}, "eta": eta}));
        let consts = constants::compute(&job).expect("constants");
        let source = source_check::check(&job, &consts, &|_| {}, &cancel);
        assert!(source.passed, "η = {eta}: {source:?}");
        let cert = Trainer::new(&job, &consts, &source).certificate(&khat, json!({}), &cancel);
        // Knuth's two-sum: s + e = η − bound exactly.
        let s = eta - cert.bound;
        let bb = s - eta;
        let e = (eta - (s - bb)) + (-cert.bound - bb);
        rounded_up += u32::from(e < 0.0);
        assert!(
            cert.margin < s || (cert.margin == s && e >= 0.0),
            "η = {eta}, bound {:e}: margin {:e} above η − bound (error {e:e})",
            cert.bound,
            cert.margin
        );
    }
    assert!(
        rounded_up > 0,
        "no η − bound rounded up: the test cannot fail"
    );
}

/// A source known only through a simulator: `x⁺ = peak − |x − x0| + 0·u`
/// (1-Lipschitz in `x`; 1.001 declared), with `B = x² − 0.25`. Near `x0` the
/// next state reaches `∂S` for `peak = 0.5`: `B(f(x)) > −η` for
/// `|x − x0| < 0.0101`, a window
/// that no grid centre (h = 0.1) lies in — only the `L·r` term between
/// centres can see it.
struct Tent {
    x0: f64,
    peak: f64,
    states: std::sync::atomic::AtomicU64,
}

impl cbc_transfer::engine::Simulator for Tent {
    fn step(
        &self,
        x: &[f64],
        _u: &[f64],
        rows: usize,
    ) -> Result<Vec<f64>, cbc_transfer::engine::SimulatorError> {
        self.states
            .fetch_add(rows as u64, std::sync::atomic::Ordering::Relaxed);
        Ok(x.iter().map(|v| self.peak - (v - self.x0).abs()).collect())
    }

    fn stats(&self) -> cbc_transfer::engine::SimulatorStats {
        cbc_transfer::engine::SimulatorStats {
            states: self.states.load(std::sync::atomic::Ordering::Relaxed),
            ..Default::default()
        }
    }
}

fn simulated_source_check(x0: f64, peak: f64) -> engine::SourceReport {
    let mut doc = one_dimensional(
        "0",
        "0.5*x1 + 0*u1",
        json!({"linear": {"gain": [[0.0]]}}),
        json!({"quadratic": {"P": [[1.0]], "r": 0.25}, "eta": 0.01, "condition": "invariance"}),
    );
    doc["state_set"] = json!({"lower": [-1.0], "upper": [1.0]});
    doc["unsafe_set"] = json!({"outside": {"lower": [-0.9], "upper": [0.9]}});
    doc["source"]["dynamics"] = json!({"simulator": {"url": "http://127.0.0.1:9/step"}});
    // Its answers are computed in f64: a slope of 1 to within rounding.
    doc["source"]["lipschitz"] = json!({"x": 1.001, "u": 1.0});
    doc["source_check"] = json!({"eps": 0.1});
    let job = parse(&doc);
    let sim = Tent {
        x0,
        peak,
        states: Default::default(),
    };
    let cancel = AtomicBool::new(false);
    let checked = engine::check(&job, None, Some(&sim), &cancel)
        .unwrap_or_else(|e| panic!("L_x = 1.001 holds and the simulator answers: {e}"));
    assert_eq!(checked.assumptions.len(), 2, "L_x and L_u are assumptions");
    assert!(checked.source_simulator.is_some_and(|s| s.states > 0));
    checked.source
}

#[test]
fn a_simulated_source_that_breaks_the_condition_between_grid_centres_fails_its_check() {
    // x0 = 0.03: the nearest centres (0.05, −0.05) are 0.02 and 0.08 away.
    let report = simulated_source_check(0.03, 0.5);
    let c = &report.condition;
    assert!(!report.passed && !c.passed, "{c:?}");
    assert!(c.cells_failed >= 1, "{c:?}");
    let worst = c.worst.as_ref().expect("the failing box");
    assert!(
        worst.value > -0.01 && worst.lower[0] <= 0.03 + 0.0101 && worst.upper[0] >= 0.03 - 0.0101,
        "the worst box is at the violation: {worst:?}"
    );
    let message = report.failure().expect("a message");
    assert!(
        message.starts_with("(3) the source condition fails (through the source's simulator"),
        "{message}"
    );
    // The same source lowered by 0.1 holds (B(f) ≤ 0.16 − 0.25): it passes,
    // so the failure above is the violation's, not the method's.
    let lowered = simulated_source_check(0.03, 0.4);
    assert!(lowered.passed, "{:?}", lowered.condition);
}
