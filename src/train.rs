//! The one training loop every stage fits its parameters with: batches, AdamW, gradient clipping,
//! a metrics line (and validation) every `log_every` steps, `metrics.jsonl`, checkpoints with
//! exact resumption, early stopping, the best weights, a progress bar, and Ctrl-C.
//!
//! A stage supplies an [`Objective`]: the batch of each step (drawing every random number the step
//! uses), the loss of a batch on the tape, and optionally a held-out evaluation. The loop owns
//! everything else, so a new stage gets checkpoints and resumption without writing them.
//!
//! Run folder (when the fit has one): `metrics.jsonl`, one JSON line per log step (`step`,
//! `train_NAME` means over the steps since the last line, `val_NAME`, `grad_norm`,
//! `steps_per_s`); `checkpoint/` (weights, optimiser moments, `state.json`; replaced whole, so one
//! complete checkpoint exists at every instant); `best.safetensors` (the weights of the best
//! validation score, with `keep_best`). A fit that finds a checkpoint resumes from it: the weights
//! and moments are loaded and the objective's streams are replayed to the checkpoint's step, so a
//! resumed fit ends with the same weights as one that was never interrupted.

use crate::job::JobContext;
use crate::tensor::{AdamW, Grads, ParamStore, Tape, Var, clip_grad_norm, io};
use anyhow::{Context, Result, bail};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// Named numbers of one step or one evaluation, in a fixed order (the log's columns).
pub type Scalars = Vec<(&'static str, f32)>;

/// Something with parameters to fit.
pub trait Trainable {
    /// The parameters (frozen ones are read but never updated).
    fn store(&self) -> &ParamStore;
    /// The parameters, to update.
    fn store_mut(&mut self) -> &mut ParamStore;
}

/// A stage's half of a fit.
pub trait Objective<M: Trainable> {
    /// What one optimiser step consumes.
    type Batch: Sync;

    /// The batch of step `step` (0-based), drawn with the model as it is now (an on-policy
    /// objective collects episodes with it). It draws every random number the step uses; an error
    /// (an episode that cannot be played) ends the fit.
    fn batch(&mut self, model: &M, step: usize) -> Result<Self::Batch>;

    /// Advances the objective's streams past step `step` as [`Objective::batch`] would, without
    /// building the batch: resumption replays every finished step, so that the streams continue
    /// exactly where they stopped.
    fn skip(&mut self, step: usize);

    /// Whether the loop may log, checkpoint or stop before step `step`. An objective whose batches
    /// span several steps (a PPO iteration: episodes collected once, then several minibatch
    /// updates) is only resumable at the start of such a span.
    fn boundary(&self, _step: usize) -> bool {
        true
    }

    /// Numbers of the objective's own progress (episodes seen, the last rollouts' success),
    /// logged as they are at each log step.
    fn progress(&self) -> Scalars {
        vec![]
    }

    /// `batch` cut into at most `n` shards, each with its weight in the loss: the weights sum to
    /// 1 and the batch's loss is the weighted sum of its shards' losses (a mean over sequences or
    /// steps splits so; a loss with batch-wide statistics does not). The loop then takes each
    /// shard's gradient on its own tape, in parallel, and sums them in shard order
    /// ([`Schedule::shards`]). `None` (the default): the objective's loss does not split.
    fn shard(&self, _batch: &Self::Batch, _n: usize) -> Option<Vec<(Self::Batch, f32)>> {
        None
    }

    /// The scalar loss of `batch` on the tape, and the numbers to log for it.
    fn loss(&self, model: &M, t: &mut Tape, batch: &Self::Batch, step: usize) -> (Var, Scalars);

    /// A held-out evaluation at each log step: its numbers and the score to minimise (early
    /// stopping, `keep_best`). `None`: the objective has no held-out data.
    fn validate(&self, _model: &M) -> Option<(Scalars, f32)> {
        None
    }
}

/// How the learning rate moves after its warm-up ([`Schedule::lr_at`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrDecay {
    /// `lr` until the last step.
    Constant,
    /// From `lr` down towards 0 at the last step along a half cosine (SGDR without restarts).
    Cosine,
}

