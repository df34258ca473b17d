//! The four-state nonlinear example (`examples/gen_cartpole.rs`): its
//! source certificate passes only through the adaptive source check, a
//! source controller that breaks condition (3) near one point is refused
//! with a failing box at that point, and the exact inverse of the weaker
//! actuator (`v = k(x)/0.8`, written as a ReLU network, so no training is
//! needed) certifies with dense sampling below the bound, while an inverse
//! a quarter as strong does not; what the check verifies is never more than
//! sampling allows; the warm start recovers that inverse and the trained run
//! certifies at it. The cubic variant (`examples/cartpole-cubic.json`),
//! whose exact inverse is not affine, certifies only after training beyond
//! the affine warm start, with dense sampling below its bound; the bound at
//! a box's centre, which stops bisection, is never above what bisection
//! around that centre reaches. Cost: seven source checks (~3 s each), three
//! local passes of a few seconds each and one training run (~40 s) in
//! release mode.

mod common;

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::Barrier;
use cbc_transfer::engine::BoxN;
use cbc_transfer::engine::Verdict;
use cbc_transfer::engine::internals::warm_start;
use cbc_transfer::engine::{
    Job, Limits, Mlp, MlpWeights,
    internals::{Certifier, constants, source_check},
};
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};

/// The actuator gain of the example's target.
const WEAK: f64 = 0.8;

fn doc() -> Value {
    example("cartpole")
}

