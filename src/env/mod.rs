//! Environments: the interface the pipeline is written against, and its implementations
//! ([`grid`], gridworld-pinpad, and [`ant`], ant-pinpad; docs/environments.md describes both the
//! paper's rules and how to add an environment).
//!
//! Two traits split an environment in the way the pipeline uses it:
//! * [`Rules`]: what is known without running anything — observation size, action space, the
//!   number of ground-truth subgoals, the task tables, how a recorded [`Trajectory`] turns back
//!   into observations, and the environment's expert. A config's `env` section gives one
//!   ([`EnvConfig::rules`]); models are sized from it.
//! * [`Environment`]: a batch of running episodes, stepped in lockstep (RL and evaluation run
//!   hundreds at once), reporting per step the ground-truth subgoal and switch for evaluation
//!   only; no model ever observes them.
//!
//! A [`Policy`] picks actions for such a batch: the expert, random play, a model, a model under an
//! intervention on its residual stream.

pub mod ant;
pub mod grid;
pub mod tasks;

use crate::config::{ConfigError, Preset, Section};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::sync::Arc;

pub use ant::JointLimits;
pub use tasks::Task;

/// Which environment a configuration runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    /// Gridworld-pinpad (App. A.1).
    Grid,
    /// Ant-pinpad (App. A.2): the rapier ant on the pinpad's cells.
    Ant,
}

impl std::str::FromStr for EnvKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        <EnvKind as clap::ValueEnum>::from_str(s, false)
            .map_err(|_| format!("unknown environment `{s}` (expected grid or ant)"))
    }
}

crate::section! {
    /// The environment section of a configuration: which environment, and its rules
    /// (gridworld-pinpad's by default, App. A.1.2; [`EnvConfig::ant`] gives ant-pinpad's).
    pub struct EnvConfig {
        /// `grid` (gridworld-pinpad) or `ant` (ant-pinpad); `--env ant` also sets the ant's G,
        /// O, W and T.
        #[since = EnvKind::Grid]
        pub kind: EnvKind,
        /// G: the grid is G×G.
        #[range = ints(2, 32)]
        pub grid: usize,
        /// O: number of uniquely coloured cells.
        #[range = ints(1, 64)]
        pub colours: usize,
        /// W: number of wall cells.
        #[range = ints(0, 64)]
        pub walls: usize,
        /// T: episodes are truncated after this many steps.
        #[range = ints(1, 10_000)]
        pub max_steps: usize,
        /// Ant only: the side of one cell, metres (docs/environments.md: the ant spans about
        /// 1.5 m; 1.75 m cells let its expert pass the paper's success rates within T).
        #[range = open(0.0, 100.0)]
        #[since = ANT_CELL]
        pub cell: f64,
        /// Ant only: rapier's solver iterations per physics step (`--env ant`: 1; each one more
        /// is a full substep).
        #[range = ints(1, 64)]
        #[since = 4]
        pub solver_iterations: usize,
        /// Ant only: `speculative` (`--env ant`: impulses that stop a hinge at its bound
        /// before it crosses) or `rapier` (rapier's limits, which engage once crossed).
        #[since = JointLimits::Rapier]
        pub joint_limits: JointLimits,
    }
}

/// The ant's cell side, m (see `env.cell`).
pub const ANT_CELL: f64 = 1.75;

impl Section for EnvConfig {
    /// The paper's rules in every preset but `ci`, whose smaller grid (the rules are the paper's,
    /// only G and W shrink) lets a small base learn the tasks in minutes (docs/presets.md).
    fn preset(preset: Preset) -> Self {
        let paper = EnvConfig {
            kind: EnvKind::Grid,
            grid: 7,        // App. A.1.2: G = 7
            colours: 8,     // App. A.1.2: O = 8
            walls: 4,       // App. A.1.2: W = 4
            max_steps: 100, // App. A.1.2: T = 100
            // The ant's keys at their `since` values (the grid reads none of them).
            cell: ANT_CELL,
            solver_iterations: 4,
            joint_limits: JointLimits::Rapier,
        };
        match preset {
            Preset::Paper | Preset::Cpu => paper,
            Preset::Ci => EnvConfig {
                grid: 5,
                walls: 2,
                ..paper
            },
        }
    }

    fn check(&self) -> Result<(), ConfigError> {
        if self.colours + self.walls + 1 > self.grid * self.grid {
            return Err(ConfigError::invalid(
                "walls",
                format!(
                    "{} colours + {} walls + the agent do not fit on a {}×{} grid",
                    self.colours, self.walls, self.grid, self.grid
                ),
            ));
        }
        Ok(())
    }
}

