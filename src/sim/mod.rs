//! The simulator protocol of docs/design.md §6 over HTTP, shared by the CLI
//! and the service: [`HttpSimulator`] is the engine's
//! [`Simulator`](crate::engine::Simulator) for a job's
//! `target.dynamics.simulator`, and [`serve`] answers the protocol for a
//! system written as expressions (the reference simulator).
//!
//! A call `POST url {"x": [[…]], "u": [[…]]}` must answer `200
//! {"next": [[…]]}` with one finite row of `n` numbers per state, in order.
//! Anything else — another status, a body that is not that shape, a
//! non-finite number, a timeout, a refused connection — is a failed attempt,
//! retried with doubling backoff up to [`ATTEMPTS`] times; then the whole
//! step fails, naming the call and what came back.

pub mod serve;

use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use futures::stream::{self, StreamExt, TryStreamExt};

use crate::engine::SimulatorSpec;
use crate::engine::{Simulator, SimulatorError, SimulatorStats};

/// Attempts per call, the first included.
pub const ATTEMPTS: u32 = 5;
/// The wait before the first retry; it doubles up to [`MAX_BACKOFF`].
const FIRST_BACKOFF: Duration = Duration::from_millis(50);
const MAX_BACKOFF: Duration = Duration::from_secs(2);
/// Characters of an unexpected answer quoted in an error.
const QUOTED: usize = 200;

#[derive(serde::Serialize)]
struct StepRequest<'a> {
    x: Vec<&'a [f64]>,
    u: Vec<&'a [f64]>,
}

#[derive(serde::Deserialize)]
struct StepAnswer {
    next: Vec<Vec<Option<f64>>>,
}

/// A job's simulator over HTTP: batches of at most `max_batch` states, at
/// most `concurrency` calls in flight — in all, however many engine threads
/// step at once — each with its own timeout. Owns a small tokio runtime, so
/// [`Simulator::step`] may be called from the engine's rayon threads (never
/// from inside another runtime).
pub struct HttpSimulator {
    spec: SimulatorSpec,
    n: usize,
    m: usize,
    client: reqwest::Client,
    runtime: tokio::runtime::Runtime,
    stats: Mutex<SimulatorStats>,
    /// One permit per call in flight, shared by every `step`.
    in_flight: tokio::sync::Semaphore,
    /// Calls made so far, to number them in errors.
    calls: AtomicU64,
}

impl HttpSimulator {
    /// For states of dimension `n` and inputs of dimension `m`.
    pub fn new(spec: &SimulatorSpec, n: usize, m: usize) -> std::io::Result<HttpSimulator> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("simulator-client")
            .enable_all()
            .build()?;
        let client = reqwest::Client::builder()
            .timeout(Duration::from_secs_f64(spec.timeout_s))
            .build()
            .map_err(std::io::Error::other)?;
        Ok(HttpSimulator {
            spec: spec.clone(),
            n,
            m,
            client,
            runtime,
            stats: Mutex::new(SimulatorStats::default()),
            in_flight: tokio::sync::Semaphore::new(spec.concurrency.max(1)),
            calls: AtomicU64::new(0),
        })
    }

    fn record(&self, f: impl FnOnce(&mut SimulatorStats)) {
        f(&mut self.stats.lock().unwrap_or_else(|e| e.into_inner()));
    }

    /// One attempt: the answer's rows, or what came back instead.
    async fn attempt(&self, x: &[f64], u: &[f64], rows: usize) -> Result<Vec<f64>, String> {
        let body = StepRequest {
            x: x.chunks_exact(self.n).collect(),
            u: u.chunks_exact(self.m.max(1)).take(rows).collect(),
        };
        let answer = self
            .client
            .post(&self.spec.url)
            .json(&body)
            .send()
            .await
            .map_err(|e| describe_transport(&e))?;
        let status = answer.status();
        let text = answer
            .text()
            .await
            .map_err(|e| format!("reading the answer: {}", describe_transport(&e)))?;
        if status != reqwest::StatusCode::OK {
            return Err(format!("status {status}: {}", quote(&text)));
        }
        let next = parse_rows(&text)?;
        let states = Rows {
            x,
            u,
            n: self.n,
            m: self.m,
        };
        check_rows(&next, rows, &states)?;
        Ok(next
            .into_iter()
            .flatten()
            .map(|v| v.unwrap_or(f64::NAN))
            .collect())
    }

    /// One call with its retries.
    async fn call(
        &self,
        call: u64,
        x: &[f64],
        u: &[f64],
        rows: usize,
    ) -> Result<Vec<f64>, SimulatorError> {
        let mut backoff = FIRST_BACKOFF;
        let mut last = String::new();
        for attempt in 1..=ATTEMPTS {
            // Held for the attempt only, not through the backoff after it.
            let permit = self.in_flight.acquire().await.expect("never closed");
            let started = Instant::now();
            let result = self.attempt(x, u, rows).await;
            drop(permit);
            let waited = started.elapsed().as_secs_f64();
            match result {
                Ok(next) => {
                    self.record(|s| {
                        s.calls += 1;
                        s.states += rows as u64;
                        s.wait_s += waited;
                    });
                    return Ok(next);
                }
                Err(what) => {
                    last = what;
                    self.record(|s| s.wait_s += waited);
                    if attempt < ATTEMPTS {
                        self.record(|s| s.retries += 1);
                        tokio::time::sleep(backoff).await;
                        backoff = (backoff * 2).min(MAX_BACKOFF);
                    }
                }
            }
        }
        Err(SimulatorError::Failed {
            call,
            rows,
            url: self.spec.url.clone(),
            attempts: ATTEMPTS,
            last,
        })
    }
}

