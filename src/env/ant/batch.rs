//! Many ant-pinpad episodes stepped together, as an [`Environment`]: the slots' physics run in
//! parallel on the current rayon pool (one rapier world per episode, so the result does not
//! depend on the number of threads).

use super::body::JOINTS;
use super::expert::Pilot;
use super::gait::Gait;
use super::pinpad::{AntEpisode, Arena};
use crate::env::tasks::Task;
use crate::env::{ActionSpace, Actions, Environment, LayoutStats, Policy, Status, StepInfo};
use crate::seed::Stream;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::any::Any;
use std::sync::Arc;

/// The draws of slot `slot`'s episodes: their tasks, layouts and initial states.
pub const SLOT: Stream = Stream::new("ant", "slot");
/// The draws of the expert policy in slot `slot`: tie-breaking and D's control noise.
pub const EXPERT: Stream = Stream::new("ant", "expert");

/// Many ant-pinpad episodes stepped together; each slot has its own random stream.
pub struct AntPinpad {
    pub arena: Arena,
    /// The tasks slots are reset to.
    pub tasks: Vec<Task>,
    slots: Vec<AntEpisode>,
    rngs: Vec<ChaCha8Rng>,
    infos: Vec<StepInfo>,
    /// Set when episodes accept any of `tasks` (task-agnostic scoring).
    any_of: Option<Arc<[Task]>>,
    /// Layout rejections so far, over every slot.
    pub stats: LayoutStats,
}

impl AntPinpad {
    /// `batch` episodes on `arena`, every slot reset to a task drawn from `tasks`.
    pub fn new(arena: Arena, tasks: Vec<Task>, batch: usize, seed: u64) -> anyhow::Result<Self> {
        crate::env::check_batch(&tasks, batch, arena.grid.colours)?;
        let rngs = crate::env::slot_rngs(SLOT, seed, batch);
        let mut env = AntPinpad {
            arena,
            tasks,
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

    fn fresh_episode(&mut self, slot: usize) -> anyhow::Result<AntEpisode> {
        let rng = &mut self.rngs[slot];
        let task = self.tasks[rng.random_range(0..self.tasks.len())].clone();
        let layout = self.arena.grid.sample_layout(&task, rng, &mut self.stats)?;
        let state = self.arena.initial_state(&layout, rng);
        let mut episode = AntEpisode::new(&self.arena, layout, task, &state);
        if let Some(all) = &self.any_of {
            episode.episode = episode.episode.any_of(all.clone());
        }
        Ok(episode)
    }

    /// Makes episodes task-agnostic from the next reset on (see the grid's).
    pub fn set_task_agnostic(&mut self, on: bool) {
        self.any_of = on.then(|| self.tasks.clone().into());
    }

    /// The episode in a slot.
    pub fn episode(&self, slot: usize) -> &AntEpisode {
        &self.slots[slot]
    }
}

impl Environment for AntPinpad {
    fn batch(&self) -> usize {
        self.slots.len()
    }

    fn obs_dim(&self) -> usize {
        super::obs::obs_dim(&self.arena)
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous(JOINTS)
    }

    fn reset(&mut self) -> anyhow::Result<()> {
        for i in 0..self.slots.len() {
            self.slots[i] = self.fresh_episode(i)?;
        }
        Ok(())
    }

    fn reset_done(&mut self) -> anyhow::Result<usize> {
        let mut n = 0;
        for i in 0..self.slots.len() {
            if self.slots[i].done() {
                self.slots[i] = self.fresh_episode(i)?;
                n += 1;
            }
        }
        Ok(n)
    }

    fn step(&mut self, actions: &Actions) -> &[StepInfo] {
        let Actions::Continuous { dim, values } = actions else {
            panic!("the ant takes continuous actions");
        };
        assert_eq!(*dim, JOINTS, "one control per actuator");
        assert_eq!(
            values.len(),
            JOINTS * self.slots.len(),
            "one action per slot"
        );
        let arena = &self.arena;
        self.slots
            .par_iter_mut()
            .zip(self.infos.par_iter_mut())
            .zip(values.par_chunks(JOINTS))
            .for_each(|((episode, info), controls)| {
                *info = if episode.done() {
                    StepInfo {
                        done: true,
                        ..StepInfo::default()
                    }
                } else {
                    episode.step(arena, controls)
                };
            });
        &self.infos
    }

    fn write_obs(&self, slot: usize, out: &mut [f32]) {
        let episode = &self.slots[slot];
        super::obs::write(
            &self.arena,
            &episode.episode.layout.cells,
            &episode.ant.state(),
            out,
        );
    }

    fn status(&self, slot: usize) -> Status {
        self.slots[slot].status()
    }

    fn steps(&self, slot: usize) -> usize {
        self.slots[slot].episode.t
    }

    fn subgoal(&self, slot: usize) -> u8 {
        self.slots[slot].episode.subgoal()
    }

    fn subgoal_progress(&self, slot: usize) -> Vec<(u8, bool)> {
        self.slots[slot].episode.subgoal_progress()
    }

    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// The expert as a [`Policy`] in an [`AntPinpad`]: a [`Pilot`] per slot, started afresh with
/// each new episode.
pub struct ExpertPolicy {
    gait: Gait,
    noise: f32,
    seed: u64,
    pilots: Vec<Option<Pilot>>,
    rngs: Vec<ChaCha8Rng>,
}

impl ExpertPolicy {
    /// The expert with control noise of standard deviation `noise`; its draws are seeded by
    /// `seed`, one stream per slot.
    pub fn new(noise: f32, seed: u64) -> Self {
        ExpertPolicy {
            gait: Gait::default(),
            noise,
            seed,
            pilots: Vec::new(),
            rngs: Vec::new(),
        }
    }
}

impl Policy for ExpertPolicy {
    fn reset(&mut self, batch: usize) {
        self.pilots = vec![None; batch];
        self.rngs = (0..batch)
            .map(|i| ChaCha8Rng::seed_from_u64(EXPERT.seed(self.seed, &[i as u64])))
            .collect();
    }

    fn act(&mut self, env: &dyn Environment, _inputs: &[f32], active: &[bool], out: &mut Actions) {
        let env = env
            .as_any()
            .downcast_ref::<AntPinpad>()
            .expect("the ant's expert runs in an AntPinpad");
        if self.pilots.len() != env.batch() {
            self.reset(env.batch());
        }
        let Actions::Continuous { values, .. } = out else {
            panic!("the ant takes continuous actions");
        };
        for slot in 0..env.batch() {
            let episode = env.episode(slot);
            if !active[slot] || episode.done() {
                continue;
            }
            let fresh = episode.episode.t == 0;
            let pilot = match &mut self.pilots[slot] {
                Some(p) if !fresh => p,
                p => p.insert(Pilot::new(self.gait, episode, self.noise)),
            };
            let c = pilot.controls(&env.arena, episode, &mut self.rngs[slot]);
            values[slot * JOINTS..(slot + 1) * JOINTS].copy_from_slice(&c);
        }
    }
}
