//! Sweep files: expansion counts, filters, and errors that name the file, line and key.

use std::path::Path;
use tempo::stages::Registry;
use tempo::sweep::plan::{Only, expand, plan};
use tempo::sweep::{SpecError, SweepSpec, registry_for};

fn parse(text: &str) -> Result<SweepSpec, SpecError> {
    SweepSpec::parse(Path::new("sweeps/test.toml"), text.to_string())
}

const FULL: &str = r#"
name = "counts"
preset = "ci"
stages = ["data"]
seeds = [0, 1]

[set]
data.star_episodes_per_task = 10

[grid]
env.grid = [6, 7]
env.max_steps = [50, 60, 70]

[zip]
data.epsilon = [0.0, 0.1]
data.trace_episodes = [1, 2]

[ablations.a]
data.episodes_per_task = 10
[ablations.b]
data.episodes_per_task = 20
[ablations.c]
data.episodes_per_task = 30

[[exclude]]
"env.grid" = 6
ablation = "a"
"#;

#[test]
fn expansion_is_grid_times_zip_times_ablations_times_seeds_minus_excludes() {
    let spec = parse(FULL).unwrap();
    // Without the exclude: 2 × 3 (grid) × 2 (zip) × 3 (ablations) × 2 (seeds).
    assert_eq!(expand(&spec).unwrap().len(), 72);
    let registry = Registry::standard();
    let p = plan(&spec, &registry, &[]).unwrap();
    // The exclude drops env.grid = 6 with ablation a: 3 × 2 × 1 × 2 runs.
    assert_eq!(p.runs.len(), 72 - 12);
    let only: Vec<Only> = vec!["seed=1".parse().unwrap()];
    assert_eq!(plan(&spec, &registry, &only).unwrap().runs.len(), 30);
    let only: Vec<Only> = vec![
        "env.max_steps=60".parse().unwrap(),
        "data.epsilon=0.1".parse().unwrap(),
    ];
    assert_eq!(plan(&spec, &registry, &only).unwrap().runs.len(), 10);

    // Values land in the configs; the fixed override applies to every run.
    let first = &p.config(&p.runs[0]);
    assert_eq!(first.env.grid, 6);
    assert_eq!(first.env.max_steps, 50);
    assert_eq!(first.data.epsilon, 0.0);
    assert_eq!(first.data.trace_episodes, 1);
    assert_eq!(
        first.data.episodes_per_task, 20,
        "ablation a is excluded for grid 6"
    );
    assert!(
        p.runs
            .iter()
            .all(|r| p.config(r).data.star_episodes_per_task == 10)
    );
    // Zip axes move together: epsilon 0.1 always comes with 2 trace episodes.
    assert!(
        p.runs
            .iter()
            .map(|r| p.config(r))
            .all(|c| (c.data.epsilon == 0.1) == (c.data.trace_episodes == 2))
    );
    // Seeds go to every `seed` key, and label the run.
    let seeds: Vec<u64> = p.runs.iter().map(|r| p.config(r).data.seed).collect();
    assert_eq!(seeds.iter().filter(|&&s| s == 1).count(), 30);
    assert_eq!(p.labels(&p.runs[0]).last().unwrap().0, "seed");
    // Every run is distinct, so every data job is distinct.
    assert_eq!(p.jobs.len(), 60);
}

#[test]
fn empty_sweep_is_one_run_of_the_preset() {
    let spec = parse("preset = \"ci\"\nstages = [\"data\"]\n").unwrap();
    assert_eq!(spec.name, "test", "the name defaults to the file stem");
    let p = plan(&spec, &Registry::standard(), &[]).unwrap();
    assert_eq!(p.runs.len(), 1);
    assert_eq!(
        p.config(&p.runs[0]),
        tempo::Config::preset(tempo::config::Preset::Ci)
    );
}

fn err(text: &str) -> SpecError {
    parse(text).expect_err("should not parse")
}

