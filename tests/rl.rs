//! RL: the internal-RL environment against a rollout done by hand, the PPO objective against
//! hand-computed values, what training may change, a toy sparse-reward bandit, the raw-action
//! gradient against finite differences, and bad input.

mod common;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tempo::Config;
use tempo::config::Preset;
use tempo::env::{Environment, Status};
use tempo::eval::{RolloutSpec, rollout};
use tempo::job::JobContext;
use tempo::stages::base::BaseModel;
use tempo::stages::base::policy::{Intervention, ModelPolicy};
use tempo::stages::meta::model::{Metacontroller, RowScratch};
use tempo::stages::meta::train::MetaModel;
use tempo::stages::rl::internal::{Ended, InternalEnv};
use tempo::stages::rl::ppo::{self, Agent, Outcome, Ppo, Settings};
use tempo::stages::rl::raw::RawAgent;
use tempo::stages::rl::{self, RlMethod};
use tempo::tensor::{Init, ParamId, ParamStore, Tape, Var};
use tempo::train::{Schedule, Trainable, fit};

/// A task a random policy sometimes completes within the tests' short episodes.
const ONE_SUBGOAL: &str = "0-1";

fn config() -> Config {
    let mut c = common::tiny_meta();
    c.env.max_steps = 20;
    c.rl.policy_hidden = 8;
    c.rl.batch = 64;
    c.rl.episodes = 128;
    c.rl.minibatches = 2;
    c.rl.rollout_batch = 32;
    c.rl.eval_episodes = 16;
    c
}

/// A random base model with a metacontroller whose decoder is not zero (so codes matter).
fn steered(c: &Config) -> MetaModel {
    let base = BaseModel::new(&c.env, &c.base).unwrap();
    let mut m = MetaModel::new(c, base).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let ids: Vec<ParamId> = m
        .base
        .store
        .iter()
        .filter(|(_, p)| p.name.starts_with("meta.decoder.up"))
        .map(|(id, _)| id)
        .collect();
    for id in ids {
        for x in m.base.store.value_mut(id) {
            *x = 0.3 * tempo::tensor::params::normal(&mut rng);
        }
    }
    m
}

/// The code of decision `k` of episode `slot` in the fixed schedule.
fn code(slot: usize, k: usize, n_z: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64((slot * 1000 + k) as u64);
    (0..n_z)
        .map(|_| tempo::tensor::params::normal(&mut rng))
        .collect()
}

/// Algorithm 1 by hand, row by row inside the base model's own rollout: the switch, the history
/// GRU and the decoder applied to each running episode's e_l at every raw step.
struct ByHand<'a> {
    meta: &'a Metacontroller,
    store: &'a ParamStore,
    threshold: f32,
    t: usize,
    h: Vec<Vec<f32>>,
    z: Vec<Vec<f32>>,
    factors: Vec<(Vec<f32>, Vec<f32>)>,
    scratch: RowScratch,
    /// Per episode: (e at each decision), and raw steps of each abstract step.
    decisions: Vec<Vec<Vec<f32>>>,
    spans: Vec<Vec<usize>>,
}

impl Intervention for ByHand<'_> {
    fn layer(&self) -> usize {
        self.meta.cfg.layer
    }

    fn reset(&mut self, batch: usize) {
        let c = &self.meta.cfg;
        self.t = 0;
        self.h = vec![vec![0.0; c.n_h]; batch];
        self.z = vec![vec![0.0; c.n_z]; batch];
        self.factors = vec![(vec![], vec![]); batch];
        self.decisions = vec![vec![]; batch];
        self.spans = vec![vec![]; batch];
    }

    fn apply(&mut self, env: &dyn Environment, e: &mut [f32], width: usize) {
        let c = &self.meta.cfg;
        for (i, row) in e.chunks_mut(width).enumerate() {
            if env.status(i) != Status::Running {
                continue;
            }
            let mut beta = [1.0];
            if self.t > 0 {
                self.meta.steer.switch_rows(
                    self.store,
                    (row, &self.h[i], &self.z[i]),
                    &mut self.scratch,
                    &mut beta,
                );
            }
            self.meta
                .steer
                .history_rows(self.store, &mut self.h[i], row);
            if beta[0] >= self.threshold {
                let k = self.decisions[i].len();
                self.z[i] = code(i, k, c.n_z);
                let dr = width * c.rank;
                let (mut up, mut down) = (vec![0.0; dr], vec![0.0; dr]);
                self.meta.steer.decode_rows(
                    self.store,
                    &self.z[i],
                    &mut self.scratch,
                    &mut up,
                    &mut down,
                );
                self.factors[i] = (up, down);
                self.decisions[i].push(row.to_vec());
                self.spans[i].push(0);
            }
            *self.spans[i].last_mut().unwrap() += 1;
            let (up, down) = &self.factors[i];
            self.meta
                .steer
                .control_rows(up, down, &mut self.scratch, row);
        }
        self.t += 1;
    }
}

