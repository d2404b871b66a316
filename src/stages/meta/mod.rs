//! The `meta` stage: the metacontroller (docs/paper.md, "Metacontroller"; §4, Eqs. 2–3, 11–18,
//! App. C.4, D.2, Tables A9–A10), trained self-supervised on D* through the frozen base model (or
//! co-training it, App. C.4.2), and measured: does it switch where the ground-truth subgoal changes,
//! at what rate and distortion, and are its codes reused?
//!
//! [`model`] is the network (sequence embedder, history GRU, encoder, switching unit, temporal
//! integration, hypernetwork decoder), [`train`] its objective on the one training loop,
//! [`metrics`] the measurements, [`traces`] the per-step β/z record.

pub mod metrics;
pub mod model;
pub mod traces;
pub mod train;

use super::base::{self, BaseModel};
use super::{Config, Metrics, Stage, sections};
use crate::config::{ConfigError, Preset, Section};
use crate::data::batch::split;
use crate::data::{Kind, read_mcap};
use crate::job::JobContext;
use crate::seed::Stream;
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use train::{MetaModel, MetaParts};

/// Whether the metacontroller trains through a frozen pretrained base or co-trains it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BaseMode {
    /// θ frozen (the paper's method).
    Frozen,
    /// θ and φ trained jointly on Eq. 3 (App. C.4.2): the grid starts θ from scratch.
    Cotrain,
}

/// How the metacontroller's non-causal sequence embedding s(e_{1:T}) is formed (Eq. 13; the
/// paper's SSM embedder has an unstated depth and pooling: docs/paper.md, Q2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Embedder {
    /// The GRU stack's state at the last real step (it has read the whole trajectory).
    Last,
    /// The mean of the GRU stack's outputs over the real steps.
    Mean,
    /// A forward and a backward GRU stack of n_s/2 each; s = both final states.
    Bidirectional,
    /// No sequence embedding: the encoder sees e_t and h_{t−1} only (a causal ablation).
    None,
}

crate::section! {
    /// The metacontroller and its self-supervised training (Eqs. 3, 11–18, Table A9).
    pub struct MetaConfig {
        /// α: weight of Σ_t KL(N(μ_t, Σ_t) ‖ N(0, I)), not weighted by β (App. E.1).
        #[range = closed(0.0, 100.0)]
        pub kl_weight: f64,
        /// KL warm-up w: the KL weight is 0 for the first w steps, then ramps linearly to α over
        /// the next w (0: α from the first step, as in the paper). tempo's own: with a short
        /// budget any α > 0 from the start keeps the codes at the prior (posterior collapse).
        #[range = at_least(0)]
        pub kl_warmup: usize,
        /// Controlled layer l (after block l; 0 = the embedding).
        #[range = at_least(0)]
        pub layer: usize,
        /// `frozen` or `cotrain`.
        pub base: BaseMode,
        /// β ≡ 1 in training and use (App. C.4.1).
        pub forced_switch: bool,
        /// Gumbel-sigmoid switch (App. C.6, grid rate–distortion sweep): logistic noise on the
        /// switch logit in training; in evaluation β = σ(logit / τ) without noise.
        pub gumbel: bool,
        /// Temperature τ of the Gumbel-sigmoid.
        #[range = open(0.0, f64::INFINITY)]
        pub gumbel_temperature: f64,
        /// n_z: latent code size.
        #[range = at_least(1)]
        pub n_z: usize,
        /// Hidden size of the controller encoder MLP.
        #[range = at_least(1)]
        pub encoder_hidden: usize,
        /// Hidden size of the decoder hypernetwork.
        #[range = at_least(1)]
        pub decoder_hidden: usize,
        /// Hidden size of the switching unit's MLP (not given in the paper).
        #[range = at_least(1)]
        pub switch_hidden: usize,
        /// n_h: history GRU size.
        #[range = at_least(1)]
        pub n_h: usize,
        /// n_s: sequence embedding size.
        #[range = at_least(1)]
        pub n_s: usize,
        /// How s is formed: `last`, `mean`, `bidirectional` or `none`.
        pub embedder: Embedder,
        /// L_emb: stacked GRU layers of the embedder (per direction).
        #[range = at_least(1)]
        pub embedder_layers: usize,
        /// λ: weight of the observation NLL −ln p(o_{t+1} | ·) in Eq. 3 (0 in Table A9), whatever
        /// `base.obs_weight` was in pretraining; needs a base with an observation head
        /// (`base.obs_weight` > 0).
        #[range = closed(0.0, 100.0)]
        pub obs_weight: f64,
        /// Rank of the controller U = up(z) · down(z).
        #[range = at_least(1)]
        pub rank: usize,
        /// Optimiser steps.
        #[range = at_least(1)]
        pub steps: usize,
        /// Trajectories per batch.
        #[range = at_least(1)]
        pub batch: usize,
        /// AdamW learning rate (constant).
        #[range = open(0.0, 1.0)]
        pub lr: f64,
        /// Shards of each batch, their gradients taken in parallel and summed in order: a fixed
        /// count, so the numbers are the same on any number of threads (1: one tape per step).
        #[range = ints(1, 64)]
        #[since = 1]
        pub shards: usize,
        /// AdamW decoupled weight decay.
        #[range = closed(0.0, 100.0)]
        pub weight_decay: f64,
        /// Fraction of D* held out for the metrics (they need held-out trajectories).
        #[range = open(0.0, 0.9)]
        pub val_fraction: f64,
        /// Switch-boundary matching tolerance in steps (for precision/recall/F1).
        #[range = at_least(0)]
        pub tolerance: usize,
        /// Trajectories written as β/z traces.
        #[range = at_least(0)]
        pub trace_trajectories: usize,
        /// Seed of the initialisation, split, batches and noise.
        #[range = at_least(0)]
        pub seed: u64,
    }
}

