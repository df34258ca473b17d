//! Recursive-descent parser that emits DAG nodes as it goes.
//!
//! Grammar (`^` is right-associative and binds tighter than unary signs,
//! whose operand is a power: `-x^2 = -(x^2)`, `2^-1 = 0.5`):
//!
//! ```text
//! sum     := product (('+' | '-') product)*
//! product := unary (('*' | '/') unary)*
//! unary   := ('+' | '-')* power
//! power   := primary ('^' unary)?
//! primary := number | name | function '(' sum (',' sum)* ')' | '(' sum ')'
//! ```
//!
//! The parser recurses only through brackets, function arguments and
//! exponents, and every such step, as well as every unary sign, counts
//! towards [`MAX_DEPTH`]; that bound is what keeps the stack small, while
//! long chains of `+` or `*` are loops and cost no depth.

use std::collections::{BTreeMap, HashMap};
use std::f64::consts::PI;

use super::graph::{BinOp, Constant, Graph, NodeId};
use super::lexer::{Lexer, Tok, Token};
use super::ops::Func;
use super::{ExprError, MAX_DEPTH, MAX_NODES, MAX_SOURCE_CHARS};
use crate::engine::interval::Interval;

#[derive(Clone, Copy, Debug)]
enum Callee {
    Unary(Func),
    Min,
    Max,
}

const FUNCTIONS: [(&str, Callee); 11] = [
    ("sin", Callee::Unary(Func::Sin)),
    ("cos", Callee::Unary(Func::Cos)),
    ("tan", Callee::Unary(Func::Tan)),
    ("exp", Callee::Unary(Func::Exp)),
    ("log", Callee::Unary(Func::Log)),
    ("sqrt", Callee::Unary(Func::Sqrt)),
    ("abs", Callee::Unary(Func::Abs)),
    ("tanh", Callee::Unary(Func::Tanh)),
    ("atan", Callee::Unary(Func::Atan)),
    ("min", Callee::Min),
    ("max", Callee::Max),
];

/// Lists in error messages stop after this many names.
const LISTED: usize = 40;

enum Meaning {
    Var(usize),
    Param(f64),
    Pi,
    Function(Callee),
}

/// The identifiers an expression may use. Names are resolved at each use
/// rather than validated up front, so a clash (a variable also listed as a
/// parameter, a variable called `sin`, a variable listed twice) is an error
/// only if an expression actually relies on the ambiguous name, and the
/// error then points at it.
pub(super) struct Names<'a> {
    vars: &'a [String],
    /// First index and number of occurrences of each variable name.
    index: HashMap<&'a str, (usize, usize)>,
    params: &'a BTreeMap<String, f64>,
}

impl<'a> Names<'a> {
    pub fn new(vars: &'a [String], params: &'a BTreeMap<String, f64>) -> Self {
        let mut index: HashMap<&str, (usize, usize)> = HashMap::new();
        for (i, v) in vars.iter().enumerate() {
            index.entry(v).or_insert((i, 0)).1 += 1;
        }
        Names {
            vars,
            index,
            params,
        }
    }

    fn resolve(&self, name: &str, call: bool) -> Result<Meaning, String> {
        let var = self.index.get(name).copied();
        let param = self.params.get(name).copied();
        let func = FUNCTIONS.iter().find(|(n, _)| *n == name).map(|&(_, c)| c);
        let pi = name == "pi";
        let kinds: Vec<&str> = [
            (var.is_some(), "a variable"),
            (param.is_some(), "a parameter"),
            (pi, "the constant pi"),
            (func.is_some(), "a function"),
        ]
        .iter()
        .filter(|(present, _)| *present)
        .map(|&(_, kind)| kind)
        .collect();
        if kinds.len() > 1 {
            return Err(format!(
                "'{name}' is ambiguous: it is both {}",
                kinds.join(" and ")
            ));
        }
        if let Some((i, count)) = var {
            if count > 1 {
                return Err(format!(
                    "'{name}' is ambiguous: it is listed {count} times among the variables"
                ));
            }
            return Ok(Meaning::Var(i));
        }
        if let Some(v) = param {
            if !v.is_finite() {
                return Err(format!("parameter '{name}' is not finite ({v})"));
            }
            return Ok(Meaning::Param(v));
        }
        if pi {
            return Ok(Meaning::Pi);
        }
        if let Some(c) = func {
            return Ok(Meaning::Function(c));
        }
        let functions = list(FUNCTIONS.iter().map(|(n, _)| *n));
        Err(if call {
            format!("unknown function '{name}'; the functions are {functions}")
        } else {
            format!(
                "unknown name '{name}'; known names are: variables {}; parameters {}; constant pi; functions {functions}",
                list(self.vars.iter().map(String::as_str)),
                list(self.params.keys().map(String::as_str)),
            )
        })
    }
}

