//! The `rl` stage: reinforcement learning on the sparse-reward post-training task (docs/paper.md,
//! "Internal RL"; §6, Eq. 10, App. C.5, D.3, Algorithms 1–3, Table A13, Figs. 8, A5).
//!
//! * `rl.method = "internal"`: a policy over the metacontroller's codes z acts in the internal-RL
//!   environment ([`internal`]: the frozen base model, the switching unit, the history GRU and the
//!   decoder are part of it), the paper's method. Run on a forced-switch (`meta.forced_switch`)
//!   or co-trained (`meta.base = "cotrain"`) metacontroller it is the C.5.4 / C.4.2 ablations: the
//!   upstream `meta` job decides.
//! * `rl.method = "raw"`: the base model itself fine-tuned on raw actions (C.5.3).
//! * `rl.method = "compile"`: internal RL on a `compile` job's codes, through its causal switch
//!   and decoder (the CompILE baseline, App. C.4.3).
//!
//! Both go through the one trainer ([`ppo`], critic-free PPO on the one training loop) with the
//! same episode budget. The stage logs success against episodes seen to `metrics.jsonl` each
//! `rl.log_every` iterations, then evaluates on fresh layouts (the policy's mean code, and
//! sampling) per failure kind and subgoal, and, for internal RL, the decoder diagnostic: the
//! metacontroller's per-subgoal mean codes switched in ground-truth order.

pub mod internal;
pub mod policy;
pub mod ppo;
pub mod raw;

use super::base::policy::{Intervention, ModelPolicy};
use super::base::{self, BaseModel};
use super::meta::model::{RowScratch, Steering};
use super::meta::train::MetaModel;
use super::{Config, Metrics, Stage};
use crate::config::{ConfigError, Preset, Section};
use crate::env::tasks::transitions;
use crate::env::{Environment, Rules, Task};
use crate::eval::{RolloutSpec, RolloutStats, rollout};
use crate::job::JobContext;
use crate::seed::Stream;
use crate::train::{Schedule, fit};
use anyhow::{Context, Result};
use internal::{InternalAgent, InternalEnv};
use policy::GaussianPolicy;
use ppo::{Ppo, Settings};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use raw::RawAgent;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which policy RL trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RlMethod {
    /// Codes z for the metacontroller's decoder (the paper's internal RL).
    Internal,
    /// The base model's raw actions (C.5.3).
    Raw,
    /// Codes for CompILE's decoder, switched by its causal switch (App. C.4.3).
    Compile,
}

crate::section! {
    /// RL on the post-training task (Eq. 10, App. C.5, Table A13).
    pub struct RlConfig {
        /// `internal` (codes for the `meta` job's metacontroller), `raw` (fine-tunes the `base`
        /// job) or `compile` (codes for the `compile` job's CompILE).
        pub method: RlMethod,
        /// The target task: `post` (the paper's 0-1-2-3-4-5-6-7-0-1-2-3 on the grid) or colours
        /// such as `0-1-4-5`.
        pub task: String,
        /// Episode budget: iterations × `rl.batch` episodes.
        #[range = at_least(1)]
        pub episodes: usize,
        /// Episodes per PPO iteration (the batch the advantage is normalised over).
        #[range = at_least(2)]
        pub batch: usize,
        /// PPO passes over each iteration's episodes.
        #[range = at_least(1)]
        pub epochs: usize,
        /// Minibatches per pass (one AdamW step each).
        #[range = at_least(1)]
        pub minibatches: usize,
        /// PPO's clip ε.
        #[range = open(0.0, 1.0)]
        pub clip: f64,
        /// AdamW learning rate (constant; C.5.5 scans 3e-6 … 3e-4).
        #[range = open(0.0, 1.0)]
        pub lr: f64,
        /// AdamW decoupled weight decay.
        #[range = closed(0.0, 100.0)]
        pub weight_decay: f64,
        /// β threshold: an abstract step ends where β ≥ this (H(β − threshold), App. C.6).
        #[range = open(0.0, 1.0)]
        pub threshold: f64,
        /// Width of the policy's GRU (the paper: a width-256 SSM).
        #[range = at_least(1)]
        pub policy_hidden: usize,
        /// Take the base model's most likely raw action under the code (arg max, or the mean of
        /// continuous actions) instead of sampling it (internal RL and the decoder diagnostic;
        /// the paper samples).
        pub greedy_actions: bool,
        /// Episodes stepped together in a rollout.
        #[range = at_least(1)]
        pub rollout_batch: usize,
        /// Iterations between metrics lines (and checkpoints).
        #[range = at_least(1)]
        pub log_every: usize,
        /// Episodes of each final evaluation.
        #[range = at_least(1)]
        pub eval_episodes: usize,
        /// Internal RL's code search: constant codes z ~ N(0, I) tried on each of
        /// `rl.search_layouts` fixed layouts (0: no search).
        #[range = at_least(0)]
        pub search_codes: usize,
        /// Layouts of the code search.
        #[range = at_least(1)]
        pub search_layouts: usize,
        /// Seed of the policy's initialisation, the episodes, the noise and the minibatches.
        #[range = at_least(0)]
        pub seed: u64,
    }
}