/// How one fit runs.
#[derive(Clone, Debug)]
pub struct Schedule {
    /// Names the fit in the progress bar and in errors (`base`, `control l=2`).
    pub label: String,
    /// Shards of each batch ([`Objective::shard`]), their gradients taken in parallel: a fixed
    /// number, not the thread count, so the numbers do not depend on the threads a job is given
    /// (docs/architecture.md, "Shards"). 1: one tape per step.
    pub shards: usize,
    /// Optimiser steps.
    pub steps: usize,
    /// AdamW learning rate (the peak, with a warm-up or a decay).
    pub lr: f64,
    /// Steps of linear warm-up from 0 to `lr` (0: none).
    pub warmup: usize,
    /// The learning rate after the warm-up.
    pub decay: LrDecay,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// Clip the gradient's global norm to this (0: no clipping; the norm is logged either way).
    pub grad_clip: f64,
    /// A metrics line, validation and checkpoint every this many steps, and after the last.
    pub log_every: usize,
    /// Stop after this many validations without a better score (0: never stop early).
    pub patience: usize,
    /// End with the weights of the best validation score rather than the last.
    pub keep_best: bool,
    /// What the divergence error suggests (`lower base.lr or set base.grad_clip`).
    pub diverged_hint: &'static str,
}

impl Schedule {
    /// `steps` of AdamW at a constant `lr` and `weight_decay`, without clipping, early stopping
    /// or best weights, logging once at the end; fields can be set on the result.
    pub fn new(label: impl Into<String>, steps: usize, lr: f64, weight_decay: f64) -> Schedule {
        Schedule {
            label: label.into(),
            shards: 1,
            steps,
            lr,
            warmup: 0,
            decay: LrDecay::Constant,
            weight_decay,
            grad_clip: 0.0,
            log_every: steps,
            patience: 0,
            keep_best: false,
            diverged_hint: "lower the learning rate",
        }
    }

    /// The learning rate of step `step` (counted from 0): `lr · (step + 1) / warmup` during the
    /// warm-up, then `lr`, or under [`LrDecay::Cosine`] `lr · (1 + cos(π p)) / 2` with p the
    /// fraction of the steps after the warm-up already done. A function of the step alone, so a
    /// resumed fit continues on the same curve.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        match self.decay {
            LrDecay::Constant => self.lr,
            LrDecay::Cosine => {
                let span = self.steps.saturating_sub(self.warmup).max(1);
                let p = (step - self.warmup) as f64 / span as f64;
                0.5 * self.lr * (1.0 + (std::f64::consts::PI * p).cos())
            }
        }
    }
}

/// What a fit did.
#[derive(Clone, Debug)]
pub struct Fit {
    /// Optimiser steps done in all (across resumptions).
    pub steps: usize,
    /// The step of the best validation score (the last log step without validation).
    pub best_step: usize,
    /// Stopped by `patience`.
    pub early_stopped: bool,
    /// Wall time of this call.
    pub seconds: f64,
    /// Steps per second in this call.
    pub steps_per_s: f64,
    /// The numbers of the last step's batch.
    pub last: Vec<(String, f32)>,
}

impl Fit {
    /// The last step's value of `name` (NaN if the objective never logged it).
    pub fn last(&self, name: &str) -> f32 {
        self.last
            .iter()
            .find(|(n, _)| *n == name)
            .map_or(f32::NAN, |&(_, v)| v)
    }
}

/// Where a fit stands; `checkpoint/state.json`. Numbers are stored as their bits ([`Bits`]), so a
/// non-finite one (a NaN accuracy over nothing, an infinite observation NLL) cannot make the
/// file unreadable and every value resumes exactly.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
struct State {
    step: usize,
    best_score: Option<Bits>,
    best_step: usize,
    stale: usize,
    early_stopped: bool,
    /// Sums of each logged number over the steps since the last log line, and their count.
    window: Vec<(String, Bits)>,
    window_norm: Bits,
    window_steps: usize,
    last: Vec<(String, Bits)>,
}