/// The states and inputs of one call, to name the state a bad row answers.
struct Rows<'a> {
    x: &'a [f64],
    u: &'a [f64],
    n: usize,
    m: usize,
}

/// The rows of `next`. A simulator written in Python answers a non-finite
/// number as the bare token `NaN` or `Infinity`, which is not JSON: such an
/// answer is read again with those tokens as `null`, so that the error can
/// name the state whose answer was not a number.
fn parse_rows(text: &str) -> Result<Vec<Vec<Option<f64>>>, String> {
    let strict = |t: &str| serde_json::from_str::<StepAnswer>(t);
    match strict(text) {
        Ok(answer) => Ok(answer.next),
        Err(e) => {
            let lenient = text
                .replace("-Infinity", "null")
                .replace("Infinity", "null")
                .replace("NaN", "null");
            strict(&lenient)
                .map(|answer| answer.next)
                .map_err(|_| format!("not {{\"next\": [[…]]}} ({e}): {}", quote(text)))
        }
    }
}

/// Every row present, `n` long and finite; a row that is not names its
/// state and input.
fn check_rows(next: &[Vec<Option<f64>>], rows: usize, states: &Rows) -> Result<(), String> {
    let n = states.n;
    if next.len() != rows {
        return Err(format!(
            "{} rows in `next`, {rows} states were sent",
            next.len()
        ));
    }
    for (i, row) in next.iter().enumerate() {
        if row.len() != n {
            return Err(format!(
                "row {i} of `next` has {} numbers, the state has {n}",
                row.len()
            ));
        }
        if let Some(j) = row.iter().position(|v| !v.is_some_and(f64::is_finite)) {
            let x = &states.x[i * n..(i + 1) * n];
            let u = &states.u[i * states.m..(i + 1) * states.m];
            return Err(format!(
                "row {i} of `next` has a non-finite number at {j}: the answer for the state x = {x:?} under the input u = {u:?}"
            ));
        }
    }
    Ok(())
}

fn describe_transport(e: &reqwest::Error) -> String {
    if e.is_timeout() {
        "no answer within timeout_s".into()
    } else if e.is_connect() {
        format!("could not connect: {e}")
    } else {
        e.to_string()
    }
}

fn quote(text: &str) -> String {
    let mut q: String = text.chars().take(QUOTED).collect();
    if text.chars().count() > QUOTED {
        q.push('…');
    }
    format!("{q:?}")
}

impl Simulator for HttpSimulator {
    fn step(&self, x: &[f64], u: &[f64], rows: usize) -> Result<Vec<f64>, SimulatorError> {
        let (n, m, batch) = (self.n, self.m, self.spec.max_batch);
        let chunks = (0..rows.div_ceil(batch)).map(|k| {
            let (lo, hi) = (k * batch, ((k + 1) * batch).min(rows));
            let call = self.calls.fetch_add(1, Ordering::Relaxed) + 1;
            self.call(call, &x[lo * n..hi * n], &u[lo * m..hi * m], hi - lo)
        });
        let answers: Vec<Vec<f64>> = self.runtime.block_on(
            stream::iter(chunks)
                .buffered(self.spec.concurrency)
                .try_collect(),
        )?;
        Ok(answers.concat())
    }

    fn stats(&self) -> SimulatorStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }
}
