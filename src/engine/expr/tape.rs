//! Lowering of the DAG to a register tape.
//!
//! A tape is a flat list of simple instructions over numbered registers;
//! the evaluators run each instruction over a whole column of points, so the
//! interpretive overhead (one `match` per instruction) is paid once per
//! column instead of once per point and operation.
//!
//! Registers are reused once their value is dead, which keeps the working
//! set (registers x points x derivative columns) small enough to stay in
//! cache. A destination register is never one of the instruction's own
//! operands; the evaluators rely on that to borrow the destination mutably
//! next to its operands without copying.

use super::graph::{BinOp, Constant, Graph, Node, NodeId};
use super::ops::Func;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Op {
    /// Load variable `v`.
    Var(u32),
    /// Load constant `c` (index into the constant table).
    Const(u32),
    Neg,
    Add,
    Sub,
    Mul,
    Div,
    Min,
    Max,
    /// `a^b = exp(b ln a)`.
    Pow,
    // Constant operands are part of the instruction: they need no register,
    // and their zero derivative costs nothing in forward mode.
    /// `a + c`. Subtraction of a constant is addition of its negation, which
    /// is the same IEEE operation (and the same interval operation).
    AddC(u32),
    /// `c * a`.
    MulC(u32),
    /// `a / c`.
    DivC(u32),
    /// `c - a`.
    CSub(u32),
    /// `c / a`.
    CDiv(u32),
    Unary(Func),
    Powi(i32),
}

impl Op {
    fn arity(self) -> usize {
        match self {
            Op::Var(_) | Op::Const(_) => 0,
            Op::Add | Op::Sub | Op::Mul | Op::Div | Op::Min | Op::Max | Op::Pow => 2,
            _ => 1,
        }
    }
}

/// `dst = op(a, b)`; unused operand fields are 0.
#[derive(Clone, Copy, Debug)]
pub(super) struct Inst {
    pub op: Op,
    pub dst: u32,
    pub a: u32,
    pub b: u32,
}

impl Inst {
    fn operands(&self) -> impl Iterator<Item = u32> {
        [self.a, self.b].into_iter().take(self.op.arity())
    }
}

pub(super) struct Tape {
    pub tape: Vec<Inst>,
    /// For each instruction, the first expression that uses it (reported in
    /// a `DomainError`).
    pub owner: Vec<u32>,
    pub consts: Vec<Constant>,
    pub outputs: Vec<u32>,
    pub n_regs: usize,
}

pub(super) fn lower(graph: &Graph, outputs: &[NodeId]) -> Tape {
    let n = graph.nodes.len();
    let mut consts = graph.consts.clone();
    let mut insts: Vec<Inst> = Vec::with_capacity(n);
    for (i, node) in graph.nodes.iter().enumerate() {
        let c = |id: NodeId| match graph.nodes[id as usize] {
            Node::Const(c) => Some(c),
            _ => None,
        };
        let inst = |op, a, b| Inst {
            op,
            dst: i as u32,
            a,
            b,
        };
        insts.push(match *node {
            Node::Var(v) => inst(Op::Var(v), 0, 0),
            Node::Const(k) => inst(Op::Const(k), 0, 0),
            Node::Neg(a) => inst(Op::Neg, a, 0),
            Node::Unary(f, a) => inst(Op::Unary(f), a, 0),
            Node::Powi(a, n) => inst(Op::Powi(n), a, 0),
            Node::Bin(op, a, b) => match (op, c(a), c(b)) {
                (BinOp::Add, _, Some(k)) => inst(Op::AddC(k), a, 0),
                (BinOp::Add, Some(k), _) => inst(Op::AddC(k), b, 0),
                (BinOp::Sub, _, Some(k)) => {
                    let x = consts[k as usize];
                    consts.push(Constant {
                        value: -x.value,
                        enclosure: -x.enclosure,
                    });
                    inst(Op::AddC(consts.len() as u32 - 1), a, 0)
                }
                (BinOp::Sub, Some(k), _) => inst(Op::CSub(k), b, 0),
                (BinOp::Mul, _, Some(k)) => inst(Op::MulC(k), a, 0),
                (BinOp::Mul, Some(k), _) => inst(Op::MulC(k), b, 0),
                (BinOp::Div, _, Some(k)) => inst(Op::DivC(k), a, 0),
                (BinOp::Div, Some(k), _) => inst(Op::CDiv(k), b, 0),
                (BinOp::Add, ..) => inst(Op::Add, a, b),
                (BinOp::Sub, ..) => inst(Op::Sub, a, b),
                (BinOp::Mul, ..) => inst(Op::Mul, a, b),
                (BinOp::Div, ..) => inst(Op::Div, a, b),
                (BinOp::Min, ..) => inst(Op::Min, a, b),
                (BinOp::Max, ..) => inst(Op::Max, a, b),
                (BinOp::Pow, ..) => inst(Op::Pow, a, b),
            },
        });
    }

    // Which nodes are needed, and by which expression first. Operands have
    // smaller ids than their users, so one backward pass settles both.
    let mut owner = vec![u32::MAX; n];
    for (o, &root) in outputs.iter().enumerate() {
        let r = &mut owner[root as usize];
        *r = (*r).min(o as u32);
    }
    for i in (0..n).rev() {
        let user = owner[i];
        if user == u32::MAX {
            continue;
        }
        for src in insts[i].operands() {
            let s = &mut owner[src as usize];
            *s = (*s).min(user);
        }
    }

    let mut last_use = vec![0usize; n];
    for i in (0..n).filter(|&i| owner[i] != u32::MAX) {
        for src in insts[i].operands() {
            last_use[src as usize] = i;
        }
    }
    for &root in outputs {
        last_use[root as usize] = usize::MAX;
    }

    let mut reg = vec![0u32; n];
    let mut free: Vec<u32> = Vec::new();
    let mut n_regs = 0u32;
    let mut tape = Vec::new();
    let mut owners = Vec::new();
    for i in (0..n).filter(|&i| owner[i] != u32::MAX) {
        let mut inst = insts[i];
        // Allocate before releasing the operands, so dst differs from them.
        let dst = free.pop().unwrap_or_else(|| {
            n_regs += 1;
            n_regs - 1
        });
        let arity = inst.op.arity();
        for (k, src) in inst.operands().enumerate() {
            if k == 1 && inst.a == src {
                continue; // x*x frees its register once
            }
            if last_use[src as usize] == i {
                free.push(reg[src as usize]);
            }
        }
        inst.dst = dst;
        if arity >= 1 {
            inst.a = reg[inst.a as usize];
        }
        if arity == 2 {
            inst.b = reg[inst.b as usize];
        }
        reg[i] = dst;
        tape.push(inst);
        owners.push(owner[i]);
    }
    Tape {
        tape,
        owner: owners,
        consts,
        outputs: outputs.iter().map(|&r| reg[r as usize]).collect(),
        n_regs: n_regs as usize,
    }
}
