//! The trainable controller network `k̂` in f32: batched forward and backward
//! passes on sgemm (`num::gemm`), Adam, seeded initialisation, and the
//! export to the exact f64 [`Mlp`] that is certified and served.
//!
//! Inputs are normalised to `[-1, 1]` and outputs scaled from `[-1, 1]` to the
//! input set `Û` inside the network; the export folds both into the first and
//! last layers, so the exported weights are the plain `clamp(W_L σ(…) + b_L)`.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::engine::nn::mlp::{Layer, Mlp};
use crate::engine::num::gemm::sgemm;
use crate::engine::num::sets::BoxN;

#[derive(Debug, Clone)]
pub struct Network {
    /// Layer widths `[n, h_1, …, h_k, m]`.
    pub dims: Vec<usize>,
    /// All weights and biases, layer by layer (`W` row-major, then `b`).
    pub params: Vec<f32>,
    in_center: Vec<f32>,
    in_scale: Vec<f32>,
    out_center: Vec<f32>,
    out_scale: Vec<f32>,
    out_lo: Vec<f32>,
    out_hi: Vec<f32>,
    /// `Û` itself: the exported clamp uses these f64 ends, not their f32
    /// roundings, which may lie outside `Û` (0.3 rounds up to 0.30000001192).
    output_box: BoxN,
}

/// Buffers of one forward/backward pass, reused across iterations. Inside
/// the network a batch is sample-major (`batch × width`, one row per
/// sample): every product then reads its operands along their contiguous
/// dimension, and a layer's bias and ReLU are one pass along each row.
#[derive(Debug, Default)]
pub struct Workspace {
    /// Activations per layer (index 0 is the normalised input), `batch × width`.
    a: Vec<Vec<f32>>,
    /// The last layer's affine output (before scaling and the clamp), `batch × m`.
    y: Vec<f32>,
    /// `∂L/∂z` of the layer being differentiated and `∂L/∂a` of the one
    /// below it, each `batch × (widest layer)`; swapped layer by layer.
    dz: Vec<f32>,
    da: Vec<f32>,
    /// `∂L/∂params` in the layout of `Network::params`, every entry
    /// rewritten by each backward pass.
    pub grad: Vec<f32>,
}

