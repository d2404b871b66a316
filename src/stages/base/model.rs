//! The base autoregressive model (Eq. 5, Tables A4, A16) with residual-stream access: run the
//! lower blocks to get e_l, apply any per-timestep function, run the upper blocks.
//!
//! The network is [`crate::nn::Transformer`], a causal pre-norm transformer with T5
//! relative-position attention biases. Its input at step t is built by [`InputSpec`]
//! (observation, optionally the previous action). Its head predicts the action — logits over the
//! environment's discrete actions, or a mean and log-variance per dimension of continuous ones —
//! and, when λ = `base.obs_weight` > 0, the next-observation target: on the grid the layout is
//! static within an episode, so p(o_{t+1} | o_{1:t}) is exactly a categorical over the agent's
//! next cell (our answer to docs/paper.md, Q6).

use super::BaseConfig;
use crate::data::batch::{ActionTargets, InputSpec, SeqBatch};
use crate::env::{ActionSpace, EnvConfig, Rules};
use crate::nn::{Transformer, TransformerConfig};
use crate::tensor::{ParamStore, Tape, Unary, Var};
use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::sync::Arc;

/// Name of the weights file in a base job's folder.
pub const WEIGHTS: &str = "base.safetensors";

/// The base model: network, parameters, and the input layout it was trained on.
#[derive(Clone)]
pub struct BaseModel {
    pub net: Transformer,
    pub store: ParamStore,
    pub input: InputSpec,
    pub cfg: BaseConfig,
}

/// The scalar parts of the loss of one batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossParts {
    /// −ln p(a_t | ·) per real step.
    pub action_nll: f32,
    /// −ln p(o_{t+1} | ·) per real step (0 when λ = 0).
    pub obs_nll: f32,
    /// Fraction of real steps whose arg-max action is the expert's (discrete actions only).
    pub action_acc: Option<f32>,
}

impl BaseModel {
    /// A freshly initialised model of the environment `env` (seeded by `cfg.seed`).
    pub fn new(env: &EnvConfig, cfg: &BaseConfig) -> Result<BaseModel> {
        BaseModel::for_rules(env.rules(), cfg)
    }

    /// A freshly initialised model of any environment: its observation size, action head and
    /// horizon come from `rules`.
    pub fn for_rules(rules: Arc<dyn Rules>, cfg: &BaseConfig) -> Result<BaseModel> {
        let next_obs = if cfg.obs_weight > 0.0 {
            rules.next_obs_classes()
        } else {
            0
        };
        let input = InputSpec::new(rules, cfg.obs, cfg.prev_action);
        let tcfg = TransformerConfig {
            obs: input.dim(),
            d: cfg.width,
            layers: cfg.layers,
            heads: cfg.heads,
            mlp_mult: cfg.mlp / cfg.width,
            classes: input.rules.action_space().head_dim() + next_obs,
            max_len: input.rules.max_steps(),
            rel_buckets: cfg.rel_buckets,
            abs_pos: cfg.abs_pos,
            init_scale: cfg.init_scale as f32,
            act: Unary::Relu,
        };
        let mut store = ParamStore::new();
        let mut rng = ChaCha8Rng::seed_from_u64(super::INIT.seed(cfg.seed, &[]));
        let net = Transformer::new(&mut store, tcfg, &mut rng)?;
        Ok(BaseModel {
            net,
            store,
            input,
            cfg: cfg.clone(),
        })
    }

    /// Number of blocks L; residual layers are 0 (the embedding) ..= L.
    pub fn layers(&self) -> usize {
        self.cfg.layers
    }

    /// Residual width n_e.
    pub fn width(&self) -> usize {
        self.cfg.width
    }

    /// The inputs of a batch as a tape leaf `[B, T, input]`.
    pub fn inputs(&self, t: &mut Tape, batch: &SeqBatch) -> Var {
        t.input(&batch.inputs, [batch.batch, batch.steps, batch.input_dim])
    }

