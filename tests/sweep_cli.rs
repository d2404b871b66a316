//! The real `tempo` binary on a store: resume after SIGKILL, two concurrent `tempo run`s,
//! `plan` and `status`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn tempo() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_tempo"));
    c.env("TEMPO_NO_PROGRESS", "1").env_remove("RUST_BACKTRACE");
    c
}

/// A selftest sweep of one alpha and `seeds` beta jobs that each sleep `sleep_ms`.
fn write_sweep(dir: &Path, seeds: usize, sleep_ms: u64) -> PathBuf {
    let seeds: Vec<String> = (0..seeds).map(|s| s.to_string()).collect();
    let path = dir.join("s.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"s\"\npreset = \"ci\"\nseeds = [{}]\n[selftest]\nsleep_ms = {sleep_ms}\nlog = {:?}\n",
            seeds.join(", "),
            dir.join("exec.log")
        ),
    )
    .unwrap();
    path
}

/// What `tempo status results/s` prints in `dir`.
fn status_text(dir: &Path) -> String {
    String::from_utf8_lossy(&run(dir, &["status", "results/s"]).stdout).into_owned()
}

fn run(dir: &Path, args: &[&str]) -> Output {
    let out = tempo().current_dir(dir).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "tempo {args:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `tempo run s.toml` in `dir`, which must fail (a job of it fails).
fn run_failing(dir: &Path) -> Output {
    let out = tempo()
        .current_dir(dir)
        .args(["run", "s.toml"])
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    out
}

fn counts(dir: &Path, what: &str) -> HashMap<String, usize> {
    let mut n = HashMap::new();
    let text = std::fs::read_to_string(dir.join("exec.log")).unwrap_or_default();
    for line in text.lines() {
        if let Some(id) = line.strip_prefix(what) {
            *n.entry(id.trim().to_string()).or_default() += 1;
        }
    }
    n
}

fn done_jobs(store: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(store.join("jobs"))
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn plan_prints_runs_and_jobs_without_running_anything() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 3, 0);
    let a = run(dir.path(), &["plan", "s.toml"]);
    let b = run(dir.path(), &["plan", "s.toml"]);
    let text = String::from_utf8_lossy(&a.stdout);
    assert_eq!(
        a.stdout, b.stdout,
        "plans (and their ids) are the same in every process"
    );
    assert!(text.contains("3 runs"), "{text}");
    assert!(text.contains("4 jobs, 0 done, 4 to run"), "{text}");
    assert!(!dir.path().join("results").exists(), "plan writes nothing");
    let only = run(dir.path(), &["plan", "s.toml", "--only", "seed=2"]);
    assert!(String::from_utf8_lossy(&only.stdout).contains("2 jobs, 0 done"));
}

#[test]
fn a_sweep_of_more_runs_than_the_stated_count_plans_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let n = tempo::sweep::plan::MANY_RUNS + 1;
    write_sweep(dir.path(), n, 0);
    let big = run(dir.path(), &["plan", "s.toml"]);
    let (out, err) = (
        String::from_utf8_lossy(&big.stdout),
        String::from_utf8_lossy(&big.stderr),
    );
    assert!(out.contains(&format!("{n} runs")), "{out}");
    assert!(out.contains(&format!("{} jobs", n + 1)), "{out}");
    assert!(
        err.contains(&format!("warning: {n} runs (more than")),
        "{err}"
    );
    write_sweep(dir.path(), 3, 0);
    let small = run(dir.path(), &["plan", "s.toml"]);
    assert!(!String::from_utf8_lossy(&small.stderr).contains("warning"));
}