impl Section for RlConfig {
    fn preset(preset: Preset) -> Self {
        let paper = RlConfig {
            method: RlMethod::Internal,
            task: "post".into(),
            episodes: 1_000_000, // Fig. 8: "within a million episodes" (Table A13's steps: Q16)
            batch: 1024,         // Table A13
            epochs: 1,           // not given (C.5.2)
            minibatches: 1,      // not given
            clip: 0.2,           // not given; PPO's usual ε
            lr: 3e-5,            // Table A13 (the C.5.5 scan's pick)
            weight_decay: 0.0,   // Table A13
            threshold: 0.5,      // implied by C.6
            policy_hidden: 256,  // Table A13 / D.3: width 256
            greedy_actions: false, // Algorithm 1 samples a
            rollout_batch: 256,
            log_every: 1,
            eval_episodes: 1000,
            search_codes: 32,
            search_layouts: 256,
            seed: 0,
        };
        // docs/presets.md, "RL": 200 iterations fit in minutes on one core, so the policy takes
        // 8 updates per batch at a higher lr, and the raw actions are the head's arg max, as the
        // base model's own rollouts at these presets (`base.greedy`).
        let cpu = RlConfig {
            episodes: 51_200,
            batch: 256,
            epochs: 2,
            minibatches: 4,
            lr: 3e-3,
            policy_hidden: 64,
            greedy_actions: true,
            eval_episodes: 1000,
            ..paper.clone()
        };
        match preset {
            Preset::Paper => paper,
            Preset::Cpu => cpu,
            Preset::Ci => RlConfig {
                episodes: 12_800,
                eval_episodes: 500,
                ..cpu
            },
        }
    }

    fn check(&self) -> Result<(), ConfigError> {
        if self.minibatches > self.batch {
            return Err(ConfigError::invalid(
                "minibatches",
                format!(
                    "{} minibatches of a batch of {} episodes would leave some empty: at most \
                     rl.batch",
                    self.minibatches, self.batch
                ),
            ));
        }
        Ok(())
    }
}

/// The policy's initial weights.
pub const INIT: Stream = Stream::new("rl", "init");
/// The final evaluations (path 0: the layouts, shared by all; 1 greedy, 2 sampled, 3 the decoder
/// diagnostic, 4 the code search: their noise).
pub const EVAL: Stream = Stream::new("rl", "eval");
/// The code search's codes.
pub const SEARCH: Stream = Stream::new("rl", "search");
/// The stage's streams.
pub const STREAMS: &[Stream] = &[
    INIT,
    EVAL,
    SEARCH,
    ppo::COLLECT,
    ppo::SHUFFLE,
    ppo::EPISODES,
    internal::ACTIONS,
    internal::CODES,
    ppo::ROUND,
    raw::ACTIONS,
];

/// Name of the trained policy's weights in the job's folder (the code policy, or the fine-tuned
/// base model for raw-action RL).
pub const WEIGHTS: &str = "policy.safetensors";

/// The keys only internal RL reads.
const INTERNAL_ONLY: &[&str] = &[
    "threshold",
    "policy_hidden",
    "greedy_actions",
    "search_codes",
    "search_layouts",
];

/// `rl`: RL on the post-training task, internal (from a `meta` job) or raw (from a `base` job).
pub struct RlStage;

