//! The `base` stage: train on D, then measure the model in the environment the way that means
//! something for a model never told its task (see [`crate::eval`]).

use super::BaseModel;
use super::policy::ModelPolicy;
use super::train::{TrainSummary, train};
use crate::config::Config;
use crate::data::{Kind, read_mcap};
use crate::eval::{RolloutSpec, RolloutStats, rollout};
use anyhow::Result;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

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

/// Rollout statistics of `model` on `tasks`.
pub fn measure(
    config: &Config,
    model: &BaseModel,
    tasks: Vec<Vec<u8>>,
    task_agnostic: bool,
    seed: u64,
) -> Result<RolloutStats> {
    let spec = RolloutSpec {
        input: model.input.clone(),
        tasks,
        task_agnostic,
        episodes: config.base.eval_episodes,
        batch: 256,
        seed,
    };
    rollout(
        &spec,
        &mut ModelPolicy::new(model, config.base.greedy, seed),
    )
}

/// Trains the base model on `data_dir/D.mcap` into `run_dir` and measures it.
pub fn run_stage(config: &Config, data_dir: &Path, run_dir: &Path) -> Result<BaseReport> {
    let data = read_mcap(&data_dir.join(Kind::D.file_name()))?;
    let (model, train) = train(config, &data, run_dir)?;
    let rules = &model.input.rules;
    let pre_tasks = rules
        .tasks(&config.data.tasks)
        .map_err(anyhow::Error::msg)?;
    let start = Instant::now();
    let seed = crate::seed::derive(config.base.seed, &[2]);
    let pretrain = measure(config, &model, pre_tasks, true, seed)?;
    let post = measure(config, &model, vec![rules.post_task()], false, seed)?;
    let steps = (pretrain.mean_length + post.mean_length) * config.base.eval_episodes as f64;
    let report = BaseReport {
        train,
        pretrain,
        post,
        rollout_steps_per_s: steps / start.elapsed().as_secs_f64(),
    };
    super::train::write_summary(run_dir, &report)?;
    Ok(report)
}
