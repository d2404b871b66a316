//! Sweep framework overheads and parallel speed-up (`cargo bench --bench sweep`; prints numbers).
//!
//! 1. Planning: parse, expand and hash a sweep of 10,000 trivial jobs.
//! 2. Scheduling: run those 10,000 jobs (which do nothing) through the local scheduler and the
//!    store: locks, work folder, job files, atomic rename, per-job rayon pool.
//! 3. Speed-up of `--jobs 2` over `--jobs 1` on small real stage jobs: eight datasets, and a
//!    small pipeline (data → base → probe, control, four metacontrollers).
//! 4. The thread budget on the README's main job (sweeps/quick.toml): its wall time with the
//!    budget against `--jobs 1` (one job at a time on every core) and against the fixed split
//!    (`cores / jobs` threads per job, what tempo did before the budget), and the budget with one
//!    tape per training step (no data-parallel shards), interleaved.
//! 5. Planning at scale: 10⁴, 10⁵ and 10⁶ runs of the whole pipeline at the ci preset (every run
//!    its own metacontroller and RL job: 2 × 10⁶ + 4 jobs at the top), each planned and saved
//!    into a store, with the peak memory of each (goal: 10⁶ runs in ≤ 10 s and ≤ 1 GB).
//!
//! `cargo bench --bench sweep -- [planning] [speedup] [budget] [scale] [--reps N]` runs the named
//! parts (default: all, `--reps 1`; the budget part takes ≈ 15 minutes per rep on 2 cores, the
//! scale part ≈ 20 s).

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;
use tempo::Config;
use tempo::job::JobContext;
use tempo::stages::{Metrics, Registry, Stage};
use tempo::sweep::local::{LocalOptions, Report, run_local};
use tempo::sweep::plan::plan;
use tempo::sweep::{Plan, Store, SweepSpec};

/// A stage that does nothing: what is left is the framework's own cost.
struct Noop;

impl Stage for Noop {
    fn name(&self) -> &'static str {
        "noop"
    }
    fn about(&self) -> &'static str {
        "does nothing"
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    fn section(&self, config: &Config) -> toml::Value {
        config.get("data").expect("every config has data")
    }
    fn reads(&self, _: &Config) -> Vec<&'static str> {
        vec!["data"]
    }
    fn run(&self, _: &Config, _: &JobContext) -> anyhow::Result<Metrics> {
        Ok(Metrics::new())
    }
}

fn sweep(text: String) -> SweepSpec {
    SweepSpec::parse(Path::new("bench.toml"), text).expect("a valid sweep")
}

fn seeds(n: usize) -> String {
    (0..n).map(|s| s.to_string()).collect::<Vec<_>>().join(", ")
}

fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let reps = argv
        .iter()
        .position(|a| a == "--reps")
        .and_then(|i| argv.get(i + 1))
        .map_or(1, |v| v.parse().expect("--reps N"));
    let parts = ["planning", "speedup", "budget", "scale"];
    let named: Vec<&str> = parts
        .into_iter()
        .filter(|p| argv.iter().any(|a| a == p))
        .collect();
    let wanted = |part: &str| named.is_empty() || named.contains(&part);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("load average at start: {}", load_average());
    // First, while this process's memory is still small: the part measures its peak.
    if wanted("scale") {
        scale()?;
    }
    if wanted("planning") {
        planning(cores)?;
    }
    if wanted("speedup") {
        speedups(cores)?;
    }
    if wanted("budget") {
        budget(cores, reps)?;
    }
    println!("load average at end: {}", load_average());
    Ok(())
}

