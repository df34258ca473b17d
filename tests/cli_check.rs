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
