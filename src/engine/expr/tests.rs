use std::collections::BTreeMap;
use std::f64::consts::PI;

use proptest::prelude::*;

use super::tape::Op;
use super::*;

const VARS: [&str; 3] = ["x1", "x2", "u1"];

fn strings(s: &[&str]) -> Vec<String> {
    s.iter().map(|s| s.to_string()).collect()
}

fn params(p: &[(&str, f64)]) -> BTreeMap<String, f64> {
    p.iter().map(|&(k, v)| (k.to_string(), v)).collect()
}

fn default_params() -> BTreeMap<String, f64> {
    params(&[("k", 0.3), ("tau", 0.01)])
}

fn compile(srcs: &[&str]) -> Result<Program, ExprError> {
    Program::compile(&strings(srcs), &strings(&VARS), &default_params())
}

fn prog(srcs: &[&str]) -> Program {
    compile(srcs).unwrap_or_else(|e| panic!("{srcs:?}: {e}"))
}

fn err(src: &str) -> ExprError {
    match compile(&[src]) {
        Ok(_) => panic!("{src:?} compiled"),
        Err(e) => e,
    }
}

fn value(src: &str, x: [f64; 3]) -> f64 {
    let mut out = [0.0];
    prog(&[src]).eval(&x, &mut out);
    out[0]
}

fn iv(lo: f64, hi: f64) -> Interval {
    Interval::new(lo, hi)
}

/// Interval value of a single expression over a box.
fn enclose(src: &str, x: [Interval; 3]) -> Result<Interval, DomainError> {
    let mut out = [Interval::ZERO];
    prog(&[src]).eval_interval(&x, &mut out)?;
    Ok(out[0])
}

fn point_box(x: [f64; 3]) -> [Interval; 3] {
    x.map(Interval::point)
}

// ---------------------------------------------------------------- parser

#[test]
fn precedence_and_associativity() {
    let x = [3.0, 2.0, 0.5];
    let cases: &[(&str, f64)] = &[
        ("1 + 2 * 3", 7.0),
        ("(1 + 2) * 3", 9.0),
        ("2 ^ 3 ^ 2", 512.0),
        ("(2 ^ 3) ^ 2", 64.0),
        ("-2 ^ 2", -4.0),
        ("(-2) ^ 2", 4.0),
        ("-x1^2", -9.0),
        ("2^-1", 0.5),
        ("2^-1^2", 0.5),
        ("-2^-2", -0.25),
        ("8 / 4 / 2", 1.0),
        ("8 - 4 - 2", 2.0),
        ("2 * 3 ^ 2", 18.0),
        ("x1 - x2 - u1", 0.5),
        ("x1 / x2 * u1", 0.75),
        ("x1 - x2 * u1 + 1", 3.0),
        ("+3 - -2", 5.0),
        ("--3", 3.0),
        ("- -x1", 3.0),
        ("-+-x1", 3.0),
        ("2 * -3", -6.0),
        ("2 ^ +2", 4.0),
        ("1e-3", 0.001),
        (".5", 0.5),
        ("2.5E2", 250.0),
        ("1.", 1.0),
        ("1e+2", 100.0),
        ("pi", PI),
        ("min(1, 2) + max(1, 2)", 3.0),
        ("min(x1, -x1) * max(u1, x2)", -6.0),
        ("x2 ^ x2", 4.0),
        ("x1^-1", 1.0 / 3.0),
        ("x1^0", 1.0),
        ("x1^1", 3.0),
        ("-x1^-2", -(1.0 / 9.0)),
        ("(-x1)^3", -27.0),
        ("2^10", 1024.0),
        ("k * 10", 3.0),
        ("\t x1 \n+\r 1 ", 4.0),
        ("((((x1))))", 3.0),
    ];
    for &(src, want) in cases {
        assert_eq!(value(src, x), want, "{src}");
    }
}

#[test]
fn functions_match_std() {
    let x = [0.7, 2.0, -0.5];
    let cases: &[(&str, f64)] = &[
        ("sin(x1)", 0.7f64.sin()),
        ("cos(x1)", 0.7f64.cos()),
        ("tan(x1)", 0.7f64.tan()),
        ("exp(x1)", 0.7f64.exp()),
        ("log(x2)", 2f64.ln()),
        ("sqrt(x2)", 2f64.sqrt()),
        ("abs(u1)", 0.5),
        ("tanh(x1)", 0.7f64.tanh()),
        ("atan(x1)", 0.7f64.atan()),
        ("x2 ^ x1", 2f64.powf(0.7)),
        ("x2 ^ 0.5", 2f64.powf(0.5)),
        ("u1 ^ 0.5", f64::NAN), // exp(y ln x) with x < 0
    ];
    for &(src, want) in cases {
        let got = value(src, x);
        assert!(
            got == want || (got.is_nan() && want.is_nan()),
            "{src}: {got} vs {want}"
        );
    }
}

