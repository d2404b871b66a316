//! Jobs in child processes: `tempo run` executes each job as `tempo worker --child`, so an abort
//! (a failed allocation), an OOM kill or a segfault ends that job alone and is recorded as its
//! failure, while the scheduler and the other jobs go on.
//!
//! The child takes the job's lock itself without waiting and reports how the job ended in its
//! exit status ([`exit`]); it runs in its own process group, so a Ctrl-C at the terminal reaches
//! the scheduler only, which forwards one SIGINT to each child (the child checkpoints and stops)
//! and, on a second Ctrl-C, another (the child exits at once); a scheduler killed outright
//! (SIGKILL) takes its children with it. Its progress bars arrive as
//! marked lines on its stderr (crate::progress), the rest of which is kept for the error message
//! of a child that died. A raised thread grant goes the other way, as a `threads N` line on its
//! stdin ([`follow_grants`]).

use super::exec::Outcome;
use super::plan::JobSpec;
use super::store::Store;
use anyhow::{Context, Result};
use std::collections::VecDeque;
use std::io::Write;
use std::io::{BufRead, BufReader};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The exit statuses of `tempo worker --child`.
pub mod exit {
    /// Ran and stored.
    pub const DONE: i32 = 0;
    /// Failed; the error is recorded in the store (`tmp/failed/ID/`).
    pub const FAILED: i32 = 1;
    /// Not run: an upstream job is not done.
    pub const SKIPPED: i32 = 3;
    /// Stopped on request after checkpointing; the next attempt resumes.
    pub const STOPPED: i32 = 4;
    /// Another process holds the job's lock.
    pub const ELSEWHERE: i32 = 5;
    /// Already in the store.
    pub const ALREADY_DONE: i32 = 6;
    /// Ran again to restore a committed record's outputs, which matched the record.
    pub const RESTORED: i32 = 7;

    /// The status that reports `outcome` (what [`super::ChildRun::run`] reads back).
    pub fn of(outcome: &super::Outcome) -> i32 {
        use super::Outcome;
        match outcome {
            Outcome::Done { .. } => DONE,
            Outcome::Restored { .. } => RESTORED,
            Outcome::AlreadyDone => ALREADY_DONE,
            Outcome::Skipped(_) => SKIPPED,
            Outcome::Stopped => STOPPED,
            Outcome::Elsewhere => ELSEWHERE,
            Outcome::Failed(_) => FAILED,
        }
    }
}

/// In the child: raises `grant` to each `threads N` line the scheduler writes on stdin, until
/// stdin closes.
pub fn follow_grants(grant: &Arc<AtomicUsize>) {
    let grant = grant.clone();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines().map_while(Result::ok) {
            if let Some(n) = line
                .strip_prefix("threads ")
                .and_then(|n| n.trim().parse().ok())
            {
                grant.store(n, Ordering::Relaxed);
            }
        }
    });
}

/// The running children, for the second Ctrl-C.
static CHILDREN: Mutex<Vec<u32>> = Mutex::new(Vec::new());

/// Lines of a child's stderr kept for the message of a child that died.
const TAIL: usize = 20;

/// Sends SIGINT to every running child (the second Ctrl-C: they exit at once).
pub fn interrupt_children() {
    for &pid in CHILDREN.lock().unwrap_or_else(|e| e.into_inner()).iter() {
        interrupt(pid);
    }
}

fn interrupt(pid: u32) {
    // SAFETY: kill(2) with a pid this process spawned and has not reaped yet.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGINT);
    }
}

/// How a child job is run.
pub struct ChildRun<'a> {
    /// The tempo binary.
    pub exe: &'a Path,
    /// The store the job belongs to.
    pub store: &'a Store,
    /// Extra attempts for a failing job (inside the child).
    pub retries: usize,
    /// Set by Ctrl-C: forwarded to the child once.
    pub stop: &'a AtomicBool,
    /// Whether the child's bars come back as lines (for the scheduler's display).
    pub progress: bool,
}

