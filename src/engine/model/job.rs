//! Validation of a job document: every problem at once, each with its JSON
//! pointer, then the typed [`Job`] the rest of the engine works on.

use serde::de::DeserializeOwned;
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::engine::model::compiled::{self, Model};
use crate::engine::model::family;
use crate::engine::model::parts::{self, ParsedDynamics};
use crate::engine::model::plane::Plane;
use crate::engine::model::plant::system_problem;
use crate::engine::model::problem::Problem;
use crate::engine::model::spec::*;
use crate::engine::num::sets::{BoxN, UnsafeSet};

/// Resource limits a caller imposes on jobs, checked against the cost model
/// of [`Cost`] before a job is accepted.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Largest number of grid cells (of the ε grid and of the source-check grid).
    pub max_cells: u64,
    /// Memory one job may need, by [`Cost::memory_bytes`].
    pub max_job_memory_bytes: u64,
    /// Memory the certificate passes of one job may keep, by [`pass_bytes`]:
    /// a limit of its own, because it depends on the state's dimension, not
    /// on the network, and is there only while a pass runs.
    pub max_pass_memory_bytes: u64,
    /// Multiply-adds of one training step ([`Cost::step_work`]). Cancel and
    /// shutdown are polled between steps, so this bounds how long they wait.
    pub max_step_work: u64,
    /// Cell·weights of one certificate pass ([`Cost::pass_work`]).
    pub max_pass_work: u64,
    pub max_iterations: u64,
    pub max_time_limit_s: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_cells: 2_000_000_000,
            max_job_memory_bytes: 2 << 30,
            // The peak RSS target (docs/design.md §4); 4-D passes keep ~250 MiB.
            max_pass_memory_bytes: 1 << 30,
            // ~0.2 s on the two shared cores this was measured on (2.2e10
            // multiply-adds per second while other builds ran).
            max_step_work: 5_000_000_000,
            // ~100 s for the pass over every cell centre at the measured
            // 1e11 cell·weights per second.
            max_pass_work: 10_000_000_000_000,
            max_iterations: 10_000_000,
            max_time_limit_s: 86_400.0,
        }
    }
}

impl Limits {
    /// No limit: for reading again a job that was accepted before (its
    /// cost was checked at submission, against limits that may have
    /// changed since), to check what is served for it.
    pub fn none() -> Limits {
        Limits {
            max_cells: u64::MAX,
            max_job_memory_bytes: u64::MAX,
            max_pass_memory_bytes: u64::MAX,
            max_step_work: u64::MAX,
            max_pass_work: u64::MAX,
            max_iterations: u64::MAX,
            max_time_limit_s: f64::INFINITY,
        }
    }
}

/// Longest job name, in characters.
pub const MAX_NAME_CHARS: usize = 200;

/// More hidden layers than this are refused outright: the cost of a layer
/// is not only its weights (per-layer buffers, per-layer passes).
pub const MAX_HIDDEN_LAYERS: usize = 64;

/// Bytes per network weight over a job's life: the f32 weights, three
/// gradient buffers, Adam's two moments, the best network, a checkpoint
/// cloned twice and written as JSON text (four arrays, up to ~15 characters
/// per number, held by the engine, the worker and SQLite), and the f64
/// export with its JSON. Measured peaks stay below it.
const BYTES_PER_WEIGHT: f64 = 320.0;
/// Work of one batch element besides the network, in multiply-add
/// equivalents: sampling a relevant cell, the source system and controller,
/// the target's Jacobian in forward mode. Measured: a batch of 700 000 on the
/// default network took ~1 s a step, ~0.4 s of it in the network.
const SAMPLE_WORK: f64 = 20_000.0;
/// Grid chunks, expression tapes, certificate documents: independent of the
/// network.
const BASE_BYTES: f64 = 64.0 * 1024.0 * 1024.0;