    /// Logits `[B, T, classes]`, with `intervene` applied to the residual stream e_l after block
    /// `layer` (layer 0: after the embedding) before the upper blocks see it.
    pub fn forward_with(
        &self,
        t: &mut Tape,
        x: Var,
        layer: usize,
        intervene: impl FnOnce(&mut Tape, Var) -> Var,
    ) -> Var {
        let e = self.residuals_with(t, x, layer, intervene);
        self.net.head(t, *e.last().expect("e_0 at least"))
    }

    /// Logits of the unmodified model.
    pub fn forward(&self, t: &mut Tape, x: Var) -> Var {
        self.forward_with(t, x, 0, |_, e| e)
    }

    /// The residual streams e_0 … e_L, each `[B, T, width]`.
    pub fn residuals(&self, t: &mut Tape, x: Var) -> Vec<Var> {
        self.residuals_with(t, x, 0, |_, e| e)
    }

    /// The residual streams e_0 … e_L of the model with `intervene` applied at `layer`: e_l is
    /// the intervention's output, and e_0 … e_{l−1} (and the e_l it reads) are the unmodified
    /// model's. Layer L is the last block's output, which the final layer norm and the head
    /// read (docs/architecture.md, "Controlled layer").
    pub fn residuals_with(
        &self,
        t: &mut Tape,
        x: Var,
        layer: usize,
        intervene: impl FnOnce(&mut Tape, Var) -> Var,
    ) -> Vec<Var> {
        assert!(
            layer <= self.layers(),
            "layer {layer} of a {}-block model",
            self.layers()
        );
        let mut e = self.net.embed(t, x);
        let mut out = Vec::with_capacity(self.layers() + 1);
        let mut intervene = Some(intervene);
        for l in 0..=self.layers() {
            if l > 0 {
                e = self.net.blocks(t, e, l - 1, l);
            }
            if l == layer {
                e = intervene.take().expect("one layer")(t, e);
            }
            out.push(e);
        }
        out
    }

    /// Eq. 5 on a batch: the scalar loss −ln p(a_t|·) − λ ln p(o_{t+1}|·) averaged over real
    /// steps (λ = `base.obs_weight`), and its parts as numbers.
    pub fn loss(&self, t: &mut Tape, logits: Var, batch: &SeqBatch) -> (Var, LossParts) {
        self.loss_weighted(t, logits, batch, self.cfg.obs_weight)
    }

    /// [`BaseModel::loss`] with the observation term weighted by `obs_weight` instead (the
    /// metacontroller's λ of Eq. 3); the term is left out at 0.
    pub fn loss_weighted(
        &self,
        t: &mut Tape,
        logits: Var,
        batch: &SeqBatch,
        obs_weight: f64,
    ) -> (Var, LossParts) {
        let classes = t.shape(logits).last();
        let head = self.action_space().head_dim();
        let action_head = t.slice(logits, 2, 0, head);
        let (nll, action_acc) = self.action_nll(t, action_head, batch);
        let mut parts = LossParts {
            action_nll: t.value(nll)[0],
            action_acc,
            obs_nll: 0.0,
        };
        if classes == head {
            return (nll, parts);
        }
        let obs_head = t.slice(logits, 2, head, classes - head);
        let next: Vec<u32> = batch.next_obs.iter().map(|&c| c as u32).collect();
        let obs = t.cross_entropy(obs_head, &next, Some(&batch.mask));
        parts.obs_nll = t.value(obs)[0];
        if obs_weight == 0.0 {
            return (nll, parts);
        }
        let weighted = t.scale(obs, obs_weight as f32);
        (t.add(nll, weighted), parts)
    }

