//! How far `d_r(x) = f_r(x, k(x)) − f̂_r(x, k̂(x))` may move from its value at
//! a box's centre `c`, per row (docs/design.md §1.4, "local"): the smallest
//! of three sound forms decides.
//!
//! - Mean value: `Σ_j |[J_d]_rj|·r_j` with `[J_d] = [∂f/∂x] + [∂f/∂u]·[J_k]
//!   − [∂f̂/∂x] − [∂f̂/∂v]·[J_k̂]`, where `[J_k̂]` has slope `[0, 1]` at every
//!   ReLU the box leaves undecided.
//! - Affine: the network's output affine form `k̂(x) ∈ A·(x − c) + a₀ ± e`
//!   gives `k̂(x) − k̂(c) = A·(x − c) + ρ` with
//!   `|ρ| ≤ |a₀ − k̂_computed(c)| + ε_k̂ + e`, `ε_k̂` the rounding bound of the
//!   computed `k̂(c)` (at most `2e`, since `k̂(c)` lies in the form too). By the mean-value theorem for `f̂` along the segment from
//!   `(c, k̂(c))` to `(x, k̂(x))`, which lies in `box × [k̂](box)` where
//!   `[∂f̂]` is enclosed, `f̂_r(x, k̂(x)) − f̂_r(c, k̂(c)) ∈ ([∂f̂/∂x] +
//!   [∂f̂/∂v]·A)_r·(x − c) + [∂f̂/∂v]_r·ρ`, so the spread is
//!   `Σ_j |[∂f/∂x + ∂f/∂u·J_k − ∂f̂/∂x − ∂f̂/∂v·A]_rj|·r_j + Σ_v |[∂f̂/∂v]_rv|·2e_v`.
//!   `A` is a point matrix, so for linear `f`, `f̂` and `k` the first sum is
//!   that of the exact affine mismatch and the undecided ReLUs cost only
//!   their relaxation error `e`, not a `[0, 1]` slope over the whole box.
//! - Backward, where `∂f̂_r/∂v` is a point `w` over the box: the network's
//!   lines along `w` ([`crate::engine::nn::crown`]) in place of the affine
//!   form, see [`backward_spread`]; each unit is relaxed on the side the
//!   row needs, so relaxation errors of opposite signs do not add.
//!
//! Rounding: the matrix entries are interval sums and products, rounded
//! outward; each `|t|·r_j` and their sum of at most `n` terms is rounded to
//! nearest, within a relative `(n + 1)·u` of the exact value, which the
//! factor `1 + 1e-12` covers for `n` below `10⁴`; the `e` terms are rounded
//! up (`mul_up`, `sum_up`).

use crate::engine::num::interval::{Interval, mul_up, sum_up};

/// The relative widening of a rounded-to-nearest sum of `|t|·r` terms.
const SUM_WIDEN: f64 = 1.0 + 1e-12;

/// The enclosures over one box that the spread of `d` is built from.
pub(super) struct BoxJacobians<'j> {
    /// `n × (n + m)`: `[∂f/∂(x, u)]` over the box and `[k](box)`.
    pub jf: &'j [Interval],
    /// `m × n`: the source controller's Jacobian over the box.
    pub jk: &'j [Interval],
    /// `n × (n + m̂)`: `[∂f̂/∂(x, v)]` over the box and `[k̂](box)`.
    pub jfh: &'j [Interval],
    /// `m̂ × n`: the network's interval Jacobian, midpoints and radii.
    pub khat_mid: &'j [f64],
    pub khat_rad: &'j [f64],
    /// `m̂ × n`: the coefficients `A` of the network's output affine form.
    pub khat_coef: &'j [f64],
    /// `m̂`: bounds of `|ρ_v|`, what the form leaves of `k̂(x) − k̂(c) − A·(x − c)`.
    pub khat_rho: &'j [f64],
    /// `n`: the box's half-widths.
    pub radius: &'j [f64],
    /// `n`: each half-width's share of the network's relaxation error
    /// ([`crate::engine::nn::mlp::EncloseWs::relax_share`]), to choose a split.
    pub relax_share: &'j [f64],
    /// `n`: per row whose `∂f̂_r/∂v` is a point `w` over the box, the
    /// network's backward lines along `w` (the backward form).
    pub crown: &'j [Option<LinearBound<'j>>],
}

/// `a_L·(x − c) + b_L ≤ w·k̂(x) ≤ a_U·(x − c) + b_U` on the box
/// ([`crate::engine::nn::crown`]), and an enclosure of `w·k̂(c)` for the
/// exact network.
#[derive(Debug, Clone, Copy)]
pub(super) struct LinearBound<'j> {
    pub lower_coef: &'j [f64],
    pub lower_cst: f64,
    pub upper_coef: &'j [f64],
    pub upper_cst: f64,
    pub centre: Interval,
}

/// Which form bounded a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Form {
    MeanValue,
    Affine,
    Backward,
}

/// A row's bound of `|d_r(x) − d_r(c)|`, and which form gave it.
#[derive(Debug, Clone, Copy)]
pub(super) struct RowSpread {
    pub spread: f64,
    pub form: Form,
}

