//! The `probe` stage: linear probes of the ground-truth subgoal from the residual stream
//! (docs/paper.md, "Probing"; Fig. 3, App. C.2, Table A6): for every layer l = 0..L,
//! p(g_t | e_{t,l}) = softmax(W_l e_{t,l} + b_l) trained by cross-entropy on one split of D* and
//! scored on held-out trajectories.

use super::base::model::accuracy;
use super::base::{self, BaseModel};
use super::{Config, Metrics, Stage, metrics};
use crate::config::{Preset, Section};
use crate::data::Dataset;
use crate::data::batch::{SeqBatch, split};
use crate::job::JobContext;
use crate::nn::Linear;
use crate::seed::Stream;
use crate::tensor::{Init, ParamStore, Tape, Var};
use crate::train::{Objective, Scalars, Schedule, Trainable, fit};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

crate::section! {
    /// Linear probes of the ground-truth subgoal from e_{t,l} (App. C.2, Table A6).
    pub struct ProbeConfig {
        /// Optimiser steps per layer.
        #[range = at_least(1)]
        pub steps: usize,
        /// Time steps per batch.
        #[range = at_least(1)]
        pub batch: usize,
        /// AdamW learning rate (constant).
        #[range = open(0.0, 1.0)]
        pub lr: f64,
        /// AdamW decoupled weight decay.
        #[range = closed(0.0, 100.0)]
        pub weight_decay: f64,
        /// Fraction of D* trajectories held out for scoring.
        #[range = half_open(0.0, 0.9)]
        pub val_fraction: f64,
        /// Seed of the split, the initialisation and the batches.
        #[range = at_least(0)]
        pub seed: u64,
    }
}

impl Section for ProbeConfig {
    fn preset(preset: Preset) -> Self {
        let paper = ProbeConfig {
            steps: 8000,       // Table A6
            batch: 512,        // Table A6
            lr: 1e-3,          // Table A6: AdamW, constant
            weight_decay: 0.0, // Table A6
            val_fraction: 0.2, // tempo's own: held-out split
            seed: 0,
        };
        match preset {
            Preset::Paper => paper,
            Preset::Cpu => ProbeConfig {
                steps: 2000,
                ..paper
            },
            Preset::Ci => ProbeConfig {
                steps: 500,
                ..paper
            },
        }
    }
}

/// The split of D* into fitting and scoring trajectories.
pub const SPLIT: Stream = Stream::new("probe", "split");
/// Layer `l`'s probe: its initial weights and the rows of its batches.
pub const FIT: Stream = Stream::new("probe", "fit");
/// The stage's streams.
pub const STREAMS: &[Stream] = &[SPLIT, FIT];

/// `probe`: linear probes of the subgoal per layer.
pub struct ProbeStage;

impl Stage for ProbeStage {
    fn name(&self) -> &'static str {
        "probe"
    }

    fn about(&self) -> &'static str {
        "Linear probes of the subgoal from every layer of a trained base model (Fig. 3)"
    }

    fn inputs(&self) -> &'static [&'static str] {
        &["data", "base"]
    }

    fn streams(&self) -> &'static [Stream] {
        STREAMS
    }

    fn run(&self, config: &Config, job: &JobContext) -> Result<Metrics> {
        let (model, data) = base::load_with_dstar(config, job)?;
        metrics(&run(config, &model, &data, job)?)
    }
}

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
pub fn run(
    config: &Config,
    model: &BaseModel,
    data: &Dataset,
    job: &JobContext,
) -> Result<ProbeReport> {
    let p = &config.probe;
    let start = std::time::Instant::now();
    let (train_idx, val_idx) = split(
        data.trajectories.len(),
        p.val_fraction,
        SPLIT.seed(p.seed, &[]),
    );
    let (train_x, train_y) = residual_features(model, data, &train_idx);
    let (val_x, val_y) = residual_features(model, data, &val_idx);
    let (w, classes) = (model.width(), model.input.rules.subgoals());
    let mut layers = Vec::new();
    for l in 0..=model.layers() {
        let rows = Rows {
            x: &train_x[l],
            y: &train_y,
            width: w,
        };
        let seed = FIT.seed(p.seed, &[l as u64]);
        let probe = LinearProbe::fit(rows, classes, p, seed, &format!("probe l={l}"), job)?;
        layers.push(LayerProbe {
            layer: l,
            train_acc: probe.accuracy(&train_x[l], &train_y),
            val_acc: probe.accuracy(&val_x[l], &val_y),
        });
    }
    let mut counts = vec![0usize; classes];
    val_y.iter().for_each(|&g| counts[g] += 1);
    Ok(ProbeReport {
        layers,
        chance: 1.0 / classes as f32,
        majority: *counts.iter().max().unwrap_or(&0) as f32 / val_y.len().max(1) as f32,
        train_steps: train_y.len(),
        val_steps: val_y.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Feature rows `x [N, width]` and their labels `y [N]`.
#[derive(Clone, Copy)]
pub struct Rows<'a> {
    pub x: &'a [f32],
    pub y: &'a [usize],
    pub width: usize,
}

/// A softmax-regression classifier of the subgoal from `width` features (Eqs. 6–7).
pub struct LinearProbe {
    store: ParamStore,
    linear: Linear,
    width: usize,
    classes: usize,
}

impl Trainable for LinearProbe {
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }
}

/// Cross-entropy on minibatches of rows drawn with replacement.
struct ProbeFit<'a> {
    rows: Rows<'a>,
    batch: usize,
    rng: ChaCha8Rng,
}

