//! Evaluation rollouts of any policy in gridworld-pinpad, batched, with the measures that mean
//! something for a model never told its task (issue: base model, item 4).
//!
//! * success: the task completed. With `task_agnostic`, an episode succeeds when the visited
//!   colours complete *any* of the tasks (a perfect imitator of Table A1 that cannot know which task
//!   it is in succeeds at about 1/16 on one fixed task, but at ~1 task-agnostically);
//! * per subgoal pair: how often a pair, once its first colour is visited, is completed;
//! * per subgoal transition g → g′: how often the pair g′ is completed once g is done — the
//!   post-training task consists only of transitions absent from pretraining.

use crate::config::{EnvConfig, ObsEncoding};
use crate::data::batch::InputSpec;
use crate::env::BatchEnv;
use crate::env::grid_pinpad::{ACTIONS, GridPinpad, Status};
use crate::env::tasks::{GRID_SUBGOAL_LEN, Task};
use crate::expert::grid::GridExpert;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;

/// Anything that picks grid actions for a batch of episodes, step by step.
pub trait Policy {
    /// Called before the first step of a batch of `batch` fresh episodes.
    fn reset(&mut self, batch: usize);
    /// Chooses `out[i]` for every slot with `active[i]`. `inputs` holds each slot's input vector
    /// (see [`InputSpec`]), `batch × spec.dim()`; `env` gives access to the true state for
    /// privileged policies such as the expert.
    fn act(&mut self, env: &GridPinpad, inputs: &[f32], active: &[bool], out: &mut [usize]);
}

/// Where and how to evaluate.
#[derive(Clone, Debug)]
pub struct RolloutSpec {
    pub env: EnvConfig,
    /// Tasks episodes are drawn from (and, task-agnostic, the tasks that count as success).
    pub tasks: Vec<Task>,
    pub task_agnostic: bool,
    pub episodes: usize,
    /// Episodes stepped together.
    pub batch: usize,
    pub seed: u64,
    /// The inputs the policy expects.
    pub encoding: ObsEncoding,
    pub prev_action: bool,
}

/// What a rollout measured.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct RolloutStats {
    pub episodes: usize,
    pub success_rate: f64,
    pub wrong_colour_rate: f64,
    pub truncated_rate: f64,
    pub mean_length: f64,
    /// Subgoal label → (started, completed).
    pub pairs: BTreeMap<u8, (usize, usize)>,
    /// "g->h" → (pair h started right after pair g was completed, then completed).
    pub transitions: BTreeMap<String, (usize, usize)>,
}

impl RolloutStats {
    /// Completed / started for a subgoal pair (None if never started).
    pub fn pair_rate(&self, label: u8) -> Option<f64> {
        self.pairs
            .get(&label)
            .filter(|p| p.0 > 0)
            .map(|&(s, c)| c as f64 / s as f64)
    }
}

/// Runs `spec.episodes` episodes of `policy` and measures them.
pub fn rollout(spec: &RolloutSpec, policy: &mut dyn Policy) -> anyhow::Result<RolloutStats> {
    let input = InputSpec::new(&spec.env, spec.encoding, spec.prev_action);
    let dim = input.dim();
    let mut stats = RolloutStats::default();
    let (mut successes, mut wrong, mut truncated, mut steps) = (0, 0, 0, 0);
    let mut remaining = spec.episodes;
    let mut round = 0u64;
    while remaining > 0 {
        let batch = remaining.min(spec.batch);
        let seed = crate::seed::derive(spec.seed, &[round]);
        let mut env = GridPinpad::new(&spec.env, spec.tasks.clone(), batch, seed)?;
        if spec.task_agnostic {
            env.set_task_agnostic(true);
            env.reset()?;
        }
        policy.reset(batch);
        let mut inputs = vec![0.0; batch * dim];
        let mut prev: Vec<Option<usize>> = vec![None; batch];
        let mut actions = vec![0; batch];
        let mut active = vec![true; batch];
        while active.iter().any(|&a| a) {
            for i in 0..batch {
                let ep = env.episode(i);
                input.write(
                    &ep.layout.cells,
                    ep.agent,
                    prev[i],
                    &mut inputs[i * dim..(i + 1) * dim],
                );
            }
            policy.act(&env, &inputs, &active, &mut actions);
            let infos = env.step(&actions).to_vec();
            for i in 0..batch {
                if active[i] {
                    prev[i] = Some(actions[i]);
                    active[i] = !infos[i].done;
                }
            }
        }
        for i in 0..batch {
            let ep = env.episode(i);
            steps += ep.t;
            match ep.status {
                Status::Success => successes += 1,
                Status::WrongColour => wrong += 1,
                _ => truncated += 1,
            }
            count_subgoals(ep.visited(), &mut stats);
        }
        remaining -= batch;
        round += 1;
    }
    let n = spec.episodes.max(1) as f64;
    stats.episodes = spec.episodes;
    stats.success_rate = successes as f64 / n;
    stats.wrong_colour_rate = wrong as f64 / n;
    stats.truncated_rate = truncated as f64 / n;
    stats.mean_length = steps as f64 / n;
    Ok(stats)
}

/// Adds one episode's visited colours to the pair and transition counts.
fn count_subgoals(visited: &[u8], stats: &mut RolloutStats) {
    let pairs: Vec<&[u8]> = visited.chunks(GRID_SUBGOAL_LEN).collect();
    for (k, pair) in pairs.iter().enumerate() {
        let label = pair[0] / GRID_SUBGOAL_LEN as u8;
        let done = pair.len() == GRID_SUBGOAL_LEN;
        let e = stats.pairs.entry(label).or_default();
        e.0 += 1;
        e.1 += done as usize;
        if k > 0 {
            let from = pairs[k - 1][0] / GRID_SUBGOAL_LEN as u8;
            let t = stats
                .transitions
                .entry(format!("{from}->{label}"))
                .or_default();
            t.0 += 1;
            t.1 += done as usize;
        }
    }
}

/// The shortest-path expert as a policy (ε = 0): the ceiling every model is measured against.
pub struct ExpertPolicy {
    rng: ChaCha8Rng,
}

impl ExpertPolicy {
    /// The expert with its own tie-breaking stream.
    pub fn new(seed: u64) -> Self {
        ExpertPolicy {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Policy for ExpertPolicy {
    fn reset(&mut self, _batch: usize) {}
    fn act(&mut self, env: &GridPinpad, _inputs: &[f32], active: &[bool], out: &mut [usize]) {
        let expert = GridExpert { epsilon: 0.0 };
        for (i, a) in out.iter_mut().enumerate() {
            if active[i] {
                *a = expert.act(&env.grid, env.episode(i), &mut self.rng);
            }
        }
    }
}

/// Uniformly random actions: the floor.
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    /// Random actions from the stream `seed`.
    pub fn new(seed: u64) -> Self {
        RandomPolicy {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Policy for RandomPolicy {
    fn reset(&mut self, _batch: usize) {}
    fn act(&mut self, _env: &GridPinpad, _inputs: &[f32], _active: &[bool], out: &mut [usize]) {
        for a in out.iter_mut() {
            *a = self.rng.random_range(0..ACTIONS);
        }
    }
}
