//! Code shared by the benchmarks and `examples/peak.rs`.
pub mod shapes;