#[test]
fn resume_after_sigkill_reruns_only_unfinished_jobs_and_loses_none() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 6, 300);
    let store = dir.path().join("results/s");
    let mut child = tempo()
        .current_dir(dir.path())
        .args(["run", "s.toml", "--jobs", "1"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once some jobs are finished and one is half way.
    let t0 = Instant::now();
    while done_jobs(&store).len() < 3 {
        assert!(t0.elapsed() < Duration::from_secs(30), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(150));
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let before = done_jobs(&store);
    assert!((3..7).contains(&before.len()), "{before:?}");
    let descriptions: Vec<String> = before
        .iter()
        .map(|id| std::fs::read_to_string(store.join("jobs").join(id).join("job.json")).unwrap())
        .collect();

    let out = run(dir.path(), &["run", "s.toml", "--jobs", "1"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains(&format!(
            "ran {}, already done {}",
            7 - before.len(),
            before.len()
        )),
        "{text}"
    );
    let after = done_jobs(&store);
    assert_eq!(after.len(), 7);
    let starts = counts(dir.path(), "start ");
    for (id, desc) in before.iter().zip(&descriptions) {
        assert_eq!(
            starts[id], 1,
            "{id} was finished before the kill and must not run again"
        );
        let now = std::fs::read_to_string(store.join("jobs").join(id).join("job.json")).unwrap();
        assert_eq!(&now, desc, "{id} was rewritten");
    }
    assert!(counts(dir.path(), "end ").values().all(|&n| n <= 2));
    let work: Vec<_> = std::fs::read_dir(store.join("tmp/work")).unwrap().collect();
    assert!(work.is_empty(), "a finished sweep leaves no work folders");
}

#[test]
fn two_concurrent_runs_do_every_job_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 7, 150);
    let spawn = || {
        tempo()
            .current_dir(dir.path())
            .args(["run", "s.toml", "--jobs", "1", "--cores", "1"])
            .output()
    };
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(spawn);
        let b = s.spawn(spawn);
        (a.join().unwrap().unwrap(), b.join().unwrap().unwrap())
    });
    assert!(a.status.success() && b.status.success());
    let store = dir.path().join("results/s");
    assert_eq!(done_jobs(&store).len(), 8);
    let starts = counts(dir.path(), "start ");
    let ends = counts(dir.path(), "end ");
    assert_eq!(starts.len(), 8);
    assert!(starts.values().all(|&n| n == 1), "{starts:?}");
    assert!(ends.values().all(|&n| n == 1), "{ends:?}");
    // Both did some of the work (the beta jobs are independent once alpha is done).
    let ran = |o: &Output| {
        let t = String::from_utf8_lossy(&o.stdout).into_owned();
        let n: usize = t
            .split("ran ")
            .nth(1)
            .unwrap()
            .split(',')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        n
    };
    assert_eq!(ran(&a) + ran(&b), 8);

    let text = status_text(dir.path());
    assert!(
        text.contains("total             8        0        0        0        0"),
        "{text}"
    );
}

#[test]
fn failing_sweep_exits_nonzero_and_status_shows_the_error() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("s.toml"),
        "name = \"s\"\npreset = \"ci\"\nseeds = [0, 1]\n[selftest]\npanic_when = { stage = \"beta\", \"data.seed\" = 1 }\n",
    )
    .unwrap();
    let out = run_failing(dir.path());
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 jobs failed"));
    let text = status_text(dir.path());
    assert!(text.contains("told to panic"), "{text}");
    assert!(
        text.contains("beta              1        0        1        0        0"),
        "{text}"
    );
}

