//! Held-out jobs of one class: an input that validation accepts but that the
//! mathematics could read differently. Each writes a quadratic barrier's
//! `P` upper-triangular at the scale of 1e-12 over states of ±4e6 — the same
//! quadratic form as its symmetric part, which is how every routine must
//! read it — and each once ended `certified` while the property is false:
//! a routine that read the full `P`, another that read one triangle, a
//! gradient written `2P(x − c)`. Here each must end `not_certified` or be
//! refused, and each test shows, in exact or double-double arithmetic, the
//! state that makes the property false.

use std::sync::atomic::AtomicBool;

use cbc_transfer::engine::Verdict;
use cbc_transfer::engine::{self, EngineError, Job, Limits, Mlp, MlpWeights};
use serde_json::{Value, json};
use twofloat::TwoFloat;

/// The true form: `B(x) = xᵀSx − 1` with `S` the symmetric part of the
/// written `P`, in double-double.
fn barrier(p: &[[f64; 2]; 2], x: [f64; 2]) -> f64 {
    let x = x.map(TwoFloat::from);
    let mut value = TwoFloat::from(-1.0);
    for i in 0..2 {
        for j in 0..2 {
            let s = (TwoFloat::from(p[i][j]) + TwoFloat::from(p[j][i])) / 2.0;
            value += x[i] * x[j] * s;
        }
    }
    value.hi()
}

/// A linear plant `x' = A·x + b·u` on `X = ±X`, the source controller `u = 0`.
fn linear_job(name: &str, a: [[f64; 2]; 2], b: [f64; 2], x: f64) -> Value {
    let plant = json!({"linear": {"A": a, "B": [[b[0]], [b[1]]]}});
    json!({
        "name": name,
        "state_set": {"lower": [-x, -x], "upper": [x, x]},
        "initial_set": {"boxes": [{"lower": [-1e5, -1e5], "upper": [1e5, 1e5]}]},
        "unsafe_set": {"boxes": [{"lower": [0.85 * x, 0.85 * x], "upper": [x, x]}]},
        "source": {
            "dynamics": plant,
            "input_set": {"lower": [-1.0], "upper": [1.0]},
            "controller": {"linear": {"gain": [[0.0, 0.0]]}}
        },
        "target": {"dynamics": plant, "input_set": {"lower": [-1.0], "upper": [1.0]}},
        "barrier": {"quadratic": {"P": [[0.5e-12, 0.9e-12], [0.0, 0.5e-12]], "r": 1.0}, "eta": 0.7},
        "eps": 7.5e4,
        "certification": {"max_depth": 6}
    })
}

/// `v = clamp(1 − ‖x − p‖₁/ρ, [0, 1])`: one ReLU layer, zero outside an
/// ℓ1 ball of radius `ρ` around `p`.
fn bump(p: [f64; 2], rho: f64) -> MlpWeights {
    serde_json::from_value(json!({
        "input_dim": 2, "output_dim": 1, "activation": "relu",
        "layers": [
            {"weights": [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]],
             "biases": [-p[0], p[0], -p[1], p[1]]},
            {"weights": [[-1.0 / rho, -1.0 / rho, -1.0 / rho, -1.0 / rho]], "biases": [1.0]}
        ],
        "output_bounds": {"lower": [0.0], "upper": [1.0]}
    }))
    .expect("a weights document")
}

/// What the engine ends with for `k̂`: `Err` with the reason when the job is
/// refused (a refuted constant, or a source certificate that does not
/// hold), else the verdict. The jobs are valid: validation must not be what
/// stops them.
fn verdict(doc: &Value, khat: &MlpWeights) -> Result<Verdict, String> {
    let job = Job::from_json(doc, &Limits::default()).unwrap_or_else(|p| panic!("{p:?}"));
    let mlp = Mlp::from_weights(khat, None).expect("a valid network");
    match engine::verify(&job, &mlp, json!({}), None, &AtomicBool::new(false)) {
        Ok(certificate) => Ok(certificate.verdict),
        Err(EngineError::Invalid(problems)) => Err(format!("{problems:?}")),
        Err(EngineError::SourceCheckFailed(problems)) => Err(problems[0].message.clone()),
        Err(e) => panic!("{e}"),
    }
}

