//! The C export as firmware uses it: `tests/firmware/main.c`, a control loop
//! that includes `cbc_control.h` and calls `cbc_control`, is compiled
//! unchanged against the export of a deployment, the deployment is pointed
//! at another controller for the same plant, and the same file is compiled
//! against the new export. Each time it answers what `/control` answers,
//! bit for bit, for states in X, and refuses states outside X and
//! non-finite ones with a nonzero code, leaving `u` untouched.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use crate::support::binary::{BIN, Server, free_port, start_with};
use crate::support::{example, is_terminal, wait_for_job};
use serde_json::{Value, json};

const OUTSIDE_X: i32 = 1;
const NOT_FINITE: i32 = 2;

async fn certified(client: &reqwest::Client, base: &str, job: &Value) -> String {
    let response = client
        .post(format!("{base}/v1/jobs"))
        .json(job)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 202);
    let id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = wait_for_job(client, base, &id, Duration::from_secs(300), is_terminal).await;
    assert_eq!(job["status"], "certified", "{job}");
    let controller = job["controller_id"].as_str().unwrap().to_string();
    // The ended job says so, and reports its certificate's bound (not the
    // last check's, before tightening).
    let certificate: Value = client
        .get(format!("{base}/v1/controllers/{controller}/certificate"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(job["progress"]["phase"], "ended", "{job}");
    assert_eq!(job["progress"]["bound"], certificate["bound"], "{job}");
    assert_eq!(job["progress"]["E"], certificate["E"], "{job}");
    controller
}

/// `cbc-transfer export --deployment motor-1`, then main.c compiled against
/// it in `dir`: the program's path.
fn export_and_build(server: &Server, dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let output = Command::new(BIN)
        .args([
            "export",
            "--deployment",
            "motor-1",
            "--format",
            "c",
            "--out",
        ])
        .arg(dir.join("cbc_control.c"))
        .args(["--server", &server.base])
        .env_remove("CBC_TRANSFER_API_TOKEN")
        .output()
        .unwrap();
    assert!(output.status.success(), "export: {output:?}");
    assert!(
        dir.join("cbc_control.h").exists(),
        "no header beside the source"
    );
    let harness = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/firmware/main.c");
    let program = dir.join("loop");
    let output = Command::new("cc")
        .args([
            "-std=c99",
            "-O2",
            "-ffp-contract=off",
            "-Wall",
            "-Wextra",
            "-pedantic",
            "-Werror",
        ])
        .arg("-I")
        .arg(dir)
        .arg(&harness)
        .arg(dir.join("cbc_control.c"))
        .arg("-o")
        .arg(&program)
        .output()
        .expect("the C compiler `cc` runs");
    assert!(
        output.status.success(),
        "cc: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    program
}

/// The program's (code, u) for each state.
fn run(program: &Path, states: &[Vec<f64>], m: usize) -> Vec<(i32, Vec<f64>)> {
    let mut input = Vec::new();
    for v in states.iter().flatten() {
        input.extend_from_slice(&v.to_le_bytes());
    }
    let path = program.with_extension("in");
    std::fs::write(&path, input).unwrap();
    let output = Command::new(program)
        .stdin(std::fs::File::open(&path).unwrap())
        .output()
        .unwrap();
    assert!(output.status.success(), "the control loop: {output:?}");
    let record = 4 + 8 * m;
    assert_eq!(output.stdout.len(), record * states.len());
    output
        .stdout
        .chunks(record)
        .map(|r| {
            let code = i32::from_ne_bytes(r[..4].try_into().unwrap());
            let u = r[4..]
                .chunks(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                .collect();
            (code, u)
        })
        .collect()
}

async fn served(client: &reqwest::Client, base: &str, states: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let response = client
        .post(format!("{base}/v1/deployments/motor-1/control"))
        .json(&json!({ "xs": states }))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.unwrap();
    serde_json::from_value(body["us"].clone()).unwrap()
}

async fn deploy(client: &reqwest::Client, base: &str, controller: &str) {
    let response = client
        .put(format!("{base}/v1/deployments/motor-1"))
        .json(&json!({ "controller_id": controller }))
        .send()
        .await
        .unwrap();
    assert_eq!(
        response.status().as_u16() / 100,
        2,
        "{:?}",
        response.text().await
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn firmware_calls_cbc_control_unchanged_across_a_redeploy() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_with(dir.path().join("db.sqlite"), free_port(), &[]);
    let client = reqwest::Client::new();
    let motor = example("dc-motor");
    // The same plant, trained from a random start rather than at the affine
    // warm start: another function, so the redeploy shows.
    let mut trained = motor.clone();
    trained["training"]["warm_start"] = json!("none");
    let first = certified(&client, &server.base, &motor).await;
    let second = certified(&client, &server.base, &trained).await;

    let x = &motor["state_set"];
    let (lower, upper): (Vec<f64>, Vec<f64>) = (
        serde_json::from_value(x["lower"].clone()).unwrap(),
        serde_json::from_value(x["upper"].clone()).unwrap(),
    );
    let inside: Vec<Vec<f64>> = (0..=20)
        .map(|i| {
            let t = f64::from(i) / 20.0;
            vec![
                lower[0] + t * (upper[0] - lower[0]),
                upper[1] - t * (upper[1] - lower[1]),
            ]
        })
        .collect();
    let outside = [
        vec![upper[0] + 1e-9, 0.0],
        vec![0.0, lower[1] - 1.0],
        vec![f64::NAN, 0.0],
        vec![0.0, f64::INFINITY],
    ];
    let expected_codes = [OUTSIDE_X, OUTSIDE_X, NOT_FINITE, NOT_FINITE];
    let states: Vec<Vec<f64>> = inside.iter().chain(&outside).cloned().collect();

    let mut answers = Vec::new();
    for (round, controller) in [&first, &second].into_iter().enumerate() {
        deploy(&client, &server.base, controller).await;
        let program = export_and_build(&server, &dir.path().join(format!("round-{round}")));
        let got = run(&program, &states, 1);
        let want = served(&client, &server.base, &inside).await;
        for (i, ((code, u), w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(*code, 0, "round {round}: state {:?} refused", inside[i]);
            assert_eq!(
                u[0].to_bits(),
                w[0].to_bits(),
                "round {round}: {:?}",
                inside[i]
            );
        }
        for ((code, u), expected) in got[inside.len()..].iter().zip(expected_codes) {
            assert_eq!(*code, expected, "round {round}");
            assert_eq!(u[0], -12345.0, "u was written for a refused state");
        }
        answers.push(want);
    }
    assert_ne!(answers[0], answers[1], "the redeploy changed nothing");
}