/// Bisections below cell size one local pass may make, for a network whose
/// layers hold 4 480 weights (2×64 on a 4-D state with 2 inputs); a wider
/// network gets proportionally fewer, so that the budget bounds the work
/// (each box costs about its weight count), not the box count. A network
/// that cannot be certified would otherwise be refined to the depth limit
/// everywhere; past the budget, failing boxes are reported as they are.
/// Tightening bisects up to a third of it, and its heap keeps every child.
pub const SPLIT_BUDGET: u64 = 4_000_000;

/// Accepted leaves a local pass keeps for tightening (twice as many between
/// prunings): what a pass holds, whatever the number of cells.
pub const KEPT_LEAVES: usize = 1 << 16;
/// Accepted leaves a running part of a pass holds before it hands them to
/// the pass's merged result.
pub const PART_LEAVES: usize = KEPT_LEAVES / 8;

/// Bytes of one kept leaf of an `n`-dimensional box: its bound, `δ`,
/// split dimension and the box's two vectors (72), and the vectors' two
/// allocations with the allocator's header.
fn leaf_bytes(n: f64) -> f64 {
    72.0 + 2.0 * (8.0 * n + 16.0)
}

/// What the passes of a job hold at most: the merged result's kept leaves,
/// up to twice [`KEPT_LEAVES`], then tightening's heap, which takes them
/// over and adds one leaf per bisection (at most a third of
/// [`SPLIT_BUDGET`]), and [`PART_LEAVES`] per running part (one per core).
/// The rest of a pass — task stacks, batch scratch, the map — is a few MiB
/// (measured: `cargo bench --bench engine -- memory`).
pub fn pass_bytes(n: usize) -> f64 {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    let leaves = 2.0 * KEPT_LEAVES as f64 + (SPLIT_BUDGET / 3) as f64 + cores * PART_LEAVES as f64;
    leaves * leaf_bytes(n as f64)
}

/// What a job costs by the model [`Limits`] bounds. Floating point, so that
/// absurd documents cannot overflow the arithmetic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cost {
    /// Weights and biases of the trained network.
    pub weights: f64,
    /// Bytes for the weights' copies and one mini-batch's activations.
    pub memory_bytes: f64,
    /// Multiply-adds of one training step: the network forward and backward,
    /// and the loss of each batch element.
    pub step_work: f64,
    /// ε cells times weights: one evaluation of the network per cell centre.
    pub pass_work: f64,
    /// Share of `memory_bytes` that the batch's activations take.
    activation_share: f64,
}

impl Cost {
    pub fn of(n: usize, m: usize, hidden: &[usize], batch: usize, cells: f64) -> Cost {
        let dims: Vec<f64> = std::iter::once(n)
            .chain(hidden.iter().copied())
            .chain(std::iter::once(m))
            .map(|d| d as f64)
            .collect();
        let weights: f64 = dims.windows(2).map(|w| w[0] * w[1] + w[1]).sum();
        let widest = dims.iter().copied().fold(0.0, f64::max);
        let (n, m, batch) = (n as f64, m as f64, batch as f64);
        // Per batch element: pre-activations and activations of every layer,
        // the backward pass's two widest buffers, the inputs, targets,
        // outputs and Jacobian columns of the loss; all f32.
        let activations = 4.0
            * batch
            * (2.0 * dims.iter().sum::<f64>() + 2.0 * widest + 4.0 * n + 3.0 * m + n * m);
        let memory_bytes = BASE_BYTES + BYTES_PER_WEIGHT * weights + activations;
        Cost {
            weights,
            memory_bytes,
            step_work: (3.0 * weights + SAMPLE_WORK) * batch,
            pass_work: cells * weights,
            activation_share: activations / memory_bytes,
        }
    }
}

fn mib(bytes: f64) -> String {
    format!("{:.0} MiB", bytes / (1024.0 * 1024.0))
}