/// At every controlled layer 0 … L: internal RL observes e_l and steers there.
#[test]
fn internal_env_equals_a_rollout_by_hand_with_a_fixed_code_schedule() {
    let mut c = config();
    for layer in 0..=c.base.layers {
        c.meta.layer = layer;
        internal_env_equals_a_rollout_by_hand(&c);
    }
}

fn internal_env_equals_a_rollout_by_hand(c: &Config) {
    let m = steered(c);
    let layer = c.meta.layer;
    let (b, thr, seed) = (24, 0.5, 11);
    let tasks = m.base.input.rules.tasks(ONE_SUBGOAL).unwrap();
    // By hand: the base model's own rollout with the algorithm inside its intervention.
    let mut hand = ByHand {
        meta: &m.meta,
        store: &m.base.store,
        threshold: thr,
        t: 0,
        h: vec![],
        z: vec![],
        factors: vec![],
        scratch: RowScratch::default(),
        decisions: vec![],
        spans: vec![],
    };
    let spec = RolloutSpec {
        input: m.base.input.clone(),
        tasks: tasks.clone(),
        task_agnostic: false,
        episodes: b,
        batch: b,
        seed: rl::ppo::EPISODES.seed(seed, &[]),
    };
    // `rollout` seeds round 0 through its own stream; reproduce that seed for the internal env.
    rollout(
        &spec,
        &mut ModelPolicy::new(&m.base, true, 0).with_intervention(&mut hand),
    )
    .unwrap();
    // The internal env on the same episodes.
    let mut env = InternalEnv::new(&m.base, &m.meta.steer, tasks, thr, true);
    env.reset(b, tempo::eval::ROUND.seed(spec.seed, &[0]), 0)
        .unwrap();
    let n_z = c.meta.n_z;
    let d = c.base.width;
    let mut k = vec![0usize; b];
    let mut spans: Vec<Vec<Ended>> = vec![vec![]; b];
    let mut seen: Vec<Vec<Vec<f32>>> = vec![vec![]; b];
    let mut codes = vec![0.0; b * n_z];
    while !env.finished() {
        for i in 0..b {
            if env.pending()[i] {
                codes[i * n_z..(i + 1) * n_z].copy_from_slice(&code(i, k[i], n_z));
                seen[i].push(env.observation()[i * d..(i + 1) * d].to_vec());
                k[i] += 1;
            }
        }
        for e in env.step(&codes).to_vec() {
            assert!(
                e.raw_steps >= 1,
                "layer {layer}: an abstract step took no raw step: {e:?}"
            );
            if !e.done {
                assert!(
                    env.beta()[e.slot] >= thr,
                    "layer {layer}: an abstract step ended without a switch: {e:?}"
                );
            }
            spans[e.slot].push(e);
        }
    }
    let mut truncated = 0;
    for i in 0..b {
        let raw: Vec<usize> = spans[i].iter().map(|e| e.raw_steps).collect();
        assert_eq!(
            raw, hand.spans[i],
            "layer {layer}, episode {i}: abstract step lengths"
        );
        assert_eq!(seen[i].len(), hand.decisions[i].len());
        for (x, y) in seen[i].iter().zip(&hand.decisions[i]) {
            for (a, b) in x.iter().zip(y) {
                assert!(
                    (a - b).abs() <= 1e-5,
                    "layer {layer}, episode {i}: e {a} vs {b} by hand"
                );
            }
        }
        let last = spans[i].last().unwrap();
        assert!(
            last.done,
            "layer {layer}, episode {i} did not end with its last abstract step"
        );
        assert!(spans[i][..spans[i].len() - 1].iter().all(|e| !e.done));
        assert_eq!(raw.iter().sum::<usize>(), env.inner().steps(i));
        let reward: f32 = spans[i].iter().map(|e| e.reward).sum();
        let success = env.inner().status(i) == Status::Success;
        assert_eq!(
            reward, success as u8 as f32,
            "layer {layer}, episode {i}: reward accumulated"
        );
        truncated += (env.inner().status(i) == Status::Truncated) as usize;
    }
    assert!(
        hand.spans.iter().any(|s| s.len() > 1)
            && hand.spans.iter().any(|s| s.iter().any(|&n| n > 1)),
        "the schedule should have both switches and multi-step abstract steps"
    );
    assert!(
        truncated > 0,
        "some episode should run out of time (T = 20)"
    );
}

