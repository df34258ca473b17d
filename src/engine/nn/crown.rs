//! A backward linear bound of the network (CROWN; docs/design.md §1.4,
//! "backward form"): for a box `c ± r` and a direction `w` of the output
//! space, lines `a_L·(x − c) + b_L ≤ w·k̂(x) ≤ a_U·(x − c) + b_U` that hold
//! at every `x` of the box, for the exact network with its output clamp.
//!
//! The upper line is built from the output back. Each unit's output
//! `σ(z_j)` (ReLU, or the clamp to `Û` on the output layer) has a
//! coefficient `λ_j`; the unit takes its upper line where `λ_j ≥ 0` and its
//! lower line where `λ_j < 0` ([`unit_bounds`], over the enclosure of its
//! pre-activation that [`Mlp::enclose_batch`] left), so that
//! `λ_j·σ(z_j) ≤ μ_j·z_j + λ_j·offset_j` with `μ_j = λ_j·slope_j`; the
//! affine map before it turns `μ·z` into `(μ·W)·a + μ·b`. The lower line is
//! the upper line of `−w`, negated. The forward affine form adds every
//! unit's relaxation error in magnitude (`|W|·e`) whatever the sign it
//! reaches the output with; here each unit is relaxed on the side the bound
//! needs, so errors of opposite signs do not add.
//!
//! Rounding: the lines hold for the coefficients as stored, every
//! difference between them and the exact products being moved into the
//! constant, which is rounded up at the end:
//! - `μ_j = λ_j·slope_j` is within `u·|μ_j|`: it costs `EPSILON·|μ_j|·mag(z_j)`
//!   (nothing where the slope is 0 or 1, which is exact);
//! - the product `μ·W` (dgemm) is within `γ·Σ_j |μ_j||W_jc| ≤
//!   γ·max|μ|·colsum_c` per entry: it costs that times the magnitude of the
//!   layer's input (`max(pre_hi, 0)` of the layer before, `r` at the input);
//! - each sum into the constant (`Σ λ_j·offset_j`, `Σ μ_j·b_j`) is within
//!   `γ·Σ|terms|`, and each addition to the running constant within `u` of
//!   its result;
//! - the first layer's centre value `W_1·c + b_1` is computed, within
//!   `γ·(Σ|W_1||c| + |b_1|)`, which costs `Σ_j |μ_j|·` that.
//!
//! A unit with a non-zero coefficient whose pre-activation has no finite
//! enclosure makes the bound infinite.

use crate::engine::num::gemm::dgemm;
use crate::engine::num::interval::sum_up;

use super::mlp::{EncloseWs, Mlp, gamma};
use super::relax::{UnitBounds, unit_bounds};

/// Reused buffers and the results of [`Mlp::crown`].
#[derive(Debug, Default)]
pub struct CrownWs {
    /// `2q × width`: the coefficients on the current layer's units, rows
    /// `0..q` for the directions `w`, rows `q..2q` for `−w`.
    lam: Vec<f64>,
    next: Vec<f64>,
    /// Per row of `lam`: the constant so far and a bound on its rounding.
    cst: Vec<f64>,
    err: Vec<f64>,
    units: Vec<Option<UnitBounds>>,
    /// The first layer's pre-activations at the centre, and their rounding bounds.
    centre: Vec<f64>,
    centre_err: Vec<f64>,
    /// `q × n` and `q`: `w_i·k̂(x) ≤ upper_coef_i·(x − c) + upper_cst_i` on the box.
    pub upper_coef: Vec<f64>,
    pub upper_cst: Vec<f64>,
    /// `q × n` and `q`: `w_i·k̂(x) ≥ lower_coef_i·(x − c) + lower_cst_i` on the box.
    pub lower_coef: Vec<f64>,
    pub lower_cst: Vec<f64>,
}

impl CrownWs {
    /// Add a sum `s` computed within `err` to the constant of row `k`.
    fn add(&mut self, k: usize, s: f64, err: f64) {
        self.cst[k] += s;
        self.err[k] += err + f64::EPSILON * self.cst[k].abs();
    }
}

