//! Training the metacontroller on D* (Eq. 3 / Eq. 9) and measuring what it discovered: the `meta`
//! stage.
//!
//! Loss per batch: the action NLL plus α times the KL of every step's posterior to N(0, I), both
//! averaged over real steps; the KL is not weighted by β (App. E.1); `meta.obs_weight` (λ, 0 in
//! Table A9) adds the observation NLL through a base trained with an observation head.
//!
//! Metrics on held-out D* trajectories, with the switch thresholded at 0.5 and without sampling
//! noise (z̃ = μ): distortion (action NLL per step), rate (KL per step and per
//! trajectory), switches per trajectory (β_t > 0.5 at any t, so a single initial switch counts
//! one), the fraction of β in [0.1, 0.9], boundary precision/recall/F1 against ground-truth subgoal
//! changes (t ≥ 1, ± `meta.tolerance` steps), the mean code per subgoal, and the accuracy of a
//! nearest-centroid classifier of the subgoal from the code active at the middle of each
//! ground-truth segment (the middle, so that a switch a step early or late does not hand the next
//! segment's code to this one), fit on the first half of the held-out trajectories and scored on
//! the other half.

use super::{MetaOutput, Metacontroller, Noise};
use crate::config::{BaseMode, Config};
use crate::data::Dataset;
use crate::data::batch::{Sampler, SeqBatch, split};
use crate::eval::boundaries::{BoundaryCounts, centroids, nearest_centroid_accuracy};
use crate::model::BaseModel;
use crate::model::train::append_jsonl;
use crate::probe::SUBGOALS;
use crate::tensor::{AdamW, Tape, Var};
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
        let mut rng = ChaCha8Rng::seed_from_u64(crate::seed::derive(config.meta.seed, &[0x3E7A]));
        let width = base.width();
        let meta = Metacontroller::new(&mut base.store, &config.meta, width, &mut rng)?;
        Ok(MetaModel { base, meta })
    }

    /// Logits through the controlled model and the metacontroller's outputs.
    pub fn forward(&self, t: &mut Tape, batch: &SeqBatch, noise: &Noise) -> (Var, MetaOutput) {
        let last: Vec<usize> = (0..batch.batch)
            .map(|i| {
                batch.mask[i * batch.steps..(i + 1) * batch.steps]
                    .iter()
                    .filter(|&&m| m > 0.0)
                    .count()
                    .max(1)
                    - 1
            })
            .collect();
        let x = self.base.inputs(t, batch);
        let mut out = None;
        let logits = self.base.forward_with(t, x, self.meta.cfg.layer, |t, e| {
            let o = self.meta.forward(t, e, &last, noise);
            let e_hat = o.e_hat;
            out = Some(o);
            e_hat
        });
        (logits, out.expect("the intervention ran"))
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

/// Self-supervised training on the trajectories `train` of D*; one metrics line per 100 steps.
pub fn train(
    config: &Config,
    model: &mut MetaModel,
    data: &Dataset,
    train: Vec<usize>,
    log: Option<&Path>,
) -> Result<MetaParts> {
    let c = &config.meta;
    let mut adam = AdamW::new(c.lr as f32, c.weight_decay as f32);
    let mut sampler = Sampler::new(train, crate::seed::derive(c.seed, &[1]));
    let mut rng = ChaCha8Rng::seed_from_u64(crate::seed::derive(c.seed, &[2]));
    let pb = crate::progress::bar(c.steps as u64, "meta");
    let mut last = MetaParts::default();
    for step in 0..c.steps {
        let batch = SeqBatch::new(data, &sampler.next_indices(c.batch), &model.base.input);
        let noise = Noise::draw(batch.batch, batch.steps, c.n_z, c.gumbel, &mut rng);
        let grads = {
            let mut t = Tape::new(&model.base.store);
            let alpha = c.kl_weight * kl_ramp(step, c.kl_warmup);
            let (loss, parts, _) = model.loss(&mut t, &batch, &noise, alpha as f32);
            let v = t.value(loss)[0];
            if !v.is_finite() {
                bail!(
                    "metacontroller training diverged: the loss is {v} at step {step}; lower meta.lr"
                );
            }
            last = parts;
            t.backward(loss)?
        };
        adam.step(&mut model.base.store, &grads);
        pb.inc(1);
        pb.set_message(format!("nll {:.3} kl {:.3}", last.nll, last.kl));
        if let Some(path) = log.filter(|_| (step + 1) % 100 == 0) {
            append_jsonl(
                path,
                &serde_json::json!({"step": step + 1, "nll": last.nll, "kl": last.kl}),
            )?;
        }
    }
    pb.finish_and_clear();
    Ok(last)
}

/// The KL weight's factor at `step` with warm-up `w`: 0 for w steps, then linear to 1 over w.
pub fn kl_ramp(step: usize, w: usize) -> f64 {
    if w == 0 {
        return 1.0;
    }
    (step.saturating_sub(w) as f64 / w as f64).min(1.0)
}

/// What the metacontroller discovered, measured on held-out trajectories.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MetaMetrics {
    pub trajectories: usize,
    /// Action NLL per step.
    pub distortion: f64,
    /// KL per step.
    pub rate: f64,
    /// KL per trajectory.
    pub rate_per_trajectory: f64,
    /// Steps with β > 0.5 per trajectory (an initial switch counts).
    pub switches_per_trajectory: f64,
    /// True subgoal changes per trajectory.
    pub true_switches_per_trajectory: f64,
    /// Fraction of β values in [0.1, 0.9] (quasi-binary when small).
    pub beta_ambiguous: f64,
    pub boundaries: BoundaryCounts,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// Nearest-centroid accuracy of the subgoal from the code at the middle of each true segment
    /// (fit on the first half of the trajectories, scored on the second).
    pub code_accuracy: f64,
    /// The mean code at the middle of the true segments of each subgoal (empty where a subgoal
    /// never occurs): the z active at each ground-truth subgoal.
    pub code_centroids: Vec<Vec<f64>>,
}

