//! End-to-end and kernel figures of the engine (docs/design.md §4), printed as a
//! table: `cargo bench --bench engine`. Per case study: wall time to the
//! certificate, training iterations per second, the `E` pass and the local
//! pass in cells (boxes) per second, and peak RSS. The pendulum is also run
//! with the paper's 4×200 network. Figures, not assertions: this machine is
//! shared and noisy. `-- rates` prints the kernels' rates alone, `-- relevance`
//! the relevant-cell counts of the first-order and the box bound, `-- bound`
//! the local pass with and without the affine form (see `bound_forms`),
//! `-- chain-pass` the six-state chain's cell bounds and final pass alone,
//! `-- region-pass job.json controller.json` a fixed network's pass with and
//! without bounding boxes over their part in `S` (see `region_pass`),
//! `-- training` the training step in the four configurations of the
//! PyTorch comparison (2×64 and 4×200, batch 1024 and 4096; also printed
//! first by the full run, not when a case is named), `-- passes` the `E`
//! and local passes at 2×64 and 4×200 with their cost per weight,
//! `-- robustness` each family example's one certification pass against
//! its robustness search (passes, boxes, seconds: the search is to cost at
//! most 5 single passes).

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use cbc_transfer::engine::Barrier;
use cbc_transfer::engine::Certificate;
use cbc_transfer::engine::{
    self, Job, Limits, Mlp, Outcome, RunControl,
    internals::{Certifier, Source, Target, Trainer, constants, robustness, source_check},
};
use rand::{Rng, SeedableRng};

fn job(case: &str, edit: impl FnOnce(&mut serde_json::Value)) -> Job {
    let path = format!("{}/examples/{case}.json", env!("CARGO_MANIFEST_DIR"));
    let mut doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("example")).expect("json");
    edit(&mut doc);
    Job::from_json(&doc, &Limits::default()).expect("valid example")
}

/// Peak resident set size since the last reset, in MiB (Linux).
fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

