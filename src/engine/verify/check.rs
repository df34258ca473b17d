//! What a job's checks found before any training: its dimensions and cells,
//! the constants with their provenance, the relevant cells, the source
//! certificate, the family's irreducible mismatch and the memory estimate.
//! `engine::check` assembles it; the service answers it as JSON and the CLI
//! prints it, so both show the same numbers.

use std::time::Duration;

use serde::Serialize;
use serde_json::Value;

use crate::engine::model::job::{Cost, Job, expression_scratch_bytes, pass_bytes};
use crate::engine::model::problem::Problem;
use crate::engine::model::simulator::SimulatorStats;
use crate::engine::verify::certificate::{Assumption, FamilyReport};
use crate::engine::verify::constants::Constants;
use crate::engine::verify::family;
use crate::engine::verify::source_check::SourceReport;

/// The report of `engine::check` (the JSON of `POST /v1/checks`).
#[derive(Debug, Serialize)]
pub struct CheckReport {
    pub name: String,
    pub job_sha256: String,
    pub dimensions: Dimensions,
    pub cells: Cells,
    /// Each constant with its value and provenance (exact, derived, declared).
    pub constants: serde_json::Map<String, Value>,
    /// Declared constants the verdict of a job would rest on.
    pub assumptions: Vec<Assumption>,
    /// Declared constants that were not used, in words.
    pub warnings: Vec<String>,
    pub source: SourceReport,
    /// The target family and its irreducible mismatch (absent for one plant).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub family: Option<FamilyReport>,
    /// At most this much memory for a run, independent of the cells: the
    /// cost model the limits apply (training's buffers and the expressions'
    /// scratch) and what a local pass keeps.
    #[serde(skip)]
    pub memory_bytes: f64,
    /// Why no controller can be certified (the family's refusal), empty
    /// when one may be.
    #[serde(skip)]
    pub impossible: Vec<Problem>,
    /// What the source's simulator was asked (absent for a source of
    /// expressions or matrices); the CLI prints it.
    #[serde(skip)]
    pub source_simulator: Option<SimulatorStats>,
    pub elapsed_s: f64,
}

#[derive(Debug, Serialize)]
pub struct Dimensions {
    pub state: usize,
    pub source_input: usize,
    pub target_input: usize,
}

#[derive(Debug, Serialize)]
pub struct Cells {
    pub eps: f64,
    /// Cells of the certification grid (never materialised).
    pub total: f64,
    /// Of those, the cells that may meet the region the condition is asked on.
    pub relevant: u64,
    pub source_check_eps: f64,
    pub source_check_cells: f64,
}

impl CheckReport {
    /// The report of checks that ran to the end (`relevant` counted,
    /// `source` checked, `family` reported) on `job` with `consts`.
    pub fn new(
        job: &Job,
        consts: &Constants,
        relevant: u64,
        source: SourceReport,
        family: Option<FamilyReport>,
        elapsed: Duration,
    ) -> CheckReport {
        let eps = job.spec().eps;
        let cells = job.cells_for(eps);
        let impossible = family
            .as_ref()
            .and_then(|f| f.irreducible.as_ref())
            .map(|i| family::refusal(i, job))
            .unwrap_or_default();
        CheckReport {
            name: job.spec().name.clone(),
            job_sha256: job.sha256().to_string(),
            dimensions: Dimensions {
                state: job.n(),
                source_input: job.m_source(),
                target_input: job.m_target(),
            },
            cells: Cells {
                eps,
                total: cells,
                relevant,
                source_check_eps: job.source_eps(),
                source_check_cells: job.cells_for(job.source_eps()),
            },
            constants: consts.to_json(job.model()),
            assumptions: consts.assumptions.clone(),
            warnings: consts.warnings.clone(),
            source,
            family,
            memory_bytes: memory_bytes(job, cells),
            impossible,
            source_simulator: None,
            elapsed_s: elapsed.as_secs_f64(),
        }
    }
}

/// The most a run of `job` holds, whatever its `cells`: training's buffers
/// and the expressions' scratch (the cost model the limits apply), and the
/// leaves a local pass keeps.
fn memory_bytes(job: &Job, cells: f64) -> f64 {
    let spec = job.spec();
    Cost::of(
        job.n(),
        job.m_target(),
        &spec.network.hidden,
        spec.training.batch_size,
        cells,
    )
    .memory_bytes
        + expression_scratch_bytes(job.model())
        + pass_bytes(job.n())
}
