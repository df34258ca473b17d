//! Operator-precedence parser that emits DAG nodes as it goes.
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
//! The parser does not recurse: pending operators, brackets and calls live
//! on an explicit stack, so stack use is constant whatever the input and the
//! optimization level. Nesting (brackets, calls, exponents and unary signs,
//! each one level) is still bounded by [`MAX_DEPTH`] as a policy, and that
//! also bounds the explicit stack; long chains of `+` or `*` cost no depth.

use std::collections::{BTreeMap, HashMap};
use std::f64::consts::PI;

use super::graph::{BinOp, Constant, Graph, NodeId};
use super::lexer::{Lexer, Tok, Token};
use super::ops::Func;
use super::{ExprError, MAX_DEPTH, MAX_NODES, MAX_SOURCE_CHARS};
use crate::engine::num::interval::Interval;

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
        if let Some((last, rest)) = kinds.split_last()
            && !rest.is_empty()
        {
            let both = if rest.len() == 1 { "both " } else { "" };
            return Err(format!(
                "'{name}' is ambiguous: it is {both}{} and {last}",
                rest.join(", ")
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
    Parser {
        lex: Lexer::new(src, expression),
        names,
        graph,
        budget,
        depth: 0,
        frames: Vec::new(),
        operands: Vec::new(),
    }
    .run()
}

/// Something waiting on the parser stack for operands still to come.
#[derive(Clone, Copy, Debug)]
enum Frame {
    Op(Pending),
    Paren,
    /// A function call with `argc` arguments complete (on the operand
    /// stack).
    Call {
        callee: Callee,
        name: Token,
        argc: usize,
    },
}

/// An operator waiting for its right operand.
#[derive(Clone, Copy, Debug)]
enum Pending {
    /// Its left operand is on the operand stack.
    Bin {
        op: BinOp,
        at: usize,
    },
    /// `^`; the base is on the operand stack.
    Pow {
        at: usize,
    },
    Sign {
        negative: bool,
    },
}

impl Pending {
    fn precedence(self) -> u8 {
        match self {
            Pending::Bin {
                op: BinOp::Add | BinOp::Sub,
                ..
            } => 1,
            Pending::Bin { .. } => 2,
            Pending::Sign { .. } => 3,
            Pending::Pow { .. } => 4,
        }
    }
}

fn arity(callee: Callee) -> usize {
    match callee {
        Callee::Unary(_) => 1,
        Callee::Min | Callee::Max => 2,
    }
}

struct Parser<'s, 'n> {
    lex: Lexer<'s>,
    names: &'n Names<'n>,
    graph: &'n mut Graph,
    budget: &'n mut usize,
    /// Open brackets, calls, exponents and signs.
    depth: usize,
    frames: Vec<Frame>,
    operands: Vec<NodeId>,
}

impl Parser<'_, '_> {
    fn unexpected(&self, t: &Token, expected: &str) -> ExprError {
        self.lex.error(
            t.start,
            format!("expected {expected}, found {}", self.lex.describe(t)),
        )
    }

    fn arity_error(&self, at: usize, name: &Token, callee: Callee, found: &str) -> ExprError {
        let n = arity(callee);
        let s = if n == 1 { "" } else { "s" };
        let name = self.lex.text(name);
        self.lex.error(
            at,
            format!("function '{name}' takes {n} argument{s}, found {found}"),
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

    /// The state machine pushes an operand before every frame that consumes
    /// one, so this cannot fail; if it ever did, the expression is rejected
    /// rather than compiled wrong.
    fn pop(&mut self) -> Result<NodeId, ExprError> {
        self.operands.pop().ok_or_else(|| {
            self.lex.error(
                0,
                "internal error: parser operand stack is empty".to_string(),
            )
        })
    }

    /// Applies pending operators that bind at least as tightly as `min`
    /// (all of them, up to the innermost bracket or call, for `min == 0`).
    fn reduce(&mut self, min: u8) -> Result<(), ExprError> {
        while let Some(&Frame::Op(top)) = self.frames.last() {
            if top.precedence() < min {
                break;
            }
            self.frames.pop();
            let node = match top {
                Pending::Bin { op, at } => {
                    let rhs = self.pop()?;
                    let lhs = self.pop()?;
                    self.count(at)?;
                    self.graph.binary(op, lhs, rhs)
                }
                Pending::Pow { at } => {
                    let exponent = self.pop()?;
                    let base = self.pop()?;
                    self.count(at)?;
                    self.depth -= 1;
                    self.graph.pow(base, exponent)
                }
                Pending::Sign { negative } => {
                    let operand = self.pop()?;
                    self.depth -= 1;
                    // Negation is exact, so `--x` is `x` (the graph
                    // simplifies it).
                    if negative {
                        self.graph.neg(operand)
                    } else {
                        operand
                    }
                }
            };
            self.operands.push(node);
        }
        Ok(())
    }

    /// What may follow a complete operand, for error messages.
    fn after_operand(&self) -> &'static str {
        for f in self.frames.iter().rev() {
            match *f {
                Frame::Paren => return "')' or an operator",
                Frame::Call { callee, argc, .. } => {
                    return if argc + 1 == arity(callee) {
                        "')' or an operator"
                    } else {
                        "',' or an operator"
                    };
                }
                Frame::Op(_) => {}
            }
        }
        "an operator or end of input"
    }

    fn run(mut self) -> Result<NodeId, ExprError> {
        loop {
            self.operand()?;
            // After an operand: an operator, a closing `)` or `,`, or the end.
            loop {
                let t = self.lex.next()?;
                let op = match t.kind {
                    Tok::Plus => Some(BinOp::Add),
                    Tok::Minus => Some(BinOp::Sub),
                    Tok::Star => Some(BinOp::Mul),
                    Tok::Slash => Some(BinOp::Div),
                    _ => None,
                };
                if let Some(op) = op {
                    let pending = Pending::Bin { op, at: t.start };
                    // Left-associative: apply what binds at least as tightly.
                    self.reduce(pending.precedence())?;
                    self.frames.push(Frame::Op(pending));
                    break;
                }
                match t.kind {
                    Tok::Caret => {
                        // Right-associative and tightest: nothing to apply.
                        self.enter(t.start)?;
                        self.frames.push(Frame::Op(Pending::Pow { at: t.start }));
                        break;
                    }
                    Tok::RParen | Tok::Comma => {
                        self.reduce(0)?;
                        if self.close(&t)? {
                            break; // a `,`: the next argument follows
                        }
                    }
                    Tok::End => {
                        self.reduce(0)?;
                        if !self.frames.is_empty() {
                            return Err(self.unexpected(&t, self.after_operand()));
                        }
                        return self.pop();
                    }
                    _ => return Err(self.unexpected(&t, self.after_operand())),
                }
            }
        }
    }

    /// Handles `)` or `,` once the operators inside the innermost bracket
    /// or call are applied. Returns whether an operand must follow (after a
    /// `,`); after a `)` the group is itself a complete operand.
    fn close(&mut self, t: &Token) -> Result<bool, ExprError> {
        let comma = t.kind == Tok::Comma;
        match self.frames.last().copied() {
            Some(Frame::Paren) if !comma => {
                self.frames.pop();
                self.depth -= 1;
                Ok(false)
            }
            Some(Frame::Call { callee, name, argc }) => {
                let n = arity(callee);
                let argc = argc + 1;
                if comma && argc == n {
                    return Err(self.arity_error(t.start, &name, callee, "more"));
                }
                if !comma && argc < n {
                    return Err(self.arity_error(t.start, &name, callee, &argc.to_string()));
                }
                self.frames.pop();
                if comma {
                    self.frames.push(Frame::Call { callee, name, argc });
                    return Ok(true);
                }
                self.depth -= 1;
                let node = match callee {
                    Callee::Unary(f) => {
                        let a = self.pop()?;
                        self.graph.unary(f, a)
                    }
                    Callee::Min | Callee::Max => {
                        let b = self.pop()?;
                        let a = self.pop()?;
                        let op = if matches!(callee, Callee::Min) {
                            BinOp::Min
                        } else {
                            BinOp::Max
                        };
                        self.graph.binary(op, a, b)
                    }
                };
                self.operands.push(node);
                Ok(false)
            }
            _ => Err(self.unexpected(t, self.after_operand())),
        }
    }

    /// Reads signs and opening brackets up to and including one operand
    /// (a number, a name, or a function name with its `(`), pushing frames
    /// for what stays open.
    fn operand(&mut self) -> Result<(), ExprError> {
        loop {
            let t = self.lex.next()?;
            match t.kind {
                Tok::Minus | Tok::Plus => {
                    self.enter(t.start)?;
                    self.count(t.start)?;
                    self.frames.push(Frame::Op(Pending::Sign {
                        negative: t.kind == Tok::Minus,
                    }));
                }
                Tok::LParen => {
                    self.enter(t.start)?;
                    self.frames.push(Frame::Paren);
                }
                Tok::Num { value, exact } => {
                    self.count(t.start)?;
                    let c = if exact {
                        Constant::exact(value)
                    } else {
                        Constant::rounded(value)
                    };
                    let node = self.graph.constant(c);
                    self.operands.push(node);
                    return Ok(());
                }
                // `None` is a call: its first argument follows.
                Tok::Ident => {
                    if let Some(node) = self.name(t)? {
                        self.operands.push(node);
                        return Ok(());
                    }
                }
                _ => return Err(self.unexpected(&t, "a number, a name or '('")),
            }
        }
    }

    /// The node a name stands for, or `None` after opening a call frame
    /// for a function name.
    fn name(&mut self, t: Token) -> Result<Option<NodeId>, ExprError> {
        let name = self.lex.text(&t);
        let call = self.lex.peek()?.kind == Tok::LParen;
        let meaning = self
            .names
            .resolve(name, call)
            .map_err(|m| self.lex.error(t.start, m))?;
        self.count(t.start)?;
        let node = match meaning {
            Meaning::Var(i) => {
                let v = u32::try_from(i).map_err(|_| {
                    self.lex
                        .error(t.start, format!("variable index {i} is too large"))
                })?;
                self.graph.var(v)
            }
            // A parameter is the exact `f64` the caller passed.
            Meaning::Param(v) => self.graph.constant(Constant::exact(v)),
            // The f64 `PI` is just below the real pi, and its successor above.
            Meaning::Pi => self.graph.constant(Constant {
                value: PI,
                enclosure: Interval::new(PI, PI.next_up()),
            }),
            Meaning::Function(callee) => {
                let open = self.lex.next()?;
                if open.kind != Tok::LParen {
                    return Err(self.unexpected(&open, &format!("'(' after function '{name}'")));
                }
                self.enter(t.start)?;
                let first = self.lex.peek()?;
                if first.kind == Tok::RParen {
                    return Err(self.arity_error(first.start, &t, callee, "0"));
                }
                self.frames.push(Frame::Call {
                    callee,
                    name: t,
                    argc: 0,
                });
                return Ok(None);
            }
        };
        Ok(Some(node))
    }
}