fn check_cost(c: &mut Collector, spec: &JobSpec, n: usize, m: usize, cells: f64, limits: &Limits) {
    let hidden = &spec.network.hidden;
    let batch = spec.training.batch_size;
    let cost = Cost::of(n, m, hidden, batch, cells);
    let network = format!(
        "a network of {:.0} weights ({} hidden layers) with batch_size {batch}",
        cost.weights,
        hidden.len()
    );
    if cost.memory_bytes > limits.max_job_memory_bytes as f64 {
        let path = if cost.activation_share > 0.5 {
            "/training/batch_size"
        } else {
            "/network/hidden"
        };
        c.push(
            path,
            format!(
                "{network} needs about {} of memory, more than the limit max_job_memory of {}",
                mib(cost.memory_bytes),
                mib(limits.max_job_memory_bytes as f64)
            ),
        );
    }
    if cost.step_work > limits.max_step_work as f64 {
        let path = if batch > TrainingSpec::default().batch_size {
            "/training/batch_size"
        } else {
            "/network/hidden"
        };
        c.push(
            path,
            format!(
                "{network} takes {:.3e} multiply-adds per training step, more than the limit \
                 max_step_work of {:.3e}",
                cost.step_work, limits.max_step_work as f64
            ),
        );
    }
    let passes = pass_bytes(n);
    if passes > limits.max_pass_memory_bytes as f64 {
        c.push(
            "/state_set",
            format!(
                "the certificate passes of a {n}-state job keep up to {} of leaves (boxes kept \
                 for tightening), more than the limit max_pass_memory of {}",
                mib(passes),
                mib(limits.max_pass_memory_bytes as f64)
            ),
        );
    }
    if cost.pass_work > limits.max_pass_work as f64 {
        c.push(
            "/eps",
            format!(
                "{cells:.3e} cells for a network of {:.0} weights make {:.3e} cell·weights per \
                 certificate pass, more than the limit max_pass_work of {:.3e}; use a larger \
                 eps or a smaller network",
                cost.weights, cost.pass_work, limits.max_pass_work as f64
            ),
        );
    }
}

/// Threads that each hold their own expression scratch: the engine's pool
/// plus the two halves of a training batch.
fn scratch_threads() -> f64 {
    (std::thread::available_parallelism().map_or(1, |n| n.get()) + 2) as f64
}

/// The expressions' evaluation scratch of all threads together.
pub fn expression_scratch_bytes(model: &Model) -> f64 {
    let per_thread: f64 = model.expression_scratch().iter().map(|(_, b)| b).sum();
    per_thread * scratch_threads()
}

/// The expressions' scratch comes on top of the network's memory: a
/// program of 10⁵ nodes differentiated in 20 directions holds about 2 GiB
/// per thread, whatever the batch size.
fn check_scratch(c: &mut Collector, model: &Model, network_bytes: f64, limits: &Limits) {
    let scratch = model.expression_scratch();
    let per_thread: f64 = scratch.iter().map(|(_, bytes)| bytes).sum();
    let total = network_bytes + expression_scratch_bytes(model);
    if total <= limits.max_job_memory_bytes as f64 {
        return;
    }
    let (path, largest) = scratch
        .iter()
        .copied()
        .fold(("/", 0.0), |a, b| if b.1 > a.1 { b } else { a });
    c.push(
        path,
        format!(
            "the expressions' evaluation scratch ({} per thread, {} of it here) and the \
             network need about {} of memory, more than the limit max_job_memory of {}; \
             simplify the expressions",
            mib(per_thread),
            mib(largest),
            mib(total),
            mib(limits.max_job_memory_bytes as f64)
        ),
    );
}

/// A validated job: the document with defaults filled in, and its sets.
#[derive(Debug, Clone)]
pub struct Job {
    spec: JobSpec,
    n: usize,
    m_source: usize,
    m_target: usize,
    state: BoxN,
    initial: Vec<BoxN>,
    unsafe_set: UnsafeSet,
    source_input: BoxN,
    target_input: BoxN,
    model: Model,
    plane: Plane,
    sha256: String,
}

struct Collector {
    problems: Vec<Problem>,
}

impl Collector {
    fn push(&mut self, path: impl Into<String>, message: impl Into<String>) {
        self.problems.push(Problem {
            path: path.into(),
            message: message.into(),
        });
    }