#[test]
fn syntax_errors_have_positions_and_messages() {
    let cases: &[(&str, usize, &str)] = &[
        ("(x1 x2)", 4, "expected ')' or an operator, found 'x2'"),
        (
            "x1 x2",
            3,
            "expected an operator or end of input, found 'x2'",
        ),
        (
            "x1 +",
            4,
            "expected a number, a name or '(', found end of input",
        ),
        (
            "",
            0,
            "expected a number, a name or '(', found end of input",
        ),
        (
            "   ",
            3,
            "expected a number, a name or '(', found end of input",
        ),
        ("x1 * )", 5, "expected a number, a name or '(', found ')'"),
        ("(x1", 3, "expected ')' or an operator, found end of input"),
        ("x1)", 2, "expected an operator or end of input, found ')'"),
        (
            "x1(2)",
            2,
            "expected an operator or end of input, found '('",
        ),
        (
            "x1 ^",
            4,
            "expected a number, a name or '(', found end of input",
        ),
        ("x1 ^ * 2", 5, "expected a number, a name or '(', found '*'"),
        ("sin + 1", 4, "expected '(' after function 'sin', found '+'"),
        (
            "sin",
            3,
            "expected '(' after function 'sin', found end of input",
        ),
        ("sin()", 4, "function 'sin' takes 1 argument, found 0"),
        (
            "sin(x1, x2)",
            6,
            "function 'sin' takes 1 argument, found more",
        ),
        ("min(x1)", 6, "function 'min' takes 2 arguments, found 1"),
        ("max()", 4, "function 'max' takes 2 arguments, found 0"),
        (
            "min(x1, x2, u1)",
            10,
            "function 'min' takes 2 arguments, found more",
        ),
        ("min(x1 x2)", 7, "expected ',' or an operator, found 'x2'"),
        (
            "max(x1, x2 x1)",
            11,
            "expected ')' or an operator, found 'x1'",
        ),
        ("min(x1,)", 7, "expected a number, a name or '(', found ')'"),
        ("1.2.3 + x1", 0, "malformed number '1.2.3'"),
        ("x1 * 2x1", 5, "malformed number '2x1'"),
        ("1e400", 0, "number '1e400' is out of range"),
        ("x1 $ 2", 3, "unexpected character '$'"),
        ("x1 + é", 5, "unexpected character 'é'"),
    ];
    for &(src, position, message) in cases {
        let e = err(src);
        assert_eq!(
            (e.expression, e.position, e.message.as_str()),
            (0, position, message),
            "{src:?}"
        );
    }
    assert_eq!(
        err("(x1 x2)").to_string(),
        "expression 0, column 5: expected ')' or an operator, found 'x2'"
    );
}

#[test]
fn errors_name_their_expression() {
    let e = compile(&["x1", "x2 +", "x2 ++"]).unwrap_err();
    assert_eq!((e.expression, e.position), (1, 4));
    assert!(e.to_string().starts_with("expression 1, column 5: "), "{e}");
}

#[test]
fn unknown_names_are_listed() {
    let e = err("x1 + foo * 2");
    assert_eq!(e.position, 5);
    assert!(e.message.starts_with("unknown name 'foo'"), "{}", e.message);
    for known in [
        "variables x1, x2, u1",
        "parameters k, tau",
        "pi",
        "sin",
        "max",
    ] {
        assert!(
            e.message.contains(known),
            "{known} missing from {}",
            e.message
        );
    }
    let e = err("bar(x1)");
    assert_eq!(e.position, 0);
    assert!(
        e.message.starts_with("unknown function 'bar'"),
        "{}",
        e.message
    );
    assert!(e.message.contains("sin, cos, tan"), "{}", e.message);
    // Long lists are cut.
    let vars: Vec<String> = (0..100).map(|i| format!("v{i}")).collect();
    let e = Program::compile(&strings(&["nope"]), &vars, &BTreeMap::new()).unwrap_err();
    assert!(e.message.contains("v39 and 60 more"), "{}", e.message);
    assert!(e.message.contains("parameters (none)"), "{}", e.message);
}

#[test]
fn ambiguous_and_invalid_names() {
    let compile_with = |src: &str, vars: &[&str], p: &[(&str, f64)]| {
        Program::compile(&strings(&[src]), &strings(vars), &params(p))
    };
    let e = compile_with("1 + x", &["x", "x"], &[]).unwrap_err();
    assert_eq!(e.position, 4);
    assert!(e.message.contains("listed 2 times"), "{}", e.message);
    let e = compile_with("g * x", &["x", "g"], &[("g", 9.8)]).unwrap_err();
    assert!(
        e.message.contains("both a variable and a parameter"),
        "{}",
        e.message
    );
    let e = compile_with("sin(1)", &["sin"], &[]).unwrap_err();
    assert!(e.message.contains("'sin' is ambiguous"), "{}", e.message);
    let e = compile_with("2 * pi", &["pi"], &[]).unwrap_err();
    assert_eq!(e.position, 4);
    assert!(e.message.contains("'pi' is ambiguous"), "{}", e.message);
    let e = compile_with("g", &[], &[("g", f64::NAN)]).unwrap_err();
    assert!(
        e.message.contains("parameter 'g' is not finite"),
        "{}",
        e.message
    );
    // Clashes only matter where the name is used.
    assert!(compile_with("1 + y", &["x", "x", "y"], &[("g", f64::INFINITY)]).is_ok());
}

