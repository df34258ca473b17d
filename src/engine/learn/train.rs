//! Algorithm 1 of the paper, made sound: train `k̂` on the MSE of
//! `d(x) = f(x,k(x)) − f̂(x,k̂(x))` over mini-batches of relevant cell centres,
//! and every `check_every` iterations try to certify — on a sample first,
//! fully when the sample may pass. Stops at the first certified network, at
//! the iteration or time budget, or on cancel; keeps the best network.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::engine::expr::Scratch as ExprScratch;
use crate::engine::learn::inverse::{self, InverseData};
use crate::engine::learn::members;
use crate::engine::learn::run::{
    BestSoFar, Checkpoint, KeptSourceReport, Outcome, Phase, Progress, RunControl,
};
use crate::engine::learn::warm_start;
use crate::engine::model::family::Family;
use crate::engine::model::family::FamilyInfo;
use crate::engine::model::job::Job;
use crate::engine::model::simulator::SimulatorStats;
use crate::engine::model::spec::{FamilyLoss, MethodSpec, WarmStart};
use crate::engine::model::system::Barrier;
use crate::engine::nn::mlp::Mlp;
use crate::engine::nn::network::{Adam, Network, Workspace};
use crate::engine::num::bound::Bound;
use crate::engine::num::sets::BoxN;
use crate::engine::verify::certificate::{
    Bounds, Cells, Certificate, FamilyReport, Irreducible, NextStates, SimulationEffort, Verdict,
    WorstCell,
};
use crate::engine::verify::certify::{CentrePass, Certifier, GlobalBounds, LocalResult};
use crate::engine::verify::constants::Constants;
use crate::engine::verify::history::{self, HistoryPoint};
use crate::engine::verify::shard::ShardRunner;
use crate::engine::verify::source_check::SourceReport;
use crate::engine::verify::target::Target;
use crate::engine::verify::{family, robustness};

/// Cells in the sample a certificate check starts with.
const SAMPLE_CELLS: usize = 1024;
/// A full local pass is tried before the last check only when the sample
/// predicts that it needs at most this fraction of the split budget: a
/// network that passes the sample only after heavy refinement would run the
/// full pass into its budget, and training on is cheaper.
const PREDICTED_BUDGET_SHARE: f64 = 0.75;

/// Checks in a row that must bring no progress before training stops early
/// (see [`stalled`]), and what counts as progress: the training loss or the
/// sample's bound below this fraction of its best value before them.
const STALL_CHECKS: usize = 4;
const PROGRESS: f64 = 0.95;

/// Whether the last [`STALL_CHECKS`] certificate checks (loss, bound)
/// lowered neither the loss nor the bound by 5 % below the best of the
/// checks before them: more training then only burns the budget, and the run
/// ends with the best network's honest verdict. Needs twice as many checks,
/// so a run is never stopped before it has had a chance to learn.
fn stalled(checks: &[(f64, f64)]) -> bool {
    if checks.len() < 2 * STALL_CHECKS {
        return false;
    }
    let (before, recent) = checks.split_at(checks.len() - STALL_CHECKS);
    let best = |part: &[(f64, f64)], pick: fn(&(f64, f64)) -> f64| {
        part.iter().map(pick).fold(f64::INFINITY, f64::min)
    };
    let fell = |pick: fn(&(f64, f64)) -> f64| best(recent, pick) < PROGRESS * best(before, pick);
    !(fell(|c| c.0) || fell(|c| c.1))
}

/// Buffers of one half of a mini-batch (each half runs on its own core),
/// sized once: a step allocates no batch-sized memory.
struct Half {
    xs: Vec<f32>,
    targets: Vec<f32>,
    v: Vec<f32>,
    dv: Vec<f32>,
    /// `x`, `v`, then a family's parameters (one member per element).
    cols: Vec<Vec<f32>>,
    fh: Vec<Vec<f32>>,
    ju: Vec<Vec<f32>>,
    /// Every member set's `fh` and `ju` (a family only).
    members: members::Members,
    /// One centre and its source input `[x; k(x)]`, then the batch's as
    /// columns and their source next states `f(x, k(x))`.
    point: Vec<f64>,
    xu: Vec<Vec<f64>>,
    f: Vec<Vec<f64>>,
    ws: Workspace,
    expr: ExprScratch<f32>,
    expr64: ExprScratch<f64>,
}