/// An `f32` written as its bit pattern.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(transparent)]
struct Bits(u32);

impl Bits {
    fn get(self) -> f32 {
        f32::from_bits(self.0)
    }
}

impl From<f32> for Bits {
    fn from(v: f32) -> Bits {
        Bits(v.to_bits())
    }
}

/// Fits `model` to `objective` under `schedule`; with a `dir`, logs, checkpoints and resumes there.
pub fn fit<M: Trainable + Send + Sync, O: Objective<M> + Send + Sync>(
    model: &mut M,
    objective: &mut O,
    schedule: &Schedule,
    dir: Option<&Path>,
    job: &JobContext,
) -> Result<Fit> {
    let s = schedule;
    let mut adam = AdamW::new(s.lr as f32, s.weight_decay as f32);
    let mut state = State::default();
    if let Some(dir) = dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let ckpt = dir.join("checkpoint");
        recover_checkpoint(&ckpt)?;
        if ckpt.join("state.json").exists() {
            state = resume(model.store_mut(), &mut adam, &ckpt)?;
            for step in 0..state.step {
                objective.skip(step);
            }
        }
        trim_log(&dir.join("metrics.jsonl"), state.step)?;
    }
    anyhow::ensure!(
        objective.boundary(s.steps),
        "{}: {} steps end inside a span of the objective's steps (an RL iteration); the last \
         step must end one",
        s.label,
        s.steps
    );
    let pb = crate::progress::bar(s.steps as u64, &s.label);
    pb.set_position(state.step as u64);
    let start = Instant::now();
    let first = state.step;
    let max_norm = if s.grad_clip > 0.0 {
        s.grad_clip as f32
    } else {
        f32::INFINITY
    };
    while state.step < s.steps && !state.early_stopped {
        if job.stopping() && objective.boundary(state.step) {
            if let Some(dir) = dir {
                checkpoint(model.store(), &adam, &state, &dir.join("checkpoint"))?;
            }
            return Err(Stopped {
                label: s.label.clone(),
                step: state.step,
                steps: s.steps,
                resumable: dir.is_some(),
            }
            .into());
        }
        // The step runs in a pool of the job's current thread grant (which may have grown).
        let (parts, norm) = job.in_pool(|| -> Result<_> {
            let batch = objective.batch(model, state.step)?;
            let step = state.step;
            let (value, mut grads, parts) =
                step_gradient(model, &*objective, &batch, s.shards, step)?;
            if !value.is_finite() {
                bail!(
                    "{} training diverged: the loss is {value} at step {step}; {}",
                    s.label,
                    s.diverged_hint
                );
            }
            // At an infinite bound clipping only measures the norm.
            let norm = clip_grad_norm(&mut grads, max_norm);
            if !norm.is_finite() {
                bail!(
                    "{} training diverged: the gradient norm is {norm} at step {}; {}",
                    s.label,
                    state.step,
                    s.diverged_hint
                );
            }
            adam.lr = s.lr_at(state.step) as f32;
            adam.step(model.store_mut(), &grads);
            Ok((parts, norm))
        })?;
        state.step += 1;
        accumulate(&mut state, &parts, norm);
        pb.inc(1);
        pb.set_message(
            parts
                .iter()
                .map(|(n, v)| format!("{n} {v:.3}"))
                .collect::<Vec<_>>()
                .join(" "),
        );
        let logs = state.step.is_multiple_of(s.log_every.max(1)) || state.step == s.steps;
        if logs && objective.boundary(state.step) {
            let rate = (state.step - first) as f64 / start.elapsed().as_secs_f64();
            log_step(model, objective, s, dir, &mut state, rate)?;
            if let Some(dir) = dir {
                checkpoint(model.store(), &adam, &state, &dir.join("checkpoint"))?;
            }
        }
    }
    pb.finish_and_clear();
    let best = dir.map(|d| d.join("best.safetensors"));
    if let Some(best) = best.filter(|b| s.keep_best && b.exists()) {
        io::load(model.store_mut(), &best)?;
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(Fit {
        steps: state.step,
        best_step: state.best_step,
        early_stopped: state.early_stopped,
        seconds,
        steps_per_s: (state.step - first) as f64 / seconds.max(1e-9),
        last: state
            .last
            .iter()
            .map(|(n, v)| (n.clone(), v.get()))
            .collect(),
    })
}

