//! The SVG figures through the real binary: `run --out` writes them, `plot`
//! redraws them from files, they are well-formed XML with the series each
//! figure promises, and a not-certified job shows where it fails.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::{Value, json};

const BIN: &str = env!("CARGO_BIN_EXE_cbc-transfer");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn cbc(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .current_dir(ROOT)
        .output()
        .unwrap()
}

fn read_svg(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    roxmltree::Document::parse(&text)
        .unwrap_or_else(|e| panic!("{}: not XML: {e}", path.display()));
    text
}

/// The texts of an SVG (legend entries, captions, axis labels).
fn texts(svg: &str) -> Vec<String> {
    let doc = roxmltree::Document::parse(svg).unwrap();
    doc.descendants()
        .filter(|n| n.has_tag_name("text"))
        .map(|n| n.text().unwrap_or("").trim().to_string())
        .collect()
}

fn assert_has_texts(svg: &str, wanted: &[&str]) {
    let texts = texts(svg);
    for w in wanted {
        assert!(
            texts.iter().any(|t| t.starts_with(w)),
            "{w:?} missing from the figure's texts {texts:?}"
        );
    }
}

/// The bound of the certificate `run` wrote into `dir`.
fn certificate_bound(dir: &Path) -> f64 {
    let text = std::fs::read_to_string(dir.join("certificate.json")).unwrap();
    let certificate: Value = serde_json::from_str(&text).unwrap();
    certificate["bound"].as_f64().unwrap()
}

fn count(svg: &str, tag: &str) -> usize {
    let doc = roxmltree::Document::parse(svg).unwrap();
    doc.descendants().filter(|n| n.has_tag_name(tag)).count()
}

fn plot(dir: &Path, job: &str, out: &Path) -> Output {
    let (controller, certificate) = (dir.join("controller.json"), dir.join("certificate.json"));
    Command::new(BIN)
        .args(["plot", "--job", job, "--controller"])
        .arg(controller)
        .arg("--certificate")
        .arg(certificate)
        .arg("--out")
        .arg(out)
        .current_dir(ROOT)
        .output()
        .unwrap()
}

#[test]
fn a_certified_run_writes_the_three_figures_and_plot_redraws_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = cbc(&["run", "examples/dc-motor.json", "--out", out]);
    assert_eq!(
        run.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );

    let state = read_svg(&dir.path().join("state-set.svg"));
    assert_has_texts(
        &state,
        &[
            "accepted box",
            "failed boxes (0 in all)",
            "Xu (unsafe)",
            "X0 (initial)",
            "B = 0",
            "worst box",
            "bound ÷ η",
            "x1",
            "x2",
        ],
    );
    // The map: one rectangle per pixel of R at least, and the colour bar's 100.
    assert!(
        count(&state, "rect") > 500,
        "{} rects",
        count(&state, "rect")
    );
    let trajectories = read_svg(&dir.path().join("trajectories.svg"));
    assert_has_texts(
        &trajectories,
        &[
            "source under k",
            "target under k (no transfer)",
            "target under k̂",
            "starts",
            "B = 0",
        ],
    );
    // 4 corners and 8 random starts of the motor's X0, three loops each.
    assert!(count(&trajectories, "polyline") >= 3 * 12);
    let training = read_svg(&dir.path().join("training.svg"));
    assert_has_texts(&training, &["loss", "E", "bound", "η", "iteration"]);
    // The certificate's bound, after tightening, not only the checks' ones.
    let bound = certificate_bound(dir.path());
    assert_has_texts(
        &training,
        &[cbc_transfer::plot::training::final_label(bound).as_str()],
    );

    // `plot` draws the same figures from the files.
    let again = dir.path().join("again");
    let plotted = plot(dir.path(), "examples/dc-motor.json", &again);
    assert_eq!(
        plotted.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&plotted.stderr)
    );
    assert_eq!(read_svg(&again.join("state-set.svg")), state);

    // A certificate of 0.3.0 (no map, no history) still plots, and says so.
    let path = dir.path().join("certificate.json");
    let mut certificate: Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    certificate.as_object_mut().unwrap().remove("map");
    certificate.as_object_mut().unwrap().remove("history");
    std::fs::write(&path, certificate.to_string()).unwrap();
    let old = plot(dir.path(), "examples/dc-motor.json", &again);
    assert_eq!(
        old.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&old.stderr)
    );
    let state = read_svg(&again.join("state-set.svg"));
    assert!(state.contains("no map in this certificate"));
    assert!(!texts(&state).iter().any(|t| t.starts_with("accepted box")));
    assert!(read_svg(&again.join("training.svg")).contains("no history"));

    // A certificate of another job is refused, not drawn.
    let other = dir.path().join("other.json");
    let mut doc: Value = serde_json::from_str(include_str!("../examples/dc-motor.json")).unwrap();
    doc["barrier"]["eta"] = json!(0.3);
    std::fs::write(&other, doc.to_string()).unwrap();
    let refused = plot(dir.path(), other.to_str().unwrap(), &again);
    assert_eq!(refused.status.code(), Some(4));
}

#[test]
fn a_not_certified_map_shows_where_it_fails() {
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path().join("heavy.json");
    let mut doc: Value =
        serde_json::from_str(include_str!("../examples/pendulum-too-heavy.json")).unwrap();
    doc["training"] = json!({"max_iterations": 300, "check_every": 300});
    std::fs::write(&job, doc.to_string()).unwrap();
    let run = cbc(&[
        "run",
        job.to_str().unwrap(),
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert_eq!(
        run.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let state = read_svg(&dir.path().join("state-set.svg"));
    let failed = texts(&state)
        .into_iter()
        .find_map(|t| {
            t.strip_prefix("failed boxes (")?
                .strip_suffix(" in all)")?
                .parse::<u64>()
                .ok()
        })
        .expect("the legend counts the failed boxes");
    assert!(failed > 0);
    // Failed pixels are filled red (plotters writes the colour as rgb).
    assert!(state.contains("fill=\"#DC0000\""), "no red failed pixel");
}

#[test]
fn a_four_state_job_is_drawn_over_the_plane_it_chooses() {
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path().join("drone.json");
    let mut doc: Value = serde_json::from_str(include_str!("../examples/drone.json")).unwrap();
    // Few iterations: the verdict does not matter here, the plane does.
    doc["training"] = json!({"max_iterations": 100, "check_every": 100});
    doc["figures"] = json!({"axes": ["x3", "x1"], "labels": ["p1", "p2", "v1", "v2"]});
    std::fs::write(&job, doc.to_string()).unwrap();
    let out = dir.path().to_str().unwrap();
    let run = cbc(&["run", job.to_str().unwrap(), "--out", out]);
    assert!(
        matches!(run.status.code(), Some(0 | 3)),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let certificate: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("certificate.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(certificate["map"]["axes"], json!([2, 0]));
    for figure in ["state-set.svg", "trajectories.svg"] {
        let svg = read_svg(&dir.path().join(figure));
        assert_has_texts(&svg, &["v1", "p1"]);
        let texts = texts(&svg);
        assert!(
            texts
                .iter()
                .any(|t| t.contains("p2 = ") && t.contains("v2 = ")),
            "{figure}: the caption names where the other coordinates are fixed: {texts:?}"
        );
    }

    doc["figures"] = json!({"axes": ["x2", "x5"]});
    std::fs::write(&job, doc.to_string()).unwrap();
    let check = cbc(&["check", job.to_str().unwrap()]);
    assert_eq!(check.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&check.stderr);
    assert!(stderr.contains("/figures/axes/1"), "{stderr}");
}