fn list<'n>(names: impl ExactSizeIterator<Item = &'n str>) -> String {
    let total = names.len();
    if total == 0 {
        return "(none)".to_string();
    }
    let mut s = names.take(LISTED).collect::<Vec<_>>().join(", ");
    if total > LISTED {
        s.push_str(&format!(" and {} more", total - LISTED));
    }
    s
}

/// Parses one source into `graph`, returning its root. `budget` is the
/// number of nodes the whole program may still create; it is shared by all
/// expressions because it bounds the work of one compilation.
pub(super) fn parse(
    src: &str,
    expression: usize,
    names: &Names,
    graph: &mut Graph,
    budget: &mut usize,
) -> Result<NodeId, ExprError> {
    if src.len() > MAX_SOURCE_CHARS && src.chars().count() > MAX_SOURCE_CHARS {
        return Err(ExprError {
            expression,
            position: MAX_SOURCE_CHARS,
            message: format!("expression longer than {MAX_SOURCE_CHARS} characters"),
        });
    }
    let mut p = Parser {
        lex: Lexer::new(src, expression),
        names,
        graph,
        depth: 0,
        budget,
    };
    let root = p.sum()?;
    let end = p.lex.next()?;
    if end.kind != Tok::End {
        return Err(p.unexpected(&end, "an operator or end of input"));
    }
    Ok(root)
}

struct Parser<'s, 'n> {
    lex: Lexer<'s>,
    names: &'n Names<'n>,
    graph: &'n mut Graph,
    depth: usize,
    budget: &'n mut usize,
}

impl Parser<'_, '_> {
    fn unexpected(&self, t: &Token, expected: &str) -> ExprError {
        self.lex.error(
            t.start,
            format!("expected {expected}, found {}", self.lex.describe(t)),
        )
    }

