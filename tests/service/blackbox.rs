//! Black-box targets against real simulator processes over HTTP
//! (`cbc-transfer simulate` serving the pendulum's target expressions):
//! the transfer certifies under its declared constants, and a dense
//! sampling of the simulator finds no violation; `verify` asks a simulator
//! that answers 503 now and then and recomputes the same certificate; a
//! declared `L_û` below the truth is refuted before training; a simulator
//! that dies mid-job fails the job; an origin outside the allow-list is 422.
//! Cost: one transfer (~30 s on two shared cores) and one verify (~20 s);
//! the rest is seconds.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use crate::support::{assert_problem, example, is_terminal, spawn_app_in};
use cbc_transfer::engine::{Mlp, MlpWeights};
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};

const BIN: &str = env!("CARGO_BIN_EXE_cbc-transfer");

/// A `cbc-transfer simulate` process, killed when dropped.
struct SimulatorProcess {
    child: Child,
    url: String,
}

impl Drop for SimulatorProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Serve the pendulum's target on a free port, with extra flags.
fn simulator(flags: &[&str]) -> SimulatorProcess {
    let mut child = Command::new(BIN)
        .args(["simulate", "examples/pendulum.json", "--system", "target"])
        .args(["--bind", "127.0.0.1:0"])
        .args(flags)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the simulator");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("the simulator prints its address");
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    SimulatorProcess { child, url }
}

/// The black-box pendulum example, pointed at `url`, with `L_û` = `l_u`.
fn job(url: &str, l_u: f64) -> Value {
    let mut doc = example("simulators/pendulum-blackbox");
    doc["target"]["dynamics"]["simulator"]["url"] = json!(url);
    doc["target"]["lipschitz"]["u"] = json!(l_u);
    doc
}

fn write(dir: &Path, name: &str, value: &Value) -> String {
    let path = dir.join(name);
    std::fs::write(&path, serde_json::to_string_pretty(value).unwrap()).unwrap();
    path.to_string_lossy().into_owned()
}

fn cli(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(BIN)
        .args(args)
        .output()
        .expect("run cbc-transfer");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `f̂(x, u)` through the simulator's protocol, for many states at once.
fn simulate(url: &str, x: &[Vec<f64>], u: &[Vec<f64>]) -> Vec<Vec<f64>> {
    use cbc_transfer::engine::Simulator;
    let spec: cbc_transfer::engine::SimulatorSpec =
        serde_json::from_value(json!({ "url": url })).unwrap();
    let client = cbc_transfer::sim::HttpSimulator::new(&spec, 2, 1).unwrap();
    let next = client
        .step(&x.concat(), &u.concat(), x.len())
        .expect("the simulator answers");
    next.chunks(2).map(<[f64]>::to_vec).collect()
}

/// `B(x) = xᵀPx − 1` of the pendulum example.
fn barrier(doc: &Value, x: &[f64]) -> f64 {
    let p: Vec<Vec<f64>> =
        serde_json::from_value(doc["barrier"]["quadratic"]["P"].clone()).unwrap();
    let mut v = -doc["barrier"]["quadratic"]["r"].as_f64().unwrap();
    for i in 0..2 {
        for j in 0..2 {
            v += x[i] * p[i][j] * x[j];
        }
    }
    v
}

/// The target condition of invariance, `B(f̂(x, k̂(x))) ≤ 0` on `{B ≤ 0}`,
/// at 20 000 random states of the sublevel set, through the simulator.
fn assert_dense_sampling_holds(doc: &Value, controller: &MlpWeights, url: &str) {
    let net = Mlp::from_weights(controller, None).expect("weights");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let mut xs = Vec::new();
    while xs.len() < 20_000 {
        let x = vec![rng.random_range(-0.79..0.79), rng.random_range(-0.79..0.79)];
        if barrier(doc, &x) <= 0.0 {
            xs.push(x);
        }
    }
    let us: Vec<Vec<f64>> = xs.iter().map(|x| net.eval(x)).collect();
    let next = xs
        .chunks(4096)
        .zip(us.chunks(4096))
        .flat_map(|(x, u)| simulate(url, x, u));
    let worst = next
        .map(|y| barrier(doc, &y))
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(worst <= 0.0, "B(f̂(x, k̂(x))) reaches {worst} > 0 inside S");
}

#[test]
fn the_black_box_pendulum_certifies_under_its_constants_and_verify_agrees_through_a_flaky_simulator()
 {
    let sim = simulator(&[]);
    let dir = tempfile::tempdir().unwrap();
    let doc = job(&sim.url, 0.01937);
    let path = write(dir.path(), "job.json", &doc);
    let out = dir.path().join("out");
    let (code, stdout, stderr) = cli(&["run", &path, "--out", out.to_str().unwrap()]);
    assert_eq!(
        code, 5,
        "certified under assumptions exits 5\n{stdout}\n{stderr}"
    );
    assert!(
        stderr.contains(" simulator ") && stderr.contains(" calls "),
        "progress reports the simulator's calls\n{stderr}"
    );
    let certificate: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("certificate.json")).unwrap())
            .unwrap();
    assert_eq!(certificate["verdict"], "certified_under_assumptions");
    let assumed: Vec<&str> = certificate["assumptions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["constant"].as_str().unwrap())
        .collect();
    assert_eq!(assumed, ["L_x_hat", "L_u_hat"]);
    assert!(certificate["simulator"]["calls"].as_u64().unwrap() > 0);
    assert!(certificate["simulator"]["states"].as_u64().unwrap() > 100_000);
    let controller: MlpWeights =
        serde_json::from_str(&std::fs::read_to_string(out.join("controller.json")).unwrap())
            .unwrap();
    assert_dense_sampling_holds(&doc, &controller, &sim.url);

    // The same job against a simulator that refuses every 5th call: the
    // retries hide it, and the recomputed certificate is the same.
    let flaky = simulator(&["--fail-every", "5"]);
    let flaky_path = write(dir.path(), "flaky.json", &job(&flaky.url, 0.01937));
    let mut stored = certificate.clone();
    // Only the url differs; verify compares the job by its hash.
    let flaky_job: Value =
        serde_json::from_str(&std::fs::read_to_string(&flaky_path).unwrap()).unwrap();
    let sha = cbc_transfer::engine::Job::from_json(&flaky_job, &Default::default())
        .unwrap()
        .sha256()
        .to_string();
    stored["job_sha256"] = json!(sha);
    let stored_path = write(dir.path(), "stored.json", &stored);
    let (code, stdout, stderr) = cli(&[
        "verify",
        "--job",
        &flaky_path,
        "--controller",
        out.join("controller.json").to_str().unwrap(),
        "--certificate",
        &stored_path,
    ]);
    assert_eq!(code, 0, "verify agrees\n{stdout}\n{stderr}");
    assert!(stdout.contains("verified"), "{stdout}");
}

