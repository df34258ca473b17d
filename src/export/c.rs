//! The controller as C99 for firmware: one self-contained source file that
//! computes exactly what `/control` answers, to the last bit, behind a
//! stable entry point, and a header for the calling code.
//!
//! `int <symbol>(const double x[n], double u[m])` returns 0 and sets `u`
//! for a state in the job's state set `X`; for a state with a NaN or
//! infinite coordinate it returns `<SYMBOL>_NOT_FINITE` and for a finite
//! state outside `X` `<SYMBOL>_OUTSIDE_X`, leaving `u` untouched: the
//! certificate says nothing there, and `/control` refuses such a state
//! too. The name is `cbc_control` unless asked otherwise, so firmware that
//! includes the header and calls it does not change at a redeploy.
//!
//! Bit equality needs the same operations in the same order with the same
//! roundings, so the file mirrors [`Mlp::eval`](crate::engine::Mlp::eval)
//! (the served evaluation) operation for operation: per unit `s = −0.0`,
//! `s += w_j·a_j` for `j` in order, `s += b`, ReLU as `s > 0 ? s : 0`, then
//! the clamp as two comparisons. Weights are hexadecimal floating literals,
//! which C99 defines to be exact (a decimal literal is only "nearest or
//! adjacent"). What C could still change is guarded in the file:
//! contraction of `a*b + c` into a fused multiply-add (off by pragma;
//! `-ffp-contract=off` is documented for compilers that ignore the pragma),
//! `-ffast-math` (an `#error`) and excess precision (an `#error` unless
//! `FLT_EVAL_METHOD` leaves `double` as `double`: 0, or 16, 32 or 64 as GCC
//! reports with AVX512-FP16).

use std::fmt::Write;

use crate::export::Subject;

/// `v` as a C99 hexadecimal floating constant, exact for every finite `v`;
/// an infinity (an absent bound) as `HUGE_VAL`, which C99 makes +∞ where
/// the type has one.
pub fn hex_literal(v: f64) -> String {
    if v.is_infinite() {
        return if v > 0.0 { "HUGE_VAL" } else { "-HUGE_VAL" }.into();
    }
    assert!(v.is_finite(), "NaN has no C literal");
    let bits = v.to_bits();
    let sign = if bits >> 63 == 1 { "-" } else { "" };
    let exponent = ((bits >> 52) & 0x7ff) as i64;
    let mantissa = bits & ((1u64 << 52) - 1);
    let digits = format!("{mantissa:013x}");
    let digits = digits.trim_end_matches('0');
    let fraction = if digits.is_empty() {
        String::new()
    } else {
        format!(".{digits}")
    };
    match (exponent, mantissa) {
        (0, 0) => format!("{sign}0x0p+0"),
        // Subnormal: no implicit leading 1, the minimum exponent.
        (0, _) => format!("{sign}0x0{fraction}p-1022"),
        _ => format!("{sign}0x1{fraction}p{:+}", exponent - 1023),
    }
}

/// Array initialiser lines, four values to a line.
fn literals(w: &mut String, values: &[f64]) {
    for chunk in values.chunks(4) {
        let line: Vec<String> = chunk.iter().map(|&v| hex_literal(v)).collect();
        let _ = writeln!(w, "    {},", line.join(", "));
    }
}

/// `[a, b] × [c, d]` in shortest round-trip decimals, for the comments.
fn box_text(lower: &[f64], upper: &[f64]) -> String {
    let sides: Vec<String> = lower
        .iter()
        .zip(upper)
        .map(|(l, u)| format!("[{l:?}, {u:?}]"))
        .collect();
    sides.join(" x ")
}

/// The comment block both files open with: the warning first if the
/// controller is not certified, then where it comes from and what it is.
fn preamble(subject: &Subject, file: &str) -> String {
    let origin = &subject.origin;
    let mlp = &subject.mlp;
    let shape: Vec<String> = std::iter::once(mlp.input_dim().to_string())
        .chain(mlp.layers().iter().map(|l| l.rows.to_string()))
        .collect();
    let mut out = String::new();
    if let Some(warning) = origin.warning() {
        let _ = writeln!(out, "/* {warning}. */");
    }
    let assumptions = if origin.assumptions.is_empty() {
        "none".to_string()
    } else {
        origin.assumptions.join(", ")
    };
    let _ = write!(
        out,
        r#"/*
 * {file}: a neural controller exported by cbc-transfer {tool}.
 *
 *   controller sha256  {controller}
 *   job sha256         {job}
 *   verdict            {verdict} (certificate written by cbc-transfer {version})
 *   assumptions        {assumptions}
 *   state set X        {x}
 *   input set U-hat    {u}
 *   network            {shape} (ReLU)
 */
"#,
        tool = env!("CARGO_PKG_VERSION"),
        controller = origin.controller_sha256,
        job = origin.job_sha256,
        verdict = origin.verdict,
        version = origin.version,
        x = box_text(&subject.state_set.lower, &subject.state_set.upper),
        u = box_text(mlp.lower(), mlp.upper()),
        shape = shape.join(" -> "),
    );
    out
}