impl BoxJacobians<'_> {
    fn dims(&self) -> (usize, usize, usize) {
        let n = self.radius.len();
        (n, self.jk.len() / n.max(1), self.khat_rho.len())
    }

    /// `[∂f/∂x + ∂f/∂u·J_k]_rj`: the source closed loop's Jacobian entry.
    fn source_entry(&self, r: usize, j: usize) -> Interval {
        let (n, m, _) = self.dims();
        let row = &self.jf[r * (n + m)..(r + 1) * (n + m)];
        (0..m).fold(row[j], |t, u| t + row[n + u] * self.jk[u * n + j])
    }

    /// `[∂f/∂x + ∂f/∂u·J_k − ∂f̂/∂x − ∂f̂/∂v·A]_rj`: the affine form's matrix.
    fn affine_entry(&self, r: usize, j: usize) -> Interval {
        let (n, _, mh) = self.dims();
        let row = &self.jfh[r * (n + mh)..(r + 1) * (n + mh)];
        (0..mh).fold(self.source_entry(r, j) - row[j], |t, v| {
            t - row[n + v] * Interval::point(self.khat_coef[v * n + j])
        })
    }

    /// `Σ_j |[∂f/∂x + ∂f/∂u·J_k]_rj|·r_j`, the source's part alone (for a
    /// simulated target), with each dimension's term in `contribution`.
    pub fn source_row(&self, r: usize, contribution: &mut [f64]) -> f64 {
        let terms = (0..self.radius.len()).map(|j| self.source_entry(r, j));
        weighted_sum(terms, self.radius, contribution)
    }

    /// The smallest of the mean-value, the affine and (where the row has
    /// lines) the backward bound of `|d_r(x) − d_r(c)|` on the box, with in
    /// `contribution` each dimension's part of the form that decides (where
    /// a bisection helps most): the mean-value terms, or the affine or
    /// backward form's linear terms plus its relaxation error split by
    /// [`BoxJacobians::relax_share`].
    pub fn row_spread(&self, r: usize, contribution: &mut [f64]) -> RowSpread {
        let (n, _, mh) = self.dims();
        let row = &self.jfh[r * (n + mh)..(r + 1) * (n + mh)];
        let closed_loop = |j: usize| self.source_entry(r, j) - row[j];
        let mean_value = (0..n).map(|j| {
            (0..mh).fold(closed_loop(j), |t, v| {
                let (mid, rad) = (self.khat_mid[v * n + j], self.khat_rad[v * n + j]);
                t - row[n + v] * Interval::new((mid - rad).next_down(), (mid + rad).next_up())
            })
        });
        let mut best = RowSpread {
            spread: weighted_sum(mean_value, self.radius, contribution),
            form: Form::MeanValue,
        };
        let mut terms = vec![0.0; n];
        let affine = (0..n).map(|j| self.affine_entry(r, j));
        let linear = weighted_sum(affine, self.radius, &mut terms);
        let relaxation: Vec<f64> = (0..mh)
            .map(|v| mul_up(row[n + v].mag(), self.khat_rho[v]))
            .collect();
        let relaxation = sum_up(&relaxation);
        self.take_if_smaller(
            &mut best,
            Form::Affine,
            linear,
            relaxation,
            &terms,
            contribution,
        );
        if let Some(lines) = &self.crown[r] {
            let (linear, gap) = backward_spread(lines, closed_loop, self.radius, &mut terms);
            self.take_if_smaller(&mut best, Form::Backward, linear, gap, &terms, contribution);
        }
        best
    }

    /// Make `linear + relaxation` the row's bound if it is below `best`
    /// (a NaN, an unbounded form, never is), with its contribution: the
    /// linear terms alone point nowhere when k̂ is near the exact inverse
    /// (they nearly cancel); the relaxation error is what a split shrinks,
    /// so each width gets its share of it (docs/design.md §1.4).
    fn take_if_smaller(
        &self,
        best: &mut RowSpread,
        form: Form,
        linear: f64,
        relaxation: f64,
        terms: &[f64],
        contribution: &mut [f64],
    ) {
        let spread = sum_up(&[linear, relaxation]);
        if spread.is_nan() || spread >= best.spread {
            return;
        }
        *best = RowSpread { spread, form };
        let shares: f64 = self.relax_share.iter().sum();
        for ((c, t), share) in contribution.iter_mut().zip(terms).zip(self.relax_share) {
            *c = if shares > 0.0 {
                t + relaxation * share / shares
            } else {
                *t
            };
        }
    }
}

