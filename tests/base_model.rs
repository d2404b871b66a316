//! The base model: residual-stream access equivalences, checkpoints, and a named NaN error.

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tempo::Config;
use tempo::config::Preset;
use tempo::data::Kind;
use tempo::data::batch::{Minibatches, SeqBatch};
use tempo::env::ObsEncoding;
use tempo::job::JobContext;
use tempo::stages::base::BaseModel;
use tempo::stages::base::train::{Imitation, plain};
use tempo::tensor::Tape;

fn config() -> Config {
    let mut c = Config::preset(Preset::Ci);
    c.data.episodes_per_task = 3;
    c.base.layers = 3;
    c.base.width = 16;
    c.base.mlp = 32;
    c.base.heads = 2;
    c.base.obs_weight = 0.01;
    c
}

/// A fixed random linear map of the residual stream, as a stand-in for any controller.
fn random_map(width: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..width * width)
        .map(|_| rng.random_range(-0.3..0.3))
        .collect()
}

fn apply_map(m: &[f32], e: &mut [f32], width: usize) {
    for row in e.chunks_mut(width) {
        let old = row.to_vec();
        for (i, r) in row.iter_mut().enumerate() {
            *r += (0..width).map(|j| m[i * width + j] * old[j]).sum::<f32>();
        }
    }
}

#[test]
fn incremental_stepping_equals_the_full_forward_at_every_split() {
    for obs in [ObsEncoding::Paper, ObsEncoding::Egocentric] {
        let mut cfg = config();
        cfg.base.obs = obs;
        let d = tempo::stages::data::generate(&cfg, Kind::DStar).unwrap();
        let model = BaseModel::new(&cfg.env, &cfg.base).unwrap();
        let idx: Vec<usize> = (0..5).collect();
        let batch = SeqBatch::new(&d, &idx, &model.input);
        let (b, s, w) = (batch.batch, batch.steps, model.width());
        let classes = model.net.cfg.classes;
        let map = random_map(w, 1);
        for layer in 0..=model.layers() {
            let mut t = Tape::new(&model.store);
            t.set_grad_enabled(false);
            let x = model.inputs(&mut t, &batch);
            let logits = model.forward_with(&mut t, x, layer, |t, e| {
                let mut v = t.value(e).to_vec();
                apply_map(&map, &mut v, w);
                t.input(&v, [b, s, w])
            });
            let full = t.value(logits).to_vec();
            let mut st = model.net.begin(b);
            let mut e = vec![0.0; b * w];
            let mut out = vec![0.0; b * classes];
            let dim = batch.input_dim;
            let mut worst = 0.0f32;
            for step in 0..s {
                let x: Vec<f32> = (0..b)
                    .flat_map(|i| {
                        batch.inputs[(i * s + step) * dim..(i * s + step + 1) * dim].to_vec()
                    })
                    .collect();
                model.net.step_embed(&model.store, &st, &x, &mut e);
                model
                    .net
                    .step_blocks(&model.store, &mut st, &mut e, 0, layer);
                apply_map(&map, &mut e, w);
                model
                    .net
                    .step_blocks(&model.store, &mut st, &mut e, layer, model.layers());
                model.net.step_head(&model.store, &mut st, &e, &mut out);
                for i in 0..b {
                    let f = &full[(i * s + step) * classes..(i * s + step + 1) * classes];
                    for (a, c) in f.iter().zip(&out[i * classes..(i + 1) * classes]) {
                        worst = worst.max((a - c).abs());
                    }
                }
            }
            assert!(
                worst <= 1e-4,
                "{obs:?} split at layer {layer}: max |Δ| = {worst}"
            );
        }
    }
}

#[test]
fn an_identity_intervention_leaves_the_outputs_unchanged() {
    let cfg = config();
    let d = tempo::stages::data::generate(&cfg, Kind::DStar).unwrap();
    let model = BaseModel::new(&cfg.env, &cfg.base).unwrap();
    let batch = SeqBatch::new(&d, &[0, 1, 2], &model.input);
    let run = |layer: Option<usize>| {
        let mut t = Tape::new(&model.store);
        let x = model.inputs(&mut t, &batch);
        let y = match layer {
            Some(l) => model.forward_with(&mut t, x, l, |t, e| {
                let zero = t.input(&vec![0.0; t.shape(e).numel()], t.shape(e));
                t.add(e, zero)
            }),
            None => model.forward(&mut t, x),
        };
        t.value(y).to_vec()
    };
    let plain = run(None);
    // The model's forward is the transformer's own, which runs no intervention at all.
    let mut t = Tape::new(&model.store);
    let x = model.inputs(&mut t, &batch);
    let y = model.net.forward(&mut t, x);
    assert_eq!(t.value(y), &plain[..]);
    for l in 0..=model.layers() {
        assert_eq!(run(Some(l)), plain, "layer {l}");
    }
}

