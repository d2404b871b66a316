//! Expert datasets D and D* (PAPER.md §2): generation by the grid expert and MCAP storage.
//!
//! A [`Dataset`] holds whole trajectories in a compact form — the episode's cell codes once, then
//! the agent's cell at every step — and expands observations to the model's one-hot encoding on
//! demand. Ground-truth subgoal labels and switch flags are kept beside the trajectory for
//! evaluation; they are stored on a channel of their own and never enter an observation.

pub mod batch;
mod codec;
pub mod generate;
pub mod mcap_io;

use crate::config::{EnvConfig, ObsEncoding};
use crate::env::grid_pinpad::{Grid, LayoutStats};
use crate::env::obs;
use crate::env::tasks::Task;

pub use generate::{DataSummary, Kind, generate, run_stage};
pub use mcap_io::{read_mcap, write_mcap};

/// Version of the on-disk dataset format; bump on any change of the codec.
pub const FORMAT_VERSION: u32 = 1;

/// How a recorded episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    Success,
    WrongColour,
    Truncated,
}

/// One expert episode: o_1 … o_{L+1} (compact), a_1 … a_L, and the evaluation-only labels.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Trajectory {
    /// Index into [`DatasetMeta::tasks`].
    pub task: u16,
    /// The episode's G² cell codes (0 empty, 1 + c colour c, 1 + O + w wall w).
    pub cells: Vec<u8>,
    /// The agent's cell before each action and after the last: L + 1 entries.
    pub positions: Vec<u16>,
    /// Actions 0–3 (up, right, down, left): L entries.
    pub actions: Vec<u8>,
    /// Ground-truth label of the subgoal each action pursued: L entries. Evaluation only.
    pub subgoals: Vec<u8>,
    /// `switches[t]`: action t is the first of a new subgoal (always false at t = 0). Evaluation only.
    pub switches: Vec<bool>,
    pub outcome: Outcome,
}

impl Trajectory {
    /// Number of actions L.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the trajectory has no actions.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Observations o_1 … o_{L+1}, one row of `obs_dim` each, in the given encoding.
    pub fn observations(&self, env: &EnvConfig, encoding: ObsEncoding) -> Vec<f32> {
        let grid = Grid::new(env);
        let dim = obs::obs_dim(encoding, &grid);
        let mut out = vec![0.0; dim * self.positions.len()];
        for (&pos, row) in self.positions.iter().zip(out.chunks_mut(dim)) {
            obs::write(encoding, &grid, &self.cells, pos, row);
        }
        out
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
