//! End to end on a real Slurm (.ci/slurm-setup.sh starts a single-node one): `tempo submit
//! --wait` runs a sweep as chained job arrays, with a failing job, and the store ends up as a
//! local run would leave it. Skipped, with a message, where `sbatch` is not on PATH.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn slurm_available() -> bool {
    Command::new("sbatch")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
        && Command::new("sinfo")
            .args(["-h", "-o", "%T"])
            .output()
            .is_ok_and(|o| o.status.success() && !o.stdout.is_empty())
}

fn tempo(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tempo"))
        .current_dir(dir)
        .env("TEMPO_NO_PROGRESS", "1")
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn submit_runs_the_sweep_on_slurm_with_failure_isolation() {
    if !slurm_available() {
        // CI starts a Slurm node (.ci/slurm-setup.sh): there, a missing one is a failure.
        assert!(
            std::env::var_os("CI").is_none(),
            "CI is set but no Slurm node is up: .ci/slurm-setup.sh should have started one"
        );
        // Written to the stderr handle, not with eprintln!: the test harness captures the macros'
        // output of passing tests, and a skip must be seen in a plain `cargo test`.
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED submit_runs_the_sweep_on_slurm_with_failure_isolation: no Slurm here \
             (no sbatch on PATH or no node in sinfo); run `bash .ci/slurm-setup.sh` as root to start one"
        );
        return;
    }
    // Slurm's daemons run the tasks: the store must be on a path they can reach (here: /tmp).
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("exec.log");
    std::fs::write(
        dir.path().join("s.toml"),
        format!(
            r#"name = "slurm"
preset = "ci"
seeds = [0, 1, 2]
[grid]
env.grid = [6, 7]
[selftest]
sleep_ms = 100
log = {log:?}
panic_when = {{ stage = "alpha", "env.grid" = 6 }}
[slurm]
cpus = 1
mem = "200M"
time = "00:05:00"
[slurm.stages.beta]
mem = "300M"
"#
        ),
    )
    .unwrap();
    // A node that never runs the tasks must fail the test, not hang it.
    let mut child = Command::new(env!("CARGO_BIN_EXE_tempo"))
        .current_dir(dir.path())
        .env("TEMPO_NO_PROGRESS", "1")
        .args(["submit", "s.toml", "--wait"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            child.kill().ok();
            for name in ["alpha-L0", "beta-L1", "index"] {
                Command::new("scancel")
                    .arg(format!("--name=tempo-slurm-{name}"))
                    .status()
                    .ok();
            }
            panic!(
                "the Slurm sweep did not finish in 120 s (is the node up? see sinfo, /var/log/slurm)"
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Two arrays: level 0 (2 alpha tasks), level 1 (6 beta tasks), the second after the first.
    assert!(stdout.contains("level 0 alpha: 2 tasks"), "{stdout}");
    assert!(stdout.contains("level 1 beta: 6 tasks"), "{stdout}");
    let script =
        std::fs::read_to_string(dir.path().join("results/slurm/tmp/slurm/L1-beta.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0-5"), "{script}");
    assert!(
        script.contains("#SBATCH --mem=300M"),
        "per-stage resources: {script}"
    );
    assert!(script.contains(" worker --store "), "{script}");

    // alpha(6) panicked, its three betas were skipped, everything else is done — once each.
    assert!(
        stdout.contains("alpha             1        0        1        0        0"),
        "{stdout}"
    );
    assert!(
        stdout.contains("beta              3        0        0        3        0"),
        "{stdout}"
    );
    let mut starts: HashMap<String, usize> = HashMap::new();
    for line in std::fs::read_to_string(&log).unwrap().lines() {
        if let Some(id) = line.strip_prefix("start ") {
            *starts.entry(id.to_string()).or_default() += 1;
        }
    }
    assert_eq!(
        starts.len(),
        5,
        "the skipped jobs never started: {starts:?}"
    );
    assert!(starts.values().all(|&n| n == 1), "{starts:?}");
    // The final task refreshed the index after the arrays, whatever their outcome.
    assert!(stdout.contains("index refresh: slurm job"), "{stdout}");
    let logs = dir.path().join("results/slurm/tmp/slurm/logs");
    let index_log = std::fs::read_dir(&logs)
        .unwrap()
        .flatten()
        .find(|e| e.file_name().to_string_lossy().starts_with("index-"))
        .expect("the index task ran");
    let index_out = std::fs::read_to_string(index_log.path()).unwrap();
    assert!(
        index_out.contains("sweep slurm: 6 runs, 8 jobs"),
        "{index_out}"
    );
    let index = std::fs::read_to_string(dir.path().join("results/slurm/index.csv")).unwrap();
    assert_eq!(
        index.lines().filter(|l| l.contains(",done,")).count(),
        3,
        "{index}"
    );

    // `tempo status` reads the Slurm-run store like a local one, and resubmitting is a no-op
    // for the finished jobs (only the failed one and its dependents are submitted again).
    let status = tempo(dir.path(), &["status", "results/slurm"]);
    assert!(String::from_utf8_lossy(&status.stdout).contains("told to panic"));
    let again = tempo(dir.path(), &["submit", "s.toml", "--dry-run"]);
    let again = String::from_utf8_lossy(&again.stdout);
    assert!(again.contains("level 0 alpha: 1 tasks"), "{again}");
    assert!(again.contains("level 1 beta: 3 tasks"), "{again}");
}