#[test]
fn advantages_and_clipped_objective_match_hand_computation() {
    // A = (R − mean)/(std + 1e-3) with the population std: R = [1, 0, 0, 1] → mean ½, std ½.
    let a = ppo::advantages(&[1.0, 0.0, 0.0, 1.0]);
    let want = 0.5 / (0.5 + 1e-3);
    for (x, w) in a.iter().zip([want, -want, -want, want]) {
        assert!((x - w).abs() < 1e-6, "{x} vs {w}");
    }
    assert_eq!(
        ppo::advantages(&[0.0; 5]),
        vec![0.0; 5],
        "equal returns: no signal"
    );
    // Two trajectories, K = 2 (the second has one real decision), ε = 0.2.
    let mut store = ParamStore::new();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let logp = store
        .add("logp", [2, 2], Init::Constant(0.0), &mut rng)
        .unwrap();
    let values = [0.5f32.ln(), 1.1f32.ln(), 1.5f32.ln(), 9.0];
    store.value_mut(logp).copy_from_slice(&values);
    let old = [0.0; 4];
    let adv = [1.0, -2.0];
    let valid = [1.0, 1.0, 1.0, 0.0];
    let mut t = Tape::new(&store);
    let x = t.param(logp);
    let c = ppo::clipped_loss(&mut t, x, &old, &adv, &valid, 0.2);
    // ρ = 0.5, 1.1 (A = 1) and 1.5 (A = −2):
    // min(0.5, 0.8) = 0.5; min(1.1, 1.1) = 1.1; min(−3, −2.4) = −3 → J = (0.5 + 1.1 − 3)/2.
    assert!(
        (c.objective - (0.5 + 1.1 - 3.0) / 2.0).abs() < 1e-5,
        "{}",
        c.objective
    );
    assert!(
        (c.clip_fraction - 2.0 / 3.0).abs() < 1e-6,
        "ρ 0.5 and 1.5 are outside [0.8, 1.2]"
    );
    let kl = ((0.5f32 - 1.0 - 0.5f32.ln()) + (0.1 - 1.1f32.ln()) + (0.5 - 1.5f32.ln())) / 3.0;
    assert!((c.approx_kl - kl).abs() < 1e-5);
    // ∂(−J)/∂ln π = −ρA/M where the unclipped term is the minimum, else 0.
    let g = t.backward(c.loss).unwrap();
    let g = g.get(logp).unwrap();
    let want = [-0.5 / 2.0, -1.1 / 2.0, 2.0 * 1.5 / 2.0, 0.0];
    for (x, w) in g.iter().zip(want) {
        assert!((x - w).abs() < 1e-5, "gradient {g:?} vs {want:?}");
    }
}

/// A sparse-reward Gaussian bandit: z ~ N(μ, 0.5² I) in R², reward 1 within 1 of (2, 0) (at
/// most 1 − e⁻² ≈ 0.86 success, with μ on the target; about 1% from μ = 0).
struct Bandit;

struct Mean {
    store: ParamStore,
    mu: ParamId,
}

impl Trainable for Mean {
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }
}

impl Agent for Bandit {
    type Model = Mean;
    type Episode = [f32; 2];

