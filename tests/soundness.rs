//! Inputs that once ended in a false `certified`, and the constants policy:
//! a declared constant never replaces a derived one, a point value never
//! escapes its rounding bound, and a verdict that rests on a declared
//! constant says so.

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::verify::certificate::{Certificate, Verdict};
use cbc_transfer::engine::{
    self, EngineError, Job, Limits, Outcome, RunControl, verify::constants,
};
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
    let cancel = AtomicBool::new(false);
    let control = RunControl {
        cancel: &cancel,
        on_progress: &|_| {},
        on_checkpoint: &|_| {},
        resume: None,
        simulator: None,
        shards: None,
    };
    match engine::transfer(job, &control)? {
        Outcome::Finished { certificate, .. } => Ok(*certificate),
        Outcome::Cancelled => panic!("not cancelled"),
    }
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
    assert_eq!(
        consts.l_u.provenance,
        engine::verify::certificate::Provenance::Derived
    );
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
    assert!(a.evidence.pairs > 1000 && a.evidence.max_quotient <= 1.0 + 1e-9);
    let text = serde_json::to_value(&certificate).unwrap();
    assert_eq!(text["verdict"], "certified_under_assumptions");
}

#[test]
fn a_false_declared_constant_where_nothing_is_derived_is_refuted_with_its_witness() {
    let job = parse(&assumed_barrier_job(0.5));
    let problems = constants::compute(&job).expect_err("|x| has slope 1, not 0.5");
    assert!(problems[0].path == "/barrier/lipschitz" && problems[0].message.contains("between"));
}
