//! `cbc-transfer check` on the shipped examples: the three case studies pass
//! with verified margins of at least their `eta`, every invalid document is
//! refused with a message that names the problem and its place.

use std::process::Command;

fn check(path: &str) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_cbc-transfer"))
        .args(["check", path])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("run cbc-transfer");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The verified eta printed for a condition line.
fn verified(stdout: &str, label: &str) -> f64 {
    let line = stdout
        .lines()
        .find(|l| l.contains(label))
        .unwrap_or_else(|| panic!("no line {label:?} in\n{stdout}"));
    let after = line.split("verified eta ").nth(1).expect("verified eta");
    after.split_whitespace().next().unwrap().parse().unwrap()
}

#[test]
fn case_studies_pass_their_source_checks_with_the_stated_eta() {
    for (case, eta, method) in [
        ("examples/pendulum.json", 0.0132, "sound grid"),
        ("examples/dc-motor.json", 0.35, "exact"),
        ("examples/drone.json", 0.0133, "exact"),
    ] {
        let (code, out, err) = check(case);
        assert_eq!(code, 0, "{case}: {out}\n{err}");
        for label in ["(1) B <= -eta", "(2) B > eta", "(3) source condition"] {
            assert!(verified(&out, label) >= eta, "{case} {label}\n{out}");
        }
        let line = out.lines().find(|l| l.contains("(3) source")).unwrap();
        assert!(line.contains(method), "{case}: {line}");
    }
}

#[test]
fn derived_constants_agree_with_the_reference() {
    // the reference values (docs/design.md §1.4); interval-derived values may only be larger.
    let (_, out, _) = check("examples/pendulum.json");
    let constant = |name: &str| -> f64 {
        let line = out
            .lines()
            .find(|l| l.trim_start().starts_with(&format!("{name} ")))
            .unwrap_or_else(|| panic!("{name} missing\n{out}"));
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    };
    for (name, reference) in [
        ("L_x", 1.098),
        ("L_u", 0.098),
        ("L_x_hat", 1.0653),
        ("L_u_hat", 0.01936),
        ("L_dx", 0.1633),
        ("L_k", 3.035),
        ("L_B", 9.480),
    ] {
        let v = constant(name);
        assert!(
            v >= reference * (1.0 - 5e-4),
            "{name} = {v} below {reference}"
        );
        assert!(v <= reference * 1.005, "{name} = {v} far above {reference}");
    }
}

#[test]
fn invalid_documents_are_refused_with_their_place() {
    for (doc, needles) in [
        (
            "examples/invalid/pendulum-decrease.json",
            &["(3) the source condition fails", "worst cell"][..],
        ),
        (
            "examples/invalid/drone-paper-eta.json",
            &["(2) B > eta on the unsafe set fails"][..],
        ),
        (
            "examples/invalid/declared-lipschitz-too-small.json",
            &["/source/lipschitz/x", "too small", "difference quotient"][..],
        ),
        (
            "examples/invalid/malformed-expression.json",
            &["/target/dynamics/expressions/1", "column"][..],
        ),
        (
            "examples/invalid/unknown-parameter.json",
            &["/target/dynamics/expressions/1", "mass"][..],
        ),
    ] {
        let (code, out, err) = check(doc);
        assert_ne!(code, 0, "{doc} was accepted:\n{out}");
        for n in needles {
            assert!(err.contains(n), "{doc}: {n:?} not in\n{err}");
        }
    }
}

#[test]
fn a_document_with_several_problems_lists_them_all() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.json");
    let mut doc: serde_json::Value =
        serde_json::from_str(include_str!("../examples/dc-motor.json")).unwrap();
    doc["eps"] = serde_json::json!(-1.0);
    doc["state_set"]["lower"][0] = serde_json::json!(1.0);
    doc["barrier"]["eta"] = serde_json::json!(0);
    doc["surprise"] = serde_json::json!(true);
    std::fs::write(&path, doc.to_string()).unwrap();
    let (code, _, err) = check(path.to_str().unwrap());
    assert_eq!(code, 2);
    for n in ["/eps", "/state_set/lower/0", "/barrier/eta", "/surprise"] {
        assert!(err.contains(n), "{n} not in\n{err}");
    }
}