impl EnvConfig {
    /// Ant-pinpad's settings: the paper's rules (App. A.2.2), in every preset.
    pub fn ant() -> EnvConfig {
        EnvConfig {
            kind: EnvKind::Ant,
            grid: 4,        // App. A.2.2: G = 4
            colours: 4,     // App. A.2.2: O = 4
            walls: 1,       // App. A.2.2: W = 1
            max_steps: 500, // App. A.2.2: T = 500
            cell: ANT_CELL,
            solver_iterations: 1,
            joint_limits: JointLimits::Speculative,
        }
    }

    /// The environment these settings describe.
    pub fn rules(&self) -> Arc<dyn Rules> {
        match self.kind {
            EnvKind::Grid => Arc::new(grid::Grid::new(self)),
            EnvKind::Ant => Arc::new(ant::Arena::new(self)),
        }
    }
}

/// How an observation is laid out for a model (datasets store states, not encodings, so one
/// dataset serves every encoding).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ObsEncoding {
    /// The paper's observation: on the grid, the G²(W+O+1) one-hot of every cell.
    Paper,
    /// The same map shifted so the agent sits at the centre of the view (tempo's own: small
    /// models learn it faster); environments without a map refuse it.
    Egocentric,
}

/// What an agent may do at each step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum ActionSpace {
    /// One of `n` actions (the grid's four moves).
    Discrete(usize),
    /// A vector of `n` reals (the ant's joint torques).
    Continuous(usize),
}

impl ActionSpace {
    /// Width of one action as a model input: a one-hot of `n`, or the vector itself.
    pub fn input_dim(self) -> usize {
        match self {
            ActionSpace::Discrete(n) | ActionSpace::Continuous(n) => n,
        }
    }

    /// Outputs of a model's action head: `n` logits, or a mean and a log-variance per dimension.
    pub fn head_dim(self) -> usize {
        match self {
            ActionSpace::Discrete(n) => n,
            ActionSpace::Continuous(n) => 2 * n,
        }
    }
}

/// One action per episode of a batch.
#[derive(Clone, Debug, PartialEq)]
pub enum Actions {
    /// Action indices, `[B]`.
    Discrete(Vec<usize>),
    /// Action vectors, `[B, dim]`.
    Continuous { dim: usize, values: Vec<f32> },
}

impl Actions {
    /// Zero actions for `batch` episodes of `space`.
    pub fn zeros(space: ActionSpace, batch: usize) -> Actions {
        match space {
            ActionSpace::Discrete(_) => Actions::Discrete(vec![0; batch]),
            ActionSpace::Continuous(dim) => Actions::Continuous {
                dim,
                values: vec![0.0; batch * dim],
            },
        }
    }

    /// The action indices; panics for continuous actions (an environment with discrete actions
    /// is handed continuous ones only by a bug).
    pub fn indices(&self) -> &[usize] {
        match self {
            Actions::Discrete(a) => a,
            Actions::Continuous { .. } => panic!("continuous actions for a discrete action space"),
        }
    }

    /// Sets slot `i`'s action to `from`'s.
    pub fn copy_slot(&mut self, from: &Actions, i: usize) {
        match (self, from) {
            (Actions::Discrete(a), Actions::Discrete(b)) => a[i] = b[i],
            (Actions::Continuous { dim, values }, Actions::Continuous { values: v, .. }) => {
                values[i * *dim..(i + 1) * *dim].copy_from_slice(&v[i * *dim..(i + 1) * *dim])
            }
            _ => panic!("copying between discrete and continuous actions"),
        }
    }

    /// Writes slot `i`'s action as a model input: a one-hot of `n` classes, or the vector.
    pub fn write_input(&self, i: usize, out: &mut [f32]) {
        match self {
            Actions::Discrete(a) => {
                out.fill(0.0);
                out[a[i]] = 1.0;
            }
            Actions::Continuous { dim, values } => {
                out.copy_from_slice(&values[i * dim..(i + 1) * dim]);
            }
        }
    }
}

/// How an episode stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// Still running.
    Running,
    /// The task was completed: reward 1.
    Success,
    /// Ended early, for the reason named (one of [`Rules::failure_kinds`], e.g. `wrong_colour`).
    Failed(&'static str),
    /// T steps passed without finishing.
    Truncated,
}

/// What one step of one episode produced.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepInfo {
    /// 1 on completing the task, else 0 (sparse, App. A).
    pub reward: f32,
    /// The episode has ended (success, failure, or truncation).
    pub done: bool,
    /// Ended by completing the task.
    pub success: bool,
    /// Ended by reaching T steps.
    pub truncated: bool,
    /// Ground-truth label of the subgoal this step pursued. Evaluation only.
    pub subgoal: u8,
    /// This step completed the subgoal, so the next step pursues a new one. Evaluation only.
    pub subgoal_completed: bool,
}