#[test]
fn unknown_key_names_line_and_key() {
    // A section the config does not have is an unknown key like any other…
    let e = err("name = \"x\"\n\n[grid]\nnosuch.kl_weight = [0, 0.05, 0.1]\n");
    assert_eq!(e.line, Some(4));
    assert_eq!(e.key.as_deref(), Some("nosuch.kl_weight"));
    let text = e.to_string();
    assert!(
        text.starts_with("sweeps/test.toml:4: key `nosuch.kl_weight`"),
        "{text}"
    );
    assert!(text.contains("unknown config key"), "{text}");
    // …and a section that has landed in the config works with no change to the sweep code.
    let spec = parse("[grid]\nmeta.kl_weight = [0, 0.05, 0.1]\n").unwrap();
    assert_eq!(spec.grid[0].values.len(), 3);
    let e = err("[grid]\nmeta.kl_wieght = [0, 0.05]\n");
    assert_eq!(
        (e.line, e.key.as_deref()),
        (Some(2), Some("meta.kl_wieght"))
    );

    let e = err("[set]\nenv.gird = 6\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(2), Some("env.gird")));
    assert!(
        e.to_string().contains("env.grid"),
        "suggests the section's keys: {e}"
    );
}

#[test]
fn type_errors_name_line_and_key() {
    let e = err("[grid]\nenv.grid = [6, \"seven\"]\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(2), Some("env.grid")));
    assert!(e.to_string().contains("expects an integer"), "{e}");

    let e = err("[ablations.x]\n\ndata.epsilon = true\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(3), Some("data.epsilon")));

    let e = err("[grid]\nenv.grid = 6\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(2), Some("env.grid")));
    assert!(e.to_string().contains("list"), "{e}");

    let e = err("seeds = [0, -1]\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(1), Some("seeds")));
}

#[test]
fn malformed_files_and_structure_errors_name_the_line() {
    let e = err("name = \"x\"\n[grid]\nenv.grid = [6, 7\n");
    assert!(e.line.is_some_and(|l| l >= 3), "{e}");
    assert!(e.to_string().starts_with("sweeps/test.toml:"), "{e}");

    let e = err("name = \"x\"\ngird = [1]\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(2), Some("gird")));

    let e = err("[zip]\nenv.grid = [6, 7]\nenv.walls = [1, 2, 3]\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(3), Some("env.walls")));

    let e = err("[set]\nenv.grid = 6\n[grid]\nenv.grid = [6, 7]\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(4), Some("env.grid")));
    assert!(e.to_string().contains("[set] and [grid]"), "{e}");

    let e = err("preset = \"laptop\"\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(1), Some("preset")));

    let e = err("name = \"x\"\nenv = \"mujoco\"\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(2), Some("env")));
    assert!(e.to_string().contains("grid or ant"), "{e}");
}

#[test]
fn env_ant_starts_every_run_from_the_ants_preset_values() {
    let spec =
        parse("env = \"ant\"\nstages = [\"data\"]\n[grid]\nenv.cell = [1.5, 2.0]\n").unwrap();
    let runs = expand(&spec).unwrap();
    assert_eq!(runs.len(), 2);
    for (_, c) in &runs {
        assert_eq!(c.env.kind, tempo::env::EnvKind::Ant);
        assert_eq!(
            (c.env.grid, c.env.colours, c.env.walls, c.env.max_steps),
            (4, 4, 1, 500)
        );
    }
    assert_eq!(runs[1].1.env.cell, 2.0);
}

#[test]
fn range_errors_of_a_combination_name_the_run_and_the_line() {
    // Each value is fine alone; 2×2 cells cannot hold 8 colours and 4 walls.
    let spec = parse("preset = \"ci\"\n[grid]\nenv.grid = [7, 2]\n").unwrap();
    let e = plan(&spec, &Registry::standard(), &[]).unwrap_err();
    assert_eq!(e.key.as_deref(), Some("env.walls"));
    assert!(e.to_string().contains("env.grid=2"), "names the run: {e}");

    let spec = parse("preset = \"ci\"\n[grid]\nenv.grid = [7]\n[set]\nenv.walls = 60\n").unwrap();
    let e = plan(&spec, &Registry::standard(), &[]).unwrap_err();
    assert_eq!((e.line, e.key.as_deref()), (Some(5), Some("env.walls")));
}

#[test]
fn unknown_stage_names_the_line() {
    let spec = parse("preset = \"ci\"\nstages = [\n  \"data\",\n  \"bsae\",\n]\n").unwrap();
    let e = plan(&spec, &Registry::standard(), &[]).unwrap_err();
    assert_eq!((e.line, e.key.as_deref()), (Some(4), Some("stages")));
    assert!(e.to_string().contains("bsae"), "{e}");
}

#[test]
fn slurm_resources_are_checked() {
    let e = err("[slurm]\ncpus = \"two\"\n");
    assert_eq!((e.line, e.key.as_deref()), (Some(2), Some("slurm")));
    let e = err("[slurm]\nmemory = \"2G\"\n");
    assert!(e.to_string().contains("memory"), "{e}");
    let spec = parse("preset = \"ci\"\n[slurm.stages.bsae]\ncpus = 2\n").unwrap();
    let e = plan(&spec, &Registry::standard(), &[]).unwrap_err();
    assert_eq!(e.key.as_deref(), Some("slurm.stages.bsae"));
    let spec = parse("[slurm]\ncpus = 4\nmem = \"8G\"\n[slurm.stages.data]\ncpus = 1\n").unwrap();
    let data = spec.slurm.for_stage("data");
    assert_eq!((data.cpus, data.mem.as_deref()), (Some(1), Some("8G")));
    assert_eq!(spec.slurm.for_stage("base").cpus, Some(4));
}

#[test]
fn shipped_sweeps_parse_and_plan() {
    let mut files = 0;
    for entry in std::fs::read_dir("sweeps").unwrap() {
        let file = entry.unwrap().path();
        if file.extension().is_some_and(|e| e == "toml") {
            let spec = SweepSpec::load(&file).unwrap();
            let p = plan(&spec, &registry_for(&spec), &[]).unwrap();
            assert!(!p.jobs.is_empty(), "{}", file.display());
            files += 1;
        }
    }
    assert!(
        files >= 5,
        "every shipped sweep file is checked ({files} found)"
    );
}

#[test]
fn an_ablation_may_pin_a_grid_axis_and_choose_its_own_stages() {
    let spec = parse(
        r#"
name = "groups"
preset = "ci"
stages = ["meta"]
seeds = [0, 1]
seed_keys = ["meta.seed", "rl.seed"]
[grid]
meta.kl_weight = [0, 0.17, 1]
[ablations.frozen]
[ablations.rl]
stages = ["rl"]
meta.kl_weight = 0.17
"#,
    )
    .unwrap();
    let runs = expand(&spec).unwrap();
    // 3 α × 2 seeds for `frozen`; `rl` pins α, so 2 seeds only, labelled with the pinned α.
    assert_eq!(runs.len(), 8);
    let rl: Vec<_> = runs
        .iter()
        .filter(|(l, _)| {
            l.iter()
                .any(|(k, v)| k == "ablation" && v.as_str() == Some("rl"))
        })
        .collect();
    assert_eq!(rl.len(), 2);
    for (labels, config) in &rl {
        assert_eq!(config.meta.kl_weight, 0.17);
        let alpha = labels.iter().find(|(k, _)| k == "meta.kl_weight").unwrap();
        assert_eq!(alpha.1.as_float(), Some(0.17));
    }
    let p = plan(&spec, &registry_for(&spec), &[]).unwrap();
    let stages_of = |group: &str| -> Vec<Vec<String>> {
        p.runs
            .iter()
            .filter(|r| {
                p.labels(r)
                    .iter()
                    .any(|(k, v)| k == "ablation" && v.as_str() == Some(group))
            })
            .map(|r| p.run_jobs(r).map(|j| j.stage().to_string()).collect())
            .collect()
    };
    assert!(
        stages_of("frozen")
            .iter()
            .all(|s| !s.contains(&"rl".to_string()))
    );
    assert!(
        stages_of("rl")
            .iter()
            .all(|s| s.contains(&"rl".to_string()))
    );
    // The rl group's metacontrollers are the frozen group's at α = 0.17: shared, not retrained.
    assert_eq!(p.jobs.iter().filter(|j| j.stage() == "meta").count(), 6);
    assert_eq!(p.jobs.iter().filter(|j| j.stage() == "rl").count(), 2);
}

#[test]
fn a_group_overrides_a_set_value_for_its_own_runs() {
    let spec = parse(
        "name = \"x\"\npreset = \"ci\"\nstages = [\"meta\"]\n[set]\nmeta.kl_weight = 0.17\n\
         [ablations.frozen]\n[ablations.high]\nmeta.kl_weight = 0.3\n[ablations.same]\n\
         meta.kl_weight = 0.17\n",
    )
    .unwrap();
    let runs = expand(&spec).unwrap();
    let alpha: Vec<(String, f64)> = runs
        .iter()
        .map(|(labels, c)| {
            let group = labels.iter().find(|(k, _)| k == "ablation").unwrap();
            (group.1.as_str().unwrap().to_string(), c.meta.kl_weight)
        })
        .collect();
    let want = [("frozen", 0.17), ("high", 0.3), ("same", 0.17)];
    assert_eq!(alpha, want.map(|(g, a)| (g.to_string(), a)));
    // A group that restates the [set] value shares the other group's jobs.
    let p = plan(&spec, &Registry::standard(), &[]).unwrap();
    assert_eq!(p.jobs.iter().filter(|j| j.stage() == "meta").count(), 2);
    assert_eq!(p.jobs.iter().filter(|j| j.stage() == "base").count(), 1);
}

#[test]
fn an_ablation_stage_list_is_checked() {
    let e = parse(
        "name = \"x\"\npreset = \"ci\"\nstages = [\"data\"]\n[ablations.a]\nstages = [\"nosuch\"]\n",
    )
    .and_then(|spec| plan(&spec, &Registry::standard(), &[]).map(|_| ()))
    .unwrap_err();
    assert!(e.to_string().contains("unknown stage `nosuch`"), "{e}");
    assert!(e.to_string().starts_with("sweeps/test.toml:5:"), "{e}");
    // A pinned zip key is still a clash: zip axes vary together.
    let e = parse(
        "name = \"x\"\npreset = \"ci\"\n[zip]\nenv.grid = [6, 7]\nenv.walls = [3, 4]\n\
         [ablations.a]\nenv.grid = 6\n",
    )
    .unwrap_err();
    assert!(e.to_string().contains("is set in both"), "{e}");
}

/// The planner hashes a stage's section only for value combinations it has not seen
/// (`Stage::reads`); every run's jobs must still be exactly the hash of that run's own
/// configuration and upstream, as if each were planned alone.
#[test]
fn every_run_s_jobs_are_the_hash_of_its_own_configuration() {
    for file in ["sweeps/ci.toml", "sweeps/paper-grid.toml", "sweeps/rl.toml"] {
        let spec = SweepSpec::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join(file)).unwrap();
        let registry = registry_for(&spec);
        let p = plan(&spec, &registry, &[]).unwrap();
        for run in &p.runs {
            let config = p.config(run);
            for job in p.run_jobs(run) {
                let stage = registry.get(job.stage()).unwrap();
                let upstream: std::collections::BTreeMap<String, String> = p
                    .upstream(job)
                    .map(|u| (u.stage().to_string(), u.id.clone()))
                    .collect();
                let mut wanted: Vec<&str> = stage.upstream(&config);
                wanted.sort();
                assert_eq!(upstream.keys().collect::<Vec<_>>(), wanted, "{file}");
                let hash = tempo::sweep::plan::job_hash(
                    job.stage(),
                    stage.version(),
                    &stage.section(&config),
                    &upstream,
                );
                assert_eq!(job.id, format!("{}-{}", job.stage(), &hash[..16]), "{file}");
            }
        }
    }
}
