//! Writes `examples/chain6.json`: an LQR controller and its cost as the
//! barrier, with the sets and `η` chosen from the closed loop so that the
//! source certificate holds (`cbc-transfer check` verifies it exactly;
//! nothing here is trusted). Run with
//! `cargo run --release --example gen_chain6`.
//!
//! Three masses in a chain between two walls (springs 1, masses 1),
//! forces on the two end masses, explicit Euler with τ = 0.1. The target has
//! end masses 1.5 and actuators of 0.7 times the force: only the actuated
//! rows change, so the exact inverse `v = G·x` exists, and `Û` holds it on
//! the ellipsoid with a quarter to spare.

use nalgebra::{DMatrix, DVector};
use serde_json::{Value, json};

type M = DMatrix<f64>;

/// The discrete Riccati equation by fixed-point iteration; returns `(P, K)`
/// with `u = −K·x` the optimal feedback.
fn dare(a: &M, b: &M, q: &M, r: &M) -> (M, M) {
    let mut p = q.clone();
    for _ in 0..200_000 {
        let gain = (r + b.transpose() * &p * b)
            .try_inverse()
            .expect("R + BᵀPB invertible")
            * b.transpose()
            * &p
            * a;
        let next = q + a.transpose() * &p * a - a.transpose() * &p * b * &gain;
        let next = (&next + next.transpose()) * 0.5;
        let change = (&next - &p).amax() / next.amax();
        p = next;
        if change < 1e-15 {
            break;
        }
    }
    let k = (r + b.transpose() * &p * b).try_inverse().unwrap() * b.transpose() * &p * a;
    (p, k)
}

/// The largest `λ` with `xᵀA_clᵀPA_cl x ≤ (1 − λ)·xᵀPx` for every `x`.
fn contraction(p: &M, a_cl: &M) -> f64 {
    let l = p.clone().cholesky().expect("P positive definite").l();
    let li = l.clone().try_inverse().unwrap();
    let drop = p - a_cl.transpose() * p * a_cl;
    let s = &li * drop * li.transpose();
    let s = (&s + s.transpose()) * 0.5;
    s.symmetric_eigenvalues().min()
}

/// `max gᵀx` over the ellipsoid `xᵀPx ≤ 1`.
fn linear_range(p_inv: &M, g: &DVector<f64>) -> f64 {
    (g.transpose() * p_inv * g)[(0, 0)].sqrt()
}

/// Round `x > 0` to `digits` significant digits, up or down: the sets and
/// `η` are written as short decimals (parsed back, so `2.8` is the nearest
/// double to 2.8, not `28 × 0.1`).
fn round_to(x: f64, digits: i32, up: bool) -> f64 {
    let exponent = x.log10().floor() as i32 - (digits - 1);
    let mantissa = x / 10f64.powi(exponent);
    let mantissa = if up {
        mantissa.ceil()
    } else {
        mantissa.floor()
    };
    format!("{mantissa}e{exponent}").parse().expect("a decimal")
}

fn round_up(x: f64) -> f64 {
    round_to(x, 2, true)
}

fn round_down(x: f64) -> f64 {
    round_to(x, 3, false)
}

fn rows(m: &M) -> Value {
    json!(
        (0..m.nrows())
            .map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    )
}

/// The sets of a quadratic barrier `xᵀPx − 1`: `X` is the ellipsoid's
/// bounding box widened by 10 %, the unsafe set lies outside a box just
/// beyond the ellipsoid (where `B > η`), `X0` is a small box with `B ≤ −2η`.
struct Sets {
    state: Vec<f64>,
    safe: Vec<f64>,
    initial: Vec<f64>,
}

fn sets(p: &M, eta: f64) -> Sets {
    let n = p.nrows();
    let p_inv = p.clone().try_inverse().unwrap();
    let extent: Vec<f64> = (0..n).map(|j| p_inv[(j, j)].sqrt()).collect();
    // min B on {|x_j| ≥ s_j} is s_j²/(P⁻¹)_jj − 1 > η when s_j = w_j·sqrt(1 + 2η).
    let safe: Vec<f64> = extent
        .iter()
        .map(|w| round_up(w * (1.0 + 2.0 * eta).sqrt() * 1.001))
        .collect();
    let state: Vec<f64> = extent.iter().map(|w| round_up(1.1 * w)).collect();
    // X0: the box of half-widths a·w_j, largest a with max over vertices ≤ 1 − 2η.
    let vertex_max = |a: f64| {
        (0..1u32 << n)
            .map(|s| {
                let x = DVector::from_fn(n, |j, _| {
                    let sign = if s >> j & 1 == 1 { 1.0 } else { -1.0 };
                    sign * a * extent[j]
                });
                (x.transpose() * p * &x)[(0, 0)]
            })
            .fold(0.0, f64::max)
    };
    let a = (1.0 - 2.0 * eta) / vertex_max(1.0);
    let initial: Vec<f64> = extent
        .iter()
        .map(|w| round_to(0.9 * a.sqrt() * w, 2, false))
        .collect();
    Sets {
        state,
        safe,
        initial,
    }
}