/// The macros and declarations both files share (the header is this, the
/// source repeats it so that it compiles alone).
fn declarations(subject: &Subject) -> String {
    let name = &subject.symbol;
    let upper = name.to_uppercase();
    let (n, m) = (subject.mlp.input_dim(), subject.mlp.output_dim());
    format!(
        r#"#define {upper}_X_DIM {n}
#define {upper}_U_DIM {m}
/* What {name} returns: 0, u set; or one of these, u untouched. */
#define {upper}_OK 0
#define {upper}_OUTSIDE_X 1
#define {upper}_NOT_FINITE 2

/* The state set X the certificate holds on, and the input set U-hat. */
extern const double {name}_x_lower[{upper}_X_DIM];
extern const double {name}_x_upper[{upper}_X_DIM];
extern const double {name}_u_lower[{upper}_U_DIM];
extern const double {name}_u_upper[{upper}_U_DIM];

int {name}(const double x[{upper}_X_DIM], double u[{upper}_U_DIM]);
"#
    )
}

/// The header: include it and call `<symbol>`; it names no weights, so it
/// changes only when the plant's dimensions do.
pub fn header(subject: &Subject) -> String {
    let name = &subject.symbol;
    let guard = format!("{}_H", name.to_uppercase());
    let mut out = preamble(subject, &format!("{name}.h"));
    let _ = write!(
        out,
        r#"
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

{declarations}
#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"#,
        declarations = declarations(subject),
    );
    out
}

/// The source of the entry point, the constants and the network.
pub fn source(subject: &Subject) -> String {
    let name = &subject.symbol;
    let upper = name.to_uppercase();
    let mlp = &subject.mlp;
    let layers = mlp.layers().len();
    let mut formula = "x".to_string();
    for l in 1..=layers {
        formula = if l < layers {
            format!("relu(W{l} {formula} + b{l})")
        } else {
            format!("W{l} {formula} + b{l}")
        };
    }
    let mut out = preamble(subject, &format!("{name}.c"));
    let w = &mut out;
    // Writing to a String cannot fail.
    let _ = write!(
        w,
        r#"/*
 * For a state x in X (every coordinate within its bounds, ends included),
 * {name} sets u = clamp(f(x), u_lower, u_upper) with
 *
 *   f(x) = {formula}
 *
 * the function the certificate with the sha256s above is about, computed
 * exactly as the service's /control computes it, to the last bit, and
 * returns {upper}_OK. For a state with a NaN or infinite coordinate it
 * returns {upper}_NOT_FINITE, for another state outside X {upper}_OUTSIDE_X,
 * and leaves u untouched: the certificate says nothing there. x and u may
 * overlap. No allocation, no library calls, no global state: reentrant.
 *
 * Bit equality with /control needs IEEE 754 binary64 arithmetic rounded to
 * nearest, evaluated as written: no excess precision (FLT_EVAL_METHOD 0,
 * or 16/32/64, e.g. SSE2 on x86, any 64-bit ARM; not the x87 FPU) and no
 * fused multiply-add contraction.
 * The pragmas below turn contraction off on GCC, Clang and compilers that
 * honour C99's FP_CONTRACT; also pass -ffp-contract=off where the compiler
 * has it. Never -ffast-math.
 *
 *   cc -std=c99 -O2 -ffp-contract=off -c {name}.c
 *
 * Each unit: s = -0.0; s += w[j] * a[j] for j = 0, 1, ... in order; s += b;
 * then ReLU as (s > 0.0 ? s : 0.0) on hidden layers; the output clamp is
 * "if (v < lower) v = lower; if (v > upper) v = upper;". Weights are
 * hexadecimal floating constants, which C99 makes exact.
 */

#include <float.h>
#include <math.h> /* HUGE_VAL only */

#if defined(__FAST_MATH__)
#error "{name}.c must not be compiled with -ffast-math: it reorders the sums"
#endif
/* 16, 32 and 64 (ISO/IEC TS 18661-3) still evaluate double as double. */
#if !defined(FLT_EVAL_METHOD) || (FLT_EVAL_METHOD != 0 && FLT_EVAL_METHOD != 16 \
                                  && FLT_EVAL_METHOD != 32 && FLT_EVAL_METHOD != 64)
#error "{name}.c needs binary64 arithmetic without excess precision (FLT_EVAL_METHOD 0)"
#endif
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#else
#pragma STDC FP_CONTRACT OFF
#endif

{declarations}"#,
        declarations = declarations(subject),
    );
    for (which, values) in [
        ("x_lower", &subject.state_set.lower[..]),
        ("x_upper", &subject.state_set.upper[..]),
        ("u_lower", mlp.lower()),
        ("u_upper", mlp.upper()),
    ] {
        let _ = writeln!(w, "\nconst double {name}_{which}[{}] = {{", values.len());
        literals(w, values);
        let _ = writeln!(w, "}};");
    }
    weights(w, subject);
    entry_point(w, subject);
    out
}

