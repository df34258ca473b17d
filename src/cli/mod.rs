//! Subcommands that work on files: `check`, `run`, `verify`, `plot`, `export`. Exit codes:
//! 0 success (certified), 1 internal error, 2 invalid job (or a source
//! certificate that does not hold), 3 not certified, 4 verification
//! mismatch, 5 certified only under assumptions (declared constants), 64
//! a usage error; [`client`] speaks to a running service with the same codes.

pub mod client;
pub mod export;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use cbc_transfer::engine::FamilyInfo;
use cbc_transfer::engine::Simulator;
use cbc_transfer::engine::served_controller_problems;
use cbc_transfer::engine::{
    self, CheckReport, ConditionReport, EngineError, Job, Limits, Mlp, MlpWeights, Outcome, Phase,
    Progress, RunControl,
};
use cbc_transfer::engine::{Certificate, Verdict};
use cbc_transfer::plot;
use cbc_transfer::sim::{self, HttpSimulator};

#[derive(clap::Args)]
pub struct CheckArgs {
    /// The job document (JSON).
    pub job: PathBuf,
    /// Let a running service check it (`POST /v1/checks`) instead of this process.
    #[arg(long)]
    pub remote: bool,
    /// With --remote: the service's base URL (ignored without it, so that
    /// CBC_TRANSFER_SERVER in the environment leaves a local check local).
    #[arg(
        long,
        env = "CBC_TRANSFER_SERVER",
        default_value = "http://127.0.0.1:8080"
    )]
    pub server: String,
    /// With --remote: print the service's JSON answer.
    #[arg(long, requires = "remote")]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct RunArgs {
    /// The job document (JSON).
    pub job: PathBuf,
    /// Directory for controller.json, certificate.json and the figures (created if missing).
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Do not write the SVG figures.
    #[arg(long)]
    pub no_figures: bool,
}

#[derive(clap::Args)]
pub struct PlotArgs {
    /// The job document the certificate was computed for (JSON).
    #[arg(long)]
    pub job: PathBuf,
    /// The controller's weights document (controller.json from `run`).
    #[arg(long)]
    pub controller: PathBuf,
    /// Its certificate (certificate.json from `run`).
    #[arg(long)]
    pub certificate: PathBuf,
    /// Directory for the SVG figures (created if missing).
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
}

#[derive(clap::Args)]
pub struct VerifyArgs {
    /// The job document the certificate was computed for (JSON).
    #[arg(long)]
    pub job: PathBuf,
    /// The controller's weights document (controller.json from `run`).
    #[arg(long)]
    pub controller: PathBuf,
    /// The certificate to check (certificate.json from `run`).
    #[arg(long)]
    pub certificate: PathBuf,
}

#[derive(clap::Args)]
pub struct SimulateArgs {
    /// A job document whose chosen system is written as expressions.
    pub job: PathBuf,
    /// Which of the job's systems to serve.
    #[arg(long, value_parser = ["source", "target"], default_value = "target")]
    pub system: String,
    /// Address to listen on (port 0: any free port; the address is printed).
    #[arg(long, default_value = "127.0.0.1:9100")]
    pub bind: std::net::SocketAddr,
    /// Answer 503 to every k-th call (to test a client's retries).
    #[arg(long)]
    pub fail_every: Option<u64>,
    /// Exit after answering this many calls (to test a client's failure handling).
    #[arg(long)]
    pub stop_after: Option<u64>,
}

const INTERNAL: u8 = 1;
const INVALID: u8 = 2;
const NOT_CERTIFIED: u8 = 3;
const MISMATCH: u8 = 4;
const UNDER_ASSUMPTIONS: u8 = 5;

fn read_json(path: &Path) -> Result<serde_json::Value, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| {
        format!(
            "{}: not valid JSON at line {}, column {}: {e}",
            path.display(),
            e.line(),
            e.column()
        )
    })
}

