//! The expression DAG the parser builds directly, with hash-consing and
//! constant folding on construction.
//!
//! Building the DAG while parsing (instead of an AST walked afterwards)
//! means nothing after the parser recurses over expression structure: a
//! sum of 30000 terms is a deep tree, and every later pass here is a loop
//! over node ids, whose operands always precede them.

use std::collections::HashMap;

use super::ops::{self, Func, iv_div, iv_pow, iv_powi, iv_unary};
use crate::engine::num::interval::Interval;

pub(super) type NodeId = u32;

/// A constant: its `f64` value, used by the point evaluators, and an
/// enclosure of the real number it denotes, used in interval mode.
///
/// Folding happens in `f64` at compile time with the same functions the
/// point evaluators run, so point results are unchanged by folding. The
/// enclosure is a single point only when the value is known to be exact (an
/// exactly representable literal or parameter, or an operation whose result
/// was checked exact); otherwise it is widened, so interval results stay
/// sound even though the folded `f64` carries rounding error.
#[derive(Clone, Copy, Debug)]
pub(super) struct Constant {
    pub value: f64,
    pub enclosure: Interval,
}

impl Constant {
    pub fn exact(value: f64) -> Self {
        Constant {
            value,
            enclosure: Interval::point(value),
        }
    }

    /// A correctly rounded approximation of the real value (a literal or one
    /// IEEE operation on exact operands): the real value is within half an
    /// ulp, so one ulp each way encloses it. An overflowed `±inf` becomes
    /// `[MAX, inf]` (resp. `[-inf, -MAX]`) because `next_down(inf) = MAX`.
    pub fn rounded(value: f64) -> Self {
        Constant {
            value,
            enclosure: Interval::new(value.next_down(), value.next_up()),
        }
    }

    pub fn is_exact(&self) -> bool {
        self.enclosure.lo() == self.enclosure.hi() && self.enclosure.lo().is_finite()
    }

