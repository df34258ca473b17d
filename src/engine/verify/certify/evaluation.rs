//! The bound of a batch of boxes: `d` at the centres, the enclosures of the
//! network and the dynamics over each box, each row's spread in the form
//! that bounds it best (`verify::spread`), and the barrier-side bound.

use crate::engine::model::family::Family;
use crate::engine::nn::crown::CrownWs;
use crate::engine::nn::mlp::{EncloseWs, Mlp};
use crate::engine::num::bound::Bound;
use crate::engine::num::interval::Interval;
use crate::engine::num::interval::{mul_up, sum_up};
use crate::engine::num::sets::BoxN;
use crate::engine::verify::spread::{BoxJacobians, Form, LinearBound, RowSpread};

use super::Certifier;
use super::barrier::signed_enclosure;

/// The backward form is computed for a row only where the affine form's
/// relaxation error could move the box's bound by this fraction of `η`.
const BACKWARD_FLOOR: f64 = 0.01;

/// The local bound of one box, and each dimension's part of the worst row
/// (where a split helps most).
#[derive(Debug, Clone)]
pub(super) struct BoxEval {
    pub(super) delta: f64,
    /// The box's bound on `B(f̂) − B(f)`, see [`Certifier::barrier_bound`].
    pub(super) bound: Bound,
    /// Its two parts: the global form (`L_B·δ` or the directional one; they
    /// bound the rise on `R` by the first-crossing argument) and the
    /// gradient form (a bound of the rise at every point of the box).
    pub(super) global: f64,
    pub(super) gradient: f64,
    /// The same bound with the box's `δ` replaced by the centre's own
    /// (still over the box's next-state enclosure): what refinement around
    /// the centre can at best reach, used to stop refining hopeless boxes —
    /// a heuristic for effort, never for soundness.
    pub(super) centre_bound: Bound,
    pub(super) next_ok: bool,
    /// Per dimension, its half-width's term in the worst row's bound in the
    /// form that decides it (all zero where the box could not be enclosed).
    pub(super) contribution: Vec<f64>,
    /// The dimension with the largest of them: a sub-cell box's bisection.
    pub(super) split: usize,
    /// The form that bounded the worst row (for the pass's counts).
    pub(super) form: Form,
}

/// The bounds of one box, as [`Certifier::box_bound`] reports them.
#[derive(Debug, Clone, Copy)]
pub struct BoxBounds {
    /// `‖d(x)‖ ≤ delta` on the box.
    pub delta: f64,
    /// `L_B·δ` or the directional form: bounds `|B(f̂) − B(f)|` on `R`.
    pub global: f64,
    /// Bounds the rise `B(f̂) − B(f)` at every point of the box.
    pub gradient: f64,
    /// The bound at the box's centre alone: where it reaches η the box is
    /// failed instead of bisected.
    pub centre: f64,
}

/// Box `b` of a batch as [`Certifier::evaluate`] enclosed it: centres and
/// radii (`n × batch`), the computed `k̂` at the centres (`m̂ × batch`) and
/// its rounding bound.
struct BoxAt<'s> {
    centres: &'s [f64],
    radii: &'s [f64],
    batch: usize,
    b: usize,
    khat_centres: &'s [f64],
    khat_rounding: f64,
    /// The box's row bounds of `|d|` at its centre and the computed `f − f̂`
    /// there (`n` each).
    d_centre: &'s [f64],
    signed: &'s [f64],
}

/// The enclosures of one box's evaluation, reused from box to box.
struct BoxWs {
    k_iv: Vec<Interval>,
    jk: Vec<Interval>,
    xu: Vec<Interval>,
    xv: Vec<Interval>,
    fo: Vec<Interval>,
    fho: Vec<Interval>,
    jf: Vec<Interval>,
    jfh: Vec<Interval>,
    ctl_ws: EncloseWs,
    /// Per dimension: this row's `|J_d|_rj h_j/2`, and that of the worst row.
    contribution: Vec<f64>,
    worst_row: Vec<f64>,
    rows: Vec<f64>,
}

