//! Planning the real pipeline (data → base → {probe, control} → meta): which jobs runs share,
//! and which config changes reach which job hashes.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use tempo::stages::Registry;
use tempo::sweep::local::{LocalOptions, Report, Summary, run_local};
use tempo::sweep::plan::plan;
use tempo::sweep::{Plan, Store, SweepSpec};

fn planned(text: &str) -> Plan {
    let spec = SweepSpec::parse(Path::new("p.toml"), text.to_string()).unwrap();
    plan(&spec, &Registry::standard(), &[]).unwrap()
}

fn count(p: &Plan, stage: &str) -> usize {
    p.jobs.iter().filter(|j| j.stage() == stage).count()
}

#[test]
fn a_kl_sweep_trains_one_base_and_one_metacontroller_per_value() {
    let p = planned(
        "preset = \"ci\"\nstages = [\"meta\", \"probe\"]\n\
         [grid]\nmeta.kl_weight = [0, 0.05, 0.1, 0.17, 0.3, 0.5, 1]\nmeta.base = [\"frozen\", \"cotrain\"]\n",
    );
    assert_eq!(p.runs.len(), 14);
    assert_eq!(count(&p, "data"), 1);
    assert_eq!(
        count(&p, "base"),
        1,
        "every frozen metacontroller shares one base"
    );
    assert_eq!(count(&p, "probe"), 1, "the probe does not read meta.*");
    assert_eq!(count(&p, "meta"), 14);
    let base = &p.jobs.iter().find(|j| j.stage() == "base").unwrap().id;
    for run in &p.runs {
        let meta = p.job_of(run, "meta").unwrap();
        let frozen = p.config(run).meta.base == tempo::stages::meta::BaseMode::Frozen;
        assert_eq!(
            p.upstream(meta).any(|u| &u.id == base),
            frozen,
            "{:?}",
            p.labels(run)
        );
        assert_eq!(meta.level, if frozen { 2 } else { 1 });
    }
}

#[test]
fn downstream_changes_leave_upstream_hashes_alone() {
    let ids = |set: &str| {
        let p = planned(&format!(
            "preset = \"ci\"\nstages = [\"meta\", \"control\"]\n[set]\n{set}\n"
        ));
        p.run_jobs(&p.runs[0])
            .map(|j| (j.stage().to_string(), j.id.clone()))
            .collect::<std::collections::BTreeMap<_, _>>()
    };
    let a = ids("meta.kl_weight = 0.1");
    let b = ids("meta.kl_weight = 0.3");
    for stage in ["data", "base", "control"] {
        assert_eq!(a[stage], b[stage], "{stage} does not read meta.kl_weight");
    }
    assert_ne!(a["meta"], b["meta"]);
    // A base change reaches base, and through it everything downstream, but not data.
    let c = ids(&format!("meta.kl_weight = 0.1\nbase.seed = {}", 99));
    assert_eq!(a["data"], c["data"]);
    for stage in ["base", "control", "meta"] {
        assert_ne!(a[stage], c[stage], "{stage} is downstream of base");
    }
    // A data change reaches every stage.
    let d = ids("meta.kl_weight = 0.1\ndata.epsilon = 0.2");
    for stage in ["data", "base", "control", "meta"] {
        assert_ne!(a[stage], d[stage], "{stage} is downstream of data");
    }
}

/// Every stage at a size that only checks the wiring (seconds, not results).
const TINY: &str = "preset = \"ci\"\nstages = [\"probe\", \"control\", \"meta\"]\n[set]\n\
     data.episodes_per_task = 8\ndata.star_episodes_per_task = 4\ndata.trace_episodes = 0\n\
     base.steps = 10\nbase.eval_every = 5\nbase.eval_episodes = 8\nbase.batch = 8\n\
     probe.steps = 5\ncontrol.steps = 5\ncontrol.eval_episodes = 8\ncontrol.batch = 8\n\
     meta.steps = 5\nmeta.batch = 8\nmeta.trace_trajectories = 1\n\
     [grid]\nmeta.base = [\"frozen\", \"cotrain\"]\n";

/// Runs `p` into `store` in this process, quietly.
fn run(
    p: &Plan,
    store: &Store,
    jobs: usize,
    cores: usize,
    threads_per_job: Option<usize>,
) -> Summary {
    let opts = LocalOptions {
        jobs,
        cores,
        threads_per_job,
        isolate: None,
        retries: 0,
        report: Report::Quiet,
    };
    let stop = Arc::new(AtomicBool::new(false));
    run_local(p, store, &Registry::standard(), &opts, &stop).unwrap()
}

