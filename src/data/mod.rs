//! Expert datasets D and D* (docs/paper.md, "Expert data"): generation by the environment's expert
//! and MCAP storage.
//!
//! A [`Dataset`] holds whole [`Trajectory`]s in their environment's compact form (on the grid: the
//! episode's cell codes once, then the agent's cell at every step); [`batch`] expands them into
//! model inputs on demand, through the environment's [`Rules`](crate::env::Rules). Ground-truth subgoal labels and switch flags are kept beside the trajectory for
//! evaluation; they are stored on a channel of their own and never enter an observation.

pub mod batch;
mod codec;
pub mod generate;
pub mod mcap_io;

use crate::env::{EnvConfig, LayoutStats, Task, Trajectory};

pub use generate::{DataSummary, Kind, generate, run_stage};
pub use mcap_io::{read_mcap, write_mcap};

/// Version of the on-disk dataset format; bump on any change of the codec.
pub const FORMAT_VERSION: u32 = 1;

/// What generated a dataset: enough to regenerate it exactly.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetMeta {
    pub kind: Kind,
    /// ε of the expert.
    pub epsilon: f64,
    /// The data seed.
    pub seed: u64,
    /// The environment's rules.
    pub env: EnvConfig,
    /// The tasks that trajectories index.
    pub tasks: Vec<Task>,
    /// The whole generating configuration, as TOML.
    pub config_toml: String,
    /// Layouts rejected while generating.
    pub layouts: LayoutStats,
}

/// A set of expert trajectories with the settings that produced them.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    pub trajectories: Vec<Trajectory>,
}

impl Dataset {
    /// Total number of actions over all trajectories.
    pub fn steps(&self) -> usize {
        self.trajectories.iter().map(Trajectory::len).sum()
    }
}