#[test]
fn ctrl_c_lets_a_stage_without_checkpoints_finish_and_stops_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 5, 400);
    let store = dir.path().join("results/s");
    let child = tempo()
        .current_dir(dir.path())
        .args(["run", "s.toml", "--jobs", "1"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while counts(dir.path(), "start ").len() < 2 {
        assert!(t0.elapsed() < Duration::from_secs(30), "no progress");
        std::thread::sleep(Duration::from_millis(10));
    }
    // SIGINT while the second job runs.
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    assert!(
        !out.status.success(),
        "a stopped sweep is not a finished one"
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("stopping"));
    // The running job (a stage without a training loop) was finished and stored, nothing else
    // started, no work folder is left.
    assert_eq!(done_jobs(&store).len(), 2);
    assert_eq!(counts(dir.path(), "start ").len(), 2);
    assert!(
        std::fs::read_dir(store.join("tmp/work"))
            .unwrap()
            .next()
            .is_none()
    );
    let out = run(dir.path(), &["run", "s.toml"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("ran 4, already done 2"));
}

#[test]
fn slurm_scripts_run_by_hand_give_the_same_store() {
    // What the array tasks do, without Slurm: each line of each level's job list is one
    // `tempo worker` call; levels run in order.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("s.toml"),
        "name = \"s\"\npreset = \"ci\"\nseeds = [0, 1]\n[grid]\nenv.grid = [6, 7]\n\
         [selftest]\npanic_when = { stage = \"alpha\", \"env.grid\" = 6 }\n\
         [slurm]\ncpus = 2\nextra = [\"--account=rl\"]\n",
    )
    .unwrap();
    let out = run(dir.path(), &["submit", "s.toml", "--dry-run"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("level 0 alpha: 2 tasks"), "{text}");
    let slurm = dir.path().join("results/s/tmp/slurm");
    let script = std::fs::read_to_string(slurm.join("L1-beta.sbatch")).unwrap();
    assert!(
        script.contains("#SBATCH --cpus-per-task=2\n#SBATCH --account=rl\n"),
        "{script}"
    );
    // A later plan of the same store must not strand the queued tasks.
    run(
        dir.path(),
        &["run", "s.toml", "--only", "env.grid=7", "--only", "seed=0"],
    );
    let mut codes = Vec::new();
    for level in ["L0-alpha", "L1-beta"] {
        let list = std::fs::read_to_string(slurm.join(format!("{level}.jobs"))).unwrap();
        for job in list.lines() {
            let out = tempo()
                .current_dir(dir.path())
                .args([
                    "worker",
                    "--store",
                    "results/s",
                    "--job",
                    job,
                    "--threads",
                    "2",
                ])
                .output()
                .unwrap();
            codes.push((
                job.to_string(),
                out.status.success(),
                String::from_utf8_lossy(&out.stdout).into_owned(),
            ));
        }
    }
    // alpha(6) fails (non-zero exit), its betas report skipped, the rest is done.
    assert_eq!(
        codes.iter().filter(|(_, ok, _)| !ok).count(),
        1,
        "{codes:?}"
    );
    assert_eq!(
        codes
            .iter()
            .filter(|(_, _, o)| o.contains("skipped"))
            .count(),
        2,
        "{codes:?}"
    );
    assert_eq!(
        codes
            .iter()
            .filter(|(_, _, o)| o.contains("already done"))
            .count(),
        2,
        "{codes:?}"
    );
    assert_eq!(done_jobs(&dir.path().join("results/s")).len(), 3);
    let bad = tempo()
        .current_dir(dir.path())
        .args([
            "worker",
            "--store",
            "results/s",
            "--job",
            "beta-0000000000000000",
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("beta-0000000000000000 was never planned")
    );
}

#[test]
fn status_shows_each_running_jobs_threads() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 2, 2500);
    let child = tempo()
        .current_dir(dir.path())
        .args(["run", "s.toml", "--cores", "2"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The lone alpha holds both cores; the two betas after it one each.
    let mut seen = Vec::new();
    let t0 = Instant::now();
    while seen.len() < 2 {
        assert!(t0.elapsed() < Duration::from_secs(60), "saw only {seen:?}");
        let store = dir.path().join("results/s");
        if store.join("tmp/plan.json").is_file() {
            let text = status_text(dir.path());
            let running: Vec<&str> = text.lines().filter(|l| l.starts_with("running ")).collect();
            if running.len() == 1 && running[0].starts_with("running alpha-") {
                if running[0].contains(": 2 threads (pid ") && !seen.contains(&"alpha") {
                    seen.push("alpha");
                }
            } else if running.len() == 2 && running.iter().all(|l| l.contains(": 1 thread (pid ")) {
                seen.push("betas");
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(seen, ["alpha", "betas"]);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
}

#[test]
fn a_child_job_grows_onto_cores_its_ended_sibling_leaves_idle() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("s.toml"),
        "name = \"s\"\npreset = \"ci\"\nseeds = [0, 1]\n[selftest]\nsleep_ms = 400\n\
         slow_when = { \"data.seed\" = 1 }\n",
    )
    .unwrap();
    run(dir.path(), &["run", "s.toml", "--cores", "2"]);
    let store = dir.path().join("results/s/jobs");
    let read = |id: &str, file: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(store.join(id).join(file)).unwrap()).unwrap()
    };
    let mut most = Vec::new();
    for id in done_jobs(&dir.path().join("results/s")) {
        let (desc, summary) = (read(&id, "job.json"), read(&id, "summary.json"));
        if id.starts_with("beta-") {
            assert_eq!(desc["threads"], 1, "{id}");
            most.push((
                summary["seed"].as_u64(),
                summary["pool_threads_max"].as_u64(),
            ));
        }
    }
    most.sort();
    assert_eq!(
        most,
        [(Some(0), Some(1)), (Some(1), Some(2))],
        "the slow beta's child took the second core through its stdin"
    );
}

#[test]
fn only_selects_what_runs_never_what_the_store_remembers() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 4, 0);
    run(dir.path(), &["run", "s.toml"]);
    let index = |dir: &Path| std::fs::read_to_string(dir.join("results/s/index.csv")).unwrap();
    assert_eq!(index(dir.path()).lines().count(), 5);
    // Rerunning one seed keeps every run in the index and the plan.
    let out = run(dir.path(), &["run", "s.toml", "--only", "seed=2"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("already done 2"));
    assert_eq!(index(dir.path()).lines().count(), 5);
    assert!(status_text(dir.path()).contains("sweep s: 4 runs, 5 jobs"));
    // A fresh store run with --only indexes the other runs as pending.
    let fresh = tempfile::tempdir().unwrap();
    write_sweep(fresh.path(), 4, 0);
    run(fresh.path(), &["run", "s.toml", "--only", "seed=1"]);
    let text = index(fresh.path());
    assert_eq!(text.lines().count(), 5, "{text}");
    assert_eq!(text.matches(",done,").count(), 1, "{text}");
    assert_eq!(text.matches(",pending,").count(), 3, "{text}");
    // Matching nothing is an error that lists the values there are, and changes nothing.
    let out = tempo()
        .current_dir(dir.path())
        .args(["run", "s.toml", "--only", "seed=9"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("matches none") && err.contains("seed takes 0, 1, 2, 3"),
        "{err}"
    );
    assert_eq!(index(dir.path()).lines().count(), 5);
}

#[test]
fn a_done_job_with_an_unreadable_summary_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 2, 0);
    run(dir.path(), &["run", "s.toml"]);
    let store = dir.path().join("results/s");
    let beta = done_jobs(&store)
        .into_iter()
        .find(|j| j.starts_with("beta-"))
        .unwrap();
    std::fs::write(
        store.join("jobs").join(&beta).join("summary.json"),
        "{ trunc",
    )
    .unwrap();
    let text = status_text(dir.path());
    assert!(
        text.contains(&format!("warning {beta}: "))
            && text.contains("summary.json is not a summary"),
        "{text}"
    );
    let index = std::fs::read_to_string(store.join("index.csv")).unwrap();
    let header: Vec<&str> = index.lines().next().unwrap().split(',').collect();
    let column = header
        .iter()
        .position(|c| *c == "warning")
        .expect("a warning column");
    let flagged = index
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(column).is_some_and(|c| c.contains(&beta)))
        .count();
    assert_eq!(flagged, 1, "{index}");
}

