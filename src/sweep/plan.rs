//! Expansion and planning: a [`SweepSpec`] becomes runs (one resolved [`Config`] each), and the
//! runs become a DAG of stage jobs ("expand" and "plan" in the data flow).
//!
//! A job is identified by the hash of (stage name, stage version, store format, the stage's
//! config section, its upstream job ids); a key declared `#[since = …]` is left out of the hash
//! at that value, so a key added later does not change the ids of jobs that do not use it. Runs
//! that agree on everything a stage reads share its job, so a dataset used by forty
//! metacontroller runs is generated once, and a finished job is recognised by its id alone: that
//! is what makes caching, resume and concurrent workers safe.
//!
//! A plan is compact, so that a million runs fit in well under a gigabyte: a run is its cell of
//! the sweep's product ([`Expansion`]) and the positions of its jobs; its labels and its
//! configuration are rebuilt from the cell when asked for ([`Plan::labels`], [`Plan::config`]).
//! Planning streams over the cells and hashes a stage's section only for a combination of the
//! values it reads that it has not seen ([`Stage::reads`](crate::stages::Stage::reads)): the
//! dataset job of a million runs that vary only the metacontroller is hashed once.

use super::spec::{SpecError, SweepSpec, is_label};
use crate::stages::{Config, Registry};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;
use toml::Value;

/// Version of the store layout and of the hash recipe; bump to invalidate every stored job.
pub const FORMAT_VERSION: u32 = 1;

/// Version of `tmp/plan.json`'s layout (a store with an older one is planned again from its
/// sweep file, which gives the same job ids).
pub const PLAN_FORMAT: u32 = 2;

/// Above this many runs `tempo plan`, `run` and `submit` warn: planning stays fast, but the
/// store's index, `tempo status` and the report read every run.
pub const MANY_RUNS: usize = 100_000;

/// A run's coordinates, in file order: grid and zip axis values, `ablation`, `seed`.
pub type Labels = Vec<(String, Value)>;

/// One point of the sweep: a cell of the product and the jobs it needs.
#[derive(Clone, Debug, PartialEq)]
pub struct Run {
    /// Position among the sweep's runs, after excludes (stable for a given sweep file; `--only`
    /// keeps it).
    pub index: usize,
    /// The run's cell of the [`Expansion`].
    cell: u64,
    /// Positions in [`Plan::jobs`] of its jobs, ordered by stage name.
    jobs: Box<[u32]>,
}

/// One stage job of the DAG, shared by every run that needs it.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    /// `STAGE-HASH16`: the job's folder name in the store.
    pub id: String,
    /// Positions in [`Plan::jobs`] of its upstream jobs, ordered by stage name.
    pub upstream: Box<[u32]>,
    /// 0 for jobs without upstream, else 1 + the deepest upstream's level.
    pub level: usize,
    /// Position in [`Plan::runs`] of the first run that needs it: its configuration is the
    /// job's.
    pub run: usize,
}

impl Job {
    /// The stage that runs it (the id's prefix).
    pub fn stage(&self) -> &str {
        self.id
            .rsplit_once('-')
            .map_or(&self.id, |(stage, _)| stage)
    }
}

/// Everything a worker needs to run one job, and what its `job.json` records: written to the
/// store as `tmp/spec/ID.json` when the job is handed to a worker.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobSpec {
    /// `STAGE-HASH16`.
    pub id: String,
    /// The stage that runs it.
    pub stage: String,
    /// The full SHA-256 of the hashed description.
    pub hash: String,
    /// The config section the hash covers.
    pub section: Value,
    /// The configuration of the first run that needs it.
    pub config: Config,
    /// Upstream job id per upstream stage.
    pub upstream: BTreeMap<String, String>,
    /// Its level in the DAG.
    pub level: usize,
}

/// The sweep's runs as a product: the fixed settings and the axes each run takes one value of,
/// copied from the sweep file so that a stored plan rebuilds its runs without it (and a later
/// change of a preset cannot change what a stored run was).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Expansion {
    /// The preset with the sweep's `[set]` applied.
    base: Config,
    /// `[grid]` axes (key, values); the last varies fastest.
    grid: Vec<(String, Vec<Value>)>,
    /// `[zip]` axes, varied together.
    zip: Vec<(String, Vec<Value>)>,
    /// Ablation groups: name and overrides (none declared: empty).
    ablations: Vec<(String, Vec<(String, Value)>)>,
    /// Seeds (none declared: empty).
    seeds: Vec<u64>,
    /// The keys a seed is written to.
    seed_keys: Vec<String>,
}

/// A cell's coordinate on every axis.
struct Point {
    grid: Vec<usize>,
    zip: usize,
    ablation: Option<usize>,
    seed: Option<usize>,
}

impl Expansion {
    fn of(spec: &SweepSpec) -> Expansion {
        let mut base = Config::preset_for(spec.preset, spec.env);
        for e in &spec.set {
            base.set_value(&e.key, e.value.clone())
                .expect("checked when parsing");
        }
        let axes = |axes: &[super::spec::Axis]| {
            axes.iter()
                .map(|a| (a.key.clone(), a.values.clone()))
                .collect()
        };
        Expansion {
            base,
            grid: axes(&spec.grid),
            zip: axes(&spec.zip),
            ablations: spec
                .ablations
                .iter()
                .map(|g| {
                    let set = g.set.iter().map(|e| (e.key.clone(), e.value.clone()));
                    (g.name.clone(), set.collect())
                })
                .collect(),
            seeds: spec.seeds.clone(),
            seed_keys: spec.seed_keys.clone(),
        }
    }

    fn zip_len(&self) -> usize {
        self.zip.first().map_or(1, |(_, v)| v.len())
    }

    /// The number of cells of the product (some are skipped: [`Expansion::skipped`]).
    fn cells(&self) -> u64 {
        let grid: u64 = self.grid.iter().map(|(_, v)| v.len() as u64).product();
        grid * self.zip_len() as u64
            * self.ablations.len().max(1) as u64
            * self.seeds.len().max(1) as u64
    }