fn load_job(path: &Path) -> Result<Job, ExitCode> {
    let doc = read_json(path).map_err(|e| {
        eprintln!("error: {e}");
        ExitCode::from(INVALID)
    })?;
    Job::from_json(&doc, &Limits::default()).map_err(|problems| {
        eprintln!(
            "error: {} is not a valid job ({} problem{}):",
            path.display(),
            problems.len(),
            if problems.len() == 1 { "" } else { "s" }
        );
        for p in problems {
            eprintln!("  {p}");
        }
        ExitCode::from(INVALID)
    })
}

/// The job's simulator over HTTP when its target is one (the CLI calls
/// whatever the job names), or the error printed and exit code 1.
fn connect(job: &Job) -> Result<Option<HttpSimulator>, ExitCode> {
    connect_to(
        &job.spec().target.dynamics.simulator,
        job.n(),
        job.m_target(),
    )
}

/// [`connect`] for the job's source.
fn connect_source(job: &Job) -> Result<Option<HttpSimulator>, ExitCode> {
    connect_to(
        &job.spec().source.dynamics.simulator,
        job.n(),
        job.m_source(),
    )
}

fn connect_to(
    spec: &Option<engine::SimulatorSpec>,
    n: usize,
    m: usize,
) -> Result<Option<HttpSimulator>, ExitCode> {
    let Some(spec) = spec else {
        return Ok(None);
    };
    HttpSimulator::new(spec, n, m).map(Some).map_err(|e| {
        eprintln!("error: cannot start the simulator client: {e}");
        ExitCode::from(INTERNAL)
    })
}

/// Serve one of a job's systems over the simulator protocol.
pub fn simulate(args: SimulateArgs) -> ExitCode {
    let job = match load_job(&args.job) {
        Ok(j) => j,
        Err(code) => return code,
    };
    let dynamics = if args.system == "source" {
        job.model().source.clone()
    } else {
        match &job.model().target {
            Some(family) if family.single().is_none() => {
                eprintln!(
                    "error: the job's target is a family of plants ({}); a simulator serves one: give each parameter a number",
                    FamilyInfo::new(Some(family), None).describe()
                );
                return ExitCode::from(INVALID);
            }
            target => target.as_ref().and_then(|t| t.single()).cloned(),
        }
    };
    let Some(dynamics) = dynamics else {
        eprintln!("error: the job's {} is itself a simulator", args.system);
        return ExitCode::from(INVALID);
    };
    let behaviour = sim::serve::Behaviour {
        fail_every: args.fail_every,
        stop_after: args.stop_after,
    };
    let runtime = match tokio::runtime::Runtime::new() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(INTERNAL);
        }
    };
    let served = runtime.block_on(sim::serve::run(dynamics, behaviour, args.bind, |addr| {
        println!(
            "simulating the {} of {:?} at http://{addr}/step",
            args.system,
            job.spec().name
        );
        use std::io::Write;
        let _ = std::io::stdout().flush();
    }));
    match served {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}: {e}", args.bind);
            ExitCode::from(INTERNAL)
        }
    }
}

fn print_condition(name: &str, r: &ConditionReport) {
    println!(
        "  {name:<28} {}  verified eta {:.6e}  margin {:+.3e}  ({}; {} cells)",
        if r.passed { "pass" } else { "FAIL" },
        r.verified_eta,
        r.margin,
        r.method,
        r.cells_checked
    );
    if !r.passed
        && let Some(w) = &r.worst
    {
        println!(
            "  {:<28} worst cell lower {:?} upper {:?} value {:.6e}; {} cells fail",
            "", w.lower, w.upper, w.value, r.cells_failed
        );
    }
}

