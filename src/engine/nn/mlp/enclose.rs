//! Batched enclosures of a network's outputs and Jacobian over boxes:
//! affine forms of the input through the layers, with the ReLU and output
//! clamp relaxations, and an interval backward pass, on dgemm with bounded
//! rounding (docs/design.md §1.4). A child of `mlp`, so that it reads the
//! network's private layers as the exact evaluation does.

use crate::engine::num::gemm::dgemm;

use super::super::relax::clamp_relaxation;
use super::{Mlp, gamma};

/// Round a non-negative radius up by one ulp, keeping an exact zero exact.
/// A zero radius here comes from equal ends or zero factors, where it is
/// exact; `0.0.next_up()` would be a subnormal, and subnormals in the
/// matrix products are an order of magnitude slower on x86.
fn rad_up(r: f64) -> f64 {
    if r == 0.0 { 0.0 } else { r.next_up() }
}

/// The derivative of a piecewise-linear unit over an interval of its input:
/// exactly 1, exactly 0, or anything in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slope {
    Zero,
    One,
    Unknown,
}

/// Reused buffers of [`Mlp::enclose_batch`].
#[derive(Debug, Default)]
pub struct EncloseWs {
    sym: Vec<f64>,
    cst: Vec<f64>,
    err: Vec<f64>,
    zsym: Vec<f64>,
    zcst: Vec<f64>,
    zerr: Vec<f64>,
    slopes: Vec<Vec<Slope>>,
    /// Per layer, `rows × batch`: the enclosure `[pre_lo, pre_hi]` of each
    /// unit's pre-activation over its box (what the slopes were read from,
    /// and what the backward bound of `nn::crown` relaxes over).
    pub(in crate::engine::nn) pre_lo: Vec<Vec<f64>>,
    pub(in crate::engine::nn) pre_hi: Vec<Vec<f64>>,
    gmid: Vec<f64>,
    grad: Vec<f64>,
    gmid2: Vec<f64>,
    grad2: Vec<f64>,
    colmax: Vec<f64>,
    /// Output enclosure, `m × batch`: lower and upper ends.
    pub out_lo: Vec<f64>,
    pub out_hi: Vec<f64>,
    /// Jacobian enclosure, `(batch·m) × n` row-major: midpoints and radii.
    pub jac_mid: Vec<f64>,
    pub jac_rad: Vec<f64>,
    /// The outputs (after the clamp) as affine forms of the input: for every
    /// `x` of box `b`, exact output `i` lies in
    /// `Σ_k out_coef[(b·m + i)·n + k]·(x_k − c_k) + out_cst[b·m + i] ± out_err[b·m + i]`
    /// (docs/design.md §1.4, "affine form"). An infinite `out_err` means none.
    pub out_coef: Vec<f64>,
    pub out_cst: Vec<f64>,
    pub out_err: Vec<f64>,
    /// `batch × n`: how much of the units' relaxation error each input's
    /// half-width drives — every undecided unit's error (`−λ·l` for a ReLU,
    /// half the gap for the output clamp) split over
    /// the inputs in proportion to its reach `|A_k|·r_k` along each. Where a
    /// bisection would shrink the affine form's error most; a heuristic for
    /// where to split, never part of a bound.
    pub relax_share: Vec<f64>,
}

