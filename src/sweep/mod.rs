//! The sweep framework: from a sweep file to stored, indexed results.
//!
//! Data flow (DESIGN.md): `sweeps/NAME.toml` is parsed into a [`SweepSpec`] ([`spec`]), expanded
//! into runs and planned into a DAG of stage jobs deduplicated by content hash ([`plan`]),
//! scheduled on a local thread pool ([`local`]) or as Slurm arrays ([`slurm`]), executed one job
//! at a time through the [`Stage`] trait ([`exec`], [`stage`]) and kept in `results/NAME/`
//! ([`store`]), whose run index is what the analysis reads.

pub mod cli;
pub mod exec;
pub mod local;
pub mod pipeline;
pub mod plan;
pub mod selftest;
pub mod slurm;
pub mod spec;
pub mod stage;
pub mod store;

pub use cli::{PlanArgs, RunArgs, StatusArgs, SubmitArgs, WorkerArgs};
pub use plan::{Job, Plan, Run};
pub use spec::{SpecError, SweepSpec};
pub use stage::{JobContext, Metrics, Registry, Stage};
pub use store::{JobState, Store};