#[test]
fn verify_accepts_a_run_and_refuses_tampered_weights() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let bin = env!("CARGO_BIN_EXE_cbc-transfer");
    let root = env!("CARGO_MANIFEST_DIR");
    let run = Command::new(bin)
        .args(["run", "examples/dc-motor.json", "--out", out])
        .current_dir(root)
        .output()
        .unwrap();
    assert_eq!(
        run.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let verify = |job: &str| {
        Command::new(bin)
            .args(["verify", "--job", job])
            .arg("--controller")
            .arg(dir.path().join("controller.json"))
            .arg("--certificate")
            .arg(dir.path().join("certificate.json"))
            .current_dir(root)
            .output()
            .unwrap()
    };
    let ok = verify("examples/dc-motor.json");
    assert_eq!(
        ok.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );

    // a certificate written before maps and histories were kept still verifies
    let path = dir.path().join("certificate.json");
    let mut certificate: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(certificate["map"]["accepted"].is_array() && certificate["history"].is_array());
    certificate.as_object_mut().unwrap().remove("map");
    certificate.as_object_mut().unwrap().remove("history");
    std::fs::write(&path, certificate.to_string()).unwrap();
    let old = verify("examples/dc-motor.json");
    assert_eq!(
        old.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&old.stderr)
    );

    // a changed job is refused
    let other = dir.path().join("job.json");
    let mut doc: serde_json::Value =
        serde_json::from_str(include_str!("../examples/dc-motor.json")).unwrap();
    doc["barrier"]["eta"] = serde_json::json!(0.3);
    std::fs::write(&other, doc.to_string()).unwrap();
    let changed = verify(other.to_str().unwrap());
    assert_eq!(changed.status.code(), Some(4));
    assert!(String::from_utf8_lossy(&changed.stderr).contains("the job differs"));

    weights_are_checked_against_the_job(dir.path(), &verify);

    // one changed weight is refused
    let path = dir.path().join("controller.json");
    let mut weights: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let w = weights["layers"][1]["weights"][0][0].as_f64().unwrap();
    weights["layers"][1]["weights"][0][0] = serde_json::json!(w + 1e-9);
    std::fs::write(&path, weights.to_string()).unwrap();
    let tampered = verify("examples/dc-motor.json");
    assert_eq!(tampered.status.code(), Some(4));
    assert!(String::from_utf8_lossy(&tampered.stderr).contains("the controller differs"));
}

/// Each field of a weights document tampered with, its sha recomputed and
/// written into the certificate (what a tamperer who can rewrite both does):
/// a field that does not fit the job is refused by name (exit 4, or 2 for a
/// document that is not a network), anything else gets a certificate
/// recomputed from scratch for the new weights (exit 0 when it is the stored
/// one, 4 when it differs), never the stored verdict on trust.
fn weights_are_checked_against_the_job(
    dir: &std::path::Path,
    verify: &dyn Fn(&str) -> std::process::Output,
) {
    use serde_json::json;
    let weights_path = dir.join("controller.json");
    let certificate_path = dir.join("certificate.json");
    let original = std::fs::read_to_string(&weights_path).unwrap();
    let stored = std::fs::read_to_string(&certificate_path).unwrap();
    type Tamper = fn(&mut serde_json::Value);
    let cases: [(&str, Tamper, &[i32], &str); 8] = [
        (
            "input_dim",
            |w| w["input_dim"] = json!(3),
            &[4],
            "/input_dim",
        ),
        (
            "output_dim",
            |w| w["output_dim"] = json!(2),
            &[4],
            "/output_dim",
        ),
        (
            "activation",
            |w| w["activation"] = json!("tanh"),
            &[2],
            "/activation",
        ),
        (
            "a wider clamp above",
            |w| {
                w["output_bounds"]["upper"][0] =
                    json!(w["output_bounds"]["upper"][0].as_f64().unwrap() + 1.0)
            },
            &[4],
            "/output_bounds/upper/0",
        ),
        (
            "a wider clamp below",
            |w| {
                w["output_bounds"]["lower"][0] =
                    json!(w["output_bounds"]["lower"][0].as_f64().unwrap() - 1.0)
            },
            &[4],
            "/output_bounds/lower/0",
        ),
        (
            "no clamp",
            |w| {
                w.as_object_mut().unwrap().remove("output_bounds");
            },
            &[4],
            "/output_bounds",
        ),
        (
            "a narrower clamp",
            |w| {
                w["output_bounds"]["upper"][0] =
                    json!(w["output_bounds"]["upper"][0].as_f64().unwrap() * 0.5)
            },
            &[0, 4],
            "",
        ),
        (
            "a first-layer weight",
            |w| {
                w["layers"][0]["weights"][0][0] =
                    json!(w["layers"][0]["weights"][0][0].as_f64().unwrap() + 1e-3)
            },
            &[0, 4],
            "",
        ),
    ];
    for (what, tamper, codes, named) in cases {
        let mut weights: serde_json::Value = serde_json::from_str(&original).unwrap();
        tamper(&mut weights);
        let parsed: cbc_transfer::engine::MlpWeights =
            serde_json::from_value(weights.clone()).expect("still a weights document");
        let mut certificate: serde_json::Value = serde_json::from_str(&stored).unwrap();
        certificate["controller_sha256"] = json!(parsed.sha256());
        std::fs::write(&weights_path, weights.to_string()).unwrap();
        std::fs::write(&certificate_path, certificate.to_string()).unwrap();
        let out = verify("examples/dc-motor.json");
        let (stdout, stderr) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        let code = out.status.code().unwrap_or(-1);
        assert!(
            codes.contains(&code),
            "{what}: exit {code}\n{stdout}\n{stderr}"
        );
        assert!(
            !stderr.contains("controller differs"),
            "{what}: the sha was updated\n{stderr}"
        );
        if named.is_empty() {
            // Recomputed, never trusted: the certificate printed is the fresh one.
            assert!(
                stdout.contains("verdict"),
                "{what}: no recomputed certificate\n{stdout}"
            );
        } else {
            assert!(
                stderr.contains(named),
                "{what}: {named} not named\n{stderr}"
            );
        }
    }
    std::fs::write(&weights_path, original).unwrap();
    std::fs::write(&certificate_path, stored).unwrap();
}