    fn enter(&mut self, at: usize) -> Result<(), ExprError> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(self
                .lex
                .error(at, format!("expression nested deeper than {MAX_DEPTH}")));
        }
        Ok(())
    }

    /// Charges one node against the budget.
    fn count(&mut self, at: usize) -> Result<(), ExprError> {
        if *self.budget == 0 {
            return Err(self
                .lex
                .error(at, format!("program has more than {MAX_NODES} nodes")));
        }
        *self.budget -= 1;
        Ok(())
    }

    fn sum(&mut self) -> Result<NodeId, ExprError> {
        let mut lhs = self.product()?;
        loop {
            let t = self.lex.peek()?;
            let op = match t.kind {
                Tok::Plus => BinOp::Add,
                Tok::Minus => BinOp::Sub,
                _ => return Ok(lhs),
            };
            self.lex.next()?;
            let rhs = self.product()?;
            self.count(t.start)?;
            lhs = self.graph.binary(op, lhs, rhs);
        }
    }

    fn product(&mut self) -> Result<NodeId, ExprError> {
        let mut lhs = self.unary()?;
        loop {
            let t = self.lex.peek()?;
            let op = match t.kind {
                Tok::Star => BinOp::Mul,
                Tok::Slash => BinOp::Div,
                _ => return Ok(lhs),
            };
            self.lex.next()?;
            let rhs = self.unary()?;
            self.count(t.start)?;
            lhs = self.graph.binary(op, lhs, rhs);
        }
    }

    /// Signs are consumed in a loop (a run of them is not recursion), but
    /// each still counts as a level of nesting.
    fn unary(&mut self) -> Result<NodeId, ExprError> {
        let outer = self.depth;
        let mut negative = false;
        loop {
            let t = self.lex.peek()?;
            match t.kind {
                Tok::Minus => negative = !negative,
                Tok::Plus => {}
                _ => break,
            }
            self.lex.next()?;
            self.enter(t.start)?;
            self.count(t.start)?;
        }
        let operand = self.power()?;
        self.depth = outer;
        // An even number of minus signs is the identity: negation is exact.
        Ok(if negative {
            self.graph.neg(operand)
        } else {
            operand
        })
    }

    fn power(&mut self) -> Result<NodeId, ExprError> {
        let base = self.primary()?;
        let t = self.lex.peek()?;
        if t.kind != Tok::Caret {
            return Ok(base);
        }
        self.lex.next()?;
        self.enter(t.start)?;
        let exponent = self.unary()?;
        self.depth -= 1;
        self.count(t.start)?;
        Ok(self.graph.pow(base, exponent))
    }

    fn primary(&mut self) -> Result<NodeId, ExprError> {
        let t = self.lex.next()?;
        match t.kind {
            Tok::Num { value, exact } => {
                self.count(t.start)?;
                Ok(self.graph.constant(if exact {
                    Constant::exact(value)
                } else {
                    Constant::rounded(value)
                }))
            }
            Tok::LParen => {
                self.enter(t.start)?;
                let inner = self.sum()?;
                let close = self.lex.next()?;
                if close.kind != Tok::RParen {
                    return Err(self.unexpected(&close, "')' or an operator"));
                }
                self.depth -= 1;
                Ok(inner)
            }
            Tok::Ident => self.name(t),
            _ => Err(self.unexpected(&t, "a number, a name or '('")),
        }
    }

    fn name(&mut self, t: Token) -> Result<NodeId, ExprError> {
        let name = self.lex.text(&t);
        let call = self.lex.peek()?.kind == Tok::LParen;
        let meaning = self
            .names
            .resolve(name, call)
            .map_err(|m| self.lex.error(t.start, m))?;
        self.count(t.start)?;
        match meaning {
            Meaning::Var(i) => {
                let v = u32::try_from(i).map_err(|_| {
                    self.lex
                        .error(t.start, format!("variable index {i} is too large"))
                })?;
                Ok(self.graph.var(v))
            }
            // A parameter is the exact `f64` the caller passed.
            Meaning::Param(v) => Ok(self.graph.constant(Constant::exact(v))),
            // The f64 `PI` is just below the real pi, and its successor above.
            Meaning::Pi => Ok(self.graph.constant(Constant {
                value: PI,
                enclosure: Interval::new(PI, PI.next_up()),
            })),
            Meaning::Function(callee) => self.call(t, name, callee),
        }
    }

    fn call(&mut self, t: Token, name: &str, callee: Callee) -> Result<NodeId, ExprError> {
        let open = self.lex.next()?;
        if open.kind != Tok::LParen {
            return Err(self.unexpected(&open, &format!("'(' after function '{name}'")));
        }
        self.enter(t.start)?;
        let arity = match callee {
            Callee::Unary(_) => 1,
            Callee::Min | Callee::Max => 2,
        };
        let takes = |found: &str| {
            let s = if arity == 1 { "" } else { "s" };
            format!("function '{name}' takes {arity} argument{s}, found {found}")
        };
        let first = self.lex.peek()?;
        if first.kind == Tok::RParen {
            return Err(self.lex.error(first.start, takes("0")));
        }
        let mut args: [NodeId; 2] = [0; 2];
        for (i, arg) in args.iter_mut().enumerate().take(arity) {
            *arg = self.sum()?;
            let sep = self.lex.next()?;
            let last = i + 1 == arity;
            match sep.kind {
                Tok::Comma if !last => {}
                Tok::RParen if last => {}
                Tok::RParen => return Err(self.lex.error(sep.start, takes(&(i + 1).to_string()))),
                Tok::Comma => return Err(self.lex.error(sep.start, takes("more"))),
                _ => {
                    let expected = if last {
                        "')' or an operator"
                    } else {
                        "',' or an operator"
                    };
                    return Err(self.unexpected(&sep, expected));
                }
            }
        }
        self.depth -= 1;
        Ok(match callee {
            Callee::Unary(f) => self.graph.unary(f, args[0]),
            Callee::Min => self.graph.binary(BinOp::Min, args[0], args[1]),
            Callee::Max => self.graph.binary(BinOp::Max, args[0], args[1]),
        })
    }
}
