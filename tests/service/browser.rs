//! The browser pages in a real headless Chromium against the real binary:
//! a job runs to its end, then its page must hold the verdict and the three
//! figures in the DOM, and the screenshot must show them (enough
//! non-background pixels where each figure sits). Needs `chromium` (CI
//! installs Debian's). Costs about 40 s: the dc-motor job and three
//! Chromium starts.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use crate::support::binary::{free_port, start_with};
use crate::support::example;
use serde_json::{Value, json};

/// The window: two figures side by side, the third below.
const WINDOW: (u32, u32) = (1700, 1600);

fn chromium(profile: &Path, args: &[&str], url: &str) -> Vec<u8> {
    let output = Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--window-size={},{}", WINDOW.0, WINDOW.1))
        .args(args)
        .arg(url)
        .output()
        .expect("chromium runs (apt-get install chromium)");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    output.stdout
}

async fn finished_job(base: &str) -> Value {
    let client = reqwest::Client::new();
    let mut doc = example("dc-motor");
    doc["name"] = json!("browser motor");
    let accepted: Value = client
        .post(format!("{base}/v1/jobs"))
        .json(&doc)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let url = format!("{base}/v1/jobs/{}", accepted["id"].as_str().unwrap());
    let started = Instant::now();
    loop {
        let job: Value = client.get(&url).send().await.unwrap().json().await.unwrap();
        if job["controller_id"].is_string() {
            return job;
        }
        assert!(started.elapsed() < Duration::from_secs(300), "{job}");
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

/// Pixels of a region that are not the page's white background.
fn drawn_pixels(png: &[u8], x: std::ops::Range<u32>, y: std::ops::Range<u32>) -> usize {
    let decoder = png::Decoder::new(std::io::Cursor::new(png));
    let mut reader = decoder.read_info().unwrap();
    let mut buffer = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buffer).unwrap();
    let channels = info.color_type.samples();
    let mut count = 0;
    for row in y.start..y.end.min(info.height) {
        for column in x.start..x.end.min(info.width) {
            let at = (row * info.width + column) as usize * channels;
            count += usize::from(buffer[at..at + 3].iter().any(|&c| c < 235));
        }
    }
    count
}

#[tokio::test]
async fn the_job_page_shows_the_verdict_and_the_figures_in_chromium() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_with(dir.path().join("db.sqlite"), free_port(), &[]);
    let job = finished_job(&server.base).await;
    let page = format!("{}/jobs/{}", server.base, job["id"].as_str().unwrap());

    let dom = chromium(&dir.path().join("profile-dom"), &["--dump-dom"], &page);
    let dom = String::from_utf8(dom).unwrap();
    assert!(
        dom.contains("id=\"verdict\" class=\"certified\">certified<"),
        "{dom}"
    );
    for figure in cbc_transfer::plot::FIGURE_FILES {
        assert!(
            dom.contains(&format!("/figures/{figure}\"")),
            "{figure} not in {dom}"
        );
    }
    let index = chromium(
        &dir.path().join("profile-index"),
        &["--dump-dom"],
        &format!("{}/", server.base),
    );
    assert!(String::from_utf8(index).unwrap().contains("browser motor"));

    let shot = dir.path().join("job.png");
    chromium(
        &dir.path().join("profile-shot"),
        &[&format!("--screenshot={}", shot.display())],
        &page,
    );
    let png = std::fs::read(&shot).unwrap();
    // The figures start below the verdict line: two side by side, one below.
    let regions = [
        (20..820, 260..880),
        (840..1640, 260..880),
        (20..820, 920..1540),
    ];
    for (figure, (x, y)) in cbc_transfer::plot::FIGURE_FILES.iter().zip(regions) {
        let drawn = drawn_pixels(&png, x, y);
        assert!(
            drawn > 15_000,
            "{figure}: only {drawn} drawn pixels in its region"
        );
    }
}
