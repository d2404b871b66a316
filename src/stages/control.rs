//! The `control` stage: supervised controllers, the causal-intervention test (docs/paper.md,
//! "Supervised controllers"; Eq. 1, Fig. 4, App. C.3, Table A7). One low-rank linear controller
//! per subgoal g, ê_{t,l} = e_{t,l} + U_g e_{t,l} with U_g = up_g · down_g of rank r, is trained on
//! D* with the base model frozen, the controller of step t chosen by the ground-truth label g_t.
//! App. C.3 phrases this as the metacontroller with β ≡ 1 and z = onehot(g): a linear decoder of a
//! one-hot code selects one factor pair, which is what this is. Then, on the post-training task,
//! the controllers are switched in ground-truth order (the env's current subgoal) and success is
//! measured per controlled layer (`control.task` picks another task).
//!
//! `up_g` starts at zero, so training starts from the unmodified base model. Each layer's fit
//! checkpoints in `layer-L/` of the run folder, so an interrupted stage resumes where it stopped.

use super::base::policy::{Intervention, ModelPolicy};
use super::base::train::Imitation;
use super::base::{self, BaseModel};
use super::{Config, Metrics, Stage, metrics};
use crate::config::{ConfigError, Preset, Section};
use crate::data::Dataset;
use crate::data::batch::{Minibatches, SeqBatch};
use crate::env::Environment;
use crate::eval::{RolloutSpec, RolloutStats, rollout};
use crate::job::JobContext;
use crate::nn::LowRank;
use crate::seed::Stream;
use crate::tensor::{Init, Tape, Var};
use crate::train::{Schedule, fit};
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

crate::section! {
    /// Supervised low-rank controllers, one per subgoal (App. C.3, Table A7).
    pub struct ControlConfig {
        /// Rank of each controller U = up · down.
        #[range = at_least(1)]
        pub rank: usize,
        /// Controlled layers (after block l; 0 = the embedding). Empty: L/2 only.
        pub layers: Vec<usize>,
        /// Optimiser steps per layer.
        #[range = at_least(1)]
        pub steps: usize,
        /// Trajectories per batch.
        #[range = at_least(1)]
        pub batch: usize,
        /// AdamW learning rate (constant).
        #[range = open(0.0, 1.0)]
        pub lr: f64,
        /// AdamW decoupled weight decay.
        #[range = closed(0.0, 100.0)]
        pub weight_decay: f64,
        /// The task the controllers are switched through: `post` (the paper's post-training task,
        /// 0-1-2-3-4-5-6-7-0-1-2-3 on the grid) or colours such as `0-1-4-5`.
        #[since = "post".to_string()]
        pub task: String,
        /// Episodes of that task per evaluation.
        #[range = at_least(1)]
        pub eval_episodes: usize,
        /// How those rollouts (controlled and uncontrolled) pick each action: `base` as
        /// `base.greedy` says, `greedy` the arg max, `sampled` a draw from the policy.
        #[since = Actions::Base]
        pub actions: Actions,
        /// Seed of the controllers' initialisation, batches and rollouts.
        #[range = at_least(0)]
        pub seed: u64,
    }
}

impl Section for ControlConfig {
    fn preset(preset: Preset) -> Self {
        let paper = ControlConfig {
            rank: 16,            // Table A7: low-rank (16) linear controller
            layers: vec![],      // Table A7: L/2
            steps: 3200,         // Table A7
            batch: 512,          // Table A7
            lr: 1e-3,            // Table A7
            weight_decay: 0.03,  // Table A7
            task: "post".into(), // Fig. 4: the post-training task
            eval_episodes: 1000,
            actions: Actions::Base, // the paper does not say; its internal RL samples (Alg. 1)
            seed: 0,
        };
        // Table A7's 3,200 steps at 1/8 of its batch, which beat fewer steps and a higher lr
        // (docs/presets.md).
        let cpu = ControlConfig {
            batch: 64,
            eval_episodes: 500,
            ..paper.clone()
        };
        match preset {
            Preset::Paper => paper,
            Preset::Cpu => cpu,
            Preset::Ci => ControlConfig {
                steps: 500,
                eval_episodes: 200,
                ..cpu
            },
        }
    }
}

/// How the post-task rollouts pick actions (`control.actions`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Actions {
    /// As the base model's own rollouts (`base.greedy`).
    Base,
    /// The arg max of the controlled policy.
    Greedy,
    /// A draw from the controlled policy (seeded by `control.seed`).
    Sampled,
}

