//! The base model trained at the `ci` preset learns the task structure: its task-agnostic success
//! on the pretraining tasks is far above a random policy's (issue: base model; PAPER.md §3).
//! Trains for real (about 4 minutes on 2 cores).

use tempo::config::{Config, Preset};
use tempo::data::{self, Kind};
use tempo::env::tasks::TaskSet;
use tempo::eval::{RandomPolicy, RolloutSpec, rollout};

#[test]
fn ci_base_model_beats_random_play_by_far() {
    let config = Config::preset(Preset::Ci);
    let d = data::generate(&config, Kind::D).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (model, summary) = tempo::model::train::train(&config, &d, dir.path()).unwrap();
    let tasks = TaskSet::parse(&config.data.tasks, config.env.colours)
        .unwrap()
        .tasks;
    let base = tempo::model::stage::measure(&config, &model, tasks.clone(), true, 7).unwrap();
    let spec = RolloutSpec {
        env: config.env.clone(),
        tasks,
        task_agnostic: true,
        episodes: config.base.eval_episodes,
        batch: 256,
        seed: 7,
        encoding: config.base.obs,
        prev_action: config.base.prev_action,
    };
    let random = rollout(&spec, &mut RandomPolicy::new(7)).unwrap();
    println!(
        "ci base: val acc {:.3}, task-agnostic success {:.3} (random {:.3})",
        summary.val_acc, base.success_rate, random.success_rate
    );
    assert!(
        random.success_rate < 0.02,
        "random play: {}",
        random.success_rate
    );
    assert!(
        base.success_rate >= 0.1,
        "the ci base model succeeds task-agnostically: {}",
        base.success_rate
    );
    assert!(
        summary.val_acc > 0.7,
        "held-out action accuracy {}",
        summary.val_acc
    );
}
