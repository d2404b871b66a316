//! The one interface between the sweep framework and the pipeline's stages (the "execute" step).
//!
//! Every stage (data → base → {probe, control} → meta | compile → rl) implements [`Stage`]: it
//! says which upstream stages it reads, which part of the configuration its output depends on
//! (exactly what its job hash covers), and how to produce its artifacts. The planner, the local
//! scheduler and the Slurm worker only ever talk to stages through this trait and a [`Registry`],
//! so a new stage plugs in by implementing it and adding one line to [`Registry::standard`].

use crate::config::Config;
use std::collections::BTreeMap;
use std::fmt::Display;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

/// A job's headline numbers (written to `metrics.json`; scalar entries go into the run index).
pub type Metrics = serde_json::Map<String, serde_json::Value>;

/// One pipeline stage, run as many jobs (one per distinct config section and upstream).
pub trait Stage: Send + Sync {
    /// The stage's name in sweep files, job ids and the index: `data`, `base`, `meta`, ….
    fn name(&self) -> &'static str;

    /// The stages whose finished outputs this one reads, for this configuration (e.g. `rl` needs
    /// `meta` only when `rl.method = "internal"`).
    fn upstream(&self, config: &Config) -> Vec<&'static str>;

    /// The part of the configuration the stage's output depends on. The job hash covers exactly
    /// this value (plus upstream hashes), so it must include every key `run` reads and no other:
    /// a key left out is a stale cache, a key put in is a needless re-run.
    fn section(&self, config: &Config) -> toml::Value;

    /// Version of what the stage writes; bump it when outputs change meaning so stored jobs
    /// made by older code are not reused.
    fn version(&self) -> u32 {
        1
    }

    /// Produces the job's artifacts under [`JobContext::dir`] and returns its metrics. Errors
    /// and panics are caught and recorded by the scheduler; they never stop the sweep.
    fn run(&self, ctx: &JobContext) -> anyhow::Result<Metrics>;
}

/// What a running job gets: its configuration, a folder to write, its upstream outputs, threads.
/// Long loops show progress with [`crate::progress::bar`]; under `tempo run` those bars join
/// the scheduler's display below the overall and per-job lines.
pub struct JobContext<'a> {
    /// The job's id (`data-3fa19c0d2b7e4a11`).
    pub id: &'a str,
    /// The resolved configuration of (the first) run that needs this job.
    pub config: &'a Config,
    /// The folder to write artifacts into; renamed into place only when `run` returns Ok.
    pub dir: &'a Path,
    /// Finished folders of the upstream jobs, by stage name.
    pub upstream: &'a BTreeMap<String, PathBuf>,
    /// Compute threads this job may use; `run` already executes inside a rayon pool this size.
    pub threads: usize,
    pub(crate) log: Mutex<File>,
    pub(crate) stop: &'a AtomicBool,
}

impl JobContext<'_> {
    /// Appends a line to the job's `log.txt`.
    pub fn log(&self, message: impl Display) {
        let mut f = self.log.lock().unwrap_or_else(|e| e.into_inner());
        // A log line that cannot be written must not fail the job; the metrics are what count.
        let _ = writeln!(f, "{message}");
    }

    /// The finished folder of an upstream stage, or an error naming the job and the stage.
    pub fn upstream_dir(&self, stage: &str) -> anyhow::Result<&Path> {
        self.upstream
            .get(stage)
            .map(PathBuf::as_path)
            .ok_or_else(|| anyhow::anyhow!("job {}: no upstream `{stage}` job", self.id))
    }

    /// True once the user asked to stop (Ctrl-C): long stages may return early with an error.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

/// The stages a sweep can run, by name, in pipeline order.
pub struct Registry {
    stages: Vec<Box<dyn Stage>>,
}

impl Registry {
    /// A registry of the given stages (tests and benches build their own).
    pub fn new(stages: Vec<Box<dyn Stage>>) -> Registry {
        Registry { stages }
    }

    /// The pipeline's stages, as they land: data → base → {probe, control} → meta | compile → rl.
    pub fn standard() -> Registry {
        Registry::new(super::pipeline::stages())
    }

    /// The registry a sweep file asks for: its `[selftest]` stages, or the pipeline's.
    pub fn for_spec(spec: &super::SweepSpec) -> Registry {
        match &spec.selftest {
            Some(t) => t.registry(),
            None => Registry::standard(),
        }
    }

    /// The stage of that name.
    pub fn get(&self, name: &str) -> Option<&dyn Stage> {
        self.stages
            .iter()
            .find(|s| s.name() == name)
            .map(|b| b.as_ref())
    }

    /// Every stage name, in pipeline order.
    pub fn names(&self) -> Vec<&'static str> {
        self.stages.iter().map(|s| s.name()).collect()
    }
}
