//! The internal-RL environment (Algorithms 1–2, App. C.5): the frozen base model and the
//! metacontroller's switching unit, history GRU and hypernetwork decoder become part of the
//! environment, whose actions are codes z ∈ R^{n_z} and whose observations are the residual
//! stream e_{t,l} at the controlled layer.
//!
//! Per raw step t of each running episode, in this order (the order of the metacontroller's
//! training forward, with β thresholded):
//! 1. e_t = lower blocks (0..l) on o_t, extending their key/value caches;
//! 2. β_t = σ(f_switch(e_t, h_{t−1}, z_{t−1})), with β_1 ≡ 1 (the first step always switches);
//!    h_t = GRU(e_t, h_{t−1});
//! 3. if H(β_t − threshold) = 1 (β_t ≥ threshold), the abstract step that was running ends here
//!    and the policy chooses z_t from e_t; otherwise z_t = z_{t−1};
//! 4. ê_t = e_t + U(z_t) e_t with U = up(z) · down(z) (Eq. 11; the factors are decoded once per
//!    new code), the upper blocks (l..L) on ê_t sample a_t, and the real environment steps.
//!
//! So an abstract step is one code held from a switch to the next switch, the episode's end or
//! T, and it always spans at least one raw step (the switch is read after the step). Every cache
//! and recurrent state carries across abstract steps. The `B` episodes advance in lockstep, one
//! raw step at a time; [`InternalEnv::step`] returns as soon as some running episode needs a new
//! code, and only those episodes' codes are read. Nothing is allocated per raw step: the tape-free
//! incremental path of the base model, and reused buffers.

use super::Evaluation;
use super::policy::GaussianPolicy;
use super::ppo::{Agent, EPISODES, Outcome, ROUND, in_rounds};
use crate::env::{Actions, Environment, Episodes, Status, Task};
use crate::eval::Tally;
use crate::nn::StepState;
use crate::seed::Stream;
use crate::stages::base::BaseModel;
use crate::stages::base::policy::choose_actions;
use crate::stages::meta::model::{RowScratch, Steering};
use crate::tensor::{Tape, Var};
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The raw actions sampled from the base model's head.
pub const ACTIONS: Stream = Stream::new("rl", "actions");
/// The policy's Gaussian noise on z.
pub const CODES: Stream = Stream::new("rl", "codes");

/// One abstract step that ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ended {
    pub slot: usize,
    /// Σ r over its raw steps.
    pub reward: f32,
    /// Its raw steps (≥ 1).
    pub raw_steps: usize,
    /// It ended with the episode.
    pub done: bool,
}

/// `B` episodes of the environment seen through the base model and a metacontroller.
pub struct InternalEnv<'a> {
    base: &'a BaseModel,
    meta: &'a Steering,
    tasks: Vec<Task>,
    threshold: f32,
    greedy: bool,
    env: Option<Box<dyn Environment>>,
    st: StepState,
    rng: ChaCha8Rng,
    /// e_{t,l} of the current step `[B, d]`, before control.
    e: Vec<f32>,
    /// ê, then the upper blocks' residual `[B, d]`.
    work: Vec<f32>,
    /// The history GRU's state `[B, n_h]`.
    h: Vec<f32>,
    /// The code in force `[B, n_z]`.
    z: Vec<f32>,
    /// Its decoded factors `[B, d·r]`, `[B, r·d]`.
    up: Vec<f32>,
    down: Vec<f32>,
    beta: Vec<f32>,
    pending: Vec<bool>,
    active: Vec<bool>,
    spans: Spans,
    inputs: Vec<f32>,
    logits: Vec<f32>,
    actions: Actions,
    prev: Actions,
    has_prev: Vec<bool>,
    /// Compact rows of the slots being decoded.
    slots: Vec<usize>,
    zc: Vec<f32>,
    upc: Vec<f32>,
    downc: Vec<f32>,
    scratch: RowScratch,
    lockstep: usize,
}

/// The running abstract step of each episode, and those that ended in the current call.
#[derive(Default)]
struct Spans {
    reward: Vec<f32>,
    raw: Vec<usize>,
    ended: Vec<Ended>,
}

impl Spans {
    /// Ends episode `slot`'s running abstract step (with the episode, if `done`).
    fn end(&mut self, slot: usize, done: bool) {
        self.ended.push(Ended {
            slot,
            reward: self.reward[slot],
            raw_steps: self.raw[slot],
            done,
        });
        self.reward[slot] = 0.0;
        self.raw[slot] = 0;
    }
}

