//! Numbers the rest of the engine stands on: intervals with outward rounding,
//! boxes and sets, the ε grid, bounds-checked matrix products, and the exact
//! results for a quadratic barrier. Imports nothing else of the engine.

pub mod bound;
pub mod gemm;
pub mod grid;
pub mod interval;
pub mod quadratic;
pub mod sets;
pub mod sublevel_box;
