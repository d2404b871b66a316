//! The `base` stage: the pretrained autoregressive model (docs/paper.md, "Base model"; Eq. 5,
//! Tables A4, A16), trained on D, then measured in the environment the way that means something
//! for a model never told its task (task-agnostic success, see [`crate::eval`]).
//!
//! [`model`] is the network with residual-stream access, [`policy`] runs it as a policy with an
//! optional intervention at one layer (what the controllers and the metacontroller use), and
//! [`train`] is its objective on the one training loop.

pub mod model;
pub mod policy;
pub mod train;

pub use model::{BaseModel, LossParts, WEIGHTS};

use super::{Config, Metrics, Stage, metrics};
use crate::config::{ConfigError, Preset, Section};
use crate::data::{Dataset, Kind, read_mcap};
use crate::env::ObsEncoding;
use crate::eval::{RolloutSpec, RolloutStats, rollout};
use crate::job::JobContext;
use crate::seed::Stream;
use crate::train::LrDecay;
use anyhow::Result;
use policy::ModelPolicy;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;
use train::TrainSummary;

crate::section! {
    /// The base autoregressive model and its training (Eq. 5, Tables A4, A16).
    pub struct BaseConfig {
        /// Observation encoding fed to the model (stored datasets are encoding-free).
        pub obs: ObsEncoding,
        /// Transformer blocks L.
        #[range = ints(1, 64)]
        pub layers: usize,
        /// Residual width n_e.
        #[range = at_least(1)]
        pub width: usize,
        /// Attention heads (head dimension = width / heads).
        #[range = at_least(1)]
        pub heads: usize,
        /// MLP hidden size (a multiple of `width`).
        #[range = at_least(1)]
        pub mlp: usize,
        /// T5 relative-position buckets of the attention bias (0: none).
        #[range = ints(0, 1024)]
        pub rel_buckets: usize,
        /// Also learn absolute position embeddings (the paper uses only the relative bias).
        pub abs_pos: bool,
        /// Variance scaling of every initialiser.
        #[range = open_closed(0.0, 100.0)]
        pub init_scale: f64,
        /// Feed the previous action as an input (docs/paper.md, Q6).
        pub prev_action: bool,
        /// λ: weight of the next-observation loss (a categorical over the agent's next cell, the
        /// only part of o_{t+1} that changes within an episode).
        #[range = closed(0.0, 100.0)]
        pub obs_weight: f64,
        /// Optimiser steps.
        #[range = at_least(1)]
        pub steps: usize,
        /// Trajectories per batch.
        #[range = at_least(1)]
        pub batch: usize,
        /// AdamW learning rate (the peak, with a warm-up or a decay).
        #[range = open(0.0, 1.0)]
        pub lr: f64,
        /// Steps of linear warm-up from 0 to `lr` (0: none; fewer than `steps`).
        #[range = at_least(0)]
        #[since = 0]
        pub lr_warmup: usize,
        /// The learning rate after the warm-up: `constant`, or `cosine` (a half cosine from `lr`
        /// down towards 0 at the last step).
        #[since = LrDecay::Constant]
        pub lr_decay: LrDecay,
        /// Shards of each batch, their gradients taken in parallel and summed in order: a fixed
        /// count, so the numbers are the same on any number of threads (1: one tape per step).
        #[range = ints(1, 64)]
        #[since = 1]
        pub shards: usize,
        /// AdamW decoupled weight decay.
        #[range = closed(0.0, 100.0)]
        pub weight_decay: f64,
        /// Gradient clipping by global norm (0: off).
        #[range = closed(0.0, f64::INFINITY)]
        pub grad_clip: f64,
        /// Fraction of D held out for validation (0: none, so no validation numbers, no early
        /// stopping, and the last weights are the best).
        #[range = half_open(0.0, 0.9)]
        pub val_fraction: f64,
        /// Steps between validation, metrics and checkpoints.
        #[range = at_least(1)]
        pub eval_every: usize,
        /// Stop after this many validations without a better validation NLL (0: never stop early).
        #[range = at_least(0)]
        pub patience: usize,
        /// Episodes per evaluation rollout.
        #[range = at_least(1)]
        pub eval_episodes: usize,
        /// Sample rollout actions greedily (arg max) rather than from the policy.
        pub greedy: bool,
        /// Seed of initialisation, batching and rollouts.
        #[range = at_least(0)]
        pub seed: u64,
    }
}