pub fn check(args: CheckArgs) -> ExitCode {
    if args.remote {
        let client = client::ClientArgs {
            server: args.server,
            json: args.json,
        };
        return client::jobs::check(&args.job, &client);
    }
    let job = match load_job(&args.job) {
        Ok(j) => j,
        Err(code) => return code,
    };
    let (sim, source_sim) = match (connect(&job), connect_source(&job)) {
        (Ok(t), Ok(s)) => (t, s),
        (Err(code), _) | (_, Err(code)) => return code,
    };
    let simulator = sim.as_ref().map(|s| s as &dyn Simulator);
    let source_simulator = source_sim.as_ref().map(|s| s as &dyn Simulator);
    let cancel = AtomicBool::new(false);
    let report = match engine::check(&job, simulator, source_simulator, &cancel) {
        Ok(report) => report,
        Err(e) => return engine_error(e),
    };
    print_check(&report, job.spec().barrier.eta);
    if job.model().source.is_none() && report.source.passed {
        println!(
            "note         the source check rests on the declared L_x, L_u above; {}",
            engine::source_simulator_refused().message
        );
    }
    match report.refusal() {
        Err(EngineError::Impossible(problems)) => {
            for p in problems {
                eprintln!("error: no controller can meet the engine's bound for this target: {p}");
            }
            ExitCode::from(INVALID)
        }
        Err(e) => engine_error(e),
        Ok(()) => ExitCode::SUCCESS,
    }
}

/// The report of `check`, as `check` prints it.
fn print_check(r: &CheckReport, eta: f64) {
    println!("job          {}", r.name);
    println!("sha256       {}", r.job_sha256);
    let d = &r.dimensions;
    println!(
        "dimensions   state {}, source input {}, target input {}",
        d.state, d.source_input, d.target_input
    );
    let c = &r.cells;
    println!(
        "eps          {} -> {:.0} cells (never materialised)",
        c.eps, c.total
    );
    println!(
        "source check eps {} -> {:.0} cells",
        c.source_check_eps, c.source_check_cells
    );
    println!(
        "estimate     source grid ~{:.1} s, one full certificate pass ~{:.1} s on 2 cores; memory ~{:.0} MiB at most, independent of cells",
        c.source_check_cells / 2.0e7,
        c.total / 2.0e6,
        r.memory_bytes / f64::from(1 << 20)
    );
    println!("constants (inf-norm):");
    for (k, v) in &r.constants {
        println!(
            "  {k:<14} {:.6}  ({})",
            v["value"].as_f64().unwrap_or(f64::NAN),
            v["provenance"].as_str().unwrap_or("?")
        );
    }
    print_assumptions(&r.assumptions, &r.warnings);
    println!(
        "relevant     {} of {:.0} cells may meet the region R ({:.1} %)",
        c.relevant,
        c.total,
        100.0 * c.relevant as f64 / c.total
    );
    let s = &r.source;
    println!("source certificate (eta = {eta}):");
    print_condition("(1) B <= -eta on X0", &s.initial);
    print_condition("(2) B > eta on Xu", &s.unsafe_);
    print_condition("(3) source condition on R", &s.condition);
    println!(
        "  {:<28} {}  ({})",
        "next states in X",
        if s.next_states_in_state_set {
            "pass"
        } else {
            "FAIL"
        },
        s.next_states_method
    );
    if let Some(s) = &r.source_simulator {
        println!(
            "source simulator {} calls  {} states ({} reused)  {:.1} s waited",
            s.calls, s.states, s.reused, s.wait_s
        );
    }
    if let Some(f) = &r.family {
        print_family(f);
    }
    println!("checked in {:.2} s", r.elapsed_s);
}

/// An error of the engine's checks, printed, as the exit code: declared
/// constants that do not hold make the job invalid (2), anything else is
/// internal (1).
fn engine_error(e: EngineError) -> ExitCode {
    match e {
        EngineError::Invalid(problems) => {
            eprintln!("error: declared constants do not hold:");
            for p in problems {
                eprintln!("  {p}");
            }
            ExitCode::from(INVALID)
        }
        EngineError::SourceCheckFailed(problems) => {
            eprintln!(
                "error: the source certificate does not hold: {}",
                problems[0].message
            );
            ExitCode::from(INVALID)
        }
        e => {
            eprintln!("error: {e}");
            ExitCode::from(INTERNAL)
        }
    }
}

