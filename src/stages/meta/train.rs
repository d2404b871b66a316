//! Training the metacontroller on D* (Eq. 3 / Eq. 9) on the one training loop
//! ([`crate::train`]).
//!
//! Loss per batch: the action NLL plus α times the KL of every step's posterior to N(0, I), both
//! averaged over real steps; the KL is not weighted by β (App. E.1); `meta.obs_weight` (λ, 0 in
//! Table A9) adds the observation NLL through a base trained with an observation head. α follows
//! the KL warm-up ([`kl_ramp`]).

use super::model::{MetaOutput, Metacontroller, Noise};
use super::{BaseMode, MetaConfig};
use crate::data::Dataset;
use crate::data::batch::{Minibatches, SeqBatch};
use crate::job::JobContext;
use crate::stages::Config;
use crate::stages::base::BaseModel;

use crate::tensor::{ParamStore, Tape, Var};
use crate::train::{Objective, Scalars, Schedule, Trainable, fit};
use anyhow::{Result, bail};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::Path;

/// The base model with a metacontroller attached at `meta.layer`.
#[derive(Clone)]
pub struct MetaModel {
    pub base: BaseModel,
    pub meta: Metacontroller,
}

/// The scalar parts of one batch's loss.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct MetaParts {
    pub nll: f32,
    /// Observation NLL per step (0 when the base has no observation head).
    pub obs: f32,
    pub kl: f32,
}

impl MetaModel {
    /// Attaches a fresh metacontroller to `base`. Frozen mode freezes every base parameter;
    /// co-training leaves them trainable.
    pub fn new(config: &Config, mut base: BaseModel) -> Result<MetaModel> {
        if config.meta.obs_weight > 0.0 && base.cfg.obs_weight == 0.0 {
            bail!(
                "meta.obs_weight = {} needs a base model with an observation head: train the \
                 base with base.obs_weight > 0, or set meta.obs_weight = 0",
                config.meta.obs_weight
            );
        }
        let frozen = config.meta.base == BaseMode::Frozen;
        let ids: Vec<_> = base.store.iter().map(|(id, _)| id).collect();
        for id in ids {
            base.store.set_frozen(id, frozen);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(super::INIT.seed(config.meta.seed, &[]));
        let width = base.width();
        let meta = Metacontroller::new(&mut base.store, &config.meta, width, &mut rng)?;
        Ok(MetaModel { base, meta })
    }

    /// Logits through the controlled model and the metacontroller's outputs.
    pub fn forward(&self, t: &mut Tape, batch: &SeqBatch, noise: &Noise) -> (Var, MetaOutput) {
        let (e, out) = self.residuals(t, batch, noise);
        let logits = self.base.net.head(t, *e.last().expect("e_0 at least"));
        (logits, out)
    }

    /// The controlled model's residual streams e_0 … e_L (e_l at `meta.layer` is ê_l, the
    /// metacontroller's write) and the metacontroller's outputs.
    pub fn residuals(
        &self,
        t: &mut Tape,
        batch: &SeqBatch,
        noise: &Noise,
    ) -> (Vec<Var>, MetaOutput) {
        let last: Vec<usize> = batch.lengths().iter().map(|&n| n.max(1) - 1).collect();
        let x = self.base.inputs(t, batch);
        let mut out = None;
        let e = self.base.residuals_with(t, x, self.meta.cfg.layer, |t, e| {
            let o = self.meta.forward(t, e, &last, noise);
            let e_hat = o.e_hat;
            out = Some(o);
            e_hat
        });
        (e, out.expect("the intervention ran"))
    }

    /// Eq. 3 per real step: NLL + λ obs NLL + α KL (α = `kl_weight`, which the warm-up varies).
    pub fn loss(
        &self,
        t: &mut Tape,
        batch: &SeqBatch,
        noise: &Noise,
        kl_weight: f32,
    ) -> (Var, MetaParts, MetaOutput) {
        let (logits, out) = self.forward(t, batch, noise);
        let (nll, parts) = self
            .base
            .loss_weighted(t, logits, batch, self.meta.cfg.obs_weight);
        let kl = t.kl_std_normal(out.mu, out.logvar);
        let mask = t.input(&batch.mask, [batch.batch, batch.steps]);
        let kl = t.mul(kl, mask);
        let kl = t.sum(kl);
        let kl = t.scale(kl, 1.0 / batch.real_steps().max(1) as f32);
        let parts = MetaParts {
            nll: parts.action_nll,
            obs: parts.obs_nll,
            kl: t.value(kl)[0],
        };
        let weighted = t.scale(kl, kl_weight);
        (t.add(nll, weighted), parts, out)
    }
}

impl Trainable for MetaModel {
    fn store(&self) -> &ParamStore {
        &self.base.store
    }
    fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.base.store
    }
}