fn example(name: &str) -> Value {
    let path = format!("{}/examples/{name}.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn job(doc: &Value) -> Job {
    Job::from_json(doc, &Limits::default()).unwrap_or_else(|p| panic!("{p:?}"))
}

fn gain(doc: &Value) -> Vec<f64> {
    serde_json::from_value(doc["source"]["controller"]["linear"]["gain"][0].clone()).unwrap()
}

fn source_report(job: &Job) -> source_check::SourceReport {
    let consts = constants::compute(job).unwrap();
    source_check::check(job, &consts, &|_| {}, &AtomicBool::new(false))
}

#[test]
fn cartpole_passes_its_source_check_adaptively() {
    let report = source_report(&job(&doc()));
    assert!(report.passed, "{report:#?}");
    assert!(
        report.condition.method.contains("refined"),
        "the global grid bound alone cannot decide it: {}",
        report.condition.method
    );
}

/// A point of `S` near its boundary along the cart position, where `k` is
/// far from saturation: `0.9` of the way out.
fn near_boundary(job: &Job) -> Vec<f64> {
    let Barrier::Quadratic(q) = &job.model().barrier else {
        panic!("quadratic barrier")
    };
    vec![0.9 * (q.r / q.p[(0, 0)]).sqrt(), 0.0, 0.0, 0.0]
}

/// How much an input change of `du` at `p` changes `B(f(p, ·))`.
fn rise_of(job: &Job, p: &[f64], du: f64) -> f64 {
    let model = job.model();
    let mut xu = p.to_vec();
    xu.push(0.0);
    model.controller.eval(p, &mut xu[4..]);
    let mut next = vec![0.0; 4];
    model.known_source().eval(&xu, &mut next);
    let before = model.barrier.value(&next);
    xu[4] += du;
    model.known_source().eval(&xu, &mut next);
    model.barrier.value(&next) - before
}

/// The LQR controller plus a bump of height 1 on the ℓ1 ball of radius
/// `rho` around `p`, in the direction that raises `B`: condition (3) fails
/// there and nowhere else.
fn bumped(doc: &Value, p: &[f64], rho: f64, sign: f64) -> Value {
    let mut d = doc.clone();
    let k = gain(doc);
    d["source"]["controller"] = json!({
        "expression": ["ka*x1 + kb*x2 + kc*x3 + kd*x4 + s*max(0, 1 - (abs(x1 - pa) + abs(x2 - pb) + abs(x3 - pc) + abs(x4 - pd))/rho)"],
        "params": {
            "ka": k[0], "kb": k[1], "kc": k[2], "kd": k[3],
            "pa": p[0], "pb": p[1], "pc": p[2], "pd": p[3], "rho": rho, "s": sign,
        },
    });
    d
}

#[test]
fn a_source_controller_wrong_near_one_point_is_refused_there() {
    let plain = job(&doc());
    let p = near_boundary(&plain);
    let rho = 0.2 * p[0];
    let sign = rise_of(&plain, &p, 1.0).signum();
    let eta = plain.spec().barrier.eta;
    assert!(
        rise_of(&plain, &p, sign) > 10.0 * eta,
        "the bump must break (3) at its centre"
    );
    let doc = bumped(&doc(), &p, rho, sign);
    let report = source_report(&job(&doc));
    assert!(!report.passed);
    let condition = &report.condition;
    assert!(!condition.passed, "{report:#?}");
    let worst = condition.worst.as_ref().expect("a failing box");
    let distance: f64 = (0..4)
        .map(|j| (worst.lower[j] - p[j]).max(p[j] - worst.upper[j]).max(0.0))
        .sum();
    assert!(
        distance < rho,
        "the failing box {worst:?} is not at the bump around {p:?}"
    );
    let message = report.failure().unwrap();
    assert!(
        message.contains("(3) the source condition fails") && message.contains("worst cell lower"),
        "{message}"
    );
    assert!(
        condition.cells_failed * 20 < condition.cells_checked,
        "only the bump's cells fail: {} of {}",
        condition.cells_failed,
        condition.cells_checked
    );
}

/// `scale · k(x)/0.8` as a ReLU network (`G·relu(x) − G·relu(−x)`), clamped to `Û`.
fn inverse(doc: &Value, scale: f64) -> MlpWeights {
    let g: Vec<f64> = gain(doc).iter().map(|k| scale * k / WEAK).collect();
    common::linear_relu_weights(&[g], &doc["target"]["input_set"])
}

#[test]
fn cartpole_exact_inverse_certifies_and_dense_sampling_stays_below_the_bound() {
    let doc = doc();
    let (bound, verdict, rise) = common::certify(&job(&doc), &inverse(&doc, 1.0), 20_000, 11);
    assert_eq!(verdict, Verdict::Certified, "bound {bound}");
    assert!(rise <= bound, "sampled rise {rise} above the bound {bound}");
}

/// With a wider `Û` the inverse no longer saturates where `k` does, so it
/// differs from the source there — but only outside `S`, where nothing needs
/// to hold. Boxes whose centre lies outside `S` must then be refined until
/// they drop out of `R`, not failed for their centre's bound.
#[test]
fn cartpole_an_inverse_that_differs_only_outside_s_certifies() {
    let mut doc = doc();
    doc["target"]["input_set"] = json!({"lower": [-5.0], "upper": [5.0]});
    let (bound, verdict, rise) = common::certify(&job(&doc), &inverse(&doc, 1.0), 20_000, 11);
    assert_eq!(verdict, Verdict::Certified, "bound {bound}");
    assert!(rise <= bound, "sampled rise {rise} above the bound {bound}");
}

/// An inverse a quarter as strong as the exact one under-drives the weaker
/// actuator: its sampled rise reaches η, so it must not be certified, and
/// the bound must still cover what sampling sees.
#[test]
fn cartpole_an_inverse_a_quarter_as_strong_is_not_certified() {
    let doc = doc();
    let job = job(&doc);
    let (bound, verdict, rise) = common::certify(&job, &inverse(&doc, 0.25), 20_000, 11);
    assert!(
        rise >= job.spec().barrier.eta,
        "the perturbation is too small: {rise}"
    );
    assert_eq!(verdict, Verdict::NotCertified);
    assert!(rise <= bound, "sampled rise {rise} above the bound {bound}");
}

/// The largest `B(f(x, k(x)))` over `count` random states of `S` (half of
/// them within its outer 3 %), where the invariance condition is tightest.
fn sampled_condition_max(job: &Job, count: usize) -> f64 {
    let Barrier::Quadratic(q) = &job.model().barrier else {
        panic!("quadratic barrier");
    };
    let hull = q.sublevel_hull();
    let model = job.model();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    let mut next = vec![0.0; 4];
    let (mut worst, mut sampled) = (f64::NEG_INFINITY, 0);
    while sampled < count {
        let mut x: Vec<f64> = (0..4)
            .map(|j| rng.random_range(hull.lo[j]..hull.hi[j]))
            .collect();
        if sampled % 2 == 1 {
            let scale = (q.r / (q.value(&x) + q.r)).sqrt() * rng.random_range(0.97..1.0);
            x.iter_mut().for_each(|v| *v *= scale);
        }
        if q.value(&x) > 0.0 {
            continue;
        }
        sampled += 1;
        let mut xu = x.clone();
        xu.push(0.0);
        model.controller.eval(&x, &mut xu[4..]);
        model.known_source().eval(&xu, &mut next);
        worst = worst.max(model.barrier.value(&next));
    }
    worst
}

/// The adaptive check against sampling: what it verifies is never more than
/// sampling allows, and with `η` a thousandth above the margin at the worst
/// sampled state — so that (3) is false there — it refuses.
#[test]
fn the_adaptive_check_never_verifies_more_than_sampling_allows() {
    let doc = doc();
    let worst = sampled_condition_max(&job(&doc), 100_000);
    let report = source_report(&job(&doc));
    assert!(
        report.condition.verified_eta <= -worst,
        "verified eta {} but B(f) reaches {worst}",
        report.condition.verified_eta
    );
    let mut violated = doc.clone();
    violated["barrier"]["eta"] = json!(-worst * 1.001);
    let report = source_report(&job(&violated));
    assert!(!report.condition.passed, "{:#?}", report.condition);
}

/// A box that stops bisection because its centre alone reaches η must be
/// one that no bisection could rescue: the bound at the centre is never
/// above that of a tiny box around it (it once used the whole box's next
/// states, which on the thin ellipsoid failed cells whose centres' rise was
/// half of η).
#[test]
fn the_bound_that_stops_bisection_is_that_of_the_centre_alone() {
    let doc = doc();
    let job = job(&doc);
    let consts = constants::compute(&job).unwrap();
    let cert = Certifier::new(&job, &consts);
    let khat = Mlp::from_weights(&inverse(&doc, 0.9), None).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut c = vec![0.0; 4];
    for cell in cert.sample_cells(500, &mut rng) {
        cert.grid.center(cell, &mut c);
        let around = |half: &dyn Fn(usize) -> f64| {
            BoxN::new(
                (0..4).map(|j| c[j] - half(j)).collect(),
                (0..4).map(|j| c[j] + half(j)).collect(),
            )
        };
        let whole = cert.box_bound(&khat, &around(&|j| 0.5 * cert.grid.h[j]));
        let tiny = cert.box_bound(&khat, &around(&|j| 1e-9 * cert.grid.h[j]));
        let reachable = tiny.global.min(tiny.gradient);
        assert!(
            whole.centre <= reachable * (1.0 + 1e-6) + 1e-12,
            "the cell at {c:?} stops at {} but a box around its centre reaches {reachable}",
            whole.centre
        );
    }
}

/// The stiffening actuator: the affine warm start is not certified, the
/// trained network is, and dense sampling stays below its bound.
#[test]
fn cartpole_cubic_certifies_after_training_and_dense_sampling_stays_below_the_bound() {
    let cert = common::assert_trained_certifies(&job(&example("cartpole-cubic")), 100_000);
    let at = cert.training["certified_at_iteration"].as_u64().unwrap();
    assert!(at > 0, "the warm start alone must not certify it");
}

/// The warm start is the exact inverse `k(x)/0.8`: the least-squares
/// affine fit recovers the gain to the rounding of the fit (the clamps agree:
/// `clamp(K·x/0.8, Û) = clamp(K·x, U)/0.8`).
#[test]
fn cartpole_warm_start_fits_the_exact_inverse() {
    let doc = doc();
    let job = job(&doc);
    let consts = constants::compute(&job).unwrap();
    let map = warm_start::fit(&job, &Certifier::new(&job, &consts), None).expect("a fit");
    for (fitted, k) in map.gain.iter().zip(gain(&doc)) {
        let err = (fitted - k / WEAK).abs();
        assert!(
            err <= 1e-9 * (k / WEAK).abs().max(1.0),
            "{fitted} vs {}",
            k / WEAK
        );
    }
    assert!(map.offset[0].abs() <= 1e-9, "offset {}", map.offset[0]);
}

/// `cbc-transfer run examples/cartpole.json` as the README gives it:
/// certified at the warm start, with dense sampling below the bound.
#[test]
fn cartpole_trained_certifies_at_its_warm_start() {
    let cert = common::assert_trained_certifies(&job(&doc()), 20_000);
    assert_eq!(cert.training["certified_at_iteration"], 0);
}
