//! Raw-action RL (App. C.5.3, the paper's "GRPO" baseline): the same critic-free PPO fine-tuning
//! the base model itself, one decision — one ratio ρ_t = π_θ(a_t | o_{1:t}) / π_θold(a_t | o_{1:t})
//! — per raw step, and no metacontroller. Episodes are the base model's own rollouts (the
//! tape-free incremental path, actions sampled from the head), recorded; ln π is recomputed on the
//! tape by the training forward.

use super::ppo::{Agent, EPISODES, Outcome, in_rounds};
use crate::env::{ActionSpace, Actions, Environment, Episodes, Policy, Task};
use crate::stages::base::BaseModel;
use crate::stages::base::policy::ModelPolicy;
use crate::tensor::{Tape, Var};
use anyhow::Result;

/// The raw actions sampled from the base model's head.
pub const ACTIONS: crate::seed::Stream = crate::seed::Stream::new("rl", "raw_actions");

/// One episode: the model's input and its action at every raw step.
#[derive(Clone, Debug, Default)]
pub struct RawEpisode {
    /// `[L, input]`.
    pub inputs: Vec<f32>,
    /// `[L]` class indices, or `[L, dim]` continuous actions.
    pub actions: Vec<f32>,
}

/// Raw-action RL's half of the trainer.
pub struct RawAgent {
    pub tasks: Vec<Task>,
    /// Episodes stepped together.
    pub rollout_batch: usize,
}

impl RawAgent {
    /// One round of `batch` episodes of the base model sampling its actions
    /// ([`crate::eval::play`]), recorded.
    fn play_round(
        &self,
        model: &BaseModel,
        batch: usize,
        seed: u64,
    ) -> Result<Vec<(RawEpisode, Outcome)>> {
        let input = &model.input;
        let mut env = input.rules.make(&Episodes {
            tasks: self.tasks.clone(),
            batch,
            seed: EPISODES.seed(seed, &[]),
            task_agnostic: false,
            encoding: input.encoding,
        })?;
        let mut recording = Recording {
            policy: ModelPolicy::new(model, false, ACTIONS.seed(seed, &[])),
            dim: input.dim(),
            episodes: vec![],
        };
        let returns = crate::eval::play(input, env.as_mut(), &mut recording);
        Ok(recording
            .episodes
            .into_iter()
            .zip(returns)
            .enumerate()
            .map(|(i, (episode, ret))| {
                let outcome = Outcome {
                    ret,
                    status: env.status(i),
                    raw_steps: env.steps(i),
                    decisions: env.steps(i),
                };
                (episode, outcome)
            })
            .collect())
    }
}

/// The base model as a policy, keeping each running episode's inputs and actions.
struct Recording<'a> {
    policy: ModelPolicy<'a>,
    dim: usize,
    episodes: Vec<RawEpisode>,
}

impl Policy for Recording<'_> {
    fn reset(&mut self, batch: usize) {
        self.policy.reset(batch);
        self.episodes = vec![RawEpisode::default(); batch];
    }

    fn act(&mut self, env: &dyn Environment, inputs: &[f32], active: &[bool], out: &mut Actions) {
        self.policy.act(env, inputs, active, out);
        let d = self.dim;
        for (i, ep) in self.episodes.iter_mut().enumerate() {
            if !active[i] {
                continue;
            }
            ep.inputs.extend_from_slice(&inputs[i * d..(i + 1) * d]);
            match out {
                Actions::Discrete(a) => ep.actions.push(a[i] as f32),
                Actions::Continuous { dim, values } => ep
                    .actions
                    .extend_from_slice(&values[i * *dim..(i + 1) * *dim]),
            }
        }
    }
}

impl Agent for RawAgent {
    type Model = BaseModel;
    type Episode = RawEpisode;

    fn collect(
        &mut self,
        model: &BaseModel,
        n: usize,
        seed: u64,
    ) -> Result<Vec<(RawEpisode, Outcome)>> {
        in_rounds(n, self.rollout_batch, seed, |b, s| {
            self.play_round(model, b, s)
        })
    }

    /// ln π_θ(a_t | ·) of every raw step on the tape: the base model's training forward over the
    /// recorded inputs, a log-softmax (discrete) or a diagonal Gaussian (continuous) of its head.
    fn log_prob(&self, model: &BaseModel, t: &mut Tape, episodes: &[&RawEpisode]) -> Var {
        let dim = model.input.dim();
        let (m, space) = (episodes.len(), model.action_space());
        let per = match space {
            ActionSpace::Discrete(_) => 1,
            ActionSpace::Continuous(n) => n,
        };
        let k = episodes
            .iter()
            .map(|e| e.actions.len() / per)
            .max()
            .unwrap_or(0)
            .max(1);
        let (mut x, mut a) = (vec![0.0; m * k * dim], vec![0.0; m * k * per]);
        for (i, ep) in episodes.iter().enumerate() {
            x[i * k * dim..i * k * dim + ep.inputs.len()].copy_from_slice(&ep.inputs);
            a[i * k * per..i * k * per + ep.actions.len()].copy_from_slice(&ep.actions);
        }
        let x = t.input(&x, [m, k, dim]);
        let logits = model.forward(t, x);
        match space {
            ActionSpace::Discrete(n) => {
                let head = t.slice(logits, 2, 0, n);
                let targets: Vec<u32> = a.iter().map(|&c| c as u32).collect();
                t.log_prob(head, &targets)
            }
            ActionSpace::Continuous(n) => {
                let mean = t.slice(logits, 2, 0, n);
                let logvar = t.slice(logits, 2, n, n);
                let a = t.input(&a, [m, k, n]);
                t.gaussian_loglik(a, mean, logvar)
            }
        }
    }

    fn entropy(&self, _model: &BaseModel) -> Option<f32> {
        None
    }
}
