//! Critic-free PPO (Eq. 10, App. C.5.2), the one RL trainer of every method, top to bottom.
//!
//! Each iteration:
//! 1. collect `batch` fresh episodes with the current policy π_old ([`Agent::collect`]), and
//!    record ln π_old(a_k | ·) of every decision k from the training-path forward;
//! 2. one advantage per trajectory, A_τ = (R(τ) − R̄) / (σ_R + 10⁻³), R̄ and σ_R the batch's
//!    mean and population standard deviation of the returns ([`advantages`]); every decision of
//!    τ gets A_τ (no critic, no group: the batch is one task);
//! 3. `epochs` passes over the episodes in `minibatches` shuffled minibatches, each one AdamW
//!    step on the negated clipped objective (Eq. 10),
//!    J = (1/M) Σ_τ Σ_k min(ρ_k A_τ, clip(ρ_k, 1 − ε, 1 + ε) A_τ) with
//!    ρ_k = π(a_k|·)/π_old(a_k|·), summed over the decisions of each trajectory and averaged over
//!    the M trajectories of the minibatch ([`clipped_loss`]).
//!
//! An iteration is `epochs × minibatches` steps of the one training loop ([`crate::train`]); it
//! only logs, checkpoints and stops at iteration starts ([`Objective::boundary`]), and each
//! iteration's random numbers come from streams indexed by the iteration, so resuming replays
//! nothing. The entropy regulariser of Table A13 is 0, so there is none.

use crate::env::Status;
use crate::seed::Stream;
use crate::tensor::{Tape, Var};
use crate::train::{Objective, Scalars, Trainable};
use anyhow::Result;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// The episodes of iteration i (the environment's initial states and the policy's noise).
pub const COLLECT: Stream = Stream::new("rl", "collect");
/// The minibatch order of iteration i, epoch k.
pub const SHUFFLE: Stream = Stream::new("rl", "shuffle");
/// Round r of the episodes drawn under one seed (rounds of `rl.rollout_batch` episodes).
pub const ROUND: Stream = Stream::new("rl", "round");
/// The initial states of a round's episodes.
pub const EPISODES: Stream = Stream::new("rl", "episodes");

/// δ of the advantage's denominator (C.5.2: "e.g. 10⁻³").
pub const ADVANTAGE_DELTA: f32 = 1e-3;

/// How one episode ended, whatever the method.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outcome {
    /// Σ_t r_t (the grid: 1 on success, else 0).
    pub ret: f32,
    pub status: Status,
    /// Raw environment steps.
    pub raw_steps: usize,
    /// Decisions of the policy: abstract steps (internal RL) or raw steps (raw-action RL).
    pub decisions: usize,
}

/// A method's half of the trainer: what its policy is, how it plays, and ln π of what it did.
pub trait Agent {
    /// The parameters RL trains.
    type Model: Trainable;
    /// What one episode's decisions were (the policy's inputs and its actions).
    type Episode;

    /// Plays `n` fresh episodes with the model as it is, every random draw from `seed`.
    fn collect(
        &mut self,
        model: &Self::Model,
        n: usize,
        seed: u64,
    ) -> Result<Vec<(Self::Episode, Outcome)>>;

    /// ln π(a_k | ·) of every decision of `episodes` on the tape, `[M, K]` for the longest K
    /// (entries past an episode's decisions are padding).
    fn log_prob(&self, model: &Self::Model, t: &mut Tape, episodes: &[&Self::Episode]) -> Var;

    /// The policy's entropy per decision (nats), where it does not depend on the state.
    fn entropy(&self, model: &Self::Model) -> Option<f32>;
}

/// `n` episodes played in rounds of at most `batch` by `round(size, seed)`, round r seeded
/// `ROUND(seed, r)`.
pub fn in_rounds<E>(
    n: usize,
    batch: usize,
    seed: u64,
    mut round: impl FnMut(usize, u64) -> Result<Vec<(E, Outcome)>>,
) -> Result<Vec<(E, Outcome)>> {
    let mut out = Vec::with_capacity(n);
    let mut r = 0u64;
    while out.len() < n {
        let b = (n - out.len()).min(batch.max(1));
        out.extend(round(b, ROUND.seed(seed, &[r]))?);
        r += 1;
    }
    Ok(out)
}

/// A_τ = (R(τ) − R̄) / (σ_R + δ) per trajectory (Eq. 10's advantage, population σ).
pub fn advantages(returns: &[f32]) -> Vec<f32> {
    let n = returns.len().max(1) as f32;
    let mean = returns.iter().sum::<f32>() / n;
    let var = returns.iter().map(|r| (r - mean) * (r - mean)).sum::<f32>() / n;
    returns
        .iter()
        .map(|r| (r - mean) / (var.sqrt() + ADVANTAGE_DELTA))
        .collect()
}