impl Mlp {
    /// Exact-as-f64 forward pass of a batch: `xs` is `n × batch` (one row per
    /// coordinate), `out` is `m × batch`.
    pub fn eval_batch(
        &self,
        xs: &[f64],
        batch: usize,
        a: &mut Vec<f64>,
        z: &mut Vec<f64>,
        out: &mut [f64],
    ) {
        a.clear();
        a.extend_from_slice(&xs[..self.input_dim() * batch]);
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            z.resize(layer.rows * batch, 0.0);
            for r in 0..layer.rows {
                z[r * batch..(r + 1) * batch].fill(layer.b[r]);
            }
            dgemm(
                layer.rows,
                layer.cols,
                batch,
                &layer.w,
                (layer.cols as isize, 1),
                a,
                (batch as isize, 1),
                1.0,
                z,
            );
            if l < last {
                z.iter_mut().for_each(|v| *v = v.max(0.0));
                std::mem::swap(a, z);
            }
        }
        for j in 0..self.output_dim() {
            for b in 0..batch {
                out[j * batch + b] = z[j * batch + b].clamp(self.lower[j], self.upper[j]);
            }
        }
    }

    /// Sound enclosures of the outputs and of the (Clarke) Jacobian over a
    /// batch of boxes `centers ± radii` (each `n × batch`).
    ///
    /// Forward, every unit is carried as an affine form of the input with an
    /// error radius, `a(x) = A·(x − c) + a₀ ± e` (symbolic intervals): a
    /// stable ReLU passes it on exactly, an unstable one on `[l, u]` is
    /// relaxed to `λ·z + [0, max(−λl, (1−λ)u)]` with `λ = u/(u − l)`, which
    /// holds for any `λ ∈ [0, 1]`, so the rounding of `λ` does not matter.
    /// Plain midpoint–radius intervals lose the correlation between units at
    /// every layer and blow up with depth (a 4×200 network over a 1e-3 cell
    /// was unstable almost everywhere); the affine form keeps it. All
    /// products run on dgemm, their rounding bounded by [`gamma`]. Backward,
    /// a ReLU or clamp whose input interval straddles its kink has slope
    /// `[0, 1]`.
    pub fn enclose_batch(&self, centers: &[f64], radii: &[f64], batch: usize, ws: &mut EncloseWs) {
        self.forward_affine(centers, radii, batch, ws);
        self.backward_jacobian(batch, ws);
        let n = self.input_dim();
        let m = self.output_dim();
        ws.jac_mid.clear();
        ws.jac_mid.extend_from_slice(&ws.gmid[..batch * m * n]);
        ws.jac_rad.clear();
        ws.jac_rad.extend_from_slice(&ws.grad[..batch * m * n]);
    }

    /// The forward pass of [`Mlp::enclose_batch`]: each layer's pre-activations
    /// as affine forms, their slopes recorded in `ws.slopes`, and the output
    /// enclosure in `ws.out_lo`/`ws.out_hi`.
    fn forward_affine(&self, centers: &[f64], radii: &[f64], batch: usize, ws: &mut EncloseWs) {
        let n = self.input_dim();
        let bn = batch * n;
        // The layer input: `sym` is `cols × (batch·n)`, `cst` and `err` are `cols × batch`.
        ws.sym.clear();
        ws.sym.resize(n * bn, 0.0);
        for k in 0..n {
            for b in 0..batch {
                ws.sym[k * bn + b * n + k] = 1.0;
            }
        }
        ws.cst.clear();
        ws.cst.extend_from_slice(&centers[..n * batch]);
        ws.err.clear();
        ws.err.resize(n * batch, 0.0);
        ws.slopes.resize_with(self.layers.len(), Vec::new);
        ws.pre_lo.resize_with(self.layers.len(), Vec::new);
        ws.pre_hi.resize_with(self.layers.len(), Vec::new);
        ws.relax_share.clear();
        ws.relax_share.resize(bn, 0.0);
        for l in 0..self.layers.len() {
            self.layer_products(l, radii, batch, ws);
            self.activate_layer(l, radii, batch, ws);
        }
    }

    /// `z = W·a + b` as an affine form (`zsym`, `zcst`, `zerr`), and in
    /// `colmax` per box a bound on the layer inputs' magnitudes for the
    /// products' rounding bound.
    fn layer_products(&self, l: usize, radii: &[f64], batch: usize, ws: &mut EncloseWs) {
        let layer = &self.layers[l];
        let (rows, cols) = (layer.rows, layer.cols);
        let n = self.input_dim();
        let bn = batch * n;
        let g_n = gamma(n);
        ws.colmax.clear();
        ws.colmax.resize(batch, 0.0);
        for j in 0..cols {
            for b in 0..batch {
                let reach: f64 = (0..n)
                    .map(|k| ws.sym[j * bn + b * n + k].abs() * radii[k * batch + b])
                    .sum();
                let v = (reach + ws.cst[j * batch + b].abs() + ws.err[j * batch + b]) * (1.0 + g_n);
                ws.colmax[b] = ws.colmax[b].max(v);
            }
        }
        ws.zsym.resize(rows * bn, 0.0);
        ws.zcst.resize(rows * batch, 0.0);
        ws.zerr.resize(rows * batch, 0.0);
        let lda = (cols as isize, 1);
        dgemm(
            rows,
            cols,
            bn,
            &layer.w,
            lda,
            &ws.sym,
            (bn as isize, 1),
            0.0,
            &mut ws.zsym,
        );
        for r in 0..rows {
            ws.zcst[r * batch..(r + 1) * batch].fill(layer.b[r]);
        }
        let ldb = (batch as isize, 1);
        dgemm(
            rows,
            cols,
            batch,
            &layer.w,
            lda,
            &ws.cst,
            ldb,
            1.0,
            &mut ws.zcst,
        );
        dgemm(
            rows,
            cols,
            batch,
            &layer.abs_w,
            lda,
            &ws.err,
            ldb,
            0.0,
            &mut ws.zerr,
        );
    }

    /// Each unit of layer `l` through its ReLU (or, on the output, the clamp
    /// to Û): its slope over the box, and either the next layer's input form
    /// or the output enclosure.
    fn activate_layer(&self, l: usize, radii: &[f64], batch: usize, ws: &mut EncloseWs) {
        let layer = &self.layers[l];
        let rows = layer.rows;
        let n = self.input_dim();
        let bn = batch * n;
        let g = gamma(layer.cols + 1);
        let g_n = gamma(n);
        let is_last = l + 1 == self.layers.len();
        let mut slopes = std::mem::take(&mut ws.slopes[l]);
        slopes.clear();
        ws.pre_lo[l].resize(rows * batch, 0.0);
        ws.pre_hi[l].resize(rows * batch, 0.0);
        if is_last {
            ws.out_lo.resize(rows * batch, 0.0);
            ws.out_hi.resize(rows * batch, 0.0);
            ws.out_coef.resize(batch * rows * n, 0.0);
            ws.out_cst.resize(batch * rows, 0.0);
            ws.out_err.resize(batch * rows, 0.0);
        } else {
            ws.sym.resize(rows * bn, 0.0);
            ws.cst.resize(rows * batch, 0.0);
            ws.err.resize(rows * batch, 0.0);
        }
        for r in 0..rows {
            let row_sum = layer.row_sums[r];
            let (floor, ceil) = if is_last {
                (self.lower[r], self.upper[r])
            } else {
                (0.0, f64::INFINITY)
            };
            for b in 0..batch {
                let i = r * batch + b;
                let zs = &ws.zsym[r * bn + b * n..r * bn + (b + 1) * n];
                // The products W·A, W·a₀ + b and |W|·e, each off by at
                // most γ·|W|·(their operands) ≤ γ·row_sum·colmax.
                let e = rad_up(ws.zerr[i] + 3.0 * g * (row_sum * ws.colmax[b] + layer.b[r].abs()));
                let reach: f64 = zs
                    .iter()
                    .enumerate()
                    .map(|(k, v)| v.abs() * radii[k * batch + b])
                    .sum();
                let rad = rad_up((reach + e) * (1.0 + g_n));
                let zc = ws.zcst[i];
                let lo = (zc - rad).next_down();
                let hi = (zc + rad).next_up();
                let slope = Slope::over(lo, hi, floor, ceil);
                slopes.push(slope);
                ws.pre_lo[l][i] = lo;
                ws.pre_hi[l][i] = hi;
                let error = match slope {
                    Slope::Unknown if is_last => clamp_relaxation(lo, hi, floor, ceil)
                        .map_or(0.0, |g| 0.5 * g.gap_hi - 0.5 * g.gap_lo),
                    Slope::Unknown => -hi * lo / (hi - lo),
                    _ => 0.0,
                };
                if error > 0.0 && reach > 0.0 {
                    let share = &mut ws.relax_share[b * n..(b + 1) * n];
                    for (k, (s, v)) in share.iter_mut().zip(zs).enumerate() {
                        *s += error * v.abs() * radii[k * batch + b] / reach;
                    }
                }
                let unit = Unit {
                    zc,
                    lo,
                    hi,
                    e,
                    reach,
                    g_n,
                };
                if is_last {
                    ws.out_lo[i] = lo.clamp(floor, ceil);
                    ws.out_hi[i] = hi.clamp(floor, ceil);
                    let k = b * rows + r;
                    let out = &mut ws.out_coef[k * n..(k + 1) * n];
                    (ws.out_cst[k], ws.out_err[k]) = unit.clamped(slope, floor, ceil, zs, out);
                    continue;
                }
                let out = &mut ws.sym[r * bn + b * n..r * bn + (b + 1) * n];
                (ws.cst[i], ws.err[i]) = unit.relu(slope, zs, out);
            }
        }
        ws.slopes[l] = slopes;
    }

    /// The backward pass of [`Mlp::enclose_batch`]: the interval Jacobian
    /// `G ← G · D_l · W_l` from the output side, `G` stacked over boxes, left
    /// in `ws.gmid`/`ws.grad` (`(batch·m) × n`).
    fn backward_jacobian(&self, batch: usize, ws: &mut EncloseWs) {
        self.seed_output_gradient(batch, ws);
        for l in (0..self.layers.len() - 1).rev() {
            let rows = self.layers[l].rows;
            let m = self.output_dim();
            for b in 0..batch {
                for i in 0..m {
                    let row = (b * m + i) * rows;
                    for j in 0..rows {
                        hull_with_zero(
                            ws.slopes[l][j * batch + b],
                            &mut ws.gmid[row + j],
                            &mut ws.grad[row + j],
                        );
                    }
                }
            }
            self.propagate_gradient(l, batch, ws);
        }
    }

    /// `G = D_out · W_last`: the output layer's weights through the clamp's slopes.
    fn seed_output_gradient(&self, batch: usize, ws: &mut EncloseWs) {
        let m = self.output_dim();
        let last = &self.layers[self.layers.len() - 1];
        let h = last.cols;
        ws.gmid.resize(batch * m * h, 0.0);
        ws.grad.resize(batch * m * h, 0.0);
        let out_slopes = &ws.slopes[self.layers.len() - 1];
        for b in 0..batch {
            for i in 0..m {
                let s = out_slopes[i * batch + b];
                let row = (b * m + i) * h;
                for j in 0..h {
                    let w = last.w[i * h + j];
                    let (gm, gr) = match s {
                        Slope::One => (w, 0.0),
                        Slope::Zero => (0.0, 0.0),
                        Slope::Unknown => (0.5 * w, rad_up(0.5 * w.abs())),
                    };
                    ws.gmid[row + j] = gm;
                    ws.grad[row + j] = gr;
                }
            }
        }
    }

    /// `G ← G · W_l` in midpoint–radius form, with the products' rounding bound.
    fn propagate_gradient(&self, l: usize, batch: usize, ws: &mut EncloseWs) {
        let layer = &self.layers[l];
        let (rows, cols) = (layer.rows, layer.cols);
        let k = batch * self.output_dim();
        ws.gmid2.resize(k * cols, 0.0);
        ws.grad2.resize(k * cols, 0.0);
        let (lda, ldb) = ((rows as isize, 1), (cols as isize, 1));
        dgemm(
            k,
            rows,
            cols,
            &ws.gmid,
            lda,
            &layer.w,
            ldb,
            0.0,
            &mut ws.gmid2,
        );
        dgemm(
            k,
            rows,
            cols,
            &ws.grad,
            lda,
            &layer.abs_w,
            ldb,
            0.0,
            &mut ws.grad2,
        );
        let g = gamma(rows);
        for q in 0..k {
            let gmax = ws.gmid[q * rows..(q + 1) * rows]
                .iter()
                .fold(0.0f64, |a, v| a.max(v.abs()));
            for c in 0..cols {
                let i = q * cols + c;
                let err = g * (gmax * layer.col_sums[c] + ws.grad2[i]);
                ws.grad2[i] = rad_up(ws.grad2[i] + err);
            }
        }
        std::mem::swap(&mut ws.gmid, &mut ws.gmid2);
        std::mem::swap(&mut ws.grad, &mut ws.grad2);
    }
}

