//! Exports against real parts: the real binary trains and certifies the DC
//! motor; its C export, compiled by the system's C compiler, is compared bit
//! for bit with `/control` and with the served evaluation; its ONNX export
//! is loaded by ONNX Runtime (in a venv this test creates) and compared
//! within a stated tolerance.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

use crate::support::binary::{BIN, Server, free_port, start_with};
use crate::support::{example, is_terminal, wait_for_job};
use cbc_transfer::engine::model::spec::BoxSpec;
use cbc_transfer::engine::nn::mlp::LayerWeights;
use cbc_transfer::engine::{Mlp, MlpWeights};
use cbc_transfer::export::{Format, Options, Subject};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

/// The packages the ONNX comparison installs, pinned so that CI runs the
/// runtime it ran before.
const PYTHON_PACKAGES: [&str; 3] = ["onnxruntime==1.32.0", "onnx==1.23.2", "numpy<3"];

fn start_server(dir: &Path) -> Server {
    start_with(dir.join("db.sqlite"), free_port(), &[])
}

/// A certified DC-motor controller on a running server: (server, controller id).
async fn certified_dc_motor(dir: &Path, client: &reqwest::Client) -> (Server, String) {
    let server = start_server(dir);
    let response = client
        .post(format!("{}/v1/jobs", server.base))
        .json(&example("dc-motor"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 202);
    let id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = wait_for_job(
        client,
        &server.base,
        &id,
        Duration::from_secs(300),
        is_terminal,
    )
    .await;
    assert_eq!(job["status"], "certified", "{job}");
    let controller = job["controller_id"].as_str().unwrap().to_string();
    (server, controller)
}

/// The controller's state set X and output dimension.
async fn state_set(client: &reqwest::Client, base: &str) -> (Vec<f64>, Vec<f64>, usize) {
    let controller: Value = get(client, base).await.json().await.unwrap();
    let set = &controller["state_set"];
    (
        serde_json::from_value(set["lower"].clone()).unwrap(),
        serde_json::from_value(set["upper"].clone()).unwrap(),
        controller["output_dim"].as_u64().unwrap() as usize,
    )
}

async fn get(client: &reqwest::Client, url: &str) -> reqwest::Response {
    let response = client.get(url).send().await.unwrap();
    assert_eq!(response.status(), 200, "GET {url}");
    response
}

/// `count` states uniform in the box, after its corners, its centre and
/// the zero state with both signs of zero.
fn states_in(lower: &[f64], upper: &[f64], count: usize, seed: u64) -> Vec<Vec<f64>> {
    let n = lower.len();
    let mut states: Vec<Vec<f64>> = (0..1usize << n)
        .map(|corner| {
            (0..n)
                .map(|k| {
                    if corner >> k & 1 == 1 {
                        upper[k]
                    } else {
                        lower[k]
                    }
                })
                .collect()
        })
        .collect();
    states.push((0..n).map(|k| 0.5 * (lower[k] + upper[k])).collect());
    states.push(vec![0.0; n]);
    states.push(vec![-0.0; n]);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    while states.len() < count {
        states.push(
            (0..n)
                .map(|k| lower[k] + (upper[k] - lower[k]) * rng.random::<f64>())
                .collect(),
        );
    }
    states
}

fn bits(rows: &[Vec<f64>]) -> Vec<Vec<u64>> {
    rows.iter()
        .map(|r| r.iter().map(|v| v.to_bits()).collect())
        .collect()
}

fn write_f64s(path: &Path, rows: &[Vec<f64>]) {
    let mut bytes = Vec::new();
    for v in rows.iter().flatten() {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap();
}

fn read_f64s(bytes: &[u8], width: usize) -> Vec<Vec<f64>> {
    assert_eq!(bytes.len() % (8 * width), 0);
    bytes
        .chunks(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect::<Vec<_>>()
        .chunks(width)
        .map(<[f64]>::to_vec)
        .collect()
}

/// Compile `source` (with its `header`) and a driver that maps binary
/// states on stdin to binary controls on stdout, and run it on `states`,
/// every one of which the entry point must accept.
fn run_c(
    dir: &Path,
    (source, header): (&[u8], &[u8]),
    flags: &[&str],
    states: &[Vec<f64>],
    m: usize,
) -> Vec<Vec<f64>> {
    let tag = flags.join("").replace(['-', '=', ' '], "");
    let controller = dir.join("cbc_control.c");
    std::fs::write(&controller, source).unwrap();
    std::fs::write(dir.join("cbc_control.h"), header).unwrap();
    let driver = dir.join("driver.c");
    std::fs::write(
        &driver,
        r#"#include <stdio.h>
#include "cbc_control.h"
int main(void) {
    double x[CBC_CONTROL_X_DIM], u[CBC_CONTROL_U_DIM];
    while (fread(x, sizeof x[0], CBC_CONTROL_X_DIM, stdin) == CBC_CONTROL_X_DIM) {
        if (cbc_control(x, u) != CBC_CONTROL_OK) return 2;
        if (fwrite(u, sizeof u[0], CBC_CONTROL_U_DIM, stdout) != CBC_CONTROL_U_DIM) return 1;
    }
    return 0;
}
"#,
    )
    .unwrap();
    let program = dir.join(format!("controller-{tag}"));
    let output = Command::new("cc")
        .args(flags)
        .arg("-I")
        .arg(dir)
        .arg(&controller)
        .arg(&driver)
        .arg("-o")
        .arg(&program)
        .output()
        .expect("the C compiler `cc` runs");
    assert!(
        output.status.success(),
        "cc {flags:?} failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let input = dir.join("states.bin");
    write_f64s(&input, states);
    let output = Command::new(&program)
        .stdin(std::fs::File::open(&input).unwrap())
        .output()
        .unwrap();
    assert!(output.status.success(), "the driver: {output:?}");
    read_f64s(&output.stdout, m)
}

/// The strict build a user is told to use, and an aggressive one without
/// `-ffp-contract=off` on the host's own instruction set (FMA on this
/// machine), which only the pragmas in the file keep exact.
const C_BUILDS: [&[&str]; 2] = [
    &[
        "-std=c99",
        "-O2",
        "-ffp-contract=off",
        "-Wall",
        "-Wextra",
        "-pedantic",
        "-Werror",
    ],
    &["-std=gnu99", "-O3", "-march=native"],
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn c_export_is_bit_exact_with_control() {
    let dir = tempfile::tempdir().unwrap();
    let client = reqwest::Client::new();
    let (server, id) = certified_dc_motor(dir.path(), &client).await;
    let base = format!("{}/v1/controllers/{id}", server.base);

    let (lower, upper, m) = state_set(&client, &base).await;
    let fetch = |format: &'static str| {
        let (client, url) = (client.clone(), format!("{base}/export?format={format}"));
        async move { get(&client, &url).await.bytes().await.unwrap() }
    };
    let (source, header) = (fetch("c").await, fetch("h").await);
    let files = (&source[..], &header[..]);

    // 2·10⁴ states through the real /control, in batches of its maximum.
    let states = states_in(&lower, &upper, 20_000, 1);
    let mut served = Vec::new();
    for batch in states.chunks(10_000) {
        let response = client
            .post(format!("{base}/control"))
            .json(&json!({ "xs": batch }))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 200);
        let body: Value = response.json().await.unwrap();
        served.extend(serde_json::from_value::<Vec<Vec<f64>>>(body["us"].clone()).unwrap());
    }
    for flags in C_BUILDS {
        let compiled = run_c(dir.path(), files, flags, &states, m);
        assert_eq!(compiled.len(), states.len());
        let first_difference = bits(&compiled)
            .iter()
            .zip(bits(&served))
            .position(|(c, s)| *c != s);
        assert_eq!(
            first_difference.map(|i| (&states[i], &compiled[i], &served[i])),
            None,
            "cc {flags:?}: the C export differs from /control"
        );
    }

    // 10⁵ more against the served evaluation itself, on the same weights.
    let weights_text = get(&client, &format!("{base}/weights"))
        .await
        .text()
        .await
        .unwrap();
    let weights: MlpWeights = serde_json::from_str(&weights_text).unwrap();
    let mlp = Mlp::from_weights(&weights, None).unwrap();
    let states = states_in(&lower, &upper, 100_000, 2);
    let expected: Vec<Vec<f64>> = states.iter().map(|x| mlp.eval(x)).collect();
    let compiled = run_c(dir.path(), files, C_BUILDS[0], &states, m);
    assert!(bits(&compiled) == bits(&expected));

    // The CLI writes the same files from the same documents (the job's, for
    // X), and refuses weights that are not the certified ones.
    let certificate_text = get(&client, &format!("{base}/certificate"))
        .await
        .text()
        .await
        .unwrap();
    let controller: Value = get(&client, &base).await.json().await.unwrap();
    let job_url = format!(
        "{}/v1/jobs/{}/document",
        server.base,
        controller["job_id"].as_str().unwrap()
    );
    let job_text = get(&client, &job_url).await.text().await.unwrap();
    let files = dir.path();
    std::fs::write(files.join("controller.json"), &weights_text).unwrap();
    std::fs::write(files.join("certificate.json"), &certificate_text).unwrap();
    std::fs::write(files.join("job.json"), &job_text).unwrap();
    let exported = files.join("exported.c");
    let cli = |controller: &str| {
        Command::new(BIN)
            .arg("export")
            .arg("--job")
            .arg(files.join("job.json"))
            .arg("--controller")
            .arg(files.join(controller))
            .arg("--certificate")
            .arg(files.join("certificate.json"))
            .args(["--format", "c", "--out"])
            .arg(&exported)
            .output()
            .unwrap()
    };
    let output = cli("controller.json");
    assert!(output.status.success(), "{output:?}");
    assert_eq!(std::fs::read(&exported).unwrap(), source.to_vec());
    assert_eq!(
        std::fs::read(exported.with_extension("h")).unwrap(),
        header.to_vec()
    );
    let mut tampered: Value = serde_json::from_str(&weights_text).unwrap();
    tampered["layers"][0]["biases"][0] = json!(0.5);
    std::fs::write(files.join("tampered.json"), tampered.to_string()).unwrap();
    let output = cli("tampered.json");
    assert_eq!(output.status.code(), Some(4), "{output:?}");
}

/// A network made to catch a reordered or fused sum: wide rows of mixed
/// magnitudes, with exact zeros of both signs and a subnormal among the
/// weights. Unclamped, so that its outputs can be measured first.
fn adversarial_weights(seed: u64) -> MlpWeights {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let value = |rng: &mut ChaCha8Rng| match rng.random_range(0..20) {
        0 => 0.0,
        1 => -0.0,
        2 => 5e-324,
        3 => rng.random_range(-1e3..1e3),
        _ => rng.random_range(-1.0..1.0) * 10f64.powi(rng.random_range(-4..1)),
    };
    let widths = [3, 48, 48, 2];
    let layers = widths
        .windows(2)
        .map(|w| LayerWeights {
            weights: (0..w[1])
                .map(|_| (0..w[0]).map(|_| value(&mut rng)).collect())
                .collect(),
            biases: (0..w[1]).map(|_| value(&mut rng)).collect(),
        })
        .collect();
    MlpWeights {
        input_dim: 3,
        output_dim: 2,
        activation: "relu".into(),
        layers,
        output_bounds: None,
    }
}

/// Bounds that clamp the second output on a fifth of `states` from each
/// side and leave the first one free.
fn clamp_some(weights: &mut MlpWeights, states: &[Vec<f64>]) {
    let mlp = Mlp::from_weights(weights, None).unwrap();
    let mut second: Vec<f64> = states.iter().map(|x| mlp.eval(x)[1]).collect();
    second.sort_by(f64::total_cmp);
    let at = |q: f64| second[(q * second.len() as f64) as usize];
    weights.output_bounds = Some(BoxSpec {
        lower: vec![-1e300, at(0.2)],
        upper: vec![1e300, at(0.8)],
    });
}

fn certificate_for(weights: &MlpWeights) -> Value {
    json!({
        "controller_sha256": weights.sha256(),
        "job_sha256": "0".repeat(64),
        "verdict": "not_certified",
        "version": env!("CARGO_PKG_VERSION"),
    })
}

/// The adversarial networks' states and their box.
const ADVERSARIAL_LOWER: [f64; 3] = [-3.0, -1e-3, -1.0];
const ADVERSARIAL_UPPER: [f64; 3] = [3.0, 1e-3, 1.0];

/// An uncertified network's export: refused unless allowed, and then
/// marked as such in its first line.
fn uncertified(weights: &MlpWeights) -> Subject {
    let certificate = certificate_for(weights);
    let state_set = BoxSpec {
        lower: ADVERSARIAL_LOWER.to_vec(),
        upper: ADVERSARIAL_UPPER.to_vec(),
    };
    assert!(Subject::new(weights, &certificate, &state_set, &Options::default()).is_err());
    let allowed = Options {
        allow_uncertified: true,
        ..Options::default()
    };
    let subject = Subject::new(weights, &certificate, &state_set, &allowed).unwrap();
    for format in [Format::C, Format::Header] {
        let text = String::from_utf8(subject.export(format).bytes).unwrap();
        assert!(text.starts_with("/* NOT CERTIFIED"), "{text}");
    }
    subject
}

/// Unclamped (infinite bounds: no comparison in C) and clamped from both sides.
#[test]
fn c_export_is_bit_exact_on_an_adversarial_network() {
    let dir = tempfile::tempdir().unwrap();
    let states = states_in(&ADVERSARIAL_LOWER, &ADVERSARIAL_UPPER, 20_000, 3);
    let free = adversarial_weights(7);
    let mut clamped = free.clone();
    clamp_some(&mut clamped, &states);
    for weights in [free, clamped] {
        let subject = uncertified(&weights);
        let (source, header) = (subject.export(Format::C), subject.export(Format::Header));
        let mlp = Mlp::from_weights(&weights, None).unwrap();
        let expected: Vec<Vec<f64>> = states.iter().map(|x| mlp.eval(x)).collect();
        for flags in C_BUILDS {
            let files = (&source.bytes[..], &header.bytes[..]);
            let compiled = run_c(dir.path(), files, flags, &states, 2);
            let first_difference = bits(&compiled)
                .iter()
                .zip(bits(&expected))
                .position(|(c, s)| *c != s);
            assert_eq!(
                first_difference.map(|i| (&states[i], &compiled[i], &expected[i])),
                None,
                "cc {flags:?}"
            );
        }
    }
}

// ------------------------------------------------------------------ ONNX

/// A venv with ONNX Runtime, made once per target directory.
fn onnx_python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| {
        let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("onnx-venv");
        let python = venv.join("bin/python");
        let ready = |python: &Path| {
            Command::new(python)
                .args(["-c", "import onnxruntime, onnx, numpy"])
                .status()
                .is_ok_and(|s| s.success())
        };
        if !ready(&python) {
            let status = Command::new("python3")
                .args(["-m", "venv"])
                .arg(&venv)
                .status()
                .expect("python3 runs");
            assert!(status.success(), "python3 -m venv failed");
            let status = Command::new(venv.join("bin/pip"))
                .args(["install", "--quiet", "--disable-pip-version-check"])
                .args(PYTHON_PACKAGES)
                .status()
                .expect("pip runs");
            assert!(status.success(), "pip install {PYTHON_PACKAGES:?} failed");
            assert!(ready(&python));
        }
        python
    })
}

/// Check the model with ONNX's own checker and run it in ONNX Runtime.
fn run_onnx(dir: &Path, model: &[u8], states: &[Vec<f64>], m: usize) -> Vec<Vec<f64>> {
    let model_path = dir.join("model.onnx");
    std::fs::write(&model_path, model).unwrap();
    let input = dir.join("onnx-states.bin");
    write_f64s(&input, states);
    let script = r#"
import sys
import numpy as np
import onnx
import onnxruntime as ort

model_path, states_path, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
model = onnx.load(model_path)
onnx.checker.check_model(model, full_check=True)
meta = {p.key: p.value for p in model.metadata_props}
for key in ("controller_sha256", "job_sha256", "verdict", "assumptions", "state_set", "input_set"):
    assert key in meta, (key, meta)
assert (meta["verdict"] == "certified") == ("warning" not in meta), meta
session = ort.InferenceSession(model_path, providers=["CPUExecutionProvider"])
x = np.fromfile(states_path, dtype="<f8").reshape(-1, n)
(u,) = session.run(["u"], {"x": x})
assert u.dtype == np.float64, u.dtype
sys.stdout.buffer.write(np.ascontiguousarray(u, dtype="<f8").tobytes())
"#;
    let mut child = Command::new(onnx_python())
        .arg("-")
        .arg(&model_path)
        .arg(&input)
        .arg(states[0].len().to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(script.as_bytes())
        .unwrap();
    let output = child.wait_with_output().unwrap();
    assert!(
        output.status.success(),
        "ONNX Runtime: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    read_f64s(&output.stdout, m)
}

/// The ONNX model approximates the served function: each output within
/// `1e-12·(1 + Σ|w||a|)` of it, the scale of the rounding error of the sums
/// (`Σ|w||a|` propagated through the layers), so a wrong weight, layer,
/// transpose or clamp fails while another summation order passes.
fn assert_close(mlp: &Mlp, states: &[Vec<f64>], got: &[Vec<f64>]) -> f64 {
    assert_eq!(got.len(), states.len());
    let mut worst: f64 = 0.0;
    for (x, u) in states.iter().zip(got) {
        let expected = mlp.eval(x);
        // The magnitude of each output's terms.
        let mut scale: Vec<f64> = x.iter().map(|v| v.abs()).collect();
        for layer in mlp.layers() {
            scale = (0..layer.rows)
                .map(|r| {
                    layer
                        .row(r)
                        .iter()
                        .zip(&scale)
                        .map(|(w, a)| w.abs() * a)
                        .sum::<f64>()
                        + layer.b[r].abs()
                })
                .collect();
        }
        for j in 0..expected.len() {
            let error = (u[j] - expected[j]).abs() / (1.0 + scale[j]);
            assert!(
                error <= 1e-12,
                "x = {x:?}: ONNX {} vs served {} (scaled error {error:e})",
                u[j],
                expected[j]
            );
            worst = worst.max(error);
        }
    }
    worst
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn onnx_export_runs_in_onnx_runtime() {
    let dir = tempfile::tempdir().unwrap();
    let client = reqwest::Client::new();
    let (server, id) = certified_dc_motor(dir.path(), &client).await;
    let base = format!("{}/v1/controllers/{id}", server.base);
    let model = get(&client, &format!("{base}/export?format=onnx"))
        .await
        .bytes()
        .await
        .unwrap();
    let weights: MlpWeights = get(&client, &format!("{base}/weights"))
        .await
        .json()
        .await
        .unwrap();
    let (lower, upper, m) = state_set(&client, &base).await;
    drop(server);
    let mlp = Mlp::from_weights(&weights, None).unwrap();
    let states = states_in(&lower, &upper, 20_000, 4);
    let got = run_onnx(dir.path(), &model, &states, m);
    let worst = assert_close(&mlp, &states, &got);
    eprintln!("dc-motor ONNX: worst scaled difference {worst:e}");

    // Per-output bounds take the Max/Min path instead of Clip; no bounds
    // leave Clip without inputs.
    let states = states_in(&ADVERSARIAL_LOWER, &ADVERSARIAL_UPPER, 20_000, 5);
    let free = adversarial_weights(11);
    let mut clamped = free.clone();
    clamp_some(&mut clamped, &states);
    for weights in [free, clamped] {
        let exported = uncertified(&weights).export(Format::Onnx);
        let mlp = Mlp::from_weights(&weights, None).unwrap();
        let got = run_onnx(dir.path(), &exported.bytes, &states, 2);
        let worst = assert_close(&mlp, &states, &got);
        eprintln!("adversarial ONNX: worst scaled difference {worst:e}");
    }
}
