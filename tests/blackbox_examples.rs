//! The black-box examples of `examples/simulators/` as a user runs them:
//! each Python simulator (standard library only) started as a process of
//! its own, `cbc-transfer run` on its job. Each ends
//! `certified_under_assumptions` and a dense sampling of the target
//! condition through the simulator finds no violation. Faults stay faults:
//! a simulator that answers 503 to every 50th request and one that answers
//! slowly (p99 1 s) give the certificate a healthy one gives; one that
//! answers NaN for some states ends the run failed, naming the state. A
//! declared constant below the truth is refuted before training.
//! Cost on two idle cores: a few seconds per run; the wrapped pendulum
//! (≈ 0.9 M simulated states) most.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use cbc_transfer::engine::Simulator;
use cbc_transfer::engine::SimulatorSpec;
use cbc_transfer::engine::{Mlp, MlpWeights};
use cbc_transfer::sim::HttpSimulator;
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};

const BIN: &str = env!("CARGO_BIN_EXE_cbc-transfer");

/// A Python simulator process, killed when dropped.
struct Python {
    child: Child,
    url: String,
}

impl Drop for Python {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Start `examples/simulators/<script>.py` on a free port with `flags`.
fn python(script: &str, flags: &[&str]) -> Python {
    let mut child = Command::new("python3")
        .arg(format!("examples/simulators/{script}.py"))
        .args(["--port", "0"])
        .args(flags)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::piped())
        .spawn()
        .expect("start python3 (the examples' simulators need it)");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("the simulator prints its address");
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    Python { child, url }
}