/// The loss value, the gradients and the logged numbers of step `step`'s `batch`, in `shards`
/// shards when the objective splits it ([`Objective::shard`]; 1: one tape). No gradients when
/// the loss is not finite.
pub fn step_gradient<M: Trainable + Sync, O: Objective<M> + Sync>(
    model: &M,
    objective: &O,
    batch: &O::Batch,
    shards: usize,
    step: usize,
) -> Result<(f32, Grads, Scalars)> {
    match (shards > 1)
        .then(|| objective.shard(batch, shards))
        .flatten()
    {
        None => gradient(model, objective, batch, None, step),
        Some(each) => {
            let each: Vec<_> = each
                .par_iter()
                .map(|(b, w)| gradient(model, objective, b, Some(*w), step))
                .collect::<Result<_>>()?;
            Ok(sum_shards(each))
        }
    }
}

/// The loss value, the gradients and the logged numbers of `batch`, the loss scaled by the
/// shard's `weight` when it is one of several.
fn gradient<M: Trainable, O: Objective<M>>(
    model: &M,
    objective: &O,
    batch: &O::Batch,
    weight: Option<f32>,
    step: usize,
) -> Result<(f32, Grads, Scalars)> {
    let mut t = Tape::new(model.store());
    let (mut loss, mut parts) = objective.loss(model, &mut t, batch, step);
    if let Some(w) = weight {
        loss = t.scale(loss, w);
        parts.iter_mut().for_each(|(_, v)| *v *= w);
    }
    let value = t.value(loss)[0];
    if !value.is_finite() {
        // Not differentiated: the caller reports the divergence.
        return Ok((value, Grads::default(), parts));
    }
    Ok((value, t.backward(loss)?, parts))
}

/// The sum of the shards' weighted losses, gradients and numbers, in shard order (so the same for
/// any thread count).
fn sum_shards(each: Vec<(f32, Grads, Scalars)>) -> (f32, Grads, Scalars) {
    let mut each = each.into_iter();
    let (mut value, mut grads, mut parts) = each.next().expect("at least one shard");
    for (v, g, p) in each {
        value += v;
        grads.add(g);
        for ((_, a), (_, b)) in parts.iter_mut().zip(p) {
            *a += b;
        }
    }
    (value, grads, parts)
}

/// The error of a fit stopped on request (Ctrl-C, SIGTERM); the sweep keeps the job's folder
/// when this is why the job ended.
#[derive(Debug)]
pub struct Stopped {
    label: String,
    step: usize,
    steps: usize,
    resumable: bool,
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: stopped at step {} of {}; ",
            self.label, self.step, self.steps
        )?;
        f.write_str(if self.resumable {
            "run the same command again to resume"
        } else {
            "it has no checkpoints and starts over when run again"
        })
    }
}

impl std::error::Error for Stopped {}

/// Whether `e` (or an error it wraps) is a [`Stopped`].
pub fn is_stopped(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<Stopped>())
}

/// Adds one step's numbers to the window of the next log line, by name.
fn accumulate(state: &mut State, parts: &Scalars, grad_norm: f32) {
    for &(name, v) in parts {
        match state.window.iter_mut().find(|(n, _)| n == name) {
            Some((_, sum)) => *sum = (sum.get() + v).into(),
            None => state.window.push((name.to_string(), v.into())),
        }
    }
    state.window_norm = (state.window_norm.get() + grad_norm).into();
    state.window_steps += 1;
    state.last = parts
        .iter()
        .map(|&(n, v)| (n.to_string(), v.into()))
        .collect();
}