#[test]
fn saved_weights_reload_to_identical_outputs() {
    let cfg = config();
    let d = tempo::stages::data::generate(&cfg, Kind::DStar).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = tempo::stages::base::train::train(
        &small_training(&cfg, 3),
        &d,
        &JobContext::detached(dir.path()),
    )
    .unwrap();
    let path = dir.path().join("m.safetensors");
    model.save(&path).unwrap();
    let back = BaseModel::load(&cfg.env, &cfg.base, &path).unwrap();
    let batch = SeqBatch::new(&d, &[4, 5], &model.input);
    let out = |m: &BaseModel| {
        let mut t = Tape::new(&m.store);
        let x = m.inputs(&mut t, &batch);
        let y = m.forward(&mut t, x);
        t.value(y).to_vec()
    };
    assert_eq!(out(&model), out(&back));
    // A model of another shape refuses the file, naming the parameter.
    let mut other = cfg.base.clone();
    other.width = 32;
    other.mlp = 64;
    let err = BaseModel::load(&cfg.env, &other, &path).err().unwrap();
    assert!(format!("{err:#}").contains("shape"), "{err:#}");
}

fn small_training(cfg: &Config, steps: usize) -> Config {
    let mut c = cfg.clone();
    c.base.steps = steps;
    c.base.eval_every = 2;
    c.base.batch = 8;
    c.base.val_fraction = 0.1;
    c
}

#[test]
fn training_resumes_from_its_checkpoint_exactly() {
    let cfg = config();
    let d = tempo::stages::data::generate(&cfg, Kind::D).unwrap();
    let straight = tempfile::tempdir().unwrap();
    let (a, _) = tempo::stages::base::train::train(
        &small_training(&cfg, 6),
        &d,
        &JobContext::detached(straight.path()),
    )
    .unwrap();
    let resumed = tempfile::tempdir().unwrap();
    tempo::stages::base::train::train(
        &small_training(&cfg, 4),
        &d,
        &JobContext::detached(resumed.path()),
    )
    .unwrap();
    let (b, s) = tempo::stages::base::train::train(
        &small_training(&cfg, 6),
        &d,
        &JobContext::detached(resumed.path()),
    )
    .unwrap();
    assert_eq!(s.steps, 6);
    // Identical checkpoints: same weights (the best model) after 6 steps either way.
    let bytes =
        |p: &std::path::Path| std::fs::read(p.join("checkpoint/weights.safetensors")).unwrap();
    assert_eq!(bytes(straight.path()), bytes(resumed.path()));
    let w = |m: &BaseModel| tempo::tensor::io::to_bytes(&m.store).unwrap();
    assert_eq!(w(&a), w(&b));
    let lines = std::fs::read_to_string(resumed.path().join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 3, "validations at steps 2, 4, 6");
}

/// Trains the small base model `steps` steps on `d` in `dir` (resuming a checkpoint there).
fn train_in(
    cfg: &Config,
    d: &tempo::data::Dataset,
    steps: usize,
    dir: &std::path::Path,
) -> anyhow::Result<BaseModel> {
    let (model, _) = tempo::stages::base::train::train(
        &small_training(cfg, steps),
        d,
        &JobContext::detached(dir),
    )?;
    Ok(model)
}

