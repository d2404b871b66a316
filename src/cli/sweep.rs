//! The sweep subcommands (`plan`, `run`, `status`, `submit`, `worker`): their arguments and the
//! glue from them to [`crate::sweep`].

use super::{stop_flag, stop_flag_then};
use crate::analysis::report::{Invocation, commit, record_invocation};
use crate::analysis::table::Spread;
use crate::stages::Registry;
use crate::sweep::child;
use crate::sweep::exec::{Executor, Outcome, job_pool};
use crate::sweep::local::{LocalOptions, Report, run_local, threads_label};
use crate::sweep::plan::{MANY_RUNS, Only, Plan, describe, plan, select};
use crate::sweep::slurm::{SubmitOptions, submit, wait};
use crate::sweep::{JobState, Store, SweepSpec, registry_for};
use anyhow::{Context, Result, bail};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicUsize;

/// Which sweep, and where its results go.
#[derive(clap::Args, Clone, Debug)]
pub struct SweepArgs {
    /// The sweep file, e.g. sweeps/quick.toml.
    pub sweep: PathBuf,
    /// Folder holding one store per sweep (the store is RESULTS/NAME).
    #[arg(long, default_value = "results")]
    pub results: PathBuf,
    /// Select the runs where a config key or label (`ablation`, `seed`) has this value
    /// (repeatable); the store still plans and indexes every run.
    #[arg(long, value_name = "KEY=VALUE")]
    pub only: Vec<Only>,
}

/// `tempo plan`: show runs and jobs without running anything.
#[derive(clap::Args, Clone, Debug)]
pub struct PlanArgs {
    #[command(flatten)]
    pub sweep: SweepArgs,
    /// Print every run, not just the first 50.
    #[arg(long)]
    pub all: bool,
    #[command(flatten)]
    pub reuse: ReuseArgs,
}

/// Finished jobs to take from other stores instead of computing them again.
#[derive(clap::Args, Clone, Debug)]
pub struct ReuseArgs {
    /// Before running, copy in every job of this plan that the store STORE has finished
    /// (repeatable; the first store holding a job gives it; `tempo plan` counts them). A job's
    /// id is the hash of its stage, config section and upstream jobs, so an equal id is the same
    /// computation: e.g. `--reuse results/paper-grid` gives sweeps/layers.toml its dataset, base
    /// model, probe and layer-2 metacontrollers. The other store is only read.
    #[arg(long, value_name = "STORE")]
    pub reuse: Vec<PathBuf>,
}

impl ReuseArgs {
    /// The `--reuse` stores, each checked to be a store other than the one at `own`.
    fn sources(&self, own: &Path) -> Result<Vec<(&Path, Store)>> {
        let here = std::fs::canonicalize(own).ok();
        let mut sources = Vec::new();
        for path in &self.reuse {
            if !path.join("jobs").is_dir() {
                bail!(
                    "--reuse {}: not a sweep store (no jobs/ folder); name a store such as \
                     results/paper-grid",
                    path.display()
                );
            }
            if here.is_some() && std::fs::canonicalize(path).ok() == here {
                bail!("--reuse {}: that is this sweep's own store", path.display());
            }
            sources.push((path.as_path(), Store::at(path)));
        }
        Ok(sources)
    }

    /// Copies the plan's jobs that a `--reuse` store has finished and `store` has not (in plan
    /// order, so upstream before downstream), skipping any that a process is running here; says
    /// what it took from where and returns how many.
    fn apply(&self, l: &Loaded, store: &Store) -> Result<usize> {
        let mut sources: Vec<_> = self
            .sources(store.root())?
            .into_iter()
            .map(|(path, from)| (path, from, std::collections::BTreeMap::new()))
            .collect();
        let mut total = 0;
        for (j, job) in l.plan.jobs.iter().enumerate() {
            if store.is_done(&job.id) {
                continue;
            }
            let Some((_, from, counts)) = sources.iter_mut().find(|s| s.1.is_done(&job.id)) else {
                continue;
            };
            let Some(lock) = store.try_lock(&job.id)? else {
                continue;
            };
            // Another process may have finished it between the look and the lock.
            if store.is_done(&job.id) {
                continue;
            }
            let spec = l.plan.spec(j, &l.registry)?;
            store
                .reuse(from, &spec, &lock)
                .with_context(|| format!("cannot reuse job {}", job.id))?;
            *counts.entry(spec.stage).or_insert(0usize) += 1;
            total += 1;
        }
        for (path, _, counts) in &sources {
            let n: usize = counts.values().sum();
            let by_stage: Vec<String> = counts.iter().map(|(s, c)| format!("{s} {c}")).collect();
            println!(
                "reused {n} jobs from {}{}",
                path.display(),
                if n > 0 {
                    format!(" ({})", by_stage.join(", "))
                } else {
                    String::new()
                }
            );
        }
        Ok(total)
    }
}

