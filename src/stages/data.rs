//! The `data` stage: expert demonstrations D (ε-noisy) and D* (clean) of the pretraining tasks as
//! MCAP files (docs/paper.md, "Expert data").
//!
//! Every episode draws from its own random stream, derived from (data seed, dataset kind, task,
//! episode), so a dataset is identical whatever the thread count.

use super::{Config, Metrics, Stage, metrics, sections};
use crate::config::{ConfigError, Preset, Section};
use crate::data::{Dataset, DatasetMeta, DatasetSummary, Kind, read_mcap, write_mcap};
use crate::env::{LayoutStats, Trajectory};
use crate::job::JobContext;
use crate::seed::Stream;
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

crate::section! {
    /// Expert datasets D (ε-noisy) and D* (ε = 0).
    pub struct DataConfig {
        /// Which tasks the expert demonstrates: "pretrain" (Table A1), "post", or colour sequences
        /// such as "0-1-2-3,4-5-6-7".
        pub tasks: String,
        /// Episodes per task in D.
        #[range = at_least(1)]
        pub episodes_per_task: usize,
        /// Episodes per task in D*.
        #[range = at_least(1)]
        pub star_episodes_per_task: usize,
        /// ε of D: on the grid, the probability that the expert's action is replaced by a random
        /// non-terminating one; on the ant, the standard deviation of Gaussian noise on its
        /// controls.
        #[range = half_open(0.0, 1.0)]
        pub epsilon: f64,
        /// Seed of all draws (layouts, tie-breaking, ε-actions).
        #[range = at_least(0)]
        pub seed: u64,
        /// How many episodes per dataset also get a JSON trace channel for Foxglove.
        #[range = at_least(0)]
        pub trace_episodes: usize,
    }
}

impl Section for DataConfig {
    fn preset(preset: Preset) -> Self {
        let paper = DataConfig {
            tasks: "pretrain".into(), // Table A1: the 16 pretraining tasks
            // Not stated in the paper (docs/paper.md, Q1); public re-implementations use 10k.
            episodes_per_task: 10_000,
            star_episodes_per_task: 10_000, // not stated either; same as D
            epsilon: 0.0,                   // App. C.1.1: "ε = 0 by default"
            seed: 0,            // not in the paper (its 10 base-model seeds come from sweeps)
            trace_episodes: 16, // tempo's own: Foxglove traces of the first episodes
        };
        let cpu = DataConfig {
            // The expert is cheap; more data is the lever against overfitting.
            episodes_per_task: 10_000,
            star_episodes_per_task: 1_000,
            // D is slightly noisy so that D* (ε = 0) is the "cleaner" set, as in App. C.4.4.
            epsilon: 0.05,
            ..paper.clone()
        };
        match preset {
            Preset::Paper => paper,
            Preset::Cpu => cpu,
            Preset::Ci => DataConfig {
                episodes_per_task: 2000,
                star_episodes_per_task: 500,
                trace_episodes: 4,
                ..cpu
            },
        }
    }
}

/// `data`: the expert datasets D and D* as MCAP.
pub struct DataStage;

impl Stage for DataStage {
    fn name(&self) -> &'static str {
        "data"
    }

    fn about(&self) -> &'static str {
        "Generate the expert datasets D and D* as MCAP files (DIR/D.mcap, DIR/Dstar.mcap)"
    }

    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }

    /// The datasets depend on the environment's rules and the data settings, nothing else.
    fn section(&self, config: &Config) -> toml::Value {
        sections(config, &["env", "data"])
    }

    fn reads(&self, _config: &Config) -> Vec<&'static str> {
        vec!["env", "data"]
    }

    fn outputs(&self) -> &'static [&'static str] {
        &["D.mcap", "Dstar.mcap"]
    }

    fn streams(&self) -> &'static [Stream] {
        STREAMS
    }

    fn check(&self, config: &Config) -> Result<(), ConfigError> {
        config
            .env
            .rules()
            .tasks(&config.data.tasks)
            .map(|_| ())
            .map_err(|m| ConfigError::invalid("data.tasks", m))
    }

    fn run(&self, config: &Config, job: &JobContext) -> Result<Metrics> {
        let summary = run(config, &job.dir)?;
        job.log(format!("{}\n{}", summary.d, summary.d_star));
        metrics(&summary)
    }
}

/// The draws of D's episode `(task, episode)`: its layout, tie-breaking and ε-actions.
pub const D_EPISODE: Stream = Stream::new("data", "D episode");
/// The draws of D*'s episode `(task, episode)`.
pub const DSTAR_EPISODE: Stream = Stream::new("data", "D* episode");
/// The stage's streams.
pub const STREAMS: &[Stream] = &[D_EPISODE, DSTAR_EPISODE];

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
            let stream = match kind {
                Kind::D => D_EPISODE,
                Kind::DStar => DSTAR_EPISODE,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(stream.seed(seed, &[task as u64, ep as u64]));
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
            config_toml: provenance(config),
            layouts,
        },
        trajectories,
    })
}

/// The configuration a dataset embeds: its job's sections ([`DataStage::section`]) without the
/// keys at their `since` value, so that its bytes depend on the job id alone, not on which run
/// of a sweep made it (the base or control settings of that run) or on keys added since.
fn provenance(config: &Config) -> String {
    let sections = DataStage.section(config);
    toml::to_string(&Config::without_since_values(&sections)).expect("a TOML value serialises")
}

/// What the data stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct DataSummary {
    pub d: DatasetSummary,
    pub d_star: DatasetSummary,
}

/// Writes `D.mcap` and `Dstar.mcap` into `dir`. A dataset file already there is kept when it was
/// generated with this environment and these data settings (an interrupted run resuming), and is
/// never overwritten otherwise.
pub fn run(config: &Config, dir: &Path) -> anyhow::Result<DataSummary> {
    std::fs::create_dir_all(dir)?;
    let one = |kind: Kind| -> anyhow::Result<DatasetSummary> {
        let path = dir.join(kind.file_name());
        let start = Instant::now();
        let dataset = if path.exists() {
            let stored = read_mcap(&path)?;
            let made_with = Config::from_stored(&stored.meta.config_toml, config)?;
            anyhow::ensure!(
                (&made_with.env, &made_with.data) == (&config.env, &config.data),
                "{} already exists and was generated with other settings: refusing to overwrite \
                 it (choose another --out or remove it)",
                path.display()
            );
            stored
        } else {
            let dataset = generate(config, kind)?;
            write_mcap(&path, &dataset, config.data.trace_episodes)?;
            dataset
        };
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