/// `len` elements of `v` to be overwritten: grows `v` once, never clears it
/// (a batch reuses its buffers, so a step writes no memory twice).
fn room(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

impl Network {
    /// He-uniform initialisation from a seed; the last layer starts small so
    /// that the initial controller sits near the centre of `Û`.
    pub fn new(state: &BoxN, input: &BoxN, hidden: &[usize], seed: u64) -> Network {
        let mut dims = vec![state.dim()];
        dims.extend_from_slice(hidden);
        dims.push(input.dim());
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut params = Vec::new();
        let layers = dims.len() - 1;
        for l in 0..layers {
            let (fan_in, fan_out) = (dims[l], dims[l + 1]);
            let bound = if l + 1 == layers {
                0.1 / (fan_in as f32).sqrt()
            } else {
                (6.0 / fan_in as f32).sqrt()
            };
            for _ in 0..fan_in * fan_out {
                params.push(rng.random_range(-bound..bound));
            }
            params.extend(std::iter::repeat_n(0.0, fan_out));
        }
        let half = |b: &BoxN| -> Vec<f32> {
            b.widths()
                .iter()
                .map(|w| (0.5 * w).max(1e-12) as f32)
                .collect()
        };
        let center = |b: &BoxN| b.center().iter().map(|c| *c as f32).collect();
        Network {
            in_center: center(state),
            in_scale: half(state).iter().map(|h| 1.0 / h).collect(),
            out_center: center(input),
            out_scale: half(input),
            out_lo: input.lo.iter().map(|v| *v as f32).collect(),
            out_hi: input.hi.iter().map(|v| *v as f32).collect(),
            output_box: input.clone(),
            dims,
            params,
        }
    }

    pub fn layers(&self) -> usize {
        self.dims.len() - 1
    }

    /// Make the network compute `clamp(G·x + g, Û)` (`gain` `m × n` row-major)
    /// on the whole state box, keeping the other units for training to use:
    /// output `v` is carried by unit `v` of every hidden layer, whose input is
    /// shifted to stay at least 1 above zero on the box, so that its ReLU is
    /// the identity there and the sound bound pays no relaxation for it
    /// (docs/design.md §1.7). The other units keep their random weights but
    /// neither feed the carrying units nor the output, so the network starts
    /// exactly at the affine map and the first gradient steps reach them
    /// through the last layer. Returns `false` (and changes nothing) when a
    /// hidden layer is narrower than the output.
    pub fn start_affine(&mut self, gain: &[f64], offset: &[f64]) -> bool {
        let (n, m, layers) = (self.dims[0], self.dims[self.layers()], self.layers());
        if self.dims[1..layers].iter().any(|h| *h < m) {
            return false;
        }
        // In the network's own coordinates: ξ = (x − c_in)·s_in in, z = (v − c_out)/s_out out.
        let (weights, bias): (Vec<Vec<f32>>, Vec<f32>) = (0..m)
            .map(|v| {
                let s_out = f64::from(self.out_scale[v]);
                let row: Vec<f64> = (0..n)
                    .map(|j| gain[v * n + j] / f64::from(self.in_scale[j]) / s_out)
                    .collect();
                let at_centre: f64 = (0..n)
                    .map(|j| gain[v * n + j] * f64::from(self.in_center[j]))
                    .sum();
                let b = (at_centre + offset[v] - f64::from(self.out_center[v])) / s_out;
                (row.iter().map(|w| *w as f32).collect(), b as f32)
            })
            .unzip();
        // The least the carrying unit's input reaches over ξ ∈ [−1, 1]ⁿ is
        // `b − Σ|w|`; the shift lifts it to at least 1.
        let shift: Vec<f32> = (0..m)
            .map(|v| weights[v].iter().map(|w| w.abs()).sum::<f32>() - bias[v] + 1.0)
            .collect();
        for l in 0..layers {
            let (rows, cols) = (self.dims[l + 1], self.dims[l]);
            let (w_off, b_off) = self.offsets(l);
            let first = l == 0;
            let last = l + 1 == layers;
            for r in 0..rows {
                for c in 0..cols {
                    let carrying_row = r < m;
                    let carrying_col = c < m;
                    let w = &mut self.params[w_off + r * cols + c];
                    if first && carrying_row {
                        *w = weights[r][c];
                    } else if !first && (carrying_row || carrying_col || last) {
                        *w = if r == c && carrying_row { 1.0 } else { 0.0 };
                    }
                }
                if r < m {
                    self.params[b_off + r] = match (first, last) {
                        (true, true) => bias[r],
                        (true, false) => bias[r] + shift[r],
                        (false, true) => -shift[r],
                        (false, false) => 0.0,
                    };
                }
            }
        }
        true
    }

    /// Offsets of layer `l`'s weights and biases in `params`.
    fn offsets(&self, l: usize) -> (usize, usize) {
        let mut off = 0;
        for k in 0..l {
            off += self.dims[k] * self.dims[k + 1] + self.dims[k + 1];
        }
        (off, off + self.dims[l] * self.dims[l + 1])
    }

    /// Layer `l`'s weights (`rows × cols`, row-major) and biases.
    fn layer(&self, l: usize) -> (&[f32], &[f32]) {
        let (rows, cols) = (self.dims[l + 1], self.dims[l]);
        let (w_off, b_off) = self.offsets(l);
        (
            &self.params[w_off..w_off + rows * cols],
            &self.params[b_off..b_off + rows],
        )
    }

    /// Forward pass on `xs` (`n × batch`, row-major: one row per coordinate);
    /// returns the clamped outputs `m × batch`.
    pub fn forward(&self, xs: &[f32], batch: usize, ws: &mut Workspace, out: &mut [f32]) {
        let layers = self.layers();
        let (n, m) = (self.dims[0], self.dims[layers]);
        ws.a.resize_with(layers, Vec::new);
        let input = room(&mut ws.a[0], batch * n);
        for (b, row) in input.chunks_exact_mut(n).enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (xs[j * batch + b] - self.in_center[j]) * self.in_scale[j];
            }
        }
        for l in 0..layers {
            let (rows, cols) = (self.dims[l + 1], self.dims[l]);
            let (w, bias) = self.layer(l);
            // Z = A·Wᵀ, then the bias (and for a hidden layer the ReLU) in one pass.
            let (below, above) = ws.a.split_at_mut(l + 1);
            let z = if l + 1 < layers {
                room(&mut above[0], batch * rows)
            } else {
                room(&mut ws.y, batch * rows)
            };
            let a = &below[l][..batch * cols];
            sgemm(
                batch,
                cols,
                rows,
                a,
                (cols as isize, 1),
                w,
                (1, cols as isize),
                0.0,
                z,
            );
            for row in z.chunks_exact_mut(rows) {
                if l + 1 < layers {
                    row.iter_mut()
                        .zip(bias)
                        .for_each(|(v, b)| *v = (*v + b).max(0.0));
                } else {
                    row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
                }
            }
        }
        for (b, row) in ws.y[..batch * m].chunks_exact(m).enumerate() {
            for (j, y) in row.iter().enumerate() {
                let v = y * self.out_scale[j] + self.out_center[j];
                out[j * batch + b] = v.clamp(self.out_lo[j], self.out_hi[j]);
            }
        }
    }

    /// Backward pass after [`Network::forward`]: `d_out` is `∂L/∂k̂` (`m × batch`);
    /// the parameter gradient lands in `ws.grad`. The clamp passes no gradient
    /// where it is active.
    pub fn backward(&self, d_out: &[f32], batch: usize, ws: &mut Workspace) {
        let layers = self.layers();
        let m = self.dims[layers];
        let widest = self.dims.iter().copied().max().unwrap_or(0);
        room(&mut ws.grad, self.params.len());
        room(&mut ws.dz, batch * widest);
        room(&mut ws.da, batch * widest);
        let (_, b_last) = self.offsets(layers - 1);
        let db = &mut ws.grad[b_last..b_last + m];
        db.fill(0.0);
        for (b, (dz, y)) in ws.dz[..batch * m]
            .chunks_exact_mut(m)
            .zip(ws.y.chunks_exact(m))
            .enumerate()
        {
            for (j, ((dz, y), db)) in dz.iter_mut().zip(y).zip(db.iter_mut()).enumerate() {
                let v = y * self.out_scale[j] + self.out_center[j];
                let inside = v > self.out_lo[j] && v < self.out_hi[j];
                *dz = if inside {
                    d_out[j * batch + b] * self.out_scale[j]
                } else {
                    0.0
                };
                *db += *dz;
            }
        }
        for l in (0..layers).rev() {
            let (rows, cols) = (self.dims[l + 1], self.dims[l]);
            let (w_off, _) = self.offsets(l);
            let dz = &ws.dz[..batch * rows];
            let a = &ws.a[l][..batch * cols];
            // dW = dZᵀ·A (its bias gradient was summed when dZ was made).
            let dw = &mut ws.grad[w_off..w_off + rows * cols];
            sgemm(
                rows,
                batch,
                cols,
                dz,
                (1, rows as isize),
                a,
                (cols as isize, 1),
                0.0,
                dw,
            );
            if l == 0 {
                break;
            }
            // dA = dZ·W, then through the ReLU below (a unit is active
            // exactly where its activation is positive), summing that
            // layer's bias gradient in the same pass.
            let w = &self.params[w_off..w_off + rows * cols];
            let da = &mut ws.da[..batch * cols];
            sgemm(
                batch,
                rows,
                cols,
                dz,
                (rows as isize, 1),
                w,
                (cols as isize, 1),
                0.0,
                da,
            );
            let (_, b_below) = self.offsets(l - 1);
            let db = &mut ws.grad[b_below..b_below + cols];
            db.fill(0.0);
            for (g, act) in da.chunks_exact_mut(cols).zip(a.chunks_exact(cols)) {
                for ((g, act), s) in g.iter_mut().zip(act).zip(db.iter_mut()) {
                    // A bit mask instead of a branch, so that the loop vectorises.
                    let keep = (-i32::from(*act > 0.0)) as u32;
                    *g = f32::from_bits(g.to_bits() & keep);
                    *s += *g;
                }
            }
            std::mem::swap(&mut ws.dz, &mut ws.da);
        }
    }

    /// The f64 image of this network with the normalisations folded in; this
    /// is the object that is certified, exported and served.
    pub fn to_mlp(&self) -> Mlp {
        let layers = self.layers();
        let mut out = Vec::with_capacity(layers);
        for l in 0..layers {
            let (rows, cols) = (self.dims[l + 1], self.dims[l]);
            let (w_off, b_off) = self.offsets(l);
            let mut w: Vec<f64> = self.params[w_off..w_off + rows * cols]
                .iter()
                .map(|v| *v as f64)
                .collect();
            let mut b: Vec<f64> = self.params[b_off..b_off + rows]
                .iter()
                .map(|v| *v as f64)
                .collect();
            if l == 0 {
                for r in 0..rows {
                    let mut shift = 0.0;
                    for c in 0..cols {
                        w[r * cols + c] *= self.in_scale[c] as f64;
                        shift += w[r * cols + c] * self.in_center[c] as f64;
                    }
                    b[r] -= shift;
                }
            }
            if l + 1 == layers {
                for r in 0..rows {
                    let s = self.out_scale[r] as f64;
                    for c in 0..cols {
                        w[r * cols + c] *= s;
                    }
                    b[r] = b[r] * s + self.out_center[r] as f64;
                }
            }
            out.push(Layer::new(rows, cols, w, b));
        }
        let (lower, upper) = (self.output_box.lo.clone(), self.output_box.hi.clone());
        Mlp::new(out, lower, upper).expect("the trained layers chain and the clamp is a box")
    }
}