#[test]
fn nesting_limit() {
    let nest = |n: usize| format!("{}x1{}", "(".repeat(n), ")".repeat(n));
    assert_eq!(value(&nest(256), [1.5, 0.0, 0.0]), 1.5);
    let e = err(&nest(257));
    assert_eq!(
        (e.position, e.message.as_str()),
        (256, "expression nested deeper than 256")
    );

    let signs = |n: usize| format!("{}x1", "-".repeat(n));
    assert_eq!(value(&signs(256), [1.5, 0.0, 0.0]), 1.5);
    let e = err(&signs(60_000));
    assert_eq!(
        (e.position, e.message.as_str()),
        (256, "expression nested deeper than 256")
    );

    let calls = format!("{}x1{}", "sin(".repeat(300), ")".repeat(300));
    assert_eq!(err(&calls).message, "expression nested deeper than 256");
    let powers = format!("x1{}", "^x1".repeat(300));
    assert_eq!(err(&powers).message, "expression nested deeper than 256");
}

#[test]
fn huge_inputs_are_errors_not_stack_overflows() {
    let parens = format!("{}x1{}", "(".repeat(100_000), ")".repeat(100_000));
    assert!(compile(&[&parens]).is_err());
    let minus = format!("{}x1", "-".repeat(100_000));
    assert!(compile(&[&minus]).is_err());
    assert!(err(&minus).message.contains("longer than 65536"));
}

#[test]
fn length_limit() {
    let ok = format!("x1{}", " ".repeat(MAX_SOURCE_CHARS - 2));
    assert!(compile(&[&ok]).is_ok());
    let e = err(&format!("{ok} "));
    assert_eq!(e.position, MAX_SOURCE_CHARS);
    assert_eq!(e.message, "expression longer than 65536 characters");
}

#[test]
fn node_limit_spans_the_program() {
    // 20000 terms: 39999 nodes per expression, under the length limit.
    let long = format!("x1{}", "+x1".repeat(19_999));
    assert!(long.len() < MAX_SOURCE_CHARS);
    assert!(compile(&[&long, &long]).is_ok());
    let e = compile(&[&long, &long, &long]).unwrap_err();
    assert_eq!(e.expression, 2);
    assert_eq!(e.message, "program has more than 100000 nodes");
}

#[test]
fn parsing_uses_constant_stack() {
    // The parser keeps its state on the heap, so even a thread with a tiny
    // stack parses the deepest accepted inputs and rejects deeper ones.
    let handle = std::thread::Builder::new()
        .stack_size(64 * 1024)
        .spawn(|| {
            let nest = format!("{}x1{}", "(".repeat(256), ")".repeat(256));
            let calls = format!("{}x1{}", "min(1, ".repeat(256), ")".repeat(256));
            let powers = format!("x1{}", "^-x1".repeat(128));
            let ok = compile(&[&nest, &calls, &powers]).map(|p| p.n_outputs());
            let deep = format!("{}x1{}", "(".repeat(30_000), ")".repeat(30_000));
            (ok.ok(), compile(&[&deep]).err().map(|e| e.message))
        })
        .expect("spawn");
    let (ok, deep) = handle.join().expect("no stack overflow");
    assert_eq!(ok, Some(3));
    assert_eq!(deep.as_deref(), Some("expression nested deeper than 256"));
}

// --------------------------------------------------------- folding, tape

#[test]
fn folded_constants_keep_sound_enclosures() {
    let b = point_box([0.0; 3]);
    // 0.1 * 3 - 0.3 is 0 in the reals but 5.55e-17 in f64: point mode keeps
    // the f64 result, interval mode must still contain 0.
    assert_eq!(value("0.1 * 3 - 0.3", [0.0; 3]), 0.1 * 3.0 - 0.3);
    assert!(enclose("0.1 * 3 - 0.3", b).unwrap().contains(0.0));
    assert!(enclose("1/3*3 - 1", b).unwrap().contains(0.0));
    assert!(enclose("(1/3 - 0.1) * 30 - 7", b).unwrap().contains(0.0));
    assert!(enclose("sin(pi)", b).unwrap().contains(0.0));
    assert!(enclose("exp(log(3)) - 3", b).unwrap().contains(0.0));

    let exact =
        |src: &str, v: f64| assert_eq!(enclose(src, b).unwrap(), Interval::point(v), "{src}");
    exact("2^-3", 0.125);
    exact("1/4", 0.25);
    exact("0.5", 0.5);
    exact("3 - 0.5", 2.5);
    exact("-(0.5) * 4", -2.0);
    exact("sqrt(4)", 2.0);
    exact("abs(-2.5)", 2.5);
    exact("1e22", 1e22);
    exact("tau", 0.01); // parameters are exact by definition
    exact("min(3, 0.5)", 0.5);

    let wide = |src: &str, v: f64| {
        let e = enclose(src, b).unwrap();
        assert!(e.contains(v) && e.lo() < e.hi(), "{src}: {e:?}");
    };
    wide("0.1", 0.1);
    wide("1/3", 1.0 / 3.0);
    wide("sqrt(2)", 2f64.sqrt());
    wide("1e23", 1e23);
    wide("2 * pi", 2.0 * PI);
    assert_eq!(
        enclose("0.1", b).unwrap(),
        iv(0.1f64.next_down(), 0.1f64.next_up())
    );
    let pi = enclose("pi", b).unwrap();
    assert!(pi.lo() <= PI && pi.hi() > PI, "real pi is above the f64 PI");
}