impl Mlp {
    /// Backward linear bounds of `w_i·k̂` on box `b` of the batch that
    /// `enc` last enclosed (`centers ± radii`, each `n × batch`, as given to
    /// [`Mlp::enclose_batch`]), for the `q` directions `dirs` (`q × m̂`,
    /// row-major), into `ws`. A bound that could not be made is infinite.
    // The box is named by the batch it was enclosed in, as the enclosure holds it.
    #[allow(clippy::too_many_arguments)]
    pub fn crown(
        &self,
        enc: &EncloseWs,
        centers: &[f64],
        radii: &[f64],
        batch: usize,
        b: usize,
        dirs: &[f64],
        ws: &mut CrownWs,
    ) {
        let m = self.output_dim();
        let q = dirs.len() / m;
        let k = 2 * q;
        ws.lam.clear();
        ws.lam.extend_from_slice(&dirs[..q * m]);
        ws.lam.extend(dirs[..q * m].iter().map(|v| -v));
        ws.cst.clear();
        ws.cst.resize(k, 0.0);
        ws.err.clear();
        ws.err.resize(k, 0.0);
        for l in (0..self.layers().len()).rev() {
            self.crown_activation(l, enc, batch, b, k, ws);
            if l > 0 {
                self.crown_affine(l, enc, batch, b, k, ws);
            } else {
                self.crown_input(centers, radii, batch, b, k, ws);
            }
        }
        self.crown_finish(q, ws);
    }

    /// `λ·σ(z) ≤ μ·z + λ·offset` through the units of layer `l`.
    fn crown_activation(
        &self,
        l: usize,
        enc: &EncloseWs,
        batch: usize,
        b: usize,
        k: usize,
        ws: &mut CrownWs,
    ) {
        let rows = self.layers()[l].rows;
        let is_last = l + 1 == self.layers().len();
        let (lo, hi) = (&enc.pre_lo[l], &enc.pre_hi[l]);
        ws.units.clear();
        for j in 0..rows {
            let (floor, ceil) = if is_last {
                (self.lower()[j], self.upper()[j])
            } else {
                (0.0, f64::INFINITY)
            };
            let i = j * batch + b;
            ws.units.push(unit_bounds(lo[i], hi[i], floor, ceil));
        }
        let g = gamma(rows);
        for kk in 0..k {
            let (mut sum, mut abs, mut scaled) = (0.0, 0.0, 0.0);
            for (j, v) in ws.lam[kk * rows..(kk + 1) * rows].iter_mut().enumerate() {
                if *v == 0.0 {
                    continue;
                }
                let Some(unit) = ws.units[j] else {
                    sum = f64::INFINITY;
                    *v = 0.0;
                    continue;
                };
                let line = if *v >= 0.0 { unit.upper } else { unit.lower };
                let p = *v * line.offset;
                sum += p;
                abs += p.abs();
                let mu = *v * line.slope;
                if line.slope != 0.0 && line.slope != 1.0 {
                    let i = j * batch + b;
                    scaled += mu.abs() * lo[i].abs().max(hi[i].abs());
                }
                *v = mu;
            }
            ws.add(kk, sum, g * abs + f64::EPSILON * scaled);
        }
    }

    /// `μ·(W·a + b) = (μ·W)·a + μ·b` for a hidden layer `l > 0`, whose inputs
    /// `a` are the ReLU outputs of layer `l − 1`.
    fn crown_affine(
        &self,
        l: usize,
        enc: &EncloseWs,
        batch: usize,
        b: usize,
        k: usize,
        ws: &mut CrownWs,
    ) {
        let layer = &self.layers()[l];
        let (rows, cols) = (layer.rows, layer.cols);
        let g = gamma(rows);
        let input_reach: f64 = (0..cols)
            .map(|c| layer.col_sums[c] * enc.pre_hi[l - 1][c * batch + b].max(0.0))
            .sum();
        for kk in 0..k {
            let mu = &ws.lam[kk * rows..(kk + 1) * rows];
            let (mut sum, mut abs, mut most) = (0.0, 0.0, 0.0f64);
            for (v, bias) in mu.iter().zip(&layer.b) {
                let p = v * bias;
                sum += p;
                abs += p.abs();
                most = most.max(v.abs());
            }
            ws.add(kk, sum, g * (abs + most * input_reach));
        }
        self.crown_product(l, k, ws);
    }