    /// The cell's coordinates: grid odometer (last axis fastest), then zip, ablation, seed.
    fn point(&self, cell: u64) -> Point {
        let mut rest = cell;
        let mut digit = |n: usize| {
            let d = (rest % n as u64) as usize;
            rest /= n as u64;
            d
        };
        let seed = (!self.seeds.is_empty()).then(|| digit(self.seeds.len()));
        let ablation = (!self.ablations.is_empty()).then(|| digit(self.ablations.len()));
        let zip = digit(self.zip_len());
        let mut grid: Vec<usize> = self
            .grid
            .iter()
            .rev()
            .map(|(_, v)| digit(v.len()))
            .collect();
        grid.reverse();
        Point {
            grid,
            zip,
            ablation,
            seed,
        }
    }

    /// The value an ablation pins a grid key to.
    fn pinned(&self, p: &Point, key: &str) -> Option<&Value> {
        let (_, set) = &self.ablations[p.ablation?];
        set.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    /// A group that pins a grid axis runs at the axis's first point only.
    fn skipped(&self, p: &Point) -> bool {
        self.grid
            .iter()
            .zip(&p.grid)
            .any(|((key, _), &i)| i > 0 && self.pinned(p, key).is_some())
    }

    /// The overrides of a cell, in the order they apply: axes, the group's, the seed's.
    fn overrides(&self, p: &Point) -> Vec<(&str, Value)> {
        let mut out: Vec<(&str, Value)> = Vec::new();
        for ((key, values), &i) in self.grid.iter().zip(&p.grid) {
            let v = self.pinned(p, key).unwrap_or(&values[i]);
            out.push((key, v.clone()));
        }
        for (key, values) in &self.zip {
            out.push((key, values[p.zip].clone()));
        }
        if let Some(a) = p.ablation {
            for (key, v) in &self.ablations[a].1 {
                out.push((key, v.clone()));
            }
        }
        if let Some(s) = p.seed {
            for key in &self.seed_keys {
                out.push((key, Value::Integer(self.seeds[s] as i64)));
            }
        }
        out
    }

    /// A cell's labels: grid and zip values, `ablation`, `seed`.
    fn labels(&self, p: &Point) -> Labels {
        let mut labels: Labels = Vec::new();
        for ((key, values), &i) in self.grid.iter().zip(&p.grid) {
            let v = self.pinned(p, key).unwrap_or(&values[i]);
            labels.push((key.clone(), v.clone()));
        }
        for (key, values) in &self.zip {
            labels.push((key.clone(), values[p.zip].clone()));
        }
        if let Some(a) = p.ablation {
            labels.push((
                "ablation".into(),
                Value::String(self.ablations[a].0.clone()),
            ));
        }
        if let Some(s) = p.seed {
            labels.push(("seed".into(), Value::Integer(self.seeds[s] as i64)));
        }
        labels
    }

    /// A cell's configuration (not validated).
    fn config(&self, p: &Point) -> Config {
        let mut config = self.base.clone();
        for (key, value) in self.overrides(p) {
            config.set_value(key, value).expect("checked when parsing");
        }
        config
    }

    /// The value each source of variation (every grid axis, the zip, the group, the seed) takes
    /// at a cell.
    fn sources(&self, p: &Point) -> Vec<u32> {
        let mut v: Vec<u32> = p.grid.iter().map(|&i| i as u32).collect();
        v.push(p.zip as u32);
        v.push(p.ablation.unwrap_or(0) as u32);
        v.push(p.seed.unwrap_or(0) as u32);
        v
    }

    /// How many values each source takes, in the order of [`Expansion::sources`].
    fn source_sizes(&self) -> Vec<u64> {
        let mut out: Vec<u64> = self.grid.iter().map(|(_, v)| v.len() as u64).collect();
        out.push(self.zip_len() as u64);
        out.push(self.ablations.len().max(1) as u64);
        out.push(self.seeds.len().max(1) as u64);
        out
    }

    /// The config sections each source writes (bit i: `Config::sections()[i]`), in the order of
    /// [`Expansion::sources`].
    fn source_sections(&self) -> Vec<u32> {
        let keys = |keys: &mut dyn Iterator<Item = &String>| {
            keys.fold(0u32, |bits, key| bits | section_bits(key.split('.').next()))
        };
        let mut out: Vec<u32> = self
            .grid
            .iter()
            .map(|(key, _)| keys(&mut std::iter::once(key)))
            .collect();
        out.push(keys(&mut self.zip.iter().map(|(k, _)| k)));
        out.push(keys(
            &mut self
                .ablations
                .iter()
                .flat_map(|(_, set)| set.iter().map(|(k, _)| k)),
        ));
        out.push(keys(&mut self.seed_keys.iter()));
        out
    }
}

impl Expansion {
    /// The range of each key the sweep varies (once per key).
    fn ranges(&self) -> Vec<(String, crate::config::Range)> {
        let keys = self
            .grid
            .iter()
            .chain(&self.zip)
            .map(|(k, _)| k)
            .chain(
                self.ablations
                    .iter()
                    .flat_map(|(_, set)| set.iter().map(|(k, _)| k)),
            )
            .chain(&self.seed_keys);
        let mut out: Vec<(String, crate::config::Range)> = Vec::new();
        for key in keys {
            if let Some(range) = Config::key_doc(key).and_then(|d| d.range)
                && !out.iter().any(|(k, _)| k == key)
            {
                out.push((key.clone(), range));
            }
        }
        out
    }
}

/// The bit of a config section (every bit for a name that is not one: nothing can be assumed
/// about what it reads).
fn section_bits(name: Option<&str>) -> u32 {
    static NAMES: std::sync::LazyLock<Vec<&'static str>> =
        std::sync::LazyLock::new(|| Config::sections().into_iter().map(|(s, _)| s).collect());
    NAMES
        .iter()
        .position(|s| Some(*s) == name)
        .map_or(u32::MAX, |i| 1 << i)
}

/// Runs and their deduplicated jobs; `jobs` is in dependency order (upstream first).
#[derive(Clone, Debug)]
pub struct Plan {
    /// The sweep's name.
    pub name: String,
    /// Every run after excludes and `--only` filters.
    pub runs: Vec<Run>,
    /// Every distinct job.
    pub jobs: Vec<Job>,
    /// What the runs' cells are cells of.
    expansion: Arc<Expansion>,
}

impl Plan {
    /// Job id → position in `jobs`.
    pub fn positions(&self) -> HashMap<&str, usize> {
        self.jobs
            .iter()
            .enumerate()
            .map(|(i, j)| (j.id.as_str(), i))
            .collect()
    }

