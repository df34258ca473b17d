//! Load that does not stop, against the real binary: 1 000 jobs submitted
//! at once (all but a few refused by the queue limit, 503 with
//! `Retry-After`), then for `CBC_TRANSFER_SOAK_S` seconds (60 here; the
//! 10-minute benchmark is `benches/soak.sh`) 200 event streams open at all
//! times, `/control` through a deployment on four connections without a
//! pause, and a new burst of submissions every two seconds so that the
//! pool trains throughout. Asserted is only what does not depend on the
//! machine's load: no request hangs past its timeout, every accepted job
//! ends, every stream of an ended job sees its end, and the server's open
//! files and memory do not grow after the warm-up. The latencies are
//! printed, never asserted.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use futures::StreamExt;
use serde_json::{Value, json};
use tokio::sync::Mutex;

use super::{
    client_with_timeout, deploy, eventually, metric, motor_job, training_job, wait_terminal,
    wait_verdict,
};
use crate::support::binary::{free_port, start_logged};

const STREAMS: usize = 200;
const CONTROL_CONNECTIONS: usize = 4;
const BURST: usize = 1000;
const TOP_UP: usize = 50;
const QUEUE_LIMIT: &str = "8";
const REQUEST_TIMEOUT_S: u64 = 10;

fn soak() -> Duration {
    let seconds = std::env::var("CBC_TRANSFER_SOAK_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    Duration::from_secs(seconds)
}

/// The server's resident memory (KiB) and open file descriptors.
fn footprint(pid: u32) -> (u64, usize) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .count();
    (rss, fds)
}

/// Who was accepted and refused, and the ids of the accepted.
#[derive(Default)]
struct Submissions {
    accepted: Vec<String>,
    refused: usize,
}

/// `count` submissions at once on connections that are not kept (so the
/// server's open files measure the server, not this client's pool).
async fn burst(base: &str, count: usize, round: usize, into: &Mutex<Submissions>) {
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .timeout(Duration::from_secs(REQUEST_TIMEOUT_S + 20))
        .build()
        .unwrap();
    let requests = (0..count).map(|i| {
        let doc = if i % 2 == 0 {
            motor_job(
                &format!("load {round}.{i}"),
                json!({ "seed": round * count + i }),
            )
        } else {
            training_job(
                &format!("load {round}.{i}"),
                1000,
                (round * count + i) as u64,
            )
        };
        let client = client.clone();
        let url = format!("{base}/v1/jobs");
        async move {
            let response = client
                .post(url)
                .json(&doc)
                .send()
                .await
                .expect("a submission hung");
            let status = response.status().as_u16();
            let retry_after = response.headers().contains_key("retry-after");
            let body: Value = response.json().await.unwrap_or(Value::Null);
            (status, retry_after, body)
        }
    });
    let answers = futures::future::join_all(requests).await;
    let mut submissions = into.lock().await;
    for (status, retry_after, body) in answers {
        match status {
            202 => submissions
                .accepted
                .push(body["id"].as_str().unwrap().to_string()),
            503 => {
                assert!(retry_after, "a 503 without Retry-After: {body}");
                submissions.refused += 1;
            }
            _ => panic!("a submission got {status}: {body}"),
        }
    }
}

/// A burst may take this long: each refusal is answered before any work,
/// and each acceptance after a validation of milliseconds.
const BURST_DEADLINE: Duration = Duration::from_secs(90);