#[test]
fn a_checkpoint_swap_killed_midway_resumes_from_the_old_checkpoint() {
    let cfg = config();
    let d = tempo::stages::data::generate(&cfg, Kind::D).unwrap();
    let train = |steps: usize, dir: &std::path::Path| train_in(&cfg, &d, steps, dir).unwrap();
    let (straight, resumed) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let a = train(6, straight.path());
    train(4, resumed.path());
    // Killed between moving the old checkpoint aside and the new one into place.
    let ckpt = resumed.path().join("checkpoint");
    std::fs::rename(&ckpt, resumed.path().join("checkpoint.old")).unwrap();
    std::fs::create_dir_all(&ckpt).unwrap();
    let b = train(6, resumed.path());
    let w = |m: &BaseModel| tempo::tensor::io::to_bytes(&m.store).unwrap();
    assert_eq!(w(&a), w(&b), "resumed from step 4, not from scratch");
    let lines = std::fs::read_to_string(resumed.path().join("metrics.jsonl")).unwrap();
    assert_eq!(
        lines.lines().count(),
        3,
        "the log kept its lines up to step 4"
    );
}

#[test]
fn a_damaged_checkpoint_is_refused_naming_the_file_and_tensor() {
    let cfg = config();
    let d = tempo::stages::data::generate(&cfg, Kind::D).unwrap();
    let train = |steps: usize, dir: &std::path::Path| train_in(&cfg, &d, steps, dir);
    // A truncated optimizer file: the error names it.
    let dir = tempfile::tempdir().unwrap();
    train(4, dir.path()).unwrap();
    let moments = dir.path().join("checkpoint/optimizer.safetensors");
    let bytes = std::fs::read(&moments).unwrap();
    std::fs::write(&moments, &bytes[..bytes.len() / 2]).unwrap();
    let err = format!("{:#}", train(6, dir.path()).err().expect("refused"));
    assert!(err.contains("checkpoint/optimizer.safetensors"), "{err}");
    // Weights holding a NaN: refused at load, naming the tensor, not met later as a divergence.
    let dir = tempfile::tempdir().unwrap();
    train(4, dir.path()).unwrap();
    let weights = dir.path().join("checkpoint/weights.safetensors");
    let mut model = BaseModel::new(&cfg.env, &cfg.base).unwrap();
    tempo::tensor::io::load(&mut model.store, &weights).unwrap();
    let (id, p) = model.store.iter().next().unwrap();
    let name = p.name.clone();
    model.store.value_mut(id)[0] = f32::NAN;
    tempo::tensor::io::save(&model.store, &weights).unwrap();
    let err = format!("{:#}", train(6, dir.path()).err().expect("refused"));
    assert!(
        err.contains(&format!("`{name}` holds a non-finite value")),
        "{err}"
    );
    assert!(err.contains("checkpoint/weights.safetensors"), "{err}");
}

#[test]
fn nothing_held_out_reports_no_validation_numbers() {
    let cfg = config();
    let d = tempo::stages::data::generate(&cfg, Kind::D).unwrap();
    let mut c = small_training(&cfg, 2);
    c.base.val_fraction = 0.0;
    let dir = tempfile::tempdir().unwrap();
    let (_, s) =
        tempo::stages::base::train::train(&c, &d, &JobContext::detached(dir.path())).unwrap();
    assert_eq!((s.val_nll, s.val_acc), (None, None));
    let held = tempfile::tempdir().unwrap();
    let (_, s) = tempo::stages::base::train::train(
        &small_training(&cfg, 2),
        &d,
        &JobContext::detached(held.path()),
    )
    .unwrap();
    assert!(s.val_nll.is_some_and(|v| v > 0.0));
}

#[test]
fn a_nan_loss_stops_training_naming_the_step() {
    let cfg = config();
    let d = tempo::stages::data::generate(&cfg, Kind::D).unwrap();
    let mut model = BaseModel::new(&cfg.env, &cfg.base).unwrap();
    let id = model.store.id("head.bias").unwrap();
    model.store.value_mut(id)[0] = f32::NAN;
    let dir = tempfile::tempdir().unwrap();
    let mut m2 = model;
    m2.cfg = small_training(&cfg, 5).base;
    let err = tempo::stages::base::train::fit_model(&mut m2, &d, &JobContext::detached(dir.path()))
        .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("step 0") && msg.contains("NaN"), "{msg}");
}

