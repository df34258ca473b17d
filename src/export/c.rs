//! The controller as one self-contained C99 file that computes exactly what
//! `/control` answers, to the last bit.
//!
//! Bit equality needs the same operations in the same order with the same
//! roundings, so the file mirrors [`Mlp::eval`] (the served evaluation)
//! operation for operation: per unit `s = −0.0`, `s += w_j·a_j` for `j` in
//! order, `s += b`, ReLU as `s > 0 ? s : 0`, then the clamp as two
//! comparisons. Weights are hexadecimal floating literals, which C99 defines
//! to be exact (a decimal literal is only "nearest or adjacent"). What C
//! could still change is guarded in the file: contraction of `a*b + c` into a
//! fused multiply-add (off by pragma; `-ffp-contract=off` is documented for
//! compilers that ignore the pragma), `-ffast-math` (an `#error`) and excess
//! precision (an `#error` unless `FLT_EVAL_METHOD` leaves `double` as
//! `double`: 0, or 16, 32 or 64 as GCC reports with AVX512-FP16).

use std::fmt::Write;

use crate::engine::Mlp;
use crate::export::Origin;

/// `v` as a C99 hexadecimal floating constant, exact for every finite `v`.
pub fn hex_literal(v: f64) -> String {
    assert!(v.is_finite(), "only finite values have C literals");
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

/// The C source of `mlp`, whose function is named by [`Origin::symbol`].
pub fn source(mlp: &Mlp, origin: &Origin) -> String {
    let name = origin.symbol();
    let upper = name.to_uppercase();
    let (n, m) = (mlp.input_dim(), mlp.output_dim());
    let layers = mlp.layers().len();
    let width = mlp.layers().iter().map(|l| l.rows).max().unwrap_or(m);
    let mut formula = "x".to_string();
    for l in 1..=layers {
        formula = if l < layers {
            format!("relu(W{l} {formula} + b{l})")
        } else {
            format!("W{l} {formula} + b{l}")
        };
    }
    let shape: Vec<String> = std::iter::once(n.to_string())
        .chain(mlp.layers().iter().map(|l| l.rows.to_string()))
        .collect();

    let mut out = String::new();
    let w = &mut out;
    // Writing to a String cannot fail.
    let _ = write!(
        w,
        r#"/*
 * {name}: a neural controller exported by cbc-transfer {tool}.
 *
 *   controller sha256  {controller}
 *   job sha256         {job}
 *   verdict            {verdict} (certificate written by cbc-transfer {version})
 *   network            {shape} (ReLU)
 *
 *   void {name}(const double x[{n}], double u[{m}]);
 *
 * Sets u = clamp(f(x), lower, upper) for the state x, where
 *
 *   f(x) = {formula}
 *
 * the function the certificate with the sha256s above is about, computed
 * exactly as the service's /control computes it, to the last bit. The
 * certificate holds only for states in the job's state set X; /control
 * refuses any other state, and so should the caller. x and u may overlap.
 * No allocation, no library calls, no global state: reentrant.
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

#define {upper}_INPUT_DIM {n}
#define {upper}_OUTPUT_DIM {m}

void {name}(const double x[{n}], double u[{m}]);
"#,
        tool = env!("CARGO_PKG_VERSION"),
        controller = origin.controller_sha256,
        job = origin.job_sha256,
        verdict = origin.verdict,
        version = origin.version,
        shape = shape.join(" -> "),
    );

    for (l, layer) in mlp.layers().iter().enumerate() {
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

void {name}(const double x[{n}], double u[{m}])
{{
    /* The last layer also writes here, so x is read before u is written. */
    double a[{width}], z[{width}];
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
        // An infinite bound never takes effect, and has no C99 literal.
        if mlp.lower()[j].is_finite() {
            let lower = hex_literal(mlp.lower()[j]);
            let _ = writeln!(w, "    if (u[{j}] < {lower}) u[{j}] = {lower};");
        }
        if mlp.upper()[j].is_finite() {
            let upper = hex_literal(mlp.upper()[j]);
            let _ = writeln!(w, "    if (u[{j}] > {upper}) u[{j}] = {upper};");
        }
    }
    out.push_str("}\n");
    out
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
    }
}