impl Half {
    fn new((n, m, mh, p): (usize, usize, usize, usize), size: usize) -> Half {
        Half {
            xs: vec![0.0; n * size],
            targets: vec![0.0; n * size],
            v: vec![0.0; mh * size],
            dv: vec![0.0; mh * size],
            cols: vec![vec![0.0; size]; n + mh + p],
            fh: vec![vec![0.0; size]; n],
            ju: vec![vec![0.0; size]; n * mh],
            members: members::Members::default(),
            point: vec![0.0; n + m],
            xu: vec![vec![0.0; size]; n + m],
            f: vec![vec![0.0; size]; n],
            ws: Workspace::default(),
            expr: ExprScratch::default(),
            expr64: ExprScratch::default(),
        }
    }
}

/// Per-iteration buffers of the loss and its gradient: the batch is split
/// in two halves evaluated in parallel, and Adam sums their gradients.
struct Batch {
    halves: [Half; 2],
}

impl Batch {
    /// Halves for `n` states, `m` source and `mh` target inputs and `p`
    /// family parameters.
    fn new(dims: (usize, usize, usize, usize), size: usize) -> Batch {
        let half = size.div_ceil(2);
        Batch {
            halves: [Half::new(dims, half), Half::new(dims, half)],
        }
    }

    /// One Adam step on the gradient of the last [`Trainer::loss_and_grad`].
    fn step(&self, net: &mut Network, adam: &mut Adam) {
        let [h0, h1] = &self.halves;
        adam.step(&mut net.params, &h0.ws.grad, &h1.ws.grad);
    }
}

/// The outcome of one certificate check; a certified check keeps its
/// complete passes so that the certificate need not repeat them.
struct Check {
    bound: Bound,
    e: f64,
    certified: bool,
    passes: Option<(CentrePass, LocalResult)>,
}

pub struct Trainer<'a> {
    job: &'a Job,
    cert: Certifier<'a>,
    source: &'a SourceReport,
    /// The number of relevant ε cells, counted at the first check.
    relevant: std::sync::OnceLock<u64>,
    /// For a simulated target: the regression data `k̂` is fitted to.
    inverse: std::sync::OnceLock<InverseData>,
    /// For a family: what no controller removes (docs/design.md §9.3).
    irreducible: std::sync::OnceLock<Option<Irreducible>>,
}

impl<'a> Trainer<'a> {
    pub fn new(job: &'a Job, consts: &'a Constants, source: &'a SourceReport) -> Trainer<'a> {
        Self::with_target(job, consts, source, Target::of_job(job.model()))
    }

    pub fn with_target(
        job: &'a Job,
        consts: &'a Constants,
        source: &'a SourceReport,
        target: Target<'a>,
    ) -> Trainer<'a> {
        Trainer {
            job,
            cert: Certifier::with_target(job, consts, target),
            source,
            relevant: std::sync::OnceLock::new(),
            inverse: std::sync::OnceLock::new(),
            irreducible: std::sync::OnceLock::new(),
        }
    }

    /// The family's irreducible mismatch, computed at first use (`None`
    /// for one plant without a disturbance, or a simulated target).
    pub fn irreducible(&self) -> Option<&Irreducible> {
        self.irreducible
            .get_or_init(|| family::irreducible(self.job, &self.cert, self.cert.disturbance()))
            .as_ref()
    }

    /// The family section of the certificate: Θ and `W`, the irreducible
    /// mismatch and, when the job asks, the robustness search.
    fn family_report(
        &self,
        mlp: &Mlp,
        certified: bool,
        cancel: &AtomicBool,
    ) -> Option<FamilyReport> {
        let model = self.job.model();
        let info = FamilyInfo::new(model.target.as_ref(), model.disturbance.as_ref());
        if info.is_single() {
            return None;
        }
        let robustness = self
            .job
            .spec()
            .certification
            .robustness
            .then(|| robustness::search(self.job, mlp, certified, cancel));
        Some(FamilyReport {
            family: info,
            irreducible: self.irreducible().cloned(),
            robustness,
        })
    }