/// How many initial layouts were drawn and why some were redrawn (a layout on which the task
/// cannot be completed is rejected).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LayoutStats {
    /// Layouts handed out.
    pub accepted: u64,
    /// Rejected: walls or other colours block the path to some next colour.
    pub blocked: u64,
    /// Rejected: every leg is reachable but the shortest completion is longer than T.
    pub too_long: u64,
}

impl LayoutStats {
    /// Adds another counter's totals into this one.
    pub fn merge(&mut self, other: &LayoutStats) {
        self.accepted += other.accepted;
        self.blocked += other.blocked;
        self.too_long += other.too_long;
    }
}

/// One recorded expert episode, as datasets store it: o_1 … o_{L+1} in the environment's compact
/// form, a_1 … a_L, and the evaluation-only labels. The compact form is a static layout of cell
/// codes and the agent's cell per step; the grid's actions are indices, the ant's are vectors
/// and it adds its physical state per step (docs/environments.md, "Adding an environment").
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Index into the dataset's task list.
    pub task: u16,
    /// The episode's G² cell codes (0 empty, 1 + c colour c, 1 + O + w wall w).
    pub cells: Vec<u8>,
    /// The agent's cell before each action and after the last: L + 1 entries.
    pub positions: Vec<u16>,
    /// Action indices of a discrete action space: L entries (empty for continuous actions).
    pub actions: Vec<u8>,
    /// Action vectors of a continuous action space, step-major: L × dim (empty for discrete).
    pub controls: Vec<f32>,
    /// The environment's physical state before each action and after the last, step-major:
    /// (L + 1) × its state size (the ant's [`ant::body::STATE_DIM`]; empty on the grid).
    pub states: Vec<f32>,
    /// Ground-truth label of the subgoal each action pursued: L entries. Evaluation only.
    pub subgoals: Vec<u8>,
    /// `switches[t]`: action t is the first of a new subgoal (always false at t = 0). Evaluation only.
    pub switches: Vec<bool>,
    /// How the episode ended (never [`Status::Running`]).
    pub outcome: Status,
}

impl Trajectory {
    /// Number of actions L.
    pub fn len(&self) -> usize {
        self.positions.len().saturating_sub(1)
    }

    /// Whether the trajectory has no actions.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Checks the settings of a batch of episodes (what an environment's constructor is given): at
/// least one task and one slot, no empty task, every colour below `colours`.
pub fn check_batch(tasks: &[Task], batch: usize, colours: usize) -> anyhow::Result<()> {
    anyhow::ensure!(
        !tasks.is_empty(),
        "a batch of episodes needs at least one task"
    );
    anyhow::ensure!(batch > 0, "a batch of episodes needs at least one slot");
    for task in tasks {
        anyhow::ensure!(!task.is_empty(), "empty task");
        if let Some(&c) = task.iter().find(|&&c| c as usize >= colours) {
            anyhow::bail!(
                "task {} uses colour {c}, but env.colours = {colours}",
                tasks::format_task(task),
            );
        }
    }
    Ok(())
}

/// One random stream per slot of a batch, so a slot's episodes depend on neither the batch size
/// nor the other slots.
pub fn slot_rngs(stream: crate::seed::Stream, seed: u64, batch: usize) -> Vec<ChaCha8Rng> {
    use rand::SeedableRng;
    (0..batch)
        .map(|i| ChaCha8Rng::seed_from_u64(stream.seed(seed, &[i as u64])))
        .collect()
}

/// Which episodes an [`Environment`] runs.
#[derive(Clone, Debug)]
pub struct Episodes {
    /// Each episode draws its task from these.
    pub tasks: Vec<Task>,
    /// Episodes stepped together.
    pub batch: usize,
    /// Seed of the initial states (each slot has its own stream).
    pub seed: u64,
    /// Succeed when the visited subgoals complete *any* of `tasks` (how a model that is never
    /// told its task is scored), rather than the episode's own task.
    pub task_agnostic: bool,
    /// The observation encoding of [`Environment::write_obs`].
    pub encoding: ObsEncoding,
}

/// What the pipeline knows about an environment without running it.
pub trait Rules: Send + Sync + std::fmt::Debug {
    /// Length of one observation in `encoding`.
    fn obs_dim(&self, encoding: ObsEncoding) -> usize;
    /// The actions.
    fn action_space(&self) -> ActionSpace;
    /// Number of ground-truth subgoal labels (the classes of probes; grid: the 4 colour pairs).
    fn subgoals(&self) -> usize;
    /// T: the longest episode.
    fn max_steps(&self) -> usize;
    /// Classes of the model's next-observation head: the part of o_{t+1} that can change within
    /// an episode, as one categorical (the grid: the agent's next cell).
    fn next_obs_classes(&self) -> usize;
    /// The names of the ways an episode can fail, in a fixed order.
    fn failure_kinds(&self) -> &'static [&'static str];
    /// Tasks from a name (`pretrain`: the pretraining table; `post`: the post-training task) or a
    /// comma-separated list of colour sequences such as `0-1-2-3,4-5-6-7`.
    fn tasks(&self, spec: &str) -> Result<Vec<Task>, String>;
    /// The post-training task.
    fn post_task(&self) -> Task;
    /// The ground-truth subgoal labels of a task, one per subgoal in order.
    fn subgoal_labels(&self, task: &[u8]) -> Vec<u8>;
    /// A batch of episodes.
    fn make(&self, episodes: &Episodes) -> anyhow::Result<Box<dyn Environment>>;
    /// The environment's expert as a policy (ε: its suboptimality; on the grid the probability
    /// of a random safe action, on the ant the standard deviation of noise on its controls).
    fn expert(&self, epsilon: f64, seed: u64) -> Box<dyn Policy>;
    /// One expert episode of `task` (the dataset's task `task_index`) on a fresh initial state,
    /// every draw from `rng`, rejected layouts counted in `stats`.
    fn demonstrate(
        &self,
        task: &Task,
        task_index: u16,
        epsilon: f64,
        rng: &mut ChaCha8Rng,
        stats: &mut LayoutStats,
    ) -> anyhow::Result<Trajectory>;
    /// Writes observation o_{step+1} of a recorded trajectory (`step` in 0..=L) in `encoding`.
    fn write_obs(
        &self,
        trajectory: &Trajectory,
        step: usize,
        encoding: ObsEncoding,
        out: &mut [f32],
    );
    /// The next-observation target after action `step` (a class below [`Rules::next_obs_classes`]).
    fn next_obs_class(&self, trajectory: &Trajectory, step: usize) -> usize;
    /// Checks that a decoded trajectory fits these rules (what a dataset reader calls).
    fn check(&self, trajectory: &Trajectory) -> Result<(), String>;
    /// One expert episode of `task` from `seed`, as text, step by step (`tempo env show`).
    fn episode_text(&self, task: Task, seed: u64, epsilon: f64) -> anyhow::Result<String>;
}