impl BoxWs {
    fn new(n: usize, m: usize, mh: usize) -> BoxWs {
        BoxWs {
            k_iv: vec![Interval::ZERO; m],
            jk: vec![Interval::ZERO; m * n],
            xu: vec![Interval::ZERO; n + m],
            xv: vec![Interval::ZERO; n + mh],
            fo: vec![Interval::ZERO; n],
            fho: vec![Interval::ZERO; n],
            jf: vec![Interval::ZERO; n * (n + m)],
            jfh: vec![Interval::ZERO; n * (n + mh)],
            ctl_ws: EncloseWs::default(),
            contribution: vec![0.0; n],
            worst_row: vec![0.0; n],
            rows: vec![0.0; n],
        }
    }
}

pub(super) struct Scratch {
    enc: EncloseWs,
    crown: CrownWs,
    a: Vec<f64>,
    z: Vec<f64>,
    pub(super) centres: Vec<f64>,
    radii: Vec<f64>,
    khat: Vec<f64>,
    pub(super) grad: Vec<f64>,
    u: Vec<f64>,
    f: Vec<f64>,
    fh: Vec<f64>,
    /// `f − f̂` at the points of the last [`Certifier::mismatch_at`], `batch × n`.
    signed: Vec<f64>,
    expr: crate::engine::expr::Scratch<f64>,
}

impl Scratch {
    pub(super) fn new() -> Scratch {
        Scratch {
            enc: EncloseWs::default(),
            crown: CrownWs::default(),
            a: Vec::new(),
            z: Vec::new(),
            centres: Vec::new(),
            radii: Vec::new(),
            khat: Vec::new(),
            grad: Vec::new(),
            u: Vec::new(),
            f: Vec::new(),
            fh: Vec::new(),
            signed: Vec::new(),
            expr: Default::default(),
        }
    }
}