#[test]
fn a_job_that_aborts_its_process_fails_alone() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("s.toml"),
        "name = \"s\"\npreset = \"ci\"\nseeds = [0, 1, 2]\n\
         [selftest]\nabort_when = { stage = \"beta\", \"data.seed\" = 1 }\n",
    )
    .unwrap();
    for attempt in 0..2 {
        let out = run_failing(dir.path());
        let (stdout, stderr) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        assert!(
            stderr.contains("1 jobs failed"),
            "attempt {attempt}: {stderr}"
        );
        let ran = if attempt == 0 {
            "ran 3"
        } else {
            "ran 0, already done 3"
        };
        assert!(stdout.contains(ran), "attempt {attempt}: {stdout}");
        let text = status_text(dir.path());
        assert!(
            text.contains("beta              2        0        1        0        0"),
            "attempt {attempt}: {text}"
        );
        assert!(text.contains("died: killed by signal 6 (SIGABRT"), "{text}");
    }
    let store = dir.path().join("results/s");
    let failed: Vec<_> = std::fs::read_dir(store.join("tmp/failed"))
        .unwrap()
        .collect();
    assert_eq!(failed.len(), 1);
    let error =
        std::fs::read_to_string(failed[0].as_ref().unwrap().path().join("error.txt")).unwrap();
    assert!(
        error.contains("told to abort"),
        "the child's last output is kept: {error}"
    );
}