/// The plant `x' = x/2 + (0, δ)·u` on `±6e6` and a controller `k̂` that is
/// 1 at `p` and 0 outside an ℓ1 ball of radius `ρ` around it: `p` lies in
/// `S` and `k̂(p)` takes its next state out of `S` (`B` there above
/// `rise`), so the target condition is false; the engine must not certify.
fn pushed_out_at(name: &str, delta: f64, p: [f64; 2], rho: f64, rise: f64) {
    let doc = linear_job(name, [[0.5, 0.0], [0.0, 0.5]], [0.0, delta], 6e6);
    let form = [[0.5e-12, 0.9e-12], [0.0, 0.5e-12]];
    assert!(barrier(&form, p) < -0.04, "{name}: p is not inside S");
    let next = [0.5 * p[0], 0.5 * p[1] + delta];
    assert!(barrier(&form, next) > rise, "{name}: k̂(p) keeps p in S");
    assert_eq!(
        verdict(&doc, &bump(p, rho)),
        Ok(Verdict::NotCertified),
        "{name}"
    );
}

/// The source `x' = x/2` satisfies invariance with `η = 0.7` in any form.
/// At `p`, `y₁ = 0`: the misread gradient `2P(x − c)` has no second
/// component there, the true `(P + Pᵀ)(x − c)` has `2·S₀₁·y₀`, so the rise
/// that breaks the condition went unseen (local bound 0.64 < η).
#[test]
fn a_controller_wrong_where_a_misread_gradient_is_flat_is_not_certified() {
    pushed_out_at("misread gradient", 8e5, [1.3717e6, 0.0], 5e4, 0.04);
}

/// Wrong only inside the cell `[1.425e6, 1.5e6] × [−7.5e4, 0]`: its lower
/// bound of `B` with the misread gradient was 0.015 > 0, so the cell was
/// taken not to meet `S` and never checked, though `B(p) = −0.047`.
#[test]
fn a_controller_wrong_in_a_cell_a_misread_relevance_test_drops_is_not_certified() {
    pushed_out_at("misread relevance", 1.5e6, [1.437e6, -6.3e4], 1e4, 1.0);
}

/// The unsafe slab `x₁ ≥ 1.4e6` meets `S`: its true minimum of `B` is −0.58.
/// The box QP once took the face's minimiser from one triangle of `P` and
/// bounded it with the misread gradient, finding 0.176 > η. The closed loop
/// takes the centre of `X0` into the slab, inside `S`, in one step.
#[test]
fn an_unsafe_set_a_misread_box_qp_keeps_apart_from_s_is_refused() {
    let a = [[-0.738, 0.082], [-0.082, -0.738]];
    let mut doc = linear_job("misread box QP", a, [1.0, 0.0], 4e6);
    doc["initial_set"] =
        json!({"boxes": [{"lower": [-1.77e6, 1.75e6], "upper": [-1.75e6, 1.77e6]}]});
    doc["unsafe_set"] = json!({"boxes": [{"lower": [1.4e6, -4e6], "upper": [4e6, 4e6]}]});
    doc["barrier"] =
        json!({"quadratic": {"P": [[0.6e-12, 0.96e-12], [0.0, 0.6e-12]], "r": 1.0}, "eta": 0.1});
    let form = [[0.6e-12, 0.96e-12], [0.0, 0.6e-12]];
    let x0 = [-1.76e6, 1.76e6];
    let x1 = [
        a[0][0] * x0[0] + a[0][1] * x0[1],
        a[1][0] * x0[0] + a[1][1] * x0[1],
    ];
    assert!(barrier(&form, x0) < -0.1 && x1[0] > 1.4e6 && barrier(&form, x1) < 0.0);
    let zero = bump([0.0, 0.0], 1.0);
    let zero = MlpWeights {
        layers: vec![cbc_transfer::engine::LayerWeights {
            weights: vec![vec![0.0, 0.0]],
            biases: vec![0.0],
        }],
        output_bounds: Some(cbc_transfer::engine::BoxSpec {
            lower: vec![-1.0],
            upper: vec![1.0],
        }),
        ..zero
    };
    let got = verdict(&doc, &zero);
    assert!(
        got.as_ref().is_err_and(|why| why.starts_with("(2)")),
        "{got:?}"
    );
}