#[test]
fn folding_shrinks_the_tape() {
    let ops = |src: &str| prog(&[src]).tape.iter().map(|i| i.op).collect::<Vec<_>>();
    assert_eq!(ops("2 * pi * tau").len(), 1);
    assert!(matches!(ops("x1 * (2 + 3)")[..], [Op::Var(0), Op::MulC(_)]));
    assert!(matches!(ops("x1 - 1")[..], [Op::Var(0), Op::AddC(_)]));
    assert!(matches!(ops("1 - x1")[..], [Op::Var(0), Op::CSub(_)]));
    assert!(matches!(ops("1 / x1")[..], [Op::Var(0), Op::CDiv(_)]));
    assert!(matches!(ops("x1 / 2")[..], [Op::Var(0), Op::DivC(_)]));
    assert!(matches!(ops("x1 ^ (1 + 1)")[..], [Op::Var(0), Op::Powi(2)]));
    assert!(matches!(
        ops("x1 ^ 0.5")[..],
        [Op::Var(0), Op::Const(_), Op::Pow]
    ));
    assert!(matches!(
        ops("x1 ^ (0.1 * 20)")[..],
        [Op::Var(0), Op::Const(_), Op::Pow]
    ));
    // Shared subexpressions, also across outputs, are computed once.
    let p = prog(&["sin(x1) + sin(x1)", "sin(x1) * 2"]);
    let sines = p
        .tape
        .iter()
        .filter(|i| i.op == Op::Unary(ops::Func::Sin))
        .count();
    assert_eq!(sines, 1);
    let mut out = [0.0; 2];
    p.eval(&[0.4, 0.0, 0.0], &mut out);
    assert_eq!(out, [0.4f64.sin() + 0.4f64.sin(), 0.4f64.sin() * 2.0]);
}

#[test]
fn registers_are_reused() {
    let long = (1..=1000)
        .map(|i| format!("{i} * x{}", i % 2 + 1))
        .collect::<Vec<_>>()
        .join(" + ");
    let p = prog(&[&long]);
    // x1, x2, the running sum, the next term, and the new sum.
    assert!(p.n_regs <= 5, "{} registers", p.n_regs);
    let mut out = [0.0];
    p.eval(&[1.0, 2.0, 0.0], &mut out);
    let want: f64 = (1..=1000)
        .map(|i| i as f64 * if i % 2 == 0 { 1.0 } else { 2.0 })
        .sum();
    assert_eq!(out[0], want);
}

#[test]
fn constant_domain_errors_are_not_folded_away() {
    let b = point_box([0.0; 3]);
    assert!(value("sqrt(-1)", [0.0; 3]).is_nan());
    let e = enclose("sqrt(-1)", b).unwrap_err();
    assert_eq!(
        (e.operation.as_str(), e.operand),
        ("sqrt", Interval::point(-1.0))
    );
    assert!(value("tan(pi / 2)", [0.0; 3]).is_finite());
    assert_eq!(enclose("tan(pi / 2)", b).unwrap_err().operation, "tan");
    assert_eq!(value("1 / 0", [0.0; 3]), f64::INFINITY);
    assert_eq!(enclose("1 / 0", b).unwrap_err().operation, "division");
    assert_eq!(enclose("x1 / 0", b).unwrap_err().operation, "division");
    assert_eq!(enclose("log(0)", b).unwrap_err().operation, "log");
    assert_eq!(
        enclose("0 ^ -1", b).unwrap_err().operation,
        "negative power"
    );
    assert_eq!(enclose("(-8) ^ (1/3)", b).unwrap_err().operation, "power");
}

// ------------------------------------------------------------ domain errors

