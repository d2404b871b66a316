//! The sweep framework: from a sweep file to stored, indexed results.
//!
//! Data flow (docs/architecture.md): `sweeps/NAME.toml` is parsed into a [`SweepSpec`] ([`spec`]),
//! expanded into runs and planned into a DAG of stage jobs deduplicated by content hash
//! ([`plan`]), scheduled on a local thread pool ([`local`]) or as Slurm arrays ([`slurm`]),
//! executed one job at a time ([`exec`], in a child process of its own locally: [`child`]) and kept in `results/NAME/` ([`store`]), whose run index
//! is what the analysis reads. The stages themselves come from the registry in
//! [`crate::stages`] (a sweep file's `[selftest]` table swaps in the synthetic ones of
//! [`selftest`]).

pub mod child;
pub mod exec;
pub mod local;
pub mod plan;
pub mod selftest;
pub mod slurm;
pub mod spec;
pub mod store;

pub use plan::{Job, Plan, Run};
pub use spec::{SpecError, SweepSpec};
pub use store::{Holder, JobState, Store};

use crate::stages::Registry;

/// The registry a sweep file asks for: its `[selftest]` stages, or the pipeline's.
pub fn registry_for(spec: &SweepSpec) -> Registry {
    match &spec.selftest {
        Some(t) => t.registry(),
        None => Registry::standard(),
    }
}