fn example(name: &str) -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/simulators")
        .join(format!("{name}.json"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The example's job pointed at `url`.
fn job(name: &str, url: &str) -> Value {
    let mut doc = example(name);
    doc["target"]["dynamics"]["simulator"]["url"] = json!(url);
    doc
}

/// What `cbc-transfer run` left: exit code, stderr, certificate, controller.
struct Run {
    code: i32,
    stderr: String,
    certificate: Option<Value>,
    controller: Option<MlpWeights>,
}

fn run(doc: &Value, dir: &Path) -> Run {
    let path = dir.join("job.json");
    std::fs::write(&path, serde_json::to_string_pretty(doc).unwrap()).unwrap();
    let out = dir.join("out");
    let done = Command::new(BIN)
        .args(["run", path.to_str().unwrap(), "--no-figures", "--out"])
        .arg(&out)
        .output()
        .expect("run cbc-transfer");
    let read = |name: &str| std::fs::read_to_string(out.join(name)).ok();
    Run {
        code: done.status.code().unwrap_or(-1),
        stderr: String::from_utf8_lossy(&done.stderr).into_owned(),
        certificate: read("certificate.json").map(|t| serde_json::from_str(&t).unwrap()),
        controller: read("controller.json").map(|t| serde_json::from_str(&t).unwrap()),
    }
}

/// `B(x) = (x − c)ᵀP(x − c) − r` of a job's quadratic barrier.
fn barrier(doc: &Value, x: &[f64]) -> f64 {
    let q = &doc["barrier"]["quadratic"];
    let p: Vec<Vec<f64>> = serde_json::from_value(q["P"].clone()).unwrap();
    let c: Vec<f64> =
        serde_json::from_value(
            q.get("center")
                .cloned()
                .unwrap_or(json!(vec![0.0; x.len()])),
        )
        .unwrap();
    let y: Vec<f64> = x.iter().zip(&c).map(|(a, b)| a - b).collect();
    let quadratic: f64 = y
        .iter()
        .zip(&p)
        .map(|(yi, row)| yi * row.iter().zip(&y).map(|(pij, yj)| pij * yj).sum::<f64>())
        .sum();
    quadratic - q["r"].as_f64().unwrap()
}

/// The target condition of invariance, `B(f̂(x, k̂(x))) ≤ 0` on `{B ≤ 0}`,
/// at 20 000 random states of the sublevel set, through the simulator.
fn assert_dense_sampling_holds(doc: &Value, controller: &MlpWeights, url: &str) {
    let lower: Vec<f64> = serde_json::from_value(doc["state_set"]["lower"].clone()).unwrap();
    let upper: Vec<f64> = serde_json::from_value(doc["state_set"]["upper"].clone()).unwrap();
    let (n, m) = (lower.len(), controller.output_dim);
    let net = Mlp::from_weights(controller, None).expect("weights");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let mut xs = Vec::new();
    while xs.len() < 20_000 {
        let x: Vec<f64> = (0..n)
            .map(|j| rng.random_range(lower[j]..upper[j]))
            .collect();
        if barrier(doc, &x) <= 0.0 {
            xs.push(x);
        }
    }
    let us: Vec<Vec<f64>> = xs.iter().map(|x| net.eval(x)).collect();
    let spec: SimulatorSpec = serde_json::from_value(json!({ "url": url })).unwrap();
    let client = HttpSimulator::new(&spec, n, m).unwrap();
    let next = client
        .step(&xs.concat(), &us.concat(), xs.len())
        .expect("the simulator answers");
    let worst = next
        .chunks(n)
        .map(|y| barrier(doc, y))
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(worst <= 0.0, "B(f̂(x, k̂(x))) reaches {worst} > 0 inside S");
}

/// Run the example through its simulator and check it as a user would.
fn assert_example_certifies(name: &str, script: &str) -> Value {
    let sim = python(script, &[]);
    let dir = tempfile::tempdir().unwrap();
    let doc = job(name, &sim.url);
    let done = run(&doc, dir.path());
    assert_eq!(done.code, 5, "{name}: exit 5 expected\n{}", done.stderr);
    let certificate = done.certificate.expect("a certificate");
    assert_eq!(certificate["verdict"], "certified_under_assumptions");
    let assumed: Vec<&str> = certificate["assumptions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["constant"].as_str().unwrap())
        .collect();
    assert_eq!(assumed, ["L_x_hat", "L_u_hat"], "{name}");
    let effort = &certificate["simulation"];
    assert!(
        effort["cells_per_state"].as_f64().unwrap() > 0.0,
        "{certificate}"
    );
    assert_dense_sampling_holds(&doc, &done.controller.unwrap(), &sim.url);
    certificate
}

#[test]
fn the_wrapped_pendulum_certifies_through_its_simulator() {
    let certificate = assert_example_certifies("pendulum-wrapped", "pendulum_wrapped");
    // The centre pass's answers serve the local pass's cells.
    assert!(certificate["simulator"]["reused"].as_u64().unwrap() > 100_000);
}

#[test]
fn the_hovering_rotor_certifies_through_its_simulator() {
    assert_example_certifies("hover", "hover");
}

#[test]
fn the_craft_with_four_propellers_certifies_through_its_simulator() {
    assert_example_certifies("thrusters4", "thrusters4");
}

/// The fields of a certificate that do not depend on how the simulator
/// behaved on the way (its calls, retries and waiting do).
fn verdict_of(c: &Value) -> Value {
    json!([
        c["verdict"],
        c["bound"],
        c["E"],
        c["cells"],
        c["controller_sha256"],
        c["training"]["iterations"]
    ])
}

#[test]
fn a_simulator_that_refuses_or_dawdles_gives_the_certificate_a_healthy_one_gives() {
    let healthy = assert_example_certifies("thrusters2", "thrusters2");
    for flags in [&["--fail-every", "50"][..], &["--slow"]] {
        let sim = python("thrusters2", flags);
        let dir = tempfile::tempdir().unwrap();
        let done = run(&job("thrusters2", &sim.url), dir.path());
        assert_eq!(done.code, 5, "{flags:?}\n{}", done.stderr);
        let certificate = done.certificate.unwrap();
        assert_eq!(verdict_of(&certificate), verdict_of(&healthy), "{flags:?}");
        if flags[0] == "--fail-every" {
            assert!(certificate["simulator"]["retries"].as_u64().unwrap() > 0);
        }
    }
}

#[test]
fn a_simulator_that_answers_nan_fails_the_run_naming_the_state() {
    let sim = python("thrusters2", &["--nan-above", "0.5"]);
    let dir = tempfile::tempdir().unwrap();
    let done = run(&job("thrusters2", &sim.url), dir.path());
    assert_eq!(done.code, 1, "a failed run exits 1\n{}", done.stderr);
    assert!(done.certificate.is_none(), "no verdict from a failed call");
    let error = &done.stderr;
    assert!(error.contains("non-finite number"), "{error}");
    let named = error
        .split("the state x = [")
        .nth(1)
        .and_then(|rest| rest.split(',').next())
        .and_then(|first| first.trim().parse::<f64>().ok())
        .unwrap_or_else(|| panic!("the state is named: {error}"));
    assert!(
        named > 0.5,
        "the named state is one the simulator refused: {error}"
    );
}

#[test]
fn a_declared_input_constant_below_the_truth_is_refuted_before_training() {
    let sim = python("hover", &[]);
    let dir = tempfile::tempdir().unwrap();
    let mut doc = job("hover", &sim.url);
    doc["target"]["lipschitz"]["u"] = json!(0.03);
    let done = run(&doc, dir.path());
    assert_eq!(done.code, 2, "{}", done.stderr);
    assert!(
        done.stderr.contains("/target/lipschitz/u"),
        "{}",
        done.stderr
    );
    assert!(
        done.stderr.contains("too small: between ["),
        "{}",
        done.stderr
    );
    assert!(!done.stderr.contains("Training"), "{}", done.stderr);
    assert!(done.certificate.is_none());
}

/// What `cbc-transfer check` printed and its exit code.
fn check(doc: &Value, dir: &Path) -> (i32, String, String) {
    let path = dir.join("job.json");
    std::fs::write(&path, serde_json::to_string_pretty(doc).unwrap()).unwrap();
    let done = Command::new(BIN)
        .args(["check", path.to_str().unwrap()])
        .output()
        .expect("run cbc-transfer check");
    (
        done.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&done.stdout).into_owned(),
        String::from_utf8_lossy(&done.stderr).into_owned(),
    )
}

/// The source-behind-a-simulator example pointed at `url`.
fn source_job(url: &str) -> Value {
    let mut doc = example("pendulum-source-blackbox");
    doc["source"]["dynamics"]["simulator"]["url"] = json!(url);
    doc
}

/// The line of `check`'s output that starts (after its indent) with `what`.
fn line<'a>(out: &'a str, what: &str) -> &'a str {
    out.lines()
        .find(|l| l.trim_start().starts_with(what))
        .unwrap_or_else(|| panic!("no line {what:?} in\n{out}"))
}

