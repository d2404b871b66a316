//! The `compile` stage: the CompILE baseline (Kipf et al. 2019) as the paper adapts it
//! (docs/paper.md, "CompILE"; App. C.4.3, Tables A11–A12): a variational segmenter of the raw
//! observations and actions whose codes steer the base model through the metacontroller's
//! decoder at layer l, trained on D*, plus the causal switch that lets internal RL run on its
//! codes (`rl.method = "compile"`). Measured as the metacontroller is, so both share tables.
//!
//! [`model`] is the segmenter, [`train`] the model on the base and its objective, [`metrics`]
//! the measurements.

pub mod metrics;
pub mod model;
pub mod train;

use super::base;
use super::{Config, Metrics, Stage, sections};
use crate::config::{ConfigError, Preset, Section};
use crate::data::batch::split;
use crate::data::{Kind, read_mcap};
use crate::job::JobContext;
use crate::seed::Stream;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::Path;
use train::{CompileModel, CompileParts};

/// The weights file of a compile job: the base model (as trained, or frozen) and `compile.*`.
pub const WEIGHTS: &str = "compile.safetensors";

crate::section! {
    /// CompILE and its training (App. C.4.3, Table A11).
    pub struct CompileConfig {
        /// α_z: weight of KL_z, the codes' KL to N(0, I).
        #[range = closed(0.0, 100.0)]
        pub kl_z: f64,
        /// α_β: weight of KL_b, the first boundary's KL to the Poisson length prior (× M).
        #[range = closed(0.0, 100.0)]
        pub kl_b: f64,
        /// KL warm-up w: both KL weights are 0 for w steps, then ramp linearly over the next w
        /// (tempo's own, as `meta.kl_warmup`).
        #[range = at_least(0)]
        pub kl_warmup: usize,
        /// τ of the Gumbel-softmax boundaries (Table A11: 0.5 or 1).
        #[range = open(0.0, f64::INFINITY)]
        pub temperature: f64,
        /// M: the most segments per trajectory.
        #[range = at_least(1)]
        pub segments: usize,
        /// λ of the Poisson prior on segment length ("prior switching rate", Table A11).
        #[range = open(0.0, f64::INFINITY)]
        pub prior_rate: f64,
        /// n_z: code size.
        #[range = at_least(1)]
        pub n_z: usize,
        /// Hidden width of the boundary and code heads (Table A11: MLP hidden 32).
        #[range = at_least(1)]
        pub head_hidden: usize,
        /// Controlled layer l of the base model.
        #[range = at_least(0)]
        pub layer: usize,
        /// Rank of U = up(z) · down(z).
        #[range = at_least(1)]
        pub rank: usize,
        /// Hidden size of the decoder hypernetwork.
        #[range = at_least(1)]
        pub decoder_hidden: usize,
        /// History GRU size of the causal switch.
        #[range = at_least(1)]
        pub n_h: usize,
        /// Hidden size of the causal switch's MLP.
        #[range = at_least(1)]
        pub switch_hidden: usize,
        /// Train θ (starting from the pretrained base) with CompILE; false keeps it frozen.
        pub train_base: bool,
        /// Optimiser steps.
        #[range = at_least(1)]
        pub steps: usize,
        /// Trajectories per batch.
        #[range = at_least(1)]
        pub batch: usize,
        /// AdamW learning rate (constant).
        #[range = open(0.0, 1.0)]
        pub lr: f64,
        /// AdamW decoupled weight decay.
        #[range = closed(0.0, 100.0)]
        pub weight_decay: f64,
        /// Fraction of D* held out for the metrics.
        #[range = open(0.0, 0.9)]
        pub val_fraction: f64,
        /// Boundary matching tolerance in steps.
        #[range = at_least(0)]
        pub tolerance: usize,
        /// Seed of the initialisation, split, batches and noise.
        #[range = at_least(0)]
        pub seed: u64,
    }
}

impl Section for CompileConfig {
    fn preset(preset: Preset) -> Self {
        let paper = CompileConfig {
            kl_z: 0.1,          // Table A11: α_z ∈ [0.003, 0.01, 0.03, 0.1, 0.3, 1]
            kl_b: 0.1,          // Table A11: α_β, the same list
            kl_warmup: 0,       // the paper uses none
            temperature: 1.0,   // Table A11: 0.5 or 1
            segments: 4,        // Table A11: M = 4
            prior_rate: 10.0,   // Table A11: prior switching rate 10
            n_z: 8,             // Table A11
            head_hidden: 32,    // Table A11: MLP hidden 32
            layer: 3,           // Table A11: low-rank controller at L/2 of 6
            rank: 16,           // Table A11: low-rank (16)
            decoder_hidden: 32, // as the metacontroller's (Table A9)
            n_h: 32,            // tempo's own: the causal switch (not in the paper)
            switch_hidden: 32,  // tempo's own
            train_base: false,  // the paper initialises θ from pretraining; training it is unstated
            steps: 32_000,      // Table A11
            batch: 512,         // Table A11
            lr: 1e-3,           // Table A11
            weight_decay: 0.03, // Table A11
            val_fraction: 0.1,  // as meta
            tolerance: 2,       // as meta
            seed: 0,
        };
        // The metacontroller's cpu budget and warm-up (docs/presets.md), for a like-for-like
        // comparison.
        let cpu = CompileConfig {
            layer: 2,
            steps: 3000,
            batch: 64,
            lr: 3e-3,
            kl_warmup: 1000,
            ..paper.clone()
        };
        match preset {
            Preset::Paper => paper,
            Preset::Cpu => cpu,
            Preset::Ci => CompileConfig {
                steps: 1500,
                kl_warmup: 500,
                ..cpu
            },
        }
    }
}

