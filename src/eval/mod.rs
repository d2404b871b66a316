//! Evaluation: rollouts of any [`Policy`] in any environment, batched, with the measures that mean
//! something for a model never told its task, and the switch-boundary metrics of [`boundaries`].
//!
//! * success: the task completed. With `task_agnostic`, an episode succeeds when the visited
//!   subgoals complete *any* of the tasks (a perfect imitator of the pretraining table that cannot
//!   know which task it is in succeeds at about 1/16 on one fixed task, but at ~1
//!   task-agnostically);
//! * failures, by kind (the grid: entering a wrong colour), and truncation;
//! * per subgoal: how often a subgoal, once started, is completed;
//! * per subgoal transition g → g′: how often g′ is completed once g is done (the post-training
//!   task consists only of transitions absent from pretraining);
//! * per position in the episode's chain of subgoals: how many episodes started and completed
//!   their k-th subgoal, which shows where a chain breaks (a controller that steers each choice
//!   with probability p completes a K-subgoal task with about p^K).

pub mod boundaries;

use crate::data::batch::InputSpec;
use crate::env::{Actions, Environment, Episodes, Policy, Status, Task};
use crate::seed::Stream;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;

/// The seed of rollout round `round` (a batch of fresh episodes) under the spec's seed.
pub const ROUND: Stream = Stream::new("rollout", "round");
/// Evaluation's random streams.
pub const STREAMS: &[Stream] = &[ROUND];

/// Where and how to evaluate.
#[derive(Clone, Debug)]
pub struct RolloutSpec {
    /// The inputs the policy expects (and through them, the environment).
    pub input: InputSpec,
    /// Tasks episodes are drawn from (and, task-agnostic, the tasks that count as success).
    pub tasks: Vec<Task>,
    /// Score success against any of `tasks`.
    pub task_agnostic: bool,
    /// Episodes in all.
    pub episodes: usize,
    /// Episodes stepped together.
    pub batch: usize,
    /// Seed of the initial states.
    pub seed: u64,
}

/// What a rollout measured.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct RolloutStats {
    pub episodes: usize,
    pub success_rate: f64,
    /// `KIND_rate` per failure kind of the environment (the grid: `wrong_colour_rate`).
    #[serde(flatten)]
    pub failure_rates: BTreeMap<String, f64>,
    pub truncated_rate: f64,
    pub mean_length: f64,
    /// Subgoal label → (started, completed).
    pub pairs: BTreeMap<u8, (usize, usize)>,
    /// "g->h" → (subgoal h started right after subgoal g was completed, then completed).
    pub transitions: BTreeMap<String, (usize, usize)>,
    /// Per position k of an episode's subgoal sequence: (episodes that started their k-th
    /// subgoal, of those the ones that completed it). Where a chain of subgoals breaks: the k-th
    /// choice is taken in `chain[k].0 / chain[k-1].1` of the episodes that could take it.
    pub chain: Vec<(usize, usize)>,
}

impl RolloutStats {
    /// Completed / started for a subgoal (None if never started).
    pub fn pair_rate(&self, label: u8) -> Option<f64> {
        self.pairs
            .get(&label)
            .filter(|p| p.0 > 0)
            .map(|&(s, c)| c as f64 / s as f64)
    }

    /// The fraction of episodes that failed by `kind` (0 for a kind that never occurred).
    pub fn failure_rate(&self, kind: &str) -> f64 {
        self.failure_rates
            .get(&format!("{kind}_rate"))
            .copied()
            .unwrap_or(0.0)
    }
}

/// Runs `spec.episodes` episodes of `policy` and measures them.
pub fn rollout(spec: &RolloutSpec, policy: &mut dyn Policy) -> anyhow::Result<RolloutStats> {
    anyhow::ensure!(
        spec.batch > 0,
        "a rollout needs a batch of at least one episode"
    );
    let input = &spec.input;
    let rules = &input.rules;
    let mut tally = Tally::new(rules.failure_kinds());
    let mut remaining = spec.episodes;
    let mut round = 0u64;
    while remaining > 0 {
        let batch = remaining.min(spec.batch);
        let mut env = rules.make(&Episodes {
            tasks: spec.tasks.clone(),
            batch,
            seed: ROUND.seed(spec.seed, &[round]),
            task_agnostic: spec.task_agnostic,
            encoding: input.encoding,
        })?;
        play(input, env.as_mut(), policy);
        for i in 0..batch {
            tally.add(env.as_ref(), i)?;
        }
        remaining -= batch;
        round += 1;
    }
    Ok(tally.finish())
}