fn weights(w: &mut String, subject: &Subject) {
    let name = &subject.symbol;
    for (l, layer) in subject.mlp.layers().iter().enumerate() {
        let _ = writeln!(
            w,
            "\n/* layer {}: {} x {}, row-major */\nstatic const double {name}_w{}[{}] = {{",
            l + 1,
            layer.rows,
            layer.cols,
            l + 1,
            layer.rows * layer.cols
        );
        for r in 0..layer.rows {
            let _ = writeln!(w, "    /* row {r} */");
            literals(w, layer.row(r));
        }
        let _ = writeln!(
            w,
            "}};\nstatic const double {name}_b{}[{}] = {{",
            l + 1,
            layer.rows
        );
        literals(w, &layer.b);
        let _ = writeln!(w, "}};");
    }
}

fn entry_point(w: &mut String, subject: &Subject) {
    let name = &subject.symbol;
    let upper = name.to_uppercase();
    let mlp = &subject.mlp;
    let (n, m) = (mlp.input_dim(), mlp.output_dim());
    let layers = mlp.layers().len();
    let width = mlp.layers().iter().map(|l| l.rows).max().unwrap_or(m);
    let _ = write!(
        w,
        r#"
static void {name}_layer(int rows, int cols, const double *w,
    const double *b, const double *in, double *out, int relu)
{{
    int i, j;
    for (i = 0; i < rows; i++) {{
        double s = -0.0;
        for (j = 0; j < cols; j++)
            s += w[i * cols + j] * in[j];
        s += b[i];
        if (relu)
            s = s > 0.0 ? s : 0.0;
        out[i] = s;
    }}
}}

int {name}(const double x[{upper}_X_DIM], double u[{upper}_U_DIM])
{{
    /* The last layer also writes here, so x is read before u is written. */
    double a[{width}], z[{width}];
    int i;
    /* x - x is 0 exactly for a finite x, NaN for an infinite or NaN one. */
    for (i = 0; i < {n}; i++)
        if (!(x[i] - x[i] == 0.0))
            return {upper}_NOT_FINITE;
    for (i = 0; i < {n}; i++)
        if (!(x[i] >= {name}_x_lower[i] && x[i] <= {name}_x_upper[i]))
            return {upper}_OUTSIDE_X;
"#
    );
    // Layer l writes a or z in turn and reads what layer l - 1 wrote.
    let buffer = |l: usize| ["a", "z"][l % 2];
    for (l, layer) in mlp.layers().iter().enumerate() {
        let input = if l == 0 { "x" } else { buffer(l - 1) };
        let output = buffer(l);
        let _ = writeln!(
            w,
            "    {name}_layer({}, {}, {name}_w{k}, {name}_b{k}, {input}, {output}, {});",
            layer.rows,
            layer.cols,
            i32::from(l + 1 < layers),
            k = l + 1,
        );
    }
    let last = buffer(layers - 1);
    for j in 0..m {
        let _ = writeln!(w, "    u[{j}] = {last}[{j}];");
        // An infinite bound never takes effect.
        if mlp.lower()[j].is_finite() {
            let _ = writeln!(
                w,
                "    if (u[{j}] < {name}_u_lower[{j}]) u[{j}] = {name}_u_lower[{j}];"
            );
        }
        if mlp.upper()[j].is_finite() {
            let _ = writeln!(
                w,
                "    if (u[{j}] > {name}_u_upper[{j}]) u[{j}] = {name}_u_upper[{j}];"
            );
        }
    }
    let _ = writeln!(w, "    return {upper}_OK;\n}}");
}

#[cfg(test)]
mod tests {
    use super::hex_literal;

    #[test]
    fn hex_literals_are_exact() {
        assert_eq!(hex_literal(1.0), "0x1p+0");
        assert_eq!(hex_literal(-0.0), "-0x0p+0");
        assert_eq!(hex_literal(0.0), "0x0p+0");
        assert_eq!(hex_literal(0.1), "0x1.999999999999ap-4");
        assert_eq!(hex_literal(-1.5), "-0x1.8p+0");
        assert_eq!(hex_literal(f64::MAX), "0x1.fffffffffffffp+1023");
        assert_eq!(hex_literal(f64::MIN_POSITIVE), "0x1p-1022");
        assert_eq!(hex_literal(5e-324), "0x0.0000000000001p-1022");
        assert_eq!(hex_literal(f64::NEG_INFINITY), "-HUGE_VAL");
    }
}
