//! The generated examples (`examples/gen_chain6.rs`): their source
//! certificates pass, and on the six-state chain the local bound is checked
//! against dense sampling for a controller known in closed form — the exact
//! inverse `v = G·x` written as a ReLU network (`G·relu(x) − G·relu(−x)`),
//! so no training is needed; then the trained run as the README gives it,
//! which starts at the affine fit (the exact inverse) and must certify
//! there, and one with actuators too weak, which must not. Cost: a local
//! pass or a short training each, a few seconds in release mode.

mod common;

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::Verdict;
use cbc_transfer::engine::internals::Certifier;
use cbc_transfer::engine::internals::warm_start;
use cbc_transfer::engine::{
    Job, Limits, Mlp, MlpWeights,
    internals::{constants, source_check},
};
use nalgebra::DMatrix;
use serde_json::json;

fn doc(case: &str) -> serde_json::Value {
    let path = format!("{}/examples/{case}.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn job(case: &str) -> Job {
    Job::from_json(&doc(case), &Limits::default()).unwrap_or_else(|p| panic!("{case}: {p:?}"))
}

fn matrix(v: &serde_json::Value) -> DMatrix<f64> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

#[test]
fn chain6_passes_its_source_check_exactly() {
    let job = job("chain6");
    let consts = constants::compute(&job).unwrap();
    let report = source_check::check(&job, &consts, &|_| {}, &AtomicBool::new(false));
    assert!(report.passed, "{report:#?}");
    assert!(report.condition.method.starts_with("exact"), "{report:#?}");
}

/// `G` with `B̂·G = A − Â + B·gain`: the target input that reproduces the
/// source's next state (the chain changes only actuated rows, so it is exact).
fn chain6_gain() -> DMatrix<f64> {
    let d = doc("chain6");
    let (s, t) = (&d["source"], &d["target"]);
    let a = matrix(&s["dynamics"]["linear"]["A"]);
    let b = matrix(&s["dynamics"]["linear"]["B"]);
    let gain = matrix(&s["controller"]["linear"]["gain"]);
    let ah = matrix(&t["dynamics"]["linear"]["A"]);
    let bh = matrix(&t["dynamics"]["linear"]["B"]);
    let gap = &a - &ah + &b * &gain;
    let g = bh.clone().pseudo_inverse(1e-14).unwrap() * &gap;
    assert!((&bh * &g - &gap).amax() < 1e-12);
    g
}

/// `scale·G` as a ReLU network.
fn chain6_inverse(scale: f64) -> MlpWeights {
    let t = &doc("chain6")["target"];
    let g = chain6_gain() * scale;
    let rows: Vec<Vec<f64>> = (0..g.nrows())
        .map(|k| (0..g.ncols()).map(|j| g[(k, j)]).collect())
        .collect();
    common::linear_relu_weights(&rows, &t["input_set"])
}

#[test]
fn chain6_exact_inverse_certifies_and_dense_sampling_stays_below_the_bound() {
    let job = job("chain6");
    let (bound, verdict, rise) = common::certify(&job, &chain6_inverse(1.0), 100_000, 5);
    assert_eq!(verdict, Verdict::Certified, "bound {bound}");
    assert!(rise <= bound, "sampled rise {rise} above the bound {bound}");
}

/// An inverse three times too strong over-drives the end masses: its sampled rise
/// reaches η, so it must not be certified, and the bound must still cover
/// what sampling sees.
#[test]
fn chain6_a_wrong_inverse_is_not_certified() {
    let job = job("chain6");
    let (bound, verdict, rise) = common::certify(&job, &chain6_inverse(3.0), 100_000, 5);
    assert!(
        rise >= job.spec().barrier.eta,
        "the perturbation is too small: {rise}"
    );
    assert_eq!(verdict, Verdict::NotCertified);
    assert!(rise <= bound, "sampled rise {rise} above the bound {bound}");
}

/// The warm start is the exact inverse: the least-squares affine fit on the
/// relevant centres recovers `G` to the rounding of the fit.
#[test]
fn chain6_warm_start_fits_the_exact_inverse() {
    let job = job("chain6");
    let consts = constants::compute(&job).unwrap();
    let map = warm_start::fit(&job, &Certifier::new(&job, &consts), None).expect("a fit");
    let g = chain6_gain();
    let n = job.n();
    for v in 0..g.nrows() {
        for j in 0..n {
            let err = (map.gain[v * n + j] - g[(v, j)]).abs();
            assert!(err <= 1e-9 * g.amax(), "G[{v}][{j}]: {err}");
        }
        assert!(map.offset[v].abs() <= 1e-9, "offset {}", map.offset[v]);
    }
}

/// `cbc-transfer run examples/chain6.json` as the README gives it: trained
/// from the warm start, certified before the first step, and dense
/// sampling stays below the bound.
#[test]
fn chain6_trained_certifies_at_its_warm_start() {
    let cert = common::assert_trained_certifies(&job("chain6"), 100_000);
    assert_eq!(cert.training["certified_at_iteration"], 0);
    assert_eq!(cert.training["warm_start"], "affine");
}

/// Actuators too weak for the inverse (`Û` a sixth of what it needs on the
/// ellipsoid): trained, it must not certify, and sampling shows the
/// condition really fails.
#[test]
fn chain6_with_actuators_too_weak_is_not_certified_after_training() {
    let mut d = doc("chain6");
    d["target"]["input_set"] = json!({"lower": [-1.0, -1.0], "upper": [1.0, 1.0]});
    d["training"] = json!({"max_iterations": 1000});
    let job = Job::from_json(&d, &Limits::default()).unwrap();
    let (weights, cert) = common::transfer(&job);
    assert_eq!(cert.verdict, Verdict::NotCertified, "bound {}", cert.bound);
    let khat = Mlp::from_weights(&weights, None).unwrap();
    let rise = common::sampled_rise(&job, &khat, 100_000, 5);
    assert!(rise >= job.spec().barrier.eta, "too easy to fail: {rise}");
}
