//! Families of targets (docs/design.md §9): the document says the family,
//! validation locates what is wrong with it, a certificate holds for every
//! member (checked here by an evaluation written apart from the engine's, at
//! 200 sampled members of Θ × W, densely), a family no controller can serve
//! is refused before training, one too wide for the trained controller ends
//! `not_certified` with its map showing where, and a point value means what
//! it meant.

mod common;

use cbc_transfer::engine::Barrier;
use cbc_transfer::engine::{Certificate, Verdict};
use cbc_transfer::engine::{EngineError, Job, Limits, Mlp};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

fn example(name: &str) -> Value {
    let path = format!("{}/examples/{name}", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn job(doc: &Value) -> Job {
    Job::from_json(doc, &Limits::default()).unwrap_or_else(|p| panic!("{p:?}"))
}

fn problems(doc: &Value) -> Vec<(String, String)> {
    match Job::from_json(doc, &Limits::default()) {
        Ok(_) => Vec::new(),
        Err(p) => p.into_iter().map(|p| (p.path, p.message)).collect(),
    }
}

/// The DC motor's target, written here apart from the engine: `R`, `L` a
/// member, `w` its disturbance.
fn motor_next(x: &[f64], u: f64, (r, l): (f64, f64), w: &[f64]) -> [f64; 2] {
    let (tau, j, b, k) = (0.01, 0.05, 1.0, 0.01);
    [
        x[0] + tau * (-r / l * x[0] - k / l * x[1] + u / l) + w[0],
        x[1] + tau * (k / j * x[0] - b / j * x[1]) + w[1],
    ]
}

/// The source's closed loop `f(x, k(x))`, its controller saturated to `U`.
fn motor_source(x: &[f64]) -> [f64; 2] {
    let g = [-8.999999850439867, -0.09411190649127962];
    let u = (g[0] * x[0] + g[1] * x[1]).clamp(-1.0, 1.0);
    motor_next(x, u, (1.0, 0.5), &[0.0, 0.0])
}

/// The pendulum's target, written here apart from the engine: `m`, `l` a
/// member, `w` its disturbance.
fn pendulum_next(x: &[f64], u: f64, (m, l): (f64, f64), w: &[f64]) -> [f64; 2] {
    let (tau, g) = (0.01, 9.8);
    [
        x[0] + tau * x[1] + w[0],
        x[1] + g * tau / l * (x[0] + u / (m * l * l)).sin() + w[1],
    ]
}

fn pendulum_source(x: &[f64]) -> [f64; 2] {
    let g = [-1.8921475829418992, -1.1430001672225867];
    let u = (g[0] * x[0] + g[1] * x[1]).clamp(-10.0, 10.0);
    pendulum_next(x, u, (1.0, 1.0), &[0.0, 0.0])
}

/// A member's next state: the state, the input, θ and `w`.
type MemberStep = fn(&[f64], f64, (f64, f64), &[f64]) -> [f64; 2];

/// A plant of the tests: its two interval parameters' names, the target
/// with a member and a disturbance, and the source's closed loop.
struct Plant {
    names: [&'static str; 2],
    target: MemberStep,
    source: fn(&[f64]) -> [f64; 2],
}

const MOTOR: Plant = Plant {
    names: ["R", "L"],
    target: motor_next,
    source: motor_source,
};

const PENDULUM: Plant = Plant {
    names: ["m", "l"],
    target: pendulum_next,
    source: pendulum_source,
};

/// 200 members of Θ × W (corners of Θ and of W half the time, else
/// uniform), each checked at `states` random states of `S` (half of them in
/// the outer 3 % of the ellipsoid): the target condition
/// `B(f̂_θ(x, k̂(x)) + w) ≤ 0`, the next state inside `X`, and the rise over
/// the source's next state below the certificate's bound. Returns the
/// largest rise seen.
fn check_members(
    (plant, job): (&Plant, &Job),
    cert: &Certificate,
    khat: &Mlp,
    w: [f64; 2],
    states: usize,
) -> f64 {
    let Barrier::Quadratic(q) = &job.model().barrier else {
        panic!("quadratic barrier");
    };
    let hull = q.sublevel_hull();
    let params = &job.spec().target.dynamics.params;
    let range = |name: &str| match params[name].clone() {
        cbc_transfer::engine::ParamValue::Interval(v) => (v[0], v[1]),
        cbc_transfer::engine::ParamValue::Point(v) => (v, v),
    };
    let (a_range, b_range) = (range(plant.names[0]), range(plant.names[1]));
    let mut rng = ChaCha8Rng::seed_from_u64(28);
    let pick = |rng: &mut ChaCha8Rng, (lo, hi): (f64, f64), corner: bool| {
        if corner {
            if rng.random_bool(0.5) { hi } else { lo }
        } else {
            rng.random_range(lo..=hi)
        }
    };
    let mut worst = f64::NEG_INFINITY;
    for member in 0..200 {
        let corner = member % 2 == 0;
        let theta = (
            pick(&mut rng, a_range, corner),
            pick(&mut rng, b_range, corner),
        );
        let wm = [
            pick(&mut rng, (-w[0], w[0]), corner),
            pick(&mut rng, (-w[1], w[1]), corner),
        ];
        let mut checked = 0;
        while checked < states {
            let mut x: Vec<f64> = (0..2)
                .map(|j| rng.random_range(hull.lo[j]..hull.hi[j]))
                .collect();
            if checked % 2 == 1 {
                let s = (q.r / (q.value(&x) + q.r)).sqrt() * rng.random_range(0.97..1.0);
                x.iter_mut().for_each(|v| *v *= s);
            }
            if q.value(&x) > 0.0 || !job.state().contains(&x) {
                continue;
            }
            checked += 1;
            let next = (plant.target)(&x, khat.eval(&x)[0], theta, &wm);
            let b_next = q.value(&next);
            assert!(
                b_next <= 0.0 && job.state().contains(&next),
                "member {:?} = {theta:?}, w = {wm:?}: B(f̂(x)) = {b_next:e} at x = {x:?}, next {next:?}",
                plant.names
            );
            let rise = b_next - q.value(&(plant.source)(&x));
            assert!(
                rise <= cert.bound,
                "member {:?} = {theta:?}, w = {wm:?}: rise {rise:e} above the certified bound {:e} at x = {x:?}",
                plant.names,
                cert.bound
            );
            worst = worst.max(rise);
        }
    }
    worst
}

#[test]
fn every_family_problem_is_located() {
    let mut doc = example("dc-motor-family.json");
    doc["source"]["dynamics"]["params"]["R"] = json!([0.9, 1.1]);
    doc["target"]["dynamics"]["params"]["L"] = json!([0.58, 0.52]);
    doc["target"]["dynamics"]["params"]["J"] = json!([0.05]);
    doc["target"]["dynamics"]["params"]["b"] = json!([1.0, 1.1, 1.2]);
    doc["target"]["disturbance"] = json!({"lower": [0.0], "upper": [0.1]});
    doc["certification"] = json!({"robustness": true});
    let found = problems(&doc);
    let at = |path: &str, words: &str| {
        assert!(
            found.iter().any(|(p, m)| p == path && m.contains(words)),
            "no problem at {path} saying {words:?}: {found:?}"
        );
    };
    at("/source/dynamics/params/R", "only the target");
    at("/target/dynamics/params/L", "is empty");
    at("/target/dynamics/params/J", "two numbers, not 1");
    at("/target/dynamics/params/b", "two numbers, not 3");
    at("/target/disturbance", "dimension 2");

    let mut doc = example("dc-motor.json");
    doc["target"]["disturbance"] = json!({"lower": [0.0, 1e-3], "upper": [1e-3, -1e-3]});
    doc["certification"] = json!({"robustness": true});
    let found = problems(&doc);
    assert!(
        found
            .iter()
            .any(|(p, m)| p == "/target/disturbance/lower/1" && m.contains("empty")),
        "{found:?}"
    );
    let mut doc = example("dc-motor.json");
    doc["certification"] = json!({"robustness": true});
    let found = problems(&doc);
    assert!(
        found
            .iter()
            .any(|(p, m)| p == "/certification/robustness" && m.contains("needs a family")),
        "{found:?}"
    );
    // A linear target's entries may be intervals; the source's may not.
    let linear =
        json!({"linear": {"A": [[1.0, [0.01, 0.02]], [0.0, 1.0]], "B": [[0.0], [[0.9, 1.1]]]}});
    let mut doc = example("dc-motor.json");
    doc["target"]["dynamics"] = linear.clone();
    assert!(
        problems(&doc)
            .iter()
            .all(|(p, _)| !p.starts_with("/target")),
        "{:?}",
        problems(&doc)
    );
    doc["source"]["dynamics"] = linear;
    assert!(
        problems(&doc)
            .iter()
            .any(|(p, m)| p == "/source/dynamics/linear/B/1/0" && m.contains("only the target")),
        "{:?}",
        problems(&doc)
    );
}

#[test]
fn a_point_value_is_the_one_member_family() {
    // An interval of one point is the number: the same job (but for its
    // hash), the same program, the same certificate.
    let point = job(&example("dc-motor.json"));
    let mut doc = example("dc-motor.json");
    doc["target"]["dynamics"]["params"]["R"] = json!([1.2, 1.2]);
    let degenerate = job(&doc);
    assert!(
        degenerate
            .model()
            .target
            .as_ref()
            .unwrap()
            .single()
            .is_some()
    );
    let (w1, c1) = common::transfer(&point);
    let (w2, c2) = common::transfer(&degenerate);
    assert_eq!(w1.sha256(), w2.sha256());
    assert_eq!((c1.bound, c1.cells.clone()), (c2.bound, c2.cells.clone()));
    assert!(c1.family.is_none() && c2.family.is_none());
    // And a job without intervals keeps the hash it always had (the
    // normalised document is unchanged by the new optional fields).
    assert_eq!(
        point.sha256(),
        "adf59d78bd82b677747a3b94d154375516d4a94f3141515ad3e84f2e336dd99f",
        "the DC motor's hash changed"
    );
}

#[test]
fn the_motor_family_holds_for_every_sampled_member_and_disturbance() {
    let mut doc = example("dc-motor-family.json");
    let w = [2e-4, 2e-4];
    doc["target"]["disturbance"] = json!({"lower": [-w[0], -w[1]], "upper": w});
    let job = job(&doc);
    let (weights, cert) = common::transfer(&job);
    assert_eq!(cert.verdict, Verdict::Certified, "{:?}", cert.reason);
    let family = cert
        .family
        .as_ref()
        .expect("the certificate lists the family");
    let names: Vec<&str> = family
        .family
        .parameters
        .iter()
        .map(|p| p.name.as_str())
        .collect();
    assert_eq!(names, ["L", "R"]);
    assert!(family.family.disturbance.is_some());
    let irreducible = family
        .irreducible
        .as_ref()
        .expect("computed before training");
    assert!(!irreducible.impossible && irreducible.mismatch > 0.0);
    let khat = Mlp::from_weights(&weights, None).unwrap();
    let worst = check_members((&MOTOR, &job), &cert, &khat, w, 500);
    assert!(worst > 0.0, "the members do raise B: {worst}");
}

/// A family the trained controller cannot serve everywhere: `R` and `L`
/// each within a factor 3 of the target's, the irreducible rise below η
/// (so it is not refused), and certification fails where the spread is
/// widest.
#[test]
fn a_family_too_wide_ends_not_certified_with_its_map_showing_where() {
    let mut doc = example("dc-motor-family.json");
    doc["target"]["dynamics"]["params"]["R"] = json!([0.4, 3.6]);
    doc["target"]["dynamics"]["params"]["L"] = json!([0.55 / 3.0, 1.65]);
    doc["training"] = json!({"max_iterations": 1000});
    let job = job(&doc);
    let (_, cert) = common::try_transfer(&job, None).expect("not refused");
    assert_eq!(cert.verdict, Verdict::NotCertified);
    let map = cert.map.as_ref().expect("a map");
    let failed: u64 = map.failed.iter().map(|c| u64::from(*c)).sum();
    assert!(
        failed > 0 && map.failed_total > 0,
        "the map shows failed boxes"
    );
    assert!(!map.failed_boxes.is_empty());
}

#[test]
fn a_family_no_controller_can_serve_is_refused_before_training() {
    // `R` and `L` within a factor 20 of the target's: some member's rise
    // exceeds η at a state of S whatever the input.
    let mut doc = example("dc-motor-family.json");
    doc["target"]["dynamics"]["params"]["R"] = json!([0.06, 24.0]);
    doc["target"]["dynamics"]["params"]["L"] = json!([0.0275, 11.0]);
    let job = job(&doc);
    match common::try_transfer(&job, None) {
        Err(EngineError::Impossible(problems)) => {
            assert_eq!(problems[0].path, "/target/dynamics");
            let message = &problems[0].message;
            assert!(
                message.contains("no controller can meet the engine's bound"),
                "{problems:?}"
            );
            assert!(!message.contains("impossible"), "{problems:?}");
        }
        Err(e) => panic!("another error: {e}"),
        Ok((_, c)) => panic!("not refused: {:?}", c.verdict),
    }
}

#[test]
fn the_robustness_search_reports_how_far_the_controller_holds() {
    let mut doc = example("dc-motor-family.json");
    doc["certification"] = json!({"robustness": true});
    let job = job(&doc);
    let (weights, cert) = common::transfer(&job);
    assert_eq!(cert.verdict, Verdict::Certified);
    let r = cert
        .family
        .as_ref()
        .and_then(|f| f.robustness.clone())
        .expect("searched");
    assert!(r.passes.len() <= 5 && !r.passes.is_empty(), "{r:?}");
    assert!(r.scale > 1.0, "{r:?}");
    assert!(
        r.statement.contains("holds for every plant within"),
        "{r:?}"
    );
    // Every scale reported was certified by a pass of its own …
    assert!(r.passes.iter().any(|p| p.certified && p.scale == r.scale));
    // … and holds: the family at that scale, sampled.
    let mut wide = example("dc-motor-family.json");
    for (name, lo, hi) in [("R", 1.14, 1.26), ("L", 0.52, 0.58)] {
        let (mid, half) = (0.5 * (lo + hi), 0.5 * (hi - lo) * r.scale);
        wide["target"]["dynamics"]["params"][name] = json!([mid - half, mid + half]);
    }
    let wide = self::job(&wide);
    let khat = Mlp::from_weights(&weights, None).unwrap();
    let at_scale = Certificate {
        bound: r
            .passes
            .iter()
            .find(|p| p.scale == r.scale)
            .and_then(|p| p.bound)
            .unwrap(),
        ..cert.clone()
    };
    check_members((&MOTOR, &wide), &at_scale, &khat, [0.0, 0.0], 200);
}

#[test]
fn the_pendulum_family_holds_for_every_sampled_member_and_disturbance() {
    let job = job(&example("pendulum-family.json"));
    let (weights, cert) = common::transfer(&job);
    assert_eq!(cert.verdict, Verdict::Certified, "{:?}", cert.reason);
    let khat = Mlp::from_weights(&weights, None).unwrap();
    let w = [1e-4, 1e-4];
    let worst = check_members((&PENDULUM, &job), &cert, &khat, w, 200);
    assert!(worst > 0.0, "the members do raise B: {worst}");
}