impl Actions {
    /// Whether the rollouts take the arg max, given the base section's `greedy`.
    pub fn greedy(self, base_greedy: bool) -> bool {
        match self {
            Actions::Base => base_greedy,
            Actions::Greedy => true,
            Actions::Sampled => false,
        }
    }
}

/// Layer `l`'s controllers' initial weights.
pub const INIT: Stream = Stream::new("control", "init");
/// The order of the training batches (the same at every layer).
pub const BATCHES: Stream = Stream::new("control", "batches");
/// The episodes of the post-training rollouts (the same for every layer and the uncontrolled base).
pub const ROLLOUT_EPISODES: Stream = Stream::new("control", "rollout episodes");
/// The actions sampled in those rollouts (unless greedy).
pub const ROLLOUT_ACTIONS: Stream = Stream::new("control", "rollout actions");
/// The stage's streams.
pub const STREAMS: &[Stream] = &[INIT, BATCHES, ROLLOUT_EPISODES, ROLLOUT_ACTIONS];

/// `control`: supervised per-subgoal controllers.
pub struct ControlStage;

impl Stage for ControlStage {
    fn name(&self) -> &'static str {
        "control"
    }

    fn about(&self) -> &'static str {
        "Supervised per-subgoal controllers at chosen layers, switched in ground-truth order on \
         the post-training task (Fig. 4)"
    }

    fn inputs(&self) -> &'static [&'static str] {
        &["data", "base"]
    }

    fn streams(&self) -> &'static [Stream] {
        STREAMS
    }

    fn check(&self, config: &Config) -> Result<(), ConfigError> {
        super::one_task(
            config.env.rules().as_ref(),
            "control.task",
            &config.control.task,
        )?;
        config
            .control
            .layers
            .iter()
            .try_for_each(|&l| super::layer_exists("control.layers", l, config))
    }

    fn memory(&self, config: &Config) -> Option<crate::stages::Memory> {
        Some(crate::stages::Memory::transformer(
            "control.batch",
            config.control.batch,
            config,
        ))
    }

    fn run(&self, config: &Config, job: &JobContext) -> Result<Metrics> {
        let (model, data) = base::load_with_dstar(config, job)?;
        metrics(&run(config, &model, &data, job)?)
    }
}

/// One controller per subgoal at one layer, living in the base model's parameter store.
#[derive(Clone, Debug)]
pub struct SubgoalControllers {
    pub layer: usize,
    controllers: Vec<LowRank>,
    width: usize,
}

impl SubgoalControllers {
    /// Adds `control.{g}.down.weight [r, d]` and `control.{g}.up.weight [d, r]` (zero) to the
    /// model's store and freezes everything else in it.
    pub fn attach(model: &mut BaseModel, layer: usize, rank: usize, seed: u64) -> Result<Self> {
        let w = model.width();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (id, p) in model
            .store
            .iter()
            .map(|(id, p)| (id, p.name.clone()))
            .collect::<Vec<_>>()
        {
            model.store.set_frozen(id, !p.starts_with("control."));
        }
        let controllers = (0..model.input.rules.subgoals())
            .map(|g| {
                LowRank::new(
                    &mut model.store,
                    &format!("control.{g}"),
                    [w, rank],
                    [Init::fan_in(1.0), Init::Constant(0.0)],
                    &mut rng,
                )
            })
            .collect::<Result<_, _>>()?;
        Ok(SubgoalControllers {
            layer,
            controllers,
            width: w,
        })
    }

    /// ê = e + Σ_g [g_t = g] · up_g(down_g e) on the tape, for `e [B, T, d]` and labels `[B·T]`.
    pub fn apply(&self, t: &mut Tape, e: Var, labels: &[u8]) -> Var {
        let shape = t.shape(e);
        let mut out = e;
        for (g, c) in self.controllers.iter().enumerate() {
            let mask: Vec<f32> = labels
                .iter()
                .flat_map(|&l| std::iter::repeat_n((l as usize == g) as u8 as f32, self.width))
                .collect();
            let u = c.delta(t, e);
            let m = t.input(&mask, shape);
            let u = t.mul(u, m);
            out = t.add(out, u);
        }
        out
    }
}

/// The trained controllers applied in rollouts, switched by the env's ground-truth subgoal.
struct GroundTruthSwitching<'a> {
    controllers: &'a SubgoalControllers,
    model: &'a BaseModel,
}