    /// Deserialize one section, recording a type error with its full path.
    fn section<T: DeserializeOwned>(
        &mut self,
        doc: &Value,
        key: &str,
        required: bool,
    ) -> Option<T> {
        match doc.get(key) {
            None | Some(Value::Null) => {
                if required {
                    self.push(format!("/{key}"), "is required");
                }
                None
            }
            Some(v) => match serde_path_to_error::deserialize::<_, T>(whole_numbers_as_integers(v))
            {
                Ok(t) => Some(t),
                Err(e) => {
                    let mut path = format!("/{key}");
                    for seg in e.path().iter() {
                        use serde_path_to_error::Segment;
                        match seg {
                            Segment::Seq { index } => path.push_str(&format!("/{index}")),
                            Segment::Map { key } => path.push_str(&format!("/{key}")),
                            Segment::Enum { variant } => path.push_str(&format!("/{variant}")),
                            Segment::Unknown => path.push_str("/?"),
                        }
                    }
                    self.push(path, e.into_inner().to_string());
                    None
                }
            },
        }
    }
}

/// `v` with every float that is a whole number (`195.0`) written as the
/// integer it is. JSON Schema's `integer` is any number without a fraction,
/// so a client (or a fuzzer) may write a count as `195.0`; serde's integer
/// types refuse a float, and this is the one place that reads the document.
/// Every whole float in the range of `i64` or `u64` is exactly that integer;
/// one beyond it, and `-0.0` (no integer JSON writes), stay floats.
fn whole_numbers_as_integers(v: &Value) -> Value {
    const TWO_63: f64 = 9_223_372_036_854_775_808.0;
    const TWO_64: f64 = 18_446_744_073_709_551_616.0;
    match v {
        Value::Number(n) => match n.as_f64() {
            Some(f) if n.is_f64() && f.fract() == 0.0 && (0.0..TWO_64).contains(&f) => {
                if f == 0.0 && f.is_sign_negative() {
                    v.clone()
                } else {
                    Value::from(f as u64)
                }
            }
            Some(f) if n.is_f64() && f.fract() == 0.0 && (-TWO_63..0.0).contains(&f) => {
                Value::from(f as i64)
            }
            _ => v.clone(),
        },
        Value::Array(items) => items.iter().map(whole_numbers_as_integers).collect(),
        Value::Object(map) => map
            .iter()
            .map(|(k, x)| (k.clone(), whole_numbers_as_integers(x)))
            .collect(),
        _ => v.clone(),
    }
}

/// The top-level sections of a job document; any other key is a problem.
pub const SECTIONS: &[&str] = &[
    "name",
    "system",
    "state_set",
    "initial_set",
    "unsafe_set",
    "source",
    "target",
    "barrier",
    "eps",
    "source_check",
    "network",
    "training",
    "certification",
    "figures",
];

impl Job {
    /// Validate a whole document. On failure, every problem found is returned.
    pub fn from_json(doc: &Value, limits: &Limits) -> Result<Job, Vec<Problem>> {
        let mut c = Collector {
            problems: Vec::new(),
        };
        let Some(obj) = doc.as_object() else {
            c.push("", "a job document must be a JSON object");
            return Err(c.problems);
        };
        for key in obj.keys() {
            if !SECTIONS.contains(&key.as_str()) {
                c.push(
                    format!("/{key}"),
                    format!("unknown field; expected one of {}", SECTIONS.join(", ")),
                );
            }
        }
        let name: Option<String> = c.section(doc, "name", true);
        let system: Option<String> = c.section(doc, "system", false);
        let state_set: Option<BoxSpec> = c.section(doc, "state_set", true);
        let initial_set: Option<BoxUnionSpec> = c.section(doc, "initial_set", true);
        let unsafe_set: Option<UnsafeSpec> = c.section(doc, "unsafe_set", true);
        let source: Option<SourceSpec> = c.section(doc, "source", true);
        let target: Option<TargetSpec> = c.section(doc, "target", true);
        let barrier: Option<BarrierSpec> = c.section(doc, "barrier", true);
        let eps: Option<f64> = c.section(doc, "eps", true);
        let source_check: Option<SourceCheckSpec> = c.section(doc, "source_check", false);
        let network: Option<NetworkSpec> = c.section(doc, "network", false);
        let training: Option<TrainingSpec> = c.section(doc, "training", false);
        let certification: Option<CertificationSpec> = c.section(doc, "certification", false);
        let figures: Option<FiguresSpec> = c.section(doc, "figures", false);

        let (
            Some(name),
            Some(state_set),
            Some(initial_set),
            Some(unsafe_set),
            Some(source),
            Some(target),
            Some(barrier),
            Some(eps),
        ) = (
            name,
            state_set,
            initial_set,
            unsafe_set,
            source,
            target,
            barrier,
            eps,
        )
        else {
            return Err(c.problems);
        };
        let spec = JobSpec {
            name,
            system,
            state_set,
            initial_set,
            unsafe_set,
            source,
            target,
            barrier,
            eps,
            source_check,
            network: network.unwrap_or_default(),
            training: training.unwrap_or_default(),
            certification: certification.unwrap_or_default(),
            figures: figures.unwrap_or_default(),
        };
        let job = check_spec(spec, limits, &mut c);
        match job {
            Some(job) if c.problems.is_empty() => Ok(job),
            _ => Err(c.problems),
        }
    }