/// Adam with the usual constants.
#[derive(Debug, Clone)]
pub struct Adam {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    pub t: u64,
    pub lr: f32,
}

impl Adam {
    pub fn new(len: usize, lr: f64) -> Adam {
        Adam {
            m: vec![0.0; len],
            v: vec![0.0; len],
            t: 0,
            lr: lr as f32,
        }
    }

    /// One step on the gradient `grad_a + grad_b` (the two halves of a
    /// batch: adding them here saves a pass). One fused pass over the
    /// parameters, split over two cores when there are enough of them.
    pub fn step(&mut self, params: &mut [f32], grad_a: &[f32], grad_b: &[f32]) {
        self.t += 1;
        let c1 = 1.0 - ADAM_B1.powi(self.t.min(1 << 20) as i32);
        let c2 = 1.0 - ADAM_B2.powi(self.t.min(1 << 20) as i32);
        let step = self.lr * c2.sqrt() / c1;
        let len = params.len();
        assert!(grad_a.len() == len && grad_b.len() == len && self.m.len() == len);
        let split = if len >= PARALLEL_ADAM { len / 2 } else { len };
        let (p0, p1) = params.split_at_mut(split);
        let (m0, m1) = self.m.split_at_mut(split);
        let (v0, v1) = self.v.split_at_mut(split);
        let (a0, a1) = grad_a.split_at(split);
        let (b0, b1) = grad_b.split_at(split);
        if p1.is_empty() {
            adam_pass(step, p0, (m0, v0), a0, b0);
        } else {
            rayon::join(
                || adam_pass(step, p0, (m0, v0), a0, b0),
                || adam_pass(step, p1, (m1, v1), a1, b1),
            );
        }
    }
}