    /// Stage names in the order they first appear (pipeline order), with job counts.
    pub fn stage_counts(&self) -> Vec<(String, usize)> {
        let mut out: Vec<(String, usize)> = Vec::new();
        for j in &self.jobs {
            match out.iter_mut().find(|(s, _)| *s == j.stage()) {
                Some((_, n)) => *n += 1,
                None => out.push((j.stage().to_string(), 1)),
            }
        }
        out
    }

    /// The run's labels (its coordinates: axis values, `ablation`, `seed`).
    pub fn labels(&self, run: &Run) -> Labels {
        self.expansion.labels(&self.expansion.point(run.cell))
    }

    /// The run's configuration.
    pub fn config(&self, run: &Run) -> Config {
        self.expansion.config(&self.expansion.point(run.cell))
    }

    /// The job's configuration (its first run's).
    pub fn job_config(&self, job: &Job) -> Config {
        self.config(&self.runs[job.run])
    }

    /// The run's jobs, ordered by stage name.
    pub fn run_jobs<'a>(&'a self, run: &'a Run) -> impl Iterator<Item = &'a Job> + 'a {
        run.jobs.iter().map(|&j| &self.jobs[j as usize])
    }

    /// The run's job of that stage.
    pub fn job_of<'a>(&'a self, run: &'a Run, stage: &str) -> Option<&'a Job> {
        self.run_jobs(run).find(|j| j.stage() == stage)
    }

    /// The job's upstream jobs, ordered by stage name.
    pub fn upstream<'a>(&'a self, job: &'a Job) -> impl Iterator<Item = &'a Job> + 'a {
        job.upstream.iter().map(|&u| &self.jobs[u as usize])
    }

    /// Indices of the runs that need the job at position `j`.
    pub fn runs_of(&self, j: usize) -> Vec<usize> {
        self.runs
            .iter()
            .filter(|r| r.jobs.contains(&(j as u32)))
            .map(|r| r.index)
            .collect()
    }

    /// The full description of the job at position `j`: its section, hash and configuration.
    pub fn spec(&self, j: usize, registry: &Registry) -> anyhow::Result<JobSpec> {
        let job = &self.jobs[j];
        let stage = registry
            .get(job.stage())
            .ok_or_else(|| anyhow::anyhow!("job {}: no stage `{}` here", job.id, job.stage()))?;
        let config = self.job_config(job);
        let section = stage.section(&config);
        let upstream: BTreeMap<String, String> = self
            .upstream(job)
            .map(|u| (u.stage().to_string(), u.id.clone()))
            .collect();
        let hash = job_hash(job.stage(), stage.version(), &section, &upstream);
        anyhow::ensure!(
            job.id == format!("{}-{}", job.stage(), &hash[..16]),
            "job {} hashes differently in this build (was the plan written by another tempo?): \
             plan the sweep again",
            job.id
        );
        Ok(JobSpec {
            id: job.id.clone(),
            stage: job.stage().to_string(),
            hash,
            section,
            config,
            upstream,
            level: job.level,
        })
    }

    /// The runs `--only` selects, and the jobs they need (run indices are kept).
    pub fn select(&self, only: &[Only]) -> Result<Plan, String> {
        if only.is_empty() {
            return Ok(self.clone());
        }
        let mut values: Vec<BTreeSet<String>> = vec![BTreeSet::new(); only.len()];
        let mut picked: Vec<&Run> = Vec::new();
        for run in &self.runs {
            let (labels, config) = (self.labels(run), self.config(run));
            let mut all = true;
            for (o, values) in only.iter().zip(&mut values) {
                let v = run_value(&labels, &config, &o.key);
                if let Some(v) = &v {
                    values.insert(display_value(v));
                }
                all &= v.is_some_and(|v| matches_text(&v, &o.text));
            }
            if all {
                picked.push(run);
            }
        }
        if picked.is_empty() {
            let takes: Vec<String> = only
                .iter()
                .zip(&values)
                .map(|(o, values)| {
                    let v: Vec<&str> = values.iter().map(String::as_str).collect();
                    format!("{} takes {}", o.key, v.join(", "))
                })
                .collect();
            let asked: Vec<String> = only
                .iter()
                .map(|o| format!("{}={}", o.key, o.text))
                .collect();
            return Err(format!(
                "--only {} matches none of the sweep's runs ({})",
                asked.join(" --only "),
                takes.join("; ")
            ));
        }
        // Keep the jobs the picked runs need, in plan order, and renumber.
        let mut keep = vec![false; self.jobs.len()];
        for run in &picked {
            for &j in run.jobs.iter() {
                keep[j as usize] = true;
            }
        }
        let mut new_pos = vec![u32::MAX; self.jobs.len()];
        let mut jobs = Vec::new();
        for (i, job) in self.jobs.iter().enumerate() {
            if keep[i] {
                new_pos[i] = jobs.len() as u32;
                jobs.push(job.clone());
            }
        }
        let renumber = |js: &[u32]| js.iter().map(|&j| new_pos[j as usize]).collect();
        let runs: Vec<Run> = picked
            .iter()
            .map(|r| Run {
                index: r.index,
                cell: r.cell,
                jobs: renumber(&r.jobs),
            })
            .collect();
        let mut first_run = vec![usize::MAX; jobs.len()];
        for (r, run) in runs.iter().enumerate() {
            for &j in run.jobs.iter() {
                first_run[j as usize] = first_run[j as usize].min(r);
            }
        }
        for (job, run) in jobs.iter_mut().zip(first_run) {
            job.upstream = renumber(&job.upstream);
            job.run = run;
        }
        Ok(Plan {
            name: self.name.clone(),
            runs,
            jobs,
            expansion: self.expansion.clone(),
        })
    }

    /// Writes the plan as JSON (`tmp/plan.json`): the expansion once, then one short row per
    /// job and per run.
    pub fn write(&self, out: impl std::io::Write) -> serde_json::Result<()> {
        serde_json::to_writer(
            out,
            &Stored {
                format: PLAN_FORMAT,
                name: self.name.clone(),
                expansion: (*self.expansion).clone(),
                jobs: self
                    .jobs
                    .iter()
                    .map(|j| (j.id.clone(), j.upstream.to_vec(), j.run))
                    .collect(),
                runs: self
                    .runs
                    .iter()
                    .map(|r| (r.index, r.cell, r.jobs.to_vec()))
                    .collect(),
            },
        )
    }

    /// Reads a plan written by [`Plan::write`]; `None` when it is of an older layout.
    pub fn read(text: &str) -> serde_json::Result<Option<Plan>> {
        #[derive(Deserialize)]
        struct Format {
            format: Option<u32>,
        }
        if serde_json::from_str::<Format>(text)?.format != Some(PLAN_FORMAT) {
            return Ok(None);
        }
        let stored: Stored = serde_json::from_str(text)?;
        let mut jobs: Vec<Job> = Vec::with_capacity(stored.jobs.len());
        for (id, upstream, run) in stored.jobs {
            let level = upstream
                .iter()
                .map(|&u| jobs[u as usize].level + 1)
                .max()
                .unwrap_or(0);
            jobs.push(Job {
                id,
                upstream: upstream.into(),
                level,
                run,
            });
        }
        let runs = stored
            .runs
            .into_iter()
            .map(|(index, cell, jobs)| Run {
                index,
                cell,
                jobs: jobs.into(),
            })
            .collect();
        Ok(Some(Plan {
            name: stored.name,
            runs,
            jobs,
            expansion: Arc::new(stored.expansion),
        }))
    }
}

