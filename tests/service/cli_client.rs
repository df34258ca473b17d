//! The client subcommands (`submit`, `status`, `deploy`, `control`) against
//! the real service binary with the real engine and a token.

use std::path::Path;
use std::process::{Command, Output};

use crate::support::binary::{BIN, Server, free_port, start_with};
use serde_json::{Value, json};

const TOKEN: &str = "client-test-token";

fn start_server(dir: &Path) -> Server {
    start_with(
        dir.join("db.sqlite"),
        free_port(),
        &[("CBC_TRANSFER_API_TOKEN", TOKEN)],
    )
}

fn example(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples")
        .join(name)
        .to_string_lossy()
        .into_owned()
}

/// The binary with `args`, `--server` and, if given, the token.
fn client(server: &Server, args: &[&str], token: Option<&str>) -> Output {
    let mut command = Command::new(BIN);
    command.args(args).args(["--server", &server.base]);
    match token {
        Some(t) => command.env("CBC_TRANSFER_API_TOKEN", t),
        None => command.env_remove("CBC_TRANSFER_API_TOKEN"),
    };
    command.output().expect("the binary runs")
}

fn stdout_json(output: &Output) -> Value {
    serde_json::from_slice(&output.stdout).unwrap_or_else(|e| panic!("{e}: {output:?}"))
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_wait_status_deploy_and_control() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path());
    let token = Some(TOKEN);

    // An invalid job: refused at once, every problem with its path, exit 2.
    let output = client(
        &server,
        &["submit", &example("invalid/malformed-expression.json")],
        token,
    );
    assert_eq!(output.status.code(), Some(2), "{output:?}");
    assert!(stderr(&output).contains("422"), "{output:?}");
    assert!(
        stderr(&output).contains("  /"),
        "located problems: {output:?}"
    );

    // Without --wait: the id, at once.
    let output = client(
        &server,
        &["submit", &example("dc-motor.json"), "--json"],
        token,
    );
    assert_eq!(output.status.code(), Some(0), "{output:?}");
    let accepted = stdout_json(&output);
    assert_eq!(accepted["status"], "queued");

    let output = client(
        &server,
        &["submit", &example("dc-motor.json"), "--wait", "--json"],
        token,
    );
    assert_eq!(output.status.code(), Some(0), "{output:?}");
    let job = stdout_json(&output);
    assert_eq!(job["status"], "certified", "{job}");
    let id = job["id"].as_str().unwrap();
    let controller = job["controller_id"].as_str().unwrap();

    let output = client(&server, &["status", id], token);
    assert_eq!(output.status.code(), Some(0), "{output:?}");
    let text = String::from_utf8(output.stdout).unwrap();
    assert!(text.starts_with(&format!("{id}  certified")), "{text}");
    assert!(text.contains(controller), "{text}");
    let output = client(&server, &["status", id, "--json"], token);
    assert_eq!(stdout_json(&output)["id"], id);

    let output = client(&server, &["deploy", "motor", controller, "--json"], token);
    assert_eq!(output.status.code(), Some(0), "{output:?}");
    let deployment = stdout_json(&output);
    assert_eq!(deployment["revision"], 1);
    assert_eq!(deployment["controller_id"], controller);

    // The client prints the exact f64 the service answers.
    let output = client(&server, &["control", "motor", "--x", "0.01,-0.02"], token);
    assert_eq!(output.status.code(), Some(0), "{output:?}");
    let printed: f64 = String::from_utf8(output.stdout)
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    let answer: Value = reqwest::Client::new()
        .post(format!("{}/v1/deployments/motor/control", server.base))
        .bearer_auth(TOKEN)
        .json(&json!({"x": [0.01, -0.02]}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        printed.to_bits(),
        answer["u"][0].as_f64().unwrap().to_bits()
    );
    let output = client(
        &server,
        &["control", "motor", "--x", "0.01,-0.02", "--json"],
        token,
    );
    assert_eq!(stdout_json(&output), answer);

    // A state outside X and an unknown controller are invalid requests.
    let output = client(&server, &["control", "motor", "--x", "2,0"], token);
    assert_eq!(output.status.code(), Some(2), "{output:?}");
    assert!(stderr(&output).contains("/x"), "{output:?}");
    let output = client(&server, &["deploy", "motor", "no-such-controller"], token);
    assert_eq!(output.status.code(), Some(2), "{output:?}");

    // No token, no server: exit 1; an unknown job is the request's fault, 2.
    let output = client(&server, &["status", id], None);
    assert_eq!(output.status.code(), Some(1), "{output:?}");
    assert!(stderr(&output).contains("401"), "{output:?}");
    let output = client(&server, &["status", "no-such-job"], token);
    assert_eq!(output.status.code(), Some(2), "{output:?}");
    assert!(stderr(&output).contains("404"), "{output:?}");
    let output = Command::new(BIN)
        .args(["status", id, "--server"])
        .arg(format!("http://127.0.0.1:{}", free_port()))
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1), "{output:?}");
    assert!(stderr(&output).contains("cannot reach"), "{output:?}");
}

/// A usage error is 64, not 2 (an invalid job); help is 0 and documents
/// every flag of `verify`.
#[test]
fn usage_errors_exit_64() {
    for args in [
        &["status"][..],
        &["control", "motor"],
        &["control", "motor", "--x", "a,b"],
        &["export", "--format", "pdf"],
        &["no-such-command"],
    ] {
        let output = Command::new(BIN).args(args).output().unwrap();
        assert_eq!(output.status.code(), Some(64), "{args:?}: {output:?}");
    }
    let output = Command::new(BIN)
        .args(["verify", "--help"])
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(0));
    let help = String::from_utf8(output.stdout).unwrap();
    for line in help.lines().filter(|l| l.trim_start().starts_with("--")) {
        let flag = line.split_whitespace().next().unwrap();
        if flag != "--help" {
            let described = line.split_whitespace().count() > 2;
            assert!(described, "`verify {flag}` has no help text: {help}");
        }
    }
    assert!(help.contains("--certificate"), "{help}");
}