/// The log step: validation, the metrics line, the best weights and the early-stopping count.
fn log_step<M: Trainable, O: Objective<M>>(
    model: &M,
    objective: &O,
    s: &Schedule,
    dir: Option<&Path>,
    state: &mut State,
    steps_per_s: f64,
) -> Result<()> {
    let val = objective.validate(model);
    let n = state.window_steps.max(1) as f32;
    let mut line = vec![("step".to_string(), state.step.to_string())];
    for (name, sum) in &state.window {
        line.push((format!("train_{name}"), json(sum.get() / n)));
    }
    for (name, v) in val.iter().flat_map(|(scalars, _)| scalars) {
        line.push((format!("val_{name}"), json(*v)));
    }
    for (name, v) in objective.progress() {
        line.push((name.to_string(), json(v)));
    }
    line.push(("grad_norm".into(), json(state.window_norm.get() / n)));
    line.push(("steps_per_s".into(), steps_per_s.to_string()));
    state.window.clear();
    state.window_norm = Bits::default();
    state.window_steps = 0;
    if let Some(dir) = dir {
        let text: Vec<String> = line
            .iter()
            .map(|(k, v)| format!("{}:{v}", json(k.as_str())))
            .collect();
        append_line(
            &dir.join("metrics.jsonl"),
            &format!("{{{}}}", text.join(",")),
        )?;
    }
    match val {
        Some((_, score)) if state.best_score.is_none_or(|b| score < b.get()) => {
            state.best_score = Some(score.into());
            state.best_step = state.step;
            state.stale = 0;
            if let (true, Some(dir)) = (s.keep_best, dir) {
                crate::fsio::write_atomic(
                    &dir.join("best.safetensors"),
                    &io::to_bytes(model.store())?,
                )?;
            }
        }
        Some(_) => state.stale += 1,
        None => state.best_step = state.step,
    }
    state.early_stopped = s.patience > 0 && state.stale >= s.patience;
    Ok(())
}

fn json(v: impl Serialize) -> String {
    serde_json::to_string(&v).expect("numbers and strings serialise")
}

fn append_line(path: &Path, line: &str) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    writeln!(f, "{line}").with_context(|| format!("cannot write {}", path.display()))
}

/// Keeps the lines of a metrics log up to `step` (those of a resumed checkpoint), dropping the
/// lines a killed run wrote after it; at step 0 the log starts over.
fn trim_log(path: &Path, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            let at = serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64());
            at.is_some_and(|at| at as usize <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    crate::fsio::write_atomic(path, kept.as_bytes())
}

/// A checkpoint whose swap was interrupted (killed between moving the old one aside and the new
/// one into place) is restored from the old one, which is complete.
fn recover_checkpoint(dir: &Path) -> Result<()> {
    let old = dir.with_extension("old");
    if !dir.join("state.json").exists() && old.join("state.json").exists() {
        if dir.exists() {
            std::fs::remove_dir_all(dir)?;
        }
        std::fs::rename(&old, dir)
            .with_context(|| format!("cannot restore {} from {}", dir.display(), old.display()))?;
    }
    Ok(())
}

fn checkpoint(store: &ParamStore, adam: &AdamW, state: &State, dir: &Path) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    std::fs::write(tmp.join("weights.safetensors"), io::to_bytes(store)?)?;
    std::fs::write(
        tmp.join("optimizer.safetensors"),
        adam.state_to_bytes(store)?,
    )?;
    std::fs::write(tmp.join("state.json"), serde_json::to_string_pretty(state)?)?;
    // Swap the complete new checkpoint in: at every instant one complete checkpoint exists.
    let old = dir.with_extension("old");
    if dir.exists() {
        std::fs::rename(dir, &old)?;
    }
    std::fs::rename(&tmp, dir)?;
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    Ok(())
}