/// `G · D`: where the slope is unknown, the hull of 0 and the entry.
fn hull_with_zero(slope: Slope, mid: &mut f64, rad: &mut f64) {
    match slope {
        Slope::One => {}
        Slope::Zero => {
            *mid = 0.0;
            *rad = 0.0;
        }
        Slope::Unknown => {
            let lo = (*mid - *rad).min(0.0);
            let hi = (*mid + *rad).max(0.0);
            let m = 0.5 * lo + 0.5 * hi;
            *mid = m;
            *rad = rad_up((hi - m).max(m - lo));
        }
    }
}

/// One hidden unit's pre-activation over a box: centre `zc`, enclosure
/// `[lo, hi]`, error radius `e`, the reach `reach` of its linear part.
struct Unit {
    zc: f64,
    lo: f64,
    hi: f64,
    e: f64,
    reach: f64,
    g_n: f64,
}

impl Unit {
    /// The ReLU's output as an affine form: its linear part written to
    /// `out`, and its constant and error radius returned.
    fn relu(&self, slope: Slope, zs: &[f64], out: &mut [f64]) -> (f64, f64) {
        let Unit {
            zc,
            lo,
            hi,
            e,
            reach,
            g_n,
        } = *self;
        match slope {
            Slope::One => {
                out.copy_from_slice(zs);
                (zc, e)
            }
            Slope::Zero => {
                out.fill(0.0);
                (0.0, 0.0)
            }
            Slope::Unknown => {
                // relu(z) − λz ∈ [0, top] on [lo, hi] for any λ in [0, 1].
                let lambda = (hi / (hi - lo)).clamp(0.0, 1.0);
                let top = (-lambda * lo)
                    .next_up()
                    .max(((1.0 - lambda) * hi).next_up());
                for (o, v) in out.iter_mut().zip(zs) {
                    *o = lambda * v;
                }
                // λ·e, half the relaxation's width, and the rounding of the
                // products by λ just made.
                let slack = 4.0 * f64::EPSILON * (lambda * (reach + zc.abs() + e) + top);
                (
                    lambda * zc + 0.5 * top,
                    rad_up((lambda * e + 0.5 * top + slack) * (1.0 + g_n)),
                )
            }
        }
    }
}