impl Intervention for GroundTruthSwitching<'_> {
    fn layer(&self) -> usize {
        self.controllers.layer
    }
    fn reset(&mut self, _batch: usize) {}
    fn apply(&mut self, env: &dyn Environment, e: &mut [f32], width: usize) {
        for (i, row) in e.chunks_mut(width).enumerate() {
            let g = env.subgoal(i) as usize;
            self.controllers.controllers[g].apply_row(&self.model.store, row);
        }
    }
}

/// Results at one controlled layer.
#[derive(Clone, Debug, Serialize)]
pub struct LayerControl {
    pub layer: usize,
    pub final_nll: f32,
    /// Wall time of the controller training and its training steps per second.
    pub train_seconds: f64,
    pub train_steps_per_s: f64,
    /// `control.task` with controllers switched in ground-truth order.
    pub post: RolloutStats,
}

/// What the control stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct ControlReport {
    /// The evaluation task's colours (`control.task`).
    pub task: Vec<u8>,
    pub layers: Vec<LayerControl>,
    /// The uncontrolled base model on that task, for comparison.
    pub uncontrolled_post: RolloutStats,
}

/// Trains controllers at each layer of `control.layers` (L/2 when empty) on D* and measures them.
pub fn run(
    config: &Config,
    base: &BaseModel,
    data: &Dataset,
    job: &JobContext,
) -> Result<ControlReport> {
    let c = &config.control;
    let task = super::one_task(base.input.rules.as_ref(), "control.task", &c.task)?;
    let layers = if c.layers.is_empty() {
        vec![base.layers() / 2]
    } else {
        c.layers.clone()
    };
    let spec = RolloutSpec {
        input: base.input.clone(),
        tasks: vec![task.clone()],
        task_agnostic: false,
        episodes: c.eval_episodes,
        batch: 256,
        seed: ROLLOUT_EPISODES.seed(c.seed, &[]),
    };
    let actions = ROLLOUT_ACTIONS.seed(c.seed, &[]);
    let greedy = c.actions.greedy(config.base.greedy);
    let uncontrolled_post = rollout(&spec, &mut ModelPolicy::new(base, greedy, actions))?;
    let mut out = Vec::new();
    for layer in layers {
        let mut model = base.clone();
        let ctrl = SubgoalControllers::attach(
            &mut model,
            layer,
            c.rank,
            INIT.seed(c.seed, &[layer as u64]),
        )?;
        let done = train(config, &mut model, &ctrl, data, job)?;
        let mut switching = GroundTruthSwitching {
            controllers: &ctrl,
            model: &model,
        };
        let mut policy =
            ModelPolicy::new(&model, greedy, actions).with_intervention(&mut switching);
        let post = rollout(&spec, &mut policy)?;
        out.push(LayerControl {
            layer,
            final_nll: done.last("nll"),
            train_seconds: done.seconds,
            train_steps_per_s: done.steps_per_s,
            post,
        });
    }
    Ok(ControlReport {
        task,
        layers: out,
        uncontrolled_post,
    })
}

/// Fits the controllers of one layer in `layer-L/` of the job's folder (resuming there).
pub fn train(
    config: &Config,
    model: &mut BaseModel,
    ctrl: &SubgoalControllers,
    data: &Dataset,
    job: &JobContext,
) -> Result<crate::train::Fit> {
    let c = &config.control;
    let batches = Minibatches::new(
        data,
        model.input.clone(),
        (0..data.trajectories.len()).collect(),
        c.batch,
        BATCHES.seed(c.seed, &[]),
    );
    // Action cross-entropy on D* through the frozen upper blocks, each step's controller chosen
    // by its ground-truth subgoal.
    let steered = |m: &BaseModel, t: &mut Tape, b: &SeqBatch| {
        let x = m.inputs(t, b);
        m.forward_with(t, x, ctrl.layer, |t, e| ctrl.apply(t, e, &b.subgoals))
    };
    let mut objective = Imitation::new(batches, steered, vec![]);
    let schedule = Schedule {
        log_every: LOG_EVERY,
        diverged_hint: "lower control.lr",
        ..Schedule::new(
            format!("control l={}", ctrl.layer),
            c.steps,
            c.lr,
            c.weight_decay,
        )
    };
    let dir = job.dir.join(format!("layer-{}", ctrl.layer));
    fit(model, &mut objective, &schedule, Some(&dir), job)
}

/// Steps between the metrics lines and checkpoints of a controller fit.
const LOG_EVERY: usize = 100;
