//! Environments. Each steps a batch of episodes at once, because RL runs hundreds in parallel,
//! and reports per step the ground-truth abstract subgoal for evaluation only (never observed).

pub mod tasks;
