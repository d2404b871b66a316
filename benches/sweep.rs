//! Sweep framework overheads and parallel speed-up (`cargo bench --bench sweep`; prints numbers).
//!
//! 1. Planning: parse, expand and hash a sweep of 10,000 trivial jobs.
//! 2. Scheduling: run those 10,000 jobs (which do nothing) through the local scheduler and the
//!    store: locks, work folder, job files, atomic rename, per-job rayon pool.
//! 3. Speed-up of `--jobs 2` over `--jobs 1` on small real stage jobs: eight datasets, and a
//!    small pipeline (data → base → probe, control, four metacontrollers).

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;
use tempo::Config;
use tempo::job::JobContext;
use tempo::stages::{Metrics, Registry, Stage};
use tempo::sweep::local::{LocalOptions, Report, run_local};
use tempo::sweep::plan::plan;
use tempo::sweep::{Store, SweepSpec};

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
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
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
        let dir = tempfile::tempdir()?;
        let store = Store::open(&dir.path().join("store"))?;
        let t = Instant::now();
        let s = run_local(
            &p,
            &store,
            &standard,
            &quiet(jobs, cores),
            &Arc::new(AtomicBool::new(false)),
        )?;
        let secs = t.elapsed().as_secs_f64();
        assert_eq!(s.ran.len(), k, "{:?}", s.failed);
        best[jobs - 1] = best[jobs - 1].min(secs);
    }
    for jobs in [1, 2] {
        println!(
            "{k} {what}, --jobs {jobs} × {} threads on {cores} cores: {:.2} s",
            (cores / jobs).max(1),
            best[jobs - 1]
        );
    }
    println!(
        "  speed-up of --jobs 2 over --jobs 1 (best of 3 each): {:.2}×",
        best[0] / best[1]
    );
    Ok(())
}
