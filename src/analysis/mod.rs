//! Metrics over finished runs: switch-boundary agreement and code reuse (used by the meta stage
//! and, later, by the sweep analysis).

pub mod boundaries;