    /// −ln p(a_t | ·) averaged over real steps, from the action head `[B, T, head]`: a softmax
    /// over logits (and the arg-max accuracy) for discrete actions, a diagonal Gaussian with the
    /// head's mean and log-variance for continuous ones (Eq. 5).
    fn action_nll(&self, t: &mut Tape, head: Var, batch: &SeqBatch) -> (Var, Option<f32>) {
        match (&batch.actions, self.action_space()) {
            (ActionTargets::Classes(actions), ActionSpace::Discrete(n)) => {
                let targets: Vec<u32> = actions.iter().map(|&a| a as u32).collect();
                let nll = t.cross_entropy(head, &targets, Some(&batch.mask));
                let acc = accuracy(t.value(head), actions, &batch.mask, n);
                (nll, Some(acc))
            }
            (ActionTargets::Vectors { dim, values }, ActionSpace::Continuous(n)) => {
                assert_eq!(*dim, n, "action targets of {dim} dimensions for {n}");
                let mean = t.slice(head, 2, 0, n);
                let logvar = t.slice(head, 2, n, n);
                let x = t.input(values, [batch.batch, batch.steps, n]);
                let ll = t.gaussian_loglik(x, mean, logvar);
                let mask = t.input(&batch.mask, [batch.batch, batch.steps]);
                let ll = t.mul(ll, mask);
                let ll = t.sum(ll);
                let nll = t.scale(ll, -1.0 / batch.real_steps().max(1) as f32);
                (nll, None)
            }
            (targets, space) => panic!("{space:?} model given targets {targets:?}"),
        }
    }

    /// ln p(a_t | ·) of every step, `[N, T]`, from logits `[N, T, classes]` whose N = k·B rows
    /// are k stacked copies of `batch`'s sequences (each copy scored against the batch's
    /// actions; padding included, for the caller to mask).
    pub fn step_loglik(&self, t: &mut Tape, logits: Var, batch: &SeqBatch) -> Var {
        let s = t.shape(logits);
        let copies = s.dim(0) / batch.batch.max(1);
        let head = self.action_space().head_dim();
        let head = t.slice(logits, 2, 0, head);
        match (&batch.actions, self.action_space()) {
            (ActionTargets::Classes(actions), ActionSpace::Discrete(_)) => {
                let targets: Vec<u32> = (0..copies)
                    .flat_map(|_| actions.iter().map(|&a| a as u32))
                    .collect();
                t.log_prob(head, &targets)
            }
            (ActionTargets::Vectors { dim, values }, ActionSpace::Continuous(n)) => {
                assert_eq!(*dim, n, "action targets of {dim} dimensions for {n}");
                let mean = t.slice(head, 2, 0, n);
                let logvar = t.slice(head, 2, n, n);
                let x: Vec<f32> = (0..copies).flat_map(|_| values.iter().copied()).collect();
                let x = t.input(&x, [s.dim(0), batch.steps, n]);
                t.gaussian_loglik(x, mean, logvar)
            }
            (targets, space) => panic!("{space:?} model given targets {targets:?}"),
        }
    }

    /// The environment's actions (what the action head predicts).
    pub fn action_space(&self) -> ActionSpace {
        self.input.rules.action_space()
    }

    /// Saves the weights as safetensors.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::tensor::io::save(&self.store, path)
            .with_context(|| format!("saving the base model to {}", path.display()))
    }

    /// Loads weights saved by [`BaseModel::save`] into a model of the same configuration.
    pub fn load(env: &EnvConfig, cfg: &BaseConfig, path: &Path) -> Result<BaseModel> {
        let mut m = BaseModel::new(env, cfg)?;
        crate::tensor::io::load(&mut m.store, path)
            .with_context(|| format!("loading the base model from {}", path.display()))?;
        Ok(m)
    }
}

/// Fraction of masked rows of `logits [N, classes]` whose arg max is the target.
pub fn accuracy(logits: &[f32], targets: &[usize], mask: &[f32], classes: usize) -> f32 {
    let (mut hit, mut n) = (0.0, 0.0);
    for ((row, &y), &m) in logits.chunks(classes).zip(targets).zip(mask) {
        if m > 0.0 {
            hit += (argmax(row) == y) as u8 as f32;
            n += 1.0;
        }
    }
    if n > 0.0 { hit / n } else { 0.0 }
}

/// Index of the largest element (the first on ties).
pub fn argmax(row: &[f32]) -> usize {
    row.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |(bi, bv), (i, &v)| {
            if v > bv { (i, v) } else { (bi, bv) }
        })
        .0
}