impl Stage for RlStage {
    fn name(&self) -> &'static str {
        "rl"
    }

    fn about(&self) -> &'static str {
        "RL on the sparse-reward post-training task: internal RL over the metacontroller's codes \
         (--meta) or CompILE's (rl.method=compile, --compile), or raw-action RL fine-tuning the \
         base model (rl.method=raw, --base) (Fig. 8)"
    }

    fn inputs(&self) -> &'static [&'static str] {
        &["base", "meta", "compile"]
    }

    fn upstream(&self, config: &Config) -> Vec<&'static str> {
        match config.rl.method {
            RlMethod::Internal => vec!["meta"],
            RlMethod::Raw => vec!["base"],
            RlMethod::Compile => vec!["compile"],
        }
    }

    /// The `rl` section; raw-action RL's leaves out the keys only internal RL reads, so changing
    /// them does not re-run it.
    fn section(&self, config: &Config) -> toml::Value {
        let mut v = super::sections(config, &["rl"]);
        if config.rl.method == RlMethod::Raw
            && let Some(t) = v.get_mut("rl").and_then(toml::Value::as_table_mut)
        {
            for key in INTERNAL_ONLY {
                t.remove(*key);
            }
        }
        v
    }

    fn outputs(&self) -> &'static [&'static str] {
        &[WEIGHTS]
    }

    fn streams(&self) -> &'static [Stream] {
        STREAMS
    }

    fn check(&self, config: &Config) -> Result<(), ConfigError> {
        super::one_task(config.env.rules().as_ref(), "rl.task", &config.rl.task).map(|_| ())
    }

    fn run(&self, config: &Config, job: &JobContext) -> Result<Metrics> {
        super::metrics(&run(config, job)?)
    }
}

/// Whether some subgoal transition of `task` never occurs in the pretraining tasks (the paper's
/// post-training task consists only of such transitions).
pub fn out_of_distribution(rules: &dyn Rules, task: &[u8]) -> bool {
    let labels = |t: &[u8]| rules.subgoal_labels(t);
    let pretrain = rules.tasks("pretrain").unwrap_or_default();
    let seen = transitions(pretrain.iter().map(Vec::as_slice), labels);
    !transitions([task], labels).is_subset(&seen)
}

/// Success against episodes, from the run's `metrics.jsonl`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Curve {
    /// (episodes seen, success of those episodes' last iteration) per logged iteration.
    pub points: Vec<(usize, f64)>,
    /// Success of the first logged iteration (the policy before any update when
    /// `rl.log_every` = 1).
    pub initial: f64,
    /// Success of the last iteration logged at or before 10⁴ and 10⁵ episodes (None: not reached).
    pub at_1e4: Option<f64>,
    pub at_1e5: Option<f64>,
    pub last: f64,
    /// Episodes seen when an iteration first reached 50% success.
    pub episodes_to_half: Option<usize>,
}

impl Curve {
    /// Reads the `episodes` and `success` columns of `metrics.jsonl`.
    pub fn read(path: &Path) -> Result<Curve> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut points = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let v: serde_json::Value = serde_json::from_str(line)
                .with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))?;
            if let (Some(e), Some(s)) = (v["episodes"].as_f64(), v["success"].as_f64()) {
                points.push((e as usize, s));
            }
        }
        let at = |n: usize| points.iter().rev().find(|p| p.0 <= n).map(|p| p.1);
        Ok(Curve {
            initial: points.first().map_or(0.0, |p| p.1),
            at_1e4: at(10_000),
            at_1e5: at(100_000),
            last: points.last().map_or(0.0, |p| p.1),
            episodes_to_half: points.iter().find(|p| p.1 >= 0.5).map(|p| p.0),
            points,
        })
    }
}

/// One final evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    pub stats: RolloutStats,
    /// Policy decisions per episode (abstract steps; raw steps for raw-action RL).
    pub decisions_per_episode: f64,
}

/// What the rl stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct RlReport {
    pub method: RlMethod,
    pub task: String,
    /// Some subgoal transition of the task is absent from pretraining.
    pub out_of_distribution: bool,
    pub episodes: usize,
    pub curve: Curve,
    /// With the policy's mean code (internal) or the arg-max action (raw).
    pub greedy: Evaluation,
    /// With sampling.
    pub sampled: Evaluation,
    /// Internal RL only: the metacontroller's per-subgoal mean codes (its `code_centroids`)
    /// switched in ground-truth order — what the decoder does when told the right subgoal.
    pub centroid_diagnostic: Option<RolloutStats>,
    /// Internal RL only: constant codes searched on fixed layouts.
    pub code_search: Option<CodeSearch>,
    pub train_seconds: f64,
    pub seconds: f64,
}

