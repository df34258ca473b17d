//! Networks: the f64 weights format with its exact evaluation and sound
//! enclosures (`mlp`), the backward linear bound of a network's output along
//! a direction (`crown`), and the trainable f32 network with Adam (`network`).
//! Imports `num` only.

pub mod crown;
pub mod mlp;
pub mod network;
pub mod relax;
