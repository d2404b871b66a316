//! Pretraining the base model on D (Eq. 5): AdamW at a constant learning rate, validation NLL on a
//! held-out split, metrics and checkpoints in the run folder, resumption from the last
//! checkpoint, early stopping on validation NLL, and a hard stop on a non-finite loss.
//!
//! Run folder: `metrics.jsonl` (one line per validation), `checkpoint/` (weights, optimiser
//! state, `state.json`; replaced atomically), `best.safetensors` (lowest validation NLL), and
//! after training `base.safetensors` (the model later stages load).

use super::{BaseModel, LossParts, WEIGHTS};
use crate::config::Config;
use crate::data::Dataset;
use crate::data::batch::{Sampler, SeqBatch, split};
use crate::tensor::{AdamW, Tape, clip_grad_norm};
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// Where training stands; stored in `checkpoint/state.json`.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct TrainState {
    /// Optimiser steps done.
    pub step: usize,
    /// Lowest validation NLL so far, and its step.
    pub best_val_nll: Option<f32>,
    pub best_step: usize,
    /// Validations since the best one.
    pub stale: usize,
}

/// One validation line of `metrics.jsonl`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Metrics {
    pub step: usize,
    pub train_nll: f32,
    pub train_acc: f32,
    pub val_nll: f32,
    pub val_acc: f32,
    pub val_obs_nll: f32,
    pub grad_norm: f32,
    pub steps_per_s: f64,
}

/// What training reports.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    pub steps: usize,
    pub best_step: usize,
    pub val_nll: f32,
    pub val_acc: f32,
    pub early_stopped: bool,
    pub seconds: f64,
    pub steps_per_s: f64,
    pub parameters: usize,
}

/// Trains a fresh base model on `data` (D) in `run_dir`, resuming from a checkpoint there.
pub fn train(config: &Config, data: &Dataset, run_dir: &Path) -> Result<(BaseModel, TrainSummary)> {
    let mut model = BaseModel::new(&config.env, &config.base)?;
    let summary = fit(&mut model, data, run_dir)?;
    Ok((model, summary))
}

/// The training loop on an existing model (so tests can hand it a poisoned one).
pub fn fit(model: &mut BaseModel, data: &Dataset, run_dir: &Path) -> Result<TrainSummary> {
    let cfg = model.cfg.clone();
    std::fs::create_dir_all(run_dir)?;
    let (train_idx, val_idx) = split(data.trajectories.len(), cfg.val_fraction, cfg.seed);
    let mut sampler = Sampler::new(train_idx, crate::seed::derive(cfg.seed, &[1]));
    let mut adam = AdamW::new(cfg.lr as f32, cfg.weight_decay as f32);
    let mut state = TrainState::default();
    let ckpt = run_dir.join("checkpoint");
    if ckpt.join("state.json").exists() {
        state = resume(model, &mut adam, &ckpt)?;
        for _ in 0..state.step {
            sampler.next_indices(cfg.batch); // the batches already seen
        }
    }
    let val_batches: Vec<SeqBatch> = val_idx
        .chunks(cfg.batch.max(1))
        .map(|c| SeqBatch::new(data, c, &model.input))
        .collect();
    let pb = crate::progress::bar(cfg.steps as u64, "base");
    pb.set_position(state.step as u64);
    let start = Instant::now();
    let first = state.step;
    let mut early_stopped = false;
    let (mut train_nll, mut train_acc, mut grad_norm) = (0.0, 0.0, 0.0);
    let mut window = 0;
    while state.step < cfg.steps {
        let batch = SeqBatch::new(data, &sampler.next_indices(cfg.batch), &model.input);
        let (parts, norm) = train_step(model, &mut adam, &batch, state.step)?;
        state.step += 1;
        train_nll += parts.action_nll;
        train_acc += parts.action_acc.unwrap_or(0.0);
        grad_norm += norm;
        window += 1;
        pb.inc(1);
        pb.set_message(format!("nll {:.3}", parts.action_nll));
        if state.step % cfg.eval_every == 0 || state.step == cfg.steps {
            let val = evaluate(model, &val_batches);
            let line = Metrics {
                step: state.step,
                train_nll: train_nll / window as f32,
                train_acc: train_acc / window as f32,
                val_nll: val.action_nll,
                val_acc: val.action_acc.unwrap_or(0.0),
                val_obs_nll: val.obs_nll,
                grad_norm: grad_norm / window as f32,
                steps_per_s: (state.step - first) as f64 / start.elapsed().as_secs_f64(),
            };
            (train_nll, train_acc, grad_norm, window) = (0.0, 0.0, 0.0, 0);
            append_jsonl(&run_dir.join("metrics.jsonl"), &line)?;
            if state.best_val_nll.is_none_or(|b| val.action_nll < b) || val_batches.is_empty() {
                state.best_val_nll = Some(val.action_nll);
                state.best_step = state.step;
                state.stale = 0;
                crate::fsio::write_atomic(
                    &run_dir.join("best.safetensors"),
                    &crate::tensor::io::to_bytes(&model.store)?,
                )?;
            } else {
                state.stale += 1;
            }
            checkpoint(model, &adam, &state, &ckpt)?;
            if cfg.patience > 0 && state.stale >= cfg.patience {
                early_stopped = true;
                break;
            }
        }
    }
    pb.finish_and_clear();
    // The model later stages use is the one with the best validation NLL.
    let best = run_dir.join("best.safetensors");
    if best.exists() {
        crate::tensor::io::load(&mut model.store, &best)?;
    }
    crate::fsio::write_atomic(
        &run_dir.join(WEIGHTS),
        &crate::tensor::io::to_bytes(&model.store)?,
    )?;
    let val = evaluate(model, &val_batches);
    let seconds = start.elapsed().as_secs_f64();
    Ok(TrainSummary {
        steps: state.step,
        best_step: state.best_step,
        val_nll: val.action_nll,
        val_acc: val.action_acc.unwrap_or(0.0),
        early_stopped,
        seconds,
        steps_per_s: (state.step - first) as f64 / seconds.max(1e-9),
        parameters: model.store.numel(),
    })
}

