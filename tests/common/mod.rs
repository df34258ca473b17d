//! What the engine's end-to-end tests share: a closed-form controller as a
//! ReLU network, certified without training; the whole transfer as `run`
//! does it; and the sampled rise a bound must cover. Each test binary uses
//! part of it, hence the `dead_code` allowance.
#![allow(dead_code)]

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::Barrier;
use cbc_transfer::engine::ShardRunner;
use cbc_transfer::engine::{self, EngineError, Job, Mlp, MlpWeights, Outcome, RunControl};
use cbc_transfer::engine::{Certificate, Verdict};
use rand::{Rng, SeedableRng};

/// The largest `B(f̂(x, k̂(x))) − B(f(x, k(x)))` over `count` random states
/// of `S` drawn with `seed` (half of them within the outer 3 % of the
/// ellipsoid, where the condition is tightest).
pub fn sampled_rise(job: &Job, khat: &Mlp, count: usize, seed: u64) -> f64 {
    let Barrier::Quadratic(q) = &job.model().barrier else {
        panic!("quadratic barrier");
    };
    let (n, m) = (job.n(), job.m_source());
    let hull = q.sublevel_hull();
    let target = job.model().target.as_ref().unwrap().single().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut worst = f64::NEG_INFINITY;
    let (mut f, mut fh) = (vec![0.0; n], vec![0.0; n]);
    let mut sampled = 0;
    while sampled < count {
        let mut x: Vec<f64> = (0..n)
            .map(|j| rng.random_range(hull.lo[j]..hull.hi[j]))
            .collect();
        if sampled % 2 == 1 {
            let scale = (q.r / (q.value(&x) + q.r)).sqrt() * rng.random_range(0.97..1.0);
            x.iter_mut().for_each(|v| *v *= scale);
        }
        if q.value(&x) > 0.0 || !job.state().contains(&x) {
            continue;
        }
        sampled += 1;
        let mut xu = x.clone();
        xu.resize(n + m, 0.0);
        job.model().controller.eval(&x, &mut xu[n..]);
        job.model().known_source().eval(&xu, &mut f);
        let mut xv = x.clone();
        xv.extend(khat.eval(&x));
        target.eval(&xv, &mut fh);
        worst = worst.max(q.value(&fh) - q.value(&f));
    }
    worst
}

/// The certificate of `weights` on `job` (source check, then the final
/// pass; no training): its bound and verdict, and the rise sampled at
/// `samples` states with `seed`.
pub fn certify(job: &Job, weights: &MlpWeights, samples: usize, seed: u64) -> (f64, Verdict, f64) {
    let cancel = AtomicBool::new(false);
    let khat = Mlp::from_weights(weights, None).unwrap();
    let cert = engine::verify(job, &khat, serde_json::json!({}), None, &cancel).unwrap();
    (
        cert.bound,
        cert.verdict,
        sampled_rise(job, &khat, samples, seed),
    )
}

/// `v = G·x` (rows of `G`) as the ReLU network `G·relu(x) − G·relu(−x)`,
/// clamped to `output_bounds`.
pub fn linear_relu_weights(g: &[Vec<f64>], output_bounds: &serde_json::Value) -> MlpWeights {
    let n = g[0].len();
    let first: Vec<Vec<f64>> = (0..2 * n)
        .map(|i| {
            (0..n)
                .map(|j| match (i % n == j, i < n) {
                    (false, _) => 0.0,
                    (true, true) => 1.0,
                    (true, false) => -1.0,
                })
                .collect()
        })
        .collect();
    let second: Vec<Vec<f64>> = g
        .iter()
        .map(|row| {
            (0..2 * n)
                .map(|i| if i < n { row[i] } else { -row[i - n] })
                .collect()
        })
        .collect();
    serde_json::from_value(serde_json::json!({
        "input_dim": n,
        "output_dim": g.len(),
        "activation": "relu",
        "layers": [
            {"weights": first, "biases": vec![0.0; 2 * n]},
            {"weights": second, "biases": vec![0.0; g.len()]},
        ],
        "output_bounds": output_bounds,
    }))
    .unwrap()
}

/// The whole transfer of `job` as `cbc-transfer run` does it (source check,
/// training from the job's warm start, final certificate).
pub fn transfer(job: &Job) -> (MlpWeights, Certificate) {
    try_transfer(job, None).expect("transfer runs")
}

/// The same, with the local pass's shards run by `shards` where given, and
/// the engine's refusal as an error.
pub fn try_transfer(
    job: &Job,
    shards: Option<&dyn ShardRunner>,
) -> Result<(MlpWeights, Certificate), EngineError> {
    let cancel = AtomicBool::new(false);
    let control = RunControl {
        shards,
        ..RunControl::quiet(&cancel)
    };
    match engine::transfer(job, &control)? {
        Outcome::Finished {
            controller,
            certificate,
        } => Ok((controller, *certificate)),
        Outcome::Cancelled => panic!("not cancelled"),
    }
}

/// The trained `job` must certify, with `samples` sampled rises below its
/// bound; its certificate, for the caller's own checks.
pub fn assert_trained_certifies(job: &Job, samples: usize) -> Certificate {
    let (weights, cert) = transfer(job);
    assert_eq!(cert.verdict, Verdict::Certified, "{:?}", cert.reason);
    let khat = Mlp::from_weights(&weights, None).unwrap();
    let rise = sampled_rise(job, &khat, samples, 11);
    assert!(
        rise <= cert.bound,
        "sampled rise {rise} above the bound {}",
        cert.bound
    );
    cert
}