#[test]
fn domain_errors_report_operation_operand_and_expression() {
    let x1 = |lo, hi| [iv(lo, hi), iv(1.0, 2.0), iv(0.0, 0.0)];
    let check =
        |srcs: &[&str], b: [Interval; 3], expression: usize, operation: &str, operand: Interval| {
            let p = prog(srcs);
            let mut out = vec![Interval::ZERO; p.n_outputs()];
            let e = p.eval_interval(&b, &mut out).unwrap_err();
            assert_eq!(
                (e.expression, e.operation.as_str(), e.operand),
                (expression, operation, operand),
                "{srcs:?}"
            );
            e
        };
    let e = check(&["x1", "sqrt(x1)"], x1(-0.5, 2.0), 1, "sqrt", iv(-0.5, 2.0));
    assert_eq!(
        e.to_string(),
        "expression 1: sqrt of [-0.5, 2] may be negative"
    );
    let e = check(&["log(x1)"], x1(0.0, 1.0), 0, "log", iv(0.0, 1.0));
    assert_eq!(
        e.to_string(),
        "expression 0: log of [0, 1] may be zero or negative"
    );
    let e = check(&["x2 / x1"], x1(-1.0, 1.0), 0, "division", iv(-1.0, 1.0));
    assert_eq!(
        e.to_string(),
        "expression 0: division by [-1, 1], which may be zero"
    );
    check(&["1 / x1"], x1(-1.0, 1.0), 0, "division", iv(-1.0, 1.0));
    let e = check(&["tan(x1)"], x1(1.5, 1.7), 0, "tan", iv(1.5, 1.7));
    assert_eq!(
        e.to_string(),
        "expression 0: tan of [1.5, 1.7] may cross a pole"
    );
    check(&["x1 ^ 0.5"], x1(-1.0, 1.0), 0, "power", iv(-1.0, 1.0));
    check(&["x1 ^ x2"], x1(0.0, 1.0), 0, "power", iv(0.0, 1.0));
    check(
        &["x1 ^ -2"],
        x1(-1.0, 1.0),
        0,
        "negative power",
        iv(-1.0, 1.0),
    );
    // A subexpression shared by several outputs is blamed on the first.
    check(
        &["x2", "sqrt(x1) * 2", "sqrt(x1) + 1"],
        x1(-1.0, 1.0),
        1,
        "sqrt",
        iv(-1.0, 1.0),
    );
    // Large numbers are printed compactly.
    let e = check(&["sqrt(x1)"], x1(-1e20, 1e-7), 0, "sqrt", iv(-1e20, 1e-7));
    assert_eq!(
        e.to_string(),
        "expression 0: sqrt of [-1e20, 1e-7] may be negative"
    );

    // sqrt is fine at 0, its derivative is not.
    let p = prog(&["sqrt(x1)"]);
    let (mut out, mut jac) = ([Interval::ZERO], [Interval::ZERO]);
    assert!(p.eval_interval(&x1(0.0, 1.0), &mut out).is_ok());
    let e = p
        .jacobian_interval(&x1(0.0, 1.0), &[0], &mut out, &mut jac)
        .unwrap_err();
    assert_eq!(
        (e.operation.as_str(), e.operand),
        ("sqrt derivative", iv(0.0, 1.0))
    );
    assert!(e.to_string().contains("derivative is unbounded"));
    // ... but only along directions the operand depends on.
    let mut jac = [Interval::UNIT];
    p.jacobian_interval(&x1(0.0, 1.0), &[1], &mut out, &mut jac)
        .unwrap();
    assert_eq!(jac[0], Interval::ZERO);
    let (mut v, mut j) = ([0.0], [1.0, 1.0]);
    p.jacobian(&[0.0, 1.0, 0.0], &[1, 0], &mut v, &mut j);
    assert_eq!((v[0], j), (0.0, [0.0, f64::INFINITY]));
}

#[test]
fn unbounded_or_invalid_input_boxes_stay_sound() {
    let p = prog(&["sin(x1) + x2 * 0"]);
    let mut out = [Interval::ZERO];
    p.eval_interval(&[Interval::ENTIRE, iv(1.0, 2.0), Interval::ZERO], &mut out)
        .unwrap();
    assert!(out[0].contains(1.0) && out[0].contains(-1.0));
    // NaN ends are read as the whole line, never as a point.
    let nan = Interval::NAN_ENDS;
    p.eval_interval(&[nan, iv(1.0, 2.0), Interval::ZERO], &mut out)
        .unwrap();
    assert!(out[0].contains(1.0) && out[0].contains(-1.0));
    let p = prog(&["tan(x1)"]);
    assert!(
        p.eval_interval(
            &[Interval::ENTIRE, Interval::ZERO, Interval::ZERO],
            &mut out
        )
        .is_err()
    );
}

// ------------------------------------------------------------- derivatives

fn interval_jacobian(src: &str, b: [Interval; 3]) -> (Interval, Vec<Interval>) {
    let p = prog(&[src]);
    let mut out = [Interval::ZERO];
    let mut jac = vec![Interval::ZERO; 3];
    p.jacobian_interval(&b, &[0, 1, 2], &mut out, &mut jac)
        .unwrap();
    (out[0], jac)
}

