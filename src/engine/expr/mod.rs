//! Expression engine: parses the dynamics and constraint expressions of a
//! request, compiles them to a register tape, and evaluates the tape at
//! points, over batches of points, with forward-mode derivatives, and in
//! outward-rounded interval arithmetic.
//!
//! # Language
//!
//! Numbers (`1`, `2.5`, `1e-3`, `.5`), `pi`, variables and parameters
//! (`[A-Za-z_][A-Za-z0-9_]*`), `+ - * / ^`, unary `-` and `+`, brackets, the
//! functions `sin cos tan exp log sqrt abs tanh atan` (one argument, `log`
//! is the natural logarithm) and `min max` (two arguments). `^` is
//! right-associative and binds tighter than a unary sign: `-x^2 = -(x^2)`,
//! and `2^-1` is allowed. A power with an exact integer constant exponent
//! is an integer power (`powi`); any other `x^y` means `exp(y ln x)`.
//!
//! # Limits
//!
//! Each source may have at most [`MAX_SOURCE_CHARS`] characters and nest at
//! most [`MAX_DEPTH`] levels (brackets, function calls, exponents and unary
//! signs each count one level); a program may create at most [`MAX_NODES`]
//! nodes over all its sources. Exceeding any of them is an [`ExprError`],
//! never a stack overflow.
//!
//! # Soundness
//!
//! Interval results enclose the real-valued result for every point of the
//! input box. Constants are folded at compile time in `f64`, with the same
//! functions the point evaluators use, so folding never changes a point
//! result; each folded constant also carries an enclosure of the real number
//! it stands for (a point only when it is provably exact, e.g. `0.5` or
//! `2^-3`, and otherwise at least one ulp wide, e.g. `0.1`, `pi`, `1/3`),
//! and interval mode uses that enclosure. Where interval mode has no finite
//! enclosure (see [`DomainError`]) it reports an error instead of returning
//! an unbounded or wrong interval. Point modes follow IEEE arithmetic and may
//! produce NaN or infinities for inputs outside the domain; `f32` batches use
//! the `f64`-folded constants rounded to `f32`.

mod eval;
mod graph;
mod lexer;
mod ops;
mod parser;
mod rounding;
mod tape;
#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::fmt;

use crate::engine::num::interval::Interval;
pub use eval::Scratch;
use graph::{Constant, Graph};
use ops::Num;
use tape::Inst;

/// Maximum nesting depth of one expression.
pub const MAX_DEPTH: usize = 256;
/// Maximum length of one expression, in characters.
pub const MAX_SOURCE_CHARS: usize = 65536;
/// Maximum number of nodes (operands and operator applications, counted
/// before sharing) of a whole program.
pub const MAX_NODES: usize = 100_000;

/// A compile error.
///
/// `position` is the 0-based character index in `sources[expression]`
/// (every position before the first non-ASCII character is also the byte
/// offset, and the lexer rejects that character, so the two agree); the
/// message names what was expected and what was found.
#[derive(Debug, Clone, thiserror::Error)]
#[error("expression {expression}, column {}: {message}", .position + 1)]
pub struct ExprError {
    pub expression: usize,
    pub position: usize,
    pub message: String,
}

/// Interval evaluation found an operation with no finite enclosure over the
/// box.
///
/// `operation` is one of `"sqrt"` (operand may be negative), `"sqrt
/// derivative"` (operand reaches 0, where sqrt' is unbounded), `"log"`
/// (operand may be <= 0), `"division"` (divisor may be 0), `"tan"` (operand
/// may contain a pole), `"power"` (`x^y` with a non-integer or non-constant
/// exponent and a base that may be <= 0) and `"negative power"` (`x^-n` with
/// a base that may be 0). `operand` is the offending interval (the divisor
/// for divisions, the base for powers). `expression` is the first output
/// that uses the operation.
#[derive(Debug, Clone, thiserror::Error)]
pub struct DomainError {
    pub expression: usize,
    pub operation: String,
    pub operand: Interval,
}

impl fmt::Display for DomainError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let x = format!("[{}, {}]", Num(self.operand.lo()), Num(self.operand.hi()));
        write!(f, "expression {}: ", self.expression)?;
        match self.operation.as_str() {
            "sqrt" => write!(f, "sqrt of {x} may be negative"),
            "sqrt derivative" => {
                write!(
                    f,
                    "sqrt of {x} reaches 0, where its derivative is unbounded"
                )
            }
            "log" => write!(f, "log of {x} may be zero or negative"),
            "division" => write!(f, "division by {x}, which may be zero"),
            "tan" => write!(f, "tan of {x} may cross a pole"),
            "power" => write!(
                f,
                "power with base {x}, which may be zero or negative (x^y needs x > 0 unless y is an integer constant)"
            ),
            "negative power" => write!(f, "negative power of {x}, which may be zero"),
            other => write!(f, "{other} is undefined somewhere on {x}"),
        }
    }
}

/// Several output expressions over one variable list, compiled to one tape
/// (subexpressions shared between outputs are computed once).
#[derive(Debug, Clone)]
pub struct Program {
    n_vars: usize,
    tape: Vec<Inst>,
    /// First expression using each instruction, for `DomainError`.
    owner: Vec<u32>,
    consts: Vec<Constant>,
    /// Register holding each output after the tape has run.
    outputs: Vec<u32>,
    affine: Vec<bool>,
    n_regs: usize,
}

impl Program {
    /// Compiles `sources` over the variables `vars`.
    ///
    /// Parameters are substituted as constants (each is taken to be exactly
    /// the `f64` given; non-finite values are rejected where used) and
    /// constant subexpressions are folded as described in the module
    /// documentation.
    pub fn compile(
        sources: &[String],
        vars: &[String],
        params: &BTreeMap<String, f64>,
    ) -> Result<Program, ExprError> {
        let names = parser::Names::new(vars, params);
        let mut graph = Graph::default();
        let mut budget = MAX_NODES;
        let roots = sources
            .iter()
            .enumerate()
            .map(|(i, src)| parser::parse(src, i, &names, &mut graph, &mut budget))
            .collect::<Result<Vec<_>, _>>()?;
        let affine = roots
            .iter()
            .map(|&r| graph.info[r as usize].affine)
            .collect();
        let t = tape::lower(&graph, &roots);
        Ok(Program {
            n_vars: vars.len(),
            tape: t.tape,
            owner: t.owner,
            consts: t.consts,
            outputs: t.outputs,
            affine,
            n_regs: t.n_regs,
        })
    }

    pub fn n_vars(&self) -> usize {
        self.n_vars
    }

    pub fn n_outputs(&self) -> usize {
        self.outputs.len()
    }

    /// For each output, whether it is affine in the variables, decided
    /// structurally: constants and variables combined with `+`, `-`, unary
    /// minus, products with a constant factor, divisions by a constant, and
    /// functions of constants only. `x*x - x*x` is therefore not affine;
    /// the answer is safe to rely on when it is `true`.
    pub fn affine(&self) -> Vec<bool> {
        self.affine.clone()
    }
}