/// A batch of episodes stepped in lockstep. Each slot runs its own episode; an ended slot stays
/// ended (and reports `done`) until it is reset.
pub trait Environment: Send + Sync {
    /// Number of slots.
    fn batch(&self) -> usize;
    /// Length of one slot's observation.
    fn obs_dim(&self) -> usize;
    /// The actions.
    fn action_space(&self) -> ActionSpace;
    /// Starts a new episode in every slot.
    fn reset(&mut self) -> anyhow::Result<()>;
    /// Starts a new episode in every slot whose episode has ended; returns how many.
    fn reset_done(&mut self) -> anyhow::Result<usize>;
    /// Steps every running slot; ended slots report `done` and do not move.
    fn step(&mut self, actions: &Actions) -> &[StepInfo];
    /// Writes slot `slot`'s observation into `out` (length [`Environment::obs_dim`]).
    fn write_obs(&self, slot: usize, out: &mut [f32]);
    /// How slot `slot`'s episode stands.
    fn status(&self, slot: usize) -> Status;
    /// Steps slot `slot`'s episode has taken.
    fn steps(&self, slot: usize) -> usize;
    /// Ground-truth label of the subgoal slot `slot` pursues now. Evaluation only.
    fn subgoal(&self, slot: usize) -> u8;
    /// The subgoals slot `slot`'s episode has started, in order, each with whether it was
    /// completed. Evaluation only.
    fn subgoal_progress(&self, slot: usize) -> Vec<(u8, bool)>;
    /// The environment itself, for privileged policies of its own (its expert).
    fn as_any(&self) -> &dyn Any;

    /// Writes every slot's observation, slot-major, into `out` (`batch × obs_dim`).
    fn write_all_obs(&self, out: &mut [f32]) {
        let dim = self.obs_dim();
        assert_eq!(out.len(), dim * self.batch(), "observation buffer size");
        for (slot, row) in out.chunks_mut(dim).enumerate() {
            self.write_obs(slot, row);
        }
    }
}

/// Anything that picks actions for a batch of episodes, step by step.
pub trait Policy {
    /// Called before the first step of a batch of `batch` fresh episodes.
    fn reset(&mut self, batch: usize);
    /// Chooses the action of every slot with `active[i]` into `out`. `inputs` holds each slot's
    /// model input (`batch × input dim`, see [`crate::data::batch::InputSpec`]); `env` is there
    /// for privileged policies (the expert, ground-truth switching).
    fn act(&mut self, env: &dyn Environment, inputs: &[f32], active: &[bool], out: &mut Actions);
}
