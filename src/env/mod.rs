//! Environments. Each steps a batch of episodes at once, because RL runs hundreds in parallel,
//! and reports per step the ground-truth abstract subgoal for evaluation only (never observed).

pub mod grid_pinpad;
pub mod obs;
pub mod render;
pub mod tasks;

/// What one step of one episode produced.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepInfo {
    /// 1 on completing the task, else 0 (sparse, App. A).
    pub reward: f32,
    /// The episode has ended (success, wrong colour, or truncation).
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

/// A batch of episodes stepped in lockstep.
pub trait BatchEnv {
    /// One slot's action.
    type Action: Copy;
    /// Number of slots.
    fn batch(&self) -> usize;
    /// Length of one slot's observation.
    fn obs_dim(&self) -> usize;
    /// Starts a new episode in every slot.
    fn reset(&mut self) -> anyhow::Result<()>;
    /// Steps every slot whose episode is running; ended slots report `done` and do not move.
    fn step(&mut self, actions: &[Self::Action]) -> &[StepInfo];
    /// Writes every slot's observation, slot-major, into `out` (`batch × obs_dim`).
    fn write_obs(&self, out: &mut [f32]);
}
