//! What a running stage gets, wherever it runs (`tempo STAGE …` on the command line, a sweep's
//! thread pool, a Slurm array task): its folder, its upstream folders, its thread budget, a log,
//! and the stop request that Ctrl-C sets.

use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::fmt::Display;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// The threads a job may use now: its grant at start, raised by the scheduler while the job runs
/// when cores fall idle ([`JobContext::in_pool`]).
#[derive(Debug)]
struct Grant {
    /// The current grant, which the scheduler (or `tempo worker --child`'s reader of it) raises.
    now: Arc<AtomicUsize>,
    /// The pool of the last grant a step ran in, and each change of grant.
    pool: Mutex<(Option<Arc<rayon::ThreadPool>>, Vec<GrantChange>)>,
}

/// (unix time, threads): when a step first ran under a new grant.
type GrantChange = (f64, usize);

/// A stage's view of the job it runs as.
pub struct JobContext {
    /// The job's name in messages: its id in a sweep (`data-3fa19c0d2b7e4a11`), or the stage.
    pub id: String,
    /// The folder to write artifacts into (in a sweep, renamed into place only on success).
    pub dir: PathBuf,
    /// Finished folders of the upstream jobs, by stage name.
    pub upstream: BTreeMap<String, PathBuf>,
    /// Compute threads this job starts with; the stage already runs inside a rayon pool this
    /// size.
    pub threads: usize,
    grant: Grant,
    log: Mutex<Option<File>>,
    echo: bool,
    stop: Arc<AtomicBool>,
}

impl JobContext {
    /// A job writing into `dir` (created if missing), logging to `dir/log.txt` (appended to).
    pub fn new(
        id: impl Into<String>,
        dir: &Path,
        upstream: BTreeMap<String, PathBuf>,
        threads: usize,
        stop: Arc<AtomicBool>,
    ) -> Result<JobContext> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let path = dir.join("log.txt");
        let log = File::options()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        Ok(JobContext {
            id: id.into(),
            dir: dir.to_path_buf(),
            upstream,
            threads,
            grant: Grant::new(threads),
            log: Mutex::new(Some(log)),
            echo: false,
            stop,
        })
    }

    /// A job of its own in `dir`, without upstream, never asked to stop, not logging: how library
    /// code and tests call a stage's parts directly.
    pub fn detached(dir: &Path) -> JobContext {
        JobContext {
            id: dir.display().to_string(),
            dir: dir.to_path_buf(),
            upstream: BTreeMap::new(),
            threads: rayon::current_num_threads(),
            grant: Grant::new(rayon::current_num_threads()),
            log: Mutex::new(None),
            echo: false,
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    /// The same job reading `dir` as its upstream `stage`.
    pub fn with_upstream(mut self, stage: &str, dir: &Path) -> JobContext {
        self.upstream.insert(stage.to_string(), dir.to_path_buf());
        self
    }

    /// The same job, its log lines also printed on stderr (a stage run from the command line).
    pub fn echoing(mut self) -> JobContext {
        self.echo = true;
        self
    }

    /// Appends a line to the job's `log.txt`.
    pub fn log(&self, message: impl Display) {
        if self.echo {
            eprintln!("{message}");
        }
        let mut f = self.log.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(f) = f.as_mut() {
            // A log line that cannot be written must not fail the job; the results are what count.
            let _ = writeln!(f, "{message}");
        }
    }

    /// The finished folder of an upstream stage, or an error naming the job and the stage.
    pub fn upstream_dir(&self, stage: &str) -> Result<&Path> {
        self.upstream
            .get(stage)
            .map(PathBuf::as_path)
            .ok_or_else(|| anyhow::anyhow!("job {}: no upstream `{stage}` job", self.id))
    }

    /// The same job, its thread grant read from `grant` (which a scheduler may raise while the
    /// job runs).
    pub fn granted(mut self, grant: Arc<AtomicUsize>) -> JobContext {
        self.grant.now = grant;
        self
    }

    /// Runs `f` (one step of a training loop) in a pool of the job's current grant: a grant
    /// raised since the last step takes effect here. Numbers do not depend on the thread count,
    /// so a job that grows mid-run computes what it would have on its first grant.
    pub fn in_pool<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        let want = self.grant.now.load(Ordering::Relaxed).max(1);
        if want == rayon::current_num_threads() {
            return f();
        }
        let pool = {
            let mut held = self.grant.pool.lock().unwrap_or_else(|e| e.into_inner());
            let (pool, changes) = &mut *held;
            match pool {
                Some(p) if p.current_num_threads() == want => p.clone(),
                _ => {
                    let p = Arc::new(
                        rayon::ThreadPoolBuilder::new()
                            .num_threads(want)
                            .build()
                            .expect("a thread pool starts"),
                    );
                    let now = std::time::SystemTime::now()
                        .duration_since(std::time::UNIX_EPOCH)
                        .map_or(0.0, |d| d.as_secs_f64());
                    changes.push((now, want));
                    *pool = Some(p.clone());
                    p
                }
            }
        };
        pool.install(f)
    }

    /// Each change of the job's thread grant that a step ran under: (unix time, threads).
    pub fn grant_changes(&self) -> Vec<GrantChange> {
        let held = self.grant.pool.lock().unwrap_or_else(|e| e.into_inner());
        held.1.clone()
    }

    /// True once the user asked to stop (Ctrl-C): long loops checkpoint and return an error.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

impl Grant {
    fn new(threads: usize) -> Grant {
        Grant {
            now: Arc::new(AtomicUsize::new(threads)),
            pool: Mutex::new((None, Vec::new())),
        }
    }
}
