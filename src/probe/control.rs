//! Supervised controllers: the causal-intervention test (PAPER.md §4.2, Eq. 1, Fig. 4, App. C.3,
//! Table A7). One low-rank linear controller per subgoal g, ê_{t,l} = e_{t,l} + U_g e_{t,l} with
//! U_g = up_g · down_g of rank r, is trained on D* with the base model frozen, the controller of
//! step t chosen by the ground-truth label g_t. App. C.3 phrases this as the metacontroller with
//! β ≡ 1 and z = onehot(g): a linear decoder of a one-hot code selects one factor pair, which is
//! what this is. Then, on the post-training task, the controllers are switched in ground-truth
//! order (the env's current subgoal) and success is measured per controlled layer.
//!
//! `up_g` starts at zero, so training starts from the unmodified base model.

use super::SUBGOALS;
use crate::config::Config;
use crate::data::Dataset;
use crate::data::batch::{Sampler, SeqBatch};
use crate::env::Environment;
use crate::eval::{RolloutSpec, RolloutStats, rollout};
use crate::model::BaseModel;
use crate::model::policy::{Intervention, ModelPolicy};
use crate::nn::LowRank;
use crate::tensor::{AdamW, Init, Tape, Var};
use anyhow::{Result, bail};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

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
        let controllers = (0..SUBGOALS)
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
    /// The post-training task with controllers switched in ground-truth order.
    pub post: RolloutStats,
}

/// What the control stage reports.
#[derive(Clone, Debug, Serialize)]
pub struct ControlReport {
    pub layers: Vec<LayerControl>,
    /// The uncontrolled base model on the post-training task, for comparison.
    pub uncontrolled_post: RolloutStats,
}

/// Trains controllers at each layer of `control.layers` (L/2 when empty) on D* and measures them.
pub fn run(config: &Config, base: &BaseModel, data: &Dataset) -> Result<ControlReport> {
    let c = &config.control;
    let layers = if c.layers.is_empty() {
        vec![base.layers() / 2]
    } else {
        c.layers.clone()
    };
    let spec = RolloutSpec {
        input: base.input.clone(),
        tasks: vec![base.input.rules.post_task()],
        task_agnostic: false,
        episodes: c.eval_episodes,
        batch: 256,
        seed: crate::seed::derive(c.seed, &[3]),
    };
    let uncontrolled_post = rollout(
        &spec,
        &mut ModelPolicy::new(base, config.base.greedy, spec.seed),
    )?;
    let mut out = Vec::new();
    for layer in layers {
        let mut model = base.clone();
        let ctrl = SubgoalControllers::attach(
            &mut model,
            layer,
            c.rank,
            crate::seed::derive(c.seed, &[layer as u64]),
        )?;
        let start = std::time::Instant::now();
        let final_nll = train(config, &mut model, &ctrl, data)?;
        let train_seconds = start.elapsed().as_secs_f64();
        let mut switching = GroundTruthSwitching {
            controllers: &ctrl,
            model: &model,
        };
        let mut policy = ModelPolicy::new(&model, config.base.greedy, spec.seed)
            .with_intervention(&mut switching);
        let post = rollout(&spec, &mut policy)?;
        out.push(LayerControl {
            layer,
            final_nll,
            train_seconds,
            train_steps_per_s: c.steps as f64 / train_seconds,
            post,
        });
    }
    Ok(ControlReport {
        layers: out,
        uncontrolled_post,
    })
}

/// Fits the controllers by action cross-entropy on D* through the frozen upper blocks;
/// returns the last batch's NLL.
pub fn train(
    config: &Config,
    model: &mut BaseModel,
    ctrl: &SubgoalControllers,
    data: &Dataset,
) -> Result<f32> {
    let c = &config.control;
    let mut adam = AdamW::new(c.lr as f32, c.weight_decay as f32);
    let mut sampler = Sampler::new(
        (0..data.trajectories.len()).collect(),
        crate::seed::derive(c.seed, &[4]),
    );
    let pb = crate::progress::bar(c.steps as u64, &format!("control l={}", ctrl.layer));
    let mut nll = f32::NAN;
    for step in 0..c.steps {
        let batch = SeqBatch::new(data, &sampler.next_indices(c.batch), &model.input);
        let grads = {
            let mut t = Tape::new(&model.store);
            let x = model.inputs(&mut t, &batch);
            let logits = model.forward_with(&mut t, x, ctrl.layer, |t, e| {
                ctrl.apply(t, e, &batch.subgoals)
            });
            let (loss, parts) = model.loss(&mut t, logits, &batch);
            nll = parts.action_nll;
            if !nll.is_finite() {
                bail!("controller training diverged: the loss is {nll} at step {step}");
            }
            t.backward(loss)?
        };
        adam.step(&mut model.store, &grads);
        pb.inc(1);
        pb.set_message(format!("nll {nll:.3}"));
    }
    pb.finish_and_clear();
    Ok(nll)
}

/// The `control` stage: controllers for the base in `base_dir`, trained on
/// `data_dir/Dstar.mcap`, measured on the post-training task; written to `out/summary.json`.
pub fn run_stage(
    config: &Config,
    base_dir: &std::path::Path,
    data_dir: &std::path::Path,
    out: &std::path::Path,
) -> Result<ControlReport> {
    let (model, data) = super::load_inputs(config, base_dir, data_dir)?;
    let report = run(config, &model, &data)?;
    crate::model::train::write_summary(out, &report)?;
    Ok(report)
}