/// Planning and scheduling 10,000 trivial jobs.
fn planning(cores: usize) -> anyhow::Result<()> {
    let n = 10_000;
    let registry = Registry::new(vec![Box::new(Noop)]);
    let text = format!(
        "preset = \"ci\"\nstages = [\"noop\"]\nseeds = [{}]\n",
        seeds(n)
    );

    let t = Instant::now();
    let spec = sweep(text);
    let parse = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let p = plan(&spec, &registry, &[])?;
    let planning = t.elapsed().as_secs_f64();
    assert_eq!(p.jobs.len(), n);
    println!(
        "planning {n} trivial jobs: parse {:.1} ms, expand+hash {:.1} ms = {:.1} µs/job",
        parse * 1e3,
        planning * 1e3,
        (parse + planning) / n as f64 * 1e6
    );

    for jobs in [1, 2] {
        let dir = tempfile::tempdir()?;
        let store = Store::open(&dir.path().join("store"))?;
        let opts = quiet(jobs, cores);
        let t = Instant::now();
        let s = run_local(
            &p,
            &store,
            &registry,
            &opts,
            &Arc::new(AtomicBool::new(false)),
        )?;
        let run = t.elapsed().as_secs_f64();
        assert_eq!(s.ran.len(), n);
        let t = Instant::now();
        store.write_index(&p)?;
        let index = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let again = run_local(
            &p,
            &store,
            &registry,
            &opts,
            &Arc::new(AtomicBool::new(false)),
        )?;
        let resume = t.elapsed().as_secs_f64();
        assert_eq!(again.already_done, n);
        println!(
            "scheduling {n} trivial jobs, --jobs {jobs}: {:.2} s = {:.0} µs/job; index {:.0} ms; \
             resume with all done {:.1} µs/job",
            run,
            run / n as f64 * 1e6,
            index * 1e3,
            resume / n as f64 * 1e6
        );
    }
    Ok(())
}

