//! Environment throughput: batched env steps per second on one core (with the expert choosing
//! actions, and with uniformly random actions), and dataset generation time for a preset.

use crate::config::Config;
use crate::data::{self, Kind};
use crate::env::BatchEnv;
use crate::env::grid_pinpad::{ACTIONS, GridPinpad};
use crate::env::tasks::TaskSet;
use crate::expert::grid::GridExpert;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Prints env and data-generation throughput for `config`.
pub fn run(config: &Config, batch: usize, steps: usize) -> anyhow::Result<()> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool.install(|| -> anyhow::Result<()> {
        let tasks = TaskSet::parse(&config.data.tasks, config.env.colours)
            .map_err(|e| anyhow::anyhow!("data.tasks: {e}"))?
            .tasks;
        for policy in ["random", "expert"] {
            let mut env = GridPinpad::new(&config.env, tasks.clone(), batch, config.data.seed)?;
            let mut rng = ChaCha8Rng::seed_from_u64(config.data.seed);
            let mut obs = vec![0.0; env.batch() * env.obs_dim()];
            let mut actions = vec![0; batch];
            let expert = GridExpert { epsilon: 0.0 };
            let start = Instant::now();
            let mut resets = 0;
            for _ in 0..steps {
                for (i, a) in actions.iter_mut().enumerate() {
                    *a = match policy {
                        "random" => rng.random_range(0..ACTIONS),
                        _ => expert.act(&env.grid, env.episode(i), &mut rng),
                    };
                }
                env.step(&actions);
                resets += env.reset_done()?;
                env.write_obs(&mut obs);
            }
            let secs = start.elapsed().as_secs_f64();
            println!(
                "env step ({policy:>6} actions, batch {batch}, paper obs {}): {:.2} M env-steps/s on 1 core \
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
            let d = pool.install(|| data::generate(config, kind))?;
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