const ADAM_B1: f32 = 0.9;
const ADAM_B2: f32 = 0.999;
const ADAM_EPS: f32 = 1e-8;
/// Parameters from which Adam's pass is worth a second core (a 2×64
/// network has 4 481, the paper's 4×200 121 401).
const PARALLEL_ADAM: usize = 32_768;

fn adam_pass(
    step: f32,
    params: &mut [f32],
    (m, v): (&mut [f32], &mut [f32]),
    ga: &[f32],
    gb: &[f32],
) {
    let moments = m.iter_mut().zip(v.iter_mut());
    for ((p, (m, v)), (ga, gb)) in params.iter_mut().zip(moments).zip(ga.iter().zip(gb)) {
        let g = ga + gb;
        *m = ADAM_B1 * *m + (1.0 - ADAM_B1) * g;
        *v = ADAM_B2 * *v + (1.0 - ADAM_B2) * g * g;
        *p -= step * *m / (v.sqrt() + ADAM_EPS);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net() -> Network {
        Network::new(
            &BoxN::new(vec![-1.0, -2.0], vec![1.0, 0.0]),
            &BoxN::new(vec![-3.0], vec![3.0]),
            &[8, 8],
            7,
        )
    }

    /// The largest relaxation error of the output's affine form over the whole state box.
    fn whole_box_relaxation(mlp: &Mlp, state: &BoxN) -> f64 {
        let radii: Vec<f64> = state.widths().iter().map(|w| 0.5 * w).collect();
        let mut ws = crate::engine::nn::mlp::EncloseWs::default();
        mlp.enclose_batch(&state.center(), &radii, 1, &mut ws);
        ws.out_err.iter().fold(0.0, |a, e| a.max(*e))
    }

    #[test]
    fn an_affine_start_computes_the_map_and_leaves_no_unit_undecided() {
        let state = BoxN::new(vec![-1.0, -2.0], vec![1.0, 0.0]);
        let input = BoxN::new(vec![-5.0, -4.0], vec![5.0, 4.0]);
        let (gain, offset) = ([0.7, -1.1, -2.0, 0.3], [0.2, -0.5]);
        let mut net = Network::new(&state, &input, &[8, 8], 7);
        let random = whole_box_relaxation(&net.to_mlp(), &state);
        assert!(net.start_affine(&gain, &offset));
        let mlp = net.to_mlp();
        for i in 0..=20 {
            for k in 0..=20 {
                let x = [-1.0 + 0.1 * f64::from(i), -2.0 + 0.1 * f64::from(k)];
                let y = mlp.eval(&x);
                for v in 0..2 {
                    let want = gain[2 * v] * x[0] + gain[2 * v + 1] * x[1] + offset[v];
                    assert!((y[v] - want).abs() < 1e-5, "{x:?}: {y:?}");
                }
            }
        }
        // Every carrying unit stays active, the others do not reach the
        // output: the affine form is exact on the whole box up to rounding,
        // where the random start's is not.
        let relaxation = whole_box_relaxation(&mlp, &state);
        assert!(relaxation < 1e-9, "{relaxation}");
        assert!(random > 1e-3, "{random}");
    }

    #[test]
    fn an_affine_start_fits_a_network_without_hidden_layers_and_refuses_a_narrow_one() {
        let state = BoxN::new(vec![-1.0], vec![1.0]);
        let input = BoxN::new(vec![-3.0, -3.0], vec![3.0, 3.0]);
        let mut plain = Network::new(&state, &input, &[], 1);
        assert!(plain.start_affine(&[2.0, -1.0], &[0.5, 0.25]));
        let y = plain.to_mlp().eval(&[0.5]);
        assert!(
            (y[0] - 1.5).abs() < 1e-6 && (y[1] + 0.25).abs() < 1e-6,
            "{y:?}"
        );
        let mut narrow = Network::new(&state, &input, &[1], 1);
        let before = narrow.params.clone();
        assert!(!narrow.start_affine(&[2.0, -1.0], &[0.5, 0.25]));
        assert_eq!(narrow.params, before);
    }

    #[test]
    fn the_exported_clamp_lies_inside_the_input_set() {
        // 0.3 in f32 is 0.30000001192…: a clamp at that value would let the
        // served controller leave Û.
        let input = BoxN::new(vec![-0.3], vec![0.3]);
        let mlp = Network::new(&BoxN::new(vec![-1.0], vec![1.0]), &input, &[4], 1).to_mlp();
        assert!(
            mlp.lower()[0] >= -0.3 && mlp.upper()[0] <= 0.3,
            "{:?} {:?}",
            mlp.lower(),
            mlp.upper()
        );
    }

    #[test]
    fn f32_forward_matches_the_exported_f64_network() {
        let net = net();
        let mlp = net.to_mlp();
        let xs = [0.3f32, -0.9, 0.7, -1.5, -0.2, -0.1];
        let batch = 3;
        let mut ws = Workspace::default();
        let mut out = vec![0.0; batch];
        net.forward(&xs, batch, &mut ws, &mut out);
        for b in 0..batch {
            let y = mlp.eval(&[xs[b] as f64, xs[batch + b] as f64]);
            assert!((y[0] - out[b] as f64).abs() < 1e-5, "{y:?} {out:?}");
        }
    }

    /// The gradient of a batch, and Adam's step on it, whatever was in the
    /// buffers before: an empty half of a batch contributes exactly zero,
    /// and a batch split in two halves steps as the whole batch does.
    #[test]
    fn halves_of_a_batch_sum_to_its_gradient_and_an_empty_half_to_zero() {
        let net = net();
        let xs = [0.3f32, -0.9, 0.7, -0.5, -1.5, -0.2, -0.1, -1.0];
        let d = [0.5f32, -0.2, 0.1, 0.3];
        let grad = |xs: &[f32], d: &[f32], ws: &mut Workspace| {
            let batch = d.len();
            let mut out = vec![0.0; batch];
            net.forward(xs, batch, ws, &mut out);
            net.backward(d, batch, ws);
            ws.grad.clone()
        };
        let mut ws = Workspace::default();
        let whole = grad(&xs, &d, &mut ws);
        // The same workspace, now dirty, on an empty batch.
        assert!(grad(&[], &[], &mut ws).iter().all(|g| *g == 0.0));
        let first = grad(&[xs[0], xs[1], xs[4], xs[5]], &d[..2], &mut ws);
        let second = grad(
            &[xs[2], xs[3], xs[6], xs[7]],
            &d[2..],
            &mut Workspace::default(),
        );
        for (i, ((a, b), w)) in first.iter().zip(&second).zip(&whole).enumerate() {
            assert!((a + b - w).abs() < 1e-5, "{i}");
        }
        let (mut split, mut joined) = (net.clone(), net.clone());
        let mut adam = Adam::new(net.params.len(), 1e-2);
        adam.step(&mut split.params, &first, &second);
        let mut adam = Adam::new(net.params.len(), 1e-2);
        adam.step(&mut joined.params, &whole, &vec![0.0; whole.len()]);
        for (a, b) in split.params.iter().zip(&joined.params) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    /// Adam on a large network takes its two-core path: the same step, bit
    /// for bit, as two networks of half the size each stepped on one core.
    #[test]
    fn adam_steps_the_same_on_one_core_and_on_two() {
        let len = 2 * (PARALLEL_ADAM - 1);
        let grad: Vec<f32> = (0..len)
            .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
            .collect();
        let zeros = vec![0.0; len];
        let mut two = vec![0.25f32; len];
        let mut adam = Adam::new(len, 1e-3);
        let half = len / 2;
        let mut halves = [vec![0.25f32; half], vec![0.25f32; half]];
        let mut adams = [Adam::new(half, 1e-3), Adam::new(half, 1e-3)];
        for _ in 0..3 {
            adam.step(&mut two, &grad, &zeros);
            for (k, (p, a)) in halves.iter_mut().zip(&mut adams).enumerate() {
                let g = &grad[k * half..(k + 1) * half];
                a.step(p, g, &zeros[..half]);
            }
        }
        assert_eq!(two, halves.concat());
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let mut net = net();
        let xs = [0.3f32, -0.9, 0.7, -0.5, -1.5, -0.2, -0.1, -1.0];
        let batch = 4;
        let target = [0.5f32, -0.2, 0.1, 0.0];
        let loss = |net: &Network| -> f64 {
            let mut ws = Workspace::default();
            let mut out = vec![0.0; batch];
            net.forward(&xs, batch, &mut ws, &mut out);
            out.iter()
                .zip(&target)
                .map(|(o, t)| 0.5 * ((o - t) as f64).powi(2))
                .sum()
        };
        let mut ws = Workspace::default();
        let mut out = vec![0.0; batch];
        net.forward(&xs, batch, &mut ws, &mut out);
        let d: Vec<f32> = out.iter().zip(&target).map(|(o, t)| o - t).collect();
        net.backward(&d, batch, &mut ws);
        let grad = ws.grad.clone();
        assert_eq!(grad.len(), net.params.len());
        for i in (0..net.params.len()).step_by(7) {
            let h = 1e-2f32;
            let p = net.params[i];
            net.params[i] = p + h;
            let up = loss(&net);
            net.params[i] = p - h;
            let dn = loss(&net);
            net.params[i] = p;
            let fd = (up - dn) / (2.0 * h as f64);
            assert!(
                (fd - grad[i] as f64).abs() < 2e-3 + 2e-2 * fd.abs(),
                "param {i}: fd {fd} vs {}",
                grad[i]
            );
        }
    }
}