#[test]
fn a_source_behind_a_simulator_is_checked_as_its_expression_twin_is() {
    let sim = python("pendulum_source", &[]);
    let dir = tempfile::tempdir().unwrap();
    let doc = source_job(&sim.url);
    let (code, out, err) = check(&doc, dir.path());
    // The same job with the source written as expressions.
    let mut twin = doc.clone();
    twin["source"]["dynamics"] = json!({
        "expressions": ["x1 + tau*x2", "x2 + g*tau/l*sin(x1 + u1/(m*l^2))"],
        "params": {"tau": 0.01, "g": 9.8, "l": 1.0, "m": 1.0}
    });
    let (twin_code, twin_out, twin_err) = check(&twin, dir.path());
    assert_eq!((code, twin_code), (0, 0), "{err}\n{twin_err}");
    for what in ["(1)", "(2)", "(3)", "next states in X"] {
        let verdict = |o: &str| line(o, what).split_whitespace().any(|w| w == "pass");
        assert!(
            verdict(&out) && verdict(&twin_out),
            "{what}\n{out}\n{twin_out}"
        );
    }
    // The simulated source's constants are declared assumptions; the twin's derived.
    assert!(
        line(&out, "(3)").contains("through the source's simulator"),
        "{out}"
    );
    for constant in ["L_x", "L_u"] {
        assert!(
            line(&out, &format!("{constant} ")).contains("(declared)"),
            "{out}"
        );
        assert!(
            line(&twin_out, &format!("{constant} ")).contains("(derived)"),
            "{twin_out}"
        );
        assert!(
            out.contains(&format!("ASSUMPTION   {constant} = ")),
            "{constant} is an assumption:\n{out}"
        );
    }
    assert!(line(&out, "source simulator").contains("states"), "{out}");
    // A transfer against it is refused clearly, before any training.
    let done = run(&doc, dir.path());
    assert_eq!(done.code, 2, "{}", done.stderr);
    assert!(
        done.stderr.contains("/source/dynamics/simulator")
            && done
                .stderr
                .contains("cannot be trained against or certified yet"),
        "{}",
        done.stderr
    );
    assert!(done.certificate.is_none());
}