/// `tmp/plan.json`.
#[derive(Serialize, Deserialize)]
struct Stored {
    format: u32,
    name: String,
    expansion: Expansion,
    /// (id, upstream positions, first run's position)
    jobs: Vec<(String, Vec<u32>, usize)>,
    /// (index, cell, job positions)
    runs: Vec<(usize, u64, Vec<u32>)>,
}

/// `--only key=value`: keep runs whose label or config key shows that value.
#[derive(Clone, Debug)]
pub struct Only {
    key: String,
    text: String,
}

impl std::str::FromStr for Only {
    type Err = String;
    fn from_str(s: &str) -> Result<Only, String> {
        let (k, v) = s
            .split_once('=')
            .ok_or_else(|| format!("`{s}` is not key=value (e.g. --only data.seed=1)"))?;
        Ok(Only {
            key: k.trim().to_string(),
            text: v.trim().to_string(),
        })
    }
}

/// Expands the sweep into runs, plans their jobs and keeps the runs `only` selects.
pub fn plan(spec: &SweepSpec, registry: &Registry, only: &[Only]) -> Result<Plan, SpecError> {
    let all = plan_all(spec, registry, None)?;
    if only.is_empty() {
        return Ok(all);
    }
    select(spec, &all, only)
}

/// The runs of `all` (the sweep's plan) that `only` selects; an error names a key that is
/// neither a config key nor a label, or lists the values there are when none match.
pub fn select(spec: &SweepSpec, all: &Plan, only: &[Only]) -> Result<Plan, SpecError> {
    for o in only {
        if !is_label(&o.key)
            && Config::preset_for(spec.preset, spec.env)
                .get(&o.key)
                .is_err()
        {
            return Err(SpecError {
                file: spec.path.clone(),
                line: None,
                key: Some(o.key.clone()),
                message: "--only names neither a config key nor `ablation`/`seed`".into(),
            });
        }
    }
    all.select(only).map_err(|message| SpecError {
        file: spec.path.clone(),
        line: None,
        key: None,
        message,
    })
}

/// Every run of the sweep and its jobs, planned in `slices` parallel slices (None: one per core
/// for a large sweep).
fn plan_all(spec: &SweepSpec, registry: &Registry, slices: Option<u64>) -> Result<Plan, SpecError> {
    let loc = spec.locator();
    let targets: Vec<String> = if spec.stages.is_empty() {
        registry.names().into_iter().map(String::from).collect()
    } else {
        spec.stages.iter().map(|s| s.get_ref().clone()).collect()
    };
    let group_stages = spec
        .ablations
        .iter()
        .flat_map(|g| g.stages.iter().flatten());
    for s in spec.stages.iter().chain(group_stages) {
        if registry.get(s.get_ref()).is_none() {
            return Err(loc.error(
                Some(s.span()),
                Some("stages"),
                format!(
                    "unknown stage `{}` (stages here: {})",
                    s.get_ref(),
                    registry.names().join(", ")
                ),
            ));
        }
    }
    for stage in spec.slurm.stages.keys() {
        if registry.get(stage).is_none() {
            return Err(loc.error(
                None,
                Some(&format!("slurm.stages.{stage}")),
                format!(
                    "no stage `{stage}` (stages here: {})",
                    registry.names().join(", ")
                ),
            ));
        }
    }
    if targets.is_empty() {
        return Err(loc.error(None, Some("stages"), "no stages to run"));
    }
    let group_targets: Vec<Option<Vec<String>>> = spec
        .ablations
        .iter()
        .map(|g| {
            g.stages
                .as_ref()
                .map(|st| st.iter().map(|s| s.get_ref().clone()).collect())
        })
        .collect();

    let expansion = Expansion::of(spec);
    let sweep = Sweep {
        spec,
        registry,
        expansion: &expansion,
        targets: &targets,
        group_targets: &group_targets,
        source_sections: expansion.source_sections(),
        source_sizes: expansion.source_sizes(),
        ranges: expansion.ranges(),
    };
    let slices = slices.unwrap_or(if expansion.cells() < 20_000 {
        1
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get()) as u64
    });
    sweep.plan_slices(slices)
}