#[test]
fn an_absurd_size_is_refused_before_it_allocates_and_fails_alone() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("s.toml"),
        "name = \"s\"\npreset = \"ci\"\nstages = [\"base\"]\n[set]\n\
         data.episodes_per_task = 4\ndata.star_episodes_per_task = 2\ndata.trace_episodes = 0\n\
         base.steps = 2\nbase.eval_every = 2\nbase.eval_episodes = 4\n\
         [grid]\nbase.batch = [8, 100000000]\n",
    )
    .unwrap();
    let out = run_failing(dir.path());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("ran 2, already done 0, failed 1"),
        "{stdout}"
    );
    assert!(
        stdout.contains("needs at least an estimated")
            && stdout.contains("base.batch 100000000 ×")
            && stdout.contains("more than this machine's"),
        "{stdout}"
    );
    assert!(status_text(dir.path()).contains("base              1        0        1"));
}

#[test]
fn a_double_ctrl_c_still_refreshes_the_index() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 3, 1500);
    let child = tempo()
        .current_dir(dir.path())
        .args(["run", "s.toml"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while counts(dir.path(), "end ").is_empty() || counts(dir.path(), "start ").len() < 2 {
        assert!(t0.elapsed() < Duration::from_secs(30), "no progress");
        std::thread::sleep(Duration::from_millis(10));
    }
    for _ in 0..2 {
        let kill = Command::new("kill")
            .args(["-INT", &child.id().to_string()])
            .status()
            .unwrap();
        assert!(kill.success());
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let index = std::fs::read_to_string(dir.path().join("results/s/index.csv")).unwrap();
    assert_eq!(index.lines().count(), 4, "{index}");
    assert!(index.contains("alpha-"), "{index}");
}

#[test]
fn reuse_copies_another_stores_finished_jobs_and_runs_only_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    write_sweep(dir.path(), 2, 0);
    run(dir.path(), &["run", "s.toml"]);
    let source = dir.path().join("results/s");
    let before = done_jobs(&source);
    assert_eq!(before.len(), 3);
    // Sweep `t` is `s` with a third seed: alpha and two betas are the same computations.
    write_sweep(dir.path(), 3, 0);
    let text = std::fs::read_to_string(dir.path().join("s.toml")).unwrap();
    std::fs::write(
        dir.path().join("t.toml"),
        text.replace("name = \"s\"", "name = \"t\""),
    )
    .unwrap();
    let planned = run(dir.path(), &["plan", "t.toml", "--reuse", "results/s"]);
    let planned = String::from_utf8_lossy(&planned.stdout);
    assert!(
        planned.contains("4 jobs, 0 done, 3 to copy from --reuse, 1 to run"),
        "{planned}"
    );
    let out = run(dir.path(), &["run", "t.toml", "--reuse", "results/s"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("reused 3 jobs from results/s (alpha 1, beta 2)"),
        "{stdout}"
    );
    assert!(stdout.contains("ran 1, already done 3"), "{stdout}");
    let started = counts(dir.path(), "start ");
    assert_eq!(started.len(), 4, "{started:?}");
    assert!(
        started.values().all(|&n| n == 1),
        "nothing ran twice: {started:?}"
    );
    let target = dir.path().join("results/t");
    let after = done_jobs(&target);
    assert_eq!(after.len(), 4);
    for id in &before {
        let read = |store: &Path, file: &str| {
            std::fs::read_to_string(store.join("jobs").join(id).join(file)).unwrap()
        };
        assert_eq!(read(&source, "out.txt"), read(&target, "out.txt"), "{id}");
        let copied: serde_json::Value = serde_json::from_str(&read(&target, "job.json")).unwrap();
        let store = copied["reused_from"]["store"].as_str().unwrap();
        assert!(store.ends_with("results/s"), "{store}");
        assert!(
            !read(&source, "job.json").contains("reused_from"),
            "the source is only read"
        );
    }
    assert_eq!(done_jobs(&source), before);
    let log = std::fs::read_to_string(target.join("runs.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    assert_eq!(
        (line["ran"].as_u64(), line["reused"].as_u64()),
        (Some(1), Some(3))
    );
    // Again: nothing left to copy or run.
    let again = run(dir.path(), &["run", "t.toml", "--reuse", "results/s"]);
    assert!(String::from_utf8_lossy(&again.stdout).contains("reused 0 jobs from results/s\n"));

    let refused = |args: &[&str], why: &str| {
        let out = tempo().current_dir(dir.path()).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(why),
            "{args:?}: {err}"
        );
    };
    refused(
        &["run", "t.toml", "--reuse", "results/nowhere"],
        "not a sweep store",
    );
    refused(
        &["run", "t.toml", "--reuse", "results/t"],
        "this sweep's own store",
    );
    // A source job whose recorded hash is not the plan's is refused, and nothing is copied.
    let alpha = before.iter().find(|j| j.starts_with("alpha-")).unwrap();
    let desc = source.join("jobs").join(alpha).join("job.json");
    let text = std::fs::read_to_string(&desc).unwrap();
    let hash = serde_json::from_str::<serde_json::Value>(&text).unwrap()["hash"]
        .as_str()
        .unwrap()
        .to_string();
    std::fs::write(&desc, text.replace(&hash, &"0".repeat(64))).unwrap();
    std::fs::write(
        dir.path().join("u.toml"),
        std::fs::read_to_string(dir.path().join("t.toml"))
            .unwrap()
            .replace("name = \"t\"", "name = \"u\""),
    )
    .unwrap();
    refused(&["run", "u.toml", "--reuse", "results/s"], "not reused");
    assert!(done_jobs(&dir.path().join("results/u")).is_empty());
}

#[test]
fn a_clone_of_a_committed_store_restores_what_a_new_run_reads_and_counts_it_apart() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = "name = \"r\"\npreset = \"ci\"\nstages = [\"meta\", \"rl\"]\n[set]\n\
        data.episodes_per_task = 8\ndata.star_episodes_per_task = 4\ndata.trace_episodes = 0\n\
        base.steps = 10\nbase.eval_every = 5\nbase.eval_episodes = 8\nbase.batch = 8\n\
        meta.steps = 5\nmeta.batch = 8\nmeta.trace_trajectories = 1\nrl.episodes = 32\n";
    std::fs::write(dir.path().join("r.toml"), tiny).unwrap();
    run(dir.path(), &["run", "r.toml"]);
    // The clone: every job's record, none of the git-ignored weights, datasets, checkpoints.
    let jobs = dir.path().join("results/r/jobs");
    for job in done_jobs(&dir.path().join("results/r")) {
        for entry in std::fs::read_dir(jobs.join(&job)).unwrap().flatten() {
            let (path, name) = (
                entry.path(),
                entry.file_name().to_string_lossy().to_string(),
            );
            if path.is_dir() {
                std::fs::remove_dir_all(&path).unwrap();
            } else if name.ends_with(".safetensors") || name.ends_with(".mcap") {
                std::fs::remove_file(&path).unwrap();
            }
        }
    }
    // A second internal-RL seed reads the base and the metacontroller, which read the data.
    std::fs::write(
        dir.path().join("r.toml"),
        format!("{tiny}[grid]\nrl.seed = [0, 1]\n"),
    )
    .unwrap();
    let planned = run(dir.path(), &["plan", "r.toml"]);
    let planned = String::from_utf8_lossy(&planned.stdout);
    assert!(
        planned.contains("5 jobs, 4 done, 4 to run (3 of them committed records"),
        "{planned}"
    );
    let out = run(dir.path(), &["run", "r.toml"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("ran 1 (and restored the outputs of 3 committed records), already done 1"),
        "{stdout}"
    );
    let log = std::fs::read_to_string(dir.path().join("results/r/runs.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    assert_eq!(
        (line["ran"].as_u64(), line["restored"].as_u64()),
        (Some(1), Some(3))
    );
    let report = std::fs::read_to_string(dir.path().join("results/r/REPORT.md")).unwrap();
    assert!(
        report.contains("| ran | restored | reused | failed |"),
        "{report}"
    );
}
