//! Expert datasets D and D* (docs/paper.md, "Expert data"): generation by the environment's expert
//! and MCAP storage.
//!
//! A [`Dataset`] holds whole [`Trajectory`]s in their environment's compact form (on the grid: the
//! episode's cell codes once, then the agent's cell at every step); [`batch`] expands them into
//! model inputs on demand, through the environment's [`Rules`](crate::env::Rules). Ground-truth
//! subgoal labels and switch flags are kept beside the trajectory for evaluation; they are stored
//! on a channel of their own and never enter an observation.

pub mod batch;
mod codec;
pub mod mcap_io;
mod summary;

use crate::env::{EnvConfig, LayoutStats, Task, Trajectory};
use serde::Serialize;

pub use mcap_io::{read_mcap, write_mcap};
pub use summary::DatasetSummary;

/// Version of the on-disk dataset format; bump on any change of the codec.
pub const FORMAT_VERSION: u32 = 1;

/// Which of the two datasets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Kind {
    /// The pretraining data: ε-noisy expert (`data.epsilon`), `data.episodes_per_task` per task.
    D,
    /// The metacontroller data: clean expert (ε = 0), `data.star_episodes_per_task` per task.
    DStar,
}

impl Kind {
    /// The dataset's file name in a data job's folder.
    pub fn file_name(self) -> &'static str {
        match self {
            Kind::D => "D.mcap",
            Kind::DStar => "Dstar.mcap",
        }
    }

    /// The name stored in the file's metadata.
    pub fn label(self) -> &'static str {
        match self {
            Kind::D => "D",
            Kind::DStar => "D*",
        }
    }

    /// Parses [`Kind::label`].
    pub fn from_label(s: &str) -> Option<Kind> {
        match s {
            "D" => Some(Kind::D),
            "D*" => Some(Kind::DStar),
            _ => None,
        }
    }
}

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
    /// The generating configuration's `env` and `data` sections, as TOML.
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