impl Section for BaseConfig {
    fn preset(preset: Preset) -> Self {
        let paper = BaseConfig {
            obs: ObsEncoding::Paper, // App. A.1: one-hot G²(W+O+1) = 637
            layers: 6,               // Table A4: depth 6
            width: 256,              // Table A4: n_e 256
            heads: 4,                // Table A4: 4 heads of dimension 64
            mlp: 512,                // Table A4: MLP hidden 512, ReLU
            rel_buckets: 32,         // Table A16: relative positional encodings, 32 buckets
            abs_pos: false,          // Table A16: only relative attention biases
            init_scale: 0.1,         // Table A16: variance scaling 0.1
            prev_action: false,      // Eq. 5 conditions on o_{1:t} only (Q6)
            obs_weight: 0.0,         // Table A4: λ searched over [0, 0.01]
            steps: 256_000,          // Table A4
            batch: 1024,             // Table A4
            lr: 3e-4,                // Table A4: AdamW, constant
            lr_warmup: 0,            // Table A4: constant
            lr_decay: LrDecay::Constant,
            shards: 4,          // tempo's own: docs/presets.md, "Shards"
            weight_decay: 0.03, // Table A4
            grad_clip: 0.0,     // not in the paper
            val_fraction: 0.02, // tempo's own: held-out D for validation NLL
            eval_every: 4000,
            patience: 0, // the paper trains a fixed budget
            eval_episodes: 1000,
            greedy: false,
            seed: 0,
        };
        // Departures from the paper, chosen by measurement so that a small model learns the tasks
        // in minutes on 2 cores (docs/presets.md).
        let cpu = BaseConfig {
            obs: ObsEncoding::Egocentric,
            prev_action: true,
            layers: 4,
            width: 64,
            mlp: 128, // 2 × width, as 512 = 2 × 256 in Table A4
            // A warm-up and a cosine decay over 32,000 steps with weight decay 0.1: task-agnostic
            // success 0.90 in 25 minutes on 2 cores, where 8,000 steps at a constant rate and
            // decay 0.03 reached 0.48–0.64 (docs/presets.md, "The search for a steerable base").
            steps: 32_000,
            batch: 64,
            lr: 2e-3,
            lr_warmup: 1000,
            lr_decay: LrDecay::Cosine,
            weight_decay: 0.1,
            grad_clip: 1.0,
            eval_every: 500,
            patience: 6,
            eval_episodes: 500,
            greedy: true, // arg-max rollouts: a task-blind imitator's sampling noise ends episodes
            ..paper
        };
        match preset {
            Preset::Paper => paper,
            Preset::Cpu => cpu,
            // The claims test's base keeps the constant rate and Table A4's decay.
            Preset::Ci => BaseConfig {
                width: 32,
                mlp: 64,
                steps: 4000,
                lr_warmup: paper.lr_warmup,
                lr_decay: paper.lr_decay,
                weight_decay: paper.weight_decay,
                patience: 4,
                eval_episodes: 300,
                ..cpu
            },
        }
    }

    fn check(&self) -> Result<(), ConfigError> {
        if self.lr_warmup >= self.steps {
            return Err(ConfigError::invalid(
                "lr_warmup",
                format!(
                    "must be fewer than base.steps = {}, got {}",
                    self.steps, self.lr_warmup
                ),
            ));
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(ConfigError::invalid(
                "heads",
                format!(
                    "must divide base.width = {}, got {}",
                    self.width, self.heads
                ),
            ));
        }
        if !self.mlp.is_multiple_of(self.width) {
            return Err(ConfigError::invalid(
                "mlp",
                format!(
                    "must be a positive multiple of base.width = {}, got {}",
                    self.width, self.mlp
                ),
            ));
        }
        Ok(())
    }
}

/// The model's initial weights.
pub const INIT: Stream = Stream::new("base", "init");
/// The split of D into training and validation trajectories.
pub const SPLIT: Stream = Stream::new("base", "split");
/// The order of the training batches.
pub const BATCHES: Stream = Stream::new("base", "batches");
/// The episodes of the evaluation rollouts.
pub const ROLLOUT_EPISODES: Stream = Stream::new("base", "rollout episodes");
/// The actions sampled in the evaluation rollouts (unless greedy).
pub const ROLLOUT_ACTIONS: Stream = Stream::new("base", "rollout actions");
/// The stage's streams.
pub const STREAMS: &[Stream] = &[INIT, SPLIT, BATCHES, ROLLOUT_EPISODES, ROLLOUT_ACTIONS];