fn reset_peak_rss() {
    // Writing 5 to clear_refs resets VmHWM to the current RSS.
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// The largest `B(f̂(x,k̂(x))) − B(f(x,k(x)))` over `count` states of `S`
/// (half uniform, half within the outer 3 % of the ellipsoid): what the
/// certified bound bounds, seen from below.
fn sampled_rise(job: &Job, khat: &Mlp, count: usize) -> f64 {
    let Barrier::Quadratic(q) = &job.model().barrier else {
        return f64::NAN;
    };
    let n = job.n();
    let (m, mh) = (job.m_source(), job.m_target());
    let hull = q.sublevel_hull();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut worst = f64::NEG_INFINITY;
    let (mut u, mut f, mut fh) = (vec![0.0; m], vec![0.0; n], vec![0.0; n]);
    for k in 0..count {
        let x: Vec<f64> = if k % 2 == 0 {
            let x: Vec<f64> = (0..n)
                .map(|j| {
                    rng.random_range(
                        hull.lo[j].max(job.state().lo[j])..hull.hi[j].min(job.state().hi[j]),
                    )
                })
                .collect();
            if q.value(&x) > 0.0 {
                continue;
            }
            x
        } else {
            let y: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let yc: Vec<f64> = (0..n).map(|j| y[j] + q.c[j]).collect();
            let scale = (q.r / (q.value(&yc) + q.r)).sqrt() * rng.random_range(0.97..1.0);
            let x: Vec<f64> = (0..n).map(|j| q.c[j] + scale * y[j]).collect();
            if !job.state().contains(&x) {
                continue;
            }
            x
        };
        job.model().controller.eval(&x, &mut u);
        let mut xu = x.clone();
        xu.extend_from_slice(&u);
        job.model().known_source().eval(&xu, &mut f);
        let mut xv = x.clone();
        xv.extend(khat.eval(&x));
        debug_assert_eq!(xv.len(), n + mh);
        let target = job
            .model()
            .target
            .as_ref()
            .and_then(|t| t.single())
            .expect("the benchmarked cases have one known target");
        target.eval(&xv, &mut fh);
        worst = worst.max(q.value(&fh) - q.value(&f));
    }
    worst
}

/// A transfer to its end (panics when cancelled: nothing cancels here).
fn transfer(job: &Job) -> (cbc_transfer::engine::MlpWeights, Box<Certificate>) {
    let cancel = AtomicBool::new(false);
    let control = RunControl::quiet(&cancel);
    match engine::transfer(job, &control).expect("transfer") {
        Outcome::Finished {
            controller,
            certificate,
        } => (controller, certificate),
        Outcome::Cancelled => panic!("not cancelled"),
    }
}

/// `cargo bench --bench engine -- pendulum` measures the pendulum alone: the
/// training table (seconds of CPU before the first case) is printed only by
/// the full run or when a table row is picked (`2x64`, `b1024`).
fn case_filter_given() -> bool {
    let is_table_pick = |a: &str| {
        a.strip_prefix('b')
            .is_some_and(|n| n.parse::<usize>().is_ok())
            || a.split_once('x')
                .is_some_and(|(l, w)| l.parse::<usize>().is_ok() && w.parse::<usize>().is_ok())
    };
    let picks: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    !picks.is_empty() && !picks.iter().any(|a| is_table_pick(a))
}

fn bench(label: &str, job: &Job) {
    // `cargo bench --bench engine -- drone` runs only the cases whose label
    // contains "drone".
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    if !filter.is_empty() && !filter.iter().any(|f| label.contains(f.as_str())) {
        return;
    }
    reset_peak_rss();
    let cancel = AtomicBool::new(false);
    let started = Instant::now();
    let (controller, certificate) = transfer(job);
    let wall = started.elapsed().as_secs_f64();
    let peak = peak_rss_mib();
    let consts = constants::compute(job).expect("constants");
    let source = source_check::check(job, &consts, &|_| {}, &cancel);
    let trainer = Trainer::new(job, &consts, &source);
    let mlp = Mlp::from_weights(&controller, None).expect("weights");
    let t0 = Instant::now();
    trainer.certifier().centre_pass(&mlp, &cancel);
    let e_rate = trainer.certifier().grid.total() as f64 / t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let local = trainer
        .certifier()
        .local_pass(&mlp, false, &cancel, &|_| {});
    let local_s = t1.elapsed().as_secs_f64();
    let (iterations, seconds) = trainer.training_rate(20, 300, f64::INFINITY);
    let rate = iterations as f64 / seconds;
    let rise = sampled_rise(job, &mlp, 1_000_000);
    let tightening = certificate.tightening.unwrap_or_default();
    println!(
        "| {label} | {:?} | {wall:.1} | {} | {rate:.0} | {:.2} | {local_s:.2} ({:.1} M cells/s, {:.0} boxes/s) | {:.3e} | {:.3e} / {:.3e} / {:.3e} | {:.4e} | {} / {} / {} | {rise:.3e} | {:.2} | {:.3e} -> {:.3e}, {} boxes, {:.2} s, {:?} | {} ({:?}) | {peak:.0} |",
        certificate.verdict,
        certificate.training["iterations"],
        e_rate / 1e6,
        trainer.certifier().grid.total() as f64 / local_s / 1e6,
        local.boxes as f64 / local_s,
        certificate.e,
        certificate.bounds.paper,
        certificate.bounds.mismatch,
        certificate.bounds.local.unwrap_or(f64::NAN),
        certificate.eta,
        certificate.cells.total,
        certificate.cells.relevant,
        certificate.cells.refined,
        certificate.bound / rise,
        tightening.before,
        tightening.after,
        tightening.boxes,
        tightening.seconds,
        tightening.stopped,
        local.boxes,
        local.by_depth,
    );
}

/// The six-state chain's exact inverse `v = G·x` as a ReLU network
/// (`G·relu(x) − G·relu(−x)`, with `B̂·G = A − Â + B·gain`): a controller
/// known in closed form, so that its passes can be measured without training.
fn chain6_inverse(job: &Job) -> Mlp {
    let doc = job.spec();
    let matrix = |v: &serde_json::Value| {
        let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).expect("matrix");
        nalgebra::DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
    };
    let doc = serde_json::to_value(doc).expect("spec");
    let (s, t) = (&doc["source"], &doc["target"]);
    let gap = matrix(&s["dynamics"]["linear"]["A"]) - matrix(&t["dynamics"]["linear"]["A"])
        + matrix(&s["dynamics"]["linear"]["B"]) * matrix(&s["controller"]["linear"]["gain"]);
    let bh = matrix(&t["dynamics"]["linear"]["B"]);
    let g = bh.pseudo_inverse(1e-14).expect("pseudo-inverse") * gap;
    let rows: Vec<Vec<f64>> = (0..g.nrows())
        .map(|k| (0..g.ncols()).map(|j| g[(k, j)]).collect())
        .collect();
    linear_relu_network(&rows, &t["input_set"])
}