/// Plays every episode of a freshly made `env` to its end with `policy` (reset first), feeding it
/// the inputs `input` builds; returns each episode's Σ_t r_t.
pub fn play(input: &InputSpec, env: &mut dyn Environment, policy: &mut dyn Policy) -> Vec<f32> {
    let (batch, dim, space) = (env.batch(), input.dim(), env.action_space());
    policy.reset(batch);
    let mut inputs = vec![0.0; batch * dim];
    let mut actions = Actions::zeros(space, batch);
    let mut prev = Actions::zeros(space, batch);
    let mut has_prev = vec![false; batch];
    let mut active = vec![true; batch];
    let mut returns = vec![0.0; batch];
    while active.iter().any(|&a| a) {
        for i in 0..batch {
            let row = &mut inputs[i * dim..(i + 1) * dim];
            input.write_live(env, i, has_prev[i].then_some(&prev), row);
        }
        policy.act(env, &inputs, &active, &mut actions);
        for (i, info) in env.step(&actions).iter().enumerate() {
            if active[i] {
                returns[i] += info.reward;
                prev.copy_slot(&actions, i);
                has_prev[i] = true;
                active[i] = !info.done;
            }
        }
    }
    returns
}

/// Counts finished episodes into [`RolloutStats`].
pub struct Tally {
    kinds: &'static [&'static str],
    stats: RolloutStats,
    successes: usize,
    truncated: usize,
    steps: usize,
    failures: Vec<usize>,
}

impl Tally {
    /// No episodes yet, of an environment with these failure kinds.
    pub fn new(kinds: &'static [&'static str]) -> Tally {
        Tally {
            kinds,
            stats: RolloutStats::default(),
            successes: 0,
            truncated: 0,
            steps: 0,
            failures: vec![0; kinds.len()],
        }
    }

    /// Adds the episode in `slot` of `env` (finished).
    pub fn add(&mut self, env: &dyn Environment, slot: usize) -> anyhow::Result<()> {
        self.stats.episodes += 1;
        self.steps += env.steps(slot);
        match env.status(slot) {
            Status::Success => self.successes += 1,
            Status::Failed(kind) => match self.kinds.iter().position(|k| *k == kind) {
                Some(k) => self.failures[k] += 1,
                None => anyhow::bail!(
                    "the environment failed an episode by an undeclared kind `{kind}`"
                ),
            },
            Status::Truncated | Status::Running => self.truncated += 1,
        }
        count_subgoals(env, slot, &mut self.stats);
        Ok(())
    }

    /// The rates over every episode added.
    pub fn finish(self) -> RolloutStats {
        let mut stats = self.stats;
        let n = stats.episodes.max(1) as f64;
        stats.success_rate = self.successes as f64 / n;
        stats.failure_rates = self
            .kinds
            .iter()
            .zip(&self.failures)
            .map(|(k, &f)| (format!("{k}_rate"), f as f64 / n))
            .collect();
        stats.truncated_rate = self.truncated as f64 / n;
        stats.mean_length = self.steps as f64 / n;
        stats
    }
}

/// Adds one episode's subgoals to the per-subgoal and transition counts.
fn count_subgoals(env: &dyn Environment, slot: usize, stats: &mut RolloutStats) {
    let progress = env.subgoal_progress(slot);
    if stats.chain.len() < progress.len() {
        stats.chain.resize(progress.len(), (0, 0));
    }
    for (k, &(label, done)) in progress.iter().enumerate() {
        stats.chain[k].0 += 1;
        stats.chain[k].1 += done as usize;
        let e = stats.pairs.entry(label).or_default();
        e.0 += 1;
        e.1 += done as usize;
        if k > 0 {
            let from = progress[k - 1].0;
            let t = stats
                .transitions
                .entry(format!("{from}->{label}"))
                .or_default();
            t.0 += 1;
            t.1 += done as usize;
        }
    }
}

/// Uniformly random actions: the floor (discrete action spaces; continuous ones draw each
/// component uniformly from [−1, 1]).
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

    fn act(&mut self, env: &dyn Environment, _inputs: &[f32], _active: &[bool], out: &mut Actions) {
        match (out, env.action_space()) {
            (Actions::Discrete(a), crate::env::ActionSpace::Discrete(n)) => {
                a.iter_mut().for_each(|a| *a = self.rng.random_range(0..n))
            }
            (Actions::Continuous { values, .. }, _) => values
                .iter_mut()
                .for_each(|v| *v = self.rng.random_range(-1.0..1.0)),
            (Actions::Discrete(_), space) => panic!("discrete actions for {space:?}"),
        }
    }
}
