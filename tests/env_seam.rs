//! The environment interface admits more than the grid: a toy environment with one continuous
//! action (a point on a line that must reach the right end) runs through the base model's
//! Gaussian action head, the one training loop and the evaluation rollouts unchanged.

use rand_chacha::ChaCha8Rng;
use std::any::Any;
use std::sync::Arc;
use tempo::Config;
use tempo::config::Preset;
use tempo::data::batch::{ActionTargets, SeqBatch};
use tempo::env::{
    ActionSpace, Actions, Environment, Episodes, LayoutStats, ObsEncoding, Policy, Rules, Status,
    StepInfo, Task, Trajectory,
};
use tempo::eval::{RandomPolicy, RolloutSpec, rollout};
use tempo::job::JobContext;
use tempo::stages::base::BaseModel;
use tempo::stages::base::policy::ModelPolicy;
use tempo::tensor::{Tape, Var};
use tempo::train::{Objective, Scalars, Schedule, Trainable, fit};

/// A point at x = 0 on [−1, 1]; each step moves it by half the action, clipped to ±0.5. Reaching
/// x ≥ 0.9 succeeds, x ≤ −0.9 fails (`left_edge`), 10 steps truncate.
#[derive(Debug)]
struct Line;

struct LineEnv {
    x: Vec<f32>,
    t: Vec<usize>,
    status: Vec<Status>,
    infos: Vec<StepInfo>,
}

impl Rules for Line {
    fn obs_dim(&self, _: ObsEncoding) -> usize {
        1
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous(1)
    }
    fn subgoals(&self) -> usize {
        1
    }
    fn max_steps(&self) -> usize {
        10
    }
    fn next_obs_classes(&self) -> usize {
        0
    }
    fn failure_kinds(&self) -> &'static [&'static str] {
        &["left_edge"]
    }
    fn tasks(&self, _: &str) -> Result<Vec<Task>, String> {
        Ok(vec![vec![0]])
    }
    fn post_task(&self) -> Task {
        vec![0]
    }
    fn subgoal_labels(&self, _: &[u8]) -> Vec<u8> {
        vec![0]
    }
    fn make(&self, e: &Episodes) -> anyhow::Result<Box<dyn Environment>> {
        Ok(Box::new(LineEnv {
            x: vec![0.0; e.batch],
            t: vec![0; e.batch],
            status: vec![Status::Running; e.batch],
            infos: vec![StepInfo::default(); e.batch],
        }))
    }
    fn expert(&self, _: f64, _: u64) -> Box<dyn Policy> {
        unimplemented!("the line has no expert")
    }
    fn demonstrate(
        &self,
        _: &Task,
        _: u16,
        _: f64,
        _: &mut ChaCha8Rng,
        _: &mut LayoutStats,
    ) -> anyhow::Result<Trajectory> {
        anyhow::bail!("the line records no datasets")
    }
    fn write_obs(&self, _: &Trajectory, _: usize, _: ObsEncoding, _: &mut [f32]) {
        unimplemented!("the line records no datasets")
    }
    fn next_obs_class(&self, _: &Trajectory, _: usize) -> usize {
        0
    }
    fn check(&self, _: &Trajectory) -> Result<(), String> {
        Ok(())
    }
    fn episode_text(&self, _: Task, _: u64, _: f64) -> anyhow::Result<String> {
        Ok(String::new())
    }
}