/// The backward form of a row whose `∂f̂_r/∂v` is the point `w`: then
/// `f̂_r(x, v) = g_r(x) + w·v` on the box times `[k̂](box)`, so with `T_j` the
/// source-minus-target entries `[∂f/∂x + ∂f/∂u·J_k − ∂f̂/∂x]_rj`,
/// `d_r(x) − d_r(c) ∈ T·(x − c) − w·k̂(x) + w·k̂(c)`, and the lines give
/// `d_r(x) − d_r(c) ≤ Σ_j |T_j − a_L,j|·r_j + (sup w·k̂(c) − b_L)` and
/// `≥ −Σ_j |T_j − a_U,j|·r_j − (b_U − inf w·k̂(c))`. Returns the linear
/// part and the constant ("gap") of the larger side, its terms in `terms`.
fn backward_spread(
    lines: &LinearBound,
    entry: impl Fn(usize) -> Interval,
    radius: &[f64],
    terms: &mut [f64],
) -> (f64, f64) {
    let centre_hi = lines.centre.hi().min(lines.upper_cst);
    let centre_lo = lines.centre.lo().max(lines.lower_cst);
    let side = |coef: &[f64], gap: f64, terms: &mut [f64]| {
        let entries = (0..radius.len()).map(|j| entry(j) - Interval::point(coef[j]));
        (weighted_sum(entries, radius, terms), gap)
    };
    let mut other = vec![0.0; radius.len()];
    let above = side(
        lines.lower_coef,
        sum_up(&[centre_hi, -lines.lower_cst]),
        terms,
    );
    let below = side(
        lines.upper_coef,
        sum_up(&[lines.upper_cst, -centre_lo]),
        &mut other,
    );
    if sum_up(&[below.0, below.1]) > sum_up(&[above.0, above.1]) {
        terms.copy_from_slice(&other);
        return below;
    }
    above
}

/// `Σ_j |t_j|·r_j` rounded up (see the module's rounding note), each term in `terms_out`.
fn weighted_sum(
    entries: impl Iterator<Item = Interval>,
    radius: &[f64],
    terms_out: &mut [f64],
) -> f64 {
    let mut sum = 0.0;
    for ((t, r), out) in entries.zip(radius).zip(terms_out.iter_mut()) {
        *out = t.mag() * r;
        sum += *out;
    }
    sum * SUM_WIDEN
}

#[cfg(test)]
mod tests {
    use super::BoxJacobians;
    use crate::engine::nn::mlp::{EncloseWs, Layer, Mlp};
    use crate::engine::num::interval::{Interval, sum_up};

    /// `f(x, u) = x + u`, `k(x) = x`, `f̂(x, v) = x + v`, `k̂(x) = relu(x)` on
    /// `x ∈ [−0.1, 2]`: `d(x) = min(x, 0)`, so `|d(x) − d(c)| ≤ 0.1`, reached
    /// at `x = −0.1`. The ReLU is undecided, so the mean-value form pays its
    /// `[0, 1]` slope over the whole box (about 1.05); the affine form is tight.
    /// Returns (spread, spread with the affine form disabled).
    fn relu_case(rho_scale: f64) -> (f64, f64) {
        let layers = vec![
            Layer::new(1, 1, vec![1.0], vec![0.0]),
            Layer::new(1, 1, vec![1.0], vec![0.0]),
        ];
        let relu = Mlp::new(layers, vec![f64::NEG_INFINITY], vec![f64::INFINITY]).unwrap();
        let (c, r) = (0.95, 1.05);
        let mut ws = EncloseWs::default();
        relu.enclose_batch(&[c], &[r], 1, &mut ws);
        let rounding = relu.rounding_bound(&[Interval::new(c - r, c + r)]);
        let off = (ws.out_cst[0] - relu.eval(&[c])[0]).abs();
        let rho = [rho_scale * sum_up(&[off, rounding, ws.out_err[0]])];
        let one = [Interval::point(1.0); 2];
        let jac = |khat_rho: &[f64]| {
            let mut contribution = [0.0];
            let jac = BoxJacobians {
                jf: &one,
                jk: &one[..1],
                jfh: &one,
                khat_mid: &ws.jac_mid,
                khat_rad: &ws.jac_rad,
                khat_coef: &ws.out_coef,
                khat_rho,
                radius: &[r],
                relax_share: &ws.relax_share,
                crown: &[None],
            };
            jac.row_spread(0, &mut contribution).spread
        };
        (jac(&rho), jac(&[f64::INFINITY]))
    }

    #[test]
    fn the_affine_form_is_tight_where_the_mean_value_form_is_not() {
        let (spread, mean_value) = relu_case(1.0);
        assert!((0.1..0.1 * (1.0 + 1e-9)).contains(&spread), "{spread}");
        assert!(mean_value >= 1.05, "{mean_value}");
        // Sampled: never above the bound, and the bound is reached.
        let d = |x: f64| x - x.max(0.0);
        let worst = (0..=1000)
            .map(|i| -0.1 + 2.1 * f64::from(i) / 1000.0)
            .map(|x| (d(x) - d(0.95)).abs())
            .fold(0.0, f64::max);
        assert!(worst <= spread && worst >= 0.1 - 1e-12, "{worst}");
    }

    #[test]
    fn a_smaller_relaxation_error_would_be_caught() {
        // The same case with ρ halved claims less than d does at x = −0.1.
        let (spread, _) = relu_case(0.5);
        assert!(spread < 0.1 - 1e-3, "{spread}");
    }
}
