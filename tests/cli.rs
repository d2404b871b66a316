//! The `tempo` binary end to end: data generation, refusals, and error messages.

use std::process::Command;

fn tempo(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tempo"))
        .args(args)
        .env("TEMPO_NO_PROGRESS", "1")
        .output()
        .unwrap()
}

#[test]
fn data_writes_both_datasets_and_refuses_to_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d");
    let out_s = out.to_str().unwrap();
    let args = [
        "data",
        "--preset",
        "ci",
        "--set",
        "data.episodes_per_task=4",
        "--set",
        "data.star_episodes_per_task=2",
        "--out",
        out_s,
    ];
    let o = tempo(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("64 episodes") && stderr.contains("32 episodes"),
        "{stderr}"
    );
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["d"]["episodes"], 64);
    for f in ["D.mcap", "Dstar.mcap", "config.toml", "summary.json"] {
        assert!(out.join(f).exists(), "{f}");
    }
    let d = std::fs::read(out.join("D.mcap")).unwrap();
    let o = tempo(&args);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("already holds a finished run"));
    assert_eq!(
        std::fs::read(out.join("D.mcap")).unwrap(),
        d,
        "the stored file is untouched"
    );
    let o = tempo(&["inspect", out.join("Dstar.mcap").to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("32 episodes, "));
}

#[test]
fn bad_input_names_the_key() {
    let o = tempo(&["config", "show", "--set", "env.gird=5"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("env.gird"));
    let o = tempo(&["env", "show", "--task", "0-1-8"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--task") && err.contains("colour 8"), "{err}");
}

#[test]
fn bad_paths_and_values_name_the_file_or_key() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("taken");
    std::fs::write(&file, "a file").unwrap();
    let o = tempo(&["data", "--preset", "ci", "--out", file.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(file.to_str().unwrap()), "{err}");
    // A seed beyond TOML's integers says so (it used to be "got a string").
    let o = tempo(&["config", "show", "--set", "data.seed=18446744073709551615"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("must be at most"),
        "{err}"
    );
    // A worker pointed at a store that does not exist creates nothing.
    let missing = dir.path().join("missing");
    let o = tempo(&[
        "worker",
        "--store",
        missing.to_str().unwrap(),
        "--job",
        "base-0",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("not a sweep store"),
        "{err}"
    );
    assert!(!missing.exists());
    // An absurd batch is refused before anything is allocated or created.
    let data = dir.path().join("d");
    let data_s = data.to_str().unwrap();
    let small = ["--preset", "ci", "--set", "data.episodes_per_task=2"];
    let o = tempo(&[&["data"][..], &small, &["--out", data_s]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let big = dir.path().join("big");
    let o = tempo(
        &[
            &["base"][..],
            &small,
            &[
                "--set",
                "base.batch=1000000000000",
                "--data",
                data_s,
                "--out",
                big.to_str().unwrap(),
            ],
        ]
        .concat(),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("needs at least an estimated"),
        "{err}"
    );
    assert!(!big.exists());
    // A store name with a control character is refused.
    let sweep = dir.path().join("s.toml");
    std::fs::write(&sweep, "name = \"a\\nb\"\npreset = \"ci\"\n").unwrap();
    let o = tempo(&["plan", sweep.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("control characters"),
        "{err}"
    );
}

#[test]
fn env_show_prints_an_episode_to_success() {
    let o = tempo(&[
        "env",
        "show",
        "--task",
        "0-1-2-3-4-5-6-7-0-1-2-3",
        "--seed",
        "3",
    ]);
    assert!(o.status.success());
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("Success") && s.contains('@'), "{s}");
}

#[test]
fn stage_commands_record_their_config_and_refuse_a_finished_run() {
    let dir = tempfile::tempdir().unwrap();
    let (data, run) = (dir.path().join("d"), dir.path().join("meta"));
    let o = tempo(&[
        "data",
        "--preset",
        "ci",
        "--set",
        "data.episodes_per_task=1",
        "--set",
        "data.star_episodes_per_task=2",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Co-training starts from a fresh base, so no base run is needed.
    let args = [
        "meta",
        "--preset",
        "ci",
        "--set",
        "data.episodes_per_task=1",
        "--set",
        "data.star_episodes_per_task=2",
        "--set",
        "meta.base=cotrain",
        "--set",
        "meta.steps=2",
        "--data",
        data.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ];
    // An unfinished run's log is started over, not appended to.
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(
        run.join("metrics.jsonl"),
        "{\"step\": 100, \"stale\": true}\n",
    )
    .unwrap();
    let o = tempo(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap_or_default();
    assert!(!log.contains("stale"), "{log}");
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("base = \"cotrain\""), "{config}");
    let summary = std::fs::read(run.join("summary.json")).unwrap();
    let o = tempo(&args);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("already holds a finished run"), "{err}");
    assert_eq!(std::fs::read(run.join("summary.json")).unwrap(), summary);
}

#[test]
fn config_keys_prints_each_value_with_its_range_and_doc() {
    let o = tempo(&["config", "keys", "--preset", "ci"]);
    assert!(o.status.success());
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("env.grid = 5 [in 2..=32]"), "{s}");
    assert!(s.contains("meta.val_fraction = 0.1 [in (0, 0.9)]"), "{s}");
    assert!(s.contains("    G: the grid is G×G."), "{s}");
}

#[test]
fn stage_commands_check_their_upstream_folders() {
    let dir = tempfile::tempdir().unwrap();
    let (data, base) = (dir.path().join("d"), dir.path().join("b"));
    // --data is required, and must be a finished `tempo data` run.
    let o = tempo(&["base", "--preset", "ci", "--out", base.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("needs --data"));
    let o = tempo(&[
        "base",
        "--preset",
        "ci",
        "--data",
        data.to_str().unwrap(),
        "--out",
        base.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("not a finished `tempo data` run"), "{err}");
    assert!(
        !base.exists(),
        "nothing is written before the inputs are checked"
    );
    // A finished run of another stage, or one missing its outputs, is not a data run.
    let small = [
        "--preset",
        "ci",
        "--set",
        "data.episodes_per_task=1",
        "--set",
        "data.star_episodes_per_task=1",
    ];
    let run = |head: &[&str]| tempo(&[head, &small[..]].concat());
    let o = run(&["data", "--out", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::remove_file(data.join("D.mcap")).unwrap();
    let o = run(&[
        "base",
        "--data",
        data.to_str().unwrap(),
        "--out",
        base.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no D.mcap there"), "{err}");
}
