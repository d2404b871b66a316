//! Many gridworld-pinpad episodes stepped together, as an [`Environment`].

use super::rules::{ACTIONS, Episode, Grid};
use crate::env::tasks::Task;
use crate::env::{
    ActionSpace, Actions, EnvConfig, Environment, LayoutStats, ObsEncoding, Status, StepInfo,
};
use crate::seed::Stream;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::any::Any;
use std::sync::Arc;

/// The draws of slot `slot`'s episodes: their tasks and layouts.
pub const SLOT: Stream = Stream::new("grid", "slot");

/// Many gridworld-pinpad episodes stepped together. Each slot has its own random stream, so an
/// episode's layouts do not depend on the batch size or on the other slots.
pub struct GridPinpad {
    pub grid: Grid,
    /// The tasks slots are reset to.
    pub tasks: Vec<Task>,
    encoding: ObsEncoding,
    slots: Vec<Episode>,
    rngs: Vec<ChaCha8Rng>,
    infos: Vec<StepInfo>,
    /// Set when episodes accept any of `tasks` (see [`Episode::any_of`]).
    any_of: Option<Arc<[Task]>>,
    /// Layout rejections so far, over every slot.
    pub stats: LayoutStats,
}

impl GridPinpad {
    /// `batch` episodes on the grid of `cfg`, every slot reset to a task drawn from `tasks`.
    pub fn new(cfg: &EnvConfig, tasks: Vec<Task>, batch: usize, seed: u64) -> anyhow::Result<Self> {
        GridPinpad::with_grid(Grid::new(cfg), tasks, batch, seed)
    }

    /// `batch` episodes on `grid`, every slot reset to a task drawn from `tasks`.
    pub fn with_grid(
        grid: Grid,
        tasks: Vec<Task>,
        batch: usize,
        seed: u64,
    ) -> anyhow::Result<Self> {
        crate::env::check_batch(&tasks, batch, grid.colours)?;
        let rngs = crate::env::slot_rngs(SLOT, seed, batch);
        let mut env = GridPinpad {
            grid,
            tasks,
            encoding: ObsEncoding::Paper,
            slots: Vec::with_capacity(batch),
            rngs,
            infos: vec![StepInfo::default(); batch],
            any_of: None,
            stats: LayoutStats::default(),
        };
        for i in 0..batch {
            let episode = env.fresh_episode(i)?;
            env.slots.push(episode);
        }
        Ok(env)
    }

    fn fresh_episode(&mut self, slot: usize) -> anyhow::Result<Episode> {
        let rng = &mut self.rngs[slot];
        let task = self.tasks[rng.random_range(0..self.tasks.len())].clone();
        let layout = self.grid.sample_layout(&task, rng, &mut self.stats)?;
        Ok(match &self.any_of {
            Some(all) => Episode::new(layout, task).any_of(all.clone()),
            None => Episode::new(layout, task),
        })
    }

    /// Chooses the encoding of [`Environment::write_obs`] (the paper's one-hot by default).
    pub fn set_encoding(&mut self, encoding: ObsEncoding) {
        self.encoding = encoding;
    }

    /// Makes episodes task-agnostic: from the next reset on, visiting the colours of *any* of
    /// the env's tasks in order succeeds (how a model that is never told its task is scored).
    pub fn set_task_agnostic(&mut self, on: bool) {
        self.any_of = on.then(|| self.tasks.clone().into());
    }

    /// Starts a new episode in one slot.
    pub fn reset_slot(&mut self, slot: usize) -> anyhow::Result<()> {
        self.slots[slot] = self.fresh_episode(slot)?;
        Ok(())
    }

    /// The episode in a slot.
    pub fn episode(&self, slot: usize) -> &Episode {
        &self.slots[slot]
    }
}

impl Environment for GridPinpad {
    fn batch(&self) -> usize {
        self.slots.len()
    }

    fn obs_dim(&self) -> usize {
        super::obs::obs_dim(self.encoding, &self.grid)
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete(ACTIONS)
    }

    fn reset(&mut self) -> anyhow::Result<()> {
        for i in 0..self.slots.len() {
            self.reset_slot(i)?;
        }
        Ok(())
    }

    fn reset_done(&mut self) -> anyhow::Result<usize> {
        let mut n = 0;
        for i in 0..self.slots.len() {
            if self.slots[i].done() {
                self.reset_slot(i)?;
                n += 1;
            }
        }
        Ok(n)
    }

    fn step(&mut self, actions: &Actions) -> &[StepInfo] {
        let actions = actions.indices();
        assert_eq!(actions.len(), self.slots.len(), "one action per slot");
        for ((episode, info), &a) in self.slots.iter_mut().zip(&mut self.infos).zip(actions) {
            if episode.done() {
                *info = StepInfo {
                    done: true,
                    ..StepInfo::default()
                };
            } else {
                *info = episode.step(&self.grid, a);
            }
        }
        &self.infos
    }

    fn write_obs(&self, slot: usize, out: &mut [f32]) {
        let episode = &self.slots[slot];
        super::obs::write(
            self.encoding,
            &self.grid,
            &episode.layout.cells,
            episode.agent,
            out,
        );
    }

    fn status(&self, slot: usize) -> Status {
        self.slots[slot].status
    }

    fn steps(&self, slot: usize) -> usize {
        self.slots[slot].t
    }

    fn subgoal(&self, slot: usize) -> u8 {
        self.slots[slot].subgoal()
    }

    fn subgoal_progress(&self, slot: usize) -> Vec<(u8, bool)> {
        self.slots[slot].subgoal_progress()
    }

    fn as_any(&self) -> &dyn Any {
        self
    }
}