impl Section for MetaConfig {
    fn preset(preset: Preset) -> Self {
        let paper = MetaConfig {
            kl_weight: 0.1,          // Table A9: α searched over [0, 0.05, 0.1, 0.17, 0.3, 0.5, 1]
            kl_warmup: 0,            // the paper uses none
            layer: 3,                // Table A9: L/2 of 6
            base: BaseMode::Frozen,  // §5: the base is frozen
            forced_switch: false,    // App. C.4.1 ablation off
            gumbel: false,           // App. C.6 uses it only for the grid rate–distortion sweep
            gumbel_temperature: 1.0, // not given
            n_z: 8,                  // Table A9
            encoder_hidden: 64,      // Table A9
            decoder_hidden: 32,      // Table A9
            switch_hidden: 32,       // not given (Q3)
            n_h: 32,                 // Table A9: GRU n_h
            n_s: 32,                 // Table A9: sequence embedding n_s
            embedder: Embedder::Last, // Q2: final-state pooling
            embedder_layers: 1,      // Q2: L_emb not given
            obs_weight: 0.0,         // Table A9: λ = 0
            rank: 16,                // Table A9: low-rank (16) linear controller
            steps: 64_000,           // Table A9
            batch: 512,              // Table A9
            lr: 1e-3,                // Table A9
            shards: 4,               // tempo's own: docs/presets.md, "Shards"
            weight_decay: 0.03,      // Table A9
            val_fraction: 0.1,       // tempo's own: held-out D* for the metrics
            tolerance: 2,            // tempo's own: boundary matching within ±2 steps
            trace_trajectories: 8,
            seed: 0,
        };
        // With a small fraction of Table A9's budget, α > 0 from the first step keeps every code
        // at the prior (posterior collapse): the codes become useful to the decoder only after a
        // few hundred free steps. So α is 0 for `kl_warmup` steps and then ramps to its value,
        // and the lr is higher (docs/presets.md).
        let cpu = MetaConfig {
            layer: 2, // L/2 of the cpu base's 4 blocks
            steps: 3000,
            batch: 64,
            lr: 3e-3,
            kl_warmup: 1000,
            ..paper.clone()
        };
        match preset {
            Preset::Paper => paper,
            Preset::Cpu => cpu,
            // The shortest budget at which the ci base's switches align (docs/presets.md).
            Preset::Ci => MetaConfig {
                steps: 1500,
                kl_warmup: 500,
                ..cpu
            },
        }
    }

    fn check(&self) -> Result<(), ConfigError> {
        if self.embedder == Embedder::Bidirectional && !self.n_s.is_multiple_of(2) {
            return Err(ConfigError::invalid(
                "n_s",
                format!(
                    "must be even with meta.embedder = \"bidirectional\" (n_s/2 per direction), got {}",
                    self.n_s
                ),
            ));
        }
        Ok(())
    }
}