    fn collect(
        &mut self,
        m: &Mean,
        n: usize,
        seed: u64,
    ) -> anyhow::Result<Vec<([f32; 2], Outcome)>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mu = m.store.value(m.mu);
        Ok((0..n)
            .map(|_| {
                let z = [0, 1].map(|j| mu[j] + 0.5 * tempo::tensor::params::normal(&mut rng));
                let hit = (z[0] - 2.0).powi(2) + z[1].powi(2) < 1.0;
                let o = Outcome {
                    ret: hit as u8 as f32,
                    status: if hit {
                        Status::Success
                    } else {
                        Status::Failed("miss")
                    },
                    raw_steps: 1,
                    decisions: 1,
                };
                (z, o)
            })
            .collect())
    }

    fn log_prob(&self, m: &Mean, t: &mut Tape, eps: &[&[f32; 2]]) -> Var {
        let n = eps.len();
        let z: Vec<f32> = eps.iter().flat_map(|z| z.iter().copied()).collect();
        let z = t.input(&z, [n, 1, 2]);
        let ones = t.input(&vec![1.0; n], [n, 1, 1]);
        let mu = t.param(m.mu);
        let mean = t.linear(ones, mu, None);
        let logvar = t.input(&[0.25f32.ln(); 2], [2]);
        t.gaussian_loglik(z, mean, logvar)
    }

    fn entropy(&self, _: &Mean) -> Option<f32> {
        None
    }
}

#[test]
fn the_trainer_solves_a_sparse_reward_bandit() {
    let mut store = ParamStore::new();
    let mu = store
        .add(
            "mu",
            [2, 1],
            Init::Constant(0.0),
            &mut ChaCha8Rng::seed_from_u64(0),
        )
        .unwrap();
    let mut model = Mean { store, mu };
    let settings = Settings {
        batch: 64,
        epochs: 2,
        minibatches: 2,
        clip: 0.2,
        seed: 3,
    };
    let mut ppo = Ppo::new(Bandit, settings, &["miss"]);
    ppo.collect(&model, 0).unwrap();
    let before = ppo.last.success;
    let job = JobContext::detached(std::path::Path::new("bandit"));
    let schedule = Schedule::new("bandit", 40 * settings.steps_per_iteration(), 0.1, 0.0);
    fit(&mut model, &mut ppo, &schedule, None, &job).unwrap();
    ppo.collect(&model, 1000).unwrap();
    let after = ppo.last.success;
    let m = model.store.value(mu);
    assert!(before < 0.05, "the bandit starts hard: {before}");
    assert!(
        after > 0.75 && (m[0] - 2.0).hypot(m[1]) < 0.3,
        "success {before} → {after}, μ = {m:?}"
    );
}

/// A finished `meta` job folder of `c` holding `m`.
fn meta_job(c: &Config, m: &MetaModel, dir: &std::path::Path) {
    std::fs::create_dir_all(dir).unwrap();
    tempo::tensor::io::save(&m.base.store, &dir.join("meta.safetensors")).unwrap();
    let centroids = vec![vec![0.5; c.meta.n_z]; 4];
    let summary = serde_json::json!({ "metrics": { "code_centroids": centroids } });
    std::fs::write(dir.join("summary.json"), summary.to_string()).unwrap();
    std::fs::write(dir.join("config.toml"), c.to_toml()).unwrap();
}

/// How many tensors of the internal-RL policy in the rl job folder `out` differ from the
/// policy's initialisation (and that only `policy.` tensors are in it).
fn policy_tensors_moved(c: &Config, out: &std::path::Path) -> usize {
    let fresh = rl::policy::GaussianPolicy::new(
        c.base.width,
        c.meta.n_z,
        c.rl.policy_hidden,
        &mut ChaCha8Rng::seed_from_u64(rl::INIT.seed(c.rl.seed, &[])),
    )
    .unwrap();
    let mut trained = fresh.clone();
    tempo::tensor::io::load(&mut trained.store, &out.join(rl::WEIGHTS)).unwrap();
    common::changed_only_under(&fresh.store, &trained.store, "policy.")
}

