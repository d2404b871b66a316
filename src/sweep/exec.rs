//! Running one job ("execute" in the data flow), shared by the local scheduler and `tempo worker`.
//!
//! The job runs under its store lock, in a rayon pool of its thread budget, writing into a work
//! folder that is renamed into `jobs/` only when the stage returns Ok. Errors and panics are
//! caught, retried up to the retry budget, and the last one is kept in `tmp/failed/ID/`. A job
//! stopped on request (its training loop checkpoints first) keeps its work folder, which the next
//! attempt continues in.

use super::plan::JobSpec;
use super::store::{Holder, JobLock, Store};
use crate::job::JobContext;
use crate::stages::{Config, Registry, Stage};
use anyhow::{Context, Result, anyhow, ensure};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicUsize};
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// How an attempt to run a job ended.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Ran and stored, in this many seconds.
    Done { seconds: f64 },
    /// Ran again to restore the outputs its committed record lacks, which matched the record.
    Restored { seconds: f64 },
    /// Already in the store (another process finished it).
    AlreadyDone,
    /// Failed on every attempt; the last error.
    Failed(String),
    /// Not run: an upstream job is not done (it failed, or was skipped itself).
    Skipped(String),
    /// Stopped by a stop request (Ctrl-C, SIGTERM) after checkpointing: its work folder is
    /// kept, and the next attempt resumes from it.
    Stopped,
    /// Not run: another process holds its lock (a child process told not to wait).
    Elsewhere,
}

/// A rayon pool of `threads` compute threads for running jobs in.
pub fn job_pool(threads: usize) -> Result<rayon::ThreadPool> {
    Ok(rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .thread_name(|i| format!("job-{i}"))
        .build()?)
}

/// Idle job pools by size, reused across jobs: building a pool costs more than the framework's
/// whole per-job bookkeeping, and under the thread budget successive jobs want different sizes.
#[derive(Default)]
pub struct Pools {
    idle: Mutex<Vec<rayon::ThreadPool>>,
}

impl Pools {
    /// An idle pool of `threads` threads, or a new one.
    pub fn take(&self, threads: usize) -> Result<rayon::ThreadPool> {
        let mut idle = self.idle.lock().unwrap_or_else(|e| e.into_inner());
        match idle
            .iter()
            .position(|p| p.current_num_threads() == threads.max(1))
        {
            Some(at) => Ok(idle.swap_remove(at)),
            None => job_pool(threads),
        }
    }

    /// Returns a pool for later jobs.
    pub fn give(&self, pool: rayon::ThreadPool) {
        self.idle
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(pool);
    }
}

/// Everything one execution needs besides the job itself.
pub struct Executor<'a> {
    /// Where results go.
    pub store: &'a Store,
    /// Where stages are looked up.
    pub registry: &'a Registry,
    /// Extra attempts after a failure.
    pub retries: usize,
    /// Set by Ctrl-C; stages poll it.
    pub stop: &'a Arc<AtomicBool>,
}