#[test]
fn controller_training_moves_only_the_controllers() {
    let mut cfg = config();
    cfg.control.steps = 3;
    cfg.control.batch = 4;
    let d = tempo::stages::data::generate(&cfg, Kind::DStar).unwrap();
    let base = BaseModel::new(&cfg.env, &cfg.base).unwrap();
    let mut model = base.clone();
    let ctrl = tempo::stages::control::SubgoalControllers::attach(&mut model, 1, 4, 0).unwrap();
    // With up = 0 the controlled model is the base model.
    let batch = SeqBatch::new(&d, &[0, 1], &model.input);
    let out = |m: &BaseModel, controlled: bool| {
        let mut t = Tape::new(&m.store);
        let x = m.inputs(&mut t, &batch);
        let y = if controlled {
            m.forward_with(&mut t, x, 1, |t, e| ctrl.apply(t, e, &batch.subgoals))
        } else {
            m.forward(&mut t, x)
        };
        t.value(y).to_vec()
    };
    assert_eq!(out(&model, true), out(&base, false));
    let before = model.store.clone();
    let dir = tempfile::tempdir().unwrap();
    tempo::stages::control::train(
        &cfg,
        &mut model,
        &ctrl,
        &d,
        &JobContext::detached(dir.path()),
    )
    .unwrap();
    let moved = common::changed_only_under(&before, &model.store, "control.");
    assert!(moved >= 4, "the controllers learn ({moved} tensors moved)");
    assert_ne!(out(&model, true), out(&base, false));
}

/// A control stage of 2 steps at layer 1 with 64 post-task episodes, its D* and an untrained base.
fn quick_control() -> (Config, tempo::data::Dataset, BaseModel) {
    let mut cfg = config();
    cfg.control.steps = 2;
    cfg.control.batch = 4;
    cfg.control.layers = vec![1];
    cfg.control.eval_episodes = 64;
    let d = tempo::stages::data::generate(&cfg, Kind::DStar).unwrap();
    let base = BaseModel::new(&cfg.env, &cfg.base).unwrap();
    (cfg, d, base)
}

#[test]
fn control_task_picks_the_task_the_controllers_are_switched_through() {
    let (mut cfg, d, base) = quick_control();
    cfg.control.task = "4-5-2-3".into(); // subgoal labels 2 then 1
    let dir = tempfile::tempdir().unwrap();
    let report =
        tempo::stages::control::run(&cfg, &base, &d, &JobContext::detached(dir.path())).unwrap();
    assert_eq!(report.task, vec![4, 5, 2, 3]);
    for stats in [&report.uncontrolled_post, &report.layers[0].post] {
        assert_eq!(stats.episodes, 64);
        // Only the task's subgoals are ever started, the first one first.
        assert!(stats.pairs.contains_key(&2), "{stats:?}");
        assert!(stats.pairs.keys().all(|&g| g == 1 || g == 2), "{stats:?}");
        assert!(stats.transitions.keys().all(|k| k == "2->1"), "{stats:?}");
    }
    // A colour the grid does not have, or two tasks, is an error naming the key.
    for bad in ["0-1-99", "0-1,2-3"] {
        let err = Config::resolve(
            Preset::Ci,
            tempo::env::EnvKind::Grid,
            &[format!("control.task={bad}")],
        )
        .unwrap_err();
        assert!(err.to_string().contains("control.task"), "{err}");
    }
}

/// `control.actions` picks how the post-task rollouts act: `base` as `base.greedy` says, else
/// the arg max or a draw, for the uncontrolled and the controlled rollouts alike, on the same
/// controllers (their training does not read it).
#[test]
fn control_actions_pick_greedy_or_sampled_rollouts() {
    use tempo::stages::control::Actions;
    let (cfg, d, base) = quick_control();
    let posts = |base_greedy: bool, actions: Actions| {
        let mut cfg = cfg.clone();
        cfg.base.greedy = base_greedy;
        cfg.control.actions = actions;
        let dir = tempfile::tempdir().unwrap();
        let r = tempo::stages::control::run(&cfg, &base, &d, &JobContext::detached(dir.path()))
            .unwrap();
        let json = |s: &tempo::eval::RolloutStats| serde_json::to_string(s).unwrap();
        (json(&r.uncontrolled_post), json(&r.layers[0].post))
    };
    let (greedy, sampled) = (posts(false, Actions::Greedy), posts(true, Actions::Sampled));
    assert_eq!(posts(true, Actions::Base), greedy);
    assert_eq!(posts(false, Actions::Base), sampled);
    assert_ne!(greedy.0, sampled.0);
    assert_ne!(greedy.1, sampled.1);
    let err = Config::resolve(
        Preset::Ci,
        tempo::env::EnvKind::Grid,
        &["control.actions=argmax".to_string()],
    )
    .unwrap_err();
    assert!(err.to_string().contains("control.actions"), "{err}");
}