fn point_jacobian(src: &str, x: [f64; 3]) -> (f64, Vec<f64>) {
    let p = prog(&[src]);
    let mut out = [0.0];
    let mut jac = vec![0.0; 3];
    p.jacobian(&x, &[0, 1, 2], &mut out, &mut jac);
    (out[0], jac)
}

#[test]
fn abs_derivatives() {
    let b = |lo, hi| [iv(lo, hi), Interval::ZERO, Interval::ZERO];
    assert_eq!(
        interval_jacobian("abs(x1)", b(-1.0, 1.0)).1[0],
        iv(-1.0, 1.0)
    );
    assert_eq!(
        interval_jacobian("abs(x1)", b(0.0, 1.0)).1[0],
        iv(-1.0, 1.0)
    );
    assert_eq!(interval_jacobian("abs(x1)", b(1.0, 2.0)).1[0], iv(1.0, 1.0));
    assert_eq!(
        interval_jacobian("abs(x1)", b(-2.0, -1.0)).1[0],
        iv(-1.0, -1.0)
    );
    assert_eq!(point_jacobian("abs(x1)", [0.0; 3]).1[0], 0.0);
    assert_eq!(point_jacobian("abs(x1)", [-3.0, 0.0, 0.0]).1[0], -1.0);
    assert_eq!(point_jacobian("abs(x1)", [3.0, 0.0, 0.0]).1[0], 1.0);
}

#[test]
fn min_max_derivatives() {
    let b = |a: (f64, f64), c: (f64, f64)| [iv(a.0, a.1), iv(c.0, c.1), Interval::ZERO];
    // Separated operands: the derivative of the selected one.
    let (v, j) = interval_jacobian("min(x1, x2)", b((0.0, 1.0), (2.0, 3.0)));
    assert_eq!(
        (v, &j[..2]),
        (iv(0.0, 1.0), &[iv(1.0, 1.0), iv(0.0, 0.0)][..])
    );
    let (v, j) = interval_jacobian("max(x1, x2)", b((0.0, 1.0), (2.0, 3.0)));
    assert_eq!(
        (v, &j[..2]),
        (iv(2.0, 3.0), &[iv(0.0, 0.0), iv(1.0, 1.0)][..])
    );
    // Overlapping operands: the hull of both.
    let (v, j) = interval_jacobian("min(x1, x2)", b((0.0, 2.5), (2.0, 3.0)));
    assert_eq!(
        (v, &j[..2]),
        (iv(0.0, 2.5), &[iv(0.0, 1.0), iv(0.0, 1.0)][..])
    );
    let (v, j) = interval_jacobian("max(2 * x1, x2)", b((0.0, 1.25), (2.0, 3.0)));
    assert_eq!(
        (v, &j[..2]),
        (iv(2.0, 3.0), &[iv(0.0, 2.0), iv(0.0, 1.0)][..])
    );
    // Touching boxes follow the point tie-break (first operand on ties).
    let (_, j) = interval_jacobian("min(x1, x2)", b((0.0, 2.0), (2.0, 3.0)));
    assert_eq!(&j[..2], &[iv(1.0, 1.0), iv(0.0, 0.0)][..]);
    assert_eq!(
        point_jacobian("min(x1, x2)", [2.0, 2.0, 0.0]).1,
        [1.0, 0.0, 0.0]
    );
    assert_eq!(
        point_jacobian("max(x1, x2)", [2.0, 2.0, 0.0]).1,
        [1.0, 0.0, 0.0]
    );
    assert_eq!(
        point_jacobian("max(x1, x2)", [1.0, 2.0, 0.0]).1,
        [0.0, 1.0, 0.0]
    );
}

#[test]
fn derivative_rules_by_hand() {
    let x = [0.7, 2.0, 0.3];
    let cases: &[(&str, [f64; 3])] = &[
        ("x1 * x2", [2.0, 0.7, 0.0]),
        ("x1 / x2", [0.5, -0.7 / 4.0, 0.0]),
        ("3 / x2", [0.0, -3.0 / 4.0, 0.0]),
        ("2 - x1 + x2 / 4", [-1.0, 0.25, 0.0]),
        ("sin(x1)", [0.7f64.cos(), 0.0, 0.0]),
        ("cos(x1)", [-(0.7f64.sin()), 0.0, 0.0]),
        ("exp(u1)", [0.0, 0.0, 0.3f64.exp()]),
        ("log(x2)", [0.0, 0.5, 0.0]),
        ("sqrt(x2)", [0.0, 0.5 / 2f64.sqrt(), 0.0]),
        ("atan(x1)", [1.0 / (1.0 + 0.49), 0.0, 0.0]),
        ("x2 ^ 3", [0.0, 12.0, 0.0]),
        ("x2 ^ -1", [0.0, -0.25, 0.0]),
        ("x2 ^ 0", [0.0, 0.0, 0.0]),
        (
            "x2 ^ u1",
            [0.0, 0.3 * 2f64.powf(-0.7), 2f64.powf(0.3) * 2f64.ln()],
        ),
    ];
    for &(src, want) in cases {
        let (_, j) = point_jacobian(src, x);
        for k in 0..3 {
            assert!(
                (j[k] - want[k]).abs() <= 1e-15 * (1.0 + want[k].abs()),
                "{src}: {j:?} vs {want:?}"
            );
        }
        let (_, ij) = interval_jacobian(src, point_box(x));
        for k in 0..3 {
            assert!(
                ij[k].contains(j[k]) && ij[k].width() < 1e-12,
                "{src}: {ij:?}"
            );
        }
    }
    let (_, j) = point_jacobian("tan(x1)", x);
    assert!((j[0] - 1.0 / 0.7f64.cos().powi(2)).abs() < 1e-14);
    let (_, j) = point_jacobian("tanh(x1)", x);
    assert!((j[0] - (1.0 - 0.7f64.tanh().powi(2))).abs() < 1e-15);
}

