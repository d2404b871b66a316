//! The store: `results/NAME/`, where finished jobs live ("store" in the data flow).
//!
//! ```text
//! results/NAME/sweep.toml        the sweep file as last planned
//! results/NAME/index.csv|.jsonl  one row per run: axis values, status, headline metrics
//! results/NAME/tmp/plan.json     runs and jobs of that plan, compactly (what `tempo status`
//!                                reports on)
//! results/NAME/jobs/ID/          finished jobs: job.json, config.toml, summary.json, log.txt,
//!                                artifacts
//! results/NAME/tmp/work/         jobs being written (renamed into jobs/ when complete; the next
//!                                attempt continues in a folder left with a checkpoint, or one
//!                                stopped on request, marked `.stopped`)
//! results/NAME/tmp/locks/ID.lock held while a process runs job ID
//! results/NAME/tmp/failed/ID/    the last failed attempt of job ID: error.txt, log.txt
//! results/NAME/tmp/reuse/        jobs being copied in from another store (`tempo run --reuse`)
//! results/NAME/tmp/spec/ID.json  what job ID is (stage, config, upstream): what a worker runs,
//!                                written when the job is handed to one
//! results/NAME/tmp/slurm/        sbatch scripts, their job lists and task logs
//! ```
//!
//! A job folder appears in `jobs/` only by an atomic rename of a complete folder, so "the folder
//! exists" is the completion marker: a killed process leaves at most a stale folder in
//! `tmp/work/`, never a half-written result. A job runs only under its lock file's exclusive
//! lock, which the OS drops when the holder dies, so concurrent `tempo run`s and Slurm workers
//! on one store run each job exactly once; the shared files (plan, index) are written under the
//! store's `.lock` and replaced atomically. Nothing in `jobs/` is ever overwritten or deleted.
//! `tmp/` is git-ignored (a plan of 10,000 runs is megabytes, not something to commit beside a
//! report), and so are the jobs' weights, datasets and checkpoints; the rest of a job folder is
//! its record, committed, which a clone resumes from: a record's outputs are made again when a
//! job that runs needs them, and must match the SHA-256 its job.json records ([`Store::restore`],
//! docs/architecture.md "Committing a store").

use super::plan::{JobSpec, Plan};
use crate::fsio::write_atomic;
use crate::stages::{Metrics, SUMMARY};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::{self, File, TryLockError};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The marker of a work folder that a stopped attempt left to be resumed.
const STOPPED: &str = ".stopped";

/// Whether a dead attempt's work folder can be continued: it was stopped on request, or holds a
/// training loop's checkpoint (in the folder, or in a per-layer subfolder).
fn resumable(dir: &Path) -> bool {
    let has_checkpoint = |d: &Path| d.join("checkpoint/state.json").is_file();
    dir.join(STOPPED).exists()
        || has_checkpoint(dir)
        || fs::read_dir(dir)
            .map(|entries| entries.flatten().any(|e| has_checkpoint(&e.path())))
            .unwrap_or(false)
}

/// The folders `ID.PID` of job `id` in `dir`: one per process that worked on it there.
fn attempts_of(dir: &Path, id: &str) -> Result<Vec<PathBuf>> {
    let prefix = format!("{id}.");
    Ok(fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect())
}

/// What job.json records of one output file, so that a copy made again can be checked
/// against it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fingerprint {
    /// Size in bytes.
    pub bytes: u64,
    /// SHA-256 of the content, lowercase hex.
    pub sha256: String,
}

impl Fingerprint {
    /// The fingerprint of the file at `path`.
    pub fn of(path: &Path) -> Result<Fingerprint> {
        let bytes = fs::metadata(path)
            .with_context(|| format!("cannot read {}", path.display()))?
            .len();
        Ok(Fingerprint {
            bytes,
            sha256: crate::fsio::sha256_file(path)?,
        })
    }
}

/// The fingerprints of the files `names` in `dir` (those present: a stage may leave one out),
/// as job.json records them under `outputs`.
pub fn fingerprints(dir: &Path, names: &[&str]) -> Result<BTreeMap<String, Fingerprint>> {
    names
        .iter()
        .filter(|name| dir.join(name).is_file())
        .map(|name| Ok((name.to_string(), Fingerprint::of(&dir.join(name))?)))
        .collect()
}