impl<'a> InternalEnv<'a> {
    /// The environment of `tasks` through `base` steered by `meta` (a metacontroller's or
    /// CompILE's steering, whose parameters are in `base.store`); an abstract step ends where β ≥ `threshold`; raw actions are sampled from
    /// the head, or its arg max with `greedy`.
    pub fn new(
        base: &'a BaseModel,
        meta: &'a Steering,
        tasks: Vec<Task>,
        threshold: f32,
        greedy: bool,
    ) -> Self {
        let space = base.action_space();
        InternalEnv {
            base,
            meta,
            tasks,
            threshold,
            greedy,
            env: None,
            st: base.net.begin(0),
            rng: ChaCha8Rng::seed_from_u64(0),
            e: vec![],
            work: vec![],
            h: vec![],
            z: vec![],
            up: vec![],
            down: vec![],
            beta: vec![],
            pending: vec![],
            active: vec![],
            spans: Spans::default(),
            inputs: vec![],
            logits: vec![],
            actions: Actions::zeros(space, 0),
            prev: Actions::zeros(space, 0),
            has_prev: vec![],
            slots: vec![],
            zc: vec![],
            upc: vec![],
            downc: vec![],
            scratch: RowScratch::default(),
            lockstep: 0,
        }
    }

    /// Code size n_z.
    pub fn n_z(&self) -> usize {
        self.meta.spec.n_z
    }

    /// Residual width n_e.
    pub fn width(&self) -> usize {
        self.base.width()
    }

    /// Starts `batch` fresh episodes (Algorithm 2): every state reset, e_1 computed from the
    /// first observation, and every episode waiting for its first code (β_1 ≡ 1). `episodes` is
    /// the environment's seed (its [`Episodes::seed`]), `actions` the raw actions' seed.
    pub fn reset(&mut self, batch: usize, episodes: u64, actions: u64) -> Result<()> {
        let (b, d, m) = (batch, self.width(), &self.meta.spec);
        let rules = &self.base.input.rules;
        self.env = Some(rules.make(&Episodes {
            tasks: self.tasks.clone(),
            batch: b,
            seed: episodes,
            task_agnostic: false,
            encoding: self.base.input.encoding,
        })?);
        self.rng = ChaCha8Rng::seed_from_u64(actions);
        if self.pending.len() != b {
            let space = self.base.action_space();
            self.st = self.base.net.begin(b);
            self.e = vec![0.0; b * d];
            self.work = vec![0.0; b * d];
            self.h = vec![0.0; b * m.n_h];
            self.z = vec![0.0; b * m.n_z];
            self.up = vec![0.0; b * d * m.rank];
            self.down = vec![0.0; b * m.rank * d];
            self.beta = vec![0.0; b];
            self.spans.reward = vec![0.0; b];
            self.spans.raw = vec![0; b];
            self.inputs = vec![0.0; b * self.base.input.dim()];
            self.logits = vec![0.0; b * self.base.net.cfg.classes];
            self.actions = Actions::zeros(space, b);
            self.prev = Actions::zeros(space, b);
        }
        self.st.reset();
        self.h.fill(0.0);
        self.z.fill(0.0);
        self.spans.reward.fill(0.0);
        self.spans.raw.fill(0);
        self.has_prev = vec![false; b];
        self.active = vec![true; b];
        self.pending = vec![true; b];
        self.lower();
        self.meta
            .history_rows(&self.base.store, &mut self.h, &self.e);
        Ok(())
    }

    /// e_{t,l} `[B, d]`: what the policy observes.
    pub fn observation(&self) -> &[f32] {
        &self.e
    }

    /// The episodes that wait for a new code.
    pub fn pending(&self) -> &[bool] {
        &self.pending
    }

    /// Whether every episode has ended.
    pub fn finished(&self) -> bool {
        !self.active.iter().any(|&a| a)
    }

    /// The real environment (its episodes' status and subgoals).
    pub fn inner(&self) -> &dyn Environment {
        self.env.as_deref().expect("reset before use")
    }

    /// Raw steps taken by the whole batch since the environment was made (each advances every
    /// episode, running or not: the cost unit of lockstep stepping).
    pub fn lockstep_steps(&self) -> usize {
        self.lockstep
    }

    /// The last β of each episode.
    pub fn beta(&self) -> &[f32] {
        &self.beta
    }

