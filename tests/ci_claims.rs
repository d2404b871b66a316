//! The paper's claims that hold at the `ci` preset, checked on models trained for real (about
//! 4 minutes on 2 cores): the base model learns the task structure (task-agnostic success far
//! above random play; docs/paper.md, "Base model"), its residual stream encodes the subgoal best
//! past the input embedding (Fig. 3), and a metacontroller on the frozen base discovers switches
//! aligned with the ground-truth subgoal changes (Fig. 6/A3).

use tempo::Config;
use tempo::config::Preset;
use tempo::data::Kind;
use tempo::data::batch::split;
use tempo::eval::{RandomPolicy, RolloutSpec, rollout};
use tempo::job::JobContext;
use tempo::stages::meta::metrics::evaluate;
use tempo::stages::meta::train::{MetaModel, train};

#[test]
fn ci_models_reproduce_the_paper_claims() {
    let config = Config::preset(Preset::Ci);
    let d = tempo::stages::data::generate(&config, Kind::D).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let job = JobContext::detached(dir.path());
    let (model, summary) = tempo::stages::base::train::train(&config, &d, &job).unwrap();
    let val_acc = summary.val_acc.expect("discrete actions have an accuracy");

    // Base model: task-agnostic success on the pretraining tasks, against random play.
    let tasks = config.env.rules().tasks(&config.data.tasks).unwrap();
    let base = tempo::stages::base::measure(&config, &model, tasks.clone(), true).unwrap();
    let spec = RolloutSpec {
        input: model.input.clone(),
        tasks,
        task_agnostic: true,
        episodes: config.base.eval_episodes,
        batch: 256,
        seed: 7,
    };
    let random = rollout(&spec, &mut RandomPolicy::new(7)).unwrap();
    println!(
        "ci base: val acc {:.3}, task-agnostic success {:.3} (random {:.3})",
        val_acc, base.success_rate, random.success_rate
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
    assert!(val_acc > 0.7, "held-out action accuracy {}", val_acc);

    // Probes (Fig. 3): the subgoal is decodable above chance, better past the embedding.
    let dstar = tempo::stages::data::generate(&config, Kind::DStar).unwrap();
    let probes = tempo::stages::probe::run(&config, &model, &dstar, &job).unwrap();
    let acc: Vec<f32> = probes.layers.iter().map(|l| l.val_acc).collect();
    println!("ci probes per layer: {acc:?} (chance {})", probes.chance);
    let best_upper = acc[1..].iter().cloned().fold(0.0, f32::max);
    assert!(best_upper > probes.chance + 0.1, "probe accuracies {acc:?}");
    assert!(best_upper > acc[0] + 0.05, "probe accuracies {acc:?}");

    // Metacontroller (Fig. A3): sparse switches at the true subgoal changes, frozen base.
    let mut meta = MetaModel::new(&config, model).unwrap();
    let (train_idx, val_idx) = split(
        dstar.trajectories.len(),
        config.meta.val_fraction,
        config.meta.seed,
    );
    train(&config, &mut meta, &dstar, train_idx, None, &job).unwrap();
    let (m, _) = evaluate(&config, &meta, &dstar, &val_idx);
    println!(
        "ci metacontroller (α = {}): switches/trajectory {:.2} (true changes {:.2} + the first \
         step), precision {:.3}, recall {:.3}, F1 {:.3}, rate {:.3}, distortion {:.3}",
        config.meta.kl_weight,
        m.switches_per_trajectory,
        m.true_switches_per_trajectory,
        m.precision,
        m.recall,
        m.f1,
        m.rate,
        m.distortion
    );
    assert!(m.f1 >= 0.6, "boundary F1 {}", m.f1);
    assert!(
        m.switches_per_trajectory < m.true_switches_per_trajectory + 2.0,
        "sparse: {} switches per trajectory",
        m.switches_per_trajectory
    );
}