fn resume(store: &mut ParamStore, adam: &mut AdamW, dir: &Path) -> Result<State> {
    let ctx = || format!("resuming from the checkpoint in {}", dir.display());
    let state: State =
        serde_json::from_str(&std::fs::read_to_string(dir.join("state.json")).with_context(ctx)?)
            .with_context(ctx)?;
    io::load(store, &dir.join("weights.safetensors")).with_context(ctx)?;
    let moments = dir.join("optimizer.safetensors");
    adam.load_state(
        store,
        &std::fs::read(&moments).with_context(|| format!("cannot read {}", moments.display()))?,
    )
    .with_context(|| format!("loading {}", moments.display()))
    .with_context(ctx)?;
    Ok(state)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::ParamId;

    #[test]
    fn the_learning_rate_warms_up_linearly_then_follows_its_decay() {
        let s = Schedule {
            warmup: 4,
            ..Schedule::new("s", 104, 0.1, 0.0)
        };
        let lr: Vec<f64> = (0..104).map(|i| s.lr_at(i)).collect();
        for (i, &x) in lr[..4].iter().enumerate() {
            assert!(
                (x - 0.1 * (i + 1) as f64 / 4.0).abs() < 1e-15,
                "warm-up step {i}: {x}"
            );
        }
        assert!(
            lr[4..].iter().all(|&x| x == 0.1),
            "constant after the warm-up"
        );
        let cos = Schedule {
            decay: LrDecay::Cosine,
            ..s.clone()
        };
        let lr: Vec<f64> = (0..104).map(|i| cos.lr_at(i)).collect();
        assert_eq!(lr[3], 0.1, "the warm-up ends at the peak");
        assert_eq!(lr[4], 0.1, "the decay starts from the peak");
        assert!(
            (lr[54] - 0.05).abs() < 1e-12,
            "half way down at the middle: {}",
            lr[54]
        );
        assert!(
            lr[4..].windows(2).all(|w| w[1] < w[0]),
            "strictly decreasing"
        );
        assert!(
            lr[103] > 0.0 && lr[103] < 1e-4,
            "near 0 at the last step: {}",
            lr[103]
        );
    }

    /// One parameter x and the loss x: AdamW's first step moves x by its learning rate (the
    /// bias-corrected moments give |m̂ / √v̂| = 1), so the fit's step shows the rate it used.
    struct Scalar(ParamStore, ParamId);
    impl Trainable for Scalar {
        fn store(&self) -> &ParamStore {
            &self.0
        }
        fn store_mut(&mut self) -> &mut ParamStore {
            &mut self.0
        }
    }
    struct Identity;
    impl Objective<Scalar> for Identity {
        type Batch = ();
        fn batch(&mut self, _: &Scalar, _: usize) -> Result<()> {
            Ok(())
        }
        fn skip(&mut self, _: usize) {}
        fn loss(&self, m: &Scalar, t: &mut Tape, _: &(), _: usize) -> (Var, Scalars) {
            let x = t.param(m.1);
            (t.sum(x), vec![])
        }
    }

    #[test]
    fn a_fit_steps_at_the_scheduled_learning_rate() {
        let moved = |warmup: usize| {
            let mut store = ParamStore::new();
            let id = store.insert("x", [1], vec![1.0]).unwrap();
            let mut m = Scalar(store, id);
            let s = Schedule {
                warmup,
                ..Schedule::new("scalar", 1, 0.1, 0.0)
            };
            let job = JobContext::detached(Path::new("scalar"));
            fit(&mut m, &mut Identity, &s, None, &job).unwrap();
            1.0 - m.0.value(id)[0]
        };
        assert!((moved(0) - 0.1).abs() < 1e-6, "{}", moved(0));
        assert!(
            (moved(10) - 0.01).abs() < 1e-6,
            "warm-up step 0: lr / 10, {}",
            moved(10)
        );
    }

    #[test]
    fn a_state_with_non_finite_numbers_reads_back_exactly() {
        let state = State {
            step: 7,
            best_score: Some(f32::NAN.into()),
            window: vec![
                ("obs".into(), f32::INFINITY.into()),
                ("acc".into(), 0.25.into()),
            ],
            window_norm: f32::NEG_INFINITY.into(),
            window_steps: 3,
            last: vec![("nll".into(), Bits::from(-0.0))],
            ..State::default()
        };
        let text = serde_json::to_string(&state).unwrap();
        let back: State = serde_json::from_str(&text).unwrap();
        assert_eq!(back, state, "bit patterns compare exactly, NaN included");
        assert!(back.best_score.unwrap().get().is_nan());
    }
}
