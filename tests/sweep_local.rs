//! Planning and the local scheduler on synthetic stages: job hashes, sharing, failure isolation,
//! retries, resume.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use tempo::stages::Registry;
use tempo::sweep::local::{LocalOptions, Report, Summary, run_local};
use tempo::sweep::plan::plan;
use tempo::sweep::{JobState, Plan, Store, SweepSpec, registry_for};

fn spec(text: &str) -> SweepSpec {
    SweepSpec::parse(Path::new("test.toml"), text.to_string()).unwrap()
}

fn planned(text: &str) -> (SweepSpec, Registry, Plan) {
    let s = spec(text);
    let r = registry_for(&s);
    let p = plan(&s, &r, &[]).unwrap();
    (s, r, p)
}

/// The job id of `stage` in the single run of a sweep with these overrides.
fn id_of(stage: &str, set: &str) -> String {
    let (_, _, p) = planned(&format!("preset = \"ci\"\n[selftest]\n[set]\n{set}\n"));
    assert_eq!(p.runs.len(), 1);
    p.job_of(&p.runs[0], stage).unwrap().id.clone()
}

#[test]
fn job_hash_is_stable_and_covers_exactly_its_section_and_upstream() {
    let base = "env.grid = 7\ndata.seed = 3";
    let (alpha, beta) = (id_of("alpha", base), id_of("beta", base));
    // Stable: the same description gives the same ids, whatever order keys are written in.
    assert_eq!(alpha, id_of("alpha", "data.seed = 3\nenv.grid = 7"));
    assert_eq!(beta, id_of("beta", "data.seed = 3\nenv.grid = 7"));
    assert!(alpha.starts_with("alpha-") && alpha.len() == "alpha-".len() + 16);
    // A change of beta's own section (data) changes beta only: alpha does not read data.
    assert_eq!(alpha, id_of("alpha", "env.grid = 7\ndata.seed = 4"));
    assert_ne!(beta, id_of("beta", "env.grid = 7\ndata.seed = 4"));
    assert_ne!(
        beta,
        id_of("beta", "env.grid = 7\ndata.seed = 3\ndata.epsilon = 0.2")
    );
    // A change upstream (env, read by alpha) changes alpha and, through its id, beta.
    assert_ne!(alpha, id_of("alpha", "env.grid = 6\ndata.seed = 3"));
    assert_ne!(beta, id_of("beta", "env.grid = 6\ndata.seed = 3"));
    assert_ne!(
        alpha,
        id_of("alpha", "env.max_steps = 99\ndata.seed = 3\nenv.grid = 7")
    );
}

fn opts(jobs: usize, retries: usize) -> LocalOptions {
    LocalOptions {
        jobs,
        cores: 2,
        threads_per_job: None,
        isolate: None,
        retries,
        report: Report::Quiet,
    }
}

/// Runs every job of `p` that is not done, never asked to stop.
fn run_all(p: &Plan, store: &Store, registry: &Registry, opts: &LocalOptions) -> Summary {
    run_local(p, store, registry, opts, &Arc::new(AtomicBool::new(false))).unwrap()
}

fn starts(log: &Path) -> HashMap<String, usize> {
    let mut n = HashMap::new();
    for line in std::fs::read_to_string(log).unwrap_or_default().lines() {
        if let Some(id) = line.strip_prefix("start ") {
            *n.entry(id.to_string()).or_default() += 1;
        }
    }
    n
}