/// `tempo run`: run the sweep's unfinished jobs on this machine.
#[derive(clap::Args, Clone, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub sweep: SweepArgs,
    #[command(flatten)]
    pub reuse: ReuseArgs,
    /// Jobs at once, at most [default: one per core]. A job that starts gets the cores free at
    /// that moment, shared with the jobs starting beside it: a lone job gets them all, a wide
    /// level runs one job per core; cores no ready job can use go to the running jobs
    /// (docs/architecture.md, "Thread budget").
    #[arg(long, short = 'j', value_parser = clap::value_parser!(u64).range(1..))]
    pub jobs: Option<u64>,
    /// Threads of all running jobs together, at most (default: all this machine's cores).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub cores: Option<u64>,
    /// Give every job exactly N threads instead of a share of the free cores (numbers do not
    /// depend on it; the count a job ran with is recorded in its job.json).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub threads_per_job: Option<u64>,
    /// Extra attempts for a failing job.
    #[arg(long, default_value_t = 0)]
    pub retries: usize,
    /// Run jobs inside this process instead of one child process each: slightly less overhead
    /// per job, but an abort or a kill of one job (a failed allocation, the OOM killer) ends the
    /// whole run.
    #[arg(long)]
    pub in_process: bool,
}

/// `tempo status`: where every job of a store stands (and a refreshed index).
#[derive(clap::Args, Clone, Debug)]
pub struct StatusArgs {
    /// The store, e.g. results/quick.
    pub store: PathBuf,
}

/// `tempo submit`: run the sweep on Slurm.
#[derive(clap::Args, Clone, Debug)]
pub struct SubmitArgs {
    #[command(flatten)]
    pub sweep: SweepArgs,
    #[command(flatten)]
    pub reuse: ReuseArgs,
    /// Extra attempts inside each array task.
    #[arg(long, default_value_t = 0)]
    pub retries: usize,
    /// Write the sbatch scripts but do not submit them.
    #[arg(long)]
    pub dry_run: bool,
    /// Wait until every submitted array has left the queue, then print the status.
    #[arg(long)]
    pub wait: bool,
}

/// `tempo worker`: run one job of a store (what each Slurm array task calls).
#[derive(clap::Args, Clone, Debug)]
pub struct WorkerArgs {
    /// The store, e.g. results/quick.
    #[arg(long)]
    pub store: PathBuf,
    /// The job's id (`STAGE-HASH`), as listed in the store's plan.
    #[arg(long)]
    pub job: String,
    /// Compute threads.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Extra attempts for a failing job.
    #[arg(long, default_value_t = 0)]
    pub retries: usize,
    /// Run as `tempo run`'s child: take the lock without waiting and report the outcome as the
    /// exit status (sweep::child::exit).
    #[arg(long, hide = true)]
    pub child: bool,
}

struct Loaded {
    spec: SweepSpec,
    registry: Registry,
    /// The runs `--only` selects: what this command runs.
    plan: Plan,
    /// Every run of the sweep, when `--only` selected fewer: what the store remembers.
    full: Option<Plan>,
    store_path: PathBuf,
}

impl Loaded {
    /// The plan the store keeps and indexes: `--only` selects what runs, never what the store
    /// remembers.
    fn remembered(&self) -> &Plan {
        self.full.as_ref().unwrap_or(&self.plan)
    }

    /// Records the whole sweep in the store: its file, its plan and every job's spec.
    fn save(&self, store: &Store) -> Result<()> {
        store.save_plan(self.remembered(), &self.spec.source)
    }
}