    /// `μ·(W_1·x + b_1) = (μ·W_1)·(x − c) + μ·(W_1·c + b_1)` at the input.
    fn crown_input(
        &self,
        centers: &[f64],
        radii: &[f64],
        batch: usize,
        b: usize,
        k: usize,
        ws: &mut CrownWs,
    ) {
        let layer = &self.layers()[0];
        let (rows, n) = (layer.rows, layer.cols);
        let g_in = gamma(n + 1);
        ws.centre.clear();
        ws.centre_err.clear();
        for j in 0..rows {
            let (mut s, mut abs) = (-0.0, layer.b[j].abs());
            for (w, kk) in layer.row(j).iter().zip(0..n) {
                let p = w * centers[kk * batch + b];
                s += p;
                abs += p.abs();
            }
            ws.centre.push(s + layer.b[j]);
            ws.centre_err.push(g_in * abs);
        }
        let g = gamma(rows);
        let input_reach: f64 = (0..n)
            .map(|c| layer.col_sums[c] * radii[c * batch + b])
            .sum();
        for kk in 0..k {
            let mu = &ws.lam[kk * rows..(kk + 1) * rows];
            let (mut sum, mut abs, mut most, mut carried) = (0.0, 0.0, 0.0f64, 0.0);
            for ((v, z), e) in mu.iter().zip(&ws.centre).zip(&ws.centre_err) {
                let p = v * z;
                sum += p;
                abs += p.abs();
                most = most.max(v.abs());
                carried += v.abs() * e;
            }
            ws.add(kk, sum, g * (abs + most * input_reach) + carried * 1.01);
        }
        self.crown_product(0, k, ws);
    }

    /// `λ ← μ·W_l` (dgemm; its rounding is charged by the caller).
    fn crown_product(&self, l: usize, k: usize, ws: &mut CrownWs) {
        let layer = &self.layers()[l];
        let (rows, cols) = (layer.rows, layer.cols);
        ws.next.clear();
        ws.next.resize(k * cols, 0.0);
        dgemm(
            k,
            rows,
            cols,
            &ws.lam,
            (rows as isize, 1),
            &layer.w,
            (cols as isize, 1),
            0.0,
            &mut ws.next,
        );
        std::mem::swap(&mut ws.lam, &mut ws.next);
    }

    /// The rows of `λ` (now on `x − c`) and their constants as the lines.
    fn crown_finish(&self, q: usize, ws: &mut CrownWs) {
        let n = self.input_dim();
        let line = |ws: &CrownWs, kk: usize| {
            let coef = &ws.lam[kk * n..(kk + 1) * n];
            let cst = sum_up(&[ws.cst[kk], ws.err[kk]]);
            if coef.iter().all(|v| v.is_finite()) && cst.is_finite() {
                cst
            } else {
                f64::INFINITY
            }
        };
        ws.upper_cst.clear();
        ws.lower_cst.clear();
        for i in 0..q {
            let (up, down) = (line(ws, i), line(ws, q + i));
            ws.upper_cst.push(up);
            ws.lower_cst.push(-down);
        }
        ws.upper_coef.clear();
        ws.upper_coef.extend_from_slice(&ws.lam[..q * n]);
        ws.lower_coef.clear();
        ws.lower_coef
            .extend(ws.lam[q * n..2 * q * n].iter().map(|v| -v));
    }
}