#[test]
fn internal_rl_trains_the_policy_and_nothing_else() {
    let mut c = config();
    c.rl.task = ONE_SUBGOAL.into(); // random codes succeed sometimes, so A ≠ 0
    let m = steered(&c);
    let tmp = tempfile::tempdir().unwrap();
    let meta_dir = tmp.path().join("meta");
    meta_job(&c, &m, &meta_dir);
    let before = std::fs::read(meta_dir.join("meta.safetensors")).unwrap();
    let out = tmp.path().join("rl");
    let job = JobContext::detached(&out).with_upstream("meta", &meta_dir);
    let report = rl::run(&c, &job).unwrap();
    assert!(!report.out_of_distribution, "0-1 is a pretraining subgoal");
    let rules = m.base.input.rules.as_ref();
    assert!(rl::out_of_distribution(rules, &rules.post_task()));
    assert!(
        !rl::out_of_distribution(rules, &[0, 1, 4, 5]),
        "01→45 is in Table A1"
    );
    assert_eq!(
        std::fs::read(meta_dir.join("meta.safetensors")).unwrap(),
        before
    );
    // The policy moved away from its initialisation (its mean head starts at zero).
    let changed = policy_tensors_moved(&c, &out);
    assert!(changed >= 3, "{changed} policy tensors changed");
    let lines = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 2, "one line per iteration");
    assert!(lines.contains("\"episodes\":128"), "{lines}");
    let first: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    let s = first["success"].as_f64().unwrap();
    assert!(
        s > 0.0 && s < 1.0,
        "the test needs returns that differ: success {s}"
    );
    assert!(report.centroid_diagnostic.is_some());
    assert_eq!(report.greedy.stats.episodes, c.rl.eval_episodes);
}

/// Every controlled layer 0 … L of a `ci`-preset base trains: a few metacontroller steps that
/// move every one of its tensors (and nothing else), then an internal-RL iteration on it that
/// moves its policy.
#[test]
fn every_controlled_layer_trains_at_the_ci_preset() {
    let mut c = Config::preset(Preset::Ci);
    c.data.star_episodes_per_task = 2;
    c.meta.steps = 4;
    c.meta.batch = 8;
    // Without weight decay a tensor moves only where the NLL's gradient reaches it.
    c.meta.weight_decay = 0.0;
    c.rl.task = "0".into(); // one colour: an untrained base often finds it first, so A ≠ 0
    c.rl.batch = 32;
    c.rl.episodes = 32;
    c.rl.minibatches = 2;
    c.rl.rollout_batch = 32;
    c.rl.eval_episodes = 8;
    c.rl.search_codes = 0;
    let d = tempo::stages::data::generate(&c, tempo::data::Kind::DStar).unwrap();
    let base = BaseModel::new(&c.env, &c.base).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    for layer in 0..=c.base.layers {
        c.meta.layer = layer;
        let mut m = MetaModel::new(&c, base.clone()).unwrap();
        let fresh = m.base.store.clone();
        let dir = tmp.path().join(format!("meta-{layer}"));
        let job = JobContext::detached(&dir);
        let rows = (0..d.trajectories.len()).collect();
        let parts = tempo::stages::meta::train::train(&c, &mut m, &d, rows, None, &job).unwrap();
        assert!(
            parts.nll.is_finite() && parts.kl.is_finite(),
            "layer {layer}: {parts:?}"
        );
        let changed = common::changed_only_under(&fresh, &m.base.store, "meta.");
        // The NLL's gradient reaches every part: embedder, history, encoder, switch, decoder.
        let parts = m
            .base
            .store
            .iter()
            .filter(|(_, p)| p.name.starts_with("meta."))
            .count();
        assert_eq!(changed, parts, "layer {layer}: tensors moved");
        meta_job(&c, &m, &dir);
        let out = tmp.path().join(format!("rl-{layer}"));
        let report = rl::run(&c, &JobContext::detached(&out).with_upstream("meta", &dir)).unwrap();
        assert_eq!(report.greedy.stats.episodes, c.rl.eval_episodes);
        let moved = policy_tensors_moved(&c, &out);
        assert!(moved >= 3, "layer {layer}: {moved} policy tensors moved");
    }
}

