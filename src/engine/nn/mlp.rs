//! ReLU multilayer perceptrons: the weights format of docs/design.md §2 and exact f64
//! evaluation (what `/control` answers and what certification reasons about).

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::engine::num::bound::Bound;
use crate::engine::num::interval::{Interval, inf_norm_rows, mul_up};
use crate::engine::num::sets::BoxSpec;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LayerWeights {
    /// `out × in`, row-major as nested arrays.
    pub weights: Vec<Vec<f64>>,
    pub biases: Vec<f64>,
}

/// `clamp(W_L σ(… σ(W_1 x + b_1) …) + b_L, output_bounds)` with σ = ReLU.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MlpWeights {
    pub input_dim: usize,
    pub output_dim: usize,
    pub activation: String,
    pub layers: Vec<LayerWeights>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub output_bounds: Option<BoxSpec>,
}

/// A shape problem of a weights document, with the JSON path below the weights.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightsProblem {
    pub path: String,
    pub message: String,
}

/// A validated network in flat row-major storage.
#[derive(Debug, Clone)]
pub struct Mlp {
    /// Per layer: (`out`, `in`, weights `out*in` row-major, biases `out`).
    layers: Vec<Layer>,
    lower: Vec<f64>,
    upper: Vec<f64>,
}

#[derive(Debug, Clone)]
pub struct Layer {
    pub rows: usize,
    pub cols: usize,
    pub w: Vec<f64>,
    pub b: Vec<f64>,
    /// `|W|`, `|W|` row sums and column sums, kept for the interval passes.
    abs_w: Vec<f64>,
    row_sums: Vec<f64>,
    pub(super) col_sums: Vec<f64>,
}

impl Layer {
    pub fn new(rows: usize, cols: usize, w: Vec<f64>, b: Vec<f64>) -> Layer {
        let abs_w: Vec<f64> = w.iter().map(|v| v.abs()).collect();
        let row_sums = (0..rows)
            .map(|r| abs_w[r * cols..(r + 1) * cols].iter().sum())
            .collect();
        let col_sums = (0..cols)
            .map(|c| (0..rows).map(|r| abs_w[r * cols + c]).sum())
            .collect();
        Layer {
            rows,
            cols,
            w,
            b,
            abs_w,
            row_sums,
            col_sums,
        }
    }

    pub fn row(&self, r: usize) -> &[f64] {
        &self.w[r * self.cols..(r + 1) * self.cols]
    }
}

impl MlpWeights {
    /// Every shape problem at once; an empty list means [`Mlp::from_weights`] succeeds.
    pub fn problems(&self) -> Vec<WeightsProblem> {
        let mut out = Vec::new();
        let mut bad = |path: String, message: String| out.push(WeightsProblem { path, message });
        if self.activation != "relu" {
            bad(
                "/activation".into(),
                format!(
                    "unsupported activation {:?}; only \"relu\"",
                    self.activation
                ),
            );
        }
        if self.layers.is_empty() {
            bad(
                "/layers".into(),
                "a network needs at least one layer".into(),
            );
        }
        let mut width = self.input_dim;
        for (l, layer) in self.layers.iter().enumerate() {
            if layer.weights.is_empty() {
                bad(format!("/layers/{l}/weights"), "no rows".into());
            }
            for (r, row) in layer.weights.iter().enumerate() {
                if row.len() != width {
                    bad(
                        format!("/layers/{l}/weights/{r}"),
                        format!("row has {} entries, the layer input has {width}", row.len()),
                    );
                }
                if row.iter().any(|v| !v.is_finite()) {
                    bad(
                        format!("/layers/{l}/weights/{r}"),
                        "non-finite weight".into(),
                    );
                }
            }
            if layer.biases.len() != layer.weights.len() {
                bad(
                    format!("/layers/{l}/biases"),
                    format!(
                        "{} biases for {} rows",
                        layer.biases.len(),
                        layer.weights.len()
                    ),
                );
            }
            if layer.biases.iter().any(|v| !v.is_finite()) {
                bad(format!("/layers/{l}/biases"), "non-finite bias".into());
            }
            width = layer.weights.len();
        }
        if !self.layers.is_empty() && width != self.output_dim {
            bad(
                "/output_dim".into(),
                format!(
                    "output_dim is {}, the last layer has {width} rows",
                    self.output_dim
                ),
            );
        }
        if let Some(bounds) = &self.output_bounds {
            if bounds.lower.len() != self.output_dim || bounds.upper.len() != self.output_dim {
                bad(
                    "/output_bounds".into(),
                    format!("bounds must have {} entries", self.output_dim),
                );
            } else if bounds
                .lower
                .iter()
                .zip(&bounds.upper)
                .any(|(l, u)| l > u || l.is_nan() || u.is_nan())
            {
                bad("/output_bounds".into(), "lower must be <= upper".into());
            }
        }
        out
    }