/// Runs the tiny pipeline into `dir` with `jobs` at once on `cores` cores.
fn run_tiny(dir: &Path, jobs: usize, cores: usize, threads_per_job: Option<usize>) -> Store {
    let p = planned(TINY);
    assert_eq!(p.jobs.len(), 6);
    let store = Store::open(dir).unwrap();
    let s = run(&p, &store, jobs, cores, threads_per_job);
    assert!(s.failed.is_empty(), "{:?}", s.failed);
    assert_eq!(s.ran.len(), 6);
    store.write_index(&p).unwrap();
    store
}

#[test]
fn a_tiny_real_pipeline_runs_end_to_end_and_indexes_every_stage() {
    let dir = tempfile::tempdir().unwrap();
    let store = run_tiny(dir.path(), 2, 2, None);
    let index = std::fs::read_to_string(store.root().join("index.csv")).unwrap();
    let header = index.lines().next().unwrap();
    for column in [
        "meta.base",
        "data:d.success_rate",
        "base:train.steps",
        "probe:job",
        "control:job",
        "meta:metrics.f1",
    ] {
        assert!(
            header.split(',').any(|c| c == column),
            "no {column} in {header}"
        );
    }
    assert_eq!(index.lines().filter(|l| l.contains(",done,")).count(), 2);
}

/// Every artifact of every job (datasets, weights, traces), relative path → bytes, and each job's
/// recorded thread count.
fn artifacts(store: &Store) -> (BTreeMap<String, Vec<u8>>, BTreeMap<String, u64>) {
    let (mut files, mut threads) = (BTreeMap::new(), BTreeMap::new());
    let jobs = store.root().join("jobs");
    for job in std::fs::read_dir(&jobs).unwrap() {
        let job = job.unwrap().path();
        let desc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(job.join("job.json")).unwrap()).unwrap();
        let id = job.file_name().unwrap().to_string_lossy().into_owned();
        threads.insert(id, desc["threads"].as_u64().unwrap());
        let mut stack = vec![job];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let path = e.unwrap().path();
                let ext = path.extension().and_then(|x| x.to_str()).unwrap_or("");
                if path.is_dir() {
                    stack.push(path);
                } else if ["safetensors", "mcap"].contains(&ext) {
                    let rel = path.strip_prefix(&jobs).unwrap().display().to_string();
                    files.insert(rel, std::fs::read(&path).unwrap());
                }
            }
        }
    }
    (files, threads)
}

#[test]
fn a_fixed_thread_count_per_job_gives_the_same_bits_however_the_jobs_are_scheduled() {
    // One thread per job, two ways: two jobs at a time with the count fixed (what the old fixed
    // split gave on two cores), and one job at a time on one core (the budget's lone job).
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (files_a, threads_a) = artifacts(&run_tiny(a.path(), 2, 2, Some(1)));
    let (files_b, threads_b) = artifacts(&run_tiny(b.path(), 1, 1, None));
    assert!(
        threads_a
            .values()
            .chain(threads_b.values())
            .all(|&t| t == 1)
    );
    assert_eq!(threads_a, threads_b);
    assert!(files_a.keys().any(|f| f.ends_with("base.safetensors")));
    assert_eq!(
        files_a.keys().collect::<Vec<_>>(),
        files_b.keys().collect::<Vec<_>>()
    );
    for (path, bytes) in &files_a {
        assert!(&files_b[path] == bytes, "{path} differs");
    }
}

/// What a clone of a committed store holds: every job folder without the git-ignored files
/// (weights, datasets, traces, checkpoints; .gitignore).
fn strip_to_records(dir: &Path) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().to_string();
        if path.is_dir() && name == "checkpoint" {
            std::fs::remove_dir_all(&path).unwrap();
        } else if path.is_dir() {
            strip_to_records(&path);
        } else if name.ends_with(".safetensors") || name.ends_with(".mcap") {
            std::fs::remove_file(&path).unwrap();
        }
    }
}

/// The tiny pipeline with a second metacontroller seed: new meta jobs on the same data and base.
fn with_a_second_meta_seed() -> Plan {
    planned(&format!("{TINY}meta.seed = [0, 1]\n"))
}

fn job_of(p: &Plan, stage: &str) -> String {
    p.jobs
        .iter()
        .find(|j| j.stage() == stage)
        .unwrap()
        .id
        .clone()
}

