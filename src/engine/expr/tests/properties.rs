//! Properties of random expressions: batches equal points, f32 stays near
//! f64, derivatives match finite differences, and interval and
//! interval-derivative modes enclose sampled values.

use super::*;

fn leaf() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => prop::sample::select(&VARS[..]).prop_map(str::to_string),
        1 => prop::sample::select(&["k", "pi", "0.5", "2", "3", "0.1", "1e-1", ".25"][..])
            .prop_map(str::to_string),
        1 => (-30i32..30).prop_map(|v| format!("{}", f64::from(v) / 10.0)),
    ]
}

const FUNCS: [&str; 9] = [
    "sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "atan",
];

/// Any expression of the language; domain problems are left in and the
/// properties skip the points or boxes where they occur.
fn raw_expr() -> impl Strategy<Value = String> {
    leaf().prop_recursive(4, 32, 2, |inner| {
        prop_oneof![
            (
                inner.clone(),
                prop::sample::select(&["+", "-", "*", "/"][..]),
                inner.clone()
            )
                .prop_map(|(a, op, b)| format!("({a} {op} {b})")),
            (prop::sample::select(&FUNCS[..]), inner.clone())
                .prop_map(|(f, a)| format!("{f}({a})")),
            (
                prop::sample::select(&["min", "max"][..]),
                inner.clone(),
                inner.clone()
            )
                .prop_map(|(f, a, b)| format!("{f}({a}, {b})")),
            (inner.clone(), -2i32..5).prop_map(|(a, n)| format!("({a})^{n}")),
            (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("({a})^({b})")),
            inner.clone().prop_map(|a| format!("-{a}")),
            inner.prop_map(|a| format!("+{a}")),
        ]
    })
}

/// Expressions that are defined and well conditioned everywhere, so that
/// numerical comparisons (f32 against f64, derivatives against finite
/// differences) can use fixed tolerances.
fn tame_expr() -> impl Strategy<Value = String> {
    leaf().prop_recursive(4, 32, 2, |inner| {
        prop_oneof![
            (
                inner.clone(),
                prop::sample::select(&["+", "-", "*"][..]),
                inner.clone()
            )
                .prop_map(|(a, op, b)| format!("({a} {op} {b})")),
            (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("{a} / (1 + ({b})^2)")),
            (
                prop::sample::select(&["sin", "cos", "atan", "tanh", "abs"][..]),
                inner.clone()
            )
                .prop_map(|(f, a)| format!("{f}({a})")),
            (
                prop::sample::select(&["min", "max"][..]),
                inner.clone(),
                inner.clone()
            )
                .prop_map(|(f, a, b)| format!("{f}({a}, {b})")),
            inner.clone().prop_map(|a| format!("exp(tanh({a}))")),
            inner.clone().prop_map(|a| format!("log(1 + ({a})^2)")),
            inner.clone().prop_map(|a| format!("sqrt(0.5 + ({a})^2)")),
            inner.clone().prop_map(|a| format!("tan(0.9 * atan({a}))")),
            (inner.clone(), 2i32..4).prop_map(|(a, n)| format!("({a})^{n}")),
            (inner.clone(), inner.clone()).prop_map(|(a, b)| format!("(1.5 + sin({a}))^tanh({b})")),
            inner.clone().prop_map(|a| format!("2^tanh({a})")),
            inner.clone().prop_map(|a| format!("1 / (2 + cos({a}))")),
            inner.prop_map(|a| format!("-{a}")),
        ]
    })
}

fn point() -> impl Strategy<Value = [f64; 3]> {
    [-2.0f64..2.0, -2.0f64..2.0, -2.0f64..2.0]
}

fn boxes() -> impl Strategy<Value = [Interval; 3]> {
    let side = (-2.0f64..2.0, prop_oneof![1 => Just(0.0), 4 => 0.0f64..0.5])
        .prop_map(|(c, r)| Interval::new(c - r, c + r));
    [side.clone(), side.clone(), side]
}

fn samples() -> impl Strategy<Value = Vec<[f64; 3]>> {
    let t = prop_oneof![1 => Just(0.0), 1 => Just(1.0), 3 => 0.0f64..1.0];
    prop::collection::vec([t.clone(), t.clone(), t], 6)
}