    /// Run the full local passes through `runner` (see `verify::shard`).
    pub fn with_shards(mut self, runner: Option<&'a dyn ShardRunner>) -> Trainer<'a> {
        self.cert = self.cert.with_shards(runner);
        self
    }

    /// The count is kept once complete; a cancelled count is not kept (the
    /// run ends at its next poll of the flag) and reads as all cells.
    fn relevant_cells(&self, cancel: &AtomicBool) -> u64 {
        if let Some(&count) = self.relevant.get() {
            return count;
        }
        match self.cert.count_relevant(cancel) {
            Some(count) => *self.relevant.get_or_init(|| count),
            None => self.cert.grid.total(),
        }
    }

    /// One mini-batch: each half samples its relevant centres (from its own
    /// generator, seeded from `rng`, so the batch depends only on the seed)
    /// and computes its loss and gradient on its own core, with `∂f̂/∂v` by
    /// forward mode. Returns the mean loss.
    fn loss_and_grad(
        &self,
        net: &Network,
        rng: &mut ChaCha8Rng,
        bt: &mut Batch,
        size: usize,
    ) -> f64 {
        let seeds: [u64; 2] = [rng.random(), rng.random()];
        let sizes = [size / 2, size - size / 2];
        let [h0, h1] = &mut bt.halves;
        let half = |k: usize, h: &mut Half| {
            let mut rng = ChaCha8Rng::seed_from_u64(seeds[k]);
            match self.cert.target.known() {
                Some(target) => {
                    let cells = self.cert.sample_cells(sizes[k], &mut rng);
                    let sets = members::sets(target, cells.len(), &mut rng);
                    self.half_loss(net, (target, &sets), &cells, size, h)
                }
                None => inverse::half_loss(
                    net,
                    self.inverse(),
                    (sizes[k], size),
                    &mut rng,
                    (&mut h.xs, &mut h.v, &mut h.dv),
                    &mut h.ws,
                ),
            }
        };
        let (la, lb) = rayon::join(|| half(0, h0), || half(1, h1));
        (la + lb) / size as f64
    }

    /// The summed loss of `cells` and, in `bt.ws.grad`, its share of the
    /// gradient of the mean loss over `total` cells. `sets` are the members
    /// each element is evaluated under (one empty set for one plant); a
    /// family's loss is [`members::Members::loss`], aimed inward
    /// (docs/design.md §9.2).
    fn half_loss(
        &self,
        net: &Network,
        (target, sets): (&Family, &[Vec<f32>]),
        cells: &[u64],
        total: usize,
        bt: &mut Half,
    ) -> f64 {
        let (n, mh) = (self.job.n(), self.job.m_target());
        let model = self.job.model();
        let size = cells.len();
        // `[x; k(x)]` point by point (the controller has no batch form),
        // then `f` on the whole batch: the same operations in the same
        // order as point by point.
        for (b, cell) in cells.iter().enumerate() {
            let (x, u) = bt.point.split_at_mut(n);
            self.cert.grid.center(*cell, x);
            model.controller.eval(x, u);
            for (col, v) in bt.xu.iter_mut().zip(&bt.point) {
                col[b] = *v;
            }
        }
        {
            let xu: Vec<&[f64]> = bt.xu.iter().map(|c| &c[..size]).collect();
            let mut f: Vec<&mut [f64]> = bt.f.iter_mut().map(|c| &mut c[..size]).collect();
            model.known_source().eval_batch(&xu, &mut f, &mut bt.expr64);
        }
        // Aim at f − w_c: the disturbance only shifts every next state.
        let w_centre = self.cert.disturbance().map(BoxN::center);
        for j in 0..n {
            let shift = w_centre.as_ref().map_or(0.0, |w| w[j]);
            let rows = bt.xs[j * size..(j + 1) * size].iter_mut();
            let targets = bt.targets[j * size..(j + 1) * size].iter_mut();
            for ((x, t), (c, f)) in rows.zip(targets).zip(bt.xu[j].iter().zip(&bt.f[j])) {
                *x = *c as f32;
                *t = (*f - shift) as f32;
            }
        }
        net.forward(&bt.xs[..n * size], size, &mut bt.ws, &mut bt.v[..mh * size]);
        for j in 0..n {
            bt.cols[j][..size].copy_from_slice(&bt.xs[j * size..(j + 1) * size]);
        }
        for k in 0..mh {
            bt.cols[n + k][..size].copy_from_slice(&bt.v[k * size..(k + 1) * size]);
        }
        let family = sets.len() > 1 || self.cert.disturbance().is_some();
        for (k, set) in sets.iter().enumerate() {
            for (q, col) in bt.cols[n + mh..].iter_mut().enumerate() {
                col[..size].copy_from_slice(&set[q * size..(q + 1) * size]);
            }
            let cols: Vec<&[f32]> = bt.cols.iter().map(|c| &c[..size]).collect();
            let mut fh: Vec<&mut [f32]> = bt.fh.iter_mut().map(|c| &mut c[..size]).collect();
            let mut ju: Vec<&mut [f32]> = bt.ju.iter_mut().map(|c| &mut c[..size]).collect();
            target.jacobian_u_batch(&cols, &mut fh, &mut ju, &mut bt.expr);
            if family {
                bt.members.store(k, (&bt.fh, &bt.ju), size);
            }
        }
        let scale = 1.0 / total as f32;
        if family {
            let radius = self
                .cert
                .disturbance()
                .map(BoxN::widths)
                .unwrap_or_default();
            let radius: Vec<f64> = radius.iter().map(|w| 0.5 * w).collect();
            let quadratic = match &model.barrier {
                Barrier::Quadratic(q) => Some(q),
                _ => None,
            };
            let targets = &mut bt.targets[..n * size];
            bt.members
                .aim_inward(sets.len(), targets, (quadratic, &radius), size);
            let worst = self.job.spec().training.family_loss == FamilyLoss::Worst;
            let loss = bt.members.loss(
                (sets.len(), worst),
                targets,
                &mut bt.dv[..mh * size],
                (scale, size),
            );
            net.backward(&bt.dv[..mh * size], size, &mut bt.ws);
            return loss;
        }
        let mut loss = 0.0f64;
        bt.dv[..mh * size].fill(0.0);
        for i in 0..n {
            for b in 0..size {
                let r = bt.fh[i][b] - bt.targets[i * size + b];
                loss += 0.5 * (r as f64) * (r as f64);
                for k in 0..mh {
                    bt.dv[k * size + b] += scale * r * bt.ju[i * mh + k][b];
                }
            }
        }
        net.backward(&bt.dv[..mh * size], size, &mut bt.ws);
        loss
    }

    /// A fresh network: seeded, and started at the affine fit unless the job
    /// asks for the random start alone (`training.warm_start`). `true` when it
    /// starts at the fit.
    fn initial_network(&self) -> (Network, bool) {
        let job = self.job;
        let t = &job.spec().training;
        let mut net = Network::new(
            job.state(),
            job.target_input(),
            &job.spec().network.hidden,
            t.seed,
        );
        let regression = self.cert.target.known().is_none().then(|| self.inverse());
        let warm = t.warm_start == WarmStart::Affine
            && !self.cert.target.failed()
            && warm_start::fit(job, &self.cert, regression)
                .is_some_and(|map| net.start_affine(&map.gain, &map.offset));
        (net, warm)
    }

    /// For a simulated target, the regression data, computed at first use
    /// (a simulator failure is left in the certifier's target).
    fn inverse(&self) -> &InverseData {
        self.inverse.get_or_init(|| {
            let seed = self.job.spec().training.seed;
            inverse::compute(self.job, &self.cert, &mut ChaCha8Rng::seed_from_u64(seed))
        })
    }

    /// Sample first; the full passes only when the sample may pass (and,
    /// for `local`, when its refinement predicts a full pass within budget).
    fn check(
        &self,
        mlp: &Mlp,
        rng: &mut ChaCha8Rng,
        cancel: &std::sync::atomic::AtomicBool,
        last_chance: bool,
    ) -> Check {
        let eta = self.job.spec().barrier.eta;
        let cells = self.cert.sample_cells(SAMPLE_CELLS, rng);
        let e_sample = self.cert.e_on_cells(mlp, &cells);
        let method = self.job.spec().certification.method;
        let (sample_bound, affordable) = match method {
            MethodSpec::Local => {
                let sample = self.cert.local_on_cells(mlp, &cells, cancel);
                let bound = sample.max_bound;
                // An aborted sample failed somewhere: it is at least η.
                let bound = if sample.failed > 0 || sample.aborted {
                    bound.max(Bound::new(eta))
                } else {
                    bound
                };
                let predicted_splits = sample.refined as f64 / cells.len().max(1) as f64
                    * self.relevant_cells(cancel) as f64;
                let budget = Certifier::split_budget(mlp) as f64;
                (bound, predicted_splits <= PREDICTED_BUDGET_SHARE * budget)
            }
            _ => {
                let global = self.cert.global_bounds(mlp, e_sample);
                (global.of(method), true)
            }
        };
        if !sample_bound.is_below(eta) || !(affordable || last_chance) {
            return Check {
                bound: sample_bound,
                e: e_sample,
                certified: false,
                passes: None,
            };
        }
        let centre = self.cert.centre_pass(mlp, cancel);
        let global = self.cert.global_bounds(mlp, centre.e).of(method);
        let needs_local = method == MethodSpec::Local || self.cert.checks_next_states();
        if method != MethodSpec::Local && !global.is_below(eta) {
            return Check {
                bound: global,
                e: centre.e,
                certified: false,
                passes: None,
            };
        }
        if !needs_local {
            return Check {
                bound: global,
                e: centre.e,
                certified: true,
                passes: None,
            };
        }
        let local = self.cert.local_pass(mlp, true, cancel, &|_| {});
        let complete = local.failed == 0 && !local.aborted;
        let bound = if method == MethodSpec::Local {
            local.max_bound
        } else {
            global
        };
        Check {
            bound: bound.max(sample_bound),
            e: centre.e,
            certified: complete && bound.is_below(eta),
            passes: complete.then_some((centre, local)),
        }
    }

    /// The full certificate of a controller, with every bound computed.
    pub fn certificate(
        &self,
        mlp: &Mlp,
        training: serde_json::Value,
        cancel: &std::sync::atomic::AtomicBool,
    ) -> Certificate {
        self.certificate_with(mlp, training, cancel, None, &|_| {})
    }

    /// The certificate, reusing complete passes of a check where given;
    /// `progress` receives the fraction of the local pass done.
    fn certificate_with(
        &self,
        mlp: &Mlp,
        training: serde_json::Value,
        cancel: &std::sync::atomic::AtomicBool,
        passes: Option<(CentrePass, LocalResult)>,
        progress: &(dyn Fn(f64) + Sync),
    ) -> Certificate {
        let job = self.job;
        let eta = job.spec().barrier.eta;
        let (centre, mut local) = match passes {
            Some(p) => p,
            None => (
                self.cert.centre_pass(mlp, cancel),
                self.cert.local_pass(mlp, false, cancel, progress),
            ),
        };
        let tightening = (local.failed == 0 && !local.aborted)
            .then(|| self.cert.tighten(mlp, &mut local, cancel));
        let GlobalBounds {
            paper,
            mismatch,
            l_khat: l_kh,
        } = self.cert.global_bounds(mlp, centre.e);
        let local_bound = local.max_bound;
        let local_ok = local.failed == 0 && !local.aborted;
        let method = job.spec().certification.method;
        // Where next states need their own check, only a complete local pass
        // with no failed leaf shows them inside X.
        let next_ok = !self.cert.checks_next_states() || local_ok;
        let (bound, ok, name) = match method {
            MethodSpec::Paper => (paper, paper.is_below(eta) && next_ok, "paper"),
            MethodSpec::Mismatch => (mismatch, mismatch.is_below(eta) && next_ok, "mismatch"),
            MethodSpec::Local => (local_bound, local_ok && local_bound.is_below(eta), "local"),
        };
        let bound = bound.get();
        let mut lipschitz = self.cert.consts.to_json(job.model());
        lipschitz.insert(
            "L_k_hat".into(),
            serde_json::json!({"value": l_kh, "provenance": "derived"}),
        );
        let reason = if ok {
            None
        } else if local.next_failed > 0 {
            Some(format!(
                "{} box(es) may have next states outside the state set",
                local.next_failed
            ))
        } else if method == MethodSpec::Local && local.failed > 0 {
            Some(format!(
                "{} box(es) have a bound >= eta: {} of them where the bound at the box's centre point alone reaches eta (no refinement can bring it below), the rest at the refinement limit (max_depth {}){}",
                local.failed,
                local.failed_at_centre,
                job.spec().certification.max_depth,
                if local.budget_exhausted {
                    " or after the bisection budget ran out"
                } else {
                    ""
                }
            ))
        } else if let Some((decided, cells)) = local.cover_mismatch {
            Some(format!(
                "the local pass decided {decided} cells of a grid of {cells}: its boxes did not partition the grid (a defect, reported so that it cannot certify)"
            ))
        } else if local.aborted {
            Some("the local pass was cancelled".into())
        } else {
            Some(format!(
                "the {name} bound {bound:.6e} is not below eta {eta:.6e}"
            ))
        };
        let worst = local.worst.as_ref().map(|w| WorstCell {
            lower: w.b.lo.clone(),
            upper: w.b.hi.clone(),
            delta: w.delta,
            bound: w.bound.get(),
        });
        let controller = mlp.to_weights();
        let family = self.family_report(mlp, ok, cancel);
        Certificate {
            verdict: match (ok, !self.cert.consts.assumptions.is_empty()) {
                (false, _) => Verdict::NotCertified,
                (true, false) => Verdict::Certified,
                (true, true) => Verdict::CertifiedUnderAssumptions,
            },
            method: name.into(),
            condition: serde_json::to_value(job.spec().barrier.condition)
                .expect("condition serialises"),
            eta,
            bound,
            margin: crate::engine::num::interval::sum_down(&[eta, -bound]),
            bounds: Bounds {
                paper: paper.get(),
                mismatch: mismatch.get(),
                local: Some(local_bound.get()),
            },
            e: centre.e,
            eps: job.spec().eps,
            cells: Cells {
                total: self.cert.grid.total(),
                relevant: centre.relevant,
                refined: local.refined,
                boxes_evaluated: local.boxes,
            },
            lipschitz,
            source_check: serde_json::to_value(self.source).expect("report serialises"),
            bound_form: self.cert.bound_form().into(),
            next_states: NextStates {
                inside_state_set: next_ok,
                method: self.cert.next_states_method().into(),
            },
            worst_cell: worst,
            rounding: format!(
                "interval ends rounded outward by one ulp per operation (libm results by {} ulps); point values of f, f̂, k, k̂ and B carry a bound on their rounding error over the whole box (a forward error analysis relative to the magnitudes of the terms); closed forms of the quadratic barrier in interval arithmetic with a verified inverse of P, P positive definite and its largest generalised eigenvalue bound both proven by interval Cholesky; declared constants refuted only by more than their quotients' rounding; bounds rounded up, margins down",
                crate::engine::num::interval::LIBM_ULPS,
            ),
            reason,
            assumptions: self.cert.consts.assumptions.clone(),
            tightening,
            simulator: self.cert.target.stats(),
            simulation: simulation_effort(self.cert.target.stats(), centre.relevant, &local),
            warnings: self.cert.consts.warnings.clone(),
            training,
            history: Vec::new(),
            map: local.map.take().map(|m| m.finish(&self.cert.map_frame)),
            family,
            controller_sha256: controller.sha256(),
            job_sha256: job.sha256().into(),
            version: env!("CARGO_PKG_VERSION").into(),
        }
    }

    /// Training throughput: after `warmup` plain steps (no certificate
    /// checks) from a fresh network, the iterations per second of the next
    /// `iterations`, stopping early once `seconds` have passed (at least 5
    /// steps); the start (warm-start fit, buffers) is not timed. Returns
    /// (iterations timed, seconds).
    pub fn training_rate(&self, warmup: u64, iterations: u64, seconds: f64) -> (u64, f64) {
        let t = &self.job.spec().training;
        let (mut net, mut adam, mut rng, mut bt) = self.plain_start();
        let mut step = || {
            self.loss_and_grad(&net, &mut rng, &mut bt, t.batch_size);
            bt.step(&mut net, &mut adam);
        };
        (0..warmup).for_each(|_| step());
        let started = Instant::now();
        let mut done = 0;
        while done < iterations && (done < 5 || started.elapsed().as_secs_f64() < seconds) {
            step();
            done += 1;
        }
        (done, started.elapsed().as_secs_f64())
    }

    /// What plain training steps start from: a fresh network, its Adam
    /// state, the seeded generator and the batch buffers.
    fn plain_start(&self) -> (Network, Adam, ChaCha8Rng, Batch) {
        let t = &self.job.spec().training;
        let (net, _) = self.initial_network();
        let adam = Adam::new(net.params.len(), t.learning_rate);
        let rng = ChaCha8Rng::seed_from_u64(t.seed);
        (net, adam, rng, Batch::new(self.batch_dims(), t.batch_size))
    }

    /// `iterations` plain training steps (no certificate checks) from a
    /// fresh network: the network the benchmark measures passes on.
    pub fn train_plain(&self, iterations: u64) -> Mlp {
        let t = &self.job.spec().training;
        let (mut net, mut adam, mut rng, mut bt) = self.plain_start();
        for _ in 0..iterations {
            self.loss_and_grad(&net, &mut rng, &mut bt, t.batch_size);
            bt.step(&mut net, &mut adam);
        }
        net.to_mlp()
    }

    pub fn certifier(&self) -> &Certifier<'a> {
        &self.cert
    }

