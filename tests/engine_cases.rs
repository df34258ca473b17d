//! The case studies end to end through the engine, and the checks that make
//! a "certified" believable: dense sampling of the region (uniform and near
//! the boundary of `S`) must respect the certified bound and the target
//! condition; a controller that cannot work must end `not_certified`; a
//! perturbed network must lose its certificate.

mod common;

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::Barrier;
use cbc_transfer::engine::CertificationMap;
use cbc_transfer::engine::{
    self, Job, Limits, Mlp, MlpWeights, Outcome, RunControl,
    internals::{constants, source_check},
};
use cbc_transfer::engine::{Certificate, Verdict};
use rand::{Rng, SeedableRng};

fn job(path: &str, edit: impl FnOnce(&mut serde_json::Value)) -> Job {
    let text = std::fs::read_to_string(format!("{}/{path}", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    edit(&mut doc);
    Job::from_json(&doc, &Limits::default()).unwrap_or_else(|p| panic!("{path}: {p:?}"))
}

/// Sample `count` states of `S = {x ∈ X : B(x) ≤ 0}`: half uniformly, half
/// within the outer 3 % of the ellipsoid (where `S` meets its boundary).
fn sample_region(job: &Job, count: usize, seed: u64) -> Vec<Vec<f64>> {
    let Barrier::Quadratic(q) = &job.model().barrier else {
        panic!("the case studies have quadratic barriers");
    };
    let n = job.n();
    let hull = q.sublevel_hull();
    let lo: Vec<f64> = (0..n).map(|j| hull.lo[j].max(job.state().lo[j])).collect();
    let hi: Vec<f64> = (0..n).map(|j| hull.hi[j].min(job.state().hi[j])).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count);
    while out.len() < count / 2 {
        let x: Vec<f64> = (0..n).map(|j| rng.random_range(lo[j]..hi[j])).collect();
        if q.value(&x) <= 0.0 {
            out.push(x);
        }
    }
    while out.len() < count {
        let y: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut py = 0.0;
        for i in 0..n {
            for j in 0..n {
                py += y[i] * q.p[(i, j)] * y[j];
            }
        }
        let t = rng.random_range(0.97..1.0) * (q.r / py).sqrt();
        let x: Vec<f64> = (0..n).map(|j| q.c[j] + t * y[j]).collect();
        if job.state().contains(&x) && q.value(&x) <= 0.0 {
            out.push(x);
        }
    }
    out
}

/// `f(x, k(x))` and `f̂(x, k̂(x))`.
fn next_states(job: &Job, khat: &Mlp, x: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let model = job.model();
    let (n, m) = (job.n(), job.m_source());
    let mut xu = x.to_vec();
    xu.resize(n + m, 0.0);
    model.controller.eval(x, &mut xu[n..]);
    let mut f = vec![0.0; n];
    model.known_source().eval(&xu, &mut f);
    let mut xv = x.to_vec();
    xv.extend(khat.eval(x));
    let mut fh = vec![0.0; n];
    let target = model
        .target
        .as_ref()
        .and_then(|t| t.single())
        .expect("the cases have one known target");
    target.eval(&xv, &mut fh);
    (f, fh)
}

/// What a box bound claims to cover at a point: the rise `B(f̂) − B(f)`.
/// Every form of the bound bounds it (`L_B‖d‖` and the directional
/// `2·sqrt(r·dᵀPd)` even its absolute value, the signed gradient form over
/// the box's next states only the rise, which is what the target condition
/// needs); see `Certifier::barrier_bound`.
fn covered_quantity(job: &Job, f: &[f64], fh: &[f64]) -> f64 {
    job.model().barrier.value(fh) - job.model().barrier.value(f)
}

/// What the global form of a box bound covers at a point with mismatch `d`:
/// `min(L_B‖d‖, 2·sqrt(r·dᵀPd))` (the second for invariance with a quadratic
/// barrier); on `R` it bounds `|B(f̂) − B(f)|` by the first-crossing argument.
fn global_quantity(job: &Job, l_b: f64, d: &[f64]) -> f64 {
    let inf = l_b * d.iter().map(|v| v.abs()).fold(0.0, f64::max);
    match &job.model().barrier {
        Barrier::Quadratic(q) if job.model().condition.is_invariance() => {
            let n = d.len();
            let mut dpd = 0.0;
            for i in 0..n {
                for j in 0..n {
                    dpd += d[i] * q.p[(i, j)] * d[j];
                }
            }
            inf.min(2.0 * (q.r * dpd).sqrt())
        }
        _ => inf,
    }
}

/// For every sampled state: what the certified bound claims,
/// `B(f̂(x,k̂(x))) − B(f(x,k(x))) ≤ bound`, and the quantity it bounds box
/// by box; then the target condition `B(f̂(x, k̂(x))) − (1−γ)B(x) ≤ 0` and
/// the next state in `X`.
fn assert_holds_on_samples(job: &Job, weights: &MlpWeights, cert: &Certificate, count: usize) {
    let khat = Mlp::from_weights(weights, None).unwrap();
    let model = job.model();
    let gamma = model.condition.gamma;
    let mut worst: f64 = 0.0;
    let map = cert.map.as_ref().expect("a certificate keeps its map");
    for x in sample_region(job, count, 11) {
        let (f, fh) = next_states(job, &khat, &x);
        let covered = covered_quantity(job, &f, &fh);
        worst = worst.max(covered);
        let pixel = map_ratio(map, &x).unwrap_or_else(|| panic!("{x:?} in R has no map value"));
        assert!(
            covered <= pixel * cert.eta,
            "at {x:?}: the bounded quantity {covered} exceeds the map's {pixel} × η"
        );
        assert!(
            covered <= cert.bound,
            "at {x:?}: the bounded quantity {covered} exceeds the certified bound {}",
            cert.bound
        );
        let condition = model.barrier.value(&fh) - (1.0 - gamma) * model.barrier.value(&x);
        assert!(
            condition <= 0.0,
            "target condition fails at {x:?}: {condition}"
        );
        assert!(
            job.state().contains(&fh),
            "next state {fh:?} of {x:?} leaves X"
        );
    }
    assert!(worst > 0.0);
}

/// The map's bound ÷ η at a state (the largest over the pixels whose
/// closure holds it: a state on a pixel edge belongs to both).
fn map_ratio(map: &CertificationMap, x: &[f64]) -> Option<f64> {
    let near = |k: usize, count: usize| {
        let t = (x[map.axes[k]] - map.lower[k]) / (map.upper[k] - map.lower[k]) * count as f64;
        let first = (t.ceil() as usize).saturating_sub(1);
        first..(t.floor() as usize + 1).min(count)
    };
    let mut best = None;
    for row in near(1, map.rows) {
        for column in near(0, map.columns) {
            best = match (best, map.accepted[row * map.columns + column]) {
                (Some(a), Some(b)) => Some(f64::max(a, b)),
                (a, b) => a.or(b),
            };
        }
    }
    best
}

fn assert_certified(job: &Job, weights: &MlpWeights, cert: &Certificate) {
    assert_eq!(cert.verdict, Verdict::Certified, "{cert:#?}");
    assert!(cert.margin > 0.0 && cert.bound < cert.eta);
    assert_eq!(cert.controller_sha256, weights.sha256());
    assert_eq!(cert.job_sha256, job.sha256());
    assert!(cert.cells.relevant > 0 && cert.cells.relevant < cert.cells.total);
    let history = cert.history.last().expect("training checked at least once");
    assert!(history.bound.is_some_and(|b| b < cert.eta) && history.e.is_some_and(|e| e > 0.0));
    assert_eq!(cert.map.as_ref().unwrap().failed_total, 0);
    assert_holds_on_samples(job, weights, cert, 100_000);
}

#[test]
fn dc_motor_certifies_and_the_bound_holds_on_dense_samples() {
    let job = job("examples/dc-motor.json", |_| {});
    let (w, cert) = common::transfer(&job);
    assert_certified(&job, &w, &cert);
    // the global bounds certify the motor too (docs/design.md §1.4).
    assert!(cert.bounds.paper < cert.eta);
}

#[test]
fn pendulum_certifies_with_the_local_bound_only() {
    let job = job("examples/pendulum.json", |_| {});
    let (w, cert) = common::transfer(&job);
    assert_certified(&job, &w, &cert);
    assert!(cert.bounds.paper > cert.eta && cert.bounds.mismatch > cert.eta);
}

/// Training itself, not the warm start, certifies the pendulum from the
/// random start (the default starts at the affine fit, which already
/// certifies it before any step).
#[test]
fn pendulum_certifies_from_the_random_start_after_training() {
    let job = job("examples/pendulum.json", |d| {
        d["training"] = serde_json::json!({"warm_start": "none"});
    });
    let (w, cert) = common::transfer(&job);
    assert_certified(&job, &w, &cert);
    assert!(cert.training["certified_at_iteration"].as_u64() > Some(0));
    assert_eq!(cert.training["warm_start"], "none");
}

#[test]
fn drone_certifies_at_the_papers_eps() {
    let job = job("examples/drone.json", |_| {});
    let (w, cert) = common::transfer(&job);
    assert_certified(&job, &w, &cert);
}

#[test]
fn a_too_heavy_pendulum_ends_not_certified_with_its_worst_cell() {
    let job = job("examples/pendulum-too-heavy.json", |d| {
        d["training"] = serde_json::json!({"max_iterations": 1000, "check_every": 500});
    });
    let (_, cert) = common::transfer(&job);
    assert_eq!(cert.verdict, Verdict::NotCertified);
    assert!(cert.margin < 0.0, "margin {}", cert.margin);
    let worst = cert.worst_cell.as_ref().expect("a worst cell is reported");
    assert!(cert.eta <= worst.bound);
    assert!(worst.bound <= cert.lipschitz["L_B"]["value"].as_f64().unwrap() * worst.delta);
    assert!(cert.reason.is_some());
    // The map shows where it fails, and by how much.
    let map = cert
        .map
        .as_ref()
        .expect("a not-certified certificate keeps its map");
    assert!(map.failed_total > 0 && !map.failed_boxes.is_empty());
    assert!(map.failed_boxes.len() <= cbc_transfer::engine::MAP_FAILED_BOXES);
    assert!(map.failed_boxes[0].ratio.is_none_or(|r| r >= 1.0));
    assert!(map.failed.iter().any(|&n| n > 0));
    // The warm start's check before the first step, then one per 500 steps.
    assert_eq!(cert.history.len(), 3);
    assert_eq!(cert.history[0].iteration, 0);
}

/// The core of the local bound: on random boxes of many sizes, at random
/// points of the box, `‖d(x)‖` never exceeds the box's `δ` and the quantity
/// the box's barrier-side bound covers never exceeds that bound.
fn assert_box_bounds_hold(case: &str, centre_half_width: f64, sizes: std::ops::Range<f64>) {
    // From the random start: a warm-started network is nearly affine, and
    // these bounds must also hold where many units are undecided.
    let job = job(case, |d| {
        d["training"] =
            serde_json::json!({"max_iterations": 300, "check_every": 300, "warm_start": "none"});
    });
    let (w, _) = common::transfer(&job);
    let khat = Mlp::from_weights(&w, None).unwrap();
    let consts = constants::compute(&job).unwrap();
    let cancel = AtomicBool::new(false);
    let source = source_check::check(&job, &consts, &|_| {}, &cancel);
    let trainer = engine::internals::Trainer::new(&job, &consts, &source);
    let cert = trainer.certifier();
    let l_b = cert.l_b.value.get();
    let n = job.n();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut checked = 0;
    for _ in 0..400 {
        let half = 10f64.powf(rng.random_range(sizes.clone()));
        let c: Vec<f64> = (0..n)
            .map(|_| rng.random_range(-centre_half_width..centre_half_width))
            .collect();
        let b = cbc_transfer::engine::BoxN::new(
            c.iter().map(|v| v - half).collect(),
            c.iter().map(|v| v + half).collect(),
        );
        let bounds = cert.box_bound(&khat, &b);
        let delta = bounds.delta;
        assert!(bounds.global <= l_b * delta * (1.0 + 1e-9));
        for _ in 0..200 {
            let x: Vec<f64> = (0..n)
                .map(|j| rng.random_range(b.lo[j]..=b.hi[j]))
                .collect();
            let (f, fh) = next_states(&job, &khat, &x);
            let d: Vec<f64> = f.iter().zip(&fh).map(|(a, b)| a - b).collect();
            let norm = d.iter().map(|v| v.abs()).fold(0.0, f64::max);
            assert!(norm <= delta, "‖d({x:?})‖ = {norm} > δ = {delta} of {b:?}");
            let rise = covered_quantity(&job, &f, &fh);
            assert!(
                rise <= bounds.gradient,
                "at {x:?}: the rise {rise} > the gradient bound {} of {b:?}",
                bounds.gradient
            );
            let magnitude = global_quantity(&job, l_b, &d);
            assert!(
                magnitude <= bounds.global,
                "at {x:?}: {magnitude} > the global bound {} of {b:?}",
                bounds.global
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 80_000);
}

#[test]
fn the_local_bound_of_a_box_holds_at_its_points() {
    assert_box_bounds_hold("examples/pendulum.json", 0.5, -3.5..-1.0);
}

#[test]
fn the_directional_bound_of_a_box_holds_at_its_points() {
    assert_box_bounds_hold("examples/drone.json", 1.5, -3.0..-0.7);
}

/// A network made unsafe on purpose — its output shifted until dense
/// sampling finds a state of `S` where the target condition fails — must not
/// be certified.
#[test]
fn a_perturbed_network_loses_its_certificate() {
    let job = job("examples/pendulum.json", |_| {});
    let (w, cert) = common::transfer(&job);
    assert_eq!(cert.verdict, Verdict::Certified);
    let consts = constants::compute(&job).unwrap();
    let cancel = AtomicBool::new(false);
    let source = source_check::check(&job, &consts, &|_| {}, &cancel);
    let trainer = engine::internals::Trainer::new(&job, &consts, &source);
    let gamma = job.model().condition.gamma;
    let samples = sample_region(&job, 20_000, 3);
    for shift in [0.1, 0.2, 0.5, 1.0, 2.0, 5.0] {
        let mut bad = w.clone();
        bad.layers.last_mut().unwrap().biases[0] += shift;
        let mlp = Mlp::from_weights(&bad, None).unwrap();
        let violated = samples.iter().any(|x| {
            let (_, fh) = next_states(&job, &mlp, x);
            job.model().barrier.value(&fh) - (1.0 - gamma) * job.model().barrier.value(x) > 0.0
        });
        if violated {
            let again = trainer.certificate(&mlp, serde_json::Value::Null, &cancel);
            assert_eq!(again.verdict, Verdict::NotCertified, "{again:#?}");
            assert!(again.margin < 0.0);
            assert_ne!(again.controller_sha256, cert.controller_sha256);
            return;
        }
    }
    panic!("no shift of the output made the network unsafe on the samples");
}

/// A resumed run reuses the source check's report kept in its checkpoint,
/// but only one written by this engine version: the tampered report below
/// decides the run when it is reused, and is ignored (the check runs again
/// and passes) when it claims another version.
#[test]
fn a_resumed_run_reuses_its_source_report_only_from_the_same_engine() {
    let job = job("examples/dc-motor.json", |_| {});
    let kept = std::sync::Mutex::new(None);
    let cancel = AtomicBool::new(false);
    let control = RunControl {
        on_checkpoint: &|c| *kept.lock().unwrap() = Some(c.clone()),
        ..RunControl::quiet(&cancel)
    };
    engine::transfer(&job, &control).expect("transfer runs");
    let mut checkpoint = kept
        .into_inner()
        .unwrap()
        .expect("a checkpoint was written");
    let source = checkpoint
        .source
        .as_mut()
        .expect("the checkpoint keeps the source report");
    assert!(source.report.passed);
    source.report.passed = false;
    source.report.condition.passed = false;

    let resume_from = |checkpoint: engine::Checkpoint| {
        let control = RunControl {
            resume: Some(checkpoint),
            ..RunControl::quiet(&cancel)
        };
        engine::transfer(&job, &control)
    };
    let reused = resume_from(checkpoint.clone());
    assert!(
        matches!(reused, Err(engine::EngineError::SourceCheckFailed(_))),
        "{reused:?}"
    );
    checkpoint.source.as_mut().unwrap().engine_version = "0.0.0-elsewhere".into();
    let rechecked = resume_from(checkpoint).expect("the source check runs again and passes");
    assert!(matches!(rechecked, Outcome::Finished { .. }));
}