#[test]
fn shared_upstream_job_is_planned_and_run_once() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("exec.log");
    let (_, registry, p) = planned(&format!(
        "preset = \"ci\"\nseed_keys = [\"data.seed\"]\nseeds = [0, 1, 2, 3]\n\
         [selftest]\nlog = {:?}\n",
        log
    ));
    assert_eq!(p.runs.len(), 4);
    let alphas: Vec<_> = p.jobs.iter().filter(|j| j.stage() == "alpha").collect();
    assert_eq!(alphas.len(), 1, "the four runs share one alpha job");
    assert_eq!(p.runs_of(0), vec![0, 1, 2, 3]);
    assert_eq!(p.jobs.iter().filter(|j| j.stage() == "beta").count(), 4);

    let store = Store::open(&dir.path().join("store")).unwrap();
    let s = run_all(&p, &store, &registry, &opts(2, 0));
    assert_eq!(s.ran.len(), 5);
    let n = starts(&log);
    assert_eq!(n[&alphas[0].id], 1);
    assert!(n.values().all(|&c| c == 1), "{n:?}");
    // Beta read its upstream's artifact.
    for j in p.jobs.iter().filter(|j| j.stage() == "beta") {
        let out = std::fs::read_to_string(store.job_dir(&j.id).join("out.txt")).unwrap();
        assert!(out.contains(&alphas[0].id), "{out}");
    }
    // Resume: a second run finds everything done and runs nothing.
    let s = run_all(&p, &store, &registry, &opts(2, 0));
    assert!(s.ran.is_empty());
    assert_eq!(s.already_done, 5);
    assert_eq!(starts(&log).values().sum::<usize>(), 5);
}

#[test]
fn panicking_job_is_recorded_its_dependents_skipped_and_the_rest_runs() {
    let dir = tempfile::tempdir().unwrap();
    let (_, registry, p) = planned(
        "preset = \"ci\"\nseeds = [0, 1]\n[grid]\nenv.grid = [6, 7]\n\
         [selftest]\npanic_when = { stage = \"alpha\", \"env.grid\" = 6 }\n\
         fail_when = { stage = \"beta\", \"env.grid\" = 7, \"data.seed\" = 1 }\n",
    );
    // alpha(6) panics → its 2 betas are skipped; alpha(7) runs, beta(7, seed 1) fails.
    assert_eq!(p.jobs.len(), 6);
    let store = Store::open(&dir.path().join("store")).unwrap();
    let s = run_all(&p, &store, &registry, &opts(2, 0));
    assert_eq!(s.ran.len(), 2, "alpha(7) and beta(7, seed 0)");
    assert_eq!(s.failed.len(), 2);
    assert_eq!(s.skipped.len(), 2);
    assert!(
        s.failed
            .iter()
            .any(|(id, e)| id.starts_with("alpha-") && e.contains("panicked"))
    );
    assert!(
        s.failed
            .iter()
            .any(|(id, e)| id.starts_with("beta-") && e.contains("told to fail"))
    );

    let states = store.states(&p).unwrap();
    let count = |l: &str| states.iter().filter(|s| s.label() == l).count();
    assert_eq!(
        (count("done"), count("failed"), count("skipped")),
        (2, 2, 2)
    );
    for (job, state) in p.jobs.iter().zip(&states) {
        if let JobState::Skipped(why) = state {
            let up = &p.jobs[job.upstream[0] as usize];
            assert_eq!(up.stage(), "alpha");
            assert!(why.contains(&up.id), "{why}");
            assert!(!store.is_done(&job.id));
        }
    }
    // The index has one row per run with its status.
    store.write_index(&p).unwrap();
    let csv = std::fs::read_to_string(store.root().join("index.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 5);
    assert!(
        rows[0].starts_with("run,status,env.grid,seed,alpha:job,beta:job"),
        "{}",
        rows[0]
    );
    assert_eq!(rows.iter().filter(|r| r.contains(",failed,")).count(), 3);
    assert_eq!(rows.iter().filter(|r| r.contains(",done,")).count(), 1);
    let jsonl = std::fs::read_to_string(store.root().join("index.jsonl")).unwrap();
    assert_eq!(jsonl.lines().count(), 4);
}

#[test]
fn retries_rerun_a_failing_job_and_keep_its_last_error() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("exec.log");
    let (_, registry, p) = planned(&format!(
        "preset = \"ci\"\n[selftest]\nlog = {log:?}\nfail_when = {{ stage = \"beta\" }}\n"
    ));
    let store = Store::open(&dir.path().join("store")).unwrap();
    let s = run_all(&p, &store, &registry, &opts(1, 2));
    let beta = &p.job_of(&p.runs[0], "beta").unwrap().id;
    assert_eq!(starts(&log)[beta], 3, "one attempt and two retries");
    assert_eq!(s.failed.len(), 1);
    assert!(s.failed[0].1.contains("attempt 3"), "{}", s.failed[0].1);
    assert!(store.failure(beta).unwrap().contains("told to fail"));
    assert!(store.is_done(&p.job_of(&p.runs[0], "alpha").unwrap().id));
}

#[test]
fn a_stop_request_starts_nothing_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (_, registry, p) = planned("preset = \"ci\"\nseeds = [0, 1]\n[selftest]\n");
    let store = Store::open(&dir.path().join("store")).unwrap();
    let s = run_local(
        &p,
        &store,
        &registry,
        &opts(1, 0),
        &Arc::new(AtomicBool::new(true)),
    )
    .unwrap();
    assert_eq!((s.ran.len(), s.stopped), (0, 3));
    let s = run_all(&p, &store, &registry, &opts(1, 0));
    assert_eq!(s.ran.len(), 3);
}