    /// The batch's dimensions: states, source and target inputs, and the
    /// target family's parameters (0 for one plant or a simulator).
    fn batch_dims(&self) -> (usize, usize, usize, usize) {
        let job = self.job;
        let p = self.cert.target.known().map_or(0, Family::p);
        (job.n(), job.m_source(), job.m_target(), p)
    }

    /// Train until certified, out of budget, or cancelled.
    /// `started` is when the transfer began: progress times include the
    /// source check (and, after a resume, the time of earlier attempts).
    pub fn run(&self, run: &RunControl, started: Instant) -> Outcome {
        let job = self.job;
        let t = &job.spec().training;
        let eta = job.spec().barrier.eta;
        let (mut net, warm) = self.initial_network();
        let mut adam = Adam::new(net.params.len(), t.learning_rate);
        let mut rng = ChaCha8Rng::seed_from_u64(t.seed ^ 0x9e37_79b9_7f4a_7c15);
        let mut start_iter = 0;
        let mut elapsed0 = 0.0;
        let mut best: Option<BestSoFar> = None;
        let mut history = Vec::new();
        if let Some(cp) = &run.resume
            && cp.params.len() == net.params.len()
            && cp.adam_m.len() == net.params.len()
        {
            net.params.clone_from(&cp.params);
            adam.m.clone_from(&cp.adam_m);
            adam.v.clone_from(&cp.adam_v);
            adam.t = cp.iteration;
            start_iter = cp.iteration;
            elapsed0 = cp.elapsed_s;
            best = cp.best.clone();
            history.clone_from(&cp.history);
            if let Ok(seed) = <[u8; 32]>::try_from(cp.rng_state.as_slice()) {
                rng = ChaCha8Rng::from_seed(seed);
            }
        }
        let elapsed = || elapsed0 + started.elapsed().as_secs_f64();
        let mut bt = Batch::new(self.batch_dims(), t.batch_size);
        let mut last_loss = None;
        let mut iteration = start_iter;
        let mut certified_at = None;
        let mut certified_passes = None;
        let mut stop_reason = "iteration budget spent";
        let mut checks: Vec<(f64, f64)> = Vec::new();
        // One progress report; what changes between reports is passed in.
        let report = |phase: Phase,
                      iteration: u64,
                      loss: Option<f64>,
                      (e, bound): (Option<f64>, Option<f64>),
                      fraction: Option<f64>| {
            (run.on_progress)(&Progress {
                phase,
                iteration,
                max_iterations: t.max_iterations,
                loss,
                e,
                bound,
                eta,
                elapsed_s: elapsed(),
                fraction,
                simulator: self.cert.target.stats(),
            })
        };
        let checkpoint = |net: &Network,
                          adam: &Adam,
                          iteration,
                          best: &Option<BestSoFar>,
                          history: &Vec<HistoryPoint>,
                          seed: [u8; 32]| {
            (run.on_checkpoint)(&Checkpoint {
                iteration,
                params: net.params.clone(),
                adam_m: adam.m.clone(),
                adam_v: adam.v.clone(),
                rng_state: seed.to_vec(),
                best: best.clone(),
                elapsed_s: elapsed(),
                source: Some(KeptSourceReport::new(self.source)),
                history: history.clone(),
            })
        };
        // A warm start may already be good enough: it is checked before any step.
        let mut check_now = warm && start_iter == 0;
        loop {
            if check_now {
                let mlp = net.to_mlp();
                let last_chance = iteration + t.check_every > t.max_iterations
                    || (iteration > start_iter
                        && elapsed()
                            + 2.0
                                * (elapsed() / (iteration - start_iter) as f64)
                                * t.check_every as f64
                            > t.time_limit_s);
                let check = self.check(&mlp, &mut rng, run.cancel, last_chance);
                if best.as_ref().is_none_or(|b| check.bound.is_below(b.bound)) {
                    best = Some(BestSoFar {
                        iteration,
                        params: net.params.clone(),
                        bound: check.bound.get(),
                    });
                }
                report(
                    Phase::Training,
                    iteration,
                    last_loss,
                    (Some(check.e), Some(check.bound.get())),
                    Some(iteration as f64 / t.max_iterations as f64),
                );
                history::record(
                    &mut history,
                    HistoryPoint {
                        iteration,
                        loss: last_loss,
                        e: history::finite(check.e),
                        bound: history::finite(check.bound.get()),
                    },
                );
                let mut seed = [0u8; 32];
                rng.fill(&mut seed);
                rng = ChaCha8Rng::from_seed(seed);
                checkpoint(&net, &adam, iteration, &best, &history, seed);
                if check.certified {
                    certified_at = Some(iteration);
                    certified_passes = check.passes;
                    break;
                }
                // The check of the warm start, before any step, has no loss.
                if let Some(loss) = last_loss {
                    checks.push((loss, check.bound.get()));
                    if stalled(&checks) {
                        stop_reason = "training stalled: neither the loss nor the sampled bound fell by 5 % in 4 checks";
                        break;
                    }
                }
            }
            if iteration >= t.max_iterations {
                break;
            }
            if self.cert.target.failed() {
                return Outcome::Cancelled;
            }
            if run.cancel.load(Ordering::Relaxed) {
                // A cancel may be a shutdown that will resume: keep the work.
                let mut seed = [0u8; 32];
                rng.fill(&mut seed);
                checkpoint(&net, &adam, iteration, &best, &history, seed);
                return Outcome::Cancelled;
            }
            if elapsed() > t.time_limit_s {
                stop_reason = "time limit reached";
                break;
            }
            let loss = self.loss_and_grad(&net, &mut rng, &mut bt, t.batch_size);
            bt.step(&mut net, &mut adam);
            iteration += 1;
            last_loss = Some(loss);
            if iteration % 50 == 0 {
                report(
                    Phase::Training,
                    iteration,
                    last_loss,
                    (None, best.as_ref().map(|b| b.bound)),
                    Some(iteration as f64 / t.max_iterations as f64),
                );
            }
            check_now = iteration % t.check_every == 0 || iteration == t.max_iterations;
        }
        if run.cancel.load(Ordering::Relaxed) || self.cert.target.failed() {
            return Outcome::Cancelled;
        }
        if certified_at.is_none()
            && let Some(b) = &best
        {
            net.params.clone_from(&b.params);
        }
        let certifying = |fraction: Option<f64>| {
            report(
                Phase::Certifying,
                iteration,
                last_loss,
                (None, best.as_ref().map(|b| b.bound)),
                fraction,
            )
        };
        certifying(None);
        let mlp = net.to_mlp();
        let training = serde_json::json!({
            "iterations": iteration,
            "certified_at_iteration": certified_at,
            "stopped": if certified_at.is_some() { "certified" } else { stop_reason },
            "best_iteration": best.as_ref().map(|b| b.iteration),
            "elapsed_s": elapsed(),
            "final_loss": last_loss,
            "seed": t.seed,
            "warm_start": if warm { "affine" } else { "none" },
            "network": job.spec().network.hidden,
        });
        let mut certificate =
            self.certificate_with(&mlp, training, run.cancel, certified_passes, &|fraction| {
                certifying(Some(fraction))
            });
        if run.cancel.load(Ordering::Relaxed) || self.cert.target.failed() {
            return Outcome::Cancelled;
        }
        certificate.history = history;
        Outcome::Finished {
            controller: mlp.to_weights(),
            certificate: Box::new(certificate),
        }
    }
}