/// Trains and evaluates the configured method; writes `policy.safetensors` beside the loop's
/// files in the job's folder.
pub fn run(config: &Config, job: &JobContext) -> Result<RlReport> {
    let start = std::time::Instant::now();
    let c = &config.rl;
    let rules = config.env.rules();
    let task = super::one_task(rules.as_ref(), "rl.task", &c.task)?;
    let ood = out_of_distribution(rules.as_ref(), &task);
    let tasks = vec![task];
    if !ood {
        job.log(format!(
            "rl.task = {}: every subgoal transition occurs in pretraining (not out of distribution)",
            c.task
        ));
    }
    let settings = Settings {
        batch: c.batch,
        epochs: c.epochs,
        minibatches: c.minibatches,
        clip: c.clip as f32,
        seed: c.seed,
    };
    let spi = settings.steps_per_iteration();
    let iterations = c.episodes.div_ceil(c.batch);
    let schedule = Schedule {
        log_every: c.log_every * spi,
        diverged_hint: "lower rl.lr",
        ..Schedule::new(
            format!("rl {}", name(c.method)),
            iterations * spi,
            c.lr,
            c.weight_decay,
        )
    };
    let kinds = rules.failure_kinds();
    // Every final evaluation plays the same layouts (those `eval::rollout` draws under
    // `layouts`), paired across methods and evaluations; their noise differs.
    let eval_seed = |k: u64| EVAL.seed(c.seed, &[k]);
    let layouts = eval_seed(0);
    let (greedy, sampled, centroid_diagnostic, code_search, train_seconds) = match c.method {
        RlMethod::Internal | RlMethod::Compile => {
            // The upstream job's base model and steering: a metacontroller's, or CompILE's.
            let (dir, (base, steer)) = if c.method == RlMethod::Internal {
                let dir = job.upstream_dir("meta")?;
                let m = load_meta(config, dir)?;
                (dir, (m.base, m.meta.steer))
            } else {
                let dir = job.upstream_dir("compile")?;
                let m = super::compile::load(config, dir)?;
                (dir, (m.base, m.steer))
            };
            internal_rl(
                config,
                job,
                (&base, &steer),
                &code_centroids(dir)?,
                &tasks,
                (&settings, &schedule, layouts),
            )?
        }
        RlMethod::Raw => {
            let mut model = base::load(config, job.upstream_dir("base")?)?;
            let agent = RawAgent {
                tasks: tasks.clone(),
                rollout_batch: c.rollout_batch,
            };
            let mut ppo = Ppo::new(agent, settings, kinds);
            let done = fit(&mut model, &mut ppo, &schedule, Some(&job.dir), job)?;
            let spec = RolloutSpec {
                input: model.input.clone(),
                tasks: tasks.clone(),
                task_agnostic: false,
                episodes: c.eval_episodes,
                batch: c.rollout_batch,
                seed: layouts,
            };
            // One decision per raw step: the decisions per episode are its mean length.
            let evaluate = |k, greedy| -> Result<Evaluation> {
                let actions = raw::ACTIONS.seed(eval_seed(k), &[]);
                let policy = &mut ModelPolicy::new(&model, greedy, actions);
                let stats = rollout(&spec, policy)?;
                let decisions_per_episode = stats.mean_length;
                Ok(Evaluation {
                    stats,
                    decisions_per_episode,
                })
            };
            let (greedy, sampled) = (evaluate(1, true)?, evaluate(2, false)?);
            model.save(&job.dir.join(WEIGHTS))?;
            (greedy, sampled, None, None, done.seconds)
        }
    };
    Ok(RlReport {
        method: c.method,
        task: c.task.clone(),
        out_of_distribution: ood,
        episodes: iterations * c.batch,
        curve: Curve::read(&job.dir.join("metrics.jsonl"))?,
        greedy,
        sampled,
        centroid_diagnostic,
        code_search,
        train_seconds,
        seconds: start.elapsed().as_secs_f64(),
    })
}

fn name(method: RlMethod) -> &'static str {
    match method {
        RlMethod::Internal => "internal",
        RlMethod::Raw => "raw",
        RlMethod::Compile => "compile",
    }
}

