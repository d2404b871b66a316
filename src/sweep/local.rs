//! The local scheduler ("schedule" in the data flow): a pool of `--jobs k` workers that runs
//! ready jobs in dependency order on this machine, those heading the longest chain of jobs still
//! to come first.
//!
//! Threads follow the DAG (docs/architecture.md, "Thread budget"): a job that starts gets a share
//! of the cores free at that moment, split evenly among the jobs that can start with it, so a lone
//! job gets every core, a wide level runs one job per core, and the running jobs never hold more
//! than `cores` threads in total; cores that nothing ready can use go to the running jobs, whose
//! training loops run their next step on them (`JobContext::in_pool`). `threads_per_job` fixes
//! the count instead (numbers do not depend on it). A failing or
//! panicking job is recorded and its dependents skipped; everything else goes on; with
//! `isolate`, each job runs in a child process ([`super::child`]), so even an abort or a kill is
//! just that job's failure. A job another process holds the lock of (a second `tempo run`, a
//! Slurm worker) is waited for, not run twice. Ctrl-C stops dispatching; running jobs checkpoint and stop (a stage without a
//! training loop finishes), and the next `tempo run` resumes them.

use super::child::ChildRun;
use super::exec::{Executor, Outcome, Pools};
use super::plan::Plan;
use super::store::{JobLock, Store};
use crate::stages::Registry;
use anyhow::Result;
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::cmp::Reverse;
use std::collections::{BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

/// How `tempo run` reports progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Report {
    /// Progress bars (overall and per running job) with ETA, for a terminal.
    Bars,
    /// One line per finished job, for logs.
    Lines,
    /// Nothing (benchmarks, tests).
    Quiet,
}

/// Settings of one local run.
#[derive(Clone, Debug)]
pub struct LocalOptions {
    /// Jobs at once, at most (clamped to `cores`).
    pub jobs: usize,
    /// Threads of all running jobs together, at most.
    pub cores: usize,
    /// Every job gets exactly this many threads, whatever is free; `None`: the thread budget.
    pub threads_per_job: Option<usize>,
    /// Run each job as `tempo worker --child` of this binary, so a crash is that job's failure
    /// (`tempo run`'s default); `None`: in this process (tests, benchmarks, `--in-process`).
    pub isolate: Option<PathBuf>,
    /// Extra attempts for a failed job.
    pub retries: usize,
    /// Progress display.
    pub report: Report,
}

/// What a local run did.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    /// Jobs this run executed successfully.
    pub ran: Vec<String>,
    /// Committed records run again to restore the outputs a job that ran needed.
    pub restored: Vec<String>,
    /// Jobs found done (before the run, or finished by another process meanwhile).
    pub already_done: usize,
    /// Failed jobs and their errors.
    pub failed: Vec<(String, String)>,
    /// Jobs skipped because an upstream job failed.
    pub skipped: Vec<String>,
    /// Jobs not started because of Ctrl-C.
    pub stopped: usize,
    /// Wall time.
    pub seconds: f64,
}

#[derive(Clone, Copy, PartialEq, Debug)]
enum State {
    Waiting,
    Ready,
    Elsewhere,
    Running,
    Done,
    Failed,
    Skipped,
}

/// How often jobs locked by other processes are checked.
const POLL: Duration = Duration::from_millis(50);