/// Where a simulated target's states went (none for a known target).
fn simulation_effort(
    stats: Option<SimulatorStats>,
    relevant: u64,
    local: &LocalResult,
) -> Option<SimulationEffort> {
    let stats = stats?;
    let below: u64 = local.by_depth.iter().skip(1).sum();
    Some(SimulationEffort {
        cells_per_state: relevant as f64 / stats.states.max(1) as f64,
        cells_refined: local.cells_refined,
        states_per_refined_cell: below as f64 / local.cells_refined.max(1) as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::{STALL_CHECKS, Trainer, stalled};
    use crate::engine::model::job::{Job, Limits};
    use crate::engine::verify::{constants, source_check};

    /// Plain steps from one seed give the same network bit for bit, with
    /// the batch split over two cores and Adam on two for the larger one;
    /// another seed gives another network.
    #[test]
    fn training_is_deterministic_for_a_seed() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/pendulum.json");
        let text = std::fs::read_to_string(path).expect("example");
        let weights = |hidden: serde_json::Value, seed: u64| {
            let mut doc: serde_json::Value = serde_json::from_str(&text).expect("json");
            doc["network"] = serde_json::json!({ "hidden": hidden });
            doc["training"] = serde_json::json!({
                "batch_size": 37, "seed": seed, "warm_start": "none"
            });
            doc["source_check"]["eps"] = serde_json::json!(0.01);
            let job = Job::from_json(&doc, &Limits::default()).expect("valid job");
            let consts = constants::compute(&job).expect("constants");
            let cancel = std::sync::atomic::AtomicBool::new(false);
            let source = source_check::check(&job, &consts, &|_| {}, &cancel);
            Trainer::new(&job, &consts, &source)
                .train_plain(15)
                .to_weights()
                .sha256()
        };
        for hidden in [serde_json::json!([16, 16]), serde_json::json!([200, 200])] {
            let first = weights(hidden.clone(), 3);
            assert_eq!(first, weights(hidden.clone(), 3), "{hidden}");
            assert_ne!(first, weights(hidden, 4));
        }
    }

    #[test]
    fn training_stops_only_after_checks_without_progress() {
        let flat = vec![(1.0, 2.0); 2 * STALL_CHECKS];
        assert!(stalled(&flat));
        assert!(!stalled(&flat[1..]), "too few checks to judge");
        // A loss still falling, or a bound still falling, is progress.
        let mut falling_loss = flat.clone();
        falling_loss[2 * STALL_CHECKS - 1].0 = 0.9;
        assert!(!stalled(&falling_loss));
        let mut falling_bound = flat.clone();
        falling_bound[STALL_CHECKS].1 = 1.8;
        assert!(!stalled(&falling_bound));
        // Less than 5 % is not.
        let mut slight = flat;
        slight[2 * STALL_CHECKS - 1] = (0.97, 1.95);
        assert!(stalled(&slight));
    }
}