// ------------------------------------------------------------ dynamics

fn vars() -> Vec<String> {
    strings(&VARS)
}

#[test]
fn pendulum() {
    let p = Program::compile(
        &strings(&["x1 + tau*x2", "x2 + g*tau/l*sin(x1 + u1/(m*l^2))"]),
        &vars(),
        &params(&[("tau", 0.01), ("g", 9.8), ("l", 1.0), ("m", 1.0)]),
    )
    .unwrap();
    assert_eq!(p.n_vars(), 3);
    assert_eq!(p.n_outputs(), 2);
    assert_eq!(p.affine(), vec![true, false]);
    let x = [0.3, -0.2, 0.5];
    let (mut out, mut jac) = ([0.0; 2], [0.0; 6]);
    p.jacobian(&x, &[0, 1, 2], &mut out, &mut jac);
    let c = 0.098 * 0.8f64.cos();
    let want_out = [0.298, -0.2 + 0.098 * 0.8f64.sin()];
    let want_jac = [1.0, 0.01, 0.0, c, 1.0, c];
    for (got, want) in out.iter().zip(&want_out).chain(jac.iter().zip(&want_jac)) {
        assert!((got - want).abs() < 1e-15, "{out:?} {jac:?}");
    }
    let mut plain = [0.0; 2];
    p.eval(&x, &mut plain);
    assert_eq!(plain, out);
    // Only some directions, in any order.
    let mut jac2 = [0.0; 4];
    p.jacobian(&x, &[2, 0], &mut out, &mut jac2);
    assert_eq!(jac2, [jac[2], jac[0], jac[5], jac[3]]);

    // Interval mode over a box around x contains the point results.
    let b = x.map(|v| iv(v - 1e-3, v + 1e-3));
    let (mut iout, mut ijac) = ([Interval::ZERO; 2], [Interval::ZERO; 6]);
    p.jacobian_interval(&b, &[0, 1, 2], &mut iout, &mut ijac)
        .unwrap();
    assert!(iout.iter().zip(&out).all(|(i, v)| i.contains(*v)));
    assert!(ijac.iter().zip(&jac).all(|(i, v)| i.contains(*v)));
    assert_eq!(ijac[0], Interval::point(1.0));
    assert!(ijac[3].width() < 1e-3, "{:?}", ijac[3]);
}

#[test]
fn dc_motor_is_affine() {
    let (tau, r, l, k, j, b) = (0.001, 2.0, 0.5, 0.1, 0.02, 0.2);
    let p = Program::compile(
        &strings(&[
            "x1 + tau*(-R/L*x1 - K/L*x2 + u1/L)",
            "x2 + tau*(K/J*x1 - b/J*x2)",
        ]),
        &vars(),
        &params(&[
            ("tau", tau),
            ("R", r),
            ("L", l),
            ("K", k),
            ("J", j),
            ("b", b),
        ]),
    )
    .unwrap();
    assert_eq!(p.affine(), vec![true, true]);
    let want = [
        1.0 - tau * r / l,
        -tau * k / l,
        tau / l,
        tau * k / j,
        1.0 - tau * b / j,
        0.0,
    ];
    let mut first = [0.0; 6];
    for (n, x) in [[0.0, 0.0, 0.0], [1.0, -2.0, 3.0], [-40.0, 7.0, 0.5]]
        .iter()
        .enumerate()
    {
        let (mut out, mut jac) = ([0.0; 2], [0.0; 6]);
        p.jacobian(x, &[0, 1, 2], &mut out, &mut jac);
        for (g, w) in jac.iter().zip(&want) {
            assert!((g - w).abs() < 1e-15, "{jac:?}");
        }
        if n == 0 {
            first = jac;
        }
        assert_eq!(jac, first, "the Jacobian of an affine map is constant");
    }
}