fn sample_in(b: &[Interval; 3], t: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| {
        (b[i].lo() + (b[i].hi() - b[i].lo()) * t[i]).clamp(b[i].lo(), b[i].hi())
    })
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 256,
        max_global_rejects: 1024,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(config())]

    /// (a) The batch kernels compute exactly what the point entry points do.
    #[test]
    fn batch_equals_point(srcs in prop::collection::vec(raw_expr(), 1..4), n in 0usize..700) {
        let srcs: Vec<&str> = srcs.iter().map(String::as_str).collect();
        let p = prog(&srcs);
        check_batch_matches_points(&p, n, &[0, 1, 2], &mut Scratch::new());
    }

    /// (b) f32 batches agree with f64 to f32 accuracy.
    #[test]
    fn f32_batch_close_to_f64(src in tame_expr(), xs in prop::collection::vec(point(), 1..40)) {
        let p = prog(&[&src]);
        // f32-representable inputs, so only arithmetic rounding differs.
        let cols64: Vec<Vec<f64>> = (0..3).map(|v| xs.iter().map(|x| f64::from(x[v] as f32)).collect()).collect();
        let cols32: Vec<Vec<f32>> = cols64.iter().map(|c| c.iter().map(|&v| v as f32).collect()).collect();
        let n = xs.len();
        let (mut o64, mut o32) = (vec![0.0f64; n], vec![0.0f32; n]);
        let (mut j64, mut j32) = (vec![vec![0.0f64; n]; 3], vec![vec![0.0f32; n]; 3]);
        {
            let x: Vec<&[f64]> = cols64.iter().map(Vec::as_slice).collect();
            let mut j: Vec<&mut [f64]> = j64.iter_mut().map(Vec::as_mut_slice).collect();
            p.jacobian_batch(&x, &[0, 1, 2], &mut [&mut o64[..]], &mut j, &mut Scratch::new());
        }
        {
            let x: Vec<&[f32]> = cols32.iter().map(Vec::as_slice).collect();
            let mut j: Vec<&mut [f32]> = j32.iter_mut().map(Vec::as_mut_slice).collect();
            p.jacobian_batch(&x, &[0, 1, 2], &mut [&mut o32[..]], &mut j, &mut Scratch::new());
        }
        let close = |a: f32, b: f64| (f64::from(a) - b).abs() <= 2e-3 * (1.0 + b.abs());
        for i in 0..n {
            prop_assume!(o64[i].abs() < 1e6);
            prop_assert!(close(o32[i], o64[i]), "{src} at {i}: {} vs {}", o32[i], o64[i]);
            let x: [f64; 3] = std::array::from_fn(|v| cols64[v][i]);
            for v in 0..3 {
                if close(j32[v][i], j64[v][i]) {
                    continue;
                }
                // Allowed only next to a kink of abs/min/max, where f32 may
                // take the other branch: the f64 Jacobian jumps nearby.
                let jac_at = |d: f64| {
                    let (mut o, mut j) = ([0.0], [0.0; 3]);
                    p.jacobian(&x.map(|c| c + d), &[0, 1, 2], &mut o, &mut j);
                    j[v]
                };
                let (lo, hi) = (jac_at(-1e-4), jac_at(1e-4));
                prop_assert!(
                    (lo - hi).abs() > 1e-2 * (1.0 + lo.abs()),
                    "{src} at {x:?}: d/dx{v} {} vs {}", j32[v][i], j64[v][i]
                );
            }
        }
    }

    /// (c) Forward mode agrees with central finite differences.
    #[test]
    fn jacobian_matches_finite_differences(src in tame_expr(), x in point()) {
        let p = prog(&[&src]);
        let (mut out, mut jac) = ([0.0], [0.0; 3]);
        p.jacobian(&x, &[0, 1, 2], &mut out, &mut jac);
        prop_assume!(out[0].abs() < 1e6);
        let f = |x: [f64; 3]| { let mut o = [0.0]; p.eval(&x, &mut o); o[0] };
        for v in 0..3 {
            let fd = |h: f64| {
                let (mut a, mut b) = (x, x);
                a[v] += h;
                b[v] -= h;
                (f(a) - f(b)) / (2.0 * h)
            };
            let (coarse, fine) = (fd(1e-4), fd(5e-5));
            // A kink inside the stencil (abs, min, max) or a steep third
            // derivative shows up as disagreement between the two steps.
            prop_assume!((coarse - fine).abs() <= 1e-6 * (1.0 + fine.abs()));
            let tol = 1e-5 * (1.0 + jac[v].abs()) + 1e-9 * (1.0 + out[0].abs());
            prop_assert!((jac[v] - fine).abs() <= tol, "{src}: d/dx{v} = {} vs fd {fine}", jac[v]);
        }
    }

    /// (d) Interval enclosures contain the point values of the box.
    #[test]
    fn interval_encloses_samples(src in raw_expr(), b in boxes(), ts in samples()) {
        let p = prog(&[&src]);
        let mut enc = [Interval::ZERO];
        let r = p.eval_interval(&b, &mut enc);
        prop_assume!(r.is_ok());
        for t in &ts {
            let x = sample_in(&b, t);
            let mut v = [0.0];
            p.eval(&x, &mut v);
            if v[0].is_finite() {
                prop_assert!(enc[0].contains(v[0]), "{src} over {b:?}: {:?} misses {} at {x:?}", enc[0], v[0]);
            }
        }
    }

    /// (e) Interval Jacobians contain the point Jacobians of the box.
    #[test]
    fn interval_jacobian_encloses_samples(src in raw_expr(), b in boxes(), ts in samples()) {
        let p = prog(&[&src]);
        let (mut enc, mut ienc) = ([Interval::ZERO], [Interval::ZERO; 3]);
        let r = p.jacobian_interval(&b, &[0, 1, 2], &mut enc, &mut ienc);
        prop_assume!(r.is_ok());
        for t in &ts {
            let x = sample_in(&b, t);
            let (mut v, mut j) = ([0.0], [0.0; 3]);
            p.jacobian(&x, &[0, 1, 2], &mut v, &mut j);
            if v[0].is_finite() {
                prop_assert!(enc[0].contains(v[0]), "{src}: value");
            }
            for k in 0..3 {
                if j[k].is_finite() {
                    prop_assert!(ienc[k].contains(j[k]), "{src} over {b:?}: d/dx{k} {:?} misses {} at {x:?}", ienc[k], j[k]);
                }
            }
        }
    }
}