#[test]
fn raw_action_gradient_matches_finite_differences() {
    let mut c = config();
    c.base.layers = 1;
    c.base.width = 8;
    c.base.mlp = 16;
    // GELU instead of ReLU: smooth, so no kink falls inside a finite-difference step.
    let mut model = BaseModel::new(&c.env, &c.base).unwrap();
    let mut tcfg = model.net.cfg;
    tcfg.act = tempo::tensor::Unary::Gelu;
    model.store = ParamStore::new();
    model.net =
        tempo::nn::Transformer::new(&mut model.store, tcfg, &mut ChaCha8Rng::seed_from_u64(2))
            .unwrap();
    let tasks = model.input.rules.tasks(ONE_SUBGOAL).unwrap();
    let agent = RawAgent {
        tasks,
        rollout_batch: 16,
    };
    let settings = Settings {
        batch: 16,
        epochs: 1,
        minibatches: 1,
        clip: 0.2,
        seed: 5,
    };
    let mut ppo = Ppo::new(agent, settings, &["wrong_colour"]);
    let mut seed = 0;
    // Find an iteration whose returns differ (else every advantage is 0).
    loop {
        ppo.collect(&model, seed).unwrap();
        if ppo.last.success > 0.0 && ppo.last.success < 1.0 {
            break;
        }
        seed += 1;
        assert!(seed < 50, "no iteration with a success");
    }
    let rows: Vec<usize> = (0..16).collect();
    use tempo::train::Objective;
    let checks = tempo::tensor::gradcheck::check_params(
        &model.store,
        &|t: &mut Tape| ppo.loss(&model, t, &rows, 0).0,
        1e-2,
        2,
        1,
    );
    // f32 rounding dominates a directional derivative below ~1e-3; the rest must agree to 1%.
    let strong = checks
        .iter()
        .filter(|(_, c)| c.numeric.abs() > 1e-3)
        .count();
    assert!(
        2 * strong >= checks.len(),
        "too few parameters with a gradient: {checks:?}"
    );
    for (name, check) in &checks {
        assert!(
            check.rel_err < 1e-2 || check.numeric.abs() <= 1e-3,
            "{name}: relative error {} (numeric {})",
            check.rel_err,
            check.numeric
        );
    }
}

#[test]
fn bad_input_is_a_clear_error() {
    // A colour the grid does not have.
    let err = Config::resolve(
        Preset::Ci,
        tempo::env::EnvKind::Grid,
        &["rl.task=0-1-99".into()],
    )
    .unwrap_err();
    assert!(err.to_string().contains("rl.task"), "{err}");
    // No upstream meta job.
    let c = config();
    let tmp = tempfile::tempdir().unwrap();
    let job = JobContext::detached(&tmp.path().join("rl"));
    let err = rl::run(&c, &job).unwrap_err();
    assert!(format!("{err:#}").contains("meta"), "{err:#}");
    // A meta job of another environment size: its weights do not fit this model.
    let mut other = config();
    other.env.grid = 6;
    let m = steered(&other);
    let meta_dir = tmp.path().join("meta");
    meta_job(&other, &m, &meta_dir);
    let job = JobContext::detached(&tmp.path().join("rl2")).with_upstream("meta", &meta_dir);
    let err = format!("{:#}", rl::run(&c, &job).unwrap_err());
    assert!(err.contains("meta.safetensors"), "{err}");
    // Raw-action RL needs a base job.
    let mut raw = config();
    raw.rl.method = RlMethod::Raw;
    let job = JobContext::detached(&tmp.path().join("rl3"));
    let err = format!("{:#}", rl::run(&raw, &job).unwrap_err());
    assert!(err.contains("base"), "{err}");
}

#[test]
fn a_resumed_run_ends_with_the_same_policy() {
    let mut c = config();
    c.rl.task = ONE_SUBGOAL.into();
    let m = steered(&c);
    let tmp = tempfile::tempdir().unwrap();
    let meta_dir = tmp.path().join("meta");
    meta_job(&c, &m, &meta_dir);
    let run = |c: &Config, name: &str| {
        let out = tmp.path().join(name);
        let job = JobContext::detached(&out).with_upstream("meta", &meta_dir);
        rl::run(c, &job).unwrap();
        std::fs::read(out.join(rl::WEIGHTS)).unwrap()
    };
    let whole = run(&c, "whole");
    // The first iteration alone, then the same folder to the end: it resumes from the
    // checkpoint at the iteration boundary.
    let mut first = c.clone();
    first.rl.episodes = c.rl.batch;
    run(&first, "resumed");
    let log = tmp.path().join("resumed/metrics.jsonl");
    let first_line = std::fs::read_to_string(&log).unwrap();
    assert!(tmp.path().join("resumed/checkpoint/state.json").exists());
    assert_eq!(run(&c, "resumed"), whole);
    // A restart would have rewritten the first iteration's line (its timing differs).
    let lines = std::fs::read_to_string(&log).unwrap();
    assert!(
        lines.starts_with(&first_line) && lines.lines().count() == 2,
        "{lines}"
    );
}

