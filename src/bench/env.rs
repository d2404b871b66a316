//! Environment throughput: batched env steps per second on one core (with the expert choosing
//! actions, and with uniformly random actions), and dataset generation time for a preset.

use crate::data::Kind;
use crate::env::{Actions, Episodes, ObsEncoding, Policy};
use crate::eval::RandomPolicy;
use crate::stages::Config;
use std::time::Instant;

/// Prints env and data-generation throughput for `config`.
pub fn run(config: &Config, batch: usize, steps: usize) -> anyhow::Result<()> {
    let rules = config.env.rules();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool.install(|| -> anyhow::Result<()> {
        let tasks = rules
            .tasks(&config.data.tasks)
            .map_err(|e| anyhow::anyhow!("data.tasks: {e}"))?;
        for name in ["random", "expert"] {
            let mut env = rules.make(&Episodes {
                tasks: tasks.clone(),
                batch,
                seed: config.data.seed,
                task_agnostic: false,
                encoding: ObsEncoding::Paper,
            })?;
            let mut policy: Box<dyn Policy> = match name {
                "random" => Box::new(RandomPolicy::new(config.data.seed)),
                _ => rules.expert(0.0, config.data.seed),
            };
            let mut obs = vec![0.0; env.batch() * env.obs_dim()];
            let mut actions = Actions::zeros(env.action_space(), batch);
            let active = vec![true; batch];
            let start = Instant::now();
            let mut resets = 0;
            for _ in 0..steps {
                policy.act(env.as_ref(), &[], &active, &mut actions);
                env.step(&actions);
                resets += env.reset_done()?;
                env.write_all_obs(&mut obs);
            }
            let secs = start.elapsed().as_secs_f64();
            println!(
                "env step ({name:>6} actions, batch {batch}, paper obs {}): {:.2} M env-steps/s on 1 core \
                 ({resets} resets, observations written every step)",
                env.obs_dim(),
                (steps * batch) as f64 / secs / 1e6,
            );
        }
        Ok(())
    })?;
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
