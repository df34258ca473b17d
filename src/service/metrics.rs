//! Prometheus metrics. Each application owns its recorder (no global one),
//! so several applications in one test process do not share counters.
//! Hot-path handles are registered once and kept.

use std::collections::HashMap;
use std::sync::{PoisonError, RwLock};
use std::time::Duration;

use metrics::{Counter, Gauge, Histogram};
use metrics_exporter_prometheus::{
    Matcher, PrometheusBuilder, PrometheusHandle, PrometheusRecorder,
};

use crate::engine::model::simulator::SimulatorStats;
use crate::service::store::JobStatus;

pub const CONTROL_LATENCY: &str = "cbc_control_request_duration_seconds";
const HTTP_REQUESTS: &str = "cbc_http_requests_total";
const HTTP_LATENCY: &str = "cbc_http_request_duration_seconds";
const JOB_RUN: &str = "cbc_job_run_duration_seconds";
const QUEUE_WAIT: &str = "cbc_job_queue_wait_seconds";

/// Sub-millisecond to the request timeout.
const HTTP_BUCKETS: &[f64] = &[
    0.000_1, 0.000_25, 0.000_5, 0.001, 0.002_5, 0.005, 0.01, 0.025, 0.1, 0.5, 2.5, 10.0,
];
/// Jobs run and wait from seconds to hours.
const JOB_BUCKETS: &[f64] = &[
    0.1,
    1.0,
    5.0,
    15.0,
    60.0,
    300.0,
    900.0,
    3600.0,
    4.0 * 3600.0,
    24.0 * 3600.0,
];

/// The labels of one HTTP series: the route template (never the raw path,
/// so ids do not make new series), the method and the status.
type RouteKey = (&'static str, &'static str, u16);

/// A request's counter and latency histogram, registered on first use.
#[derive(Clone)]
struct RouteHandles {
    requests: Counter,
    latency: Histogram,
}

/// Outcome classes of a control query, each with its own counter.
#[derive(Debug, Clone, Copy)]
pub enum ControlOutcome {
    Ok,
    NotFound,
    Rejected,
    Error,
}

pub struct Metrics {
    recorder: PrometheusRecorder,
    handle: PrometheusHandle,
    handles: Handles,
    /// Looked up on every request, so a read lock, not a registration.
    routes: RwLock<HashMap<RouteKey, RouteHandles>>,
}

/// Metric handles registered once against the application's recorder.
struct Handles {
    control_ok: Counter,
    control_not_found: Counter,
    control_rejected: Counter,
    control_error: Counter,
    control_latency: Histogram,
    training_iterations: Counter,
    cells_relevant: Counter,
    cells_evaluated: Counter,
    jobs_submitted: Counter,
    workers_alive: Gauge,
    queue_wait: Histogram,
    simulator_calls: Counter,
    simulator_retries: Counter,
    simulator_states: Counter,
    simulator_wait: Counter,
}