    /// SHA-256 of the canonical JSON text of the weights (what a certificate pins).
    pub fn sha256(&self) -> String {
        let text = serde_json::to_vec(self).expect("weights serialise");
        hex::encode(Sha256::digest(&text))
    }
}

impl Mlp {
    /// A network from its layers and output clamp, checked: each layer takes
    /// what the one before gives, and the clamp has one `lower ≤ upper` pair
    /// per output (an end may be infinite: no clamp on that side).
    pub fn new(layers: Vec<Layer>, lower: Vec<f64>, upper: Vec<f64>) -> Result<Mlp, String> {
        let chained = layers.windows(2).all(|w| w[1].cols == w[0].rows);
        let outputs = layers.last().map_or(0, |l| l.rows);
        if layers.is_empty() || !chained {
            return Err("each layer must take the outputs of the one before".into());
        }
        if lower.len() != outputs || upper.len() != outputs {
            return Err(format!("the clamp needs {outputs} lower and upper ends"));
        }
        if lower
            .iter()
            .zip(&upper)
            .any(|(l, u)| l.is_nan() || u.is_nan() || l > u)
        {
            return Err("every lower end of the clamp must be <= its upper end".into());
        }
        Ok(Mlp {
            layers,
            lower,
            upper,
        })
    }

    pub fn layers(&self) -> &[Layer] {
        &self.layers
    }

    /// The output clamp's ends.
    pub fn lower(&self) -> &[f64] {
        &self.lower
    }

    pub fn upper(&self) -> &[f64] {
        &self.upper
    }

    /// Build from checked weights; `clamp` is the box the output is clamped to
    /// when the weights carry no `output_bounds` (a controller is always saturated).
    pub fn from_weights(
        weights: &MlpWeights,
        clamp: Option<&BoxSpec>,
    ) -> Result<Mlp, Vec<WeightsProblem>> {
        let problems = weights.problems();
        if !problems.is_empty() {
            return Err(problems);
        }
        let layers = weights
            .layers
            .iter()
            .map(|l| {
                Layer::new(
                    l.weights.len(),
                    l.weights[0].len(),
                    l.weights.iter().flatten().copied().collect(),
                    l.biases.clone(),
                )
            })
            .collect();
        let (lower, upper) = match weights.output_bounds.as_ref().or(clamp) {
            Some(b) => (b.lower.clone(), b.upper.clone()),
            None => (
                vec![f64::NEG_INFINITY; weights.output_dim],
                vec![f64::INFINITY; weights.output_dim],
            ),
        };
        Ok(Mlp {
            layers,
            lower,
            upper,
        })
    }

