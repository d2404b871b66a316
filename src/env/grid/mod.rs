//! Gridworld-pinpad (the paper's App. A.1; docs/environments.md): visit coloured cells of a G×G
//! grid in the task's order. [`Grid`] holds the rules and implements [`Rules`]; [`GridPinpad`]
//! runs a batch of episodes as an [`Environment`](crate::env::Environment); [`expert`] is the
//! shortest-path demonstrator, [`obs`] the observation encodings, [`render`] the text view.

mod batch;
pub mod expert;
pub mod obs;
pub mod render;
mod rules;

pub use batch::GridPinpad;
pub use rules::{
    ACTIONS, ARROWS, CellCode, Episode, Grid, Layout, Rejection, UNREACHABLE, WRONG_COLOUR,
};

use crate::env::tasks::{self, GRID_POST, GRID_PRETRAIN, GRID_SUBGOAL_LEN, Task};
use crate::env::{
    ActionSpace, Environment, Episodes, LayoutStats, ObsEncoding, Policy, Rules, Trajectory,
};
use rand_chacha::ChaCha8Rng;

/// The grid's random streams.
pub const STREAMS: &[crate::seed::Stream] = &[batch::SLOT];

/// Subgoal labels on the grid: the colour pairs 0-1, 2-3, 4-5, 6-7.
pub const SUBGOALS: usize = 4;

impl Rules for Grid {
    fn obs_dim(&self, encoding: ObsEncoding) -> usize {
        obs::obs_dim(encoding, self)
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete(ACTIONS)
    }

    fn subgoals(&self) -> usize {
        SUBGOALS
    }

    fn max_steps(&self) -> usize {
        self.max_steps
    }

    /// The layout is static within an episode, so the agent's next cell is all of o_{t+1} that
    /// can change: a categorical over the G² cells.
    fn next_obs_classes(&self) -> usize {
        self.cells()
    }

    fn failure_kinds(&self) -> &'static [&'static str] {
        &[WRONG_COLOUR]
    }

    fn tasks(&self, spec: &str) -> Result<Vec<Task>, String> {
        tasks::parse_tasks(spec, self.colours, &GRID_PRETRAIN, &GRID_POST)
    }

    fn post_task(&self) -> Task {
        GRID_POST.to_vec()
    }

    fn subgoal_labels(&self, task: &[u8]) -> Vec<u8> {
        tasks::subgoal_labels(task, GRID_SUBGOAL_LEN)
    }

    fn make(&self, episodes: &Episodes) -> anyhow::Result<Box<dyn Environment>> {
        let mut env = GridPinpad::with_grid(
            self.clone(),
            episodes.tasks.clone(),
            episodes.batch,
            episodes.seed,
        )?;
        env.set_encoding(episodes.encoding);
        if episodes.task_agnostic {
            env.set_task_agnostic(true);
            env.reset()?;
        }
        Ok(Box::new(env))
    }

    fn expert(&self, epsilon: f64, seed: u64) -> Box<dyn Policy> {
        Box::new(expert::ExpertPolicy::new(epsilon, seed))
    }

    fn demonstrate(
        &self,
        task: &Task,
        task_index: u16,
        epsilon: f64,
        rng: &mut ChaCha8Rng,
        stats: &mut LayoutStats,
    ) -> anyhow::Result<Trajectory> {
        expert::demonstrate(
            self,
            task,
            task_index,
            expert::GridExpert { epsilon },
            rng,
            stats,
        )
    }

    fn write_obs(&self, t: &Trajectory, step: usize, encoding: ObsEncoding, out: &mut [f32]) {
        obs::write(encoding, self, &t.cells, t.positions[step], out);
    }

    fn next_obs_class(&self, t: &Trajectory, step: usize) -> usize {
        t.positions[step + 1] as usize
    }

    fn check(&self, t: &Trajectory) -> Result<(), String> {
        let codes = 1 + self.colours + self.walls;
        if t.cells.len() != self.cells() || t.cells.iter().any(|&c| c as usize >= codes) {
            return Err("cell codes do not fit the grid".into());
        }
        if t.positions.len() != t.len() + 1
            || t.positions.iter().any(|&p| p as usize >= self.cells())
            || t.actions.iter().any(|&a| a as usize >= ACTIONS)
        {
            return Err("agent cell or action out of range".into());
        }
        Ok(())
    }

    fn episode_text(&self, task: Task, seed: u64, epsilon: f64) -> anyhow::Result<String> {
        render::episode_text(self, task, seed, epsilon)
    }
}