/// Reads and plans the sweep; `remember`: also plan every run when `--only` selects fewer (what
/// a command that writes the store needs).
fn load(args: &SweepArgs, remember: bool) -> Result<Loaded> {
    let spec = SweepSpec::load(&args.sweep)?;
    let registry = registry_for(&spec);
    let all = plan(&spec, &registry, &[])?;
    if all.runs.len() > MANY_RUNS {
        eprintln!(
            "warning: {} runs (more than {MANY_RUNS}): planning is quick, but the store's index, \
             `tempo status` and the report read every run",
            all.runs.len()
        );
    }
    let (plan, full) = if args.only.is_empty() {
        (all, None)
    } else {
        let selected = select(&spec, &all, &args.only)?;
        (selected, remember.then_some(all))
    };
    let store_path = Store::path_for(&args.results, &spec.name);
    Ok(Loaded {
        spec,
        registry,
        plan,
        full,
        store_path,
    })
}

impl PlanArgs {
    /// Prints the runs and per-stage job counts, and how many are done.
    pub fn run(&self) -> Result<()> {
        let l = load(&self.sweep, false)?;
        // Read-only: the store is only looked at, never created.
        let store = Store::at(&l.store_path);
        let finished = store.done_ids();
        let done = |id: &str| finished.contains(id);
        let sources: Vec<_> = self
            .reuse
            .sources(&l.store_path)?
            .into_iter()
            .map(|(_, s)| s.done_ids())
            .collect();
        let reusable = l
            .plan
            .jobs
            .iter()
            .filter(|j| !done(&j.id) && sources.iter().any(|s| s.contains(&j.id)))
            .count();
        println!(
            "sweep {} (preset {}): {} runs, store {}",
            l.spec.name,
            l.spec.preset,
            l.plan.runs.len(),
            l.store_path.display()
        );
        let shown = if self.all { usize::MAX } else { 50 };
        for run in l.plan.runs.iter().take(shown) {
            println!("  run {:>4}: {}", run.index, describe(&l.plan.labels(run)));
        }
        if l.plan.runs.len() > shown {
            println!("  … {} more (--all lists them)", l.plan.runs.len() - shown);
        }
        println!("{:<10} {:>7} {:>7}", "stage", "jobs", "done");
        let mut counts: Vec<(&str, usize, usize)> = Vec::new();
        for j in &l.plan.jobs {
            let d = done(&j.id) as usize;
            match counts.iter_mut().find(|(s, _, _)| *s == j.stage()) {
                Some((_, n, done)) => (*n, *done) = (*n + 1, *done + d),
                None => counts.push((j.stage(), 1, d)),
            }
        }
        for (stage, n, d) in &counts {
            println!("{stage:<10} {n:>7} {d:>7}");
        }
        let total_done: usize = counts.iter().map(|c| c.2).sum();
        let from = if self.reuse.reuse.is_empty() {
            String::new()
        } else {
            format!(", {reusable} to copy from --reuse")
        };
        let restore = (store.to_run(&l.plan).iter().zip(&l.plan.jobs))
            .filter(|&(&runs, j)| runs && done(&j.id))
            .count();
        let restoring = if restore > 0 {
            format!(
                " ({restore} of them committed records that a job to run reads, run again to \
                 restore their outputs)"
            )
        } else {
            String::new()
        };
        println!(
            "{} jobs, {} done{from}, {} to run{restoring}",
            l.plan.jobs.len(),
            total_done,
            l.plan.jobs.len() - total_done - reusable + restore
        );
        Ok(())
    }
}

