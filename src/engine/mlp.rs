//! ReLU multilayer perceptrons: the weights format of DESIGN §2 and exact f64
//! evaluation (what `/control` answers and what certification reasons about).

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::engine::spec::BoxSpec;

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
    pub layers: Vec<Layer>,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

#[derive(Debug, Clone)]
pub struct Layer {
    pub rows: usize,
    pub cols: usize,
    pub w: Vec<f64>,
    pub b: Vec<f64>,
}

impl Layer {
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
                .any(|(l, u)| !(l <= u))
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
            .map(|l| Layer {
                rows: l.weights.len(),
                cols: l.weights[0].len(),
                w: l.weights.iter().flatten().copied().collect(),
                b: l.biases.clone(),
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

    /// Exact f64 forward pass (up to the rounding of f64 arithmetic).
    pub fn eval(&self, x: &[f64]) -> Vec<f64> {
        let mut a = x.to_vec();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let mut z: Vec<f64> = (0..layer.rows)
                .map(|r| layer.row(r).iter().zip(&a).map(|(w, v)| w * v).sum::<f64>() + layer.b[r])
                .collect();
            if i < last {
                z.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            a = z;
        }
        for (j, v) in a.iter_mut().enumerate() {
            *v = v.clamp(self.lower[j], self.upper[j]);
        }
        a
    }

    /// Product of the layers' induced ∞-norms (max absolute row sum): a true
    /// Lipschitz constant of the network in the ∞-norm, because ReLU and the
    /// clamp are 1-Lipschitz coordinate-wise. (The paper's "product of the
    /// largest weights" is not an upper bound; see the tests.)
    pub fn lipschitz_inf(&self) -> f64 {
        self.layers
            .iter()
            .map(|l| {
                (0..l.rows)
                    .map(|r| l.row(r).iter().map(|w| w.abs()).sum::<f64>())
                    .fold(0.0, f64::max)
            })
            .product::<f64>()
            // The sums and products above are rounded to nearest; a relative
            // slack far above their accumulated error keeps the bound upward.
            * (1.0 + 1e-12)
    }
}