impl Metrics {
    pub fn new() -> Metrics {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(
                Matcher::Full(CONTROL_LATENCY.to_string()),
                &[
                    0.000_05, 0.000_1, 0.000_25, 0.000_5, 0.001, 0.002, 0.005, 0.01, 0.05, 0.25,
                ],
            )
            .expect("the bucket list is not empty")
            .set_buckets_for_metric(Matcher::Full(HTTP_LATENCY.to_string()), HTTP_BUCKETS)
            .expect("the bucket list is not empty")
            .set_buckets_for_metric(Matcher::Full(JOB_RUN.to_string()), JOB_BUCKETS)
            .expect("the bucket list is not empty")
            .set_buckets_for_metric(Matcher::Full(QUEUE_WAIT.to_string()), JOB_BUCKETS)
            .expect("the bucket list is not empty")
            .build_recorder();
        let handle = recorder.handle();
        let handles = metrics::with_local_recorder(&recorder, || {
            metrics::describe_counter!(
                "cbc_control_requests_total",
                "Control queries by outcome (ok, not_found, rejected = 422, error)"
            );
            metrics::describe_histogram!(
                CONTROL_LATENCY,
                metrics::Unit::Seconds,
                "Time to answer a control query, in the handler"
            );
            metrics::describe_counter!(
                "cbc_training_iterations_total",
                "Training iterations run by all jobs"
            );
            metrics::describe_counter!(
                "cbc_certification_cells_total",
                "Cells of finished certificates: relevant cells and boxes evaluated"
            );
            metrics::describe_counter!("cbc_jobs_submitted_total", "Jobs accepted");
            metrics::describe_counter!("cbc_jobs_finished_total", "Jobs ended, by status");
            metrics::describe_gauge!("cbc_jobs", "Jobs by status");
            metrics::describe_gauge!("cbc_queue_depth", "Jobs waiting for a worker");
            metrics::describe_gauge!("cbc_workers_alive", "Worker tasks running");
            describe_operator_signals();
            metrics::gauge!("cbc_build_info", "version" => env!("CARGO_PKG_VERSION")).set(1.0);
            Handles {
                control_ok: metrics::counter!("cbc_control_requests_total", "status" => "ok"),
                control_not_found: metrics::counter!("cbc_control_requests_total", "status" => "not_found"),
                control_rejected: metrics::counter!("cbc_control_requests_total", "status" => "rejected"),
                control_error: metrics::counter!("cbc_control_requests_total", "status" => "error"),
                control_latency: metrics::histogram!(CONTROL_LATENCY),
                training_iterations: metrics::counter!("cbc_training_iterations_total"),
                cells_relevant: metrics::counter!("cbc_certification_cells_total", "kind" => "relevant"),
                cells_evaluated: metrics::counter!("cbc_certification_cells_total", "kind" => "evaluated"),
                jobs_submitted: metrics::counter!("cbc_jobs_submitted_total"),
                workers_alive: metrics::gauge!("cbc_workers_alive"),
                queue_wait: metrics::histogram!(QUEUE_WAIT),
                simulator_calls: metrics::counter!("cbc_simulator_calls_total"),
                simulator_retries: metrics::counter!("cbc_simulator_retries_total"),
                simulator_states: metrics::counter!("cbc_simulator_states_total"),
                simulator_wait: metrics::counter!("cbc_simulator_wait_milliseconds_total"),
            }
        });
        Metrics {
            recorder,
            handle,
            handles,
            routes: RwLock::default(),
        }
    }

    pub fn control(&self, outcome: ControlOutcome, seconds: f64) {
        match outcome {
            ControlOutcome::Ok => self.handles.control_ok.increment(1),
            ControlOutcome::NotFound => self.handles.control_not_found.increment(1),
            ControlOutcome::Rejected => self.handles.control_rejected.increment(1),
            ControlOutcome::Error => self.handles.control_error.increment(1),
        }
        self.handles.control_latency.record(seconds);
    }

    /// One answered request under its route template (`route`), e.g.
    /// `/v1/jobs/{id}`.
    pub fn http_request(&self, method: &str, route: &'static str, status: u16, latency: Duration) {
        let key = (route, method_label(method), status);
        let known = self
            .routes
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .get(&key)
            .cloned();
        let handles = known.unwrap_or_else(|| self.register_route(key));
        handles.requests.increment(1);
        handles.latency.record(latency.as_secs_f64());
    }

    fn register_route(&self, key: RouteKey) -> RouteHandles {
        let (route, method, status) = key;
        let handles = metrics::with_local_recorder(&self.recorder, || {
            let labels = [
                ("route", route.to_string()),
                ("method", method.to_string()),
                ("status", status.to_string()),
            ];
            RouteHandles {
                requests: metrics::counter!(HTTP_REQUESTS, &labels),
                latency: metrics::histogram!(HTTP_LATENCY, &labels),
            }
        });
        self.routes
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .entry(key)
            .or_insert(handles)
            .clone()
    }