#[test]
fn a_committed_record_gets_its_outputs_back_bit_for_bit_when_a_job_to_run_reads_them() {
    let dir = tempfile::tempdir().unwrap();
    let store = run_tiny(dir.path(), 2, 2, None);
    let p = planned(TINY);
    let (data, base) = (job_of(&p, "data"), job_of(&p, "base"));
    let (outputs, _) = artifacts(&store);
    let record = std::fs::read(store.job_dir(&base).join("job.json")).unwrap();
    strip_to_records(&store.root().join("jobs"));
    assert!(store.is_done(&base) && !store.is_complete(&base));
    assert_eq!(store.missing_outputs(&base), ["base.safetensors"]);
    assert_eq!(store.missing_outputs(&data), ["D.mcap", "Dstar.mcap"]);
    assert!(
        store.to_run(&p).iter().all(|&r| !r),
        "a plan with nothing left to run restores nothing"
    );

    // Only the new seed's runs (`--only meta.seed=1`): the shared jobs' configuration is then
    // a seed-1 run's, not the one their records (and the dataset's metadata) hold.
    let more = with_a_second_meta_seed();
    let only: tempo::sweep::plan::Only = "meta.seed=1".parse().unwrap();
    let more = more.select(&[only]).unwrap();
    let shared = more.jobs.iter().find(|j| j.id == data).unwrap();
    assert_eq!(more.job_config(shared).meta.seed, 1);
    let s = run(&more, &store, 2, 2, None);
    assert!(s.failed.is_empty(), "{:?}", s.failed);
    let mut restored = s.restored.clone();
    restored.sort();
    assert_eq!(
        restored,
        [base.clone(), data.clone()],
        "only what the new metas read"
    );
    assert_eq!(s.ran.len(), 2, "the two new metacontrollers");
    for (id, name) in [
        (&base, "base.safetensors"),
        (&data, "D.mcap"),
        (&data, "Dstar.mcap"),
    ] {
        let key = format!("{id}/{name}");
        let again = std::fs::read(store.job_dir(id).join(name)).unwrap();
        assert!(again == outputs[&key], "{key} is not the recorded file");
    }
    assert_eq!(
        std::fs::read(store.job_dir(&base).join("job.json")).unwrap(),
        record,
        "the record itself is not rewritten"
    );
    let log = std::fs::read_to_string(store.job_dir(&base).join("restores.jsonl")).unwrap();
    assert!(log.contains("base.safetensors"), "{log}");
    let old_meta = job_of(&p, "meta");
    assert!(
        store.is_done(&old_meta) && !store.is_complete(&old_meta),
        "a record nothing reads stays a record"
    );
}

/// Runs a second metacontroller seed on a clone of the tiny pipeline's store whose base record
/// has `file` edited by `edit`: the base is not restored, and its record stays as edited.
/// Returns the run's summary and the base's error.
fn run_on_an_edited_base_record(
    file: &str,
    edit: impl FnOnce(&str) -> String,
) -> (Summary, String) {
    let dir = tempfile::tempdir().unwrap();
    let store = run_tiny(dir.path(), 2, 2, None);
    let base = job_of(&planned(TINY), "base");
    strip_to_records(&store.root().join("jobs"));
    let path = store.job_dir(&base).join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    let edited = edit(&text);
    assert_ne!(edited, text);
    std::fs::write(&path, &edited).unwrap();

    let s = run(&with_a_second_meta_seed(), &store, 2, 2, None);
    assert_eq!(s.failed.len(), 1, "{:?}", s.failed);
    let (id, error) = s.failed[0].clone();
    assert_eq!(id, base);
    assert_eq!(std::fs::read_to_string(&path).unwrap(), edited);
    assert_eq!(store.missing_outputs(&base), ["base.safetensors"]);
    (s, error)
}

#[test]
fn a_record_whose_rerun_differs_fails_naming_both_fingerprints_and_stays_as_it_was() {
    // A record of a computation this build does not reproduce (here: edited by hand).
    let mut real = String::new();
    let (s, error) = run_on_an_edited_base_record("job.json", |text| {
        let mut desc: serde_json::Value = serde_json::from_str(text).unwrap();
        let sha = &mut desc["outputs"]["base.safetensors"]["sha256"];
        real = sha.as_str().unwrap().to_string();
        *sha = "0".repeat(64).into();
        serde_json::to_string_pretty(&desc).unwrap()
    });
    for part in ["does not reproduce", &real, &"0".repeat(64)] {
        assert!(error.contains(part), "{error}");
    }
    assert_eq!(
        s.skipped.len(),
        1,
        "the new frozen-base metacontroller does not run on another model"
    );
    assert_eq!(
        s.ran.len(),
        1,
        "the co-trained one reads only the (restored) dataset"
    );
}

#[test]
fn a_record_whose_config_describes_another_job_is_not_run_again() {
    // The first `steps` key of a config.toml is `base.steps` (10 in the tiny pipeline).
    let (_, error) = run_on_an_edited_base_record("config.toml", |text| {
        text.replacen("steps = 10\n", "steps = 11\n", 1)
    });
    assert!(error.contains("describes another job"), "{error}");
}