    fn key(&self) -> [u64; 3] {
        [
            self.value.to_bits(),
            self.enclosure.lo().to_bits(),
            self.enclosure.hi().to_bits(),
        ]
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(super) enum BinOp {
    Add,
    Sub,
    Mul,
    Div,
    Min,
    Max,
    Pow,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(super) enum Node {
    Var(u32),
    Const(u32),
    Neg(NodeId),
    Bin(BinOp, NodeId, NodeId),
    Unary(Func, NodeId),
    Powi(NodeId, i32),
}

/// Structural facts used by `Program::affine`.
#[derive(Clone, Copy, Debug)]
pub(super) struct Info {
    /// Depends on no variable.
    pub constant: bool,
    pub affine: bool,
}

#[derive(Default)]
pub(super) struct Graph {
    pub nodes: Vec<Node>,
    pub info: Vec<Info>,
    pub consts: Vec<Constant>,
    interned: HashMap<Node, NodeId>,
    const_ids: HashMap<[u64; 3], u32>,
}

impl Graph {
    pub fn var(&mut self, v: u32) -> NodeId {
        self.intern(Node::Var(v))
    }

    pub fn constant(&mut self, c: Constant) -> NodeId {
        let next = self.consts.len() as u32;
        let id = *self.const_ids.entry(c.key()).or_insert(next);
        if id == next {
            self.consts.push(c);
        }
        self.intern(Node::Const(id))
    }

    pub fn constant_of(&self, id: NodeId) -> Option<Constant> {
        match self.nodes[id as usize] {
            Node::Const(c) => Some(self.consts[c as usize]),
            _ => None,
        }
    }

    pub fn neg(&mut self, a: NodeId) -> NodeId {
        if let Some(c) = self.constant_of(a) {
            return self.constant(Constant {
                value: -c.value,
                enclosure: -c.enclosure,
            });
        }
        // Negation is exact, so --x is x bit for bit.
        if let Node::Neg(inner) = self.nodes[a as usize] {
            return inner;
        }
        self.intern(Node::Neg(a))
    }

    pub fn binary(&mut self, op: BinOp, a: NodeId, b: NodeId) -> NodeId {
        if let (Some(x), Some(y)) = (self.constant_of(a), self.constant_of(b))
            && let Some(c) = fold_binary(op, x, y)
        {
            return self.constant(c);
        }
        self.intern(Node::Bin(op, a, b))
    }

    pub fn unary(&mut self, f: Func, a: NodeId) -> NodeId {
        if let Some(x) = self.constant_of(a)
            && let Some(c) = fold_unary(f, x)
        {
            return self.constant(c);
        }
        self.intern(Node::Unary(f, a))
    }

    /// `a^b`: an exact integer exponent selects `powi` (tight for even
    /// powers and defined for negative bases); anything else is the general
    /// power `exp(b ln a)`.
    pub fn pow(&mut self, a: NodeId, b: NodeId) -> NodeId {
        let n = self
            .constant_of(b)
            .filter(Constant::is_exact)
            .and_then(|c| integer(c.value));
        let Some(n) = n else {
            return self.binary(BinOp::Pow, a, b);
        };
        if n == 1 {
            return a; // powi(x, 1) is x, bit for bit
        }
        if let Some(x) = self.constant_of(a)
            && let Some(c) = fold_powi(x, n)
        {
            return self.constant(c);
        }
        self.intern(Node::Powi(a, n))
    }

    fn intern(&mut self, node: Node) -> NodeId {
        if let Some(&id) = self.interned.get(&node) {
            return id;
        }
        let i = |id: NodeId| self.info[id as usize];
        let info = match node {
            Node::Var(_) => Info {
                constant: false,
                affine: true,
            },
            Node::Const(_) => Info {
                constant: true,
                affine: true,
            },
            Node::Neg(a) => i(a),
            Node::Bin(op, a, b) => {
                let (a, b) = (i(a), i(b));
                let constant = a.constant && b.constant;
                let affine = match op {
                    BinOp::Add | BinOp::Sub => a.affine && b.affine,
                    BinOp::Mul => (a.constant && b.affine) || (b.constant && a.affine),
                    BinOp::Div => b.constant && a.affine,
                    BinOp::Min | BinOp::Max | BinOp::Pow => constant,
                };
                Info { constant, affine }
            }
            Node::Unary(_, a) | Node::Powi(a, _) => {
                let constant = i(a).constant;
                Info {
                    constant,
                    affine: constant,
                }
            }
        };
        let id = self.nodes.len() as NodeId;
        self.nodes.push(node);
        self.info.push(info);
        self.interned.insert(node, id);
        id
    }
}

/// The exponent as an `i32`, if it is an integer that `powi` can take
/// (`i32::MIN` is excluded so that `n - 1` in the derivative cannot overflow).
fn integer(v: f64) -> Option<i32> {
    (v.fract() == 0.0 && v.abs() <= f64::from(i32::MAX)).then_some(v as i32)
}

/// Far enough from underflow that the rounding error of a product or
/// quotient is itself representable, so the `fma` residual below is exact.
const TINY: f64 = f64::from_bits((1023 - 898) << 52); // 2^-898

fn sum_is_exact(a: f64, b: f64) -> bool {
    // Knuth's TwoSum: `err` is the exact rounding error of `a + b`.
    let s = a + b;
    if !s.is_finite() {
        return false;
    }
    let bb = s - a;
    let err = (a - (s - bb)) + (b - bb);
    err == 0.0
}

fn product_is_exact(a: f64, b: f64) -> bool {
    let p = a * b;
    a == 0.0 || b == 0.0 || (p.is_finite() && p.abs() >= TINY && a.mul_add(b, -p) == 0.0)
}

fn quotient_is_exact(a: f64, b: f64) -> bool {
    let q = a / b;
    a == 0.0 || (q.is_finite() && a.abs() >= TINY && q.mul_add(b, -a) == 0.0)
}

/// `b^n` if every multiplication of binary powering is exact (then any
/// multiplication order, including `f64::powi`'s, gives the same value).
fn exact_powi(b: f64, n: i32) -> Option<f64> {
    let mut base = b;
    let mut e = n.unsigned_abs();
    let mut acc = 1.0f64;
    while e > 0 {
        if e & 1 == 1 {
            if !product_is_exact(acc, base) {
                return None;
            }
            acc *= base;
        }
        e >>= 1;
        if e > 0 {
            if !product_is_exact(base, base) {
                return None;
            }
            base *= base;
        }
    }
    if n < 0 {
        if acc == 0.0 || !quotient_is_exact(1.0, acc) {
            return None;
        }
        acc = 1.0 / acc;
    }
    Some(acc)
}

/// A correctly rounded operation on two constants: exact if checked so,
/// half an ulp off if both operands were exact, and otherwise the interval
/// operation on the operands' enclosures.
fn rounded_op(a: Constant, b: Constant, value: f64, exact: bool, enclosure: Interval) -> Constant {
    if a.is_exact() && b.is_exact() {
        if exact && value.is_finite() {
            Constant::exact(value)
        } else {
            Constant::rounded(value)
        }
    } else {
        Constant { value, enclosure }
    }
}

/// `None` when interval mode has no enclosure (division by something that
/// may be zero, ...): the node then stays in the tape so that interval
/// evaluation reports the `DomainError` at run time, and point evaluation
/// produces whatever IEEE arithmetic gives, exactly as if it were not
/// constant.
fn fold_binary(op: BinOp, a: Constant, b: Constant) -> Option<Constant> {
    let (x, y) = (a.value, b.value);
    let (ea, eb) = (a.enclosure, b.enclosure);
    Some(match op {
        BinOp::Add => rounded_op(a, b, x + y, sum_is_exact(x, y), ea + eb),
        BinOp::Sub => rounded_op(a, b, x - y, sum_is_exact(x, -y), ea - eb),
        BinOp::Mul => rounded_op(a, b, x * y, product_is_exact(x, y), ea * eb),
        BinOp::Div => {
            let e = iv_div(ea, eb).ok()?;
            rounded_op(a, b, x / y, quotient_is_exact(x, y), e)
        }
        BinOp::Min => Constant {
            value: ops::min(x, y),
            enclosure: ea.min(eb),
        },
        BinOp::Max => Constant {
            value: ops::max(x, y),
            enclosure: ea.max(eb),
        },
        BinOp::Pow => Constant {
            value: ops::pow(x, y),
            enclosure: iv_pow(ea, eb).ok()?,
        },
    })
}

fn fold_unary(f: Func, a: Constant) -> Option<Constant> {
    let value = ops::unary(f, a.value);
    let enclosure = iv_unary(f, a.enclosure).ok()?;
    Some(match f {
        Func::Abs if a.is_exact() => Constant::exact(value),
        Func::Sqrt if a.is_exact() => {
            // sqrt is correctly rounded; exact when value^2 == a.
            if a.value == 0.0 || (a.value >= TINY && value.mul_add(value, -a.value) == 0.0) {
                Constant::exact(value)
            } else {
                Constant::rounded(value)
            }
        }
        _ => Constant { value, enclosure },
    })
}

fn fold_powi(a: Constant, n: i32) -> Option<Constant> {
    let value = a.value.powi(n);
    let enclosure = iv_powi(a.enclosure, n).ok()?;
    let exact = a.is_exact() && exact_powi(a.value, n) == Some(value);
    Some(if exact {
        Constant::exact(value)
    } else {
        Constant { value, enclosure }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exactness_checks() {
        assert!(sum_is_exact(0.5, 0.25));
        assert!(!sum_is_exact(0.1, 0.2));
        assert!(!sum_is_exact(1.0, 1e-30));
        assert!(product_is_exact(3.0, 0.125));
        assert!(!product_is_exact(0.1, 3.0));
        assert!(!product_is_exact(TINY, TINY)); // underflow is never "exact"
        assert!(quotient_is_exact(1.0, 4.0));
        assert!(!quotient_is_exact(1.0, 3.0));
        assert_eq!(exact_powi(2.0, -3), Some(0.125));
        assert_eq!(exact_powi(-3.0, 3), Some(-27.0));
        assert_eq!(exact_powi(10.0, 22), Some(1e22));
        assert_eq!(exact_powi(10.0, 23), None);
        assert_eq!(exact_powi(0.1, 2), None);
        assert_eq!(exact_powi(0.0, -1), None);
        assert_eq!(exact_powi(7.0, 0), Some(1.0));
    }

    #[test]
    fn integer_exponents() {
        assert_eq!(integer(3.0), Some(3));
        assert_eq!(integer(-2.0), Some(-2));
        assert_eq!(integer(2.5), None);
        assert_eq!(integer(f64::from(i32::MIN)), None);
        assert_eq!(integer(1e300), None);
    }
}