/// One trajectory's evaluation record: β and z per real step, with labels.
pub struct Trace {
    pub index: usize,
    pub beta: Vec<f32>,
    pub z: Vec<Vec<f32>>,
    pub actions: Vec<usize>,
    pub subgoals: Vec<u8>,
    pub switches: Vec<bool>,
}

/// Measures `model` on the trajectories `indices` of D*, returning the metrics and per-trajectory
/// traces.
pub fn evaluate(
    config: &Config,
    model: &MetaModel,
    data: &Dataset,
    indices: &[usize],
) -> (MetaMetrics, Vec<Trace>) {
    let c = &config.meta;
    let mut m = MetaMetrics::default();
    let (mut nll_sum, mut kl_sum, mut steps, mut ambiguous) = (0.0, 0.0, 0usize, 0usize);
    let mut traces = Vec::new();
    for chunk in indices.chunks(64) {
        let batch = SeqBatch::new(data, chunk, &model.base.input);
        let mut t = Tape::new(&model.base.store);
        t.set_grad_enabled(false);
        let noise = Noise::none(batch.batch, batch.steps, c.n_z);
        let (_, parts, out) = model.loss(&mut t, &batch, &noise, c.kl_weight as f32);
        let n = batch.real_steps();
        nll_sum += parts.nll as f64 * n as f64;
        kl_sum += parts.kl as f64 * n as f64;
        steps += n;
        let (beta, z) = (t.value(out.beta), t.value(out.z));
        for (row, &index) in chunk.iter().enumerate() {
            let len = data.trajectories[index].len();
            let at = |s: usize| row * batch.steps + s;
            let b: Vec<f32> = (0..len).map(|s| beta[at(s)]).collect();
            ambiguous += b.iter().filter(|&&v| (0.1..=0.9).contains(&v)).count();
            traces.push(Trace {
                index,
                z: (0..len)
                    .map(|s| z[at(s) * c.n_z..(at(s) + 1) * c.n_z].to_vec())
                    .collect(),
                beta: b,
                actions: (0..len).map(|s| batch.actions.class(at(s))).collect(),
                subgoals: (0..len).map(|s| batch.subgoals[at(s)]).collect(),
                switches: (0..len).map(|s| batch.switches[at(s)]).collect(),
            });
        }
    }
    let mut codes = Vec::new();
    let mut fit_len = 0;
    let mut switches = 0;
    for (i, tr) in traces.iter().enumerate() {
        if i == traces.len() / 2 {
            fit_len = codes.len();
        }
        let predicted: Vec<usize> = (1..tr.beta.len()).filter(|&s| tr.beta[s] > 0.5).collect();
        let truth: Vec<usize> = (1..tr.switches.len()).filter(|&s| tr.switches[s]).collect();
        switches += tr.beta.iter().filter(|&&b| b > 0.5).count();
        m.true_switches_per_trajectory += truth.len() as f64;
        m.boundaries.add(&predicted, &truth, c.tolerance);
        for (start, end) in tr.segments() {
            codes.push((tr.z[(start + end) / 2].clone(), tr.subgoals[end]));
        }
    }
    let n = traces.len().max(1) as f64;
    let (fit, score) = codes.split_at(fit_len);
    m.trajectories = traces.len();
    m.distortion = nll_sum / steps.max(1) as f64;
    m.rate = kl_sum / steps.max(1) as f64;
    m.rate_per_trajectory = kl_sum / n;
    m.switches_per_trajectory = switches as f64 / n;
    m.true_switches_per_trajectory /= n;
    m.beta_ambiguous = ambiguous as f64 / steps.max(1) as f64;
    m.precision = m.boundaries.precision();
    m.recall = m.boundaries.recall();
    m.f1 = m.boundaries.f1();
    m.code_accuracy = nearest_centroid_accuracy(fit, score, SUBGOALS);
    m.code_centroids = centroids(&codes, SUBGOALS)
        .into_iter()
        .map(Option::unwrap_or_default)
        .collect();
    (m, traces)
}