impl RunArgs {
    /// Runs the sweep locally, then writes the index; fails if any job failed.
    pub fn run(&self) -> Result<()> {
        let l = load(&self.sweep, true)?;
        let store = Store::open(&l.store_path)?;
        l.save(&store)?;
        let (started, commit) = (std::time::SystemTime::now(), commit());
        let reused = self.reuse.apply(&l, &store)?;
        let indexed = store.clone();
        let stop = stop_flag_then(move || {
            if let Ok(plan) = indexed.load_plan() {
                let _ = indexed.write_index(&plan);
            }
        })?;
        let cores = self.cores.map_or_else(
            || std::thread::available_parallelism().map_or(1, |n| n.get()),
            |c| c as usize,
        );
        let report =
            if std::io::stderr().is_terminal() && std::env::var_os("TEMPO_NO_PROGRESS").is_none() {
                Report::Bars
            } else {
                Report::Lines
            };
        let opts = LocalOptions {
            jobs: self.jobs.map_or(cores, |j| j as usize),
            cores,
            threads_per_job: self.threads_per_job.map(|t| t as usize),
            isolate: if self.in_process {
                None
            } else {
                Some(std::env::current_exe().context("cannot locate the tempo binary")?)
            },
            retries: self.retries,
            report,
        };
        let s = run_local(&l.plan, &store, &l.registry, &opts, &stop)?;
        for w in store.write_index(l.remembered())? {
            eprintln!("warning: {w}: the job is done but its index columns are blank");
        }
        let invocation = Invocation {
            started,
            commit,
            seconds: s.seconds,
            ran: s.ran.len(),
            restored: s.restored.len(),
            failed: s.failed.len(),
            reused,
        };
        record_invocation(store.root(), &invocation)?;
        let restored = match s.restored.len() {
            0 => String::new(),
            n => format!(" (and restored the outputs of {n} committed records)"),
        };
        println!(
            "{}: ran {}{restored}, already done {}, failed {}, skipped {}, not started {} \
             ({:.1}s); index: {}",
            l.spec.name,
            s.ran.len(),
            s.already_done,
            s.failed.len(),
            s.skipped.len(),
            s.stopped,
            s.seconds,
            store.root().join("index.csv").display()
        );
        for (id, e) in &s.failed {
            println!("  failed {id}: {e}");
        }
        if !s.failed.is_empty() {
            bail!(
                "{} jobs failed ({} skipped); `tempo run` again retries them",
                s.failed.len(),
                s.skipped.len()
            );
        }
        if s.stopped > 0 {
            bail!("stopped with {} jobs not started", s.stopped);
        }
        // A finished sweep ends with its claims table and report.
        match crate::cli::report::report(store.root(), Spread::Iqr) {
            Ok(text) => print!("{text}"),
            Err(e) => eprintln!("no report written: {e:#}"),
        }
        Ok(())
    }
}

impl StatusArgs {
    /// Prints per-stage counts by state and the failed jobs' errors.
    pub fn run(&self) -> Result<()> {
        print!("{}", status_text(&self.store)?);
        Ok(())
    }
}

/// The text `tempo status` prints for a store; also refreshes the store's index, which is how
/// a store that Slurm workers fill gets an up-to-date index.
pub fn status_text(root: &Path) -> Result<String> {
    if !Store::at(root).plan_path().is_file() {
        bail!("{} is not a sweep store (no tmp/plan.json)", root.display());
    }
    let store = Store::open(root)?;
    let plan = store.load_plan()?;
    let states = store.states(&plan)?;
    let warnings = store.write_index(&plan)?;
    let labels = ["done", "running", "failed", "skipped", "pending"];
    let mut out = format!(
        "sweep {}: {} runs, {} jobs\n{:<10}{}\n",
        plan.name,
        plan.runs.len(),
        plan.jobs.len(),
        "stage",
        labels.map(|l| format!("{l:>9}")).join("")
    );
    for (stage, _) in plan.stage_counts() {
        let counts = labels.map(|l| {
            let n = plan
                .jobs
                .iter()
                .zip(&states)
                .filter(|(j, s)| j.stage() == stage && s.label() == l)
                .count();
            format!("{n:>9}")
        });
        out += &format!("{stage:<10}{}\n", counts.join(""));
    }
    let totals = labels.map(|l| {
        let n = states.iter().filter(|s| s.label() == l).count();
        format!("{n:>9}")
    });
    out += &format!("{:<10}{}\n", "total", totals.join(""));
    for (job, state) in plan.jobs.iter().zip(&states) {
        match state {
            JobState::Running => {
                let who = store.holder(&job.id).map_or("starting".into(), |h| {
                    format!("{} (pid {} on {})", threads_label(h.threads), h.pid, h.host)
                });
                out += &format!("running {}: {who}\n", job.id);
            }
            JobState::Failed(e) => {
                out += &format!("failed {}: {}\n", job.id, e.lines().next().unwrap_or(""));
            }
            _ => {}
        }
    }
    for w in warnings {
        out += &format!("warning {w}: the job is done but its index columns are blank\n");
    }
    Ok(out)
}

