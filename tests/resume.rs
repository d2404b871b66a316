//! Ctrl-C during training, on the command line and in a sweep: the training loop checkpoints and
//! stops, and running the same command again ends with the same weights as a run that was never
//! interrupted.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn tempo(dir: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_tempo"));
    c.current_dir(dir)
        .env("TEMPO_NO_PROGRESS", "1")
        .env_remove("RUST_BACKTRACE");
    c
}

fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A small ci-preset base model that trains for a few seconds, checkpointing every 25 steps,
/// on a learning-rate warm-up and cosine decay (a resumed fit continues on the same curve).
const SETS: [&str; 16] = [
    "--set",
    "base.lr_warmup=50",
    "--set",
    "base.lr_decay=cosine",
    "--set",
    "data.episodes_per_task=20",
    "--set",
    "data.star_episodes_per_task=2",
    "--set",
    "base.steps=400",
    "--set",
    "base.eval_every=25",
    "--set",
    "base.patience=0",
    "--set",
    "base.eval_episodes=16",
];

fn args<'a>(head: &[&'a str]) -> Vec<&'a str> {
    head.iter()
        .copied()
        .chain(["--preset", "ci"])
        .chain(SETS)
        .collect()
}

/// Waits until `file` exists (some checkpoint was written), then sends SIGINT to `child`.
fn interrupt_after(child: Child, file: impl Fn() -> Option<PathBuf>) -> Output {
    let t0 = Instant::now();
    while file().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint");
        std::thread::sleep(Duration::from_millis(20));
    }
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    child.wait_with_output().unwrap()
}

fn weights(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn an_interrupted_stage_command_resumes_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(tempo(d)
        .args(args(&["data", "--out", "d"]))
        .output()
        .unwrap());
    ok(tempo(d)
        .args(args(&["base", "--data", "d", "--out", "straight"]))
        .output()
        .unwrap());
    let child = tempo(d)
        .args(args(&["base", "--data", "d", "--out", "resumed"]))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let ckpt = d.join("resumed/checkpoint/state.json");
    let t0 = Instant::now();
    while !ckpt.exists() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint");
        std::thread::sleep(Duration::from_millis(20));
    }
    // A second command writing the same folder meanwhile is refused.
    let twice = tempo(d)
        .args(args(&["base", "--data", "d", "--out", "resumed"]))
        .output()
        .unwrap();
    assert!(!twice.status.success());
    let err = String::from_utf8_lossy(&twice.stderr);
    assert!(err.contains("in use by another tempo (pid "), "{err}");
    let out = interrupt_after(child, || ckpt.exists().then(|| ckpt.clone()));
    assert!(!out.status.success(), "a stopped run is not a finished one");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("stopped at step") && err.contains("resume"),
        "{err}"
    );
    assert!(!d.join("resumed/summary.json").exists());
    // Resuming with another configuration is refused, naming the key.
    let mut other = args(&["base", "--data", "d", "--out", "resumed"]);
    other.extend(["--set", "base.lr=0.001"]);
    let out = tempo(d).args(other).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("base.lr") && err.contains("unfinished run"),
        "{err}"
    );
    ok(tempo(d)
        .args(args(&["base", "--data", "d", "--out", "resumed"]))
        .output()
        .unwrap());
    assert_eq!(
        weights(&d.join("straight/base.safetensors")),
        weights(&d.join("resumed/base.safetensors"))
    );
    let log = std::fs::read_to_string(d.join("resumed/metrics.jsonl")).unwrap();
    assert_eq!(
        log.lines().count(),
        400 / 25,
        "one line per validation, none twice"
    );
}

#[test]
fn a_sweep_stopped_mid_training_resumes_its_job_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let sweep = |name: &str| {
        format!(
            "name = \"{name}\"\npreset = \"ci\"\nstages = [\"base\"]\n[set]\n\
             data.episodes_per_task = 20\ndata.star_episodes_per_task = 2\nbase.steps = 400\n\
             base.eval_every = 25\nbase.patience = 0\nbase.eval_episodes = 16\n"
        )
    };
    std::fs::write(d.join("a.toml"), sweep("a")).unwrap();
    std::fs::write(d.join("b.toml"), sweep("b")).unwrap();
    ok(tempo(d)
        .args(["run", "a.toml", "--jobs", "1"])
        .output()
        .unwrap());
    let child = tempo(d)
        .args(["run", "b.toml", "--jobs", "1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let work = d.join("results/b/tmp/work");
    let checkpoint = || {
        std::fs::read_dir(&work)
            .ok()?
            .flatten()
            .map(|e| e.path().join("checkpoint/state.json"))
            .find(|p| p.exists())
    };
    let out = interrupt_after(child, checkpoint);
    assert!(!out.status.success());
    let folders: Vec<PathBuf> = std::fs::read_dir(&work)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert_eq!(folders.len(), 1, "the stopped job keeps its work folder");
    assert!(folders[0].join(".stopped").exists());
    assert!(folders[0].join("checkpoint/state.json").exists());
    let status = String::from_utf8_lossy(
        &ok(tempo(d).args(["status", "results/b"]).output().unwrap()).stdout,
    )
    .into_owned();
    assert!(
        status.contains("base              0        0        0        0        1"),
        "a stopped job is pending, not failed: {status}"
    );
    ok(tempo(d)
        .args(["run", "b.toml", "--jobs", "1"])
        .output()
        .unwrap());
    let base = |store: &str| {
        let jobs = d.join("results").join(store).join("jobs");
        let job = std::fs::read_dir(&jobs)
            .unwrap()
            .flatten()
            .find(|e| e.file_name().to_string_lossy().starts_with("base-"))
            .unwrap();
        weights(&job.path().join("base.safetensors"))
    };
    assert_eq!(base("a"), base("b"));

    // SIGKILL gives no chance to stop cleanly: the next run still continues from the last
    // checkpoint the dead attempt left in its work folder.
    std::fs::write(d.join("c.toml"), sweep("c")).unwrap();
    let mut child = tempo(d)
        .args(["run", "c.toml", "--jobs", "1"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let work = d.join("results/c/tmp/work");
    let t0 = Instant::now();
    let progressed = || {
        let state = std::fs::read_dir(&work)
            .ok()?
            .flatten()
            .map(|e| e.path().join("checkpoint/state.json"))
            .find(|p| p.exists())?;
        let text = std::fs::read_to_string(state).ok()?;
        (!text.contains("\"step\": 25,")).then_some(())
    };
    while progressed().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    ok(tempo(d)
        .args(["run", "c.toml", "--jobs", "1"])
        .output()
        .unwrap());
    assert_eq!(base("a"), base("c"));
    let job_file = |store: &str, file: &str| {
        let job = std::fs::read_dir(d.join("results").join(store).join("jobs"))
            .unwrap()
            .flatten()
            .find(|e| e.file_name().to_string_lossy().starts_with("base-"))
            .unwrap();
        std::fs::read_to_string(job.path().join(file)).unwrap()
    };
    let metrics = job_file("c", "metrics.jsonl");
    assert_eq!(
        metrics.lines().count(),
        400 / 25,
        "one line per validation, none twice"
    );
    // Both attempts wrote to the one folder's log: the second continued the first's folder.
    for store in ["b", "c"] {
        let log = job_file(store, "log.txt");
        assert_eq!(log.matches(" attempt 1 of 1").count(), 2, "{store}: {log}");
    }
    assert!(job_file("b", "log.txt").contains("stopped at step"));
}