#[test]
fn affine_classification() {
    let cases: &[(&str, bool)] = &[
        ("x1", true),
        ("3", true),
        ("x1 + 2*x2 - u1/4", true),
        ("-(x1 - x2) * (pi - 2)", true),
        ("sin(1) * x1 + exp(tau)", true),
        ("x1 / (2 + k)", true),
        ("(x1 + 1) * 2 * (x2 - 1) * 0", false),
        ("x1 * x2", false),
        ("x1 * x1", false),
        ("2 / x1", false),
        ("abs(x1)", false),
        ("min(x1, 1)", false),
        ("x1 ^ 2", false),
        ("sin(x1)", false),
        ("2 ^ x1", false),
    ];
    for &(src, want) in cases {
        assert_eq!(prog(&[src]).affine(), vec![want], "{src}");
    }
    assert_eq!(
        prog(&["x1", "x1*x2", "3"]).affine(),
        vec![true, false, true]
    );
}

// ---------------------------------------------------------------- batches

#[test]
fn program_traits() {
    fn check<T: Send + Sync + Clone + std::fmt::Debug>() {}
    check::<Program>();
    check::<Scratch<f32>>();
}

fn columns(n: usize, seed: u64) -> Vec<Vec<f64>> {
    // Small deterministic generator, enough to cover signs and magnitudes.
    let mut s = seed;
    (0..3)
        .map(|_| {
            (0..n)
                .map(|_| {
                    s = s
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((s >> 11) as f64 / (1u64 << 53) as f64) * 6.0 - 3.0
                })
                .collect()
        })
        .collect()
}

fn check_batch_matches_points(p: &Program, n: usize, wrt: &[usize], scratch: &mut Scratch<f64>) {
    let xs = columns(n, n as u64 + 7);
    let x_refs: Vec<&[f64]> = xs.iter().map(Vec::as_slice).collect();
    let (no, k) = (p.n_outputs(), wrt.len());
    let mut out = vec![vec![0.0; n]; no];
    let mut jac = vec![vec![0.0; n]; no * k];
    {
        let mut out_refs: Vec<&mut [f64]> = out.iter_mut().map(Vec::as_mut_slice).collect();
        let mut jac_refs: Vec<&mut [f64]> = jac.iter_mut().map(Vec::as_mut_slice).collect();
        p.jacobian_batch(&x_refs, wrt, &mut out_refs, &mut jac_refs, scratch);
    }
    let mut vals = vec![vec![0.0; n]; no];
    {
        let mut refs: Vec<&mut [f64]> = vals.iter_mut().map(Vec::as_mut_slice).collect();
        p.eval_batch(&x_refs, &mut refs, scratch);
    }
    let same = |a: f64, b: f64| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan());
    let (mut po, mut pj, mut pe) = (vec![0.0; no], vec![0.0; no * k], vec![0.0; no]);
    for i in 0..n {
        let x: Vec<f64> = xs.iter().map(|c| c[i]).collect();
        p.jacobian(&x, wrt, &mut po, &mut pj);
        p.eval(&x, &mut pe);
        for o in 0..no {
            assert!(
                same(out[o][i], po[o]) && same(vals[o][i], po[o]) && same(pe[o], po[o]),
                "point {i} output {o}: {} {} {} {}",
                out[o][i],
                vals[o][i],
                po[o],
                pe[o]
            );
            for j in 0..k {
                assert!(
                    same(jac[o * k + j][i], pj[o * k + j]),
                    "point {i} jac {o},{j}"
                );
            }
        }
    }
}

#[test]
fn batches_match_points_across_chunks() {
    let p = prog(&[
        "x1 + tau*x2",
        "x2 + 9.8*tau*sin(x1 + u1/(1.5 + x2^2))",
        "min(x1, x2) * max(u1, abs(x1)) - sqrt(abs(x2)) / (1 + exp(-x1))",
        "tanh(x1 * u1) ^ 3 + atan(x2) - log(1 + x1^2) + (2 + cos(x1)) ^ x2",
        "3",
    ]);
    let mut scratch = Scratch::new();
    for n in [0, 1, 7, 64, 1000, 2500] {
        check_batch_matches_points(&p, n, &[0, 1, 2], &mut scratch);
        check_batch_matches_points(&p, n, &[2], &mut scratch);
    }
    // One scratch serves programs of different sizes.
    check_batch_matches_points(&prog(&["x1"]), 100, &[1, 0], &mut scratch);
}

#[test]
fn programs_without_outputs_or_variables() {
    let p = Program::compile(&[], &vars(), &BTreeMap::new()).unwrap();
    assert_eq!(p.n_outputs(), 0);
    p.eval(&[1.0, 2.0, 3.0], &mut []);
    p.eval_batch::<f64>(&[&[1.0], &[2.0], &[3.0]], &mut [], &mut Scratch::new());
    let p = Program::compile(&strings(&["2 * pi"]), &[], &BTreeMap::new()).unwrap();
    let mut out = [0.0];
    p.eval(&[], &mut out);
    assert_eq!(out[0], 2.0 * PI);
    let mut col = [0.0f32; 5];
    p.eval_batch::<f32>(&[], &mut [&mut col[..]], &mut Scratch::new());
    assert_eq!(col, [(2.0 * PI) as f32; 5]);
}

mod properties;