    /// The document with defaults filled in.
    pub fn spec(&self) -> &JobSpec {
        &self.spec
    }

    /// The state dimension.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The source's and the target's input dimensions.
    pub fn m_source(&self) -> usize {
        self.m_source
    }

    pub fn m_target(&self) -> usize {
        self.m_target
    }

    /// `X`, `X0` (a union of boxes), `Xu`, `U` and `Û`.
    pub fn state(&self) -> &BoxN {
        &self.state
    }

    pub fn initial(&self) -> &[BoxN] {
        &self.initial
    }

    pub fn unsafe_set(&self) -> &UnsafeSet {
        &self.unsafe_set
    }

    pub fn source_input(&self) -> &BoxN {
        &self.source_input
    }

    pub fn target_input(&self) -> &BoxN {
        &self.target_input
    }

    /// The compiled dynamics, controller, barrier and condition.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The plane the pictures show.
    pub fn plane(&self) -> &Plane {
        &self.plane
    }

    /// SHA-256 of the canonical JSON of the normalised document (defaults filled in).
    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    /// The ε used by the source check's grid.
    pub fn source_eps(&self) -> f64 {
        self.spec
            .source_check
            .as_ref()
            .map(|s| s.eps)
            .unwrap_or(self.spec.eps)
    }

    /// Number of cells of the grid with step `eps` over the state set.
    pub fn cells_for(&self, eps: f64) -> f64 {
        grid_cells(&self.state, eps)
    }
}

fn grid_cells(state: &BoxN, eps: f64) -> f64 {
    state
        .widths()
        .iter()
        .map(|w| (w / eps).ceil().max(1.0))
        .product()
}

fn check_box(c: &mut Collector, path: &str, b: &BoxSpec, n: Option<usize>) -> Option<BoxN> {
    let mut ok = true;
    if b.lower.len() != b.upper.len() {
        c.push(
            path,
            format!(
                "lower has {} entries, upper has {}",
                b.lower.len(),
                b.upper.len()
            ),
        );
        return None;
    }
    if let Some(n) = n
        && b.lower.len() != n
    {
        c.push(
            path,
            format!("has dimension {}, expected {n}", b.lower.len()),
        );
        ok = false;
    }
    if b.lower.is_empty() {
        c.push(path, "a box needs at least one dimension");
        ok = false;
    }
    for (j, (l, u)) in b.lower.iter().zip(&b.upper).enumerate() {
        if !l.is_finite() || !u.is_finite() {
            c.push(format!("{path}/lower/{j}"), "bounds must be finite");
            ok = false;
        } else if l > u {
            c.push(
                format!("{path}/lower/{j}"),
                format!("lower {l} is greater than upper {u}"),
            );
            ok = false;
        }
    }
    ok.then(|| BoxN::new(b.lower.clone(), b.upper.clone()))
}