/// `v = G·x` as a ReLU network `G·relu(x) − G·relu(−x)` clamped to
/// `output_bounds`: the closed-form controllers the benchmark measures.
fn linear_relu_network(g: &[Vec<f64>], output_bounds: &serde_json::Value) -> Mlp {
    let n = g[0].len();
    let first: Vec<Vec<f64>> = (0..2 * n)
        .map(|i| {
            (0..n)
                .map(|j| match (i % n == j, i < n) {
                    (false, _) => 0.0,
                    (true, true) => 1.0,
                    (true, false) => -1.0,
                })
                .collect()
        })
        .collect();
    let second: Vec<Vec<f64>> = g
        .iter()
        .map(|row| {
            (0..2 * n)
                .map(|i| if i < n { row[i] } else { -row[i - n] })
                .collect()
        })
        .collect();
    let weights = serde_json::from_value(serde_json::json!({
        "input_dim": n, "output_dim": g.len(), "activation": "relu",
        "layers": [
            {"weights": first, "biases": vec![0.0; 2 * n]},
            {"weights": second, "biases": vec![0.0; g.len()]},
        ],
        "output_bounds": output_bounds,
    }))
    .expect("weights");
    Mlp::from_weights(&weights, None).expect("network")
}

/// The cart-pole's exact inverse `v = clamp(k(x)/0.8, Û)` (examples/gen_cartpole.rs)
/// as a ReLU network (`g·relu(x) − g·relu(−x)`): measured without training.
fn cartpole_inverse(job: &Job) -> Mlp {
    let doc = serde_json::to_value(job.spec()).expect("spec");
    let gain: Vec<f64> =
        serde_json::from_value(doc["source"]["controller"]["linear"]["gain"][0].clone())
            .expect("gain");
    let g: Vec<f64> = gain.iter().map(|k| k / 0.8).collect();
    linear_relu_network(&[g], &doc["target"]["input_set"])
}

/// Peak RSS of a job's passes at two grid sizes per dimension (`cargo bench
/// --bench engine -- memory`): the 2-D pendulum and the 4-D drone trained
/// and certified, the 4-D cart-pole's and the 6-D chain's exact inverses
/// certified (no training; the source check runs, adaptive for the
/// cart-pole). What the passes hold must not grow with the cells.
fn memory() {
    println!(
        "| case | n | eps | cells | relevant | iterations | boxes | bisections | verdict | wall s | peak RSS MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let cases = [
        ("pendulum", 0.0009),
        ("pendulum", 0.00045),
        ("drone", 0.2),
        ("drone", 0.1),
        ("chain6", 0.25),
        ("chain6", 0.2),
        ("cartpole", 0.05),
        ("cartpole", 0.025),
    ];
    for (case, eps) in cases {
        let job = job(case, |d| d["eps"] = serde_json::json!(eps));
        reset_peak_rss();
        let started = Instant::now();
        let inverse = match case {
            "chain6" => Some(chain6_inverse(&job)),
            "cartpole" => Some(cartpole_inverse(&job)),
            _ => None,
        };
        let certificate = if let Some(inverse) = inverse {
            let cancel = AtomicBool::new(false);
            let consts = constants::compute(&job).expect("constants");
            let source = source_check::check(&job, &consts, &|_| {}, &cancel);
            Trainer::new(&job, &consts, &source).certificate(
                &inverse,
                serde_json::json!({}),
                &cancel,
            )
        } else {
            *transfer(&job).1
        };
        println!(
            "| {case} | {} | {eps} | {} | {} | {} | {} | {} | {:?} | {:.1} | {:.0} |",
            job.n(),
            certificate.cells.total,
            certificate.cells.relevant,
            certificate.training["iterations"].as_u64().unwrap_or(0),
            certificate.cells.boxes_evaluated,
            certificate.cells.refined,
            certificate.verdict,
            started.elapsed().as_secs_f64(),
            peak_rss_mib()
        );
    }
}

/// Training iterations per second alone, per case (`cargo bench --bench
/// engine -- rates`): the quick figure while tuning the training step.
fn rates() {
    for case in ["dc-motor", "pendulum", "drone"] {
        let job = job(case, |_| {});
        let consts = constants::compute(&job).expect("constants");
        let cancel = AtomicBool::new(false);
        let source = source_check::check(&job, &consts, &|_| {}, &cancel);
        let trainer = Trainer::new(&job, &consts, &source);
        let (iterations, seconds) = trainer.training_rate(50, 1000, f64::INFINITY);
        println!("{case}: {:.0} it/s", iterations as f64 / seconds);
    }
}