#[test]
fn a_declared_input_constant_below_the_truth_is_refuted_before_training_with_a_witness() {
    let sim = simulator(&[]);
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "job.json", &job(&sim.url, 0.01));
    let out = dir.path().join("out");
    let (code, stdout, stderr) = cli(&["run", &path, "--out", out.to_str().unwrap()]);
    assert_eq!(code, 2, "{stdout}\n{stderr}");
    assert!(stderr.contains("/target/lipschitz/u"), "{stderr}");
    assert!(stderr.contains("too small: between ["), "{stderr}");
    assert!(
        !stderr.contains("training"),
        "refuted before training: {stderr}"
    );
    assert!(!out.join("certificate.json").exists());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_refuses_unlisted_origins_and_fails_a_job_whose_simulator_dies() {
    let sim = tokio::task::spawn_blocking(|| simulator(&["--stop-after", "20"]))
        .await
        .unwrap();
    let origin = cbc_transfer::engine::origin_of(&sim.url).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.engine = std::sync::Arc::new(cbc_transfer::service::CbcEngine);
        s.simulators = vec!["http://127.0.0.1:1".into()];
    })
    .await;
    let refused = app.post_json("/v1/jobs", &job(&sim.url, 0.01937)).await;
    let body = assert_problem(refused, 422).await;
    let text = body.to_string();
    assert!(text.contains("CBC_TRANSFER_SIMULATORS"), "{text}");
    assert!(text.contains(&origin), "{text}");
    app.stop().await;

    let app = spawn_app_in(dir.path(), |s| {
        s.engine = std::sync::Arc::new(cbc_transfer::service::CbcEngine);
        s.simulators = vec![origin.clone()];
    })
    .await;
    let id = app.submit(&job(&sim.url, 0.01937)).await;
    let ended = app.wait_for(&id, is_terminal).await;
    assert_eq!(ended["status"], "failed", "{ended}");
    let error = ended["error"].as_str().unwrap_or_default();
    assert!(error.contains("simulator call"), "{error}");
    assert!(error.contains(&sim.url), "{error}");
    assert!(ended["controller"].is_null(), "{ended}");

    // A job whose source is a simulator: its origin is checked as the
    // target's, and the transfer (not built for it) is refused at once.
    let mut source_simulated = job(&sim.url, 0.01937);
    source_simulated["source"]["dynamics"] =
        json!({"simulator": {"url": "http://127.0.0.1:2/step"}});
    source_simulated["source"]["lipschitz"] = json!({"x": 1.1, "u": 0.1});
    let refused = app.post_json("/v1/jobs", &source_simulated).await;
    let text = assert_problem(refused, 422).await.to_string();
    assert!(text.contains("/source/dynamics/simulator/url"), "{text}");
    source_simulated["source"]["dynamics"]["simulator"]["url"] = json!(sim.url);
    let refused = app.post_json("/v1/jobs", &source_simulated).await;
    let text = assert_problem(refused, 422).await.to_string();
    assert!(
        text.contains("/source/dynamics/simulator") && text.contains("cannot be trained against"),
        "{text}"
    );
    app.stop().await;
}