impl ChildRun<'_> {
    /// Runs `job` in a child process (which reads the job's spec, saved here) with the threads
    /// `grant` holds, passing on each raise of it; `on_progress` gets each progress line the
    /// child draws.
    pub fn run(
        &self,
        job: &JobSpec,
        grant: &AtomicUsize,
        on_progress: &(dyn Fn(&str) + Sync),
    ) -> Result<Outcome> {
        let threads = grant.load(Ordering::Relaxed);
        let started = Instant::now();
        self.store.save_spec(job)?;
        let mut cmd = Command::new(self.exe);
        cmd.arg("worker")
            .arg("--store")
            .arg(self.store.root())
            .args(["--job", &job.id, "--threads", &threads.to_string()])
            .args(["--retries", &self.retries.to_string(), "--child"])
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .process_group(0);
        let parent = std::process::id();
        // SAFETY: only async-signal-safe calls (prctl, getppid) between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                // A scheduler killed outright takes its jobs with it, as one process would.
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                if libc::getppid() as u32 != parent {
                    return Err(std::io::Error::other("the scheduler is gone"));
                }
                Ok(())
            });
        }
        if self.progress {
            cmd.env(crate::progress::LINES_ENV, "1")
                .env_remove("TEMPO_NO_PROGRESS");
        } else {
            cmd.env("TEMPO_NO_PROGRESS", "1");
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("cannot start {} for job {}", self.exe.display(), job.id))?;
        let pid = child.id();
        CHILDREN.lock().unwrap_or_else(|e| e.into_inner()).push(pid);
        let stderr = child.stderr.take().expect("stderr is piped");
        let mut stdin = child.stdin.take().expect("stdin is piped");
        let mut told = threads;
        let tail = Mutex::new(VecDeque::new());
        let status = std::thread::scope(|scope| {
            scope.spawn(|| {
                for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                    match line.strip_prefix(crate::progress::MARK) {
                        Some(p) => on_progress(p),
                        None => {
                            let mut t = tail.lock().unwrap_or_else(|e| e.into_inner());
                            if t.len() == TAIL {
                                t.pop_front();
                            }
                            t.push_back(line);
                        }
                    }
                }
            });
            let mut forwarded = false;
            loop {
                if let Some(status) = child.try_wait()? {
                    break Ok::<_, anyhow::Error>((status, forwarded));
                }
                if !forwarded && self.stop.load(Ordering::Relaxed) {
                    interrupt(pid);
                    forwarded = true;
                }
                let now = grant.load(Ordering::Relaxed);
                if now != told {
                    // A child that has just exited cannot read it; its status comes next.
                    let _ = writeln!(stdin, "threads {now}");
                    told = now;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        CHILDREN
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .retain(|&p| p != pid);
        let (status, forwarded) = status?;
        let tail: Vec<String> = tail.into_inner().unwrap_or_else(|e| e.into_inner()).into();
        let last = tail.last().cloned().unwrap_or_default();
        let died = |how: String| -> Result<Outcome> {
            let error = format!(
                "job {} died: {how}; its last output:\n{}",
                job.id,
                tail.join("\n")
            );
            // The child is gone, so its lock is free; another process may have taken it since.
            if let Some(lock) = self.store.try_lock(&job.id)? {
                let work = self.store.work_dir_of(&job.id, pid);
                self.store
                    .record_error(&job.id, Some(&work), &error, &lock)?;
            }
            Ok(Outcome::Failed(error))
        };
        match (status.code(), status.signal()) {
            (Some(exit::DONE), _) => Ok(Outcome::Done {
                seconds: started.elapsed().as_secs_f64(),
            }),
            (Some(exit::RESTORED), _) => Ok(Outcome::Restored {
                seconds: started.elapsed().as_secs_f64(),
            }),
            (Some(exit::ALREADY_DONE), _) => Ok(Outcome::AlreadyDone),
            (Some(exit::SKIPPED), _) => Ok(Outcome::Skipped(last)),
            (Some(exit::STOPPED), _) => Ok(Outcome::Stopped),
            (Some(exit::ELSEWHERE), _) => Ok(Outcome::Elsewhere),
            (Some(exit::FAILED), _) => match self.store.failure(&job.id) {
                Some(e) => Ok(Outcome::Failed(e)),
                // An error before the job started (the store unreadable): nothing recorded.
                None => died(format!("exit status 1 ({last})")),
            },
            (Some(code), _) => died(format!("exit status {code}")),
            // Interrupted before its Ctrl-C handler was installed: stopped, not failed.
            (None, Some(libc::SIGINT)) if forwarded => Ok(Outcome::Stopped),
            (None, Some(signal)) => died(format!("killed by signal {signal} ({})", name(signal))),
            (None, None) => died("ended without a status".into()),
        }
    }
}

/// A signal's usual name.
fn name(signal: i32) -> &'static str {
    match signal {
        libc::SIGABRT => "SIGABRT: an abort, such as a failed memory allocation",
        libc::SIGKILL => "SIGKILL: killed, perhaps by the kernel for lack of memory",
        libc::SIGSEGV => "SIGSEGV: a segmentation fault",
        libc::SIGBUS => "SIGBUS",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        _ => "a signal",
    }
}