#[test]
fn the_row_functions_match_the_metacontrollers_tape_forward() {
    use tempo::stages::meta::model::Noise;
    for (gumbel, forced) in [(false, false), (true, false), (false, true)] {
        let mut c = config();
        c.meta.gumbel = gumbel;
        c.meta.gumbel_temperature = 0.7;
        c.meta.forced_switch = forced;
        let m = steered(&c);
        let (b, steps, d, n_z, n_h) = (3, 5, c.base.width, c.meta.n_z, c.meta.n_h);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let e: Vec<f32> = (0..b * steps * d)
            .map(|_| tempo::tensor::params::normal(&mut rng))
            .collect();
        let mut t = Tape::new(&m.base.store);
        t.set_grad_enabled(false);
        let ev = t.input(&e, [b, steps, d]);
        let out = m
            .meta
            .forward(&mut t, ev, &vec![steps - 1; b], &Noise::none(b, steps, n_z));
        let (beta, z, e_hat) = (t.value(out.beta), t.value(out.z), t.value(out.e_hat));
        let rows = |x: &[f32], s: usize, w: usize| -> Vec<f32> {
            (0..b)
                .flat_map(|i| x[(i * steps + s) * w..(i * steps + s + 1) * w].to_vec())
                .collect()
        };
        let store = &m.base.store;
        let mut scratch = RowScratch::default();
        let mut h = vec![0.0; b * n_h];
        for s in 0..steps {
            let es = rows(&e, s, d);
            if s > 0 {
                let mut bs = vec![0.0; b];
                let zp = rows(z, s - 1, n_z);
                m.meta
                    .steer
                    .switch_rows(store, (&es, &h, &zp), &mut scratch, &mut bs);
                for i in 0..b {
                    let want = beta[i * steps + s];
                    assert!(
                        (bs[i] - want).abs() < 1e-5,
                        "β {} vs {want} (gumbel {gumbel}, forced {forced})",
                        bs[i]
                    );
                }
            }
            m.meta.steer.history_rows(store, &mut h, &es);
            let dr = d * c.meta.rank;
            let (mut up, mut down) = (vec![0.0; b * dr], vec![0.0; b * dr]);
            m.meta
                .steer
                .decode_rows(store, &rows(z, s, n_z), &mut scratch, &mut up, &mut down);
            let mut controlled = es.clone();
            m.meta
                .steer
                .control_rows(&up, &down, &mut scratch, &mut controlled);
            for (x, y) in controlled.iter().zip(rows(e_hat, s, d)) {
                assert!((x - y).abs() < 1e-4, "ê {x} vs {y}");
            }
        }
    }
}

#[test]
fn the_first_update_of_an_iteration_starts_at_ratio_one() {
    let c = config();
    let m = steered(&c);
    let tasks = m.base.input.rules.tasks(ONE_SUBGOAL).unwrap();
    let policy = rl::policy::GaussianPolicy::new(
        c.base.width,
        c.meta.n_z,
        c.rl.policy_hidden,
        &mut ChaCha8Rng::seed_from_u64(1),
    )
    .unwrap();
    let agent = rl::internal::InternalAgent {
        env: InternalEnv::new(&m.base, &m.meta.steer, tasks, 0.5, false),
        rollout_batch: 32,
        greedy: false,
    };
    let settings = Settings {
        batch: 48,
        epochs: 1,
        minibatches: 3,
        clip: 0.2,
        seed: 2,
    };
    let mut ppo = Ppo::new(agent, settings, &["wrong_colour"]);
    use tempo::train::Objective;
    let rows = ppo.batch(&policy, 0).unwrap();
    assert_eq!(rows.len(), 16, "an even split");
    let mut t = Tape::new(&policy.store);
    let (_, scalars) = ppo.loss(&policy, &mut t, &rows, 0);
    let get = |name: &str| scalars.iter().find(|(n, _)| *n == name).unwrap().1;
    assert_eq!(get("clip_fraction"), 0.0);
    assert!(
        get("approx_kl").abs() < 1e-6,
        "ratios off 1: KL {}",
        get("approx_kl")
    );
}