#[test]
fn a_declared_source_constant_below_the_truth_is_refuted_through_its_simulator() {
    let sim = python("pendulum_source", &[]);
    let dir = tempfile::tempdir().unwrap();
    let mut doc = source_job(&sim.url);
    // The truth is 1.098 (docs/design.md, the pendulum's reference constants).
    doc["source"]["lipschitz"]["x"] = json!(1.05);
    let (code, _, err) = check(&doc, dir.path());
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("/source/lipschitz/x") && err.contains("too small: between ["),
        "{err}"
    );
}

#[test]
fn a_source_simulator_whose_next_states_leave_the_safe_set_fails_its_check_clearly() {
    // The same pendulum, pushed 0.004 along x1 at every step: next states of
    // S's edge leave S, which (3) under invariance forbids.
    let sim = python("pendulum_source", &["--drift", "0.004"]);
    let dir = tempfile::tempdir().unwrap();
    let (code, out, err) = check(&source_job(&sim.url), dir.path());
    assert_eq!(code, 2, "{out}\n{err}");
    assert!(line(&out, "(3)").contains("FAIL"), "{out}");
    assert!(
        err.contains("the source certificate does not hold: (3) the source condition fails (through the source's simulator")
            && err.contains("cells fail; worst cell lower ["),
        "{err}"
    );
}

/// A simulator (`x⁺ = x`) that holds each request 30 ms and counts how many
/// it holds at once; its address and the largest count seen.
fn counting_simulator() -> (String, std::sync::Arc<std::sync::atomic::AtomicUsize>) {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let (now, most) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let seen = most.clone();
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/step", listener.local_addr().unwrap());
    listener.set_nonblocking(true).unwrap();
    std::thread::spawn(move || {
        let runtime = tokio::runtime::Runtime::new().unwrap();
        runtime.block_on(async move {
            let step = move |axum::Json(body): axum::Json<Value>| {
                let (now, most) = (now.clone(), most.clone());
                async move {
                    let held = now.fetch_add(1, Ordering::SeqCst) + 1;
                    most.fetch_max(held, Ordering::SeqCst);
                    tokio::time::sleep(std::time::Duration::from_millis(30)).await;
                    now.fetch_sub(1, Ordering::SeqCst);
                    axum::Json(json!({ "next": body["x"] }))
                }
            };
            let app = axum::Router::new().route("/step", axum::routing::post(step));
            let listener = tokio::net::TcpListener::from_std(listener).unwrap();
            axum::serve(listener, app).await.unwrap();
        });
    });
    (url, seen)
}

#[test]
fn a_simulator_is_sent_as_many_calls_at_once_as_its_concurrency_and_no_more() {
    let (url, most) = counting_simulator();
    let spec: SimulatorSpec =
        serde_json::from_value(json!({ "url": url, "max_batch": 10, "concurrency": 3 })).unwrap();
    let client = HttpSimulator::new(&spec, 1, 1).unwrap();
    let x: Vec<f64> = (0..100).map(f64::from).collect();
    // Four engine threads step at once, 10 calls each.
    std::thread::scope(|s| {
        for _ in 0..4 {
            s.spawn(|| assert_eq!(client.step(&x, &x, 100).unwrap(), x));
        }
    });
    let most = most.load(std::sync::atomic::Ordering::SeqCst);
    assert_eq!(most, 3, "calls in flight at most: {most}");
    assert_eq!(client.stats().calls, 40);
}
