//! Raw-action RL (App. C.5.3, the paper's "GRPO" baseline): the same critic-free PPO fine-tuning
//! the base model itself, one decision — one ratio ρ_t = π_θ(a_t | o_{1:t}) / π_θold(a_t | o_{1:t})
//! — per raw step, and no metacontroller. Episodes are played on the tape-free incremental path
//! with actions sampled from the head; ln π is recomputed on the tape by the training forward.

use super::ppo::{Agent, EPISODES, Outcome, in_rounds};
use crate::env::{ActionSpace, Actions, Episodes, Task};
use crate::stages::base::BaseModel;
use crate::stages::base::policy::choose_actions;
use crate::tensor::{Tape, Var};
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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
    fn play_round(
        &self,
        model: &BaseModel,
        batch: usize,
        seed: u64,
    ) -> Result<Vec<(RawEpisode, Outcome)>> {
        let input = &model.input;
        let (dim, space) = (input.dim(), model.action_space());
        let mut env = input.rules.make(&Episodes {
            tasks: self.tasks.clone(),
            batch,
            seed: EPISODES.seed(seed, &[]),
            task_agnostic: false,
            encoding: input.encoding,
        })?;
        let mut rng = ChaCha8Rng::seed_from_u64(ACTIONS.seed(seed, &[]));
        let mut st = model.net.begin(batch);
        let mut inputs = vec![0.0; batch * dim];
        let mut logits = vec![0.0; batch * model.net.cfg.classes];
        let mut actions = Actions::zeros(space, batch);
        let mut prev = Actions::zeros(space, batch);
        let mut active = vec![true; batch];
        let mut out: Vec<(RawEpisode, Outcome)> = (0..batch)
            .map(|_| {
                (
                    RawEpisode::default(),
                    Outcome {
                        ret: 0.0,
                        status: crate::env::Status::Running,
                        raw_steps: 0,
                        decisions: 0,
                    },
                )
            })
            .collect();
        while active.iter().any(|&a| a) {
            for i in 0..batch {
                let prev = (out[i].1.raw_steps > 0).then_some(&prev);
                input.write_live(env.as_ref(), i, prev, &mut inputs[i * dim..(i + 1) * dim]);
            }
            model.net.step(&model.store, &mut st, &inputs, &mut logits);
            choose_actions(model, &logits, &active, false, &mut rng, &mut actions);
            let infos = env.step(&actions).to_vec();
            for (i, info) in infos.iter().enumerate() {
                if !active[i] {
                    continue;
                }
                let (ep, o) = &mut out[i];
                ep.inputs.extend_from_slice(&inputs[i * dim..(i + 1) * dim]);
                match (&actions, space) {
                    (Actions::Discrete(a), _) => ep.actions.push(a[i] as f32),
                    (Actions::Continuous { values, .. }, ActionSpace::Continuous(n)) => {
                        ep.actions.extend_from_slice(&values[i * n..(i + 1) * n])
                    }
                    (Actions::Continuous { .. }, ActionSpace::Discrete(_)) => {
                        unreachable!("continuous actions of a discrete space")
                    }
                }
                o.ret += info.reward;
                o.raw_steps += 1;
                o.decisions += 1;
                prev.copy_slot(&actions, i);
                active[i] = !info.done;
            }
        }
        for (i, (_, o)) in out.iter_mut().enumerate() {
            o.status = env.status(i);
        }
        Ok(out)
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
