//! Environment throughput: batched env steps per second on one thread and on every thread (with
//! the expert choosing actions, and with uniformly random actions), dataset generation time for
//! a preset, and for the ant MuJoCo's Ant-v5 measured in the same run (`tempo bench env --env
//! ant --mujoco`).

use crate::data::Kind;
use crate::env::{Actions, Episodes, ObsEncoding, Policy, Rules};
use crate::eval::RandomPolicy;
use crate::stages::Config;
use std::sync::Arc;
use std::time::Instant;

/// Prints env and data-generation throughput for `config`: batched env steps per second with
/// random and expert actions on one thread and on every thread of the pool, then (unless
/// `datasets` is false) the time to generate D and D*. With `mujoco`, also runs
/// `benches/mujoco_ant.py` (MuJoCo's Ant-v5 `env.step`, one core) in the same run and prints
/// the ant's rate against it.
pub fn run(
    config: &Config,
    batch: usize,
    steps: usize,
    datasets: bool,
    mujoco: bool,
) -> anyhow::Result<()> {
    let rules = config.env.rules();
    let tasks = rules
        .tasks(&config.data.tasks)
        .map_err(|e| anyhow::anyhow!("data.tasks: {e}"))?;
    let mut per_core = None;
    for threads in [1, rayon::current_num_threads()] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        for name in ["random", "expert"] {
            let rate = pool.install(|| env_rate(config, &rules, &tasks, name, batch, steps))?;
            if name == "random" && threads == 1 {
                per_core = Some(rate);
            }
            println!(
                "env step ({name:>6} actions, batch {batch}, paper obs {}): {} env-steps/s on \
                 {threads} thread(s), observations written every step",
                rules.obs_dim(ObsEncoding::Paper),
                human(rate),
            );
        }
    }
    if mujoco {
        let theirs = mujoco_ant_rate()?;
        let ours = per_core.expect("measured above");
        println!(
            "MuJoCo Ant-v5 env.step (random actions, 1 core, same run): {} steps/s; tempo's \
             env at 1 thread: {:.2}x of it",
            human(theirs),
            ours / theirs
        );
    }
    if !datasets {
        return Ok(());
    }
    for threads in [1, rayon::current_num_threads()] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        for kind in [Kind::D, Kind::DStar] {
            let start = Instant::now();
            let d = pool.install(|| crate::stages::data::generate(config, kind))?;
            let secs = start.elapsed().as_secs_f64();
            println!(
                "generate {:>2}: {} episodes, {} steps in {:.2} s with {threads} thread(s) ({:.0} episodes/s)",
                kind.label(),
                d.trajectories.len(),
                d.steps(),
                secs,
                d.trajectories.len() as f64 / secs
            );
        }
    }
    Ok(())
}

/// Batched env steps per second with `policy` ("random" or "expert") actions.
fn env_rate(
    config: &Config,
    rules: &Arc<dyn Rules>,
    tasks: &[crate::env::Task],
    policy: &str,
    batch: usize,
    steps: usize,
) -> anyhow::Result<f64> {
    let mut env = rules.make(&Episodes {
        tasks: tasks.to_vec(),
        batch,
        seed: config.data.seed,
        task_agnostic: false,
        encoding: ObsEncoding::Paper,
    })?;
    let mut policy: Box<dyn Policy> = match policy {
        "random" => Box::new(RandomPolicy::new(config.data.seed)),
        _ => rules.expert(0.0, config.data.seed),
    };
    policy.reset(batch);
    let mut obs = vec![0.0; env.batch() * env.obs_dim()];
    let mut actions = Actions::zeros(env.action_space(), batch);
    let active = vec![true; batch];
    let start = Instant::now();
    for _ in 0..steps {
        policy.act(env.as_ref(), &[], &active, &mut actions);
        env.step(&actions);
        env.reset_done()?;
        env.write_all_obs(&mut obs);
    }
    Ok((steps * batch) as f64 / start.elapsed().as_secs_f64())
}

/// MuJoCo's Ant-v5 `env.step` per second on one core, from `benches/mujoco_ant.py`.
fn mujoco_ant_rate() -> anyhow::Result<f64> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/mujoco_ant.py");
    let out = std::process::Command::new("python3")
        .args([script, "--seconds", "5"])
        .output()
        .map_err(|e| anyhow::anyhow!("cannot run python3 {script}: {e}"))?;
    anyhow::ensure!(
        out.status.success(),
        "{script} failed (install the `mujoco` and `gymnasium` wheels and put them on \
         PYTHONPATH): {}",
        String::from_utf8_lossy(&out.stderr).trim()
    );
    let line = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(line.trim())
        .map_err(|e| anyhow::anyhow!("{script} printed `{}`: {e}", line.trim()))?;
    v["steps_per_s"]
        .as_f64()
        .ok_or_else(|| anyhow::anyhow!("{script} printed no steps_per_s"))
}

/// A rate with a unit prefix: 4.2k, 1.31M.
fn human(rate: f64) -> String {
    if rate >= 1e6 {
        format!("{:.2}M", rate / 1e6)
    } else if rate >= 1e3 {
        format!("{:.2}k", rate / 1e3)
    } else {
        format!("{rate:.0}")
    }
}