/// The family a job describes, and what no controller removes from it.
fn print_family(f: &engine::FamilyReport) {
    println!("family       {}", f.family.describe());
    if let Some(i) = &f.irreducible {
        println!(
            "irreducible  mismatch >= {:.6e} (eta/L_B = {:.6e}) at {:?}",
            i.mismatch, i.allowance, i.mismatch_at
        );
        match i.rise {
            Some(r) => println!(
                "             rise of B >= {r:.6e} for every input (eta = {:.6e}) at {:?}; {} states bounded, {} members each{}",
                i.eta,
                i.rise_at,
                i.states,
                i.members,
                if i.impossible {
                    ": exceeds eta, no controller can meet the bound"
                } else {
                    ""
                }
            ),
            None => println!("             rise of B: no state could be bounded"),
        }
    }
}

fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<(), String> {
    let text = serde_json::to_string_pretty(value).map_err(|e| e.to_string())?;
    std::fs::write(path, text + "\n").map_err(|e| format!("{}: {e}", path.display()))
}

pub fn run(args: RunArgs) -> ExitCode {
    let job = match load_job(&args.job) {
        Ok(j) => j,
        Err(code) => return code,
    };
    if let Err(e) = std::fs::create_dir_all(&args.out) {
        eprintln!("error: {}: {e}", args.out.display());
        return ExitCode::from(INTERNAL);
    }
    let bar = std::io::stderr().is_terminal().then(|| {
        let b = indicatif::ProgressBar::new(job.spec().training.max_iterations);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}",
            )
            .expect("static template"),
        );
        b
    });
    let last_line = std::sync::Mutex::new((Instant::now(), None::<Phase>));
    let on_progress = |p: &Progress| {
        let msg = progress_message(p);
        match &bar {
            Some(b) => {
                b.set_position(p.iteration);
                b.set_message(msg);
            }
            None => {
                // Plain lines off a terminal: every certificate check and
                // change of phase, and at most one a second otherwise.
                let mut last = last_line.lock().expect("progress lock");
                if p.e.is_some() || last.1 != Some(p.phase) || last.0.elapsed().as_secs_f64() >= 1.0
                {
                    eprintln!("[{:7.1}s] it {:>6} {msg}", p.elapsed_s, p.iteration);
                    *last = (Instant::now(), Some(p.phase));
                }
            }
        }
    };
    let cancel = AtomicBool::new(false);
    let sim = match connect(&job) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let control = RunControl {
        on_progress: &on_progress,
        simulator: sim.as_ref().map(|s| s as &dyn engine::Simulator),
        ..RunControl::quiet(&cancel)
    };
    let started = Instant::now();
    let outcome = engine::transfer(&job, &control);
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    match outcome {
        Ok(Outcome::Finished {
            controller,
            certificate,
        }) => write_outcome(&args, &job, &controller, &certificate, started),
        Ok(Outcome::Cancelled) => {
            eprintln!("cancelled");
            ExitCode::from(INTERNAL)
        }
        Err(
            e @ (EngineError::Invalid(_)
            | EngineError::SourceCheckFailed(_)
            | EngineError::Impossible(_)),
        ) => {
            eprintln!("error: {e}");
            ExitCode::from(INVALID)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(INTERNAL)
        }
    }
}

