//! The reference simulator: a system written as expressions (a job's source
//! or target) answering the protocol of docs/design.md §6, for tests and as
//! an example of what a simulator must do. Two switches make it misbehave
//! on purpose, so that clients' retries and failure handling can be tested
//! against a real process: answer 503 to every k-th call, or exit after a
//! number of calls.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

use crate::engine::Dynamics;

/// How the reference simulator behaves.
#[derive(Debug, Clone, Default)]
pub struct Behaviour {
    /// Answer 503 to every k-th call (1-based), without simulating.
    pub fail_every: Option<u64>,
    /// Exit the process after answering this many calls.
    pub stop_after: Option<u64>,
}

struct Served {
    dynamics: Dynamics,
    behaviour: Behaviour,
    calls: AtomicU64,
}

#[derive(serde::Deserialize)]
struct StepRequest {
    x: Vec<Vec<f64>>,
    u: Vec<Vec<f64>>,
}

fn refuse(status: StatusCode, message: String) -> Response {
    (status, Json(serde_json::json!({ "error": message }))).into_response()
}

async fn step(State(served): State<Arc<Served>>, body: Json<StepRequest>) -> Response {
    let call = served.calls.fetch_add(1, Ordering::SeqCst) + 1;
    let b = &served.behaviour;
    if b.stop_after.is_some_and(|limit| call > limit) {
        // Die as a crashed simulator would: no answer, then no listener.
        std::process::exit(0);
    }
    if b.fail_every.is_some_and(|k| call % k == 0) {
        return refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("call {call}: busy (on purpose)"),
        );
    }
    let (n, m) = (served.dynamics.n(), served.dynamics.m());
    let Json(request) = body;
    if request.x.len() != request.u.len() {
        return refuse(
            StatusCode::UNPROCESSABLE_ENTITY,
            format!("{} states but {} inputs", request.x.len(), request.u.len()),
        );
    }
    let mut next = Vec::with_capacity(request.x.len());
    let mut xu = vec![0.0; n + m];
    for (i, (x, u)) in request.x.iter().zip(&request.u).enumerate() {
        if x.len() != n || u.len() != m {
            return refuse(
                StatusCode::UNPROCESSABLE_ENTITY,
                format!("row {i}: a state has {n} numbers and an input {m}"),
            );
        }
        xu[..n].copy_from_slice(x);
        xu[n..].copy_from_slice(u);
        let mut out = vec![0.0; n];
        served.dynamics.eval(&xu, &mut out);
        next.push(out);
    }
    Json(serde_json::json!({ "next": next })).into_response()
}

/// Serve `dynamics` at `POST /step` on `bind` until the process ends;
/// `on_listening` gets the bound address (the port may have been 0).
pub async fn run(
    dynamics: Dynamics,
    behaviour: Behaviour,
    bind: SocketAddr,
    on_listening: impl FnOnce(SocketAddr),
) -> std::io::Result<()> {
    let served = Arc::new(Served {
        dynamics,
        behaviour,
        calls: AtomicU64::new(0),
    });
    let app = axum::Router::new()
        .route("/step", axum::routing::post(step))
        .layer(axum::extract::DefaultBodyLimit::max(256 << 20))
        .with_state(served);
    let listener = tokio::net::TcpListener::bind(bind).await?;
    on_listening(listener.local_addr()?);
    axum::serve(listener, app).await
}