/// What the meta stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct MetaReport {
    pub final_train: MetaParts,
    pub metrics: MetaMetrics,
    pub seconds: f64,
}

/// The `meta` stage: loads the base of `base_dir` (co-training on the grid starts from a fresh
/// base instead, App. C.4.2), trains on `data_dir/Dstar.mcap`, and writes `summary.json`,
/// `metrics.jsonl`, `meta.safetensors` and `traces.mcap` into `out`.
pub fn run_stage(
    config: &Config,
    base_dir: &Path,
    data_dir: &Path,
    out: &Path,
) -> Result<MetaReport> {
    let start = std::time::Instant::now();
    let base = match config.meta.base {
        BaseMode::Frozen => crate::probe::load_base(config, base_dir)?,
        BaseMode::Cotrain => BaseModel::new(&config.env, &config.base)?,
    };
    let data_path = data_dir.join(crate::data::Kind::DStar.file_name());
    let data = crate::data::read_mcap(&data_path)?;
    let mut model = MetaModel::new(config, base)?;
    let (train_idx, val_idx) = split(
        data.trajectories.len(),
        config.meta.val_fraction,
        config.meta.seed,
    );
    if val_idx.is_empty() || train_idx.is_empty() {
        bail!(
            "{}: meta.val_fraction = {} of {} trajectories leaves {} held out and {} to train on; \
             both need at least one (raise data.star_episodes_per_task or change meta.val_fraction)",
            data_path.display(),
            config.meta.val_fraction,
            data.trajectories.len(),
            val_idx.len(),
            train_idx.len()
        );
    }
    std::fs::create_dir_all(out)?;
    // Training has no checkpoint, so an unfinished run in `out` starts over, log included.
    let log = out.join("metrics.jsonl");
    if log.exists() {
        std::fs::remove_file(&log)?;
    }
    let final_train = train(config, &mut model, &data, train_idx, Some(&log))?;
    let (metrics, traces) = evaluate(config, &model, &data, &val_idx);
    crate::tensor::io::save(&model.base.store, &out.join("meta.safetensors"))?;
    write_traces(
        &out.join("traces.mcap"),
        &traces[..traces.len().min(config.meta.trace_trajectories)],
    )?;
    let report = MetaReport {
        final_train,
        metrics,
        seconds: start.elapsed().as_secs_f64(),
    };
    crate::model::train::write_summary(out, &report)?;
    Ok(report)
}