/// A finished run's controller, certificate and figures in `args.out`, the
/// certificate printed, and the verdict as the exit code.
fn write_outcome(
    args: &RunArgs,
    job: &Job,
    controller: &MlpWeights,
    certificate: &Certificate,
    started: Instant,
) -> ExitCode {
    let cpath = args.out.join("controller.json");
    let kpath = args.out.join("certificate.json");
    if let Err(e) = write_json(&cpath, controller).and_then(|_| write_json(&kpath, certificate)) {
        eprintln!("error: {e}");
        return ExitCode::from(INTERNAL);
    }
    print_certificate(certificate);
    println!(
        "wrote {} and {} in {:.1} s",
        cpath.display(),
        kpath.display(),
        started.elapsed().as_secs_f64()
    );
    if !args.no_figures {
        let khat = Mlp::from_weights(controller, Some(&job.spec().target.input_set))
            .expect("the engine's own controller is valid");
        if let Err(e) = write_figures(job, &khat, certificate, &args.out) {
            eprintln!("error: {e}");
            return ExitCode::from(INTERNAL);
        }
    }
    match certificate.verdict {
        Verdict::Certified => ExitCode::SUCCESS,
        Verdict::CertifiedUnderAssumptions => ExitCode::from(UNDER_ASSUMPTIONS),
        Verdict::NotCertified => ExitCode::from(NOT_CERTIFIED),
    }
}

/// A progress report in one line, as `run` shows it.
fn progress_message(p: &Progress) -> String {
    let figure = |v: Option<f64>| v.map(|v| format!("{v:.3e}")).unwrap_or("-".into());
    let simulator = p.simulator.map(|s| {
        format!(
            " simulator {} calls {} states ({} reused) {:.1} s waited",
            s.calls, s.states, s.reused, s.wait_s
        )
    });
    format!(
        "{}{} loss {} E {} bound {} eta {:.3e}",
        p.phase.as_str(),
        p.fraction
            .map(|f| format!(" {:.0}%", 100.0 * f))
            .unwrap_or_default(),
        figure(p.loss),
        figure(p.e),
        figure(p.bound),
        p.eta
    ) + &simulator.unwrap_or_default()
}

fn print_certificate(c: &Certificate) {
    println!(
        "verdict      {} (method {}, margin {:+.3e})",
        c.verdict.as_str(),
        c.method,
        c.margin
    );
    println!("eta          {:.6e}", c.eta);
    println!(
        "bounds       paper {:.6e}  mismatch {:.6e}  local {}",
        c.bounds.paper,
        c.bounds.mismatch,
        c.bounds
            .local
            .map(|v| format!("{v:.6e}"))
            .unwrap_or("-".into())
    );
    println!("E            {:.6e}", c.e);
    println!(
        "cells        total {}  relevant {}  refined {}  boxes evaluated {}",
        c.cells.total, c.cells.relevant, c.cells.refined, c.cells.boxes_evaluated
    );
    if let (Some(s), Some(e)) = (&c.simulator, &c.simulation) {
        println!(
            "simulator    {} calls  {} states ({} reused)  {:.1} s waited  {:.3} cells per state  {} cells refined at {:.1} states each",
            s.calls,
            s.states,
            s.reused,
            s.wait_s,
            e.cells_per_state,
            e.cells_refined,
            e.states_per_refined_cell
        );
    }
    if let Some(w) = &c.worst_cell {
        println!(
            "worst box    lower {:?} upper {:?} delta {:.6e} bound {:.6e}",
            w.lower, w.upper, w.delta, w.bound
        );
    }
    if let Some(r) = &c.reason {
        println!("reason       {r}");
    }
    if let Some(f) = &c.family {
        print_family(f);
        if let Some(r) = &f.robustness {
            let passes: Vec<String> = r
                .passes
                .iter()
                .map(|p| format!("{}×: {}", p.scale, if p.certified { "yes" } else { "no" }))
                .collect();
            println!("robustness   {} ({})", r.statement, passes.join(", "));
        }
    }
    print_assumptions(&c.assumptions, &c.warnings);
}

fn print_assumptions(assumptions: &[engine::Assumption], warnings: &[String]) {
    for a in assumptions {
        println!(
            "ASSUMPTION   {} = {} (declared at {}; nothing could be derived): largest sampled quotient {:.6} (rounding {:.1e}{}) over {} pairs",
            a.constant,
            a.value,
            a.path,
            a.evidence.max_quotient,
            a.evidence.rounding,
            if a.excess_within_rounding {
                ", above the declaration by less than that"
            } else {
                ""
            },
            a.evidence.pairs
        );
    }
    for w in warnings {
        println!("warning      {w}");
    }
}