impl Environment for LineEnv {
    fn batch(&self) -> usize {
        self.x.len()
    }
    fn obs_dim(&self) -> usize {
        1
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous(1)
    }
    fn reset(&mut self) -> anyhow::Result<()> {
        self.x.fill(0.0);
        self.t.fill(0);
        self.status.fill(Status::Running);
        Ok(())
    }
    fn reset_done(&mut self) -> anyhow::Result<usize> {
        Ok(0)
    }
    #[allow(clippy::needless_range_loop)] // every per-slot vector is indexed by the slot
    fn step(&mut self, actions: &Actions) -> &[StepInfo] {
        let Actions::Continuous { values, .. } = actions else {
            panic!("the line's actions are continuous")
        };
        for i in 0..self.x.len() {
            if self.status[i] != Status::Running {
                self.infos[i] = StepInfo {
                    done: true,
                    ..StepInfo::default()
                };
                continue;
            }
            self.x[i] += 0.5 * values[i].clamp(-0.5, 0.5);
            self.t[i] += 1;
            self.status[i] = if self.x[i] >= 0.9 {
                Status::Success
            } else if self.x[i] <= -0.9 {
                Status::Failed("left_edge")
            } else if self.t[i] >= 10 {
                Status::Truncated
            } else {
                Status::Running
            };
            self.infos[i] = StepInfo {
                reward: (self.status[i] == Status::Success) as u8 as f32,
                done: self.status[i] != Status::Running,
                success: self.status[i] == Status::Success,
                truncated: self.status[i] == Status::Truncated,
                subgoal: 0,
                subgoal_completed: self.status[i] == Status::Success,
            };
        }
        &self.infos
    }
    fn write_obs(&self, slot: usize, out: &mut [f32]) {
        out[0] = self.x[slot];
    }
    fn status(&self, slot: usize) -> Status {
        self.status[slot]
    }
    fn steps(&self, slot: usize) -> usize {
        self.t[slot]
    }
    fn subgoal(&self, _: usize) -> u8 {
        0
    }
    fn subgoal_progress(&self, slot: usize) -> Vec<(u8, bool)> {
        vec![(0, self.status[slot] == Status::Success)]
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

/// One fixed batch of 4 episodes × 5 steps whose every action is `target`.
struct Imitate {
    batch: SeqBatch,
}

impl Objective<BaseModel> for Imitate {
    type Batch = ();
    fn batch(&mut self, _: &BaseModel, _: usize) -> anyhow::Result<()> {
        Ok(())
    }
    fn skip(&mut self, _: usize) {}
    fn loss(&self, model: &BaseModel, t: &mut Tape, _: &(), _: usize) -> (Var, Scalars) {
        let x = model.inputs(t, &self.batch);
        let logits = model.forward(t, x);
        let (loss, parts) = model.loss(t, logits, &self.batch);
        assert_eq!(
            parts.action_acc, None,
            "continuous actions have no accuracy"
        );
        (loss, vec![("nll", parts.action_nll)])
    }
}

fn model() -> BaseModel {
    let mut cfg = Config::preset(Preset::Ci).base;
    (cfg.layers, cfg.width, cfg.heads, cfg.mlp) = (1, 8, 1, 8);
    (cfg.obs, cfg.prev_action) = (ObsEncoding::Paper, true);
    BaseModel::for_rules(Arc::new(Line), &cfg).unwrap()
}

#[test]
fn a_continuous_action_environment_trains_and_rolls_out_through_the_same_code() {
    let mut m = model();
    assert_eq!(m.input.dim(), 2, "the observation and the previous action");
    assert_eq!(m.net.cfg.classes, 2, "a mean and a log-variance");
    let (b, steps, target) = (4, 5, 0.3f32);
    let inputs: Vec<f32> = (0..b * steps)
        .flat_map(|i| {
            [
                0.1 * (i % steps) as f32,
                if i % steps > 0 { target } else { 0.0 },
            ]
        })
        .collect();
    let mut objective = Imitate {
        batch: SeqBatch {
            batch: b,
            steps,
            input_dim: 2,
            inputs,
            actions: ActionTargets::Vectors {
                dim: 1,
                values: vec![target; b * steps],
            },
            mask: vec![1.0; b * steps],
            next_obs: vec![0; b * steps],
            subgoals: vec![0; b * steps],
            switches: vec![false; b * steps],
        },
    };
    let schedule = Schedule {
        grad_clip: 1.0,
        ..Schedule::new("line", 500, 3e-3, 0.0)
    };
    let nll = |m: &BaseModel, o: &Imitate| {
        let mut t = Tape::new(m.store());
        o.loss(m, &mut t, &(), 0).1[0].1
    };
    let before = nll(&m, &objective);
    let job = JobContext::detached(std::path::Path::new("line"));
    fit(&mut m, &mut objective, &schedule, None, &job).unwrap();
    let after = nll(&m, &objective);
    assert!(after < before - 1.0, "Gaussian NLL {before} → {after}");

    // The head's mean learned the demonstrated action.
    let mean = {
        let mut t = Tape::new(m.store());
        let x = m.inputs(&mut t, &objective.batch);
        let logits = m.forward(&mut t, x);
        let v = t.value(logits);
        (0..b * steps).map(|i| v[2 * i]).sum::<f32>() / (b * steps) as f32
    };
    assert!((mean - target).abs() < 0.05, "mean action {mean}");
    // Greedy, that mean walks the point right by ≈ 0.15 a step: 0.9 in 6 or 7 of 10 steps.
    let spec = RolloutSpec {
        input: m.input.clone(),
        tasks: vec![vec![0]],
        task_agnostic: false,
        episodes: 20,
        batch: 8,
        seed: 0,
    };
    let greedy = rollout(&spec, &mut ModelPolicy::new(&m, true, 0)).unwrap();
    assert_eq!(greedy.success_rate, 1.0, "{greedy:?}");
    assert!((6.0..=7.0).contains(&greedy.mean_length), "{greedy:?}");
    let random = rollout(&spec, &mut RandomPolicy::new(1)).unwrap();
    assert!(
        random.failure_rates.contains_key("left_edge_rate"),
        "{random:?}"
    );
    let total = random.success_rate + random.failure_rate("left_edge") + random.truncated_rate;
    assert!((total - 1.0).abs() < 1e-12);
}