/// A sweep's result folder.
#[derive(Clone, Debug)]
pub struct Store {
    root: PathBuf,
}

/// Where a job stands, as read from the store (the same for local and Slurm runs).
#[derive(Clone, Debug, PartialEq)]
pub enum JobState {
    /// Its folder is in `jobs/`.
    Done,
    /// Some process holds its lock right now.
    Running,
    /// Its last attempt failed, with this error.
    Failed(String),
    /// An upstream job failed (or was skipped), so it cannot run.
    Skipped(String),
    /// Not run yet.
    Pending,
}

impl JobState {
    /// Short name for tables.
    pub fn label(&self) -> &'static str {
        match self {
            JobState::Done => "done",
            JobState::Running => "running",
            JobState::Failed(_) => "failed",
            JobState::Skipped(_) => "skipped",
            JobState::Pending => "pending",
        }
    }
}

/// The exclusive right to run one job; released on drop (or when the process dies).
pub struct JobLock {
    file: File,
}

/// Who runs a job: written into its lock file by the holder, read by `tempo status`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Holder {
    /// The holder's process id.
    pub pid: u32,
    /// The machine it runs on.
    pub host: String,
    /// Compute threads the job runs with.
    pub threads: usize,
}

impl JobLock {
    /// Records the holder in the lock file (replacing the previous holder's note; the lock
    /// itself does not depend on the file's content).
    pub fn announce(&self, holder: &Holder) -> Result<()> {
        let mut file = &self.file;
        file.set_len(0)?;
        file.seek(SeekFrom::Start(0))?;
        file.write_all(serde_json::to_string(holder)?.as_bytes())?;
        Ok(())
    }
}

impl Store {
    /// The store at `root`, creating its folders.
    pub fn open(root: &Path) -> Result<Store> {
        for sub in ["jobs", "tmp/work", "tmp/locks", "tmp/failed"] {
            fs::create_dir_all(root.join(sub))
                .with_context(|| format!("cannot create {}", root.join(sub).display()))?;
        }
        Ok(Store::at(root))
    }

    /// The store at `root`, as it is: for looking without writing (`tempo plan`).
    pub fn at(root: &Path) -> Store {
        Store {
            root: root.to_path_buf(),
        }
    }

    /// The store of a sweep under a results folder: `results/NAME`.
    pub fn path_for(results: &Path, name: &str) -> PathBuf {
        results.join(name)
    }

    /// The store's folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The finished folder of a job (it exists only once the job is done).
    pub fn job_dir(&self, id: &str) -> PathBuf {
        self.root.join("jobs").join(id)
    }

    /// Whether the job has finished.
    pub fn is_done(&self, id: &str) -> bool {
        self.job_dir(id).is_dir()
    }