impl Certifier<'_> {
    /// Bounds on `|d_i(x)|` at points `xs` (`n × batch`), into `out` as
    /// `batch × n`: the computed `|f_i − f̂_i|` plus the rounding bounds of
    /// both point values ([`PointErrors`]), and twice `L_û` times that of
    /// `k̂` — once because the computed `k̂(x)` is not the exact one the
    /// mean-value bound is about, once because the served controller is the
    /// computed one.
    fn mismatch_at(&self, khat: &Mlp, xs: &[f64], batch: usize, s: &mut Scratch, out: &mut [f64]) {
        if batch == 0 {
            return;
        }
        let (n, m, mh) = (self.job.n(), self.job.m_source(), self.job.m_target());
        let model = self.job.model();
        s.khat.resize(mh * batch, 0.0);
        khat.eval_batch(xs, batch, &mut s.a, &mut s.z, &mut s.khat);
        // k(x), then f and f̂ evaluated column-wise over the whole batch.
        s.u.resize(m * batch, 0.0);
        let mut x = vec![0.0; n];
        let mut u = vec![0.0; m];
        for b in 0..batch {
            for j in 0..n {
                x[j] = xs[j * batch + b];
            }
            model.controller.eval(&x, &mut u);
            for j in 0..m {
                s.u[j * batch + b] = u[j];
            }
        }
        s.f.resize(n * batch, 0.0);
        s.fh.resize(n * batch, 0.0);
        let x_rows = xs[..n * batch].chunks_exact(batch);
        let xu: Vec<&[f64]> = x_rows.clone().chain(s.u.chunks_exact(batch)).collect();
        let x_cols: Vec<&[f64]> = x_rows.collect();
        let v_cols: Vec<&[f64]> = s.khat.chunks_exact(batch).collect();
        let mut f: Vec<&mut [f64]> = s.f.chunks_exact_mut(batch).collect();
        model.known_source().eval_batch(&xu, &mut f, &mut s.expr);
        // A family's members are enclosed at each centre instead (below).
        let family = self.target.known().filter(|t| t.p() > 0);
        if family.is_none() {
            let mut fh: Vec<&mut [f64]> = s.fh.chunks_exact_mut(batch).collect();
            self.target
                .eval_columns((&x_cols, &v_cols, &[]), &mut fh, &mut s.expr);
        }
        let khat_err = self
            .point
            .khat(khat, self.job.state(), self.consts.l_uh.value.get());
        s.signed.resize(n * batch, 0.0);
        if family.is_some() || self.disturbance.is_some() {
            self.family_mismatch(family, xs, batch, khat_err, s, out);
            return;
        }
        let row_err: Vec<f64> = (0..n)
            .map(|i| sum_up(&[self.point.source[i], self.point.target[i], khat_err]))
            .collect();
        // |f − f̂| computed is within a relative u of the exact difference of
        // the two computed values; the sum with the error bound rounds once.
        let widen = 1.0 + 2.0 * f64::EPSILON;
        for b in 0..batch {
            for i in 0..n {
                let (f, fh) = (s.f[i * batch + b], s.fh[i * batch + b]);
                s.signed[b * n + i] = f - fh;
                let v = ((f - fh).abs() + row_err[i]) * widen;
                out[b * n + i] = if v.is_nan() { f64::INFINITY } else { v };
            }
        }
    }

    /// [`Self::mismatch_at`] for a family of plants or a disturbance
    /// (docs/design.md §9.1): per centre and row the enclosure
    /// `D = [f ± e] − F̂ − W` of `d_{θ,w}(c)` over every member, `F̂` the
    /// interval evaluation of `f̂` over `{c} × {k̂(c)} × Θ` (or, for one
    /// plant, its computed point value within its rounding bound); the
    /// signed value is `D`'s midpoint `m` and the row bound
    /// `|m| + rad D + khat_err`, so that `m ± (bound − |m|)` contains `D`.
    fn family_mismatch(
        &self,
        family: Option<&Family>,
        xs: &[f64],
        batch: usize,
        khat_err: f64,
        s: &mut Scratch,
        out: &mut [f64],
    ) {
        let (n, mh) = (self.job.n(), self.job.m_target());
        let mut xv = vec![Interval::ZERO; n + mh];
        let mut fh = vec![Interval::ZERO; n];
        for b in 0..batch {
            if let Some(family) = family {
                for j in 0..n {
                    xv[j] = Interval::point(xs[j * batch + b]);
                }
                for v in 0..mh {
                    xv[n + v] = Interval::point(s.khat[v * batch + b]);
                }
                if family.enclose(&xv, &mut fh).is_err() {
                    fh.fill(Interval::ENTIRE);
                }
            } else {
                for (i, y) in fh.iter_mut().enumerate() {
                    *y = Interval::centered(s.fh[i * batch + b], self.point.target[i]);
                }
            }
            for i in 0..n {
                let f = Interval::centered(s.f[i * batch + b], self.point.source[i]);
                let mut d = f - fh[i];
                if let Some(w) = &self.disturbance {
                    d = d - Interval::new(w.lo[i], w.hi[i]);
                }
                let m = d.mid();
                let radius = (d.hi() - m).max(m - d.lo()).next_up();
                let bound = sum_up(&[m.abs(), radius, khat_err]);
                s.signed[b * n + i] = if m.is_finite() { m } else { 0.0 };
                out[b * n + i] = if bound.is_nan() { f64::INFINITY } else { bound };
            }
        }
    }

    /// `‖d(x)‖` at points `xs` (`n × batch`), widened for rounding.
    pub(super) fn mismatch_norm_at(
        &self,
        khat: &Mlp,
        xs: &[f64],
        batch: usize,
        s: &mut Scratch,
        out: &mut [f64],
    ) {
        let n = self.job.n();
        let mut rows = vec![0.0; n * batch];
        self.mismatch_at(khat, xs, batch, s, &mut rows);
        for (o, r) in out.iter_mut().zip(rows.chunks_exact(n)) {
            *o = Bound::sup(r.iter().copied()).get();
        }
    }

    /// The mean-value bound `δ` of a batch of boxes (and whether their next
    /// states are enclosed in `X`, when that must be checked).
    pub(super) fn evaluate(&self, khat: &Mlp, boxes: &[BoxN], s: &mut Scratch) -> Vec<BoxEval> {
        let n = self.job.n();
        let batch = boxes.len();
        s.centres.resize(n * batch, 0.0);
        s.radii.resize(n * batch, 0.0);
        for (b, bx) in boxes.iter().enumerate() {
            for j in 0..n {
                let c = 0.5 * bx.lo[j] + 0.5 * bx.hi[j];
                s.centres[j * batch + b] = c;
                s.radii[j * batch + b] = (bx.hi[j] - c).max(c - bx.lo[j]).next_up();
            }
        }
        let centres = std::mem::take(&mut s.centres);
        let mut d_centre = vec![0.0; n * batch];
        self.mismatch_at(khat, &centres, batch, s, &mut d_centre);
        let signed = std::mem::take(&mut s.signed);
        let radii = std::mem::take(&mut s.radii);
        khat.enclose_batch(&centres, &radii, batch, &mut s.enc);
        // k̂ at the centres as computed (by mismatch_at) and its rounding bound.
        let khat_centres = std::mem::take(&mut s.khat);
        let khat_rounding = khat.rounding_bound(&self.job.state().intervals());

        let mut out = Vec::with_capacity(batch);
        let mut w = BoxWs::new(n, self.job.m_source(), self.job.m_target());
        for (b, bx) in boxes.iter().enumerate() {
            let at = BoxAt {
                centres: &centres,
                radii: &radii,
                batch,
                b,
                khat_centres: &khat_centres,
                khat_rounding,
                d_centre: &d_centre[b * n..(b + 1) * n],
                signed: &signed[b * n..(b + 1) * n],
            };
            out.push(self.evaluate_box(khat, bx, &at, s, &mut w));
        }
        s.centres = centres;
        s.radii = radii;
        s.signed = signed;
        s.khat = khat_centres;
        out
    }

    /// The enclosures over box `bx` that its bound needs: `k` and its
    /// Jacobian, then `f` over `bx × k(bx)` and `f̂` over `bx × k̂(bx)` with
    /// theirs (`f̂`'s only when it is known); false where one fails.
    fn enclose_box(&self, bx: &BoxN, at: &BoxAt, enc: &EncloseWs, w: &mut BoxWs) -> bool {
        let (n, mh) = (self.job.n(), self.job.m_target());
        let model = self.job.model();
        let iv = bx.intervals();
        let ok = model
            .controller
            .enclose_jacobian(&iv, &mut w.k_iv, &mut w.jk, &mut w.ctl_ws)
            .is_ok();
        w.xu[..n].copy_from_slice(&iv);
        w.xu[n..].copy_from_slice(&w.k_iv);
        w.xv[..n].copy_from_slice(&iv);
        for v in 0..mh {
            let k = v * at.batch + at.b;
            w.xv[n + v] = Interval::new(enc.out_lo[k], enc.out_hi[k]);
        }
        ok && model
            .known_source()
            .enclose_jacobian(&w.xu, &mut w.fo, &mut w.jf)
            .is_ok()
            && self
                .target
                .known()
                .is_none_or(|t| t.enclose_jacobian(&w.xv, &mut w.fho, &mut w.jfh).is_ok())
    }

    /// The bound of box `b` of a batch (see [`Self::evaluate`]).
    fn evaluate_box(
        &self,
        khat: &Mlp,
        bx: &BoxN,
        at: &BoxAt,
        s: &mut Scratch,
        w: &mut BoxWs,
    ) -> BoxEval {
        let n = self.job.n();
        let (b, batch) = (at.b, at.batch);
        if !self.enclose_box(bx, at, &s.enc, w) {
            return BoxEval {
                delta: f64::INFINITY,
                bound: Bound::INFINITY,
                global: f64::INFINITY,
                gradient: f64::INFINITY,
                centre_bound: Bound::ZERO,
                next_ok: false,
                contribution: vec![0.0; n],
                split: 0,
                form: Form::MeanValue,
            };
        }
        // A simulated f̂ has no Jacobian: its change over the box is
        // bounded by the declared constants instead (docs/design.md §6).
        let simulated = match self.target.known() {
            Some(_) => None,
            None => Some(self.simulated_spread(&s.enc, b, batch, at.radii)),
        };
        let (mut delta, form) = self.row_bounds(khat, at, s, w, simulated.as_ref());
        if let Some((spread, _)) = &simulated {
            for (j, y) in w.fho.iter_mut().enumerate() {
                let c = s.fh[j * batch + b];
                *y = Interval::new((c - spread).next_down(), (c + spread).next_up());
            }
        }
        if let Some(dist) = &self.disturbance {
            for (j, y) in w.fho.iter_mut().enumerate() {
                *y = *y + Interval::new(dist.lo[j], dist.hi[j]);
            }
        }
        let next_ok = !self.check_next
            || (0..n).all(|j| {
                w.fho[j].lo() >= self.job.state().lo[j] && w.fho[j].hi() <= self.job.state().hi[j]
            });
        let split = (0..n)
            .max_by(|a, b| w.worst_row[*a].total_cmp(&w.worst_row[*b]))
            .unwrap_or(0);
        if w.rows.iter().any(|v| v.is_nan()) {
            delta = f64::INFINITY;
        }
        let (centre, signed) = (at.d_centre, at.signed);
        let global = self.global_barrier_bound(&w.rows);
        let gradient = self.gradient_bound(&w.rows, &w.fo, &signed_enclosure(signed, &w.rows));
        BoxEval {
            delta,
            bound: global.min(gradient),
            global: global.get(),
            gradient: gradient.get(),
            centre_bound: self.barrier_bound(
                centre,
                &self.centre_next(&s.f, b, batch),
                &signed_enclosure(signed, centre),
            ),
            next_ok,
            contribution: w.worst_row.clone(),
            split,
            form,
        }
    }

    /// Each row's bound `|d_r(x)| ≤ |d_r(x_c)| + spread` on the box into
    /// `w.rows`, the worst row's terms per dimension into `w.worst_row`;
    /// returns the largest row bound and the form that bounded it.
    fn row_bounds(
        &self,
        khat: &Mlp,
        at: &BoxAt,
        s: &mut Scratch,
        w: &mut BoxWs,
        simulated: Option<&(f64, Vec<f64>)>,
    ) -> (f64, Form) {
        let (n, mh) = (self.job.n(), self.job.m_target());
        let (b, batch) = (at.b, at.batch);
        let mut delta: f64 = 0.0;
        w.worst_row.fill(0.0);
        let radius: Vec<f64> = (0..n).map(|j| at.radii[j * batch + b]).collect();
        let km = b * mh * n..(b + 1) * mh * n;
        let rho: Vec<f64> = (0..mh)
            .map(|v| {
                let form = b * mh + v;
                let off = s.enc.out_cst[form] - at.khat_centres[v * batch + b];
                if self.affine {
                    sum_up(&[off.abs(), at.khat_rounding, s.enc.out_err[form]])
                } else {
                    f64::INFINITY
                }
            })
            .collect();
        let lines = self.backward_lines(khat, at, &w.jfh, &rho, &s.enc, &mut s.crown);
        let jac = BoxJacobians {
            jf: &w.jf,
            jk: &w.jk,
            jfh: &w.jfh,
            khat_mid: &s.enc.jac_mid[km.clone()],
            khat_rad: &s.enc.jac_rad[km.clone()],
            khat_coef: &s.enc.out_coef[km],
            khat_rho: &rho,
            radius: &radius,
            relax_share: &s.enc.relax_share[b * n..(b + 1) * n],
            crown: &lines,
        };
        let mut form = Form::MeanValue;
        for r in 0..n {
            // |d_r(x)| ≤ |d_r(x_c)| + (a bound of |d_r(x) − d_r(x_c)|).
            let spread = match simulated {
                Some((spread, per_dim)) => {
                    let row = jac.source_row(r, &mut w.contribution);
                    for (c, p) in w.contribution.iter_mut().zip(per_dim) {
                        *c += p;
                    }
                    RowSpread {
                        spread: sum_up(&[row, *spread]),
                        form: Form::MeanValue,
                    }
                }
                None => jac.row_spread(r, &mut w.contribution),
            };
            w.rows[r] = sum_up(&[at.d_centre[r], spread.spread]);
            if w.rows[r] > delta {
                delta = w.rows[r];
                form = spread.form;
                w.worst_row.copy_from_slice(&w.contribution);
            }
        }
        (delta, form)
    }

    /// The next state `f(c, k(c))` of box `b`'s centre alone, as computed
    /// (`f`, `n × batch`) widened by its rounding bound: the bound at the
    /// centre that no box containing it can beat, so that only it may stop
    /// bisection (with the box's own next states it is as loose as the box).
    fn centre_next(&self, f: &[f64], b: usize, batch: usize) -> Vec<Interval> {
        (0..self.job.n())
            .map(|j| {
                let (y, e) = (f[j * batch + b], self.point.source[j]);
                Interval::new((y - e).next_down(), (y + e).next_up())
            })
            .collect()
    }

    /// The network's backward lines (docs/design.md §1.4, "backward form")
    /// for the rows of `f̂` whose `∂f̂_r/∂v` is a non-zero point `w` over
    /// the box (`jfh`, `n × (n + m̂)`), each with an enclosure of `w·k̂(c)`
    /// for the exact network: the computed `k̂(c)` within its rounding bound.
    /// Only for rows where the affine form's relaxation term `Σ_v |w_v|·ρ_v`
    /// could move the barrier-side bound by [`BACKWARD_FLOOR`] of `η`
    /// (through `L_B`): elsewhere the backward pass would cost as much as
    /// the forward one for nothing (a choice of effort, never of soundness).
    fn backward_lines<'w>(
        &self,
        khat: &Mlp,
        at: &BoxAt,
        jfh: &[Interval],
        rho: &[f64],
        enc: &EncloseWs,
        ws: &'w mut CrownWs,
    ) -> Vec<Option<LinearBound<'w>>> {
        let (n, mh) = (self.job.n(), self.job.m_target());
        let mut lines = vec![None; n];
        if !(self.affine && self.backward) {
            return lines;
        }
        let floor = BACKWARD_FLOOR * self.job.spec().barrier.eta / self.l_b.value.get();
        let (mut dirs, mut rows) = (Vec::new(), Vec::new());
        for r in 0..n {
            let w = &jfh[r * (n + mh) + n..(r + 1) * (n + mh)];
            let relaxation: f64 = w.iter().zip(rho).map(|(w, p)| w.mag() * p).sum();
            // A NaN either way computes the lines.
            let matters = relaxation.partial_cmp(&floor) != Some(std::cmp::Ordering::Less);
            if matters && w.iter().all(|v| v.lo() == v.hi()) && w.iter().any(|v| v.lo() != 0.0) {
                dirs.extend(w.iter().map(|v| v.lo()));
                rows.push(r);
            }
        }
        if rows.is_empty() {
            return lines;
        }
        khat.crown(enc, at.centres, at.radii, at.batch, at.b, &dirs, ws);
        let ws = &*ws;
        for (i, r) in rows.into_iter().enumerate() {
            let centre = (0..mh).fold(Interval::ZERO, |s, v| {
                let k = at.khat_centres[v * at.batch + at.b];
                let k = Interval::new(
                    (k - at.khat_rounding).next_down(),
                    (k + at.khat_rounding).next_up(),
                );
                s + k * dirs[i * mh + v]
            });
            lines[r] = Some(LinearBound {
                lower_coef: &ws.lower_coef[i * n..(i + 1) * n],
                lower_cst: ws.lower_cst[i],
                upper_coef: &ws.upper_coef[i * n..(i + 1) * n],
                upper_cst: ws.upper_cst[i],
                centre,
            });
        }
        lines
    }

    /// For a simulated target, how far `f̂(x, k̂(x))` may be from its value at
    /// the box's centre: `L_x̂·max_j r_j + L_û·max_v Σ_j |[J_k̂]_vj|·r_j`, with
    /// `[J_k̂]` the network's Jacobian enclosure on the box (its own
    /// `L_k̂,cell`, not the global one), rounded up. Also each dimension's
    /// share (`L_x̂·r_j + L_û·max_v |[J_k̂]_vj|·r_j`), to choose a bisection.
    fn simulated_spread(
        &self,
        enc: &EncloseWs,
        b: usize,
        batch: usize,
        radii: &[f64],
    ) -> (f64, Vec<f64>) {
        let (n, mh) = (self.job.n(), self.job.m_target());
        let (l_x, l_u) = (self.consts.l_xh.value.get(), self.consts.l_uh.value.get());
        let r = |j: usize| radii[j * batch + b];
        let jac_mag = |v: usize, j: usize| {
            let k = (b * mh + v) * n + j;
            (enc.jac_mid[k].abs() + enc.jac_rad[k]).next_up()
        };
        let k_spread = Bound::sup((0..mh).map(|v| {
            let terms: Vec<f64> = (0..n).map(|j| mul_up(jac_mag(v, j), r(j))).collect();
            sum_up(&terms)
        }));
        let spread = sum_up(&[
            mul_up(l_x, Bound::sup((0..n).map(r)).get()),
            mul_up(l_u, k_spread.get()),
        ]);
        let shares: Vec<f64> = (0..n)
            .map(|j| l_x * r(j) + l_u * Bound::sup((0..mh).map(|v| jac_mag(v, j))).get() * r(j))
            .collect();
        (spread, shares)
    }

    /// The local bounds of one box: `δ` with `‖d(x)‖ ≤ δ` for every `x` in
    /// it, and its bound on `B(f̂) − B(f)`.
    pub fn box_bound(&self, khat: &Mlp, b: &BoxN) -> BoxBounds {
        let ev = &self.evaluate(khat, std::slice::from_ref(b), &mut Scratch::new())[0];
        BoxBounds {
            delta: ev.delta,
            global: ev.global,
            gradient: ev.gradient,
            centre: ev.centre_bound.get(),
        }
    }
}
