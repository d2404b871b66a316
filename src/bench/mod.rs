//! `tempo bench`: throughput measurements that print numbers (never asserted in tests).

pub mod env;