#[test]
fn probes_find_linearly_encoded_labels_and_not_random_ones() {
    use tempo::stages::probe::{LinearProbe, Rows};
    let job = JobContext::detached(std::path::Path::new("probe-test"));
    let mut p = Config::preset(Preset::Ci).probe;
    p.steps = 300;
    p.batch = 64;
    p.lr = 0.05;
    let (n, w) = (800, 8);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let y: Vec<usize> = (0..n).map(|_| rng.random_range(0..4)).collect();
    // Feature k carries [label == k] plus noise; the rest is noise.
    let x: Vec<f32> = (0..n)
        .flat_map(|i| {
            (0..w)
                .map(|k| (y[i] == k) as u8 as f32 + 0.2 * rng.random_range(-1.0..1.0))
                .collect::<Vec<_>>()
        })
        .collect();
    let (tr, te) = (n * 3 / 4, n / 4);
    let rows = Rows {
        x: &x[..tr * w],
        y: &y[..tr],
        width: w,
    };
    let probe = LinearProbe::fit(rows, 4, &p, 1, "probe", &job).unwrap();
    let acc = probe.accuracy(&x[tr * w..], &y[tr..]);
    assert!(acc > 0.95, "{acc}");
    let shuffled: Vec<usize> = (0..n).map(|_| rng.random_range(0..4)).collect();
    let rows = Rows {
        y: &shuffled[..tr],
        ..rows
    };
    let probe = LinearProbe::fit(rows, 4, &p, 1, "probe", &job).unwrap();
    let acc = probe.accuracy(&x[tr * w..], &shuffled[tr..]);
    assert!(
        acc < 0.4,
        "labels unrelated to the features stay near chance: {acc} on {te}"
    );
}

/// The sweep's scheduler may raise a running job's thread grant; the training loop's next step
/// then runs on more threads, and the model ends bit-identical to one trained on its first grant.
#[test]
fn a_grant_raised_mid_training_changes_no_bit() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let cfg = config();
    assert!(
        cfg.base.shards > 1,
        "the grant changes how a step's shards are spread"
    );
    let d = tempo::stages::data::generate(&cfg, Kind::D).unwrap();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let w = |m: &BaseModel| tempo::tensor::io::to_bytes(&m.store).unwrap();
    let steady = tempfile::tempdir().unwrap();
    let a = one.install(|| train_in(&cfg, &d, 30, steady.path()).unwrap());
    let grown = tempfile::tempdir().unwrap();
    let grant = Arc::new(AtomicUsize::new(1));
    let job = JobContext::detached(grown.path()).granted(grant.clone());
    let log = grown.path().join("metrics.jsonl");
    let (b, changes) = std::thread::scope(|scope| {
        // Raised once the loop has logged its first validation (step 2 of 30).
        scope.spawn(|| {
            while !log.exists() {
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            grant.store(2, Ordering::Relaxed);
        });
        one.install(|| {
            let (m, _) =
                tempo::stages::base::train::train(&small_training(&cfg, 30), &d, &job).unwrap();
            (m, job.grant_changes())
        })
    });
    assert_eq!(changes.len(), 1, "{changes:?}");
    assert_eq!(changes[0].1, 2);
    assert_eq!(w(&a), w(&b));
}

/// The base model's loss is a mean over real steps, so a step cut into shards weighs each by its
/// share of them and takes the whole batch's gradient.
#[test]
fn a_sharded_step_takes_the_whole_batch_gradient() {
    let cfg = config();
    let d = tempo::stages::data::generate(&cfg, Kind::D).unwrap();
    let model = BaseModel::new(&cfg.env, &cfg.base).unwrap();
    let idx: Vec<usize> = (0..7).collect();
    let batch = SeqBatch::new(&d, &idx, &model.input);
    let lengths = batch.lengths();
    assert!(lengths.iter().any(|&l| l != lengths[0]), "{lengths:?}");
    let batches = Minibatches::new(&d, model.input.clone(), idx, 7, 0);
    let objective = Imitation::new(batches, plain, vec![]);
    common::assert_shards_take_the_batch_gradient(&model, &objective, &batch, 7);
}