/// The clipped objective of one minibatch on the tape, and what it measured.
pub struct Clipped {
    /// −J (minimised by the loop).
    pub loss: Var,
    /// J itself (its value, including the clipped terms).
    pub objective: f32,
    /// Fraction of decisions whose ratio lies outside [1 − ε, 1 + ε].
    pub clip_fraction: f32,
    /// Mean of (ρ − 1) − ln ρ over the decisions: an estimate of KL(π_old ‖ π) ≥ 0.
    pub approx_kl: f32,
}

/// −J of Eq. 10 for `logp [M, K]` on the tape: `old [M·K]` ln π_old, `adv [M]` one advantage per
/// trajectory, `valid [M·K]` 1 for a real decision. The gradient of min(ρA, clip(ρ)A) is ρA∇ln π
/// where the unclipped term is the smaller and 0 where the clipped one is, so the loss is
/// −(1/M) Σ m ρ A with m that indicator (fixed from ρ's value) and ρ = exp(ln π − ln π_old) on
/// the tape.
pub fn clipped_loss(
    t: &mut Tape,
    logp: Var,
    old: &[f32],
    adv: &[f32],
    valid: &[f32],
    eps: f32,
) -> Clipped {
    let shape = t.shape(logp);
    let (m, k) = (shape.dim(0), shape.dim(1));
    assert_eq!(
        old.len(),
        m * k,
        "clipped_loss: {} old values for [{m}, {k}]",
        old.len()
    );
    let old_v = t.input(old, [m, k]);
    let diff = t.sub(logp, old_v);
    let ratio = t.exp(diff);
    let rho = t.value(ratio).to_vec();
    let (mut weights, mut objective, mut clipped, mut kl, mut n) =
        (vec![0.0; m * k], 0.0, 0usize, 0.0, 0usize);
    for i in 0..m * k {
        if valid[i] == 0.0 {
            continue;
        }
        let a = adv[i / k];
        let (r, rc) = (rho[i], rho[i].clamp(1.0 - eps, 1.0 + eps));
        let unclipped_is_min = r * a <= rc * a;
        weights[i] = if unclipped_is_min { -a / m as f32 } else { 0.0 };
        objective += (r * a).min(rc * a);
        clipped += (r != rc) as usize;
        kl += (r - 1.0) - r.ln();
        n += 1;
    }
    let w = t.input(&weights, [m, k]);
    let terms = t.mul(ratio, w);
    let loss = t.sum(terms);
    let n = n.max(1) as f32;
    Clipped {
        loss,
        objective: objective / m.max(1) as f32,
        clip_fraction: clipped as f32 / n,
        approx_kl: kl / n,
    }
}

/// PPO's settings (the `rl` section's keys).
#[derive(Clone, Copy, Debug)]
pub struct Settings {
    /// Episodes per iteration.
    pub batch: usize,
    /// Passes over each iteration's episodes.
    pub epochs: usize,
    /// Minibatches per pass.
    pub minibatches: usize,
    /// ε.
    pub clip: f32,
    pub seed: u64,
}

impl Settings {
    /// Optimiser steps per iteration.
    pub fn steps_per_iteration(&self) -> usize {
        self.epochs * self.minibatches
    }
}

/// What one iteration's rollouts measured (logged with the loop's metrics line).
#[derive(Clone, Debug, Default)]
pub struct Iteration {
    /// Episodes collected so far, these included.
    pub episodes: usize,
    pub success: f32,
    pub mean_return: f32,
    pub mean_decisions: f32,
    pub mean_raw_steps: f32,
    /// Fraction of episodes per failure kind (the environment's names), then `truncated`.
    pub failures: Vec<(&'static str, f32)>,
    pub entropy: Option<f32>,
}

/// The PPO objective on the one training loop: a step's batch is the indices of one minibatch of
/// the current iteration's episodes.
pub struct Ppo<A: Agent> {
    pub agent: A,
    pub settings: Settings,
    /// The environment's failure kinds, for the log.
    pub failure_kinds: &'static [&'static str],
    episodes: Vec<A::Episode>,
    outcomes: Vec<Outcome>,
    old: Vec<Vec<f32>>,
    adv: Vec<f32>,
    /// The last iteration's rollouts.
    pub last: Iteration,
}