impl Trace {
    /// The true subgoal segments as inclusive step ranges `(start, end)`, in order.
    pub fn segments(&self) -> Vec<(usize, usize)> {
        let n = self.subgoals.len();
        let mut out = Vec::new();
        let mut start = 0;
        for s in 0..n {
            if s + 1 == n || self.switches[s + 1] {
                out.push((start, s));
                start = s + 1;
            }
        }
        out
    }

    /// Two text rows over time: `β` marks steps with β > 0.5, `truth` the true subgoal changes
    /// (and the first step); then the code at the middle of each true segment.
    pub fn render(&self) -> String {
        let row = |f: &dyn Fn(usize) -> bool| -> String {
            (0..self.beta.len())
                .map(|s| if f(s) { '|' } else { '.' })
                .collect()
        };
        let mut out = format!(
            "trajectory {} ({} steps)\n  β>0.5 {}\n  truth {}\n",
            self.index,
            self.beta.len(),
            row(&|s| self.beta[s] > 0.5),
            row(&|s| s == 0 || self.switches[s]),
        );
        for (start, end) in self.segments() {
            let z: Vec<String> = self.z[(start + end) / 2]
                .iter()
                .map(|v| format!("{v:+.2}"))
                .collect();
            out += &format!(
                "  subgoal {} (t {start}..={end}): z = [{}]\n",
                self.subgoals[end],
                z.join(" ")
            );
        }
        out
    }
}

/// Reads the traces of [`write_traces`] back; `None` when `path` has no `/meta` channel.
pub fn read_traces(path: &Path) -> Result<Option<Vec<Trace>>> {
    let Some(rows) = crate::data::mcap_io::read_json_trace(path, "/meta")? else {
        return Ok(None);
    };
    let mut traces: Vec<Trace> = Vec::new();
    for (i, row) in rows.iter().enumerate() {
        let bad = || anyhow::anyhow!("{}: /meta message {i} lacks a field", path.display());
        let index = row["trajectory"].as_u64().ok_or_else(bad)? as usize;
        if traces.last().is_none_or(|t| t.index != index) {
            traces.push(Trace {
                index,
                beta: vec![],
                z: vec![],
                actions: vec![],
                subgoals: vec![],
                switches: vec![],
            });
        }
        let t = traces.last_mut().expect("pushed above");
        t.beta.push(row["beta"].as_f64().ok_or_else(bad)? as f32);
        let z = row["z"].as_array().ok_or_else(bad)?;
        t.z.push(
            z.iter()
                .map(|v| v.as_f64().unwrap_or(f64::NAN) as f32)
                .collect(),
        );
        t.actions
            .push(row["action"].as_u64().ok_or_else(bad)? as usize);
        t.subgoals
            .push(row["subgoal"].as_u64().ok_or_else(bad)? as u8);
        t.switches.push(row["switch"].as_bool().ok_or_else(bad)?);
    }
    Ok(Some(traces))
}

/// β, z, actions and ground-truth subgoals per step as a JSON MCAP channel `/meta`
/// (trajectories one after another on a 10 Hz clock).
pub fn write_traces(path: &Path, traces: &[Trace]) -> Result<()> {
    let mut rows = Vec::new();
    let mut time = 0u64;
    for tr in traces {
        for s in 0..tr.beta.len() {
            rows.push((
                time,
                serde_json::json!({
                    "trajectory": tr.index, "t": s, "beta": tr.beta[s], "z": tr.z[s],
                    "action": tr.actions[s], "subgoal": tr.subgoals[s], "switch": tr.switches[s],
                }),
            ));
            time += 100_000_000;
        }
        time += 1_000_000_000;
    }
    crate::data::mcap_io::write_json_trace(path, "/meta", &rows)
}