fn neg(v: &[f64]) -> Vec<f64> {
    v.iter().map(|x| -x).collect()
}

fn set_fields(doc: &mut Value, s: &Sets) {
    doc["state_set"] = json!({"lower": neg(&s.state), "upper": s.state});
    doc["initial_set"] = json!({"boxes": [{"lower": neg(&s.initial), "upper": s.initial}]});
    doc["unsafe_set"] = json!({"outside": {"lower": neg(&s.safe), "upper": s.safe}});
}

/// `A`, `B` of the chain: state (p1, v1, p2, v2, p3, v3), forces on masses 1
/// and 3 scaled by `gain`.
fn chain(masses: [f64; 3], gain: f64, tau: f64) -> (M, M) {
    let k = 1.0;
    let mut ac = M::zeros(6, 6);
    let mut bc = M::zeros(6, 2);
    for i in 0..3 {
        ac[(2 * i, 2 * i + 1)] = 1.0;
        // Springs to both neighbours (walls at the ends).
        ac[(2 * i + 1, 2 * i)] = -2.0 * k / masses[i];
        if i > 0 {
            ac[(2 * i + 1, 2 * i - 2)] = k / masses[i];
        }
        if i < 2 {
            ac[(2 * i + 1, 2 * i + 2)] = k / masses[i];
        }
    }
    bc[(1, 0)] = gain / masses[0];
    bc[(5, 1)] = gain / masses[2];
    (M::identity(6, 6) + ac * tau, bc * tau)
}

fn chain6() -> Value {
    let tau = 0.1;
    let (a, b) = chain([1.0; 3], 1.0, tau);
    let (ah, bh) = chain([1.5, 1.0, 1.5], 0.7, tau);
    let (p, k) = dare(&a, &b, &M::identity(6, 6), &M::identity(2, 2));
    let a_cl = &a - &b * &k;
    let lambda = contraction(&p, &a_cl);
    // Barrier xᵀ(P/s)x − 1 with r = 1: s scales the ellipsoid to unit size in p1.
    let s = p.clone().try_inverse().unwrap()[(0, 0)];
    let ps = &p * s;
    let eta = round_down(0.8 * lambda);
    let p_inv = ps.clone().try_inverse().unwrap();
    let u_max: Vec<f64> = (0..2)
        .map(|i| round_up(1.25 * linear_range(&p_inv, &k.row(i).transpose().into_owned())))
        .collect();
    // The exact inverse: B̂·v = (A − Â)·x + B·u with u = −K·x.
    let bh_pinv = bh.clone().pseudo_inverse(1e-14).unwrap();
    let g = &bh_pinv * (&a - &ah - &b * &k);
    let residual = (&bh * &g - (&a - &ah - &b * &k)).amax();
    let v_max: Vec<f64> = (0..2)
        .map(|i| round_up(1.25 * linear_range(&p_inv, &g.row(i).transpose().into_owned())))
        .collect();
    let sets = sets(&ps, eta);
    eprintln!(
        "chain6: λ = {lambda:.4e}, η = {eta:.4e}, U = ±{u_max:?}, Û = ±{v_max:?}, inverse residual {residual:.1e}, state ±{:?}",
        sets.state
    );
    let mut doc = json!({
        "name": "three-mass chain: end masses 1 -> 1.5, actuators 1 -> 0.7",
        "source": {
            "dynamics": {"linear": {"A": rows(&a), "B": rows(&b)}},
            "input_set": {"lower": neg(&u_max), "upper": u_max},
            "controller": {"linear": {"gain": rows(&(-&k))}},
        },
        "target": {
            "dynamics": {"linear": {"A": rows(&ah), "B": rows(&bh)}},
            "input_set": {"lower": neg(&v_max), "upper": v_max},
        },
        "barrier": {"quadratic": {"P": rows(&ps), "r": 1.0}, "eta": eta, "condition": "invariance"},
        "eps": 0.25,
    });
    set_fields(&mut doc, &sets);
    doc
}

fn main() {
    let path = format!("{}/examples/chain6.json", env!("CARGO_MANIFEST_DIR"));
    let text = serde_json::to_string_pretty(&chain6()).expect("json") + "\n";
    std::fs::write(path, text).expect("write example");
}