/// The training step alone in the PyTorch peer's four configurations
/// (`cargo bench --bench engine -- training [2x64|4x200] [b1024|b4096] [N]`):
/// the pendulum from a random start, Adam at 10⁻³, f32, the engine's threads;
/// 20 steps of warm-up, then steps for 5 s (or exactly `N`, for instruction
/// counts under callgrind). Prints it/s and samples/s per configuration,
/// and the CPU time per step of both threads (over the warm-up too): on a
/// loaded machine the wall-clock rate is noise, the CPU time much less.
fn training_table() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let fixed = args.iter().find_map(|a| a.parse::<u64>().ok());
    let wanted = |label: &str| {
        let picks: Vec<&String> = args
            .iter()
            .filter(|a| a.starts_with('b') || a.contains('x'))
            .collect();
        picks
            .iter()
            .all(|p| label.split(' ').any(|part| part == p.as_str()))
    };
    println!("| network | batch | iterations | s | it/s | samples/s | CPU ms per step |");
    println!("|---|---|---|---|---|---|---|");
    for hidden in [vec![64, 64], vec![200; 4]] {
        for batch in [1024usize, 4096] {
            let name = format!("{}x{}", hidden.len(), hidden[0]);
            if !wanted(&format!("{name} b{batch}")) {
                continue;
            }
            let job = job("pendulum", |d| {
                d["network"] = serde_json::json!({ "hidden": hidden });
                d["training"] = serde_json::json!({
                    "batch_size": batch, "learning_rate": 1e-3, "warm_start": "none"
                });
                // The steps do not use the source check's report: a coarse
                // grid keeps the set-up short (under callgrind too).
                d["source_check"]["eps"] = serde_json::json!(0.01);
            });
            let consts = constants::compute(&job).expect("constants");
            let cancel = AtomicBool::new(false);
            let source = source_check::check(&job, &consts, &|_| {}, &cancel);
            let trainer = Trainer::new(&job, &consts, &source);
            let (warmup, limit, seconds) = match fixed {
                Some(n) => (0, n, f64::INFINITY),
                None => (20, u64::MAX, 5.0),
            };
            let cpu = cpu_seconds();
            let (done, secs) = trainer.training_rate(warmup, limit, seconds);
            let cpu_ms = (cpu_seconds() - cpu) * 1e3 / (done + warmup).max(1) as f64;
            let rate = done as f64 / secs;
            println!(
                "| {name} | {batch} | {done} | {secs:.2} | {rate:.1} | {:.0} | {cpu_ms:.3} |",
                rate * batch as f64
            );
        }
    }
}

/// CPU seconds of this process so far (all threads): load on a shared
/// machine stretches wall time, far less the work the process does.
fn cpu_seconds() -> f64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage fills the struct it is given.
    let usage = unsafe {
        libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr());
        usage.assume_init()
    };
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    secs(usage.ru_utime) + secs(usage.ru_stime)
}

/// The `E` pass and the full local pass of the pendulum at 2×64 and at the
/// paper's 4×200 (`cargo bench --bench engine -- passes [iterations]`), on
/// the warm start trained on for 200 steps (or `iterations`): cells/s,
/// boxes/s, and the cost per box and weight, in wall and CPU time.
fn passes() {
    let iterations = std::env::args()
        .find_map(|a| a.parse::<u64>().ok())
        .unwrap_or(200);
    println!(
        "| network | weights | E pass s (CPU s) | cells/s | relevant cells/s | ns CPU per relevant cell and weight | local pass s (CPU s) | boxes | boxes/s | ns CPU per box and weight |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for hidden in [vec![64, 64], vec![200; 4]] {
        let job = job("pendulum", |d| {
            d["network"] = serde_json::json!({ "hidden": hidden });
        });
        let cancel = AtomicBool::new(false);
        let consts = constants::compute(&job).expect("constants");
        let source = source_check::check(&job, &consts, &|_| {}, &cancel);
        let trainer = Trainer::new(&job, &consts, &source);
        let mlp = trainer.train_plain(iterations);
        let weights: usize = mlp.layers().iter().map(|l| l.rows * (l.cols + 1)).sum();
        let cert = trainer.certifier();
        let (t0, c0) = (Instant::now(), cpu_seconds());
        let centre = cert.centre_pass(&mlp, &cancel);
        let (e_s, e_cpu) = (t0.elapsed().as_secs_f64(), cpu_seconds() - c0);
        let (t1, c1) = (Instant::now(), cpu_seconds());
        let local = cert.local_pass(&mlp, false, &cancel, &|_| {});
        let (l_s, l_cpu) = (t1.elapsed().as_secs_f64(), cpu_seconds() - c1);
        println!(
            "| {}x{} | {weights} | {e_s:.2} ({e_cpu:.2}) | {:.3e} | {:.3e} | {:.3} | {l_s:.2} ({l_cpu:.2}) | {} | {:.3e} | {:.3} |",
            hidden.len(),
            hidden[0],
            cert.grid.total() as f64 / e_s,
            centre.relevant as f64 / e_s,
            e_cpu * 1e9 / centre.relevant as f64 / weights as f64,
            local.boxes,
            local.boxes as f64 / l_s,
            l_cpu * 1e9 / local.boxes as f64 / weights as f64,
        );
    }
}