impl<A: Agent> Ppo<A> {
    pub fn new(agent: A, settings: Settings, failure_kinds: &'static [&'static str]) -> Self {
        Ppo {
            agent,
            settings,
            failure_kinds,
            episodes: vec![],
            outcomes: vec![],
            old: vec![],
            adv: vec![],
            last: Iteration::default(),
        }
    }

    /// Collects iteration `iteration`'s episodes with `model` (π_old), their ln π_old and
    /// advantages.
    pub fn collect(&mut self, model: &A::Model, iteration: usize) -> Result<()> {
        let s = self.settings;
        let played =
            self.agent
                .collect(model, s.batch, COLLECT.seed(s.seed, &[iteration as u64]))?;
        let (episodes, outcomes): (Vec<_>, Vec<_>) = played.into_iter().unzip();
        self.episodes = episodes;
        self.outcomes = outcomes;
        self.old = (0..self.episodes.len())
            .collect::<Vec<_>>()
            .chunks(64)
            .flat_map(|rows| self.log_prob_rows(model, rows))
            .collect();
        let returns: Vec<f32> = self.outcomes.iter().map(|o| o.ret).collect();
        self.adv = advantages(&returns);
        self.last = self.measure((iteration + 1) * s.batch, model);
        Ok(())
    }

    /// ln π of each decision of the episodes `rows` without a gradient, one vector per episode.
    fn log_prob_rows(&self, model: &A::Model, rows: &[usize]) -> Vec<Vec<f32>> {
        let mut t = Tape::new(model.store());
        t.set_grad_enabled(false);
        let eps: Vec<&A::Episode> = rows.iter().map(|&r| &self.episodes[r]).collect();
        let logp = self.agent.log_prob(model, &mut t, &eps);
        let k = t.shape(logp).dim(1);
        let v = t.value(logp);
        rows.iter()
            .enumerate()
            .map(|(i, &r)| v[i * k..i * k + self.outcomes[r].decisions].to_vec())
            .collect()
    }

    fn measure(&self, episodes: usize, model: &A::Model) -> Iteration {
        let n = self.outcomes.len().max(1) as f32;
        let mean = |f: &dyn Fn(&Outcome) -> f32| self.outcomes.iter().map(f).sum::<f32>() / n;
        let mut failures: Vec<(&'static str, f32)> = self
            .failure_kinds
            .iter()
            .map(|&k| (k, mean(&|o| (o.status == Status::Failed(k)) as u8 as f32)))
            .collect();
        failures.push((
            "truncated",
            mean(&|o| matches!(o.status, Status::Truncated | Status::Running) as u8 as f32),
        ));
        Iteration {
            episodes,
            success: mean(&|o| (o.status == Status::Success) as u8 as f32),
            mean_return: mean(&|o| o.ret),
            mean_decisions: mean(&|o| o.decisions as f32),
            mean_raw_steps: mean(&|o| o.raw_steps as f32),
            failures,
            entropy: self.agent.entropy(model),
        }
    }
}

impl<A: Agent> Objective<A::Model> for Ppo<A> {
    type Batch = Vec<usize>;

    fn batch(&mut self, model: &A::Model, step: usize) -> Result<Vec<usize>> {
        let s = self.settings;
        let (iteration, within) = (
            step / s.steps_per_iteration(),
            step % s.steps_per_iteration(),
        );
        if within == 0 {
            self.collect(model, iteration)?;
        }
        anyhow::ensure!(
            !self.episodes.is_empty(),
            "step {step} is inside iteration {iteration}, whose episodes were never collected \
             (a fit may only start at an iteration's first step)"
        );
        let (epoch, part) = (within / s.minibatches, within % s.minibatches);
        let mut order: Vec<usize> = (0..self.episodes.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(
            SHUFFLE.seed(s.seed, &[iteration as u64, epoch as u64]),
        ));
        // Part p of an even split: sizes differ by at most one, and none is empty.
        let n = order.len();
        Ok(order[part * n / s.minibatches..(part + 1) * n / s.minibatches].to_vec())
    }

    /// Every stream is indexed by the iteration, and resumption starts at an iteration's first
    /// step (where the episodes are collected afresh): nothing to replay.
    fn skip(&mut self, _step: usize) {}

    fn boundary(&self, step: usize) -> bool {
        step.is_multiple_of(self.settings.steps_per_iteration())
    }

    fn progress(&self) -> Scalars {
        let l = &self.last;
        let mut out: Scalars = vec![
            ("episodes", l.episodes as f32),
            ("success", l.success),
            ("mean_return", l.mean_return),
            ("abstract_steps", l.mean_decisions),
            ("raw_steps", l.mean_raw_steps),
        ];
        out.extend(l.entropy.map(|h| ("entropy", h)));
        out.extend(l.failures.iter().copied());
        out
    }

    fn loss(
        &self,
        model: &A::Model,
        t: &mut Tape,
        rows: &Vec<usize>,
        _step: usize,
    ) -> (Var, Scalars) {
        let eps: Vec<&A::Episode> = rows.iter().map(|&r| &self.episodes[r]).collect();
        let logp = self.agent.log_prob(model, t, &eps);
        let k = t.shape(logp).dim(1);
        let (mut old, mut valid) = (vec![0.0; rows.len() * k], vec![0.0; rows.len() * k]);
        for (i, &r) in rows.iter().enumerate() {
            let o = &self.old[r];
            old[i * k..i * k + o.len()].copy_from_slice(o);
            valid[i * k..i * k + o.len()].fill(1.0);
        }
        let adv: Vec<f32> = rows.iter().map(|&r| self.adv[r]).collect();
        let c = clipped_loss(t, logp, &old, &adv, &valid, self.settings.clip);
        (
            c.loss,
            vec![
                ("objective", c.objective),
                ("clip_fraction", c.clip_fraction),
                ("approx_kl", c.approx_kl),
            ],
        )
    }
}