pub fn verify(args: VerifyArgs) -> ExitCode {
    let job = match load_job(&args.job) {
        Ok(j) => j,
        Err(code) => return code,
    };
    if job.model().source.is_none() {
        eprintln!("error: {}", engine::source_simulator_refused());
        return ExitCode::from(INVALID);
    }
    let (weights, stored) = match load_controller(&args.controller, &args.certificate) {
        Ok(loaded) => loaded,
        Err(code) => return code,
    };
    let written_by = stored["version"].as_str().map(str::to_owned);
    let stored: Certificate = match serde_json::from_value(stored) {
        Ok(c) => c,
        Err(e) => {
            let version_note = match written_by {
                Some(v) if v != env!("CARGO_PKG_VERSION") => format!(
                    " (it was written by cbc-transfer {v}; this is {}, recompute it with `run`)",
                    env!("CARGO_PKG_VERSION")
                ),
                _ => String::new(),
            };
            eprintln!(
                "error: {}: not a certificate: {e}{version_note}",
                args.certificate.display()
            );
            return ExitCode::from(INVALID);
        }
    };
    let mut mismatches = Vec::new();
    if stored.job_sha256 != job.sha256() {
        mismatches.push(format!(
            "the job differs from the certified one (sha256 {} vs {})",
            job.sha256(),
            stored.job_sha256
        ));
    }
    if stored.controller_sha256 != weights.sha256() {
        mismatches.push(format!(
            "the controller differs from the certified one (sha256 {} vs {})",
            weights.sha256(),
            stored.controller_sha256
        ));
    }
    // The weights are checked against the job, not trusted because their
    // sha matches the certificate beside them (both can be rewritten).
    let misfits = served_controller_problems(&job, &weights);
    if !misfits.is_empty() {
        let located = misfits.into_iter().map(|p| (p.path, p.message));
        print_weights_problems("mismatch", &args.controller, located);
        return ExitCode::from(MISMATCH);
    }
    let mlp = match Mlp::from_weights(&weights, None) {
        Ok(m) => m,
        Err(problems) => {
            let located = problems.into_iter().map(|p| (p.path, p.message));
            print_weights_problems("error", &args.controller, located);
            return ExitCode::from(INVALID);
        }
    };
    // A simulated target is asked again: the recomputed certificate rests
    // on the simulator's answers now, not on the stored ones.
    let sim = match connect(&job) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let simulator = sim.as_ref().map(|s| s as &dyn Simulator);
    let cancel = AtomicBool::new(false);
    let fresh = match engine::verify(&job, &mlp, stored.training.clone(), simulator, &cancel) {
        Ok(certificate) => certificate,
        Err(e) => return engine_error(e),
    };
    print_certificate(&fresh);
    if fresh.verdict != stored.verdict {
        mismatches.push(format!(
            "the recomputed verdict is {}, the stored one {}",
            fresh.verdict.as_str(),
            stored.verdict.as_str()
        ));
    }
    if let Some(mismatch) = bound_mismatch(&fresh, &stored, written_by.as_deref()) {
        mismatches.push(mismatch);
    }
    if mismatches.is_empty() {
        println!("verified: the certificate holds for this job and controller");
        ExitCode::SUCCESS
    } else {
        for m in &mismatches {
            eprintln!("mismatch: {m}");
        }
        ExitCode::from(MISMATCH)
    }
}

