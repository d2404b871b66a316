//! Benchmark of internal RL at the `cpu` preset's model sizes (random weights; one thread unless
//! `--threads N`):
//! * the internal-RL environment's raw steps per second at B = 256 episodes in lockstep (lower
//!   blocks, switching unit, history GRU, decoder on new codes, control, upper blocks, head,
//!   the grid), next to the plain base model stepping the same episodes through
//!   [`tempo::eval::rollout`]; the ratio is the switching unit's and decoder's overhead;
//! * one PPO iteration's parts: collecting `rl.batch` episodes with ln π_old of each decision,
//!   and one minibatch update (forward and backward of Eq. 10 on `rl.batch / rl.minibatches` episodes);
//! * the process's peak resident memory.
//!
//! `cargo bench --bench rl` prints one JSON line per measurement, interleaving A B A B.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tempo::Config;
use tempo::config::Preset;
use tempo::env::{Actions, Environment, Policy};
use tempo::eval::{RolloutSpec, rollout};
use tempo::stages::base::BaseModel;
use tempo::stages::base::policy::ModelPolicy;
use tempo::stages::meta::train::MetaModel;
use tempo::stages::rl::internal::{InternalAgent, InternalEnv};
use tempo::stages::rl::policy::GaussianPolicy;
use tempo::stages::rl::ppo::{Ppo, Settings};
use tempo::train::Objective;

const B: usize = 256;
const ROUNDS: usize = 16;

/// Counts the lockstep steps of any policy.
struct Counting<'a> {
    inner: ModelPolicy<'a>,
    steps: usize,
}

impl Policy for Counting<'_> {
    fn reset(&mut self, batch: usize) {
        self.inner.reset(batch)
    }
    fn act(&mut self, env: &dyn Environment, inputs: &[f32], active: &[bool], out: &mut Actions) {
        self.steps += 1;
        self.inner.act(env, inputs, active, out)
    }
}

fn main() {
    let argv: Vec<String> = std::env::args().collect();
    let threads = argv
        .iter()
        .position(|a| a == "--threads")
        .and_then(|i| argv.get(i + 1))
        .map_or(1, |v| v.parse().expect("--threads N"));
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("thread pool");
    let c = Config::preset(Preset::Cpu);
    let base = BaseModel::new(&c.env, &c.base).expect("base");
    let model = MetaModel::new(&c, base).expect("metacontroller");
    let tasks = vec![model.base.input.rules.post_task()];
    let policy = GaussianPolicy::new(
        model.base.width(),
        c.meta.n_z,
        c.rl.policy_hidden,
        &mut ChaCha8Rng::seed_from_u64(0),
    )
    .expect("policy");
    let mut agent = InternalAgent {
        env: InternalEnv::new(&model.base, &model.meta.steer, tasks.clone(), 0.5, false),
        rollout_batch: B,
        greedy: false,
    };
    // A B A B: the internal env, then the base model alone, on the same episodes.
    for rep in 0..2 {
        let start = Instant::now();
        let before = agent.env.lockstep_steps();
        for r in 0..ROUNDS {
            agent.play_round(&policy, B, r as u64).expect("episodes");
        }
        let internal =
            (agent.env.lockstep_steps() - before) as f64 * B as f64 / start.elapsed().as_secs_f64();
        let mut counting = Counting {
            inner: ModelPolicy::new(&model.base, false, 0),
            steps: 0,
        };
        let start = Instant::now();
        for r in 0..ROUNDS {
            let spec = RolloutSpec {
                input: model.base.input.clone(),
                tasks: tasks.clone(),
                task_agnostic: false,
                episodes: B,
                batch: B,
                seed: r as u64,
            };
            rollout(&spec, &mut counting).expect("episodes");
        }
        let plain = counting.steps as f64 * B as f64 / start.elapsed().as_secs_f64();
        println!(
            "{{\"bench\":\"abstract_env\",\"rep\":{rep},\"threads\":{threads},\"batch\":{B},\
             \"internal_raw_steps_per_s\":{internal:.0},\"base_raw_steps_per_s\":{plain:.0},\
             \"overhead\":{:.3}}}",
            plain / internal - 1.0
        );
    }
    // One PPO iteration at the cpu preset's settings.
    let settings = Settings {
        batch: c.rl.batch,
        epochs: c.rl.epochs,
        minibatches: c.rl.minibatches,
        clip: c.rl.clip as f32,
        seed: 0,
    };
    let mut ppo = Ppo::new(agent, settings, &["wrong_colour"]);
    for rep in 0..2 {
        let start = Instant::now();
        ppo.collect(&policy, rep).expect("episodes");
        let collect = start.elapsed().as_secs_f64();
        let rows = ppo.batch(&policy, 1).expect("minibatch");
        let start = Instant::now();
        let mut t = tempo::tensor::Tape::new(&policy.store);
        let (loss, _) = ppo.loss(&policy, &mut t, &rows, 1);
        std::hint::black_box(t.backward(loss).expect("backward"));
        let update = start.elapsed().as_secs_f64();
        println!(
            "{{\"bench\":\"ppo\",\"rep\":{rep},\"threads\":{threads},\"episodes\":{},\
             \"collect_s\":{collect:.3},\"minibatch_episodes\":{},\
             \"update_s\":{update:.4},\"updates_per_iteration\":{}}}",
            settings.batch,
            rows.len(),
            settings.steps_per_iteration()
        );
    }
    println!(
        "{{\"bench\":\"memory\",\"peak_rss_mib\":{:.1}}}",
        tempo::bench::peak_rss_mib()
    );
}
