//! `lmoe_tools`: what the `lmoe` binary, the benchmarks and the tests share around
//! processes: child processes that cannot outlive their owner and the `lmoe` binary of
//! this build ([`child`]), the counting global allocator ([`heap`]), latency percentiles ([`pct`]), SVG charts ([`svg`]) and the
//! robot's JSON report ([`robot`]), and the Meta-World harness's location and dataset
//! writer ([`metaworld`]), and the host's name in speed figures ([`host`]). No model and
//! no transport.

pub mod child;
pub mod flags;
pub mod heap;
pub mod host;
pub mod metaworld;
pub mod pct;
pub mod robot;
pub mod svg;
