//! Generating D and D* with the environment's expert: the `data` stage.
//!
//! Every episode draws from its own random stream, derived from (data seed, dataset kind, task,
//! episode), so a dataset is identical whatever the thread count.

use super::{Dataset, DatasetMeta};
use crate::config::Config;
use crate::env::{LayoutStats, Status, Trajectory};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// Which of the two datasets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Kind {
    /// The pretraining data: ε-noisy expert (`data.epsilon`), `data.episodes_per_task` per task.
    D,
    /// The metacontroller data: clean expert (ε = 0), `data.star_episodes_per_task` per task.
    DStar,
}

impl Kind {
    /// The dataset's file name in a data job's folder.
    pub fn file_name(self) -> &'static str {
        match self {
            Kind::D => "D.mcap",
            Kind::DStar => "Dstar.mcap",
        }
    }

    /// The name stored in the file's metadata.
    pub fn label(self) -> &'static str {
        match self {
            Kind::D => "D",
            Kind::DStar => "D*",
        }
    }

    /// Parses [`Kind::label`].
    pub fn from_label(s: &str) -> Option<Kind> {
        match s {
            "D" => Some(Kind::D),
            "D*" => Some(Kind::DStar),
            _ => None,
        }
    }

    fn stream(self) -> u64 {
        match self {
            Kind::D => 0,
            Kind::DStar => 1,
        }
    }
}

/// Generates dataset `kind` for `config`, in parallel over episodes.
pub fn generate(config: &Config, kind: Kind) -> anyhow::Result<Dataset> {
    let rules = config.env.rules();
    let tasks = rules
        .tasks(&config.data.tasks)
        .map_err(|e| anyhow::anyhow!("data.tasks: {e}"))?;
    let (per_task, epsilon) = match kind {
        Kind::D => (config.data.episodes_per_task, config.data.epsilon),
        Kind::DStar => (config.data.star_episodes_per_task, 0.0),
    };
    let total = tasks.len() * per_task;
    let pb = crate::progress::bar(total as u64, kind.label());
    let seed = config.data.seed;
    let results: Vec<anyhow::Result<(Trajectory, LayoutStats)>> = (0..total)
        .into_par_iter()
        .map(|i| {
            let (task, ep) = (i / per_task, i % per_task);
            let stream = crate::seed::derive(seed, &[kind.stream(), task as u64, ep as u64]);
            let mut rng = ChaCha8Rng::seed_from_u64(stream);
            let mut stats = LayoutStats::default();
            let t = rules.demonstrate(&tasks[task], task as u16, epsilon, &mut rng, &mut stats)?;
            pb.inc(1);
            Ok((t, stats))
        })
        .collect();
    pb.finish_and_clear();
    let mut layouts = LayoutStats::default();
    let mut trajectories = Vec::with_capacity(total);
    for r in results {
        let (t, s) = r?;
        layouts.merge(&s);
        trajectories.push(t);
    }
    Ok(Dataset {
        meta: DatasetMeta {
            kind,
            epsilon,
            seed,
            env: config.env.clone(),
            tasks,
            config_toml: config.to_toml(),
            layouts,
        },
        trajectories,
    })
}

/// Headline numbers of one dataset.
#[derive(Clone, Debug, Serialize)]
pub struct DatasetSummary {
    pub kind: &'static str,
    pub episodes: usize,
    pub steps: usize,
    pub mean_length: f64,
    pub max_length: usize,
    pub success_rate: f64,
    /// `KIND_rate` per failure kind of the environment (the grid: `wrong_colour_rate`).
    #[serde(flatten)]
    pub failure_rates: BTreeMap<String, f64>,
    pub truncated_rate: f64,
    /// Layouts rejected as blocked, per accepted layout.
    pub rejected_blocked: u64,
    /// Layouts rejected as too long for T, per accepted layout.
    pub rejected_too_long: u64,
    pub seconds: f64,
    pub bytes: u64,
}

impl DatasetSummary {
    /// The summary of `d`, which took `seconds` to make and `bytes` on disk.
    pub fn of(d: &Dataset, seconds: f64, bytes: u64) -> Self {
        let n = d.trajectories.len().max(1) as f64;
        let rate = |o: Status| d.trajectories.iter().filter(|t| t.outcome == o).count() as f64 / n;
        DatasetSummary {
            kind: d.meta.kind.label(),
            episodes: d.trajectories.len(),
            steps: d.steps(),
            mean_length: d.steps() as f64 / n,
            max_length: d
                .trajectories
                .iter()
                .map(Trajectory::len)
                .max()
                .unwrap_or(0),
            success_rate: rate(Status::Success),
            failure_rates: d
                .meta
                .env
                .rules()
                .failure_kinds()
                .iter()
                .map(|k| (format!("{k}_rate"), rate(Status::Failed(k))))
                .collect(),
            truncated_rate: rate(Status::Truncated),
            rejected_blocked: d.meta.layouts.blocked,
            rejected_too_long: d.meta.layouts.too_long,
            seconds,
            bytes,
        }
    }
}

impl std::fmt::Display for DatasetSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:>2}: {} episodes, {} steps (mean {:.1}, max {}), success {:.3},{} \
             truncated {:.3}; layouts rejected: {} blocked, {} too long; {:.1} s, {:.1} MiB",
            self.kind,
            self.episodes,
            self.steps,
            self.mean_length,
            self.max_length,
            self.success_rate,
            self.failure_rates
                .iter()
                .map(|(k, r)| format!(" {} {r:.3},", k.trim_end_matches("_rate").replace('_', " ")))
                .collect::<String>(),
            self.truncated_rate,
            self.rejected_blocked,
            self.rejected_too_long,
            self.seconds,
            self.bytes as f64 / (1 << 20) as f64
        )
    }
}

/// What the data stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct DataSummary {
    pub d: DatasetSummary,
    pub d_star: DatasetSummary,
}

/// The data stage: writes `D.mcap` and `Dstar.mcap` into `dir` (which must not hold them yet).
pub fn run_stage(config: &Config, dir: &Path) -> anyhow::Result<DataSummary> {
    std::fs::create_dir_all(dir)?;
    let one = |kind: Kind| -> anyhow::Result<DatasetSummary> {
        let path = dir.join(kind.file_name());
        anyhow::ensure!(
            !path.exists(),
            "{} already exists: refusing to overwrite it (choose another --out or remove it)",
            path.display()
        );
        let start = Instant::now();
        let dataset = generate(config, kind)?;
        super::write_mcap(&path, &dataset, config.data.trace_episodes)?;
        let bytes = std::fs::metadata(&path)?.len();
        Ok(DatasetSummary::of(
            &dataset,
            start.elapsed().as_secs_f64(),
            bytes,
        ))
    };
    Ok(DataSummary {
        d: one(Kind::D)?,
        d_star: one(Kind::DStar)?,
    })
}
