//! Writes `examples/cartpole.json` and `examples/cartpole-cubic.json`: a
//! cart-pole balanced upright by the LQR controller of its linearisation
//! (clamped to `U`), the LQR cost as the barrier, the *nonlinear* dynamics as
//! expressions (explicit Euler). The sets and `η` are chosen from the
//! linearised closed loop with room for the nonlinearity; nothing here is
//! trusted — `cbc-transfer check` verifies the source certificate
//! (adaptively, docs/design.md §1.6). Run with
//! `cargo run --release --example gen_cartpole`.
//!
//! State (cart position, cart velocity, pole angle from upright, angular
//! velocity); a point mass `mp` on a massless rod of length `l`, cart `mc`,
//! force `a·u1`. The target's actuator is weaker (`a` = 1 → 0.8) with the
//! same largest force (`Û = U/0.8`): only the force changes, so
//! `v = clamp(k(x)/0.8, Û)` reproduces the source's next state on all of `X`,
//! saturation included (a `Û` wider than that would make the mismatch real
//! wherever `k` saturates — at cell centres just outside the ellipsoid).
//!
//! The cubic variant's target actuator also stiffens, force `0.8·v + c·v³`:
//! the exact inverse solves `0.8·v + c·v³ = k(x)`, which is not affine, so
//! the affine warm start (docs/design.md §1.7) is not enough and training
//! has to learn the correction. `Û` ends where the force reaches `U`'s
//! (the force grows with `v`), so the exact inverse is again inside `Û` and
//! reproduces the source on all of `X`; the source side is the cart-pole's.

use nalgebra::{DMatrix, DVector};
use serde_json::{Value, json};

type M = DMatrix<f64>;

const TAU: f64 = 0.02;
const GRAVITY: f64 = 9.8;
const CART: f64 = 1.0;
const POLE: f64 = 0.1;
const LENGTH: f64 = 0.5;
/// The pole angle's extent of the ellipsoid `{B ≤ 0}`: small enough that the
/// dynamics' nonlinearity (`sin θ − θ`, `ω² sin θ`, `cos θ·u`) eats only a
/// part of the linear loop's contraction.
const ANGLE: f64 = 0.25;
/// The target's actuator gain.
const WEAK: f64 = 0.8;
/// The cubic variant's stiffening `c`: large enough that the affine warm
/// start's sampled bound reaches η (at 0.002 it stays below), small enough
/// that a trained 2×64 network is certified within docs/design.md §4's 120 s.
const CUBIC: f64 = 0.007;