/// Planning and saving sweeps of 10⁴ to 10⁶ runs; the largest against the goal.
fn scale() -> anyhow::Result<()> {
    let (goal_s, goal_mb) = (10.0, 1024.0);
    let registry = Registry::standard();
    for n in [10_000usize, 100_000, 1_000_000] {
        let values = |k: usize, step: f64| {
            (1..=k)
                .map(|i| format!("{}", i as f64 * step))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let text = format!(
            "preset = \"ci\"\nseeds = [{}]\nseed_keys = [\"meta.seed\", \"rl.seed\"]\n\
             [grid]\nmeta.kl_weight = [{}]\nmeta.lr = [{}]\n",
            seeds(100),
            values(n / 10_000, 0.001),
            values(100, 0.0001)
        );
        let spec = sweep(text.clone());
        reset_peak_memory();
        let t = Instant::now();
        let p = plan(&spec, &registry, &[])?;
        let planning = t.elapsed().as_secs_f64();
        assert_eq!((p.runs.len(), p.jobs.len()), (n, 2 * n + 4));
        let dir = tempfile::tempdir()?;
        let store = Store::open(&dir.path().join("store"))?;
        let t = Instant::now();
        store.save_plan(&p, &text)?;
        let saving = t.elapsed().as_secs_f64();
        let peak_mb = peak_memory_kb() as f64 / 1024.0;
        let bytes = std::fs::metadata(store.plan_path())?.len();
        println!(
            "scale {n} runs, {} jobs: plan {planning:.2} s ({:.1} µs/run), save {saving:.2} s \
             (plan.json {:.1} MB, no spec files), peak memory {peak_mb:.0} MB",
            p.jobs.len(),
            planning / n as f64 * 1e6,
            bytes as f64 / 1e6,
        );
        if n == 1_000_000 {
            println!(
                "scale goal (10⁶ runs in ≤ {goal_s} s and ≤ {goal_mb} MB): plan + save {:.2}× the \
                 time, {:.2}× the memory",
                (planning + saving) / goal_s,
                peak_mb / goal_mb
            );
        }
    }
    Ok(())
}

/// Restarts the count of this process's peak resident memory (Linux's clear_refs).
fn reset_peak_memory() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// This process's peak resident memory since the last reset, in kB (VmHWM).
fn peak_memory_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// `--jobs 2` against `--jobs 1` on small real jobs.
fn speedups(cores: usize) -> anyhow::Result<()> {
    speedup(
        "data jobs (ci preset, 8 seeds)",
        format!(
            "preset = \"ci\"\nstages = [\"data\"]\nseeds = [{}]\n",
            seeds(8)
        ),
        cores,
    )?;
    speedup(
        "pipeline jobs (data, base, probe, control, 4 × meta; ci preset, 20 steps each)",
        "preset = \"ci\"\nstages = [\"probe\", \"control\", \"meta\"]\n[set]\n\
         data.episodes_per_task = 50\ndata.star_episodes_per_task = 20\n\
         base.steps = 20\nbase.eval_every = 10\nbase.eval_episodes = 16\n\
         probe.steps = 20\ncontrol.steps = 20\ncontrol.eval_episodes = 16\nmeta.steps = 20\n\
         [grid]\nmeta.kl_weight = [0, 0.1, 0.3, 1]\n"
            .to_string(),
        cores,
    )
}

/// Scheduler options for a timed run: `jobs` at once on `cores`, no retries, no display.
fn quiet(jobs: usize, cores: usize) -> LocalOptions {
    LocalOptions {
        jobs,
        cores,
        threads_per_job: None,
        isolate: None,
        retries: 0,
        report: Report::Quiet,
    }
}

/// Wall time of a sweep of real stage jobs with `--jobs 1` and `--jobs 2`, alternated, best of
/// three each, so other load on the machine biases neither side.
fn speedup(what: &str, text: String, cores: usize) -> anyhow::Result<()> {
    let standard = Registry::standard();
    let p = plan(&sweep(text), &standard, &[])?;
    let k = p.jobs.len();
    let mut best = [f64::INFINITY; 2];
    for jobs in [1, 2, 1, 2, 1, 2] {
        let secs = timed(&p, &standard, &quiet(jobs, cores))?;
        best[jobs - 1] = best[jobs - 1].min(secs);
    }
    for jobs in [1, 2] {
        println!(
            "{k} {what}, --jobs {jobs} on {cores} cores: {:.2} s",
            best[jobs - 1]
        );
    }
    println!(
        "  speed-up of --jobs 2 over --jobs 1 (best of 3 each): {:.2}×",
        best[0] / best[1]
    );
    Ok(())
}

/// Wall time of running every job of `p` into a fresh store.
fn timed(p: &Plan, registry: &Registry, opts: &LocalOptions) -> anyhow::Result<f64> {
    let dir = tempfile::tempdir()?;
    let store = Store::open(&dir.path().join("store"))?;
    let t = Instant::now();
    let s = run_local(p, &store, registry, opts, &Arc::new(AtomicBool::new(false)))?;
    let secs = t.elapsed().as_secs_f64();
    assert_eq!(s.ran.len(), p.jobs.len(), "{:?}", s.failed);
    Ok(secs)
}

/// The quick sweep four ways, interleaved `reps` times: the thread budget (`tempo run`'s
/// default), one job at a time on every core, the fixed split of `cores / jobs` threads, and the
/// budget with one tape per training step (`base.shards = meta.shards = 1`, the step before the
/// sharded one; other numbers, so only its time compares).
fn budget(cores: usize, reps: usize) -> anyhow::Result<()> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("sweeps/quick.toml");
    let spec = SweepSpec::load(&path)?;
    let registry = Registry::standard();
    let p = plan(&spec, &registry, &[])?;
    let one_tape = SweepSpec::parse(
        &path,
        format!("{}\n[set]\nbase.shards = 1\nmeta.shards = 1\n", spec.source),
    )?;
    let one_tape = plan(&one_tape, &registry, &[])?;
    let ways: [(&str, &Plan, LocalOptions); 4] = [
        ("thread budget (default)", &p, quiet(cores, cores)),
        ("--jobs 1", &p, quiet(1, cores)),
        (
            "fixed split (cores / jobs = 1 thread per job)",
            &p,
            LocalOptions {
                threads_per_job: Some(1),
                ..quiet(cores, cores)
            },
        ),
        (
            "thread budget, one tape per step",
            &one_tape,
            quiet(cores, cores),
        ),
    ];
    let mut seconds = vec![Vec::new(); ways.len()];
    for rep in 0..reps {
        for (w, (name, p, opts)) in ways.iter().enumerate() {
            let secs = timed(p, &registry, opts)?;
            println!("  rep {}: {name}: {secs:.1} s", rep + 1);
            seconds[w].push(secs);
        }
    }
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        (v[(n - 1) / 2] + v[n / 2]) / 2.0
    };
    println!(
        "quick sweep ({} jobs) on {cores} cores, median of {reps}:",
        p.jobs.len()
    );
    let budgeted = median(&seconds[0]);
    for (w, (name, _, _)) in ways.iter().enumerate() {
        let m = median(&seconds[w]);
        println!(
            "  {name}: {m:.1} s; the budget takes {:.2}× this time",
            budgeted / m
        );
    }
    Ok(())
}

/// The 1-minute load average, as `uptime` prints it.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "unknown".into())
}