    /// Algorithm 1 for every episode at once: the pending episodes take their rows of
    /// `codes [B, n_z]` (the others keep theirs); then raw steps until some running episode's
    /// switch fires or every episode has ended. Returns the abstract steps that ended.
    pub fn step(&mut self, codes: &[f32]) -> &[Ended] {
        let (d, n_z) = (self.width(), self.n_z());
        let dr = d * self.meta.spec.rank;
        let store = &self.base.store;
        self.spans.ended.clear();
        self.slots.clear();
        self.slots
            .extend((0..self.pending.len()).filter(|&i| self.pending[i] && self.active[i]));
        if !self.slots.is_empty() {
            self.zc.clear();
            for &i in &self.slots {
                self.z[i * n_z..(i + 1) * n_z].copy_from_slice(&codes[i * n_z..(i + 1) * n_z]);
                self.zc.extend_from_slice(&codes[i * n_z..(i + 1) * n_z]);
            }
            let p = self.slots.len();
            self.upc.resize(p * dr, 0.0);
            self.downc.resize(p * dr, 0.0);
            self.meta.decode_rows(
                store,
                &self.zc,
                &mut self.scratch,
                &mut self.upc,
                &mut self.downc,
            );
            for (k, &i) in self.slots.iter().enumerate() {
                self.up[i * dr..(i + 1) * dr].copy_from_slice(&self.upc[k * dr..(k + 1) * dr]);
                self.down[i * dr..(i + 1) * dr].copy_from_slice(&self.downc[k * dr..(k + 1) * dr]);
            }
        }
        self.pending.fill(false);
        let (net, layers, l) = (&self.base.net, self.base.layers(), self.meta.spec.layer);
        loop {
            self.work.copy_from_slice(&self.e);
            self.meta
                .control_rows(&self.up, &self.down, &mut self.scratch, &mut self.work);
            net.step_blocks(store, &mut self.st, &mut self.work, l, layers);
            net.step_head(store, &mut self.st, &self.work, &mut self.logits);
            choose_actions(
                self.base,
                &self.logits,
                &self.active,
                self.greedy,
                &mut self.rng,
                &mut self.actions,
            );
            let env = self.env.as_mut().expect("reset before step");
            let infos = env.step(&self.actions);
            self.lockstep += 1;
            for (i, info) in infos.iter().enumerate() {
                if !self.active[i] {
                    continue;
                }
                self.spans.reward[i] += info.reward;
                self.spans.raw[i] += 1;
                self.prev.copy_slot(&self.actions, i);
                self.has_prev[i] = true;
                if info.done {
                    self.active[i] = false;
                    self.spans.end(i, true);
                }
            }
            if self.finished() {
                return &self.spans.ended;
            }
            self.lower();
            self.meta.switch_rows(
                store,
                (&self.e, &self.h, &self.z),
                &mut self.scratch,
                &mut self.beta,
            );
            self.meta.history_rows(store, &mut self.h, &self.e);
            for i in 0..self.active.len() {
                if self.active[i] && self.beta[i] >= self.threshold {
                    self.pending[i] = true;
                    self.spans.end(i, false);
                }
            }
            if self.pending.iter().any(|&p| p) {
                return &self.spans.ended;
            }
        }
    }

    /// e_{t,l} of every episode from its current observation (and previous action).
    fn lower(&mut self) {
        let env = self.env.as_deref().expect("reset before use");
        let input = &self.base.input;
        let dim = input.dim();
        for i in 0..self.active.len() {
            let row = &mut self.inputs[i * dim..(i + 1) * dim];
            input.write_live(env, i, self.has_prev[i].then_some(&self.prev), row);
        }
        let (net, store) = (&self.base.net, &self.base.store);
        net.step_embed(store, &self.st, &self.inputs, &mut self.e);
        net.step_blocks(store, &mut self.st, &mut self.e, 0, self.meta.spec.layer);
    }
}

/// One episode's decisions: the residual the policy read and the code it chose, per abstract
/// step.
#[derive(Clone, Debug, Default)]
pub struct Decisions {
    /// `[K, d]`.
    pub e: Vec<f32>,
    /// `[K, n_z]`.
    pub z: Vec<f32>,
}

/// Internal RL's half of the trainer: the policy chooses codes in an [`InternalEnv`].
pub struct InternalAgent<'a> {
    pub env: InternalEnv<'a>,
    /// Episodes stepped together.
    pub rollout_batch: usize,
    /// Choose the policy's mean code instead of sampling (evaluation).
    pub greedy: bool,
}

