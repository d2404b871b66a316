//! A finished (or partly finished) sweep store as the analysis reads it: its plan, each job's
//! configuration and summary, and each run's condition (docs/analysis.md, "Conditions").
//!
//! The rows are those of the store's index (`index.jsonl`): a run's labels and the scalar
//! metrics of its jobs. The analysis also needs what the index leaves out (learning curves,
//! per-layer lists), so it reads the summaries themselves through the same plan.

use crate::stages::Config;
use crate::stages::meta::BaseMode;
use crate::stages::rl::RlMethod;
use crate::sweep::plan::{Job, Plan, describe};
use crate::sweep::store::Store;
use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A job of the plan with its configuration (what the analysis reads of it).
pub struct JobView<'a> {
    job: &'a Job,
    /// The job's configuration.
    pub config: crate::Config,
}

impl std::ops::Deref for JobView<'_> {
    type Target = Job;
    fn deref(&self) -> &Job {
        self.job
    }
}

/// A sweep store opened for analysis.
pub struct Sweep {
    /// The store folder, `results/NAME`.
    pub root: PathBuf,
    /// The plan the store was last run or submitted with.
    pub plan: Plan,
    /// The summary of every finished job, by job id.
    pub summaries: BTreeMap<String, serde_json::Value>,
}

/// One run seen through its condition: the run's labels minus the seed.
pub struct RunView<'a> {
    /// The run as planned.
    pub run: &'a crate::sweep::plan::Run,
    /// `key=value` of every label but the seed (`ablation=frozen, meta.kl_weight=0.17`).
    pub condition: String,
    /// The labels the condition names, in the plan's order.
    pub labels: crate::sweep::plan::Labels,
    /// The run's seed label, when the sweep has seeds.
    pub seed: Option<u64>,
}

/// Which metacontroller a meta job trains (the frontier's families, docs/analysis.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Family {
    /// Learned switching on the frozen base: the paper's method.
    Frozen,
    /// Learned switching with the base trained alongside (App. C.4.2).
    Cotrained,
    /// β ≡ 1 (App. C.5.4), on either base.
    Forced,
    /// The CompILE baseline (a `compile` job, App. C.4.3).
    Compile,
}

impl Family {
    /// The family of a meta job's configuration (compile jobs are [`Family::Compile`] whatever
    /// their `meta` section says: the analysis sets it by their stage).
    pub fn of(config: &Config) -> Family {
        if config.meta.forced_switch {
            Family::Forced
        } else if config.meta.base == BaseMode::Cotrain {
            Family::Cotrained
        } else {
            Family::Frozen
        }
    }

    /// The name used in tables and legends.
    pub fn name(self) -> &'static str {
        match self {
            Family::Frozen => "frozen",
            Family::Cotrained => "co-trained",
            Family::Forced => "forced switching",
            Family::Compile => "CompILE",
        }
    }
}

/// What an rl job trains: internal RL on one metacontroller family, or raw-action RL.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum RlKind {
    /// Internal RL over the codes of a metacontroller of this family.
    Internal(Family),
    /// Raw-action RL fine-tuning the base model (App. C.5.3).
    Raw,
}

impl RlKind {
    /// The kind of an rl job's configuration.
    pub fn of(config: &Config) -> RlKind {
        match config.rl.method {
            RlMethod::Internal => RlKind::Internal(Family::of(config)),
            RlMethod::Raw => RlKind::Raw,
            RlMethod::Compile => RlKind::Internal(Family::Compile),
        }
    }

    /// The name used in tables and legends.
    pub fn name(self) -> String {
        match self {
            RlKind::Internal(f) => format!("internal RL ({})", f.name()),
            RlKind::Raw => "raw-action RL".into(),
        }
    }
}

impl Sweep {
    /// Opens `root`, refreshing its index first so that the analysis and `index.csv` agree.
    pub fn open(root: &Path) -> Result<Sweep> {
        if !root.is_dir() {
            bail!(
                "{} is not a sweep store (run `tempo run sweeps/NAME.toml` to make results/NAME)",
                root.display()
            );
        }
        let store = Store::at(root);
        let plan = store.load_plan()?;
        if plan.runs.is_empty() {
            bail!("{}: the plan has no runs", root.display());
        }
        if root.join("jobs").is_dir() {
            store
                .write_index(&plan)
                .with_context(|| format!("cannot refresh the index of {}", root.display()))?;
        }
        let mut summaries = BTreeMap::new();
        for job in &plan.jobs {
            if let Some(m) = store.metrics(&job.id) {
                summaries.insert(job.id.clone(), serde_json::Value::Object(m));
            }
        }
        Ok(Sweep {
            root: root.to_path_buf(),
            plan,
            summaries,
        })
    }

    /// Every run with its condition.
    pub fn runs(&self) -> Vec<RunView<'_>> {
        self.plan
            .runs
            .iter()
            .map(|run| {
                let labels = self.plan.labels(run);
                let seed = labels
                    .iter()
                    .find(|(k, _)| k == "seed")
                    .and_then(|(_, v)| v.as_integer())
                    .map(|s| s as u64);
                let rest: Vec<_> = labels.into_iter().filter(|(k, _)| k != "seed").collect();
                RunView {
                    run,
                    condition: if rest.is_empty() {
                        "all".into()
                    } else {
                        describe(&rest)
                    },
                    labels: rest,
                    seed,
                }
            })
            .collect()
    }

    /// The finished jobs of `stage` with their summaries, in plan order.
    pub fn finished(&self, stage: &str) -> Vec<(JobView<'_>, &serde_json::Value)> {
        self.plan
            .jobs
            .iter()
            .filter(|j| j.stage() == stage)
            .filter_map(|j| self.summaries.get(&j.id).map(|s| (self.view(j), s)))
            .collect()
    }

    /// A job with its configuration.
    pub fn view<'a>(&'a self, job: &'a Job) -> JobView<'a> {
        JobView {
            job,
            config: self.plan.job_config(job),
        }
    }

    /// Whether the plan has any job of `stage` (finished or not).
    pub fn plans(&self, stage: &str) -> bool {
        self.plan.jobs.iter().any(|j| j.stage() == stage)
    }

    /// The folder of job `id`.
    pub fn job_dir(&self, id: &str) -> PathBuf {
        Store::at(&self.root).job_dir(id)
    }

    /// Finished jobs over planned jobs, per stage, in plan order.
    pub fn progress(&self) -> Vec<(String, usize, usize)> {
        let mut out: Vec<(String, usize, usize)> = Vec::new();
        for job in &self.plan.jobs {
            let done = self.summaries.contains_key(&job.id) as usize;
            match out.iter_mut().find(|(s, _, _)| *s == job.stage()) {
                Some(e) => {
                    e.1 += done;
                    e.2 += 1;
                }
                None => out.push((job.stage().to_string(), done, 1)),
            }
        }
        out
    }
}

/// The number at `path` (dotted: `metrics.f1`) of a summary; None when absent or not a number.
pub fn number(summary: &serde_json::Value, path: &str) -> Option<f64> {
    path.split('.')
        .try_fold(summary, |v, k| v.get(k))
        .and_then(|v| v.as_f64())
}