    /// The ids of every finished job, read in one pass over `jobs/` (for looking up many).
    pub fn done_ids(&self) -> std::collections::HashSet<String> {
        fs::read_dir(self.root.join("jobs"))
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.path().is_dir())
            .filter_map(|e| e.file_name().into_string().ok())
            .collect()
    }

    /// Whether the job has finished and its folder holds every output its job.json records: a
    /// record committed without its artifacts (docs/architecture.md, "Committing a store") is
    /// done, so its numbers count, but not complete, so a job that reads its outputs cannot run
    /// on it before it is restored ([`Store::restore`]).
    pub fn is_complete(&self, id: &str) -> bool {
        self.is_done(id) && self.missing_outputs(id).is_empty()
    }

    /// The outputs job `id`'s job.json records that its folder lacks, by name. A job.json
    /// that records none (written before tempo recorded them, or unreadable) lacks none: such
    /// a job is what its folder holds.
    pub fn missing_outputs(&self, id: &str) -> Vec<String> {
        let dir = self.job_dir(id);
        self.recorded_outputs(id)
            .unwrap_or_default()
            .into_keys()
            .filter(|name| !dir.join(name).is_file())
            .collect()
    }

    /// The outputs job.json records (name → size and SHA-256), empty when it records none.
    fn recorded_outputs(&self, id: &str) -> Result<BTreeMap<String, Fingerprint>> {
        let path = self.job_dir(id).join("job.json");
        let text =
            fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let desc: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a job description", path.display()))?;
        match desc.get("outputs") {
            None => Ok(BTreeMap::new()),
            Some(v) => serde_json::from_value(v.clone())
                .with_context(|| format!("{}: `outputs` is not a map of files", path.display())),
        }
    }

    /// Moves the outputs a record lacks from `work`, where the job has just run again, into
    /// its folder, after checking that each is the file the record describes (same size and
    /// SHA-256): the dependents then run on the very model the record's numbers came from.
    /// Only missing files are added, nothing in the folder is replaced; `restores.jsonl` in it
    /// gains a line (when, where, which files). Returns the files restored.
    pub fn restore(&self, id: &str, work: &Path, _lock: &JobLock) -> Result<Vec<String>> {
        let dir = self.job_dir(id);
        let recorded = self.recorded_outputs(id)?;
        let missing: Vec<(&String, &Fingerprint)> = recorded
            .iter()
            .filter(|(name, _)| !dir.join(name).is_file())
            .collect();
        for (name, want) in &missing {
            let got = Fingerprint::of(&work.join(name))?;
            anyhow::ensure!(
                got == **want,
                "job {id} was run again to restore {name}, and gave {} bytes with SHA-256 {} \
                 where its record ({}) has {} bytes with SHA-256 {}: this build or machine does \
                 not reproduce the recorded job, so its dependents cannot be run on it here. Run \
                 them where the record was made, or move {} out of the store to compute the job \
                 afresh (its numbers will then be this build's)",
                got.bytes,
                got.sha256,
                dir.join("job.json").display(),
                want.bytes,
                want.sha256,
                dir.display()
            );
        }
        let mut restored = Vec::new();
        for (name, _) in missing {
            fs::rename(work.join(name), dir.join(name))
                .with_context(|| format!("cannot move {name} into {}", dir.display()))?;
            restored.push(name.clone());
        }
        let line = serde_json::json!({
            "unix": std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64()),
            "host": super::exec::hostname(),
            "files": restored,
        });
        let log = dir.join("restores.jsonl");
        fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .and_then(|mut f| writeln!(f, "{line}"))
            .with_context(|| format!("cannot write {}", log.display()))?;
        Ok(restored)
    }

    /// Which jobs of `plan` a run executes: those not done, and the done ones whose outputs
    /// the store lacks (committed records) where a job that runs reads them, transitively (a
    /// record's restoration needs its own upstream outputs).
    pub fn to_run(&self, plan: &Plan) -> Vec<bool> {
        let done = self.done_ids();
        let mut runs: Vec<bool> = plan.jobs.iter().map(|j| !done.contains(&j.id)).collect();
        // Upstream jobs come first in plan order, so one backward pass reaches every ancestor.
        for i in (0..plan.jobs.len()).rev() {
            if runs[i] {
                for &u in &plan.jobs[i].upstream {
                    let u = u as usize;
                    if !runs[u] && !self.missing_outputs(&plan.jobs[u].id).is_empty() {
                        runs[u] = true;
                    }
                }
            }
        }
        runs
    }

    /// The job's metrics, once it is done (stores written before summary.json was the one
    /// metrics file kept them in metrics.json).
    pub fn metrics(&self, id: &str) -> Option<Metrics> {
        self.read_metrics(id).ok()
    }

    /// The job's metrics, or what is wrong with them: a done job whose summary cannot be read
    /// (damaged, edited by hand) is reported, not shown as a row of blanks.
    pub fn read_metrics(&self, id: &str) -> Result<Metrics> {
        let dir = self.job_dir(id);
        let (path, legacy) = (dir.join(SUMMARY), dir.join("metrics.json"));
        let path = if !path.exists() && legacy.exists() {
            legacy
        } else {
            path
        };
        let text =
            fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not a summary", path.display()))
    }

    /// Who runs job `id`, as its holder announced; `None` when nobody holds its lock, or the
    /// holder has not written its note yet.
    pub fn holder(&self, id: &str) -> Option<Holder> {
        let path = self.lock_path(id);
        if !path.is_file() || self.try_lock(id).ok()?.is_some() {
            return None;
        }
        serde_json::from_str(&fs::read_to_string(path).ok()?).ok()
    }

    /// Takes the job's lock without waiting; `None` if another process holds it.
    pub fn try_lock(&self, id: &str) -> Result<Option<JobLock>> {
        let file = self.lock_file(id)?;
        match file.try_lock() {
            Ok(()) => Ok(Some(JobLock { file })),
            Err(TryLockError::WouldBlock) => Ok(None),
            Err(TryLockError::Error(e)) => Err(e).context(format!("cannot lock job {id}")),
        }
    }

    /// Takes the job's lock, waiting for its holder to finish.
    pub fn lock(&self, id: &str) -> Result<JobLock> {
        let file = self.lock_file(id)?;
        file.lock()
            .with_context(|| format!("cannot lock job {id}"))?;
        Ok(JobLock { file })
    }

    fn lock_path(&self, id: &str) -> PathBuf {
        self.root.join("tmp/locks").join(format!("{id}.lock"))
    }

    fn lock_file(&self, id: &str) -> Result<File> {
        crate::fsio::open_lock_file(&self.lock_path(id))
    }

    /// The folder to write job `id` into. An earlier attempt's folder that can be continued — it
    /// was stopped on request, or its process died after a training checkpoint — is kept (the
    /// newest, if several) under this process's name, so the stage resumes there; every other
    /// stale folder is removed. The caller holds the job's lock, so no live process owns them.
    pub fn work_dir(&self, id: &str, _lock: &JobLock) -> Result<PathBuf> {
        let dir = self.work_dir_of(id, std::process::id());
        let stale = attempts_of(&self.root.join("tmp/work"), id)?;
        let keep = stale
            .iter()
            .filter(|p| resumable(p))
            .max_by_key(|p| p.metadata().and_then(|m| m.modified()).ok())
            .cloned();
        for p in stale.iter().filter(|p| Some(*p) != keep.as_ref()) {
            fs::remove_dir_all(p).ok();
        }
        if let Some(kept) = keep {
            if kept != dir {
                fs::rename(&kept, &dir).with_context(|| {
                    format!("cannot resume {} as {}", kept.display(), dir.display())
                })?;
            }
            fs::remove_file(dir.join(STOPPED)).ok();
        }
        fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        Ok(dir)
    }

    /// Marks the work folder of an attempt stopped on request, so the next attempt resumes it.
    pub fn keep_stopped(&self, work: &Path, _lock: &JobLock) -> Result<()> {
        fs::write(work.join(STOPPED), b"")
            .with_context(|| format!("cannot mark {} as stopped", work.display()))
    }

    /// Moves a complete work folder into `jobs/` and clears the job's failure record.
    pub fn commit(&self, id: &str, work: &Path, _lock: &JobLock) -> Result<()> {
        let dest = self.job_dir(id);
        fs::rename(work, &dest)
            .with_context(|| format!("cannot move {} to {}", work.display(), dest.display()))?;
        fs::remove_dir_all(self.failed_dir(id)).ok();
        Ok(())
    }

    /// Copies job `job`, finished in the store `from`, into this one instead of running it
    /// (`tempo run --reuse`). Equal ids mean equal stage, stage version, config section and
    /// upstream ids; the full hash in the source's job.json is compared as well, so a
    /// 64-bit id collision or a hand-edited folder is refused. The copy is made in `tmp/reuse/`
    /// and renamed into `jobs/` whole, like a job that ran; its job.json gains `reused_from`
    /// (the source store and when), and the source is only read.
    pub fn reuse(&self, from: &Store, job: &JobSpec, lock: &JobLock) -> Result<()> {
        let src = from.job_dir(&job.id);
        let desc_path = src.join("job.json");
        let text = fs::read_to_string(&desc_path)
            .with_context(|| format!("cannot read {}", desc_path.display()))?;
        let mut desc: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a job description", desc_path.display()))?;
        let recorded = (desc["stage"].as_str(), desc["hash"].as_str());
        anyhow::ensure!(
            recorded == (Some(job.stage.as_str()), Some(job.hash.as_str())),
            "{} records stage {:?} and hash {:?}, but this plan's job {} is stage {} with hash {}: \
             not reused",
            desc_path.display(),
            recorded.0.unwrap_or("?"),
            recorded.1.unwrap_or("?"),
            job.id,
            job.stage,
            job.hash
        );
        let staging = self.root.join("tmp/reuse");
        fs::create_dir_all(&staging)
            .with_context(|| format!("cannot create {}", staging.display()))?;
        // Copies of this job left by a killed process: the caller holds its lock, so no live one.
        for stale in attempts_of(&staging, &job.id)? {
            fs::remove_dir_all(stale).ok();
        }
        let copy = staging.join(format!("{}.{}", job.id, std::process::id()));
        let copied = crate::fsio::copy_tree(&src, &copy).and_then(|()| {
            let source = fs::canonicalize(from.root()).unwrap_or_else(|_| from.root().into());
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64());
            desc["reused_from"] = serde_json::json!({
                "store": source.display().to_string(),
                "unix": now,
            });
            write_atomic(
                &copy.join("job.json"),
                serde_json::to_string_pretty(&desc)?.as_bytes(),
            )?;
            self.commit(&job.id, &copy, lock)
        });
        if copied.is_err() {
            fs::remove_dir_all(&copy).ok();
        }
        copied
    }

    /// Keeps a failed attempt's folder (log, partial artifacts) with its error.
    pub fn record_failure(
        &self,
        id: &str,
        work: &Path,
        error: &str,
        _lock: &JobLock,
    ) -> Result<()> {
        let path = work.join("error.txt");
        let written =
            fs::write(&path, error).with_context(|| format!("cannot write {}", path.display()));
        // Moved even when the error could not be written (a full disk): the job still counts as
        // failed (`Store::failure`).
        let dest = self.failed_dir(id);
        fs::remove_dir_all(&dest).ok();
        fs::rename(work, &dest)
            .with_context(|| format!("cannot move {} to {}", work.display(), dest.display()))?;
        written
    }

    fn failed_dir(&self, id: &str) -> PathBuf {
        self.root.join("tmp/failed").join(id)
    }

    /// Records `error` as job `id`'s failure where no attempt's folder was moved there: a job
    /// refused before it ran, or whose process died without recording anything itself (an abort,
    /// a kill). `work` is that process's folder: its log is copied, and the folder stays, so a
    /// checkpoint in it is resumed by the next attempt.
    pub fn record_error(
        &self,
        id: &str,
        work: Option<&Path>,
        error: &str,
        _lock: &JobLock,
    ) -> Result<()> {
        let dest = self.failed_dir(id);
        fs::remove_dir_all(&dest).ok();
        fs::create_dir_all(&dest).with_context(|| format!("cannot create {}", dest.display()))?;
        if let Some(log) = work.map(|w| w.join("log.txt")).filter(|l| l.is_file()) {
            fs::copy(&log, dest.join("log.txt")).ok();
        }
        write_atomic(&dest.join("error.txt"), error.as_bytes())
    }

    /// The work folder process `pid` writes job `id` into.
    pub fn work_dir_of(&self, id: &str, pid: u32) -> PathBuf {
        self.root.join("tmp/work").join(format!("{id}.{pid}"))
    }

    /// The error of the job's last failed attempt, if it has not succeeded since.
    pub fn failure(&self, id: &str) -> Option<String> {
        let dir = self.failed_dir(id);
        match fs::read_to_string(dir.join("error.txt")) {
            Ok(error) => Some(error),
            Err(e) if dir.is_dir() => Some(format!(
                "failed, and its error could not be recorded ({}: {e})",
                dir.join("error.txt").display()
            )),
            Err(_) => None,
        }
    }

    /// Every job's state, in plan order.
    pub fn states(&self, plan: &Plan) -> Result<Vec<JobState>> {
        let mut states: Vec<JobState> = Vec::with_capacity(plan.jobs.len());
        for job in &plan.jobs {
            let state = if self.is_done(&job.id) {
                JobState::Done
            } else if self.try_lock(&job.id)?.is_none() {
                JobState::Running
            } else if let Some(&blocker) = job.upstream.iter().find(|&&u| {
                matches!(
                    states[u as usize],
                    JobState::Failed(_) | JobState::Skipped(_)
                )
            }) {
                let blocker = &plan.jobs[blocker as usize].id;
                JobState::Skipped(format!("upstream {blocker} did not finish"))
            } else if let Some(e) = self.failure(&job.id) {
                JobState::Failed(e)
            } else {
                JobState::Pending
            };
            states.push(state);
        }
        Ok(states)
    }

    /// Saves the sweep file and the plan, so `status` can read them back.
    pub fn save_plan(&self, plan: &Plan, sweep_source: &str) -> Result<()> {
        let _guard = self.store_lock()?;
        write_atomic(&self.root.join("sweep.toml"), sweep_source.as_bytes())?;
        let path = self.plan_path();
        crate::fsio::write_via(&path, &path.with_extension("json.partial"), |tmp| {
            let file =
                File::create(tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
            let mut out = std::io::BufWriter::new(file);
            plan.write(&mut out)?;
            out.flush()
                .with_context(|| format!("cannot write {}", tmp.display()))?;
            Ok(())
        })
    }

    /// Saves the description of a job about to be handed to a worker as `tmp/spec/ID.json`,
    /// which is what `tempo worker` executes. Content-addressed: an existing spec of this id is
    /// this spec, so a later plan of the same store never changes a queued job's. The one
    /// exception is a spec that this build cannot read (saved by an older build, whose config
    /// lacked a section this one has): it describes the same job, so it is written afresh
    /// rather than failing the job.
    pub fn save_spec(&self, spec: &JobSpec) -> Result<()> {
        let specs = self.root.join("tmp/spec");
        fs::create_dir_all(&specs)?;
        let path = specs.join(format!("{}.json", spec.id));
        if !path.exists() || self.load_job(&spec.id).is_err() {
            write_atomic(&path, serde_json::to_string(spec)?.as_bytes())?;
        }
        Ok(())
    }

    /// Where the last saved plan is.
    pub fn plan_path(&self) -> PathBuf {
        self.root.join("tmp/plan.json")
    }

    /// The description of one job saved by [`Store::save_spec`]; `None` when none was saved.
    pub fn load_job(&self, id: &str) -> Result<Option<JobSpec>> {
        let path = self.root.join("tmp/spec").join(format!("{id}.json"));
        if !path.exists() {
            return Ok(None);
        }
        let text =
            fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text)
            .map(Some)
            .with_context(|| format!("{} is not a job", path.display()))
    }

    /// The plan saved by the last `plan`/`run`/`submit` on this store. A plan of an older
    /// layout is planned again from the saved sweep file (job ids do not depend on the layout).
    pub fn load_plan(&self) -> Result<Plan> {
        let path = self.plan_path();
        let text = fs::read_to_string(&path).with_context(|| {
            format!(
                "cannot read {} (has this sweep been run or submitted?)",
                path.display()
            )
        })?;
        match Plan::read(&text).with_context(|| format!("{} is not a plan", path.display()))? {
            Some(plan) => Ok(plan),
            None => {
                let sweep_file = self.root.join("sweep.toml");
                let spec = super::SweepSpec::parse(&sweep_file, self.sweep_source()?)?;
                Ok(super::plan::plan(&spec, &super::registry_for(&spec), &[])?)
            }
        }
    }

    /// The sweep file saved with the plan.
    pub fn sweep_source(&self) -> Result<String> {
        let path = self.root.join("sweep.toml");
        fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))
    }

    /// Rewrites `index.csv` and `index.jsonl`: one row per run with its labels, status, job ids
    /// and every scalar metric of its jobs. Axis columns are config keys (`meta.kl_weight`);
    /// job and metric columns are `STAGE:job` and `STAGE:KEY.SUBKEY` (`meta:metrics.f1`), so
    /// the two can never collide. A run with a done job whose summary cannot be read gets a
    /// `warning` column saying so; those warnings are also returned, one per job.
    pub fn write_index(&self, plan: &Plan) -> Result<Vec<String>> {
        let states = self.states(plan)?;
        let mut all_warnings: Vec<String> = Vec::new();
        let pos = plan.positions();
        let mut rows: Vec<BTreeMap<String, serde_json::Value>> = Vec::new();
        let mut columns: Vec<String> = vec!["run".into(), "status".into()];
        let add_column = |columns: &mut Vec<String>, c: &str| {
            if !columns.iter().any(|x| x == c) {
                columns.push(c.to_string());
            }
        };
        for run in &plan.runs {
            let mut row = BTreeMap::new();
            row.insert("run".to_string(), run.index.into());
            for (k, v) in plan.labels(run) {
                add_column(&mut columns, &k);
                row.insert(k, serde_json::to_value(v)?);
            }
            let run_states: Vec<&JobState> = plan
                .run_jobs(run)
                .map(|j| &states[pos[j.id.as_str()]])
                .collect();
            let status = ["failed", "skipped", "running", "pending"]
                .into_iter()
                .find(|s| run_states.iter().any(|st| st.label() == *s))
                .unwrap_or("done");
            row.insert("status".into(), status.into());
            let mut warnings = Vec::new();
            for job in plan.run_jobs(run) {
                let (stage, id) = (job.stage(), &job.id);
                let c = format!("{stage}:job");
                add_column(&mut columns, &c);
                row.insert(c, id.clone().into());
                let mut scalars = Vec::new();
                let metrics = match states[pos[id.as_str()]] {
                    JobState::Done => match self.read_metrics(id) {
                        Ok(m) => m,
                        Err(e) => {
                            warnings.push(format!("{id}: {e:#}"));
                            Metrics::new()
                        }
                    },
                    _ => Metrics::new(),
                };
                let metrics = serde_json::Value::Object(metrics);
                flatten_scalars(&metrics, "", &mut scalars);
                for (key, v) in scalars {
                    let c = format!("{stage}:{key}");
                    add_column(&mut columns, &c);
                    row.insert(c, v);
                }
            }
            if !warnings.is_empty() {
                add_column(&mut columns, "warning");
                row.insert("warning".into(), warnings.join("; ").into());
                for w in warnings {
                    if !all_warnings.contains(&w) {
                        all_warnings.push(w);
                    }
                }
            }
            rows.push(row);
        }
        let mut csv = columns
            .iter()
            .map(|c| csv_field(c))
            .collect::<Vec<_>>()
            .join(",");
        csv.push('\n');
        let mut jsonl = String::new();
        for row in &rows {
            let cells: Vec<String> = columns
                .iter()
                .map(|c| match row.get(c) {
                    Some(serde_json::Value::String(s)) => csv_field(s),
                    Some(v) => v.to_string(),
                    None => String::new(),
                })
                .collect();
            csv.push_str(&cells.join(","));
            csv.push('\n');
            let ordered: serde_json::Map<String, serde_json::Value> = columns
                .iter()
                .filter_map(|c| row.get(c).map(|v| (c.clone(), v.clone())))
                .collect();
            jsonl.push_str(&serde_json::to_string(&ordered)?);
            jsonl.push('\n');
        }
        let _guard = self.store_lock()?;
        write_atomic(&self.root.join("index.csv"), csv.as_bytes())?;
        write_atomic(&self.root.join("index.jsonl"), jsonl.as_bytes())?;
        Ok(all_warnings)
    }

    /// Serialises writers of the store's shared files (plan, index).
    fn store_lock(&self) -> Result<JobLock> {
        let path = self.root.join(".lock");
        let file = crate::fsio::open_lock_file(&path)?;
        file.lock()
            .with_context(|| format!("cannot lock {}", path.display()))?;
        Ok(JobLock { file })
    }

    /// Writes the descriptive files of a job into its work folder.
    pub fn describe_job(&self, job: &JobSpec, work: &Path, extra: serde_json::Value) -> Result<()> {
        let mut desc = serde_json::json!({
            "id": job.id,
            "stage": job.stage,
            "hash": job.hash,
            "format": super::plan::FORMAT_VERSION,
            "upstream": job.upstream,
            "section": job.section,
            "tempo_version": env!("CARGO_PKG_VERSION"),
        });
        if let (Some(d), serde_json::Value::Object(e)) = (desc.as_object_mut(), extra) {
            d.extend(e);
        }
        let write = |name: &str, text: String| {
            let path = work.join(name);
            fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))
        };
        write("job.json", serde_json::to_string_pretty(&desc)?)?;
        write("config.toml", job.config.to_toml())?;
        Ok(())
    }
}

/// Numbers, strings and booleans of a metrics tree as `KEY.SUBKEY` paths (lists are skipped:
/// curves belong in artifacts, not in the index).
pub fn flatten_scalars(
    v: &serde_json::Value,
    path: &str,
    out: &mut Vec<(String, serde_json::Value)>,
) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let sub = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                flatten_scalars(x, &sub, out);
            }
        }
        serde_json::Value::Array(_) | serde_json::Value::Null => {}
        scalar => out.push((path.to_string(), scalar.clone())),
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}