/// Runs every job of the plan that is not done yet.
pub fn run_local(
    plan: &Plan,
    store: &Store,
    registry: &Registry,
    opts: &LocalOptions,
    stop: &Arc<AtomicBool>,
) -> Result<Summary> {
    let started = Instant::now();
    let k = opts.jobs.clamp(1, opts.cores.max(1));
    let (dag, already_done) = Dag::new(plan, store);
    let reporter = Reporter::new(opts.report, (plan.jobs.len() - already_done) as u64);
    let mut c = Coordinator {
        plan,
        store,
        reporter: &reporter,
        dag,
        summary: Summary {
            already_done,
            ..Summary::default()
        },
        running: 0,
        budget: Budget::new(opts.cores, opts.threads_per_job),
        threads: vec![0; plan.jobs.len()],
        grants: vec![None; plan.jobs.len()],
        elsewhere: Vec::new(),
    };
    let exec = Executor {
        store,
        registry,
        retries: opts.retries,
        stop,
    };
    let pools = Pools::default();
    let child = opts.isolate.as_deref().map(|exe| ChildRun {
        exe,
        store,
        retries: opts.retries,
        stop,
        progress: opts.report == Report::Bars,
    });
    let (to_workers, from_coordinator) = mpsc::channel::<(usize, JobLock, Arc<AtomicUsize>)>();
    let from_coordinator = Mutex::new(from_coordinator);
    let (to_coordinator, results) = mpsc::channel::<(usize, Result<Outcome>)>();

    std::thread::scope(|scope| -> Result<()> {
        // Owned here so that any early return closes the channel and lets the workers end.
        let to_workers = to_workers;
        for _ in 0..k {
            let to_coordinator = to_coordinator.clone();
            let (exec, from_coordinator, pools) = (&exec, &from_coordinator, &pools);
            let (child, reporter) = (&child, &reporter);
            scope.spawn(move || {
                loop {
                    let next = from_coordinator
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .recv();
                    let Ok((i, lock, grant)) = next else { break };
                    let outcome = plan.spec(i, registry).and_then(|job| match child {
                        Some(child) => {
                            // The child takes the lock itself.
                            drop(lock);
                            child.run(&job, &grant, &|line| reporter.progress(&job.id, line))
                        }
                        None => {
                            let threads = grant.load(Ordering::Relaxed);
                            let outcome = pools.take(threads).and_then(|pool| {
                                let outcome = exec.run(&job, &lock, &pool, &grant);
                                pools.give(pool);
                                outcome
                            });
                            drop(lock);
                            outcome
                        }
                    });
                    if to_coordinator.send((i, outcome)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(to_coordinator);
        let mut last_poll = Instant::now();
        loop {
            let stopping = stop.load(Ordering::Relaxed);
            if !stopping {
                c.dispatch(k, &to_workers)?;
                c.grow();
            }
            if c.running == 0 && (stopping || (c.dag.ready.is_empty() && c.elsewhere.is_empty())) {
                break;
            }
            match results.recv_timeout(POLL) {
                Ok((i, outcome)) => c.record(i, outcome),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
            if last_poll.elapsed() >= POLL && !c.elsewhere.is_empty() {
                last_poll = Instant::now();
                c.poll_elsewhere()?;
            }
        }
        drop(to_workers);
        Ok(())
    })?;
    Ok(c.finish(started))
}

/// The scheduler's loop state: the DAG, the jobs running here and elsewhere, what was done.
struct Coordinator<'a> {
    plan: &'a Plan,
    store: &'a Store,
    reporter: &'a Reporter,
    dag: Dag,
    summary: Summary,
    running: usize,
    /// The cores not held by running jobs.
    budget: Budget,
    /// Threads each running job holds (0 for the others).
    threads: Vec<usize>,
    /// The grant of each running job, which its worker passes on (None for the others).
    grants: Vec<Option<Arc<AtomicUsize>>>,
    /// Ready jobs whose lock another process holds.
    elsewhere: Vec<usize>,
}

impl Coordinator<'_> {
    /// Starts ready jobs while fewer than `k` run and the budget has cores free; the jobs that
    /// start together share those cores. A job locked elsewhere is watched instead.
    fn dispatch(
        &mut self,
        k: usize,
        to_workers: &mpsc::Sender<(usize, JobLock, Arc<AtomicUsize>)>,
    ) -> Result<()> {
        let room = self.budget.startable(k - self.running);
        let mut starting = Vec::new();
        while starting.len() < room {
            let Some(i) = self.dag.next_ready() else {
                break;
            };
            let id = &self.plan.jobs[i].id;
            if self.store.is_complete(id) {
                self.summary.already_done += 1;
                self.reporter.finished(id, "already done");
                self.dag.finish(i, State::Done);
                continue;
            }
            match self.store.try_lock(id)? {
                Some(lock) => starting.push((i, lock)),
                None => {
                    self.dag.state[i] = State::Elsewhere;
                    self.elsewhere.push(i);
                }
            }
        }
        let shares = self.budget.take(starting.len());
        for ((i, lock), threads) in starting.into_iter().zip(shares) {
            self.dag.state[i] = State::Running;
            self.running += 1;
            self.threads[i] = threads;
            let grant = Arc::new(AtomicUsize::new(threads));
            self.grants[i] = Some(grant.clone());
            self.reporter.start(&self.plan.jobs[i].id, threads);
            to_workers
                .send((i, lock, grant))
                .expect("workers live until the channel closes");
        }
        Ok(())
    }

    /// Gives the cores that nothing ready can use to the running jobs, split evenly (the earlier
    /// in plan order taking the remainder): a training loop's next step runs on them.
    fn grow(&mut self) {
        if !self.dag.ready.is_empty() {
            return;
        }
        let running: Vec<usize> = (0..self.threads.len())
            .filter(|&i| self.threads[i] > 0)
            .collect();
        let extra = self.budget.spare(running.len());
        for (&i, more) in running.iter().zip(extra) {
            if more > 0 {
                self.threads[i] += more;
                if let Some(g) = &self.grants[i] {
                    g.store(self.threads[i], Ordering::Relaxed);
                }
                self.reporter.grow(&self.plan.jobs[i].id, self.threads[i]);
            }
        }
    }

    /// Records how a job this process ran ended.
    fn record(&mut self, i: usize, outcome: Result<Outcome>) {
        self.running -= 1;
        self.budget.give(std::mem::take(&mut self.threads[i]));
        self.grants[i] = None;
        let id = self.plan.jobs[i].id.clone();
        let outcome = outcome.unwrap_or_else(|e| Outcome::Failed(format!("job {id}: {e:#}")));
        match outcome {
            Outcome::Done { seconds } => {
                self.reporter
                    .finished(&id, &format!("done in {seconds:.2}s"));
                self.summary.ran.push(id);
                self.dag.finish(i, State::Done);
            }
            Outcome::Restored { seconds } => {
                self.reporter.finished(
                    &id,
                    &format!("outputs restored in {seconds:.2}s (they match its record)"),
                );
                self.summary.restored.push(id);
                self.dag.finish(i, State::Done);
            }
            Outcome::AlreadyDone => {
                self.summary.already_done += 1;
                self.reporter.finished(&id, "already done");
                self.dag.finish(i, State::Done);
            }
            Outcome::Stopped => {
                self.reporter
                    .finished(&id, "stopped (the next run resumes it)");
                self.dag.state[i] = State::Ready;
            }
            Outcome::Elsewhere => {
                self.reporter.unstart(&id);
                self.dag.state[i] = State::Elsewhere;
                self.elsewhere.push(i);
            }
            Outcome::Failed(e) | Outcome::Skipped(e) => {
                self.reporter.finished(&id, &format!("FAILED: {e}"));
                self.summary.failed.push((id, e));
                self.dag.finish(i, State::Failed);
            }
        }
    }

    /// Looks again at jobs another process holds: done there, or given up (then run here).
    fn poll_elsewhere(&mut self) -> Result<()> {
        let mut still = Vec::new();
        for i in std::mem::take(&mut self.elsewhere) {
            let id = &self.plan.jobs[i].id;
            if self.store.is_complete(id) {
                self.summary.already_done += 1;
                self.reporter.finished(id, "done elsewhere");
                self.dag.finish(i, State::Done);
            } else if self.store.try_lock(id)?.is_some() {
                // Its holder let go without finishing it (failed or died): try it here.
                self.dag.make_ready(i);
            } else {
                still.push(i);
            }
        }
        self.elsewhere = still;
        Ok(())
    }

    /// The run's summary: skipped and not-started jobs counted from the final states.
    fn finish(mut self, started: Instant) -> Summary {
        for (i, s) in self.dag.state.iter().enumerate() {
            match s {
                State::Skipped => self.summary.skipped.push(self.plan.jobs[i].id.clone()),
                State::Ready | State::Waiting | State::Elsewhere => self.summary.stopped += 1,
                _ => {}
            }
        }
        self.reporter.done();
        self.summary.seconds = started.elapsed().as_secs_f64();
        self.summary
    }
}

/// The thread budget: how many of the cores are free, and how the jobs starting together share
/// them.
#[derive(Clone, Debug)]
pub struct Budget {
    cores: usize,
    free: usize,
    fixed: Option<usize>,
}

impl Budget {
    /// `cores` to share (at least one); `fixed`: every job gets exactly that many threads.
    pub fn new(cores: usize, fixed: Option<usize>) -> Budget {
        let cores = cores.max(1);
        Budget {
            cores,
            free: cores,
            fixed: fixed.map(|t| t.max(1)),
        }
    }

    /// The cores a job of `threads` threads holds: a fixed count above the machine's holds all of
    /// it (one such job at a time, oversubscribed).
    fn cost(&self, threads: usize) -> usize {
        threads.min(self.cores)
    }

    /// How many jobs may start now, given `slots` idle workers.
    pub fn startable(&self, slots: usize) -> usize {
        match self.fixed {
            Some(t) => slots.min(self.free / self.cost(t)),
            None => slots.min(self.free),
        }
    }

    /// Takes the threads of `n` jobs starting together (n ≤ `startable`): the free cores split as
    /// evenly as possible, the jobs started first getting the remainder.
    pub fn take(&mut self, n: usize) -> Vec<usize> {
        if n == 0 {
            return Vec::new();
        }
        let shares: Vec<usize> = match self.fixed {
            Some(t) => vec![t; n],
            None => (0..n)
                .map(|j| self.free / n + usize::from(j < self.free % n))
                .collect(),
        };
        let held: usize = shares.iter().map(|&t| self.cost(t)).sum();
        assert!(
            held <= self.free,
            "budget overdrawn: {held} of {} free",
            self.free
        );
        self.free -= held;
        shares
    }

    /// Takes every free core for `n` running jobs to grow by, split as evenly as possible with the
    /// earlier jobs getting the remainder (nothing under a fixed count: it never changes).
    pub fn spare(&mut self, n: usize) -> Vec<usize> {
        if self.fixed.is_some() || n == 0 {
            return vec![0; n];
        }
        let shares = (0..n)
            .map(|j| self.free / n + usize::from(j < self.free % n))
            .collect();
        self.free = 0;
        shares
    }

    /// Returns the cores of a job that ended with `threads` threads.
    pub fn give(&mut self, threads: usize) {
        if threads > 0 {
            self.free += self.cost(threads);
        }
    }
}

/// The scheduler's view of the DAG: each job's state, who waits on whom, and what can start.
struct Dag {
    state: Vec<State>,
    dependents: Vec<Vec<usize>>,
    /// Upstream jobs of each job that are not done yet.
    missing: Vec<usize>,
    /// Jobs whose upstream is done: the one heading the longest chain of jobs after it first (on
    /// the critical path: a metacontroller before the probe beside it, since internal RL waits
    /// for it), then by plan position (deterministic).
    ready: BTreeSet<(Reverse<usize>, usize)>,
    /// The longest chain of dependents after each job (0 for one nothing depends on).
    height: Vec<usize>,
}

impl Dag {
    /// The DAG of `plan` with the jobs the store holds marked done, but for the records whose
    /// outputs a job to run needs ([`Store::to_run`]); also returns the number marked done.
    fn new(plan: &Plan, store: &Store) -> (Dag, usize) {
        let to_run = store.to_run(plan);
        let n = plan.jobs.len();
        let mut dag = Dag {
            state: vec![State::Waiting; n],
            dependents: vec![Vec::new(); n],
            missing: vec![0; n],
            ready: BTreeSet::new(),
            height: vec![0; n],
        };
        let mut done = 0;
        for (i, job) in plan.jobs.iter().enumerate() {
            for &u in job.upstream.iter() {
                dag.dependents[u as usize].push(i);
            }
            if !to_run[i] {
                dag.state[i] = State::Done;
                done += 1;
            }
        }
        // Dependents come later in plan order (upstream first), so one backward pass suffices.
        for i in (0..n).rev() {
            dag.height[i] = dag.dependents[i]
                .iter()
                .map(|&d| dag.height[d] + 1)
                .max()
                .unwrap_or(0);
        }
        for (i, job) in plan.jobs.iter().enumerate() {
            dag.missing[i] = job
                .upstream
                .iter()
                .filter(|&&u| dag.state[u as usize] != State::Done)
                .count();
            if dag.state[i] == State::Waiting && dag.missing[i] == 0 {
                dag.make_ready(i);
            }
        }
        (dag, done)
    }

    fn make_ready(&mut self, i: usize) {
        self.state[i] = State::Ready;
        self.ready.insert((Reverse(self.height[i]), i));
    }

    /// The ready job to start next.
    fn next_ready(&mut self) -> Option<usize> {
        self.ready.pop_first().map(|(_, i)| i)
    }

    /// Records a finished job: a done job may make dependents ready; a failed one skips them all.
    fn finish(&mut self, i: usize, outcome: State) {
        self.state[i] = outcome;
        for d in self.dependents[i].clone() {
            if outcome == State::Done {
                self.missing[d] -= 1;
                if self.missing[d] == 0 && self.state[d] == State::Waiting {
                    self.make_ready(d);
                }
            } else if self.state[d] == State::Waiting {
                self.finish(d, State::Skipped);
            }
        }
    }
}

/// Progress display: an overall bar plus one bar per running job, or plain lines.
struct Reporter {
    mode: Report,
    multi: MultiProgress,
    overall: ProgressBar,
    bars: Mutex<HashMap<String, ProgressBar>>,
}

impl Reporter {
    fn new(mode: Report, total: u64) -> Reporter {
        let multi = MultiProgress::with_draw_target(match mode {
            Report::Bars => ProgressDrawTarget::stderr(),
            _ => ProgressDrawTarget::hidden(),
        });
        let overall = multi.add(ProgressBar::new(total));
        overall.set_style(
            ProgressStyle::with_template(
                "{prefix:.bold} [{bar:30}] {pos}/{len} jobs  {elapsed_precise} elapsed, ETA {eta}",
            )
            .expect("a valid template")
            .progress_chars("=> "),
        );
        overall.set_prefix("sweep");
        if mode == Report::Bars {
            crate::progress::host(Some(multi.clone()));
        }
        Reporter {
            mode,
            multi,
            overall,
            bars: Mutex::new(HashMap::new()),
        }
    }

    fn start(&self, id: &str, threads: usize) {
        if self.mode != Report::Bars {
            return;
        }
        let bar = self.multi.add(ProgressBar::new_spinner());
        bar.set_style(
            ProgressStyle::with_template("  {spinner} {prefix} running for {elapsed}  {msg}")
                .expect("a valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(format!("{id} ({})", threads_label(threads)));
        bar.enable_steady_tick(Duration::from_millis(200));
        self.bars
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id.to_string(), bar);
    }

    /// A running job's grant was raised.
    fn grow(&self, id: &str, threads: usize) {
        if let Some(bar) = self.bars.lock().unwrap_or_else(|e| e.into_inner()).get(id) {
            bar.set_prefix(format!("{id} ({})", threads_label(threads)));
        }
    }

    /// A child job's latest progress line, shown on its bar.
    fn progress(&self, id: &str, line: &str) {
        if let Some(bar) = self.bars.lock().unwrap_or_else(|e| e.into_inner()).get(id) {
            bar.set_message(line.to_string());
        }
    }

    /// Removes a job's bar: it ended, or did not start after all (another process holds it).
    fn unstart(&self, id: &str) {
        if let Some(bar) = self
            .bars
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(id)
        {
            bar.finish_and_clear();
            self.multi.remove(&bar);
        }
    }

    fn finished(&self, id: &str, what: &str) {
        self.overall.inc(1);
        self.unstart(id);
        match self.mode {
            Report::Bars => self.multi.println(format!("{id}: {what}")).unwrap_or(()),
            Report::Lines => eprintln!(
                "[{}/{}] {id}: {what}",
                self.overall.position(),
                self.overall.length().unwrap_or(0)
            ),
            Report::Quiet => {}
        }
    }

    fn done(&self) {
        if self.mode == Report::Bars {
            crate::progress::host(None);
        }
        self.overall.finish_and_clear();
    }
}

/// "1 thread", "2 threads".
pub fn threads_label(threads: usize) -> String {
    format!("{threads} thread{}", if threads == 1 { "" } else { "s" })
}

#[cfg(test)]
mod tests {
    use super::Budget;

    #[test]
    fn free_cores_are_shared_among_the_jobs_starting_together() {
        let mut b = Budget::new(4, None);
        assert_eq!(b.startable(8), 4);
        assert_eq!(b.take(1), vec![4], "a lone job gets every core");
        assert_eq!(b.startable(8), 0);
        b.give(4);
        assert_eq!(b.take(3), vec![2, 1, 1], "the remainder goes to the first");
        b.give(1);
        assert_eq!(b.startable(8), 1);
        assert_eq!(b.take(1), vec![1]);
        b.give(2);
        b.give(1);
        b.give(1);
        assert_eq!(b.free, 4);
        let n = b.startable(6);
        assert_eq!(b.take(n), vec![1; 4], "a wide level runs one job per core");
    }

    #[test]
    fn a_fixed_count_starts_only_what_fits_and_oversubscribes_alone() {
        let mut b = Budget::new(4, Some(2));
        assert_eq!(b.startable(8), 2);
        assert_eq!(b.take(2), vec![2, 2]);
        assert_eq!(b.startable(8), 0);
        let mut wide = Budget::new(2, Some(8));
        assert_eq!(wide.startable(4), 1);
        assert_eq!(wide.take(1), vec![8]);
        assert_eq!(wide.startable(4), 0);
        wide.give(8);
        assert_eq!(wide.free, 2);
    }
}