    pub fn to_weights(&self) -> MlpWeights {
        MlpWeights {
            input_dim: self.input_dim(),
            output_dim: self.output_dim(),
            activation: "relu".into(),
            layers: self
                .layers
                .iter()
                .map(|l| LayerWeights {
                    weights: l.w.chunks(l.cols).map(|r| r.to_vec()).collect(),
                    biases: l.b.clone(),
                })
                .collect(),
            output_bounds: Some(BoxSpec {
                lower: self.lower.clone(),
                upper: self.upper.clone(),
            }),
        }
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].cols
    }

    pub fn output_dim(&self) -> usize {
        self.layers.last().map(|l| l.rows).unwrap_or(0)
    }

    /// The served f64 forward pass: what `/control` answers, and what the C
    /// export (`crate::export::c`) reproduces bit for bit. The order of its
    /// operations is therefore part of the contract, and spelled out rather
    /// than left to `Iterator::sum` (whose starting zero has changed sign
    /// between Rust releases) or to `f64::max` (which may return either zero
    /// for `max(-0.0, 0.0)`): per unit `s = −0.0`, `s += w_j·a_j` in order of
    /// `j`, `s += b`, ReLU as `if s > 0 { s } else { 0 }`, then the clamp.
    /// Rust never fuses `w·a + s` into an FMA. Change it only together with
    /// the C export; `tests/service/export.rs` compares the two.
    pub fn eval(&self, x: &[f64]) -> Vec<f64> {
        let mut a = x.to_vec();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let z: Vec<f64> = (0..layer.rows)
                .map(|r| {
                    let dot = layer
                        .row(r)
                        .iter()
                        .zip(&a)
                        .fold(-0.0, |s, (w, v)| s + w * v);
                    let s = dot + layer.b[r];
                    if i == last || s > 0.0 { s } else { 0.0 }
                })
                .collect();
            a = z;
        }
        for (j, v) in a.iter_mut().enumerate() {
            *v = v.clamp(self.lower[j], self.upper[j]);
        }
        a
    }

    /// A bound on `|computed k̂(x) − exact k̂(x)|` (every output) at every
    /// point of the box, for any evaluation of the layers that sums each
    /// row of `k` products and a bias in some order, with or without fused
    /// multiply-adds: per row the error is at most `γ_{k+1}·Σ|w||a| + |b|`
    /// on top of the propagated `Σ|w|·e` (the classic bound for inner
    /// products; `(k+2)·EPSILON` is above `γ_{k+1}`). ReLU and the clamp are
    /// exact and 1-Lipschitz. Magnitudes come from plain interval
    /// propagation over the box: loose, but they only scale a bound of a few
    /// ulps.
    pub fn rounding_bound(&self, x: &[Interval]) -> f64 {
        let mut mag: Vec<f64> = x.iter().map(|v| v.mag()).collect();
        let mut err = vec![0.0; mag.len()];
        for layer in &self.layers {
            let gamma = (layer.cols as f64 + 2.0) * f64::EPSILON;
            let (next_mag, next_err): (Vec<f64>, Vec<f64>) = (0..layer.rows)
                .map(|r| {
                    let row = layer.row(r);
                    let terms: f64 = row.iter().zip(&mag).map(|(w, m)| w.abs() * m).sum();
                    let propagated: f64 = row.iter().zip(&err).map(|(w, e)| w.abs() * e).sum();
                    let computed = terms + propagated + layer.b[r].abs();
                    let m = terms + layer.b[r].abs();
                    let e = propagated + gamma * computed + f64::MIN_POSITIVE;
                    let up = 1.0 + 4.0 * f64::EPSILON;
                    (m * up, e * up)
                })
                .unzip();
            mag = next_mag;
            err = next_err;
        }
        err.into_iter()
            .fold(Bound::ZERO, |acc, v| acc.max(Bound::new(v)))
            .get()
    }

    /// Product of the layers' induced ∞-norms (max absolute row sum): a true
    /// Lipschitz constant of the network in the ∞-norm, because ReLU and the
    /// clamp are 1-Lipschitz coordinate-wise. (The paper's "product of the
    /// largest weights" is not an upper bound; see the tests.)
    pub fn lipschitz_inf(&self) -> f64 {
        self.layers
            .iter()
            .map(|l| inf_norm_rows((0..l.rows).map(|r| l.row(r).iter().copied())))
            .fold(1.0, mul_up)
    }
}

/// Error factor of a rounded dot product of `k` terms: `γ_k = k·u/(1 − k·u)`
/// with `u = 2⁻⁵³`, taken for `k + 2` terms and enlarged by 1 % to absorb the
/// rounding of the bound itself.
pub(super) fn gamma(k: usize) -> f64 {
    let ku = (k + 2) as f64 * f64::EPSILON * 0.5;
    1.01 * ku / (1.0 - ku)
}