impl ProbeFit<'_> {
    /// `batch` rows drawn with replacement.
    fn draw(&mut self) -> (Vec<f32>, Vec<u32>) {
        let Rows { x, y, width } = self.rows;
        let mut xb = vec![0.0; self.batch * width];
        let mut yb = vec![0u32; self.batch];
        for i in 0..self.batch {
            let r = self.rng.random_range(0..y.len());
            xb[i * width..(i + 1) * width].copy_from_slice(&x[r * width..(r + 1) * width]);
            yb[i] = y[r] as u32;
        }
        (xb, yb)
    }
}

impl Objective<LinearProbe> for ProbeFit<'_> {
    type Batch = (Vec<f32>, Vec<u32>);

    fn batch(&mut self, _probe: &LinearProbe, _step: usize) -> Result<Self::Batch> {
        Ok(self.draw())
    }

    fn skip(&mut self, _step: usize) {
        self.draw();
    }

    fn loss(
        &self,
        probe: &LinearProbe,
        t: &mut Tape,
        (xb, yb): &Self::Batch,
        _step: usize,
    ) -> (Var, Scalars) {
        let xv = t.input(xb, [yb.len(), probe.width]);
        let logits = probe.linear.forward(t, xv);
        let loss = t.cross_entropy(logits, yb, None);
        let nll = t.value(loss)[0];
        (loss, vec![("nll", nll)])
    }
}

impl LinearProbe {
    /// Fits a probe of `classes` labels by AdamW on minibatches of `rows`.
    pub fn fit(
        rows: Rows,
        classes: usize,
        p: &ProbeConfig,
        seed: u64,
        label: &str,
        job: &JobContext,
    ) -> Result<Self> {
        let mut store = ParamStore::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let linear = Linear::new(
            &mut store,
            "probe",
            [classes, rows.width],
            Init::fan_in(1.0),
            &mut rng,
        )?;
        let mut probe = LinearProbe {
            store,
            linear,
            width: rows.width,
            classes,
        };
        let schedule = Schedule {
            diverged_hint: "lower probe.lr",
            ..Schedule::new(label, p.steps, p.lr, p.weight_decay)
        };
        let mut objective = ProbeFit {
            rows,
            batch: p.batch,
            rng,
        };
        fit(&mut probe, &mut objective, &schedule, None, job)?;
        Ok(probe)
    }

    /// Fraction of rows of `x` classified as their label.
    pub fn accuracy(&self, x: &[f32], y: &[usize]) -> f32 {
        let mut t = Tape::new(&self.store);
        t.set_grad_enabled(false);
        let xv = t.input(x, [y.len(), self.width]);
        let logits = self.linear.forward(&mut t, xv);
        accuracy(t.value(logits), y, &vec![1.0; y.len()], self.classes)
    }
}