impl Executor<'_> {
    /// Runs `job` inside `pool` (its thread budget) while holding its lock (taken by the
    /// caller), unless it is already done. The lock file names the holder and its threads, which
    /// `tempo status` shows. `grant` is the job's thread grant, which the scheduler may raise
    /// while it runs (a training loop's next step then runs on more threads; job.json records
    /// each change as `grants`).
    pub fn run(
        &self,
        job: &JobSpec,
        lock: &JobLock,
        pool: &rayon::ThreadPool,
        grant: &Arc<AtomicUsize>,
    ) -> Result<Outcome> {
        let threads = pool.current_num_threads();
        if self.store.is_complete(&job.id) {
            return Ok(Outcome::AlreadyDone);
        }
        // Done but without its outputs: a committed record a dependent needs, run again.
        let restoring = self.store.is_done(&job.id);
        lock.announce(&Holder {
            pid: std::process::id(),
            host: hostname(),
            threads,
        })?;
        let stage = self
            .registry
            .get(&job.stage)
            .ok_or_else(|| anyhow!("job {}: no stage `{}` in this build", job.id, job.stage))?;
        let mut upstream = BTreeMap::new();
        for (s, id) in &job.upstream {
            if !self.store.is_done(id) {
                return Ok(Outcome::Skipped(format!("upstream job {id} is not done")));
            }
            let missing = self.store.missing_outputs(id);
            if !missing.is_empty() {
                return Ok(Outcome::Skipped(format!(
                    "upstream job {id} is a record without its outputs ({}); `tempo run` \
                     restores them first",
                    missing.join(", ")
                )));
            }
            upstream.insert(s.clone(), self.store.job_dir(id));
        }
        // A record runs again with the configuration it recorded: a shared job's configuration
        // is its first run's, whose keys outside the hashed section depend on which runs
        // `--only` picked (or on the sweep a `--reuse` copied it from), and a dataset or a
        // checkpoint embeds all of it.
        let refuse = |why: String| -> Result<Outcome> {
            let error = format!("job {}: {why}", job.id);
            self.store.record_error(&job.id, None, &error, lock)?;
            Ok(Outcome::Failed(error))
        };
        let config = match restoring {
            true => match self.recorded_config(job, stage) {
                Ok(config) => Cow::Owned(config),
                Err(e) => return refuse(format!("{e:#}")),
            },
            false => Cow::Borrowed(&job.config),
        };
        if let Some(why) = too_big(stage, &config) {
            return refuse(why);
        }
        let mut last_error = String::new();
        for attempt in 0..=self.retries {
            let work = self.store.work_dir(&job.id, lock)?;
            let ctx = JobContext::new(
                job.id.clone(),
                &work,
                upstream.clone(),
                threads,
                self.stop.clone(),
            )?
            .granted(grant.clone());
            ctx.log(format!(
                "job {} attempt {} of {}, {threads} threads",
                job.id,
                attempt + 1,
                self.retries + 1
            ));
            let started = Instant::now();
            let started_unix = SystemTime::now().duration_since(UNIX_EPOCH)?.as_secs_f64();
            let result =
                pool.install(|| catch_unwind(AssertUnwindSafe(|| stage.run(&config, &ctx))));
            let seconds = started.elapsed().as_secs_f64();
            let error = match result {
                Ok(Ok(_)) if restoring => match self.store.restore(&job.id, &work, lock) {
                    Ok(_) => {
                        drop(ctx);
                        std::fs::remove_dir_all(&work).ok();
                        return Ok(Outcome::Restored { seconds });
                    }
                    Err(e) => format!("{e:#}"),
                },
                Ok(Ok(metrics)) => {
                    // Storing the result can fail too (a full disk): that is the attempt's
                    // failure, recorded like the stage's own.
                    let stored = crate::stages::write_summary(&work, &metrics).and_then(|()| {
                        self.store.describe_job(
                            job,
                            &work,
                            serde_json::json!({
                                "threads": threads,
                                "grants": ctx.grant_changes(),
                                "attempt": attempt + 1,
                                "started_unix": started_unix,
                                "seconds": seconds,
                                "host": hostname(),
                                "outputs": super::store::fingerprints(&work, stage.outputs())?,
                            }),
                        )
                    });
                    match stored {
                        Ok(()) => {
                            drop(ctx);
                            self.store.commit(&job.id, &work, lock)?;
                            return Ok(Outcome::Done { seconds });
                        }
                        Err(e) => format!("its results could not be stored: {e:#}"),
                    }
                }
                Ok(Err(e)) if crate::train::is_stopped(&e) => {
                    ctx.log(format!("{e:#}; the next attempt continues in this folder"));
                    drop(ctx);
                    self.store.keep_stopped(&work, lock)?;
                    return Ok(Outcome::Stopped);
                }
                Ok(Err(e)) => format!("{e:#}"),
                Err(panic) => format!("panicked: {}", panic_message(&*panic)),
            };
            ctx.log(format!("attempt {} failed: {error}", attempt + 1));
            drop(ctx);
            last_error = format!("job {} (attempt {}): {error}", job.id, attempt + 1);
            self.store
                .record_failure(&job.id, &work, &last_error, lock)?;
        }
        Ok(Outcome::Failed(last_error))
    }

    /// The configuration a committed record of `job` ran with (its `config.toml`), which must
    /// still describe the job: hashed as this build plans it, it gives the record's id.
    fn recorded_config(&self, job: &JobSpec, stage: &dyn Stage) -> Result<Config> {
        let path = self.store.job_dir(&job.id).join("config.toml");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {} to restore its outputs", path.display()))?;
        let config = Config::from_stored(&text, &job.config)
            .with_context(|| format!("{} is not a configuration of this tempo", path.display()))?;
        let hash = super::plan::job_hash(
            &job.stage,
            stage.version(),
            &stage.section(&config),
            &job.upstream,
        );
        ensure!(
            hash == job.hash,
            "{} describes another job ({}-{}) than its folder's: the record was edited, or this \
             build hashes it differently",
            path.display(),
            job.stage,
            &hash[..16]
        );
        Ok(config)
    }
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "(no message)".into()
    }
}

/// Why a job of `stage` with `config` cannot fit in this machine's memory, if it cannot: its
/// lower estimate ([`Stage::memory`]) already exceeds what there is.
pub fn too_big(stage: &dyn Stage, config: &Config) -> Option<String> {
    let need = stage.memory(config)?;
    let have = machine_memory();
    (need.bytes > have).then(|| {
        format!(
            "needs at least an estimated {} ({}), more than this machine's {}; lower it",
            bytes(need.bytes),
            need.what,
            bytes(have)
        )
    })
}

/// The memory this process may use: the machine's, or its cgroup's limit where lower.
pub fn machine_memory() -> f64 {
    let total = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| {
            let line = m.lines().find(|l| l.starts_with("MemTotal:"))?;
            let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
            Some(kib * 1024.0)
        })
        .unwrap_or(f64::INFINITY);
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
        .ok()
        .and_then(|s| s.trim().parse::<f64>().ok())
        .unwrap_or(f64::INFINITY);
    total.min(cgroup)
}

/// Bytes in binary units ("17.9 TiB").
fn bytes(n: f64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut v = n;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    format!("{v:.1} {}", units[u])
}

pub(super) fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}