mod enclose;
pub use enclose::EncloseWs;

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};

    /// A network with weights in ±1, biases in ±0.5 and outputs clamped to
    /// ±0.8, drawn with `seed`.
    pub(crate) fn random_mlp(seed: u64, dims: &[usize]) -> Mlp {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let layers = dims
            .windows(2)
            .map(|w| {
                Layer::new(
                    w[1],
                    w[0],
                    (0..w[0] * w[1])
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect(),
                    (0..w[1]).map(|_| rng.random_range(-0.5..0.5)).collect(),
                )
            })
            .collect();
        let m = *dims.last().unwrap();
        Mlp {
            layers,
            lower: vec![-0.8; m],
            upper: vec![0.8; m],
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// Interval Jacobians of random small networks enclose central
        /// finite-difference Jacobians at random points of random cells.
        #[test]
        fn interval_jacobian_encloses_finite_differences(
            seed in 0u64..1000,
            cx in -1.0f64..1.0, cy in -1.0f64..1.0,
            r in 0.001f64..0.3,
            s in -1.0f64..1.0, t in -1.0f64..1.0,
        ) {
            let mlp = random_mlp(seed, &[2, 6, 5, 2]);
            let mut ws = EncloseWs::default();
            mlp.enclose_batch(&[cx, cy], &[r, r], 1, &mut ws);
            let x = [cx + s * r * 0.9, cy + t * r * 0.9];
            let y = mlp.eval(&x);
            for i in 0..2 {
                prop_assert!(ws.out_lo[i] <= y[i] && y[i] <= ws.out_hi[i]);
            }
            let h = 1e-7;
            for j in 0..2 {
                let (mut a, mut b) = (x, x);
                a[j] += h;
                b[j] -= h;
                let (ya, yb) = (mlp.eval(&a), mlp.eval(&b));
                for i in 0..2 {
                    let fd = (ya[i] - yb[i]) / (2.0 * h);
                    let (mid, rad) = (ws.jac_mid[i * 2 + j], ws.jac_rad[i * 2 + j]);
                    // a finite difference across a kink is a convex
                    // combination of one-sided slopes: still inside.
                    prop_assert!((fd - mid).abs() <= rad + 1e-6 * (1.0 + fd.abs()),
                        "d{i}/dx{j}: fd {fd} not in {mid} ± {rad}");
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        /// The output enclosure of deeper random networks (where the affine
        /// forms pass through several relaxed layers) holds at many random
        /// points of each box of a batch.
        #[test]
        fn output_enclosure_of_deep_networks_holds_at_points(
            seed in 0u64..1000,
            log_r in -3.0f64..0.0,
        ) {
            let mlp = random_mlp(seed, &[3, 16, 16, 16, 2]);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let batch = 8;
            let r = 10f64.powf(log_r);
            let centres: Vec<f64> = (0..3 * batch).map(|_| rng.random_range(-1.0..1.0)).collect();
            let radii = vec![r; 3 * batch];
            let mut ws = EncloseWs::default();
            mlp.enclose_batch(&centres, &radii, batch, &mut ws);
            for b in 0..batch {
                for _ in 0..100 {
                    let x: Vec<f64> = (0..3)
                        .map(|k| centres[k * batch + b] + r * rng.random_range(-1.0..=1.0))
                        .collect();
                    let y = mlp.eval(&x);
                    for i in 0..2 {
                        let (lo, hi) = (ws.out_lo[i * batch + b], ws.out_hi[i * batch + b]);
                        prop_assert!(lo <= y[i] && y[i] <= hi, "output {i} {} not in [{lo}, {hi}]", y[i]);
                    }
                }
            }
        }
    }

    /// The affine form of output `i` of box `b` at `x`, evaluated in
    /// interval arithmetic (so that its own rounding cannot hide a violation).
    fn affine_output(
        ws: &EncloseWs,
        m: usize,
        b: usize,
        i: usize,
        c: &[f64],
        x: &[f64],
    ) -> Interval {
        let n = c.len();
        let k = b * m + i;
        let linear = (0..n).fold(Interval::point(ws.out_cst[k]), |s, j| {
            s + (Interval::point(x[j]) - Interval::point(c[j])) * ws.out_coef[k * n + j]
        });
        linear + Interval::new(-ws.out_err[k], ws.out_err[k])
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// The outputs' affine forms (with the ReLU and clamp relaxations)
        /// hold at random points of each box, boxes from tiny (every unit
        /// decided) to wide (most undecided, the clamp active). The computed
        /// `eval` differs from the exact network by its rounding bound.
        #[test]
        fn output_affine_forms_hold_at_points(
            seed in 0u64..1000,
            log_r in -6.0f64..0.5,
        ) {
            let mlp = random_mlp(seed, &[3, 12, 12, 2]);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 7);
            let batch = 4;
            let r = 10f64.powf(log_r);
            let centres: Vec<f64> = (0..3 * batch).map(|_| rng.random_range(-1.0..1.0)).collect();
            let radii = vec![r; 3 * batch];
            let mut ws = EncloseWs::default();
            mlp.enclose_batch(&centres, &radii, batch, &mut ws);
            for b in 0..batch {
                let c: Vec<f64> = (0..3).map(|k| centres[k * batch + b]).collect();
                let cell: Vec<Interval> = c.iter().map(|v| Interval::new(v - r, v + r)).collect();
                let rounding = mlp.rounding_bound(&cell);
                for _ in 0..200 {
                    let x: Vec<f64> = c.iter().map(|v| v + r * rng.random_range(-1.0..=1.0)).collect();
                    let y = mlp.eval(&x);
                    for (i, y) in y.iter().enumerate() {
                        let form = affine_output(&ws, 2, b, i, &c, &x);
                        prop_assert!(form.lo() - rounding <= *y && *y <= form.hi() + rounding,
                            "output {i} {y} not in {form:?} ± {rounding}");
                    }
                }
            }
        }
    }

    /// Built to be tight: `relu(x)` on `[−1, 1]` relaxes to `x/2 + 1/4 ± 1/4`,
    /// which `x = −1` and `x = 1` reach; and `clamp(2x, −1, 1)` on `[−1, 1]`
    /// to `x ± 1/2` (the chord of the clamped ends has slope ½ in `z = 2x`),
    /// reached at `x = ±1/2`.
    #[test]
    fn output_affine_forms_are_tight_where_they_can_be() {
        let relu = Mlp {
            layers: vec![
                Layer::new(1, 1, vec![1.0], vec![0.0]),
                Layer::new(1, 1, vec![1.0], vec![0.0]),
            ],
            lower: vec![f64::NEG_INFINITY],
            upper: vec![f64::INFINITY],
        };
        let mut ws = EncloseWs::default();
        relu.enclose_batch(&[0.0], &[1.0], 1, &mut ws);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(ws.out_coef[0], 0.5), "{}", ws.out_coef[0]);
        assert!(close(ws.out_cst[0], 0.25) && close(ws.out_err[0], 0.25));
        assert!(ws.out_err[0] >= 0.25);
        let clamp = Mlp {
            layers: vec![Layer::new(1, 1, vec![2.0], vec![0.0])],
            lower: vec![-1.0],
            upper: vec![1.0],
        };
        clamp.enclose_batch(&[0.0], &[1.0], 1, &mut ws);
        assert!(close(ws.out_coef[0], 1.0) && close(ws.out_cst[0], 0.0));
        assert!(close(ws.out_err[0], 0.5) && ws.out_err[0] >= 0.5);
        // On a box where every unit is decided the form is exact up to rounding.
        relu.enclose_batch(&[2.0], &[0.5], 1, &mut ws);
        assert_eq!(ws.out_coef[0], 1.0);
        assert!(ws.out_err[0] < 1e-14);
    }

    #[test]
    fn batch_evaluation_matches_single_points() {
        let mlp = random_mlp(3, &[2, 8, 8, 1]);
        let xs = [0.1, 0.5, -0.3, 0.9, -0.7, 0.2];
        let mut out = vec![0.0; 3];
        mlp.eval_batch(&xs, 3, &mut Vec::new(), &mut Vec::new(), &mut out);
        for b in 0..3 {
            let y = mlp.eval(&[xs[b], xs[3 + b]]);
            assert!((y[0] - out[b]).abs() < 1e-12);
        }
    }

    /// The paper bounds a network's Lipschitz constant by the product of each
    /// layer's largest weight. Sampling shows that is not an upper bound,
    /// while the product of induced ∞-norms is.
    #[test]
    fn largest_weight_product_is_not_a_lipschitz_bound() {
        let mlp = Mlp {
            layers: vec![
                Layer::new(2, 2, vec![1.0, 1.0, 1.0, 1.0], vec![0.0, 0.0]),
                Layer::new(1, 2, vec![1.0, 1.0], vec![0.0]),
            ],
            lower: vec![f64::NEG_INFINITY],
            upper: vec![f64::INFINITY],
        };
        let paper: f64 = mlp
            .layers
            .iter()
            .map(|l| l.w.iter().fold(0.0f64, |a, w| a.max(w.abs())))
            .product();
        let mut sampled: f64 = 0.0;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..1000 {
            let a = [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)];
            let b = [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)];
            let num = (mlp.eval(&a)[0] - mlp.eval(&b)[0]).abs();
            let den = (a[0] - b[0]).abs().max((a[1] - b[1]).abs());
            sampled = sampled.max(num / den);
        }
        assert!(sampled > 1.5 * paper, "sampled {sampled} vs paper {paper}");
        assert!(sampled <= mlp.lipschitz_inf());
    }
}