/// The final evaluations of internal RL: greedy, sampled, the decoder diagnostic and the code
/// search, with the training seconds.
type InternalResults = (
    Evaluation,
    Evaluation,
    Option<RolloutStats>,
    Option<CodeSearch>,
    f64,
);

/// Internal RL over the codes of `steer` on `base` (a metacontroller's or CompILE's), and its
/// final evaluations; `centroids` are the upstream job's per-subgoal mean codes.
fn internal_rl(
    config: &Config,
    job: &JobContext,
    (base, steer): (&BaseModel, &Steering),
    centroids: &[Vec<f32>],
    tasks: &[Task],
    (settings, schedule, layouts): (&Settings, &Schedule, u64),
) -> Result<InternalResults> {
    let c = &config.rl;
    let eval_seed = |k: u64| EVAL.seed(c.seed, &[k]);
    let mut policy = GaussianPolicy::new(
        base.width(),
        steer.spec.n_z,
        c.policy_hidden,
        &mut ChaCha8Rng::seed_from_u64(INIT.seed(c.seed, &[])),
    )?;
    let env = InternalEnv::new(
        base,
        steer,
        tasks.to_vec(),
        c.threshold as f32,
        c.greedy_actions,
    );
    let agent = InternalAgent {
        env,
        rollout_batch: c.rollout_batch,
        greedy: false,
    };
    let kinds = config.env.rules().failure_kinds();
    let mut ppo = Ppo::new(agent, *settings, kinds);
    let done = fit(&mut policy, &mut ppo, schedule, Some(&job.dir), job)?;
    let agent = &mut ppo.agent;
    agent.greedy = true;
    let greedy = agent.evaluate(&policy, c.eval_episodes, layouts, eval_seed(1))?;
    agent.greedy = false;
    let sampled = agent.evaluate(&policy, c.eval_episodes, layouts, eval_seed(2))?;
    let diagnostic = centroid_rollout(
        config,
        (base, steer),
        centroids,
        tasks,
        (layouts, eval_seed(3)),
    )?;
    let search = (c.search_codes > 0)
        .then(|| search_codes(&mut agent.env, c, (layouts, eval_seed(4))))
        .transpose()?;
    crate::tensor::io::save(&policy.store, &job.dir.join(WEIGHTS))?;
    Ok((greedy, sampled, Some(diagnostic), search, done.seconds))
}

/// The base model and metacontroller of a `meta` job (`meta.safetensors` holds both: the frozen
/// or co-trained base and the metacontroller).
pub fn load_meta(config: &Config, meta_dir: &Path) -> Result<MetaModel> {
    let base = BaseModel::new(&config.env, &config.base)?;
    let mut model = MetaModel::new(config, base)?;
    let path = meta_dir.join("meta.safetensors");
    crate::tensor::io::load(&mut model.base.store, &path).with_context(|| {
        format!(
            "loading the metacontroller from {} (made with another env/base/meta configuration?)",
            path.display()
        )
    })?;
    Ok(model)
}

/// The `code_centroids` of a `meta` job's summary: the mean code per ground-truth subgoal.
pub fn code_centroids(meta_dir: &Path) -> Result<Vec<Vec<f32>>> {
    let path = meta_dir.join(super::SUMMARY);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let rows = v["metrics"]["code_centroids"]
        .as_array()
        .with_context(|| format!("{}: no metrics.code_centroids", path.display()))?;
    Ok(rows
        .iter()
        .map(|r| {
            r.as_array()
                .map(|r| {
                    r.iter()
                        .filter_map(|x| x.as_f64())
                        .map(|x| x as f32)
                        .collect()
                })
                .unwrap_or_default()
        })
        .collect())
}