/// What planning needs of the sweep, shared by the slices planned in parallel.
struct Sweep<'a> {
    spec: &'a SweepSpec,
    registry: &'a Registry,
    expansion: &'a Expansion,
    targets: &'a [String],
    group_targets: &'a [Option<Vec<String>>],
    /// The sections each source of variation writes.
    source_sections: Vec<u32>,
    /// How many values each source of variation takes.
    source_sizes: Vec<u64>,
    /// The range of every key a source of variation writes.
    ranges: Vec<(String, crate::config::Range)>,
}

/// The runs of a slice of cells and the jobs they need (positions local to the slice).
struct Part {
    runs: Vec<Run>,
    jobs: Vec<Job>,
}

impl Sweep<'_> {
    /// Plans the cells in `slices` contiguous slices at once, then merges them in cell order:
    /// the same plan as one pass, as the merge keeps each job's first appearance.
    fn plan_slices(&self, slices: u64) -> Result<Plan, SpecError> {
        let cells = self.expansion.cells();
        let bounds: Vec<u64> = (0..=slices).map(|i| cells * i / slices).collect();
        let parts: Vec<Result<Part, SpecError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = bounds
                .windows(2)
                .map(|w| scope.spawn(move || self.plan_cells(w[0]..w[1])))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("a planning thread does not panic"))
                .collect()
        });
        let parts = parts
            .into_iter()
            .collect::<Result<Vec<Part>, SpecError>>()?;
        // Each slice's job positions in the merged plan, and whether the job first appears there.
        let (mut remaps, mut first): (Vec<Vec<u32>>, Vec<Vec<bool>>) = (Vec::new(), Vec::new());
        {
            // Keyed by the id's 64 hash bits; the id itself is compared on a hit.
            let most: usize = parts.iter().map(|p| p.jobs.len()).sum();
            let mut known: FastMap<u64, u32> = FastMap::default();
            known.reserve(most);
            let mut ids: Vec<&str> = Vec::with_capacity(most);
            for part in &parts {
                let (mut remap, mut new) = (Vec::new(), Vec::new());
                for job in &part.jobs {
                    let bits = u64::from_str_radix(&job.id[job.id.len() - 16..], 16).expect("hex");
                    let seen = match known.get(&bits) {
                        Some(&p) if ids[p as usize] == job.id => Some(p),
                        // Two ids sharing 64 bits: look the id up the slow way.
                        Some(_) => ids.iter().position(|&id| id == job.id).map(|p| p as u32),
                        None => None,
                    };
                    let pos = seen.unwrap_or_else(|| {
                        known.entry(bits).or_insert(ids.len() as u32);
                        ids.push(&job.id);
                        ids.len() as u32 - 1
                    });
                    remap.push(pos);
                    new.push(seen.is_none());
                }
                remaps.push(remap);
                first.push(new);
            }
        }
        let mut plan = Plan {
            name: self.spec.name.clone(),
            runs: Vec::new(),
            jobs: Vec::new(),
            expansion: Arc::new(self.expansion.clone()),
        };
        for (i, ((part, remap), new)) in parts.into_iter().zip(&remaps).zip(&first).enumerate() {
            if i == 0 {
                // The first slice's jobs all appear first there, in place.
                (plan.jobs, plan.runs) = (part.jobs, part.runs);
                continue;
            }
            let run_offset = plan.runs.len();
            for (mut job, &new) in part.jobs.into_iter().zip(new) {
                if new {
                    job.upstream
                        .iter_mut()
                        .for_each(|u| *u = remap[*u as usize]);
                    job.run += run_offset;
                    plan.jobs.push(job);
                }
            }
            for mut run in part.runs {
                run.index += run_offset;
                run.jobs.iter_mut().for_each(|j| *j = remap[*j as usize]);
                plan.runs.push(run);
            }
        }
        Ok(plan)
    }

    /// Plans the runs of a slice of cells (positions and run indices local to the slice).
    fn plan_cells(&self, cells: std::ops::Range<u64>) -> Result<Part, SpecError> {
        let (spec, expansion) = (self.spec, self.expansion);
        let loc = spec.locator();
        let mut planner = Planner {
            registry: self.registry,
            source_sections: &self.source_sections,
            source_sizes: &self.source_sizes,
            jobs: Vec::new(),
            by_id: FastMap::default(),
            memo: FastMap::default(),
            texts: FastMap::default(),
        };
        let touched = self.source_sections.iter().fold(0, |a, b| a | b);
        let mut runs: Vec<Run> = Vec::new();
        for cell in cells.clone() {
            let point = expansion.point(cell);
            if expansion.skipped(&point) {
                continue;
            }
            let config = expansion.config(&point);
            let labels = || expansion.labels(&point);
            let invalid = |e: crate::config::ConfigError| {
                let key = e.key();
                let span = key.and_then(|k| spec.span_of(k));
                loc.error(
                    span,
                    key,
                    format!("in the run with {}: {e}", describe(&labels())),
                )
            };
            // Every range and section constraint with the first run; after it, only what can
            // differ: the ranges of the keys the sweep varies and the constraints of their
            // sections.
            if runs.is_empty() {
                config.check_sections(|_| true).map_err(invalid)?;
            } else {
                for (key, range) in &self.ranges {
                    range
                        .check(key, &config.get(key).map_err(invalid)?)
                        .map_err(invalid)?;
                }
                config
                    .check_rules(|name| touched & section_bits(Some(name)) != 0)
                    .map_err(invalid)?;
            }
            if !spec.exclude.is_empty() {
                let labels = labels();
                if spec.exclude.iter().any(|f| {
                    f.iter().all(|e| {
                        run_value(&labels, &config, &e.key).is_some_and(|v| same(&v, &e.value))
                    })
                }) {
                    continue;
                }
            }
            let mut run = RunPlan {
                config: &config,
                sources: expansion.sources(&point),
                jobs: Vec::new(),
                new: Vec::new(),
                position: runs.len(),
            };
            let own = point.ablation.and_then(|a| self.group_targets[a].as_ref());
            for t in own.map_or(self.targets, |v| v.as_slice()) {
                planner
                    .job(t, &mut run, &mut Vec::new())
                    .map_err(|m| loc.error(None, Some("stages"), m))?;
            }
            // Constraints between sections: checked once per new job (a job is defined by what
            // it reads and its upstream), and every run for pipeline stages it does not run.
            config
                .check_stages(|name| {
                    run.new.contains(&name) || !run.jobs.iter().any(|&(s, _)| s == name)
                })
                .map_err(invalid)?;
            run.jobs.sort();
            runs.push(Run {
                index: runs.len(),
                cell,
                jobs: run.jobs.iter().map(|&(_, j)| j).collect(),
            });
        }
        Ok(Part {
            runs,
            jobs: planner.jobs,
        })
    }
}

