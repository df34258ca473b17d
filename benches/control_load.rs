//! Load benchmark of `/control` (docs/design.md §4): requests/s, p50 and p99 over
//! keep-alive HTTP/1.1 connections on loopback, first idle, then while a
//! job trains, and `/healthz` on one connection while the pendulum and then
//! a 3×1024 network with a batch of 512 (near the default
//! limit of 5·10⁹ multiply-adds per step) train. `cargo bench --bench
//! control_load` prints the figures.
//!
//! The client is a minimal raw-TCP HTTP/1.1 client so that its own cost
//! stays small next to the server's (both share the machine's cores).

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cbc_transfer::service::{Application, Settings};
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Fewer connections show latency, more show throughput.
const CONNECTIONS: [usize; 2] = [4, 32];
const PHASE: Duration = Duration::from_secs(5);

fn example(name: &str) -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("examples/{name}.json"));
    serde_json::from_str(&std::fs::read_to_string(path).expect("example")).expect("example parses")
}

/// One request at a time per connection; returns each latency in µs.
async fn hammer(addr: SocketAddr, request: Arc<Vec<u8>>, stop: Arc<AtomicBool>) -> Vec<u32> {
    let mut stream = TcpStream::connect(addr).await.expect("connect");
    stream.set_nodelay(true).unwrap();
    let mut latencies = Vec::with_capacity(200_000);
    let mut buffer = vec![0u8; 16 * 1024];
    while !stop.load(Ordering::Relaxed) {
        let started = Instant::now();
        stream.write_all(&request).await.expect("write");
        let mut filled = 0;
        loop {
            let n = stream.read(&mut buffer[filled..]).await.expect("read");
            assert!(n > 0, "the server closed the connection");
            filled += n;
            if let Some(end) = complete_response(&buffer[..filled]) {
                assert!(
                    buffer.starts_with(b"HTTP/1.1 200"),
                    "{}",
                    String::from_utf8_lossy(&buffer[..end])
                );
                break;
            }
        }
        latencies.push(started.elapsed().as_micros() as u32);
    }
    latencies
}

/// Length of a complete response in `data`, if it is complete.
fn complete_response(data: &[u8]) -> Option<usize> {
    let head_end = data.windows(4).position(|w| w == b"\r\n\r\n")? + 4;
    let head = std::str::from_utf8(&data[..head_end]).ok()?;
    let length: usize = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-length:")
                .map(|v| v.trim().to_string())
        })?
        .parse()
        .ok()?;
    (data.len() >= head_end + length).then_some(head_end + length)
}