/// Input dimension a dynamics section implies, or `None` when it cannot be told.
fn dynamics_input_dim(d: &DynamicsSpec) -> Option<usize> {
    if let Some(lin) = &d.linear {
        return lin.b.first().map(|r| r.len());
    }
    None
}

/// A system behind a simulator has no expressions to derive its Lipschitz
/// constants from: both must be declared (they become assumptions of the
/// verdict). A simulated target is certified by the local bound only.
fn check_black_box(c: &mut Collector, spec: &JobSpec) {
    let systems = [
        ("source", &spec.source.dynamics, &spec.source.lipschitz),
        ("target", &spec.target.dynamics, &spec.target.lipschitz),
    ];
    for (system, dynamics, lipschitz) in systems {
        if dynamics.simulator.is_none() {
            continue;
        }
        let declared = lipschitz.clone().unwrap_or_default();
        for (name, v) in [("x", declared.x), ("u", declared.u)] {
            if v.is_none() {
                c.push(
                    format!("/{system}/lipschitz/{name}"),
                    format!("is required for a simulated {system}: nothing can be derived from a black box, so the declared constant is an assumption of the verdict"),
                );
            }
        }
    }
    if spec.target.dynamics.simulator.is_some() && spec.certification.method != MethodSpec::Local {
        c.push(
            "/certification/method",
            "a simulated target is certified by the local (per-cell) bound only",
        );
    }
}

/// The robustness search scales a family of known plants (docs/design.md §9.4).
fn check_robustness(c: &mut Collector, spec: &JobSpec, target: Option<&ParsedDynamics>) {
    if !spec.certification.robustness {
        return;
    }
    let path = "/certification/robustness";
    match target {
        Some(ParsedDynamics::Simulated) => c.push(
            path,
            "the robustness search scales a family of known plants; a simulated target has no parameters to scale",
        ),
        Some(ParsedDynamics::Known(f)) if f.p() == 0 && spec.target.disturbance.is_none() => c.push(
            path,
            "needs a family to scale: give a target parameter (or a linear entry) as an interval [lower, upper], or a target.disturbance",
        ),
        _ => {}
    }
}

fn check_lipschitz(c: &mut Collector, path: &str, l: &Option<SystemLipschitzSpec>) {
    if let Some(l) = l {
        for (name, v) in [("x", l.x), ("u", l.u)] {
            if let Some(v) = v
                && !(v.is_finite() && v >= 0.0)
            {
                c.push(format!("{path}/{name}"), "must be a finite number >= 0");
            }
        }
    }
}