/// One finished job as the thread budget's tests see it: its threads at start (job.json), the
/// pool the stage started in and the largest it ran a step in (its summary), when it ran, and
/// each raise of its grant that a step ran under (job.json's `grants`).
struct Ran {
    stage: String,
    threads: usize,
    pool: usize,
    pool_max: usize,
    from: f64,
    to: f64,
    grants: Vec<(f64, usize)>,
}

impl Ran {
    /// The threads the job ran with at time `t` (0 outside its run).
    fn threads_at(&self, t: f64) -> usize {
        if t < self.from || t >= self.to - 0.002 {
            return 0;
        }
        self.grants
            .iter()
            .rev()
            .find(|(at, _)| *at <= t)
            .map_or(self.threads, |&(_, n)| n)
    }
}

/// Runs a selftest sweep on `cores` cores (`fixed`: `--threads-per-job`); every job, plan order.
fn run_budgeted(text: &str, cores: usize, fixed: Option<usize>) -> Vec<Ran> {
    let dir = tempfile::tempdir().unwrap();
    let (_, registry, p) = planned(text);
    let store = Store::open(&dir.path().join("store")).unwrap();
    let opts = LocalOptions {
        jobs: cores,
        cores,
        threads_per_job: fixed,
        ..opts(1, 0)
    };
    let s = run_all(&p, &store, &registry, &opts);
    assert_eq!(s.ran.len(), p.jobs.len(), "{:?}", s.failed);
    p.jobs
        .iter()
        .map(|j| {
            let text = std::fs::read_to_string(store.job_dir(&j.id).join("job.json")).unwrap();
            let desc: serde_json::Value = serde_json::from_str(&text).unwrap();
            let summary = store.metrics(&j.id).unwrap();
            let from = desc["started_unix"].as_f64().unwrap();
            Ran {
                stage: j.stage().to_string(),
                threads: desc["threads"].as_u64().unwrap() as usize,
                pool: summary["pool_threads"].as_u64().unwrap() as usize,
                pool_max: summary["pool_threads_max"].as_u64().unwrap() as usize,
                from,
                to: from + desc["seconds"].as_f64().unwrap(),
                grants: desc["grants"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|g| (g[0].as_f64().unwrap(), g[1].as_u64().unwrap() as usize))
                    .collect(),
            }
        })
        .collect()
}

/// The most threads run with at once, over every moment a job started or grew (2 ms of slack
/// at a job's end for the two clocks its times come from).
fn peak(jobs: &[Ran]) -> usize {
    let moments = jobs
        .iter()
        .flat_map(|a| std::iter::once(a.from).chain(a.grants.iter().map(|g| g.0)));
    moments
        .map(|t| jobs.iter().map(|b| b.threads_at(t)).sum())
        .max()
        .unwrap_or(0)
}