/// One AdamW step on a batch; errors on a non-finite loss, naming the step.
fn train_step(
    model: &mut BaseModel,
    adam: &mut AdamW,
    batch: &SeqBatch,
    step: usize,
) -> Result<(LossParts, f32)> {
    let (mut grads, parts) = {
        let mut t = Tape::new(&model.store);
        let x = model.inputs(&mut t, batch);
        let logits = model.forward(&mut t, x);
        let (loss, parts) = model.loss(&mut t, logits, batch);
        let value = t.value(loss)[0];
        if !value.is_finite() {
            bail!(
                "base training diverged: the loss is {value} at step {step}; lower base.lr or set base.grad_clip"
            );
        }
        (t.backward(loss)?, parts)
    };
    // Clipping at +∞ only measures the norm, for the metrics.
    let max_norm = if model.cfg.grad_clip > 0.0 {
        model.cfg.grad_clip as f32
    } else {
        f32::INFINITY
    };
    let norm = clip_grad_norm(&mut grads, max_norm);
    adam.step(&mut model.store, &grads);
    Ok((parts, norm))
}

/// Mean loss parts over `batches`, weighted by real steps, without recording gradients.
pub fn evaluate(model: &BaseModel, batches: &[SeqBatch]) -> LossParts {
    let (mut sum, mut n) = (LossParts::default(), 0.0);
    for b in batches {
        let mut t = Tape::new(&model.store);
        t.set_grad_enabled(false);
        let x = model.inputs(&mut t, b);
        let logits = model.forward(&mut t, x);
        let (_, p) = model.loss(&mut t, logits, b);
        let w = b.real_steps() as f32;
        sum.action_nll += p.action_nll * w;
        sum.obs_nll += p.obs_nll * w;
        sum.action_acc = Some(sum.action_acc.unwrap_or(0.0) + p.action_acc.unwrap_or(0.0) * w);
        n += w;
    }
    if n > 0.0 {
        sum.action_nll /= n;
        sum.obs_nll /= n;
        sum.action_acc = sum.action_acc.map(|a| a / n);
    }
    sum
}

fn checkpoint(model: &BaseModel, adam: &AdamW, state: &TrainState, dir: &Path) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    std::fs::write(
        tmp.join("weights.safetensors"),
        crate::tensor::io::to_bytes(&model.store)?,
    )?;
    std::fs::write(
        tmp.join("optimizer.safetensors"),
        adam.state_to_bytes(&model.store)?,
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

fn resume(model: &mut BaseModel, adam: &mut AdamW, dir: &Path) -> Result<TrainState> {
    let ctx = || format!("resuming from the checkpoint in {}", dir.display());
    let state: TrainState =
        serde_json::from_str(&std::fs::read_to_string(dir.join("state.json")).with_context(ctx)?)
            .with_context(ctx)?;
    crate::tensor::io::load(&mut model.store, &dir.join("weights.safetensors"))
        .with_context(ctx)?;
    adam.load_state(
        &model.store,
        &std::fs::read(dir.join("optimizer.safetensors")).with_context(ctx)?,
    )
    .with_context(ctx)?;
    Ok(state)
}

/// Appends one JSON line to `path`.
pub fn append_jsonl(path: &Path, value: &impl Serialize) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    writeln!(f, "{}", serde_json::to_string(value)?)?;
    Ok(())
}

/// Writes a stage's report as `out/summary.json` (creating `out`), atomically.
pub fn write_summary(out: &Path, report: &impl Serialize) -> Result<()> {
    std::fs::create_dir_all(out)?;
    crate::fsio::write_atomic(
        &out.join("summary.json"),
        serde_json::to_string_pretty(report)?.as_bytes(),
    )
}