impl SubmitArgs {
    /// Writes and submits the sbatch arrays; with `--wait`, waits and prints the status.
    pub fn run(&self) -> Result<()> {
        let l = load(&self.sweep, true)?;
        let store = Store::open(&l.store_path)?;
        l.save(&store)?;
        let (started, commit) = (std::time::SystemTime::now(), commit());
        let clock = std::time::Instant::now();
        let reused = self.reuse.apply(&l, &store)?;
        let opts = SubmitOptions {
            retries: self.retries,
            dry_run: self.dry_run,
            tempo: std::env::current_exe().context("cannot locate the tempo binary")?,
        };
        let submission = submit(&l.plan, &store, &l.registry, &l.spec.slurm, &opts)?;
        if submission.arrays.is_empty() {
            println!("nothing to submit: all {} jobs are done", l.plan.jobs.len());
        }
        for a in &submission.arrays {
            println!(
                "level {} {}: {} tasks, {}{}",
                a.level,
                a.stage,
                a.jobs.len(),
                a.script.display(),
                a.slurm_id
                    .as_ref()
                    .map_or(String::new(), |id| format!(", slurm job {id}"))
            );
        }
        if let Some(id) = &submission.index_job {
            println!("index refresh: slurm job {id}");
        }
        if self.wait && !self.dry_run {
            wait(&submission)?;
            let states = store.states(&l.plan)?;
            let invocation = Invocation {
                started,
                commit,
                seconds: clock.elapsed().as_secs_f64(),
                ran: submission.arrays.iter().map(|a| a.jobs.len()).sum(),
                // Counted with the ran: a Slurm array does not tell restored jobs apart.
                restored: 0,
                failed: states.iter().filter(|s| s.label() == "failed").count(),
                reused,
            };
            record_invocation(store.root(), &invocation)?;
            print!("{}", status_text(store.root())?);
        }
        Ok(())
    }
}

impl WorkerArgs {
    /// Runs one job of the store's plan; exits non-zero if it failed.
    pub fn run(&self) -> Result<()> {
        if !Store::at(&self.store).plan_path().is_file() {
            bail!(
                "{} is not a sweep store (no tmp/plan.json): `tempo submit` or `tempo run` makes one",
                self.store.display()
            );
        }
        let store = Store::open(&self.store)?;
        let sweep_file = self.store.join("sweep.toml");
        let spec = SweepSpec::parse(&sweep_file, store.sweep_source()?)?;
        let registry = registry_for(&spec);
        // A job handed to a worker has its spec saved; one run by hand is found in the plan.
        let job = &match store.load_job(&self.job)? {
            Some(job) => job,
            None => {
                let plan = store.load_plan()?;
                let pos = plan.jobs.iter().position(|j| j.id == self.job);
                let pos = pos.with_context(|| {
                    format!(
                        "job {} was never planned in {}",
                        self.job,
                        self.store.display()
                    )
                })?;
                plan.spec(pos, &registry)?
            }
        };
        let stop = stop_flag()?;
        let exec = Executor {
            store: &store,
            registry: &registry,
            retries: self.retries,
            stop: &stop,
        };
        let lock = if self.child {
            match store.try_lock(&job.id)? {
                Some(lock) => lock,
                None => std::process::exit(child::exit::ELSEWHERE),
            }
        } else {
            store.lock(&job.id)?
        };
        let grant = Arc::new(AtomicUsize::new(self.threads));
        if self.child {
            child::follow_grants(&grant);
        }
        let outcome = exec.run(job, &lock, &job_pool(self.threads)?, &grant)?;
        // No index update here: a thousand tasks each rebuilding it would serialise on the
        // store lock; `submit` queues one `tempo status` after the last array instead.
        drop(lock);
        if self.child {
            if let Outcome::Skipped(why) = &outcome {
                eprintln!("{why}");
            }
            std::process::exit(child::exit::of(&outcome));
        }
        match outcome {
            Outcome::Done { seconds } => println!("{}: done in {seconds:.2}s", job.id),
            Outcome::Restored { seconds } => {
                println!("{}: outputs restored in {seconds:.2}s", job.id)
            }
            Outcome::AlreadyDone => println!("{}: already done", job.id),
            Outcome::Skipped(why) => println!("{}: skipped: {why}", job.id),
            Outcome::Stopped => bail!("{}: stopped on request; run it again to resume", job.id),
            Outcome::Failed(e) => bail!("{e}"),
            Outcome::Elsewhere => unreachable!("a worker that waits for the lock runs the job"),
        }
        Ok(())
    }
}