fn check_spec(spec: JobSpec, limits: &Limits, c: &mut Collector) -> Option<Job> {
    if spec.name.trim().is_empty() {
        c.push("/name", "must not be empty");
    } else if spec.name.chars().count() > MAX_NAME_CHARS {
        // The name is returned in every listing of jobs.
        c.push(
            "/name",
            format!("must be at most {MAX_NAME_CHARS} characters"),
        );
    }
    if let Some(problem) = spec.system.as_deref().and_then(system_problem) {
        c.push("/system", problem);
    }
    let state_checked = check_box(c, "/state_set", &spec.state_set, None);
    let n = spec.state_set.lower.len();
    // Later checks still run against the declared box when it is invalid,
    // so that every problem is reported at once.
    let state = state_checked
        .clone()
        .unwrap_or_else(|| BoxN::new(spec.state_set.lower.clone(), spec.state_set.lower.clone()));
    let state_ok = state_checked.is_some();
    let mut initial = Vec::new();
    if spec.initial_set.boxes.is_empty() {
        c.push("/initial_set/boxes", "needs at least one box");
    }
    for (i, b) in spec.initial_set.boxes.iter().enumerate() {
        let path = format!("/initial_set/boxes/{i}");
        if let Some(b) = check_box(c, &path, b, Some(n)) {
            if state_ok && !state.contains_box(&b) {
                c.push(path, "the initial set must lie inside the state set");
            }
            initial.push(b);
        }
    }
    let unsafe_set = match (&spec.unsafe_set.boxes, &spec.unsafe_set.outside) {
        (Some(_), Some(_)) | (None, None) => {
            c.push("/unsafe_set", "give exactly one of `boxes` or `outside`");
            None
        }
        (Some(boxes), None) => {
            if boxes.is_empty() {
                c.push("/unsafe_set/boxes", "needs at least one box");
            }
            let mut out = Vec::new();
            for (i, b) in boxes.iter().enumerate() {
                let path = format!("/unsafe_set/boxes/{i}");
                if let Some(b) = check_box(c, &path, b, Some(n)) {
                    if state_ok && !state.contains_box(&b) {
                        c.push(path, "the unsafe set must lie inside the state set");
                    }
                    out.push(b);
                }
            }
            Some(UnsafeSet::Boxes(out))
        }
        (None, Some(b)) => check_box(c, "/unsafe_set/outside", b, Some(n)).map(|b| {
            if state_ok && !state.contains_box(&b) {
                c.push(
                    "/unsafe_set/outside",
                    "the box must lie inside the state set",
                );
            }
            UnsafeSet::Outside(b)
        }),
    };
    if let Some(u) = &unsafe_set {
        for (i, b) in initial.iter().enumerate() {
            let meets = match u {
                UnsafeSet::Boxes(bs) => bs
                    .iter()
                    .any(|u| (0..n).all(|j| u.lo[j] <= b.hi[j] && b.lo[j] <= u.hi[j])),
                UnsafeSet::Outside(inner) => {
                    !inner.contains_box(b)
                        || (0..n).any(|j| b.lo[j] <= inner.lo[j] || b.hi[j] >= inner.hi[j])
                }
            };
            if meets {
                c.push(
                    format!("/initial_set/boxes/{i}"),
                    "the initial set meets the unsafe set: no certificate can exist",
                );
            }
        }
    }

    let source_input = check_box(c, "/source/input_set", &spec.source.input_set, None);
    let target_input = check_box(c, "/target/input_set", &spec.target.input_set, None);
    let m_source = source_input
        .as_ref()
        .map(|b| b.dim())
        .or_else(|| dynamics_input_dim(&spec.source.dynamics))
        .unwrap_or(0);
    let m_target = target_input
        .as_ref()
        .map(|b| b.dim())
        .or_else(|| dynamics_input_dim(&spec.target.dynamics))
        .unwrap_or(0);
    let source_dynamics = parts::dynamics(
        &mut c.problems,
        "/source/dynamics",
        &spec.source.dynamics,
        (n, m_source),
        false,
    );
    let target_dynamics = parts::dynamics(
        &mut c.problems,
        "/target/dynamics",
        &spec.target.dynamics,
        (n, m_target),
        true,
    );
    let disturbance = spec
        .target
        .disturbance
        .as_ref()
        .map(|w| family::disturbance(&mut c.problems, w, n));
    check_robustness(c, &spec, target_dynamics.as_ref());
    check_lipschitz(c, "/source/lipschitz", &spec.source.lipschitz);
    check_lipschitz(c, "/target/lipschitz", &spec.target.lipschitz);
    check_black_box(c, &spec);

    let controller = parts::source_controller(
        &mut c.problems,
        &spec.source.controller,
        n,
        m_source,
        source_input.as_ref(),
    );
    let barrier = parts::barrier(&mut c.problems, &spec.barrier, n);

    if !(spec.eps.is_finite() && spec.eps > 0.0) {
        c.push("/eps", "must be a finite number > 0");
    } else if state_ok {
        let cells = grid_cells(&state, spec.eps);
        if cells > limits.max_cells as f64 {
            c.push(
                "/eps",
                format!(
                    "eps = {} implies {cells:.3e} cells, more than the limit of {}",
                    spec.eps, limits.max_cells
                ),
            );
        }
    }
    if let Some(sc) = &spec.source_check {
        if !(sc.eps.is_finite() && sc.eps > 0.0) {
            c.push("/source_check/eps", "must be a finite number > 0");
        } else if state_ok {
            let cells = grid_cells(&state, sc.eps);
            if cells > limits.max_cells as f64 {
                c.push(
                    "/source_check/eps",
                    format!(
                        "eps = {} implies {cells:.3e} cells, more than the limit of {}",
                        sc.eps, limits.max_cells
                    ),
                );
            }
        }
    }
    let hidden = &spec.network.hidden;
    let network_ok = !hidden.is_empty()
        && hidden.len() <= MAX_HIDDEN_LAYERS
        && hidden.iter().all(|h| (1..=4096).contains(h));
    if !network_ok {
        c.push(
            "/network/hidden",
            format!(
                "needs 1..={MAX_HIDDEN_LAYERS} hidden layers, each of 1..=4096 neurons \
                 (has {} layers)",
                hidden.len()
            ),
        );
    }
    let t = &spec.training;
    if t.max_iterations == 0 {
        c.push("/training/max_iterations", "must be at least 1");
    } else if t.max_iterations > limits.max_iterations {
        c.push(
            "/training/max_iterations",
            format!(
                "is more than the limit max_iterations of {}",
                limits.max_iterations
            ),
        );
    }
    if !(t.learning_rate.is_finite() && t.learning_rate > 0.0) {
        c.push("/training/learning_rate", "must be a finite number > 0");
    }
    if !(1..=1 << 20).contains(&t.batch_size) {
        c.push("/training/batch_size", "must be in 1..=1048576");
    }
    if t.check_every == 0 {
        c.push("/training/check_every", "must be at least 1");
    }
    if !(t.time_limit_s.is_finite() && t.time_limit_s > 0.0) {
        c.push("/training/time_limit_s", "must be a finite number > 0");
    } else if t.time_limit_s > limits.max_time_limit_s {
        c.push(
            "/training/time_limit_s",
            format!(
                "is more than the limit max_time_limit_s of {} s",
                limits.max_time_limit_s
            ),
        );
    }
    let batch_ok = (1..=1 << 20).contains(&t.batch_size);
    if network_ok && batch_ok && spec.eps.is_finite() && spec.eps > 0.0 && state_ok {
        check_cost(c, &spec, n, m_target, grid_cells(&state, spec.eps), limits);
    }
    if spec.certification.max_depth > 12 {
        c.push("/certification/max_depth", "must be at most 12");
    }
    let plane = Plane::parse(&spec.figures, n).map_err(|p| c.problems.extend(p));

    let state = state_checked?;
    let unsafe_set = unsafe_set?;
    let source_input = source_input?;
    let target_input = target_input?;
    let plane = plane.ok()?;
    let (controller, barrier) = (controller?, barrier?);
    // An interval in the source is refused by `parts::dynamics`.
    let source = match source_dynamics? {
        ParsedDynamics::Known(source) => Some(source.into_single()?),
        ParsedDynamics::Simulated => None,
    };
    let disturbance = match disturbance {
        Some(w) => Some(w?),
        None => None,
    };
    let target = match target_dynamics? {
        ParsedDynamics::Known(target) => Some(target),
        ParsedDynamics::Simulated => None,
    };
    if !c.problems.is_empty() {
        return None;
    }
    let parts = compiled::Parts {
        source,
        target,
        disturbance,
        controller,
        barrier,
    };
    let model = compiled::build(
        &spec,
        &state,
        (&source_input, &target_input),
        parts,
        &mut c.problems,
    )?;
    let cells = grid_cells(&state, spec.eps);
    let network_memory = Cost::of(
        n,
        m_target,
        &spec.network.hidden,
        spec.training.batch_size,
        cells,
    );
    check_scratch(c, &model, network_memory.memory_bytes, limits);
    if !c.problems.is_empty() {
        return None;
    }
    let canonical = serde_json::to_vec(&spec).expect("spec serialises");
    let sha256 = hex::encode(Sha256::digest(&canonical));
    Some(Job {
        spec,
        n,
        m_source,
        m_target,
        state,
        initial,
        unsafe_set,
        source_input,
        target_input,
        model,
        plane,
        sha256,
    })
}