/// Per family example, the controller its job trains (the search left off),
/// then one pass as the robustness search makes it (the family's constants
/// and the local pass stopping at a failure, at scale 1) against the whole
/// search on the same controller: passes, boxes and seconds (wall and CPU),
/// and the ratios the at-most-5× claim is about. Meaningful idle only.
fn robustness_cost() {
    println!(
        "| family | verdict | one pass s (CPU s) | boxes | search passes (scales) | search boxes | search s (CPU s) | search ÷ pass, s / CPU s / boxes |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for case in ["dc-motor-family", "pendulum-family"] {
        let job = job(case, |d| {
            d["certification"]["robustness"] = serde_json::json!(false)
        });
        let (controller, certificate) = transfer(&job);
        let mlp = Mlp::from_weights(&controller, None).expect("weights");
        let cancel = AtomicBool::new(false);
        let model = job.model();
        let family = model.target.as_ref().expect("a known family");
        let (t0, c0) = (Instant::now(), cpu_seconds());
        let target = Target::Known(family);
        let source = Source::of(model, None);
        let consts = constants::compute_for(
            &job,
            (&source, &target),
            model.disturbance.as_ref(),
            &cancel,
        )
        .expect("the family's constants");
        let cert = Certifier::for_family(&job, &consts, target, model.disturbance.clone());
        let pass = cert.local_pass(&mlp, true, &cancel, &|_| {});
        let (pass_s, pass_cpu) = (t0.elapsed().as_secs_f64(), cpu_seconds() - c0);
        let certified = certificate.verdict == engine::Verdict::Certified;
        let (t1, c1) = (Instant::now(), cpu_seconds());
        let search = robustness::search(&job, &mlp, certified, &cancel);
        let (search_s, search_cpu) = (t1.elapsed().as_secs_f64(), cpu_seconds() - c1);
        let boxes: u64 = search.passes.iter().map(|p| p.boxes).sum();
        let scales: Vec<String> = search
            .passes
            .iter()
            .map(|p| format!("{}", p.scale))
            .collect();
        println!(
            "| {case} | {:?} | {pass_s:.2} ({pass_cpu:.2}) | {} | {} ({}) | {boxes} | {search_s:.2} ({search_cpu:.2}) | {:.2} / {:.2} / {:.2} |",
            certificate.verdict,
            pass.boxes,
            search.passes.len(),
            scales.join(", "),
            search_s / pass_s,
            search_cpu / pass_cpu,
            boxes as f64 / pass.boxes as f64,
        );
        println!("  {}: {}", case, search.statement);
    }
}

/// Relevant cells of each case's ε grid by the first-order lower bound of
/// `B` and by the box bound the engine uses (`Quadratic::lower_bound_on_box`,
/// which decides as the box QP does): the first-order test's over-count.
fn relevance() {
    println!(
        "| case | cells | relevant, first-order | relevant, box bound | over-count | s first-order / box |"
    );
    println!("|---|---|---|---|---|---|");
    for case in ["dc-motor", "pendulum", "drone"] {
        let job = job(case, |_| {});
        let Barrier::Quadratic(q) = &job.model().barrier else {
            continue;
        };
        let grid = cbc_transfer::engine::internals::Grid::new(job.state(), job.spec().eps);
        let radius = grid.radius();
        let count = |box_bound: bool| {
            let started = Instant::now();
            let counts = grid.par_chunks(|range| {
                let mut g = vec![0.0; job.n()];
                let mut count = 0u64;
                grid.for_each_center(range, |_, c| {
                    let lower = if box_bound {
                        q.lower_bound_on_box(c, &radius, &mut g)
                    } else {
                        q.lower_bound_near(c, &radius, &mut g)
                    };
                    count += u64::from(lower.is_nan() || lower <= 0.0);
                });
                count
            });
            (
                counts.into_iter().sum::<u64>(),
                started.elapsed().as_secs_f64(),
            )
        };
        let (first, t_first) = count(false);
        let (exact, t_exact) = count(true);
        println!(
            "| {case} | {} | {first} | {exact} | {:.2} % | {t_first:.2} / {t_exact:.2} |",
            grid.total(),
            100.0 * (first as f64 / exact as f64 - 1.0)
        );
    }
}