impl InternalAgent<'_> {
    /// Plays one round of `batch` episodes; the environment keeps their final states.
    pub fn play_round(
        &mut self,
        policy: &GaussianPolicy,
        batch: usize,
        seed: u64,
    ) -> Result<Vec<(Decisions, Outcome)>> {
        self.play(policy, batch, EPISODES.seed(seed, &[]), seed)
    }

    /// [`InternalAgent::play_round`] on the layouts of the environment seed `layouts` (its
    /// [`crate::env::Episodes::seed`]), the noise drawn from `seed`.
    pub fn play(
        &mut self,
        policy: &GaussianPolicy,
        batch: usize,
        layouts: u64,
        seed: u64,
    ) -> Result<Vec<(Decisions, Outcome)>> {
        let (d, n_z, hp) = (self.env.width(), self.env.n_z(), policy.hidden);
        self.env.reset(batch, layouts, ACTIONS.seed(seed, &[]))?;
        let mut noise = ChaCha8Rng::seed_from_u64(CODES.seed(seed, &[]));
        let std = policy.std();
        let mut hidden = vec![0.0; batch * hp];
        let mut codes = vec![0.0; batch * n_z];
        let mut out: Vec<(Decisions, Outcome)> = (0..batch)
            .map(|_| {
                (
                    Decisions::default(),
                    Outcome {
                        ret: 0.0,
                        status: Status::Running,
                        raw_steps: 0,
                        decisions: 0,
                    },
                )
            })
            .collect();
        let (mut ec, mut hc, mut mean) = (vec![], vec![], vec![]);
        while !self.env.finished() {
            let slots: Vec<usize> = (0..batch).filter(|&i| self.env.pending()[i]).collect();
            ec.clear();
            hc.clear();
            for &i in &slots {
                ec.extend_from_slice(&self.env.observation()[i * d..(i + 1) * d]);
                hc.extend_from_slice(&hidden[i * hp..(i + 1) * hp]);
            }
            mean.resize(slots.len() * n_z, 0.0);
            policy.step(&mut hc, &ec, &mut mean);
            for (k, &i) in slots.iter().enumerate() {
                hidden[i * hp..(i + 1) * hp].copy_from_slice(&hc[k * hp..(k + 1) * hp]);
                let z = &mut codes[i * n_z..(i + 1) * n_z];
                for (j, zj) in z.iter_mut().enumerate() {
                    let eps = if self.greedy {
                        0.0
                    } else {
                        crate::tensor::params::normal(&mut noise)
                    };
                    *zj = mean[k * n_z + j] + std[j] * eps;
                }
                let (dec, o) = &mut out[i];
                dec.e.extend_from_slice(&ec[k * d..(k + 1) * d]);
                dec.z.extend_from_slice(z);
                o.decisions += 1;
            }
            for ended in self.env.step(&codes) {
                let o = &mut out[ended.slot].1;
                o.ret += ended.reward;
                o.raw_steps += ended.raw_steps;
            }
        }
        for (i, (_, o)) in out.iter_mut().enumerate() {
            o.status = self.env.inner().status(i);
        }
        Ok(out)
    }

    /// Success, failures and subgoal progress of `episodes` fresh episodes (in rounds of
    /// `rollout_batch`), and the mean abstract steps per episode. The layouts are those
    /// [`crate::eval::rollout`] draws under the seed `layouts` (so other methods' evaluations
    /// can be paired with this one); the noise comes from `seed`.
    pub fn evaluate(
        &mut self,
        policy: &GaussianPolicy,
        episodes: usize,
        layouts: u64,
        seed: u64,
    ) -> Result<Evaluation> {
        let mut tally = Tally::new(self.env.base.input.rules.failure_kinds());
        let (mut round, mut left, mut decisions) = (0u64, episodes, 0usize);
        while left > 0 {
            let b = left.min(self.rollout_batch);
            let played = self.play(
                policy,
                b,
                crate::eval::ROUND.seed(layouts, &[round]),
                ROUND.seed(seed, &[round]),
            )?;
            decisions += played.iter().map(|(_, o)| o.decisions).sum::<usize>();
            for i in 0..b {
                tally.add(self.env.inner(), i)?;
            }
            left -= b;
            round += 1;
        }
        Ok(Evaluation {
            stats: tally.finish(),
            decisions_per_episode: decisions as f64 / episodes.max(1) as f64,
        })
    }
}

impl Agent for InternalAgent<'_> {
    type Model = GaussianPolicy;
    type Episode = Decisions;

    fn collect(
        &mut self,
        policy: &GaussianPolicy,
        n: usize,
        seed: u64,
    ) -> Result<Vec<(Decisions, Outcome)>> {
        in_rounds(n, self.rollout_batch, seed, |b, s| {
            self.play_round(policy, b, s)
        })
    }

    fn log_prob(&self, policy: &GaussianPolicy, t: &mut Tape, episodes: &[&Decisions]) -> Var {
        let (d, n_z) = (policy.width, policy.n_z);
        let m = episodes.len();
        let k = episodes
            .iter()
            .map(|e| e.z.len() / n_z)
            .max()
            .unwrap_or(0)
            .max(1);
        let (mut e, mut z) = (vec![0.0; m * k * d], vec![0.0; m * k * n_z]);
        for (i, ep) in episodes.iter().enumerate() {
            e[i * k * d..i * k * d + ep.e.len()].copy_from_slice(&ep.e);
            z[i * k * n_z..i * k * n_z + ep.z.len()].copy_from_slice(&ep.z);
        }
        let e = t.input(&e, [m, k, d]);
        let z = t.input(&z, [m, k, n_z]);
        policy.log_prob(t, e, z)
    }

    fn entropy(&self, policy: &GaussianPolicy) -> Option<f32> {
        Some(policy.entropy())
    }
}
