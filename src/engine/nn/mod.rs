//! Networks: the f64 weights format with its exact evaluation and sound
//! enclosures (`mlp`), and the trainable f32 network with Adam (`network`).
//! Imports `num` only.

pub mod mlp;
pub mod network;
pub mod relax;