/// CompILE's initial weights.
pub const INIT: Stream = Stream::new("compile", "init");
/// The split of D* into training and held-out trajectories.
pub const SPLIT: Stream = Stream::new("compile", "split");
/// The order of the training batches.
pub const BATCHES: Stream = Stream::new("compile", "batches");
/// The Gumbel and reparameterisation noise of each training step.
pub const NOISE: Stream = Stream::new("compile", "noise");
/// The stage's streams.
pub const STREAMS: &[Stream] = &[INIT, SPLIT, BATCHES, NOISE];

/// `compile`: the CompILE baseline on D* through the base job's model.
pub struct CompileStage;

impl Stage for CompileStage {
    fn name(&self) -> &'static str {
        "compile"
    }

    fn about(&self) -> &'static str {
        "Train the CompILE baseline on D* (its codes steer the base at compile.layer) and measure \
         its segments as the metacontroller's: rate, distortion, boundary F1 (App. C.4.3)"
    }

    fn inputs(&self) -> &'static [&'static str] {
        &["data", "base"]
    }

    fn section(&self, config: &Config) -> toml::Value {
        sections(config, &["compile"])
    }

    fn outputs(&self) -> &'static [&'static str] {
        &[WEIGHTS]
    }

    fn streams(&self) -> &'static [Stream] {
        STREAMS
    }

    fn check(&self, config: &Config) -> Result<(), ConfigError> {
        super::layer_exists("compile.layer", config.compile.layer, config)
    }

    fn memory(&self, config: &Config) -> Option<crate::stages::Memory> {
        // M copies of the upper blocks and M encoder passes: M times a batch of the base.
        Some(crate::stages::Memory::transformer(
            "compile.batch × compile.segments",
            config.compile.batch * config.compile.segments,
            config,
        ))
    }

    fn run(&self, config: &Config, job: &JobContext) -> Result<Metrics> {
        super::metrics(&run(config, job)?)
    }
}

/// What the compile stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct CompileReport {
    pub final_train: CompileParts,
    pub metrics: metrics::CompileMetrics,
    pub seconds: f64,
}

/// Trains on the data job's D* through the base job's model and writes `compile.safetensors`.
pub fn run(config: &Config, job: &JobContext) -> Result<CompileReport> {
    let start = std::time::Instant::now();
    let base = base::load(config, job.upstream_dir("base")?)?;
    let data_path = job.upstream_dir("data")?.join(Kind::DStar.file_name());
    let data = read_mcap(&data_path)?;
    let c = &config.compile;
    let mut model = CompileModel::new(config, base)?;
    let (train_idx, val_idx) = split(
        data.trajectories.len(),
        c.val_fraction,
        SPLIT.seed(c.seed, &[]),
    );
    if val_idx.is_empty() || train_idx.is_empty() {
        bail!(
            "{}: compile.val_fraction = {} of {} trajectories leaves {} held out and {} to train \
             on; both need at least one",
            data_path.display(),
            c.val_fraction,
            data.trajectories.len(),
            val_idx.len(),
            train_idx.len()
        );
    }
    let final_train = train::train(&mut model, &data, train_idx, Some(&job.dir), job)?;
    let (metrics, _) = metrics::evaluate(&model, &data, &val_idx, c.tolerance);
    crate::tensor::io::save(&model.base.store, &job.dir.join(WEIGHTS))?;
    Ok(CompileReport {
        final_train,
        metrics,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The base model and CompILE of a `compile` job.
pub fn load(config: &Config, dir: &Path) -> Result<CompileModel> {
    let base = super::base::BaseModel::new(&config.env, &config.base)?;
    let mut model = CompileModel::new(config, base)?;
    let path = dir.join(WEIGHTS);
    crate::tensor::io::load(&mut model.base.store, &path).with_context(|| {
        format!(
            "loading CompILE from {} (made with another env/base/compile configuration?)",
            path.display()
        )
    })?;
    Ok(model)
}
