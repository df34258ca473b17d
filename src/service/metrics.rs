//! Prometheus metrics. Each application owns its recorder (no global one),
//! so several applications in one test process do not share counters.
//! Hot-path handles are registered once and kept.

use metrics::{Counter, Gauge, Histogram};
use metrics_exporter_prometheus::{
    Matcher, PrometheusBuilder, PrometheusHandle, PrometheusRecorder,
};

use crate::service::db::JobStatus;

pub const CONTROL_LATENCY: &str = "cbc_control_request_duration_seconds";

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
            }
        });
        Metrics {
            recorder,
            handle,
            handles,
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
