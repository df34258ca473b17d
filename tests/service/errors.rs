//! Every error is problem+json: the handlers' (404, 405, 409, 413, 415,
//! 422 located, 400), and the ones hyper and axum used to answer before any
//! handler ran, sent as raw bytes over a socket.

use std::time::Duration;

use crate::support::*;
use reqwest::Method;
use serde_json::{Value, json};

#[tokio::test]
async fn http_errors_are_problems() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| s.max_body_bytes = 64 * 1024).await;
    let (job_id, controller_id) = app.certified_controller("motor").await;

    for missing in [
        "/v1/jobs/nope",
        "/v1/controllers/nope",
        "/v1/controllers/nope/certificate",
        "/v1/deployments/nope",
    ] {
        assert_problem(app.get(missing).await, 404).await;
    }
    let state = json!({"x": [0, 0]});
    assert_problem(app.control_deployment("nope", &state).await, 404).await;
    assert_problem(app.control("nope", &state).await, 404).await;
    assert_problem(app.get("/v2/anything").await, 404).await;

    assert_problem(app.delete("/v1/jobs").await, 405).await;
    assert_problem(send(app.request(Method::PUT, "/healthz")).await, 405).await;

    assert_problem(app.cancel(&job_id).await, 409).await;

    let huge = json!({"xs": vec![vec![0.0; 2]; 20_000]});
    assert_problem(app.control(&controller_id, &huge).await, 413).await;

    let control = format!("/v1/controllers/{controller_id}/control");
    let raw = |content_type: Option<&str>, body: &'static str| {
        let request = app.request(Method::POST, &control).body(body);
        send(match content_type {
            Some(kind) => request.header("content-type", kind),
            None => request,
        })
    };
    assert_problem(raw(Some("text/plain"), r#"{"x": [0, 0]}"#).await, 415).await;
    assert_problem(raw(None, r#"{"x": [0, 0]}"#).await, 415).await;

    for body in [r#"{"x": [0, "#, r#"{"x": [0, 0]} trailing"#] {
        let problem = assert_problem(raw(Some("application/json"), body).await, 422).await;
        assert!(
            problem["detail"]
                .as_str()
                .unwrap()
                .contains("malformed JSON"),
            "{problem}"
        );
    }

    // Type errors are located.
    let problem = assert_problem(
        app.control(&controller_id, &json!({"x": [0, "a"]})).await,
        422,
    )
    .await;
    assert_eq!(problem["problems"][0]["path"], "/x/1");
    // Neither or both of x and xs; unknown fields.
    for body in [
        json!({}),
        json!({"x": [0, 0], "xs": [[0, 0]]}),
        json!({"y": [0, 0]}),
    ] {
        assert_problem(app.control(&controller_id, &body).await, 422).await;
    }
    // Wrong dimension, outside X (X = [-0.7, 0.7] × [-0.1, 0.1]).
    let problem =
        assert_problem(app.control(&controller_id, &json!({"x": [0.0]})).await, 422).await;
    assert_eq!(problem["problems"][0]["path"], "/x");
    let outside = json!({"xs": [[0.0, 0.0], [0.8, 0.0], [0.0, -0.2]]});
    let problem = assert_problem(app.control(&controller_id, &outside).await, 422).await;
    let paths: Vec<&str> = problem["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["path"].as_str().unwrap())
        .collect();
    assert_eq!(paths, ["/xs/1", "/xs/2"]);

    // Deployments: unknown controller (404, as the spec says), bad name.
    assert_problem(app.deploy("d", "nope").await, 404).await;
    assert_problem(app.deploy("bad%20name", &controller_id).await, 422).await;
    // Bad paging parameters.
    for bad in ["limit=0", "cursor=abc", "status=done"] {
        assert_problem(app.get(&format!("/v1/jobs?{bad}")).await, 400).await;
    }
    app.stop().await;
}

/// Send raw bytes and read the answer until the server closes. The write runs
/// beside the read: the server may answer, and stop reading, before a huge
/// request is all sent. Returns the status, the lower-cased head and the body.
async fn raw_exchange(app: &TestApp, request: Vec<u8>) -> (u16, String, Vec<u8>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let stream = tokio::net::TcpStream::connect(app.addr).await.unwrap();
    let (mut read, mut write) = stream.into_split();
    let writer = tokio::spawn(async move {
        let _ = write.write_all(&request).await;
        write
    });
    let mut answer = Vec::new();
    let mut chunk = vec![0u8; 64 * 1024];
    loop {
        match tokio::time::timeout(Duration::from_secs(30), read.read(&mut chunk)).await {
            Ok(Ok(0)) | Ok(Err(_)) => break,
            Ok(Ok(n)) => answer.extend_from_slice(&chunk[..n]),
            Err(_) => panic!("no end of the answer: {}", String::from_utf8_lossy(&answer)),
        }
    }
    drop(writer.await);
    let end = answer
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or_else(|| panic!("no HTTP answer: {:?}", String::from_utf8_lossy(&answer)));
    let head = String::from_utf8_lossy(&answer[..end]).to_ascii_lowercase();
    let status = head[9..12].parse().unwrap();
    (status, head, answer[end + 4..].to_vec())
}

/// problem+json with this status and a detail that says more than the
/// status line; returns the detail.
fn raw_problem(answer: &(u16, String, Vec<u8>), status: u16) -> String {
    let (got, head, body) = answer;
    assert_eq!(*got, status, "{head}");
    assert!(
        head.contains("\r\ncontent-type: application/problem+json"),
        "{head}"
    );
    let body: Value = serde_json::from_slice(body).expect("a JSON body");
    assert_schema(&body, "Problem");
    assert_eq!(body["status"], status);
    let detail = body["detail"].as_str().unwrap().to_string();
    assert_ne!(detail, body["title"].as_str().unwrap(), "{body}");
    detail
}

/// These used to be answered by hyper or axum with an empty body, or with
/// a detail that was only the status line.
#[tokio::test]
async fn errors_before_any_handler_are_problems_too() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |_| {}).await;

    let mut huge = b"GET /healthz HTTP/1.1\r\nhost: x\r\nx-big: ".to_vec();
    huge.extend(std::iter::repeat_n(b'a', 1 << 20));
    huge.extend_from_slice(b"\r\n\r\n");
    let detail = raw_problem(&raw_exchange(&app, huge).await, 431);
    assert!(detail.contains("too large"), "{detail}");

    let mut many = b"GET /healthz HTTP/1.1\r\nhost: x\r\n".to_vec();
    for i in 0..150 {
        many.extend_from_slice(format!("x-h{i}: v\r\n").as_bytes());
    }
    many.extend_from_slice(b"\r\n");
    raw_problem(&raw_exchange(&app, many).await, 431);

    for length in ["-1", "1, 2", "lots"] {
        let request = format!(
            "POST /v1/jobs HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n\
             content-length: {length}\r\n\r\n{{}}"
        );
        let detail = raw_problem(&raw_exchange(&app, request.into_bytes()).await, 400);
        assert!(detail.contains("content-length"), "{detail}");
    }
    let detail = raw_problem(
        &raw_exchange(&app, b"GET /healthz HTTP/9.9\r\nhost: x\r\n\r\n".to_vec()).await,
        400,
    );
    assert!(detail.contains("HTTP/1.1"), "{detail}");

    let request = b"GET /v1/jobs/%ff%fe HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n";
    let detail = raw_problem(&raw_exchange(&app, request.to_vec()).await, 400);
    assert!(detail.contains("UTF-8"), "{detail}");

    // The server still answers normally afterwards.
    assert_eq!(app.get("/healthz").await.status(), 200);
    app.stop().await;
}
