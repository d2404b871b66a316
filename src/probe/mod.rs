//! Linear probes of the ground-truth subgoal from the residual stream (PAPER.md §4.1, Fig. 3,
//! App. C.2, Table A6): for every layer l = 0..L, p(g_t | e_{t,l}) = softmax(W_l e_{t,l} + b_l)
//! trained by cross-entropy on one split of D* and scored on held-out trajectories.

pub mod control;

use crate::config::Config;
use crate::data::Dataset;
use crate::data::batch::{SeqBatch, split};
use crate::model::{BaseModel, accuracy};
use crate::nn::Linear;
use crate::tensor::{AdamW, Init, ParamStore, Tape};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Subgoal classes on the grid: the colour pairs 0-1, 2-3, 4-5, 6-7 (PAPER.md open question 17).
pub const SUBGOALS: usize = 4;

/// Probe accuracy at one layer.
#[derive(Clone, Debug, Serialize)]
pub struct LayerProbe {
    pub layer: usize,
    pub train_acc: f32,
    pub val_acc: f32,
}

/// What the probe stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct ProbeReport {
    pub layers: Vec<LayerProbe>,
    /// 1 / number of subgoals.
    pub chance: f32,
    /// Accuracy of always guessing the most frequent held-out subgoal.
    pub majority: f32,
    pub train_steps: usize,
    pub val_steps: usize,
    /// Wall time of feature extraction and every layer's fit.
    pub seconds: f64,
}

/// Residual streams e_0..e_L of every step of `indices`, as `[layer][step × width]`, with the
/// subgoal label of each step.
pub fn residual_features(
    model: &BaseModel,
    data: &Dataset,
    indices: &[usize],
) -> (Vec<Vec<f32>>, Vec<usize>) {
    let w = model.width();
    let mut feats = vec![Vec::new(); model.layers() + 1];
    let mut labels = Vec::new();
    for chunk in indices.chunks(64) {
        let batch = SeqBatch::new(data, chunk, &model.input);
        let mut t = Tape::new(&model.store);
        t.set_grad_enabled(false);
        let x = model.inputs(&mut t, &batch);
        let es = model.residuals(&mut t, x);
        for (pos, &m) in batch.mask.iter().enumerate() {
            if m > 0.0 {
                labels.push(batch.subgoals[pos] as usize);
                for (l, &e) in es.iter().enumerate() {
                    feats[l].extend_from_slice(&t.value(e)[pos * w..(pos + 1) * w]);
                }
            }
        }
    }
    (feats, labels)
}

/// Trains and scores one probe per layer on D* (`data`).
pub fn run(config: &Config, model: &BaseModel, data: &Dataset) -> Result<ProbeReport> {
    let p = &config.probe;
    let start = std::time::Instant::now();
    let (train_idx, val_idx) = split(data.trajectories.len(), p.val_fraction, p.seed);
    let (train_x, train_y) = residual_features(model, data, &train_idx);
    let (val_x, val_y) = residual_features(model, data, &val_idx);
    let w = model.width();
    let pb = crate::progress::bar((model.layers() + 1) as u64, "probe");
    let mut layers = Vec::new();
    for l in 0..=model.layers() {
        let probe = LinearProbe::fit(
            &train_x[l],
            &train_y,
            w,
            p,
            crate::seed::derive(p.seed, &[l as u64]),
        )?;
        layers.push(LayerProbe {
            layer: l,
            train_acc: probe.accuracy(&train_x[l], &train_y),
            val_acc: probe.accuracy(&val_x[l], &val_y),
        });
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut counts = [0usize; SUBGOALS];
    val_y.iter().for_each(|&g| counts[g] += 1);
    Ok(ProbeReport {
        layers,
        chance: 1.0 / SUBGOALS as f32,
        majority: *counts.iter().max().unwrap_or(&0) as f32 / val_y.len().max(1) as f32,
        train_steps: train_y.len(),
        val_steps: val_y.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// A softmax-regression classifier of the subgoal from `width` features (Eqs. 6–7).
pub struct LinearProbe {
    store: ParamStore,
    linear: Linear,
    width: usize,
}

impl LinearProbe {
    /// Fits by AdamW on minibatches of rows of `x [N, width]` with labels `y`.
    pub fn fit(
        x: &[f32],
        y: &[usize],
        width: usize,
        p: &crate::config::ProbeConfig,
        seed: u64,
    ) -> Result<Self> {
        let mut store = ParamStore::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let linear = Linear::new(
            &mut store,
            "probe",
            [SUBGOALS, width],
            Init::fan_in(1.0),
            &mut rng,
        )?;
        let mut adam = AdamW::new(p.lr as f32, p.weight_decay as f32);
        let mut xb = vec![0.0; p.batch * width];
        let mut yb = vec![0u32; p.batch];
        for _ in 0..p.steps {
            for i in 0..p.batch {
                let r = rng.random_range(0..y.len());
                xb[i * width..(i + 1) * width].copy_from_slice(&x[r * width..(r + 1) * width]);
                yb[i] = y[r] as u32;
            }
            let grads = {
                let mut t = Tape::new(&store);
                let xv = t.input(&xb, [p.batch, width]);
                let logits = linear.forward(&mut t, xv);
                let loss = t.cross_entropy(logits, &yb, None);
                t.backward(loss)?
            };
            adam.step(&mut store, &grads);
        }
        Ok(LinearProbe {
            store,
            linear,
            width,
        })
    }

    /// Fraction of rows of `x` classified as their label.
    pub fn accuracy(&self, x: &[f32], y: &[usize]) -> f32 {
        let mut t = Tape::new(&self.store);
        t.set_grad_enabled(false);
        let xv = t.input(x, [y.len(), self.width]);
        let logits = self.linear.forward(&mut t, xv);
        accuracy(t.value(logits), y, &vec![1.0; y.len()], SUBGOALS)
    }
}

/// The inputs of the stages after `base`: the trained base model of `base_dir` and D* of `data_dir`.
pub fn load_inputs(
    config: &Config,
    base_dir: &std::path::Path,
    data_dir: &std::path::Path,
) -> Result<(BaseModel, Dataset)> {
    let model = load_base(config, base_dir)?;
    let data = crate::data::read_mcap(&data_dir.join(crate::data::Kind::DStar.file_name()))?;
    Ok((model, data))
}

/// Loads the base model of a base job's folder for the later stages.
pub fn load_base(config: &Config, base_dir: &std::path::Path) -> Result<BaseModel> {
    BaseModel::load(
        &config.env,
        &config.base,
        &base_dir.join(crate::model::WEIGHTS),
    )
}

/// The `probe` stage: probes of the base in `base_dir` on `data_dir/Dstar.mcap`, written to
/// `out/summary.json`.
pub fn run_stage(
    config: &Config,
    base_dir: &std::path::Path,
    data_dir: &std::path::Path,
    out: &std::path::Path,
) -> Result<ProbeReport> {
    let (model, data) = load_inputs(config, base_dir, data_dir)?;
    let report = run(config, &model, &data)?;
    crate::model::train::write_summary(out, &report)?;
    Ok(report)
}