/// `base`: the pretrained autoregressive model.
pub struct BaseStage;

impl Stage for BaseStage {
    fn name(&self) -> &'static str {
        "base"
    }

    fn about(&self) -> &'static str {
        "Pretrain the base model on DATA/D.mcap (resumable) and measure it in the environment"
    }

    fn inputs(&self) -> &'static [&'static str] {
        &["data"]
    }

    fn outputs(&self) -> &'static [&'static str] {
        &[WEIGHTS]
    }

    fn streams(&self) -> &'static [Stream] {
        STREAMS
    }

    fn check(&self, config: &Config) -> Result<(), ConfigError> {
        if config.env.kind == crate::env::EnvKind::Ant && config.base.obs == ObsEncoding::Egocentric
        {
            return Err(ConfigError::invalid(
                "base.obs",
                "`egocentric` centres the grid's map on the agent; ant-pinpad has no such map: \
                 set base.obs = \"paper\" (`--env ant` does)",
            ));
        }
        Ok(())
    }

    fn memory(&self, config: &Config) -> Option<crate::stages::Memory> {
        Some(crate::stages::Memory::transformer(
            "base.batch",
            config.base.batch,
            config,
        ))
    }

    fn run(&self, config: &Config, job: &JobContext) -> Result<Metrics> {
        metrics(&run(config, job.upstream_dir("data")?, job)?)
    }
}

/// What the base stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct BaseReport {
    pub train: TrainSummary,
    /// Pretraining tasks, task-agnostic: success when the colours complete any of them.
    pub pretrain: RolloutStats,
    /// The post-training task (expected near zero: its transitions were never seen).
    pub post: RolloutStats,
    pub rollout_steps_per_s: f64,
}

/// Rollout statistics of `model` on `tasks` (`base.eval_episodes` episodes).
pub fn measure(
    config: &Config,
    model: &BaseModel,
    tasks: Vec<Vec<u8>>,
    task_agnostic: bool,
) -> Result<RolloutStats> {
    let seed = config.base.seed;
    let spec = RolloutSpec {
        input: model.input.clone(),
        tasks,
        task_agnostic,
        episodes: config.base.eval_episodes,
        batch: 256,
        seed: ROLLOUT_EPISODES.seed(seed, &[]),
    };
    let actions = ROLLOUT_ACTIONS.seed(seed, &[]);
    rollout(
        &spec,
        &mut ModelPolicy::new(model, config.base.greedy, actions),
    )
}

/// Trains the base model on `data_dir/D.mcap` into the job's folder and measures it.
pub fn run(config: &Config, data_dir: &Path, job: &JobContext) -> Result<BaseReport> {
    let data = read_mcap(&data_dir.join(Kind::D.file_name()))?;
    let (model, train) = train::train(config, &data, job)?;
    let rules = &model.input.rules;
    let pre_tasks = rules
        .tasks(&config.data.tasks)
        .map_err(anyhow::Error::msg)?;
    let start = Instant::now();
    let pretrain = measure(config, &model, pre_tasks, true)?;
    let post = measure(config, &model, vec![rules.post_task()], false)?;
    let steps = (pretrain.mean_length + post.mean_length) * config.base.eval_episodes as f64;
    Ok(BaseReport {
        train,
        pretrain,
        post,
        rollout_steps_per_s: steps / start.elapsed().as_secs_f64(),
    })
}

/// The trained base model of a base job's folder, for the stages downstream of it.
pub fn load(config: &Config, base_dir: &Path) -> Result<BaseModel> {
    BaseModel::load(&config.env, &config.base, &base_dir.join(WEIGHTS))
}

/// What the stages that study a trained base read: the model of the job's `base` upstream and
/// the D* of its `data` upstream.
pub fn load_with_dstar(config: &Config, job: &JobContext) -> Result<(BaseModel, Dataset)> {
    let model = load(config, job.upstream_dir("base")?)?;
    let data = read_mcap(&job.upstream_dir("data")?.join(Kind::DStar.file_name()))?;
    Ok((model, data))
}