/// [`burst`] within [`BURST_DEADLINE`], then the queue's length checked at
/// once: with its limit gone the jobs it let in would take the rest of the
/// test to train (a break seen as a timeout after many minutes).
async fn bounded_burst(
    client: &reqwest::Client,
    base: &str,
    count: usize,
    round: usize,
    into: &Mutex<Submissions>,
) {
    tokio::time::timeout(BURST_DEADLINE, burst(base, count, round, into))
        .await
        .unwrap_or_else(|_| panic!("{count} submissions did not end within {BURST_DEADLINE:?}"));
    let queued = metric(client, base, r#"cbc_jobs{status="queued"}"#).await;
    let limit: f64 = QUEUE_LIMIT.parse().unwrap();
    assert!(
        queued <= limit,
        "after a burst of {count}, {queued} jobs wait: the queue limit is {limit}"
    );
}

/// One event stream after another on accepted jobs until `stop`; counts
/// the streams of jobs that ended and saw their `end` event.
async fn streams(
    base: String,
    submissions: Arc<Mutex<Submissions>>,
    stop: Arc<AtomicBool>,
    ended: Arc<AtomicUsize>,
    start: usize,
) {
    let client = reqwest::Client::new();
    let mut next = start;
    while !stop.load(Ordering::Relaxed) {
        let id = {
            let submissions = submissions.lock().await;
            if submissions.accepted.is_empty() {
                None
            } else {
                Some(submissions.accepted[next % submissions.accepted.len()].clone())
            }
        };
        next += 1;
        let Some(id) = id else {
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        let response = client
            .get(format!("{base}/v1/jobs/{id}/events"))
            .send()
            .await
            .expect("an event stream opens");
        assert_eq!(response.status(), 200);
        let mut body = response.bytes_stream();
        let mut text = String::new();
        loop {
            let chunk = tokio::select! {
                chunk = body.next() => chunk,
                _ = tokio::time::sleep(Duration::from_millis(500)) => {
                    if stop.load(Ordering::Relaxed) { break } else { continue }
                }
            };
            match chunk {
                Some(Ok(bytes)) => {
                    text.push_str(&String::from_utf8_lossy(&bytes));
                    if text.contains("event: end") {
                        ended.fetch_add(1, Ordering::Relaxed);
                        break;
                    }
                    // Only the tail can hold a marker that is not complete yet.
                    if text.len() > 4096 {
                        text.drain(..text.len() - 64);
                    }
                }
                Some(Err(e)) => panic!("an event stream broke: {e}"),
                None => panic!("an event stream ended without its end event"),
            }
        }
        // An ended job's stream ends at once: do not spin on it.
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// `/control` through the deployment, one query after another, until
/// `stop`; the latencies in microseconds.
async fn control_load(base: String, stop: Arc<AtomicBool>) -> Vec<(Instant, u32)> {
    let client = client_with_timeout(Duration::from_secs(REQUEST_TIMEOUT_S + 10));
    let url = format!("{base}/v1/deployments/arm/control");
    let body = json!({ "x": [0.05, -0.01] });
    let mut latencies = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let started = Instant::now();
        let response = client
            .post(&url)
            .json(&body)
            .send()
            .await
            .expect("/control hung");
        assert_eq!(response.status(), 200);
        response.bytes().await.unwrap();
        latencies.push((started, started.elapsed().as_micros() as u32));
    }
    latencies
}

fn percentile(sorted: &[u32], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let index = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[index] as f64 / 1000.0
}

fn print_latencies(latencies: &[(Instant, u32)], since: Instant, window: Duration) {
    let mut all: Vec<u32> = latencies.iter().map(|l| l.1).collect();
    all.sort_unstable();
    eprintln!(
        "/control: {} queries, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms (target p99 <= 5 ms while a job trains, on an idle machine)",
        all.len(),
        percentile(&all, 0.5),
        percentile(&all, 0.99),
        percentile(&all, 1.0)
    );
    let mut start = since;
    let end = latencies.last().map_or(since, |l| l.0);
    while start < end {
        let mut slice: Vec<u32> = latencies
            .iter()
            .filter(|l| l.0 >= start && l.0 < start + window)
            .map(|l| l.1)
            .collect();
        slice.sort_unstable();
        eprintln!(
            "  {:>4.0} s: {:>6} queries, p50 {:.2} ms, p99 {:.2} ms",
            (start - since).as_secs_f64(),
            slice.len(),
            percentile(&slice, 0.5),
            percentile(&slice, 0.99)
        );
        start += window;
    }
}

#[tokio::test]
async fn load_that_does_not_stop_leaks_nothing_and_every_accepted_job_ends() {
    let dir = tempfile::tempdir().unwrap();
    let timeout = REQUEST_TIMEOUT_S.to_string();
    let envs = [
        ("CBC_TRANSFER_MAX_QUEUED_JOBS", QUEUE_LIMIT),
        ("CBC_TRANSFER_REQUEST_TIMEOUT_S", timeout.as_str()),
    ];
    let db = dir.path().join("cbc.db");
    let server = start_logged(&db, free_port(), &envs, &dir.path().join("server.log"));
    let base = server.base.clone();
    let pid = server.child.id();
    let client = client_with_timeout(Duration::from_secs(REQUEST_TIMEOUT_S + 10));

    let first = super::submit(&client, &base, &motor_job("deployed", json!({}))).await;
    let job = wait_terminal(&client, &base, &first).await;
    deploy(
        &client,
        &base,
        "arm",
        job["controller_id"].as_str().unwrap(),
    )
    .await;
    let (idle_rss, idle_fds) = footprint(pid);

    let submissions = Arc::new(Mutex::new(Submissions::default()));
    let started = Instant::now();
    bounded_burst(&client, &base, BURST, 0, &submissions).await;
    let after_burst = submissions.lock().await.accepted.len();
    eprintln!(
        "{BURST} at once: {after_burst} accepted, {} refused with 503 in {:.1} s",
        submissions.lock().await.refused,
        started.elapsed().as_secs_f64()
    );
    assert!(
        (1..BURST / 10).contains(&after_burst),
        "the queue limit held: {after_burst} accepted"
    );

    let stop = Arc::new(AtomicBool::new(false));
    let ended = Arc::new(AtomicUsize::new(0));
    let mut tasks = tokio::task::JoinSet::new();
    for i in 0..STREAMS {
        let (b, s, st, e) = (
            base.clone(),
            submissions.clone(),
            stop.clone(),
            ended.clone(),
        );
        tasks.spawn(async move {
            streams(b, s, st, e, i).await;
            Vec::new()
        });
    }
    for _ in 0..CONTROL_CONNECTIONS {
        tasks.spawn(control_load(base.clone(), stop.clone()));
    }
    let soak = soak();
    let mut samples = Vec::new();
    let mut round = 1;
    let mut top_up = tokio::time::interval(Duration::from_secs(2));
    let mut sample = tokio::time::interval(Duration::from_secs(1));
    while started.elapsed() < soak {
        tokio::select! {
            _ = top_up.tick() => {
                bounded_burst(&client, &base, TOP_UP, round, &submissions).await;
                round += 1;
            }
            _ = sample.tick() => samples.push((started.elapsed(), footprint(pid))),
        }
    }
    stop.store(true, Ordering::Relaxed);
    let mut latencies = Vec::new();
    while let Some(result) = tasks.join_next().await {
        latencies.extend(result.expect("a load task panicked"));
    }
    latencies.sort_by_key(|l| l.0);

    let accepted = submissions.lock().await.accepted.clone();
    for id in &accepted {
        wait_verdict(&client, &base, id).await;
    }
    let refused = submissions.lock().await.refused;
    eprintln!(
        "{} s: {} jobs accepted and ended, {refused} refused; {} event streams saw their job end",
        soak.as_secs(),
        accepted.len(),
        ended.load(Ordering::Relaxed)
    );
    print_latencies(&latencies, started, Duration::from_secs(10));
    assert!(ended.load(Ordering::Relaxed) > 0, "no stream saw a job end");

    // Memory flat after the warm-up (the first quarter): no leak.
    let warm = soak / 4;
    let (warm_samples, late): (Vec<_>, Vec<_>) = samples.iter().partition(|s| s.0 < warm);
    let peak = |s: &[&(Duration, (u64, usize))]| {
        (
            s.iter().map(|x| x.1.0).max().unwrap_or(0),
            s.iter().map(|x| x.1.1).max().unwrap_or(0),
        )
    };
    let (warm_rss, warm_fds) = peak(&warm_samples);
    let (late_rss, late_fds) = peak(&late);
    eprintln!(
        "server: idle {} MiB, {idle_fds} files; warm-up peak {} MiB, {warm_fds} files; \
         after warm-up peak {} MiB, {late_fds} files",
        idle_rss / 1024,
        warm_rss / 1024,
        late_rss / 1024
    );
    assert!(
        late_rss <= warm_rss + 64 * 1024,
        "memory grew after the warm-up"
    );
    // Open files at a peak count the sockets in flight, which depends on
    // scheduling, not on a leak: files are judged once the load has stopped.
    drop(client);
    let settled = eventually("the connections close", Duration::from_secs(30), || async {
        let fds = footprint(pid).1;
        (fds <= idle_fds + 8).then_some(fds)
    })
    .await;
    eprintln!("server: {settled} files once the load stopped ({idle_fds} idle before)");
    let log = server.log_text();
    assert!(!log.contains("panicked"), "{log}");
}