/// The decoder diagnostic: at every step, the centroid code of the episode's true current
/// subgoal (a zero code for a subgoal the metacontroller never saw).
fn centroid_rollout(
    config: &Config,
    (base, meta): (&BaseModel, &Steering),
    centroids: &[Vec<f32>],
    tasks: &[Task],
    (layouts, seed): (u64, u64),
) -> Result<RolloutStats> {
    let (n_z, dr) = (meta.spec.n_z, base.width() * meta.spec.rank);
    let mut factors = Vec::new();
    let mut scratch = RowScratch::default();
    for c in centroids {
        let z = if c.len() == n_z {
            c.clone()
        } else {
            vec![0.0; n_z]
        };
        let (mut up, mut down) = (vec![0.0; dr], vec![0.0; dr]);
        meta.decode_rows(&base.store, &z, &mut scratch, &mut up, &mut down);
        factors.push((up, down));
    }
    let mut switching = CentroidSwitching {
        meta,
        factors,
        scratch,
    };
    let spec = RolloutSpec {
        input: base.input.clone(),
        tasks: tasks.to_vec(),
        task_agnostic: false,
        episodes: config.rl.eval_episodes,
        batch: config.rl.rollout_batch,
        seed: layouts,
    };
    let actions = internal::ACTIONS.seed(seed, &[]);
    let mut policy =
        ModelPolicy::new(base, config.rl.greedy_actions, actions).with_intervention(&mut switching);
    rollout(&spec, &mut policy)
}

/// What constant codes do on fixed layouts: the decoder's ceiling for a policy that knows the
/// layout but holds one code per episode (every switch re-issues the same z).
#[derive(Clone, Debug, Serialize)]
pub struct CodeSearch {
    pub codes: usize,
    pub layouts: usize,
    /// Subgoals completed per episode, over every (layout, code): what a random code does.
    pub mean_subgoals: f64,
    /// The mean over layouts of the best code's subgoals completed.
    pub best_subgoals: f64,
    /// Success over every (layout, code).
    pub mean_success: f64,
    /// Fraction of layouts on which some code completes the task.
    pub best_success: f64,
}

/// Tries `rl.search_codes` codes z ~ N(0, I), each held for a whole episode, on the same
/// `rl.search_layouts` layouts (the first ones of the final evaluations).
fn search_codes(
    env: &mut InternalEnv,
    c: &RlConfig,
    (layouts, seed): (u64, u64),
) -> Result<CodeSearch> {
    let (n, n_z) = (c.search_layouts, env.n_z());
    let mut rng = ChaCha8Rng::seed_from_u64(SEARCH.seed(seed, &[]));
    let (mut best_sub, mut best_win) = (vec![0usize; n], vec![false; n]);
    let (mut sum_sub, mut sum_win) = (0usize, 0usize);
    for j in 0..c.search_codes {
        let z: Vec<f32> = (0..n_z)
            .map(|_| crate::tensor::params::normal(&mut rng))
            .collect();
        let codes: Vec<f32> = (0..n).flat_map(|_| z.iter().copied()).collect();
        let episodes = crate::eval::ROUND.seed(layouts, &[0]);
        env.reset(n, episodes, internal::ACTIONS.seed(seed, &[j as u64]))?;
        while !env.finished() {
            env.step(&codes);
        }
        for i in 0..n {
            let inner = env.inner();
            let done = inner.subgoal_progress(i).iter().filter(|p| p.1).count();
            let win = inner.status(i) == crate::env::Status::Success;
            sum_sub += done;
            sum_win += win as usize;
            best_sub[i] = best_sub[i].max(done);
            best_win[i] |= win;
        }
    }
    let all = (n * c.search_codes).max(1) as f64;
    Ok(CodeSearch {
        codes: c.search_codes,
        layouts: n,
        mean_subgoals: sum_sub as f64 / all,
        best_subgoals: best_sub.iter().sum::<usize>() as f64 / n as f64,
        mean_success: sum_win as f64 / all,
        best_success: best_win.iter().filter(|&&w| w).count() as f64 / n as f64,
    })
}

/// The decoded centroid code of each episode's true subgoal, applied at the metacontroller's layer.
struct CentroidSwitching<'a> {
    meta: &'a Steering,
    factors: Vec<(Vec<f32>, Vec<f32>)>,
    scratch: RowScratch,
}

impl Intervention for CentroidSwitching<'_> {
    fn layer(&self) -> usize {
        self.meta.spec.layer
    }

    fn reset(&mut self, _batch: usize) {}

    fn apply(&mut self, env: &dyn Environment, e: &mut [f32], width: usize) {
        for (i, row) in e.chunks_mut(width).enumerate() {
            if let Some((up, down)) = self.factors.get(env.subgoal(i) as usize) {
                self.meta.control_rows(up, down, &mut self.scratch, row);
            }
        }
    }
}