/// Whether the recomputed bound contradicts the stored one. This version's
/// own certificates must be reproduced to 1e-9 (the pass is deterministic).
/// A certificate of another release was computed by other bounds, so the
/// same number is not to be expected: what it claims is "bound < η", which
/// holds when this version proves a bound at most as large (every bound is
/// an upper bound); a larger one means this version cannot prove the claim.
/// A `not_certified` verdict claims nothing, so its bound only has to agree
/// in verdict.
fn bound_mismatch(
    fresh: &Certificate,
    stored: &Certificate,
    written_by: Option<&str>,
) -> Option<String> {
    let this = env!("CARGO_PKG_VERSION");
    let tolerance = 1e-9 * stored.bound.abs().max(1e-12);
    match written_by.filter(|v| *v != this) {
        None if (fresh.bound - stored.bound).abs() > tolerance => Some(format!(
            "the recomputed bound {:.9e} differs from the stored {:.9e}",
            fresh.bound, stored.bound
        )),
        None => None,
        Some(other) => {
            println!(
                "note: written by cbc-transfer {other}, whose bound was {:.6e}; this version \
                 ({this}) proves {:.6e}",
                stored.bound, fresh.bound
            );
            let claims = stored.verdict != Verdict::NotCertified;
            (claims && fresh.bound > stored.bound + tolerance).then(|| {
                format!(
                    "cbc-transfer {other} claimed the bound {:.9e}, which this version does not \
                     prove (it finds {:.9e})",
                    stored.bound, fresh.bound
                )
            })
        }
    }
}

/// `kind: file/path: message` for each problem of a weights document.
fn print_weights_problems(
    kind: &str,
    file: &Path,
    problems: impl IntoIterator<Item = (String, String)>,
) {
    for (path, message) in problems {
        eprintln!("{kind}: {}{path}: {message}", file.display());
    }
}

/// A weights document and a certificate (still as JSON: its readers differ
/// in what they need of it), or the error printed and exit code 2.
fn load_controller(
    controller: &Path,
    certificate: &Path,
) -> Result<(MlpWeights, serde_json::Value), ExitCode> {
    let invalid = |message: String| {
        eprintln!("error: {message}");
        ExitCode::from(INVALID)
    };
    let weights = read_json(controller).map_err(invalid)?;
    let certificate = read_json(certificate).map_err(invalid)?;
    let weights = serde_json::from_value(weights).map_err(|e| {
        invalid(format!(
            "{}: not a weights document: {e}",
            controller.display()
        ))
    })?;
    Ok((weights, certificate))
}

/// The figures of `cbc_transfer::plot` as files in `out`.
fn write_figures(
    job: &Job,
    khat: &Mlp,
    certificate: &Certificate,
    out: &Path,
) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    for figure in plot::figures(job, khat, certificate).map_err(|e| e.to_string())? {
        let path = out.join(figure.file_name);
        std::fs::write(&path, &figure.svg).map_err(|e| format!("{}: {e}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// `plot`: the figures of a controller and its certificate, from files.
pub fn plot(args: PlotArgs) -> ExitCode {
    let job = match load_job(&args.job) {
        Ok(j) => j,
        Err(code) => return code,
    };
    let (weights, certificate) = match load_controller(&args.controller, &args.certificate) {
        Ok(loaded) => loaded,
        Err(code) => return code,
    };
    let certificate: Certificate = match serde_json::from_value(certificate) {
        Ok(c) => c,
        Err(e) => {
            eprintln!(
                "error: {}: not a certificate: {e}",
                args.certificate.display()
            );
            return ExitCode::from(INVALID);
        }
    };
    // Pictures of one controller captioned with another's certificate would mislead.
    if certificate.controller_sha256 != weights.sha256() || certificate.job_sha256 != job.sha256() {
        eprintln!(
            "mismatch: {} is not the certificate of this job and controller (its sha256s differ)",
            args.certificate.display()
        );
        return ExitCode::from(MISMATCH);
    }
    let khat = match Mlp::from_weights(&weights, Some(&job.spec().target.input_set)) {
        Ok(m) if m.input_dim() == job.n() && m.output_dim() == job.m_target() => m,
        _ => {
            eprintln!("error: the controller does not fit the job");
            return ExitCode::from(INVALID);
        }
    };
    match write_figures(&job, &khat, &certificate, &args.out) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(INTERNAL)
        }
    }
}