/// The metacontroller's initial weights.
pub const INIT: Stream = Stream::new("meta", "init");
/// The split of D* into training and held-out trajectories.
pub const SPLIT: Stream = Stream::new("meta", "split");
/// The order of the training batches.
pub const BATCHES: Stream = Stream::new("meta", "batches");
/// The reparameterisation (and Gumbel) noise of each training step.
pub const NOISE: Stream = Stream::new("meta", "noise");
/// The stage's streams.
pub const STREAMS: &[Stream] = &[INIT, SPLIT, BATCHES, NOISE];

/// `meta`: the metacontroller. On a frozen base it reads the `base` job; co-training starts from
/// a fresh base (App. C.4.2), so it needs no base job, but its hash then covers the base
/// architecture itself.
pub struct MetaStage;

impl Stage for MetaStage {
    fn name(&self) -> &'static str {
        "meta"
    }

    fn about(&self) -> &'static str {
        "Train the metacontroller on D* through the base (frozen or co-trained) and measure its \
         switching: rate, distortion, switches, boundary F1, code reuse (Figs. 6-7)"
    }

    fn inputs(&self) -> &'static [&'static str] {
        &["data", "base"]
    }

    fn upstream(&self, config: &Config) -> Vec<&'static str> {
        match config.meta.base {
            BaseMode::Frozen => vec!["data", "base"],
            BaseMode::Cotrain => vec!["data"],
        }
    }

    fn section(&self, config: &Config) -> toml::Value {
        sections(config, &self.reads(config))
    }

    fn reads(&self, config: &Config) -> Vec<&'static str> {
        match config.meta.base {
            BaseMode::Frozen => vec!["meta"],
            BaseMode::Cotrain => vec!["meta", "base"],
        }
    }

    fn outputs(&self) -> &'static [&'static str] {
        &["meta.safetensors", "traces.mcap"]
    }

    fn streams(&self) -> &'static [Stream] {
        STREAMS
    }

    fn check(&self, config: &Config) -> Result<(), ConfigError> {
        let (m, b) = (&config.meta, &config.base);
        super::layer_exists("meta.layer", m.layer, config)?;
        if m.obs_weight > 0.0 && b.obs_weight == 0.0 {
            return Err(ConfigError::invalid(
                "meta.obs_weight",
                "needs a base with an observation head: set base.obs_weight > 0 too",
            ));
        }
        Ok(())
    }

    fn memory(&self, config: &Config) -> Option<crate::stages::Memory> {
        Some(crate::stages::Memory::transformer(
            "meta.batch",
            config.meta.batch,
            config,
        ))
    }

    fn run(&self, config: &Config, job: &JobContext) -> Result<Metrics> {
        super::metrics(&run(config, job)?)
    }
}

/// What the meta stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct MetaReport {
    pub final_train: MetaParts,
    pub metrics: metrics::MetaMetrics,
    pub seconds: f64,
}

/// Trains on the data job's D* (through the base job's model, or a fresh base when co-training)
/// and writes `meta.safetensors` and `traces.mcap` beside the loop's files in the job's folder.
pub fn run(config: &Config, job: &JobContext) -> Result<MetaReport> {
    let start = std::time::Instant::now();
    let base = match config.meta.base {
        BaseMode::Frozen => base::load(config, job.upstream_dir("base")?)?,
        BaseMode::Cotrain => BaseModel::new(&config.env, &config.base)?,
    };
    let data_path = job.upstream_dir("data")?.join(Kind::DStar.file_name());
    let data = read_mcap(&data_path)?;
    let mut model = MetaModel::new(config, base)?;
    let (train_idx, val_idx) = split(
        data.trajectories.len(),
        config.meta.val_fraction,
        SPLIT.seed(config.meta.seed, &[]),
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
    let final_train = train::train(config, &mut model, &data, train_idx, Some(&job.dir), job)?;
    let (metrics, traces) = metrics::evaluate(config, &model, &data, &val_idx);
    crate::tensor::io::save(&model.base.store, &job.dir.join("meta.safetensors"))?;
    let trace_file = job.dir.join("traces.mcap");
    if trace_file.exists() {
        // Left by an attempt that died before its summary: this run's traces replace it.
        std::fs::remove_file(&trace_file)?;
    }
    traces::write_traces(
        &trace_file,
        &traces[..traces.len().min(config.meta.trace_trajectories)],
    )?;
    Ok(MetaReport {
        final_train,
        metrics,
        seconds: start.elapsed().as_secs_f64(),
    })
}