fn threads_of(jobs: &[Ran], stage: &str) -> Vec<usize> {
    jobs.iter()
        .filter(|j| j.stage == stage)
        .map(|j| j.threads)
        .collect()
}

#[test]
fn the_thread_budget_gives_free_cores_to_the_jobs_that_can_start() {
    let sweep = |seeds: usize, extra: &str| {
        format!(
            "preset = \"ci\"\nseed_keys = [\"data.seed\"]\nseeds = [{}]\n{extra}\
             [selftest]\nsleep_ms = 120\n",
            (0..seeds)
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )
    };
    // A chain: each job is alone, and gets every core.
    let chain = run_budgeted(&sweep(1, ""), 3, None);
    assert_eq!(threads_of(&chain, "alpha"), vec![3]);
    assert_eq!(threads_of(&chain, "beta"), vec![3]);
    // A level of k ≥ cores jobs: one thread each, after the lone alpha's two.
    let wide = run_budgeted(&sweep(6, ""), 2, None);
    assert_eq!(threads_of(&wide, "alpha"), vec![2]);
    assert_eq!(threads_of(&wide, "beta"), vec![1; 6]);
    // Three jobs starting together on four cores share them, the first in plan order taking
    // the remainder.
    let three = run_budgeted(&sweep(3, ""), 4, None);
    assert_eq!(threads_of(&three, "beta"), vec![2, 1, 1]);
    // A wider DAG (three alphas, nine betas) on three cores.
    let grid = run_budgeted(&sweep(3, "[grid]\nenv.grid = [5, 6, 7]\n"), 3, None);
    assert_eq!(grid.len(), 12);
    // A fixed count is what every job gets, alone or not.
    let fixed = run_budgeted(&sweep(3, ""), 4, Some(1));
    assert_eq!(threads_of(&fixed, "alpha"), vec![1]);
    assert_eq!(threads_of(&fixed, "beta"), vec![1; 3]);
    for (jobs, cores) in [
        (&chain, 3),
        (&wide, 2),
        (&three, 4),
        (&grid, 3),
        (&fixed, 4),
    ] {
        assert!(
            peak(jobs) <= cores,
            "{} threads at once on {cores} cores",
            peak(jobs)
        );
        for j in jobs.iter() {
            assert_eq!(j.pool, j.threads, "the stage ran in a pool of its budget");
        }
    }
    assert_eq!(peak(&wide), 2, "the wide level kept both cores busy");
}

#[test]
fn a_running_job_grows_onto_the_cores_its_ended_siblings_leave_idle() {
    // Alpha alone on both cores, then two betas on one each; the seed-1 beta runs five times as
    // long and takes the other core once its sibling has ended.
    let text = "preset = \"ci\"\nseed_keys = [\"data.seed\"]\nseeds = [0, 1]\n[selftest]\n\
                sleep_ms = 300\nslow_when = { \"data.seed\" = 1 }\n";
    let jobs = run_budgeted(text, 2, None);
    let (fast, slow) = (&jobs[1], &jobs[2]);
    assert_eq!((fast.threads, slow.threads), (1, 1));
    assert_eq!(
        (fast.pool_max, slow.pool_max),
        (1, 2),
        "only the slow beta grew"
    );
    assert_eq!(slow.grants.len(), 1, "{:?}", slow.grants);
    assert!(
        slow.grants[0].0 >= fast.to - 0.002,
        "it grew after its sibling ended"
    );
    assert!(
        peak(&jobs) <= 2,
        "{} threads at once on 2 cores",
        peak(&jobs)
    );
    // A fixed count never grows.
    let fixed = run_budgeted(text, 2, Some(1));
    assert!(fixed.iter().all(|j| j.pool_max == 1 && j.grants.is_empty()));
}