#[cfg(test)]
mod tests {
    use super::CrownWs;
    use crate::engine::nn::mlp::tests::random_mlp;
    use crate::engine::nn::mlp::{EncloseWs, Layer, Mlp};
    use crate::engine::num::interval::Interval;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};

    /// The lines of direction `i` at `x`, in interval arithmetic (so that
    /// their own rounding cannot hide a violation): (lower, upper).
    fn lines_at(ws: &CrownWs, i: usize, c: &[f64], x: &[f64]) -> (f64, f64) {
        let n = c.len();
        let at = |coef: &[f64], cst: f64| {
            (0..n).fold(Interval::point(cst), |s, j| {
                s + (Interval::point(x[j]) - Interval::point(c[j])) * coef[i * n + j]
            })
        };
        (
            at(&ws.lower_coef, ws.lower_cst[i]).lo(),
            at(&ws.upper_coef, ws.upper_cst[i]).hi(),
        )
    }

    /// `y = 2·relu(h + 1) − relu(h + 1)` with `h = relu(x)` on `x ∈ [−1, 1]`:
    /// `y = h + 1`. The second layer is always active, so the forward form
    /// carries `h`'s relaxation error `±1/4` through both paths in magnitude
    /// (`3/4`, an upper end of 2.5); backward, `h` has the single
    /// coefficient `2 − 1 = 1` and its chord gives `y ≤ x/2 + 3/2`, whose
    /// maximum 2 is reached at `x = 1`; below, `y ≥ x + 1` (slope 1, as
    /// `hi ≥ −lo`), exact on `[0, 1]`.
    fn two_paths() -> Mlp {
        let layers = vec![
            Layer::new(1, 1, vec![1.0], vec![0.0]),
            Layer::new(2, 1, vec![1.0, 1.0], vec![1.0, 1.0]),
            Layer::new(1, 2, vec![2.0, -1.0], vec![0.0]),
        ];
        Mlp::new(layers, vec![f64::NEG_INFINITY], vec![f64::INFINITY]).unwrap()
    }

    #[test]
    fn the_backward_bound_is_tight_where_the_forward_form_is_not() {
        let mlp = two_paths();
        let mut enc = EncloseWs::default();
        mlp.enclose_batch(&[0.0], &[1.0], 1, &mut enc);
        let forward_top = enc.out_cst[0] + enc.out_coef[0].abs() + enc.out_err[0];
        assert!(forward_top >= 2.5, "{forward_top}");
        let mut ws = CrownWs::default();
        mlp.crown(&enc, &[0.0], &[1.0], 1, 0, &[1.0], &mut ws);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(ws.upper_coef[0], 0.5) && close(ws.upper_cst[0], 1.5));
        assert!(close(ws.lower_coef[0], 1.0) && close(ws.lower_cst[0], 1.0));
        let top = ws.upper_cst[0] + ws.upper_coef[0].abs();
        assert!(top < 2.0 + 1e-12 && forward_top - top >= 0.5 - 1e-12);
        // Sampled: between the lines everywhere, on both lines somewhere.
        let (mut reach_up, mut reach_down) = (f64::INFINITY, f64::INFINITY);
        for i in 0..=1000 {
            let x = -1.0 + 2.0 * f64::from(i) / 1000.0;
            let y = mlp.eval(&[x])[0];
            let (lo, hi) = lines_at(&ws, 0, &[0.0], &[x]);
            assert!(lo <= y && y <= hi, "{y} not in [{lo}, {hi}] at {x}");
            reach_up = reach_up.min(hi - y);
            reach_down = reach_down.min(y - lo);
        }
        assert!(reach_up < 1e-12 && reach_down < 1e-12);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// Dense points of random boxes of a random 2×16 network (boxes from
        /// every unit decided to most undecided and the clamp active) lie
        /// between the lines of random directions, up to the computed
        /// network's rounding bound.
        #[test]
        fn the_lines_hold_at_dense_points_of_random_boxes(
            seed in 0u64..1000,
            log_r in -5.0f64..0.5,
        ) {
            let mlp = random_mlp(seed, &[3, 16, 16, 2]);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 11);
            let batch = 4;
            let r = 10f64.powf(log_r);
            let centres: Vec<f64> = (0..3 * batch).map(|_| rng.random_range(-1.0..1.0)).collect();
            let radii: Vec<f64> = (0..3 * batch).map(|_| r * rng.random_range(0.2..=1.0)).collect();
            let mut enc = EncloseWs::default();
            mlp.enclose_batch(&centres, &radii, batch, &mut enc);
            let dirs: Vec<f64> = (0..3 * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut ws = CrownWs::default();
            for b in 0..batch {
                mlp.crown(&enc, &centres, &radii, batch, b, &dirs, &mut ws);
                let c: Vec<f64> = (0..3).map(|k| centres[k * batch + b]).collect();
                let rad: Vec<f64> = (0..3).map(|k| radii[k * batch + b]).collect();
                let cell: Vec<Interval> = (0..3).map(|k| Interval::new(c[k] - rad[k], c[k] + rad[k])).collect();
                let rounding = mlp.rounding_bound(&cell);
                for _ in 0..500 {
                    let x: Vec<f64> = (0..3).map(|k| c[k] + rad[k] * rng.random_range(-1.0..=1.0)).collect();
                    let y = mlp.eval(&x);
                    for i in 0..3 {
                        let w = &dirs[2 * i..2 * i + 2];
                        let wy = w[0] * y[0] + w[1] * y[1];
                        let slack = (w[0].abs() + w[1].abs()) * rounding + 1e-15 * wy.abs();
                        let (lo, hi) = lines_at(&ws, i, &c, &x);
                        prop_assert!(lo - slack <= wy && wy <= hi + slack,
                            "direction {i}: {wy} not in [{lo}, {hi}]");
                    }
                }
            }
        }
    }
}
