//! Pretraining the base model on D (Eq. 5) on the one training loop ([`crate::train`]): AdamW
//! at a constant learning rate, validation NLL on a held-out split every `base.eval_every`
//! steps, early stopping on it, the best weights kept, resumption from the last checkpoint.
//!
//! Run folder, besides the loop's files: `base.safetensors`, the model later stages load (the
//! weights of the best validation NLL).

use super::{BaseModel, LossParts, WEIGHTS};
use crate::data::Dataset;
use crate::data::batch::{Minibatches, SeqBatch, split};
use crate::job::JobContext;
use crate::stages::Config;
use crate::tensor::{ParamStore, Tape, Var};
use crate::train::{Objective, Scalars, Schedule, Trainable, fit};
use anyhow::Result;
use serde::Serialize;

/// What training reports.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    pub steps: usize,
    pub best_step: usize,
    /// Held-out action NLL and accuracy; absent when nothing is held out (`base.val_fraction`
    /// = 0), never a 0 computed over nothing.
    pub val_nll: Option<f32>,
    pub val_acc: Option<f32>,
    pub early_stopped: bool,
    pub seconds: f64,
    pub steps_per_s: f64,
    pub parameters: usize,
}

impl Trainable for BaseModel {
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }
}

/// The logits of a batch through some forward pass of the base model: the plain model, or the
/// model under an intervention (the supervised controllers).
pub trait Forward: Fn(&BaseModel, &mut Tape, &SeqBatch) -> Var {}
impl<F: Fn(&BaseModel, &mut Tape, &SeqBatch) -> Var> Forward for F {}

/// The plain model's logits.
pub fn plain(model: &BaseModel, t: &mut Tape, batch: &SeqBatch) -> Var {
    let x = model.inputs(t, batch);
    model.forward(t, x)
}

/// Imitating the demonstrations (Eq. 5): the NLL of each minibatch's actions (plus λ times that
/// of its next observations) through `forward`, validated on held-out batches when there are any.
pub struct Imitation<'a, F> {
    batches: Minibatches<'a>,
    forward: F,
    /// The held-out trajectories. Their batches are built when validated, not kept: the one-hot
    /// inputs take 8.8 KB per position (egocentric), gigabytes for a large held-out set.
    val: Vec<usize>,
}

impl<'a, F: Forward> Imitation<'a, F> {
    /// Training on `batches` through `forward`, validated on the trajectories `val` in batches
    /// of the same size (empty: no validation).
    pub fn new(batches: Minibatches<'a>, forward: F, val: Vec<usize>) -> Self {
        Imitation {
            batches,
            forward,
            val,
        }
    }

    /// The loss parts on the held-out batches.
    fn validation(&self, model: &BaseModel) -> LossParts {
        evaluate(model, self.batches.batches_of(&self.val), &self.forward)
    }
}

impl<F: Forward> Objective<BaseModel> for Imitation<'_, F> {
    type Batch = SeqBatch;

    fn batch(&mut self, _model: &BaseModel, _step: usize) -> anyhow::Result<SeqBatch> {
        Ok(self.batches.next_batch())
    }

    fn skip(&mut self, _step: usize) {
        self.batches.skip();
    }

    fn shard(&self, batch: &SeqBatch, n: usize) -> Option<Vec<(SeqBatch, f32)>> {
        let shards = batch.shards(n).into_iter();
        Some(shards.map(|(rows, w)| (batch.gather(&rows), w)).collect())
    }

    fn loss(&self, model: &BaseModel, t: &mut Tape, batch: &SeqBatch, _: usize) -> (Var, Scalars) {
        let logits = (self.forward)(model, t, batch);
        let (loss, parts) = model.loss(t, logits, batch);
        let mut scalars = vec![("nll", parts.action_nll)];
        scalars.extend(parts.action_acc.map(|a| ("acc", a)));
        (loss, scalars)
    }

    fn validate(&self, model: &BaseModel) -> Option<(Scalars, f32)> {
        if self.val.is_empty() {
            return None;
        }
        let v = self.validation(model);
        let mut scalars = vec![("nll", v.action_nll)];
        scalars.extend(v.action_acc.map(|a| ("acc", a)));
        scalars.push(("obs_nll", v.obs_nll));
        Some((scalars, v.action_nll))
    }
}

/// Trains a fresh base model on `data` (D) in the job's folder, resuming from a checkpoint there.
pub fn train(
    config: &Config,
    data: &Dataset,
    job: &JobContext,
) -> Result<(BaseModel, TrainSummary)> {
    let mut model = BaseModel::new(&config.env, &config.base)?;
    let summary = fit_model(&mut model, data, job)?;
    Ok((model, summary))
}

/// The fit of an existing model (so tests can hand it a poisoned one); writes `base.safetensors`.
pub fn fit_model(model: &mut BaseModel, data: &Dataset, job: &JobContext) -> Result<TrainSummary> {
    let cfg = model.cfg.clone();
    let (train_idx, val_idx) = split(
        data.trajectories.len(),
        cfg.val_fraction,
        super::SPLIT.seed(cfg.seed, &[]),
    );
    let batches = Minibatches::new(
        data,
        model.input.clone(),
        train_idx,
        cfg.batch,
        super::BATCHES.seed(cfg.seed, &[]),
    );
    let mut objective = Imitation::new(batches, plain, val_idx);
    let schedule = Schedule {
        shards: cfg.shards,
        grad_clip: cfg.grad_clip,
        log_every: cfg.eval_every,
        patience: cfg.patience,
        keep_best: true,
        warmup: cfg.lr_warmup,
        decay: cfg.lr_decay,
        diverged_hint: "lower base.lr or set base.grad_clip",
        ..Schedule::new("base", cfg.steps, cfg.lr, cfg.weight_decay)
    };
    let done = fit(model, &mut objective, &schedule, Some(&job.dir), job)?;
    crate::fsio::write_atomic(
        &job.dir.join(WEIGHTS),
        &crate::tensor::io::to_bytes(&model.store)?,
    )?;
    let held_out = !objective.val.is_empty();
    let val = objective.validation(model);
    Ok(TrainSummary {
        steps: done.steps,
        best_step: done.best_step,
        val_nll: held_out.then_some(val.action_nll),
        val_acc: val.action_acc.filter(|_| held_out),
        early_stopped: done.early_stopped,
        seconds: done.seconds,
        steps_per_s: done.steps_per_s,
        parameters: model.store.numel(),
    })
}

/// Mean loss parts over `batches` through `forward`, weighted by real steps, without recording
/// gradients.
pub fn evaluate(
    model: &BaseModel,
    batches: impl IntoIterator<Item = SeqBatch>,
    forward: &impl Forward,
) -> LossParts {
    let (mut sum, mut acc, mut n) = (LossParts::default(), None::<f32>, 0.0);
    for b in batches {
        let mut t = Tape::new(&model.store);
        t.set_grad_enabled(false);
        let logits = forward(model, &mut t, &b);
        let (_, p) = model.loss(&mut t, logits, &b);
        let w = b.real_steps() as f32;
        sum.action_nll += p.action_nll * w;
        sum.obs_nll += p.obs_nll * w;
        if let Some(a) = p.action_acc {
            *acc.get_or_insert(0.0) += a * w;
        }
        n += w;
    }
    if n > 0.0 {
        sum.action_nll /= n;
        sum.obs_nll /= n;
        acc = acc.map(|a| a / n);
    }
    sum.action_acc = acc;
    sum
}