impl Unit {
    /// The output unit through `clamp(·, floor, ceil)` as an affine form,
    /// like [`Unit::relu`] but with [`clamp_relaxation`] where the clamp may
    /// be active: `clamp(z) = λz + g`, `g ∈ [gap_lo, gap_hi]`, so the form is
    /// `λ·A·(x − c) + λ·z_c + mid(g) ± (λe + half(g) + slack)`. The slack
    /// covers the rounding of the stored `λ·A_k` (within `u·λ·reach` in
    /// total), of `λ·z_c + mid(g)` and of the half-width, each a few `u` of
    /// the magnitudes it names.
    fn clamped(
        &self,
        slope: Slope,
        floor: f64,
        ceil: f64,
        zs: &[f64],
        out: &mut [f64],
    ) -> (f64, f64) {
        let Unit {
            zc,
            lo,
            hi,
            e,
            reach,
            g_n,
        } = *self;
        match (slope, clamp_relaxation(lo, hi, floor, ceil)) {
            (Slope::One, _) => {
                out.copy_from_slice(zs);
                (zc, e)
            }
            (Slope::Zero, _) => {
                out.fill(0.0);
                (zc.clamp(floor, ceil), 0.0)
            }
            (Slope::Unknown, None) => {
                out.fill(0.0);
                (0.0, f64::INFINITY)
            }
            (Slope::Unknown, Some(g)) => {
                let lambda = g.lambda;
                for (o, v) in out.iter_mut().zip(zs) {
                    *o = lambda * v;
                }
                let mid = 0.5 * g.gap_lo + 0.5 * g.gap_hi;
                let half = (0.5 * g.gap_hi - 0.5 * g.gap_lo).next_up();
                let slack = 4.0
                    * f64::EPSILON
                    * (lambda * (reach + zc.abs() + e) + g.gap_lo.abs() + g.gap_hi.abs());
                (
                    lambda * zc + mid,
                    rad_up((lambda * e + half + slack) * (1.0 + g_n)),
                )
            }
        }
    }
}

impl Slope {
    /// The slope of `clamp(·, floor, ceil)` over `[lo, hi]`.
    fn over(lo: f64, hi: f64, floor: f64, ceil: f64) -> Slope {
        if lo >= floor && hi <= ceil {
            Slope::One
        } else if hi <= floor || lo >= ceil {
            Slope::Zero
        } else {
            Slope::Unknown
        }
    }
}