/// Eq. 3 on minibatches of D*'s training trajectories, with fresh noise every step.
pub struct SelfSupervised<'a> {
    batches: Minibatches<'a>,
    noise: ChaCha8Rng,
    cfg: &'a MetaConfig,
}

impl<'a> SelfSupervised<'a> {
    /// Minibatches of `data`'s trajectories `train` for `model`, seeded by `meta.seed`.
    pub fn new(
        config: &'a Config,
        model: &MetaModel,
        data: &'a Dataset,
        train: Vec<usize>,
    ) -> SelfSupervised<'a> {
        let c = &config.meta;
        SelfSupervised {
            batches: Minibatches::new(
                data,
                model.base.input.clone(),
                train,
                c.batch,
                super::BATCHES.seed(c.seed, &[]),
            ),
            noise: ChaCha8Rng::seed_from_u64(super::NOISE.seed(c.seed, &[])),
            cfg: c,
        }
    }
}

impl Objective<MetaModel> for SelfSupervised<'_> {
    type Batch = (SeqBatch, Noise);

    fn batch(&mut self, _model: &MetaModel, _step: usize) -> Result<Self::Batch> {
        let c = self.cfg;
        let batch = self.batches.next_batch();
        let noise = Noise::draw(batch.batch, batch.steps, c.n_z, c.gumbel, &mut self.noise);
        Ok((batch, noise))
    }

    fn skip(&mut self, _step: usize) {
        let c = self.cfg;
        let (b, steps) = self.batches.skip();
        Noise::draw(b, steps, c.n_z, c.gumbel, &mut self.noise);
    }

    fn shard(&self, (batch, noise): &Self::Batch, n: usize) -> Option<Vec<(Self::Batch, f32)>> {
        let cut = |rows: Vec<usize>| {
            let part = batch.gather(&rows);
            let noise = noise.gather(&rows, batch.steps, part.steps);
            (part, noise)
        };
        Some(
            batch
                .shards(n)
                .into_iter()
                .map(|(rows, w)| (cut(rows), w))
                .collect(),
        )
    }

    fn loss(
        &self,
        model: &MetaModel,
        t: &mut Tape,
        (batch, noise): &Self::Batch,
        step: usize,
    ) -> (Var, Scalars) {
        let alpha = self.cfg.kl_weight * kl_ramp(step, self.cfg.kl_warmup);
        let (loss, parts, _) = model.loss(t, batch, noise, alpha as f32);
        (
            loss,
            vec![("nll", parts.nll), ("obs", parts.obs), ("kl", parts.kl)],
        )
    }
}

/// Self-supervised training on the trajectories `train` of D*, checkpointed in `dir`; returns the
/// last batch's loss parts.
pub fn train(
    config: &Config,
    model: &mut MetaModel,
    data: &Dataset,
    train: Vec<usize>,
    dir: Option<&Path>,
    job: &JobContext,
) -> Result<MetaParts> {
    let c = &config.meta;
    let mut objective = SelfSupervised::new(config, model, data, train);
    let schedule = Schedule {
        shards: c.shards,
        log_every: LOG_EVERY,
        diverged_hint: "lower meta.lr",
        ..Schedule::new("meta", c.steps, c.lr, c.weight_decay)
    };
    let done = fit(model, &mut objective, &schedule, dir, job)?;
    Ok(MetaParts {
        nll: done.last("nll"),
        obs: done.last("obs"),
        kl: done.last("kl"),
    })
}

/// Steps between the metrics lines and checkpoints of a metacontroller fit.
const LOG_EVERY: usize = 100;

/// The KL weight's factor at `step` with warm-up `w`: 0 for w steps, then linear to 1 over w.
pub fn kl_ramp(step: usize, w: usize) -> f64 {
    if w == 0 {
        return 1.0;
    }
    (step.saturating_sub(w) as f64 / w as f64).min(1.0)
}