/// The affine form's gain (`cargo bench --bench engine -- bound [job.json …]`):
/// per case, the transfer as it runs (verdict and tightening time, bound ÷
/// sampled supremum), then on the network it certified the final local
/// pass and tightening twice in the same run: with the mean-value form
/// alone (the bound before the affine form) and with both.
fn bound_forms() {
    println!(
        "| case | verdict | wall s | tightening s | bound ÷ sampled | form | local pass s | boxes | failed leaves | local bound | tightening s (boxes) | tightened ÷ sampled |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let extra = std::env::args().skip(1).filter(|a| a.ends_with(".json"));
    let cases: Vec<(String, Job)> = ["dc-motor", "pendulum", "drone"]
        .into_iter()
        .map(|c| (c.to_string(), job(c, |_| {})))
        .chain(extra.map(|path| {
            let doc = serde_json::from_str(&std::fs::read_to_string(&path).expect("job file"))
                .expect("json");
            (
                path,
                Job::from_json(&doc, &Limits::default()).expect("valid job"),
            )
        }))
        .collect();
    for (label, job) in &cases {
        bound_forms_of(label, job);
    }
}

fn bound_forms_of(label: &str, job: &Job) {
    let cancel = AtomicBool::new(false);
    let control = RunControl::quiet(&cancel);
    let started = Instant::now();
    let outcome = engine::transfer(job, &control).expect("transfer");
    let wall = started.elapsed().as_secs_f64();
    let Outcome::Finished {
        controller,
        certificate,
    } = outcome
    else {
        panic!("not cancelled")
    };
    let mlp = Mlp::from_weights(&controller, None).expect("weights");
    let rise = sampled_rise(job, &mlp, 1_000_000);
    let tightening = certificate.tightening.unwrap_or_default();
    let consts = constants::compute(job).expect("constants");
    for form in ["mean value", "mean value + affine"] {
        let certifier = Certifier::new(job, &consts);
        let certifier = if form == "mean value" {
            certifier.mean_value_only()
        } else {
            certifier
        };
        let t0 = Instant::now();
        let mut local = certifier.local_pass(&mlp, false, &cancel, &|_| {});
        let local_s = t0.elapsed().as_secs_f64();
        let before = local.max_bound.get();
        let t = certifier.tighten(&mlp, &mut local, &cancel);
        println!(
            "| {label} | {:?} | {wall:.1} | {:.2} | {:.2} | {form} | {local_s:.2} | {} | {} | {before:.3e} | {:.2} ({}) | {:.2} |",
            certificate.verdict,
            tightening.seconds,
            certificate.bound / rise,
            local.boxes,
            local.failed,
            t.seconds,
            t.boxes,
            local.max_bound.get() / rise,
        );
    }
}

/// The work of a fixed network's local pass with and without bounding
/// boxes over their part in `S` (`cargo bench --bench engine -- region-pass
/// job.json controller.json [stride]`): every `stride`-th top-level block
/// (64 by default) of the pass, full split budget, no stop at a failure.
/// Counts, not times, are what to compare on a shared machine.
fn region_pass() {
    let args: Vec<String> = std::env::args().collect();
    let mut files = args.iter().filter(|a| a.ends_with(".json"));
    let (job_path, weights_path) = (files.next(), files.next());
    let (Some(job_path), Some(weights_path)) = (job_path, weights_path) else {
        panic!("usage: region-pass job.json controller.json [stride]");
    };
    let stride = args
        .iter()
        .find_map(|a| a.parse::<u64>().ok())
        .unwrap_or(64);
    let doc =
        serde_json::from_str(&std::fs::read_to_string(job_path).expect("job file")).expect("json");
    let job = Job::from_json(&doc, &Limits::default()).expect("valid job");
    let text = std::fs::read_to_string(weights_path).expect("weights file");
    let mlp = Mlp::from_weights(&serde_json::from_str(&text).expect("weights"), None).expect("mlp");
    let consts = constants::compute(&job).expect("constants");
    let cancel = AtomicBool::new(false);
    let total = Certifier::new(&job, &consts)
        .shard_plan(&mlp)
        .last()
        .map_or(0, |s| s.blocks.end);
    println!("{job_path}: {total} top-level blocks, every {stride}th");
    println!("| bounded over | boxes | bisections | failed | bound ÷ eta | by depth | s |");
    println!("|---|---|---|---|---|---|---|");
    for shrink in [false, true] {
        let certifier = Certifier::new(&job, &consts);
        let certifier = if shrink {
            certifier
        } else {
            certifier.without_shrinking()
        };
        let started = Instant::now();
        let (mut boxes, mut refined, mut failed) = (0, 0, 0);
        let (mut bound, mut by_depth) = (0.0f64, Vec::new());
        for first in (0..total).step_by(stride as usize) {
            let shard = engine::Shard {
                number: 0,
                blocks: first..first + 1,
                budget: u64::MAX,
            };
            let r = certifier.certify_shard(&mlp, &shard, false, &cancel);
            (boxes, refined, failed) = (boxes + r.boxes, refined + r.refined, failed + r.failed);
            bound = bound.max(r.max_bound.get());
            by_depth.resize(by_depth.len().max(r.by_depth.len()), 0);
            for (d, k) in r.by_depth.iter().enumerate() {
                by_depth[d] += k;
            }
        }
        println!(
            "| {} | {boxes} | {refined} | {failed} | {:.3} | {by_depth:?} | {:.1} |",
            if shrink {
                "box around box ∩ S"
            } else {
                "box"
            },
            bound / job.spec().barrier.eta,
            started.elapsed().as_secs_f64()
        );
    }
}

/// The six-state chain's final local pass alone, on a network of plain
/// training steps from a random start (`warm_start: none`; `cargo bench
/// --bench engine -- chain-pass [iterations] [weights.json]`, 2 500
/// iterations by default; a weights file is read when it exists, else
/// written): sampled cells' bounds with the mean-value form alone, with the
/// affine form, and with the backward form too (the default), then with all
/// three the pass's time, boxes per bisection depth, how many the affine and
/// the backward form decided, its bound against η, and tightening.
fn chain_pass() {
    let args: Vec<String> = std::env::args().collect();
    let iterations = args
        .iter()
        .find_map(|a| a.parse::<u64>().ok())
        .unwrap_or(2500);
    let cache = args.iter().find(|a| a.ends_with(".json"));
    // A random start: the affine warm start (docs/design.md §1.7) leaves
    // almost no relaxation error, which is what this pass measures.
    let job = job("chain6", |d| {
        d["training"] = serde_json::json!({"warm_start": "none"});
    });
    let cancel = AtomicBool::new(false);
    let consts = constants::compute(&job).expect("constants");
    let source = source_check::check(&job, &consts, &|_| {}, &cancel);
    let trainer = Trainer::new(&job, &consts, &source);
    let started = Instant::now();
    let mlp = match cache.and_then(|p| std::fs::read_to_string(p).ok()) {
        Some(text) => {
            Mlp::from_weights(&serde_json::from_str(&text).expect("weights"), None).expect("mlp")
        }
        None => {
            let mlp = trainer.train_plain(iterations);
            if let Some(path) = cache {
                let text = serde_json::to_string(&mlp.to_weights()).expect("json");
                std::fs::write(path, text).expect("write weights");
            }
            mlp
        }
    };
    let train_s = started.elapsed().as_secs_f64();
    for form in [
        "mean value",
        "mean value + affine",
        "mean value + affine + backward",
    ] {
        let cert = Certifier::new(&job, &consts);
        let cert = match form {
            "mean value" => cert.mean_value_only(),
            "mean value + affine" => cert.without_backward(),
            _ => cert,
        };
        println!("{form}:");
        cell_bounds(&job, &cert, &mlp);
    }
    reset_peak_rss();
    let t0 = Instant::now();
    let cert = trainer.certifier();
    let mut local = cert.local_pass(&mlp, false, &cancel, &|_| {});
    let pass_s = t0.elapsed().as_secs_f64();
    println!(
        "chain6: training {train_s:.1} s ({iterations} it), local pass {pass_s:.1} s: {} boxes, {} bisections, {} failed ({} at the centre, budget spent: {}), affine decided {}, backward decided {}, bound {:.4e} vs eta {:.4e}",
        local.boxes,
        local.refined,
        local.failed,
        local.failed_at_centre,
        local.budget_exhausted,
        local.affine_decided,
        local.backward_decided,
        local.max_bound.get(),
        job.spec().barrier.eta,
    );
    println!("boxes by depth: {:?}", local.by_depth);
    if local.failed == 0 {
        let t = cert.tighten(&mlp, &mut local, &cancel);
        println!(
            "tightening {:.4e} -> {:.4e}, {} boxes, {:.1} s, {:?}",
            t.before, t.after, t.boxes, t.seconds, t.stopped
        );
    }
    println!(
        "sampled rise {:.4e}, peak RSS {:.0} MiB",
        sampled_rise(&job, &mlp, 1_000_000),
        peak_rss_mib()
    );
}

/// Bounds ÷ η of 2 000 sampled cells, as they are and halved along every
/// coordinate at once: how much of the grid passes before bisection.
fn cell_bounds(job: &Job, cert: &Certifier, mlp: &Mlp) {
    let eta = job.spec().barrier.eta;
    let n = job.n();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let cells = cert.sample_cells(2000, &mut rng);
    let mut c = vec![0.0; n];
    let (mut whole, mut halves) = (Vec::new(), Vec::new());
    for cell in cells {
        cert.grid.center(cell, &mut c);
        let b = cbc_transfer::engine::BoxN {
            lo: (0..n).map(|j| c[j] - 0.5 * cert.grid.h[j]).collect(),
            hi: (0..n).map(|j| c[j] + 0.5 * cert.grid.h[j]).collect(),
        };
        let of = |b: &cbc_transfer::engine::BoxN| {
            let bb = cert.box_bound(mlp, b);
            bb.global.min(bb.gradient) / eta
        };
        whole.push(of(&b));
        let worst = (0..1u32 << n)
            .map(|mask| {
                let sub = cbc_transfer::engine::BoxN {
                    lo: (0..n)
                        .map(|j| if mask >> j & 1 == 0 { b.lo[j] } else { c[j] })
                        .collect(),
                    hi: (0..n)
                        .map(|j| if mask >> j & 1 == 0 { c[j] } else { b.hi[j] })
                        .collect(),
                };
                of(&sub)
            })
            .fold(0.0, f64::max);
        halves.push(worst);
    }
    for (label, v) in [
        ("cells", &mut whole),
        ("halved cells (worst of 64)", &mut halves),
    ] {
        v.sort_by(f64::total_cmp);
        let pass = v.iter().filter(|x| **x < 0.97).count();
        println!(
            "{label}: bound/eta median {:.2}, 90 % {:.2}, max {:.2}; {pass} of {} below 0.97",
            v[v.len() / 2],
            v[v.len() * 9 / 10],
            v[v.len() - 1],
            v.len()
        );
    }
}

fn main() {
    if std::env::args().any(|a| a == "chain-pass") {
        chain_pass();
        return;
    }
    if std::env::args().any(|a| a == "training") {
        training_table();
        return;
    }
    if std::env::args().any(|a| a == "passes") {
        passes();
        return;
    }
    if std::env::args().any(|a| a == "robustness") {
        robustness_cost();
        return;
    }
    if std::env::args().any(|a| a == "rates") {
        rates();
        return;
    }
    if std::env::args().any(|a| a == "relevance") {
        relevance();
        return;
    }
    if std::env::args().any(|a| a == "bound") {
        bound_forms();
        return;
    }
    if std::env::args().any(|a| a == "region-pass") {
        region_pass();
        return;
    }
    if std::env::args().any(|a| a == "memory") {
        memory();
        return;
    }
    println!(
        "machine: {} cores; {}",
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1),
        std::fs::read_to_string("/proc/cpuinfo")
            .unwrap_or_default()
            .lines()
            .find(|l| l.starts_with("model name"))
            .unwrap_or("cpu: unknown")
    );
    if !case_filter_given() {
        training_table();
    }
    println!(
        "| case | verdict | wall s | iterations | train it/s | E pass M cells/s | local pass s (rate) | E | paper / mismatch / local | eta | cells total / relevant / refined | sampled max B(f̂) − B(f) | tightness (bound ÷ sampled) | tightening | local pass boxes (by bisection depth) | peak RSS MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    bench("dc-motor", &job("dc-motor", |_| {}));
    bench("pendulum", &job("pendulum", |_| {}));
    bench("drone", &job("drone", |_| {}));
    // The warm start certifies the three cases at iteration 0; without it
    // training and the local pass's refinement do the work, which is what
    // these rows measure.
    for case in ["pendulum", "drone"] {
        bench(
            &format!("{case}, no warm start"),
            &job(case, |d| {
                d["training"]["warm_start"] = serde_json::json!("none")
            }),
        );
    }
    // The six-state chain (examples/gen_chain6.rs) on a bounded budget: where
    // the bound stops it, the row says so (verdict, bound against eta).
    bench(
        "chain6 (budget 300 s)",
        &job("chain6", |d| {
            d["training"] = serde_json::json!({"time_limit_s": 300.0});
        }),
    );
    // The four-state nonlinear cart-pole (examples/gen_cartpole.rs) on a
    // bounded budget, like the chain.
    bench(
        "cartpole (budget 300 s)",
        &job("cartpole", |d| {
            d["training"] = serde_json::json!({"time_limit_s": 300.0});
        }),
    );
    // Its cubic actuator (the generator's second output): the exact inverse
    // is not affine, so training has to go beyond the warm start.
    bench(
        "cartpole-cubic (budget 300 s)",
        &job("cartpole-cubic", |d| {
            d["training"] = serde_json::json!({"time_limit_s": 300.0});
        }),
    );
    // The six-state nonlinear quadrotor (examples/gen_quadrotor.py): the
    // exact inverse is a square root; its tilted variant cannot be matched.
    for case in ["quadrotor", "quadrotor-tilted"] {
        bench(
            &format!("{case} (budget 300 s)"),
            &job(case, |d| {
                d["training"] = serde_json::json!({"time_limit_s": 300.0});
            }),
        );
    }
    // The paper's network on a bounded budget: a figure, not a promise.
    bench(
        "pendulum 4×200 (budget 120 s)",
        &job("pendulum", |d| {
            d["network"] = serde_json::json!({"hidden": [200, 200, 200, 200]});
            d["training"] = serde_json::json!({"time_limit_s": 120.0});
        }),
    );
}