    /// A worker claimed a job `wait` after it was submitted.
    pub fn queue_wait(&self, wait: Duration) {
        self.handles.queue_wait.record(wait.as_secs_f64());
    }

    /// A run of a job ended (`outcome`: its status, or `handed_back` /
    /// `lost_lease` when another run continues it).
    pub fn job_run(&self, outcome: &'static str, duration: Duration) {
        metrics::with_local_recorder(&self.recorder, || {
            metrics::histogram!(JOB_RUN, "outcome" => outcome).record(duration.as_secs_f64())
        });
    }

    /// What a run's simulator client did, added when the run ends.
    pub fn simulator(&self, stats: &SimulatorStats) {
        self.handles.simulator_calls.increment(stats.calls);
        self.handles.simulator_retries.increment(stats.retries);
        self.handles.simulator_states.increment(stats.states);
        // Counters count integers: the wait is kept in milliseconds.
        self.handles
            .simulator_wait
            .increment((stats.wait_s * 1000.0).round() as u64);
    }

    pub fn training_iterations(&self, n: u64) {
        self.handles.training_iterations.increment(n);
    }

    pub fn certification_cells(&self, relevant: u64, evaluated: u64) {
        self.handles.cells_relevant.increment(relevant);
        self.handles.cells_evaluated.increment(evaluated);
    }

    pub fn job_submitted(&self) {
        self.handles.jobs_submitted.increment(1);
    }

    pub fn job_finished(&self, status: JobStatus) {
        metrics::with_local_recorder(&self.recorder, || {
            metrics::counter!("cbc_jobs_finished_total", "status" => status.as_str()).increment(1)
        });
    }

    pub fn workers_alive(&self, n: usize) {
        self.handles.workers_alive.set(n as f64);
    }

    /// Render, after setting the gauges that are read from the database.
    pub fn render(&self, jobs_by_status: &[(JobStatus, i64)]) -> String {
        metrics::with_local_recorder(&self.recorder, || {
            for (status, n) in jobs_by_status {
                metrics::gauge!("cbc_jobs", "status" => status.as_str()).set(*n as f64);
                if *status == JobStatus::Queued {
                    metrics::gauge!("cbc_queue_depth").set(*n as f64);
                }
            }
        });
        self.handle.run_upkeep();
        self.handle.render()
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

fn describe_operator_signals() {
    metrics::describe_counter!(
        HTTP_REQUESTS,
        "HTTP requests by route template, method and status (route \"unmatched\" for no route)"
    );
    metrics::describe_histogram!(
        HTTP_LATENCY,
        metrics::Unit::Seconds,
        "Time to answer an HTTP request, by route template, method and status"
    );
    metrics::describe_histogram!(
        JOB_RUN,
        metrics::Unit::Seconds,
        "Time from a worker's claim of a job to the end of that run, by outcome"
    );
    metrics::describe_histogram!(
        QUEUE_WAIT,
        metrics::Unit::Seconds,
        "Time from a job's submission to its first claim by a worker"
    );
    metrics::describe_counter!(
        "cbc_simulator_calls_total",
        "Simulator calls answered, over ended runs"
    );
    metrics::describe_counter!(
        "cbc_simulator_retries_total",
        "Failed simulator calls that were retried, over ended runs"
    );
    metrics::describe_counter!(
        "cbc_simulator_states_total",
        "States simulated, over ended runs"
    );
    metrics::describe_counter!(
        "cbc_simulator_wait_milliseconds_total",
        "Milliseconds spent waiting for simulator answers, over ended runs"
    );
}

/// Methods as labels: the ones the API uses, everything else as one.
fn method_label(method: &str) -> &'static str {
    ["GET", "POST", "PUT", "DELETE", "HEAD", "OPTIONS", "PATCH"]
        .into_iter()
        .find(|known| *known == method)
        .unwrap_or("other")
}