/// The discrete Riccati equation by fixed-point iteration; returns `(P, K)`
/// with `u = −K·x` the optimal feedback.
fn dare(a: &M, b: &M, q: &M, r: &M) -> (M, M) {
    let mut p = q.clone();
    for _ in 0..1_000_000 {
        let gain = (r + b.transpose() * &p * b)
            .try_inverse()
            .expect("invertible")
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
    ((&s + s.transpose()) * 0.5).symmetric_eigenvalues().min()
}

/// Round `x > 0` to two significant digits, up or down, as a short decimal.
fn round2(x: f64, up: bool) -> f64 {
    let exponent = x.log10().floor() as i32 - 1;
    let mantissa = x / 10f64.powi(exponent);
    let mantissa = if up {
        mantissa.ceil()
    } else {
        mantissa.floor()
    };
    format!("{mantissa}e{exponent}").parse().expect("a decimal")
}

fn rows(m: &M) -> Value {
    json!(
        (0..m.nrows())
            .map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    )
}

fn neg(v: &[f64]) -> Vec<f64> {
    v.iter().map(|x| -x).collect()
}

/// The linearisation at the upright, `x⁺ = A·x + B·u`, of the Euler step.
fn linearised() -> (M, M) {
    let mut ac = M::zeros(4, 4);
    ac[(0, 1)] = 1.0;
    ac[(1, 2)] = -POLE * GRAVITY / CART;
    ac[(2, 3)] = 1.0;
    ac[(3, 2)] = (CART + POLE) * GRAVITY / (LENGTH * CART);
    let mut bc = M::zeros(4, 1);
    bc[(1, 0)] = 1.0 / CART;
    bc[(3, 0)] = -1.0 / (LENGTH * CART);
    (M::identity(4, 4) + ac * TAU, bc * TAU)
}

/// The nonlinear Euler step with force `a·u1 + c·u1³` (`c = 0` writes `a·u1`).
fn dynamics(a: f64, c: f64) -> Value {
    let force = if c == 0.0 { "a*u1" } else { "(a*u1 + c*u1^3)" };
    let expressions = [
        "x1 + tau*x2".to_string(),
        format!("x2 + tau*({force} + mp*sin(x3)*(l*x4^2 - g*cos(x3)))/(mc + mp*sin(x3)^2)"),
        "x3 + tau*x4".to_string(),
        format!(
            "x4 + tau*((mc + mp)*g*sin(x3) - cos(x3)*({force} + mp*l*x4^2*sin(x3)))/(l*(mc + mp*sin(x3)^2))"
        ),
    ];
    let mut params = json!({"tau": TAU, "g": GRAVITY, "mc": CART, "mp": POLE, "l": LENGTH, "a": a});
    if c != 0.0 {
        params["c"] = json!(c);
    }
    json!({"expressions": expressions, "params": params})
}

/// The smallest `v` (to the last bit) with `a·v + c·v³ ≥ force`, for `c ≥ 0`:
/// the end of `Û` at which the target's force reaches the source's largest.
fn input_for(force: f64, a: f64, c: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, force / a);
    while hi - lo > f64::EPSILON * hi {
        let mid = 0.5 * (lo + hi);
        if a * mid + c * mid.powi(3) < force {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

/// The cart-pole whose target's force is `WEAK·v + cubic·v³`.
fn cartpole(cubic: f64) -> Value {
    let (a, b) = linearised();
    let q = M::from_diagonal(&DVector::from_vec(vec![1.0, 1.0, 10.0, 1.0]));
    let (p, k) = dare(&a, &b, &q, &M::identity(1, 1));
    let lambda = contraction(&p, &(&a - &b * &k));
    // B = xᵀ(P/s)x − 1 with the ellipsoid's angle extent ANGLE.
    let s = ANGLE * ANGLE / p.clone().try_inverse().unwrap()[(2, 2)];
    let ps = &p * (1.0 / s);
    let p_inv = ps.clone().try_inverse().unwrap();
    let extent: Vec<f64> = (0..4).map(|j| p_inv[(j, j)].sqrt()).collect();
    let k_range = (&k * &p_inv * k.transpose())[(0, 0)].sqrt();
    // A whole number at least a quarter above k's range on the ellipsoid.
    let u_max = (1.25 * k_range).ceil();
    let v_max = if cubic == 0.0 {
        u_max / WEAK
    } else {
        input_for(u_max, WEAK, cubic)
    };
    // Half of the linear loop's contraction is left to the nonlinearity.
    let eta = round2(0.5 * lambda, false);
    let safe: Vec<f64> = extent
        .iter()
        .map(|w| round2(w * (1.0 + 2.0 * eta).sqrt() * 1.001, true))
        .collect();
    let state: Vec<f64> = extent.iter().map(|w| round2(1.1 * w, true)).collect();
    // X0: the box of half-widths a·w_j with the largest a whose vertices have
    // B ≤ −2η, shrunk by a tenth.
    let vertex_max = (0..16u32)
        .map(|signs| {
            let x = DVector::from_fn(4, |j, _| {
                if signs >> j & 1 == 1 {
                    extent[j]
                } else {
                    -extent[j]
                }
            });
            (x.transpose() * &ps * &x)[(0, 0)]
        })
        .fold(0.0, f64::max);
    let scale = 0.9 * ((1.0 - 2.0 * eta) / vertex_max).sqrt();
    let initial: Vec<f64> = extent.iter().map(|w| round2(scale * w, false)).collect();
    eprintln!(
        "cartpole: λ = {lambda:.4e}, η = {eta:.4e}, K = {k:?}, U = ±{u_max}, Û = ±{v_max}, state ±{state:?}"
    );
    let name = if cubic == 0.0 {
        format!("cart-pole upright: actuator 1 -> {WEAK}")
    } else {
        format!("cart-pole upright: actuator u -> {WEAK} u + {cubic} u^3")
    };
    json!({
        "name": name,
        "state_set": {"lower": neg(&state), "upper": state},
        "initial_set": {"boxes": [{"lower": neg(&initial), "upper": initial}]},
        "unsafe_set": {"outside": {"lower": neg(&safe), "upper": safe}},
        "source": {
            "dynamics": dynamics(1.0, 0.0),
            "input_set": {"lower": [-u_max], "upper": [u_max]},
            "controller": {"linear": {"gain": rows(&(-&k))}},
        },
        "target": {
            "dynamics": dynamics(WEAK, cubic),
            "input_set": {"lower": [-v_max], "upper": [v_max]},
        },
        "barrier": {"quadratic": {"P": rows(&ps), "r": 1.0}, "eta": eta, "condition": "invariance"},
        "figures": {"axes": ["x3", "x4"], "labels": ["cart position", "cart velocity", "pole angle", "angular velocity"]},
        "eps": 0.05,
    })
}

fn main() {
    for (file, cubic) in [("cartpole", 0.0), ("cartpole-cubic", CUBIC)] {
        let path = format!("{}/examples/{file}.json", env!("CARGO_MANIFEST_DIR"));
        let text = serde_json::to_string_pretty(&cartpole(cubic)).expect("json") + "\n";
        std::fs::write(path, text).expect("write example");
    }
}