async fn phase(label: &str, addr: SocketAddr, path: &str, connections: usize) {
    let body = r#"{"x":[0.05,-0.01]}"#;
    let request = format!(
        "POST {path} HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    );
    measure(label, addr, request, connections).await;
}

/// `GET /healthz` on one connection: what a load balancer's probe sees.
async fn health_phase(label: &str, addr: SocketAddr) {
    let request = "GET /healthz HTTP/1.1\r\nHost: bench\r\n\r\n".to_string();
    measure(label, addr, request, 1).await;
}

async fn measure(label: &str, addr: SocketAddr, request: String, connections: usize) {
    let request = Arc::new(request.into_bytes());
    let stop = Arc::new(AtomicBool::new(false));
    let started = Instant::now();
    let clients: Vec<_> = (0..connections)
        .map(|_| tokio::spawn(hammer(addr, request.clone(), stop.clone())))
        .collect();
    tokio::time::sleep(PHASE).await;
    stop.store(true, Ordering::Relaxed);
    let mut all = Vec::new();
    for client in clients {
        all.extend(client.await.expect("client task"));
    }
    let seconds = started.elapsed().as_secs_f64();
    all.sort_unstable();
    let pct = |p: f64| all[((all.len() as f64 * p) as usize).min(all.len() - 1)] as f64 / 1000.0;
    println!(
        "{label:<22} {:>9.0} req/s   p50 {:.3} ms   p99 {:.3} ms   ({} requests, {connections} connections)",
        all.len() as f64 / seconds,
        pct(0.50),
        pct(0.99),
        all.len()
    );
}

async fn get_json(client: &reqwest::Client, url: String) -> Value {
    client.get(url).send().await.unwrap().json().await.unwrap()
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let server_runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let mut settings = Settings::new("127.0.0.1:0".parse().unwrap(), dir.path().join("bench.db"));
    settings.threads = 2;
    let app = server_runtime
        .block_on(Application::build(settings))
        .expect("app");
    let addr = app.local_addr();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = server_runtime.spawn(app.run_until_stopped(async move {
        let _ = stop_rx.await;
    }));

    let client_runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    client_runtime.block_on(async {
        let client = reqwest::Client::new();
        let base = format!("http://{addr}");
        // A certified controller from the real engine (the DC motor, a 2×64 network).
        let submit = |doc: Value| {
            let client = client.clone();
            let base = base.clone();
            async move {
                let r: Value = client
                    .post(format!("{base}/v1/jobs"))
                    .json(&doc)
                    .send()
                    .await
                    .unwrap()
                    .json()
                    .await
                    .unwrap();
                r["id"]
                    .as_str()
                    .unwrap_or_else(|| panic!("refused: {r}"))
                    .to_string()
            }
        };
        let id = submit(example("dc-motor")).await;
        let controller = loop {
            let job = get_json(&client, format!("{base}/v1/jobs/{id}")).await;
            match job["status"].as_str().unwrap() {
                "certified" => break job["controller_id"].as_str().unwrap().to_string(),
                "queued" | "running" => tokio::time::sleep(Duration::from_millis(200)).await,
                other => panic!("the dc-motor job ended {other}: {job}"),
            }
        };
        client
            .put(format!("{base}/v1/deployments/bench"))
            .json(&serde_json::json!({"controller_id": controller}))
            .send()
            .await
            .unwrap();
        println!(
            "/control load on {addr} ({} cores)",
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        );
        for connections in CONNECTIONS {
            phase(
                "idle, controller",
                addr,
                &format!("/v1/controllers/{controller}/control"),
                connections,
            )
            .await;
            phase(
                "idle, deployment",
                addr,
                "/v1/deployments/bench/control",
                connections,
            )
            .await;
        }

        // A long job: the pendulum's source check and training keep the pool busy.
        let mut pendulum = example("pendulum");
        pendulum["training"] = serde_json::json!({"max_iterations": 200000, "check_every": 100000});
        let busy = submit(pendulum).await;
        loop {
            let job = get_json(&client, format!("{base}/v1/jobs/{busy}")).await;
            if job["status"] == "running" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        for connections in CONNECTIONS {
            phase(
                "training, deployment",
                addr,
                "/v1/deployments/bench/control",
                connections,
            )
            .await;
        }
        health_phase("training, /healthz", addr).await;
        let job = get_json(&client, format!("{base}/v1/jobs/{busy}")).await;
        println!(
            "  (the job was {} in phase {} throughout)",
            job["status"], job["progress"]["phase"]
        );
        client
            .post(format!("{base}/v1/jobs/{busy}/cancel"))
            .send()
            .await
            .unwrap();

        // The heaviest network the default limits accept on the pendulum,
        // with a large batch: /healthz must stay fast while it trains.
        let mut heavy = example("pendulum");
        heavy["network"] = serde_json::json!({"hidden": [1024, 1024, 1024]});
        heavy["training"] =
            serde_json::json!({"max_iterations": 200000, "check_every": 100000, "batch_size": 512});
        let heavy = submit(heavy).await;
        loop {
            let job = get_json(&client, format!("{base}/v1/jobs/{heavy}")).await;
            if job["status"] == "running" && job["progress"]["phase"] == "training" {
                break;
            }
            assert!(job["status"] != "failed", "{job}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        health_phase("heavy job, /healthz", addr).await;
        phase(
            "heavy job, deployment",
            addr,
            "/v1/deployments/bench/control",
            4,
        )
        .await;
        client
            .post(format!("{base}/v1/jobs/{heavy}/cancel"))
            .send()
            .await
            .unwrap();
    });
    let _ = stop_tx.send(());
    server_runtime.block_on(server).unwrap().unwrap();
}