/// A full disk, played by /dev/full: the temporary a write goes through is a link to it.
fn full_disk_at(path: &Path) {
    std::os::unix::fs::symlink("/dev/full", path).unwrap();
}

#[test]
fn a_job_whose_results_meet_a_full_disk_is_recorded_as_failed_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (_, registry, p) = planned("preset = \"ci\"\n[selftest]\n");
    let store = Store::open(&dir.path().join("store")).unwrap();
    let alpha = p.jobs[0].id.clone();
    // The work folder this process will use, kept (as a stopped attempt's is) with its
    // summary's temporary on the full disk.
    let work = store.work_dir_of(&alpha, std::process::id());
    std::fs::create_dir_all(&work).unwrap();
    std::fs::write(work.join(".stopped"), "").unwrap();
    full_disk_at(&work.join(format!("summary.tmp{}", std::process::id())));
    let s = run_all(&p, &store, &registry, &opts(1, 0));
    assert_eq!(s.failed.len(), 1, "{:?}", s.failed);
    assert_eq!(s.skipped.len(), 1, "beta needs alpha");
    let error = store.failure(&alpha).unwrap();
    assert!(error.contains("No space left on device"), "{error}");
    assert!(error.contains("summary.tmp"), "{error}");
    assert!(matches!(store.states(&p).unwrap()[0], JobState::Failed(_)));
    assert!(!store.is_done(&alpha));

    // The index's temporary on the full disk: an error naming it, and nothing left behind.
    let root = store.root();
    full_disk_at(&root.join(format!("index.tmp{}", std::process::id())));
    let e = format!("{:#}", store.write_index(&p).unwrap_err());
    assert!(
        e.contains("index.tmp") && e.contains("No space left on device"),
        "{e}"
    );
    let left: Vec<_> = std::fs::read_dir(root)
        .unwrap()
        .flatten()
        .filter(|f| f.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn a_job_heading_a_longer_chain_starts_before_a_leaf_beside_it() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("exec.log");
    // Group b's alpha comes first in plan order but nothing waits on it; group a's alpha has a
    // beta after it.
    let (_, registry, p) = planned(&format!(
        "preset = \"ci\"\n[selftest]\nlog = {log:?}\n[ablations.b]\nstages = [\"alpha\"]\n\
         env.max_steps = 60\n[ablations.a]\n"
    ));
    let ids: Vec<&str> = p.jobs.iter().map(|j| j.id.as_str()).collect();
    assert_eq!(ids.len(), 3);
    let store = Store::open(&dir.path().join("store")).unwrap();
    let one = LocalOptions {
        cores: 1,
        ..opts(1, 0)
    };
    run_all(&p, &store, &registry, &one);
    let started: Vec<String> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .filter_map(|l| l.strip_prefix("start ").map(str::to_string))
        .collect();
    assert_eq!(started, [ids[1], ids[0], ids[2]], "plan order: {ids:?}");
}

/// A spec saved by an older build, whose config lacked a section this build has, is written
/// afresh when its job is queued again, instead of failing the job when its worker reads it.
#[test]
fn a_spec_an_older_build_saved_is_rewritten_when_its_job_is_queued() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("exec.log");
    let (_, registry, p) = planned(&format!("preset = \"ci\"\n[selftest]\nlog = {log:?}\n"));
    let store = Store::open(&dir.path().join("store")).unwrap();
    let job = p.spec(0, &registry).unwrap();
    store.save_spec(&job).unwrap();
    let path = dir.path().join(format!("store/tmp/spec/{}.json", job.id));
    let mut old: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    old["config"].as_object_mut().unwrap().remove("compile");
    std::fs::write(&path, old.to_string()).unwrap();
    assert!(
        store.load_job(&job.id).is_err(),
        "the old spec does not parse"
    );
    store.save_spec(&job).unwrap();
    assert_eq!(store.load_job(&job.id).unwrap().unwrap().id, job.id);
}