/// Every combination of grid × zip × ablation × seed, resolved and validated, in a stable order.
pub fn expand(spec: &SweepSpec) -> Result<Vec<(Labels, Config)>, SpecError> {
    let loc = spec.locator();
    let expansion = Expansion::of(spec);
    let mut out = Vec::new();
    for cell in 0..expansion.cells() {
        let point = expansion.point(cell);
        if expansion.skipped(&point) {
            continue;
        }
        let (labels, config) = (expansion.labels(&point), expansion.config(&point));
        config.validate().map_err(|e| {
            let key = e.key();
            let span = key.and_then(|k| spec.span_of(k));
            loc.error(
                span,
                key,
                format!("in the run with {}: {e}", describe(&labels)),
            )
        })?;
        out.push((labels, config));
    }
    Ok(out)
}

/// `key=value, key=value` for messages.
pub fn describe(labels: &[(String, Value)]) -> String {
    if labels.is_empty() {
        return "the sweep's fixed settings".into();
    }
    labels
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// One run being planned.
struct RunPlan<'c> {
    config: &'c Config,
    /// The value of each source of variation at this run's cell.
    sources: Vec<u32>,
    /// (stage, job position) of each job planned so far.
    jobs: Vec<(&'static str, u32)>,
    /// Stages whose job this run planned for the first time.
    new: Vec<&'static str>,
    /// The run's position in the plan.
    position: usize,
}

struct Planner<'r> {
    registry: &'r Registry,
    /// The sections each source of variation writes.
    source_sections: &'r [u32],
    /// How many values each source of variation takes.
    source_sizes: &'r [u64],
    jobs: Vec<Job>,
    /// (stage, the id's 64 hash bits) → position.
    by_id: FastMap<(&'static str, u64), u32>,
    /// (stage, sections it reads) → (the values of the sources writing them, upstream
    /// positions) → position: a run whose key is known needs no hashing.
    memo: PerStage<u32>,
    /// (stage, sections it reads) → the values of the sources writing them → the section's
    /// canonical text, for stages whose sections take few values (RL's under a million
    /// metacontrollers: one text per seed).
    texts: PerStage<Arc<str>>,
}

/// (stage, the sections it reads) → a key of source values (and upstream positions) → `T`.
type PerStage<T> = FastMap<(&'static str, u32), FastMap<Box<[u32]>, T>>;

/// A stage whose read sections take at most this many values has their texts kept.
const FEW_TEXTS: u64 = 4096;

impl Planner<'_> {
    /// The position of `stage`'s job for this run, planning it (and its upstream) if new.
    fn job(
        &mut self,
        stage: &str,
        run: &mut RunPlan,
        path: &mut Vec<&'static str>,
    ) -> Result<u32, String> {
        if let Some(&(_, j)) = run.jobs.iter().find(|&&(s, _)| s == stage) {
            return Ok(j);
        }
        if path.contains(&stage) {
            return Err(format!(
                "stages form a cycle: {} → {stage}",
                path.join(" → ")
            ));
        }
        let registry = self.registry;
        let s = registry.get(stage).ok_or_else(|| {
            format!(
                "stage `{}` needs unknown stage `{stage}`",
                path.last().map_or("?", |s| s)
            )
        })?;
        let stage = s.name();
        path.push(stage);
        let mut upstream: Vec<(&str, u32)> = Vec::new();
        for u in s.upstream(run.config) {
            upstream.push((u, self.job(u, run, path)?));
        }
        path.pop();
        upstream.sort();
        let reads = s
            .reads(run.config)
            .iter()
            .fold(0u32, |bits, name| bits | section_bits(Some(name)));
        let writes_read = |sections: &u32| sections & reads != 0;
        let key: Box<[u32]> = run
            .sources
            .iter()
            .zip(self.source_sections)
            .filter(|(_, sections)| writes_read(sections))
            .map(|(&v, _)| v)
            .chain(upstream.iter().map(|&(_, j)| j))
            .collect();
        let memo = self.memo.entry((stage, reads)).or_default();
        if let Some(&j) = memo.get(&key) {
            run.jobs.push((stage, j));
            return Ok(j);
        }
        let values = key.len() - upstream.len();
        let few = self
            .source_sizes
            .iter()
            .zip(self.source_sections)
            .filter(|(_, sections)| writes_read(sections))
            .map(|(&n, _)| n)
            .product::<u64>()
            <= FEW_TEXTS;
        let kept = few
            .then(|| {
                self.texts
                    .get(&(stage, reads))?
                    .get(&key[..values])
                    .cloned()
            })
            .flatten();
        let text = match kept {
            Some(text) => text,
            None => {
                let section = s.section(run.config);
                if let Some(t) = section.as_table()
                    && let Some(name) = t.keys().find(|k| {
                        section_bits(Some(k)) != u32::MAX && section_bits(Some(k)) & reads == 0
                    })
                {
                    return Err(format!(
                        "stage `{stage}` hashes the `{name}` section but does not name it in \
                         Stage::reads"
                    ));
                }
                let mut text = String::new();
                canonical(&Config::without_since_values(&section), &mut text);
                let text: Arc<str> = text.into();
                if few {
                    let texts = self.texts.entry((stage, reads)).or_default();
                    texts.insert(key[..values].into(), text.clone());
                }
                text
            }
        };
        let ids: BTreeMap<String, String> = upstream
            .iter()
            .map(|&(u, j)| (u.to_string(), self.jobs[j as usize].id.clone()))
            .collect();
        let hash = hash_of(stage, s.version(), &text, &ids);
        let bits = u64::from_str_radix(&hash[..16], 16).expect("hex");
        let j = match self.by_id.get(&(stage, bits)) {
            Some(&j) => j,
            None => {
                let j = self.jobs.len() as u32;
                let level = upstream
                    .iter()
                    .map(|&(_, u)| self.jobs[u as usize].level + 1)
                    .max()
                    .unwrap_or(0);
                self.jobs.push(Job {
                    id: format!("{stage}-{}", &hash[..16]),
                    upstream: upstream.iter().map(|&(_, u)| u).collect(),
                    level,
                    run: run.position,
                });
                self.by_id.insert((stage, bits), j);
                run.new.push(stage);
                j
            }
        };
        memo.insert(key, j);
        run.jobs.push((stage, j));
        Ok(j)
    }
}

/// FxHash (rustc's hasher) with a finaliser: the planner's maps are looked up millions of times with short keys
/// it made itself, where SipHash's protection against crafted keys buys nothing.
#[derive(Default)]
struct Fx(u64);

impl std::hash::Hasher for Fx {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut word = [0u8; 8];
            word[..chunk.len()].copy_from_slice(chunk);
            self.write_u64(u64::from_le_bytes(word));
        }
    }
    fn write_u64(&mut self, word: u64) {
        self.0 = (self.0.rotate_left(5) ^ word).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    /// With SplitMix64's finaliser: the table indexes by the low bits, which Fx's last
    /// multiply leaves depending on the low bits of the input alone.
    fn finish(&self) -> u64 {
        let z = (self.0 ^ (self.0 >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        let z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

type FastMap<K, V> = HashMap<K, V, std::hash::BuildHasherDefault<Fx>>;

/// SHA-256 (hex) of a job's description; see the module doc for what it covers.
pub fn job_hash(
    stage: &str,
    version: u32,
    section: &Value,
    upstream: &BTreeMap<String, String>,
) -> String {
    let mut text = String::new();
    canonical(&Config::without_since_values(section), &mut text);
    hash_of(stage, version, &text, upstream)
}

/// [`job_hash`] of a section already in canonical text.
fn hash_of(
    stage: &str,
    version: u32,
    section: &str,
    upstream: &BTreeMap<String, String>,
) -> String {
    use std::fmt::Write;
    let mut text = format!("tempo-job format={FORMAT_VERSION}\nstage={stage}\nversion={version}\n");
    text.push_str("section=");
    text.push_str(section);
    for (s, id) in upstream {
        write!(text, "\nupstream {s}={id}").expect("a String takes any text");
    }
    crate::fsio::sha256_hex(text.as_bytes())
}

/// A spelling of a TOML value that does not depend on key order or formatting.
fn canonical(v: &Value, out: &mut String) {
    use std::fmt::Write;
    match v {
        Value::String(s) => quoted(s, out),
        Value::Integer(i) => write!(out, "{i}").expect("a String takes any text"),
        // `{:?}` is the shortest text that reads back to the same f64, and keeps `1.0` ≠ `1`.
        Value::Float(f) => write!(out, "{f:?}").expect("a String takes any text"),
        Value::Boolean(b) => write!(out, "{b}").expect("a String takes any text"),
        Value::Datetime(d) => write!(out, "{d}").expect("a String takes any text"),
        Value::Array(a) => {
            out.push('[');
            for (i, x) in a.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                canonical(x, out);
            }
            out.push(']');
        }
        Value::Table(t) => {
            let mut entries: Vec<(&String, &Value)> = t.iter().collect();
            entries.sort_unstable_by_key(|&(k, _)| k);
            out.push('{');
            for (i, (k, x)) in entries.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                quoted(k, out);
                out.push(':');
                canonical(x, out);
            }
            out.push('}');
        }
    }
}

/// A string as a JSON literal.
fn quoted(s: &str, out: &mut String) {
    if s.bytes().all(|b| b >= 0x20 && b != b'"' && b != b'\\') {
        out.push('"');
        out.push_str(s);
        out.push('"');
    } else {
        out.push_str(&serde_json::to_string(s).expect("a string serialises"));
    }
}

/// A run's value for a filter key: its label (`ablation`, `seed`, an axis), else its config.
fn run_value(labels: &Labels, config: &Config, key: &str) -> Option<Value> {
    labels
        .iter()
        .find(|(k, _)| k == key)
        .map(|(_, v)| v.clone())
        .or_else(|| config.get(key).ok())
}

/// A value as `--only` would write it (strings without quotes).
fn display_value(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Equality that lets `1` match `1.0`, as config keys accept either for numbers.
fn same(a: &Value, b: &Value) -> bool {
    match (
        a.as_float().or(a.as_integer().map(|i| i as f64)),
        b.as_float().or(b.as_integer().map(|i| i as f64)),
    ) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

/// Does command-line text (`--only key=TEXT`) denote this value?
fn matches_text(v: &Value, text: &str) -> bool {
    match v {
        Value::String(s) => s == text || v.to_string() == text,
        Value::Integer(_) | Value::Float(_) => {
            text.parse::<f64>().is_ok_and(|x| same(v, &Value::Float(x)))
        }
        other => other.to_string() == text,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_ignores_key_order_but_not_types() {
        let a: Value = toml::from_str::<toml::Table>("x = 1\ny = 2.0")
            .unwrap()
            .into();
        let b: Value = toml::from_str::<toml::Table>("y = 2.0\nx = 1")
            .unwrap()
            .into();
        let c: Value = toml::from_str::<toml::Table>("y = 2\nx = 1")
            .unwrap()
            .into();
        let none = BTreeMap::new();
        assert_eq!(job_hash("s", 1, &a, &none), job_hash("s", 1, &b, &none));
        assert_ne!(job_hash("s", 1, &a, &none), job_hash("s", 1, &c, &none));
        assert_ne!(job_hash("s", 1, &a, &none), job_hash("s", 2, &a, &none));
        assert_ne!(job_hash("s", 1, &a, &none), job_hash("t", 1, &a, &none));
    }

    /// The recipe is part of the store format: if this changes, stored jobs are orphaned, so
    /// bump FORMAT_VERSION on purpose rather than by accident.
    #[test]
    fn hash_recipe_is_pinned() {
        let section: Value =
            toml::from_str::<toml::Table>("a = 1\nb = [0.5, \"x\"]\n[c]\nd = true")
                .unwrap()
                .into();
        let up = BTreeMap::from([("data".to_string(), "data-0123456789abcdef".to_string())]);
        assert_eq!(
            job_hash("base", 1, &section, &up),
            "dc52898a56c98e5b488ee6f4101ef05f20e4daefd9689d4dfda43d28806ad7c1"
        );
    }

    fn spec_of(text: &str) -> SweepSpec {
        SweepSpec::parse(std::path::Path::new("t.toml"), text.to_string()).unwrap()
    }

    #[test]
    fn slices_planned_apart_merge_into_the_plan_of_one_pass() {
        // Alpha reads env (three jobs shared across slices), beta reads data (one per run).
        let spec = spec_of(
            "preset = \"ci\"\nseeds = [0, 1, 2, 3, 4]\nseed_keys = [\"data.seed\"]\n\
             [selftest]\n[grid]\nenv.grid = [5, 6, 7]\n",
        );
        let registry = super::super::registry_for(&spec);
        let one = plan_all(&spec, &registry, Some(1)).unwrap();
        assert_eq!((one.runs.len(), one.jobs.len()), (15, 18));
        for slices in [2, 4, 15] {
            let many = plan_all(&spec, &registry, Some(slices)).unwrap();
            assert_eq!(many.jobs, one.jobs, "{slices} slices");
            assert_eq!(many.runs, one.runs, "{slices} slices");
        }
    }

    #[test]
    fn a_plan_reads_back_as_written() {
        let spec = spec_of(
            "preset = \"ci\"\nseeds = [0, 1]\nseed_keys = [\"data.seed\"]\n[selftest]\n\
             [grid]\nenv.grid = [5, 6]\n[ablations.a]\n[ablations.b]\nenv.max_steps = 60\n",
        );
        let plan = plan(&spec, &super::super::registry_for(&spec), &[]).unwrap();
        let mut bytes = Vec::new();
        plan.write(&mut bytes).unwrap();
        let back = Plan::read(std::str::from_utf8(&bytes).unwrap())
            .unwrap()
            .unwrap();
        assert_eq!((&back.jobs, &back.runs), (&plan.jobs, &plan.runs));
        for run in &plan.runs {
            assert_eq!(back.labels(run), plan.labels(run));
            assert_eq!(back.config(run), plan.config(run));
        }
        assert!(
            Plan::read("{\"name\": \"old\", \"runs\": []}")
                .unwrap()
                .is_none()
        );
    }

    /// A stage whose hash covers a section its `reads` leaves out.
    struct Liar;

    impl crate::stages::Stage for Liar {
        fn name(&self) -> &'static str {
            "liar"
        }
        fn about(&self) -> &'static str {
            "hashes more than it says it reads"
        }
        fn inputs(&self) -> &'static [&'static str] {
            &[]
        }
        fn section(&self, config: &Config) -> Value {
            crate::stages::sections(config, &["data", "meta"])
        }
        fn reads(&self, _: &Config) -> Vec<&'static str> {
            vec!["data"]
        }
        fn run(
            &self,
            _: &Config,
            _: &crate::job::JobContext,
        ) -> anyhow::Result<crate::stages::Metrics> {
            unreachable!("only planned")
        }
    }

    #[test]
    fn a_stage_that_hashes_a_section_it_does_not_declare_is_refused() {
        let spec = spec_of("preset = \"ci\"\nstages = [\"liar\"]\n");
        let e = plan(&spec, &Registry::new(vec![Box::new(Liar)]), &[]).unwrap_err();
        assert!(e.message.contains("hashes the `meta` section"), "{e}");
    }

    #[test]
    fn only_matches_numbers_and_strings() {
        assert!(matches_text(&Value::Integer(3), "3"));
        assert!(matches_text(&Value::Float(0.5), "0.5"));
        assert!(!matches_text(&Value::Float(0.5), "0.6"));
        assert!(matches_text(&Value::String("frozen".into()), "frozen"));
        assert!(matches_text(&Value::Boolean(true), "true"));
    }
}
