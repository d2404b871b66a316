//! The metacontroller: Eq. 17, the KL, the low-rank controller, start at the base model, the
//! ablation switches, and what training may and may not change.

mod common;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tempo::Config;
use tempo::data::batch::SeqBatch;
use tempo::data::{Dataset, Kind};
use tempo::job::JobContext;
use tempo::stages::base::BaseModel;
use tempo::stages::meta::model::{Noise, integrate};
use tempo::stages::meta::train::{MetaModel, MetaParts, SelfSupervised, train};
use tempo::stages::meta::{BaseMode, Embedder};
use tempo::tensor::Tape;
use tempo::train::Objective;

fn config() -> Config {
    common::tiny_meta()
}

fn setup(c: &Config) -> (Dataset, MetaModel, BaseModel) {
    let d = tempo::stages::data::generate(c, Kind::DStar).unwrap();
    let base = BaseModel::new(&c.env, &c.base).unwrap();
    (d, MetaModel::new(c, base.clone()).unwrap(), base)
}

/// Metacontroller training on every trajectory of `d`.
fn train_on_all(
    c: &Config,
    model: &mut MetaModel,
    d: &Dataset,
) -> anyhow::Result<tempo::stages::meta::train::MetaParts> {
    let job = JobContext::detached(std::path::Path::new("meta-test"));
    train(c, model, d, (0..d.trajectories.len()).collect(), None, &job)
}

fn logits(model: &BaseModel, batch: &SeqBatch) -> Vec<f32> {
    let mut t = Tape::new(&model.store);
    let x = model.inputs(&mut t, batch);
    let y = model.forward(&mut t, x);
    t.value(y).to_vec()
}

#[test]
fn integration_takes_the_proposal_at_beta_one_and_holds_at_zero() {
    let mut t = Tape::without_params();
    let zt = t.input(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [2, 3]);
    let zp = t.input(&[-1.0, -2.0, -3.0, 0.5, 0.5, 0.5], [2, 3]);
    let ones = t.input(&[1.0; 3], [3, 1]);
    let beta = t.input(&[1.0, 0.0], [2, 1]);
    let z = integrate(&mut t, beta, zt, zp, ones);
    assert_eq!(t.value(z), &[1.0, 2.0, 3.0, 0.5, 0.5, 0.5]);
    let beta = t.input(&[0.25, 0.5], [2, 1]);
    let z = integrate(&mut t, beta, zt, zp, ones);
    assert_eq!(t.value(z), &[-0.5, -1.0, -1.5, 2.25, 2.75, 3.25]);
}

/// μ, log σ², β and z of `model` on `batch` without noise, as `[B, T, ·]` value vectors.
fn outputs(model: &MetaModel, batch: &SeqBatch) -> [Vec<f32>; 4] {
    let mut t = Tape::new(&model.base.store);
    let n_z = model.meta.cfg.n_z;
    let (_, out) = model.forward(&mut t, batch, &Noise::none(batch.batch, batch.steps, n_z));
    [out.mu, out.logvar, out.beta, out.z].map(|v| t.value(v).to_vec())
}

fn set_param(model: &mut MetaModel, name: &str, value: f32) {
    let id = model.base.store.id(name).unwrap();
    model.base.store.value_mut(id).fill(value);
}

/// Random weights in the decoder's up head (which starts at zero), so that U ≠ 0 and the action
/// distribution depends on the metacontroller.
fn perturb_up(model: &mut MetaModel, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in ["meta.decoder.up.weight", "meta.decoder.up.bias"] {
        let id = model.base.store.id(name).unwrap();
        for v in model.base.store.value_mut(id) {
            *v = 0.3 * tempo::tensor::params::normal(&mut rng);
        }
    }
}

/// `meta.layer` picks the residual the metacontroller reads and writes (docs/architecture.md,
/// "Controlled layer"). At every layer l = 0 … L: e_0 … e_{l−1} are the unmodified model's bit
/// for bit, e_l is the metacontroller's output on the unmodified e_l, and every stream above
/// it changes.
#[test]
fn the_metacontroller_reads_and_writes_exactly_its_layer() {
    let mut c = config();
    c.base.layers = 3;
    let d = tempo::stages::data::generate(&c, Kind::DStar).unwrap();
    let base = BaseModel::new(&c.env, &c.base).unwrap();
    let rows = [0, 1, 2];
    let batch = SeqBatch::new(&d, &rows, &base.input);
    let last: Vec<usize> = rows.iter().map(|&i| d.trajectories[i].len() - 1).collect();
    let noise = Noise::none(batch.batch, batch.steps, c.meta.n_z);
    // Entries whose bits differ (a count, not the vectors, in a failure message).
    let differ = |t: &Tape, a, b| {
        let (a, b) = (t.value(a), t.value(b));
        a.iter()
            .zip(b)
            .filter(|(x, y)| x.to_bits() != y.to_bits())
            .count()
    };
    for layer in 0..=c.base.layers {
        c.meta.layer = layer;
        let mut model = MetaModel::new(&c, base.clone()).unwrap();
        perturb_up(&mut model, 5);
        let mut t = Tape::new(&model.base.store);
        let (controlled, _) = model.residuals(&mut t, &batch, &noise);
        let x = model.base.inputs(&mut t, &batch);
        let plain = model.base.residuals(&mut t, x);
        assert_eq!(controlled.len(), c.base.layers + 1);
        for l in 0..layer {
            let n = differ(&t, controlled[l], plain[l]);
            assert_eq!(n, 0, "meta at {layer}: {n} entries of e_{l} changed");
        }
        let write = model
            .meta
            .forward(&mut t, plain[layer], &last, &noise)
            .e_hat;
        let n = differ(&t, controlled[layer], write);
        assert_eq!(
            n, 0,
            "meta at {layer}: e_{layer} is not its output on e_{layer} ({n})"
        );
        for l in layer..=c.base.layers {
            assert!(
                differ(&t, controlled[l], plain[l]) > 0,
                "meta at {layer}: e_{l} unchanged"
            );
        }
    }
}

#[test]
fn a_closed_switch_holds_the_first_code_and_an_open_one_takes_each_proposal() {
    let c = config();
    let (d, mut model, _) = setup(&c);
    let batch = SeqBatch::new(&d, &[0, 1], &model.base.input);
    let n = c.meta.n_z;
    // β_t = σ(−40 + small) ≈ 4e−18 for t ≥ 1: z_t = z_{t−1} = z_1 through Eq. 17.
    set_param(&mut model, "meta.switch.out.bias", -40.0);
    let [mu, _, beta, z] = outputs(&model, &batch);
    for b in 0..batch.batch {
        let first = b * batch.steps;
        for s in 1..d.trajectories[b].len() {
            let at = first + s;
            assert!(
                beta[at] < 1e-12,
                "β = {} (trajectory {b}, step {s})",
                beta[at]
            );
            for j in 0..n {
                assert!((z[at * n + j] - z[first * n + j]).abs() < 1e-6);
            }
            assert!((0..n).any(|j| mu[at * n + j] != mu[first * n + j]));
        }
    }
    // β_t = σ(40 + small) = 1: z_t = z̃_t = μ_t.
    set_param(&mut model, "meta.switch.out.bias", 40.0);
    let [mu, _, beta, z] = outputs(&model, &batch);
    for b in 0..batch.batch {
        for s in 0..d.trajectories[b].len() {
            let at = b * batch.steps + s;
            assert_eq!(beta[at], 1.0);
            for j in 0..n {
                assert!((z[at * n + j] - mu[at * n + j]).abs() < 1e-6);
            }
        }
    }
}

/// The configuration with each sequence embedder (two layers for `last` and `bidirectional`).
fn embedders() -> Vec<Config> {
    [
        (Embedder::Last, 2),
        (Embedder::Mean, 1),
        (Embedder::Bidirectional, 2),
        (Embedder::None, 1),
    ]
    .into_iter()
    .map(|(e, layers)| {
        let mut c = config();
        c.meta.n_s = 6;
        c.meta.embedder = e;
        c.meta.embedder_layers = layers;
        c
    })
    .collect()
}

#[test]
fn the_sequence_embedder_reads_the_whole_trajectory_unless_it_is_off() {
    for c in embedders() {
        let (d, model, _) = setup(&c);
        let batch = SeqBatch::new(&d, &[0], &model.base.input);
        let len = batch.steps;
        let mut late = batch.clone();
        for v in &mut late.inputs[(len - 1) * batch.input_dim..] {
            *v += 1.0;
        }
        let ([mu, ..], [mu_late, ..]) = (outputs(&model, &batch), outputs(&model, &late));
        let n = c.meta.n_z;
        let early = (len - 1) * n;
        if c.meta.embedder == Embedder::None {
            assert_eq!(
                &mu[..early],
                &mu_late[..early],
                "causal without an embedder"
            );
        } else {
            assert_ne!(
                &mu[..n],
                &mu_late[..n],
                "{:?}: the first step's posterior sees the last step",
                c.meta.embedder
            );
        }
    }
}

#[test]
fn padding_changes_no_trajectorys_outputs_or_per_step_losses() {
    for c in embedders() {
        let (d, mut model, _) = setup(&c);
        perturb_up(&mut model, 4);
        let lens: Vec<usize> = d.trajectories.iter().map(|t| t.len()).collect();
        let short = (0..lens.len()).min_by_key(|&i| lens[i]).unwrap();
        let long = (0..lens.len()).max_by_key(|&i| lens[i]).unwrap();
        assert!(lens[short] < lens[long]);
        let alone = SeqBatch::new(&d, &[short], &model.base.input);
        let padded = SeqBatch::new(&d, &[short, long], &model.base.input);
        let (a, p) = (outputs(&model, &alone), outputs(&model, &padded));
        for (k, width) in [c.meta.n_z, c.meta.n_z, 1, c.meta.n_z]
            .into_iter()
            .enumerate()
        {
            let real = lens[short] * width;
            for (x, y) in a[k][..real].iter().zip(&p[k][..real]) {
                assert!(
                    (x - y).abs() < 1e-5,
                    "{:?}: output {k}: {x} vs {y}",
                    c.meta.embedder
                );
            }
        }
        // Losses are means over real steps: the padded batch's is the step-weighted mean.
        let parts = |b: &SeqBatch| -> MetaParts {
            let mut t = Tape::new(&model.base.store);
            model
                .loss(&mut t, b, &Noise::none(b.batch, b.steps, c.meta.n_z), 0.1)
                .1
        };
        let long_alone = SeqBatch::new(&d, &[long], &model.base.input);
        let (ps, pl, pp) = (parts(&alone), parts(&long_alone), parts(&padded));
        let (ns, nl) = (lens[short] as f32, lens[long] as f32);
        for (s, l, both) in [(ps.nll, pl.nll, pp.nll), (ps.kl, pl.kl, pp.kl)] {
            let want = (s * ns + l * nl) / (ns + nl);
            assert!(
                (both - want).abs() <= 1e-5 * want.abs().max(1.0),
                "{both} vs {want}"
            );
        }
    }
}

#[test]
fn the_bidirectional_embedding_is_both_directions_final_states() {
    let mut c = config();
    c.meta.n_s = 6;
    c.meta.embedder = Embedder::Bidirectional;
    let (d, model, _) = setup(&c);
    let lens: Vec<usize> = d.trajectories.iter().map(|t| t.len()).collect();
    let rows = [
        (0..lens.len()).min_by_key(|&i| lens[i]).unwrap(),
        (0..lens.len()).max_by_key(|&i| lens[i]).unwrap(),
    ];
    let batch = SeqBatch::new(&d, &rows, &model.base.input);
    let store = &model.base.store;
    let mut t = Tape::new(store);
    let x = model.base.inputs(&mut t, &batch);
    let e = model.base.residuals(&mut t, x)[c.meta.layer];
    let last: Vec<usize> = rows.iter().map(|&i| lens[i] - 1).collect();
    let s = model.meta.embed(&mut t, e, &last).unwrap();
    let s = t.value(s).to_vec();
    let gru = |t: &mut Tape, prefix: &str| tempo::tensor::GruWeights {
        wih: t.param(store.id(&format!("{prefix}.weight_ih")).unwrap()),
        whh: t.param(store.id(&format!("{prefix}.weight_hh")).unwrap()),
        bih: t.param(store.id(&format!("{prefix}.bias_ih")).unwrap()),
        bhh: t.param(store.id(&format!("{prefix}.bias_hh")).unwrap()),
    };
    for (row, &len) in last
        .iter()
        .map(|l| l + 1)
        .collect::<Vec<_>>()
        .iter()
        .enumerate()
    {
        // Reference: the forward GRU over the real steps, the backward one over them reversed.
        let er = t.slice(e, 0, row, 1);
        let real = t.slice(er, 1, 0, len);
        let steps: Vec<_> = (0..len).rev().map(|s| t.slice(real, 1, s, 1)).collect();
        let reversed = t.concat(&steps, 1);
        let (wf, wb) = (
            gru(&mut t, "meta.embedder"),
            gru(&mut t, "meta.embedder.reverse"),
        );
        let (f, b) = (t.gru(real, None, wf), t.gru(reversed, None, wb));
        let want: Vec<f32> = [f, b]
            .iter()
            .flat_map(|&v| t.value(v)[(len - 1) * 3..len * 3].to_vec())
            .collect();
        for step in [0, len - 1] {
            let got = &s[(row * batch.steps + step) * 6..][..6];
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() < 1e-5,
                    "row {row}, step {step}: {got:?} vs {want:?}"
                );
            }
        }
    }
}

#[test]
fn the_code_centroids_are_the_mean_mid_segment_code_per_subgoal() {
    let c = config();
    let (d, mut model, _) = setup(&c);
    perturb_up(&mut model, 5);
    let (m, traces) = tempo::stages::meta::metrics::evaluate(&c, &model, &d, &[0, 1, 2, 3, 4, 5]);
    let n = c.meta.n_z;
    let mut sums = vec![(vec![0.0f64; n], 0usize); m.code_centroids.len()];
    for tr in &traces {
        for (start, end) in tr.segments() {
            let (sum, count) = &mut sums[tr.subgoals[end] as usize];
            for (s, &v) in sum.iter_mut().zip(&tr.z[(start + end) / 2]) {
                *s += v as f64;
            }
            *count += 1;
        }
    }
    assert!(sums.iter().filter(|(_, k)| *k > 0).count() >= 2);
    for ((sum, count), centroid) in sums.iter().zip(&m.code_centroids) {
        if *count == 0 {
            assert!(centroid.is_empty());
            continue;
        }
        for (s, c) in sum.iter().zip(centroid) {
            assert!((s / *count as f64 - c).abs() < 1e-9);
        }
    }
}

#[test]
fn the_observation_term_needs_its_head_and_adds_lambda_times_its_nll() {
    let mut c = config();
    c.meta.obs_weight = 0.5;
    let d = tempo::stages::data::generate(&c, Kind::DStar).unwrap();
    let base = BaseModel::new(&c.env, &c.base).unwrap();
    let Err(err) = MetaModel::new(&c, base) else {
        panic!("a base without an observation head was accepted")
    };
    let err = err.to_string();
    assert!(
        err.contains("meta.obs_weight") && err.contains("base.obs_weight"),
        "{err}"
    );
    c.base.obs_weight = 0.01;
    let model = MetaModel::new(&c, BaseModel::new(&c.env, &c.base).unwrap()).unwrap();
    let batch = SeqBatch::new(&d, &[0, 1], &model.base.input);
    let mut t = Tape::new(&model.base.store);
    let noise = Noise::none(batch.batch, batch.steps, c.meta.n_z);
    let (loss, p, _) = model.loss(&mut t, &batch, &noise, 0.2);
    assert!(p.obs > 0.0);
    let want = p.nll + 0.5 * p.obs + 0.2 * p.kl;
    assert!(
        (t.value(loss)[0] - want).abs() < 1e-5,
        "{} vs {want}",
        t.value(loss)[0]
    );
}

#[test]
fn the_meta_stage_refuses_a_run_without_held_out_trajectories() {
    let mut c = config();
    c.meta.base = BaseMode::Cotrain;
    let mut d = tempo::stages::data::generate(&c, Kind::DStar).unwrap();
    d.trajectories.truncate(3); // 3 × 0.1 rounds to no held-out trajectory
    let dir = tempfile::tempdir().unwrap();
    tempo::data::write_mcap(&dir.path().join(Kind::DStar.file_name()), &d, 0).unwrap();
    let out = dir.path().join("meta");
    let job = JobContext::detached(&out).with_upstream("data", dir.path());
    let err = tempo::stages::meta::run(&c, &job).unwrap_err().to_string();
    assert!(
        err.contains("meta.val_fraction") && err.contains("0 held out"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
}

#[test]
fn closed_form_kl_matches_a_monte_carlo_estimate() {
    let mu = [0.3f32, -1.2, 0.8];
    let logvar = [-0.5f32, 0.4, -1.5];
    let mut t = Tape::without_params();
    let (m, lv) = (t.input(&mu, [1, 3]), t.input(&logvar, [1, 3]));
    let kl = t.kl_std_normal(m, lv);
    let closed = t.value(kl)[0] as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let n = 200_000;
    let mut z = Vec::with_capacity(n * 3);
    for _ in 0..n {
        for j in 0..3 {
            z.push(mu[j] + (0.5 * logvar[j]).exp() * tempo::tensor::params::normal(&mut rng));
        }
    }
    let zv = t.input(&z, [n, 3]);
    let mus = t.input(&mu.repeat(n), [n, 3]);
    let lv_row = t.input(&logvar, [3]);
    let lq = t.gaussian_loglik(zv, mus, lv_row);
    let zero = t.input(&vec![0.0; n * 3], [n, 3]);
    let unit = t.input(&[0.0; 3], [3]);
    let lp = t.gaussian_loglik(zv, zero, unit);
    let mc: f64 = t
        .value(lq)
        .iter()
        .zip(t.value(lp))
        .map(|(&q, &p)| (q - p) as f64)
        .sum::<f64>()
        / n as f64;
    assert!(
        (mc - closed).abs() < 0.02,
        "Monte Carlo {mc} vs closed form {closed}"
    );
}

#[test]
fn a_fresh_metacontroller_leaves_the_base_model_unchanged() {
    let c = config();
    let (d, model, base) = setup(&c);
    let batch = SeqBatch::new(&d, &[0, 1, 2], &model.base.input);
    let mut t = Tape::new(&model.base.store);
    let noise = Noise::draw(
        batch.batch,
        batch.steps,
        c.meta.n_z,
        false,
        &mut ChaCha8Rng::seed_from_u64(1),
    );
    let (y, _) = model.forward(&mut t, &batch, &noise);
    assert_eq!(
        t.value(y),
        logits(&base, &batch),
        "the decoder's up head starts at zero"
    );
}

#[test]
fn the_low_rank_controller_equals_its_dense_matrix() {
    let c = config();
    let (_, mut model, _) = setup(&c);
    perturb_up(&mut model, 3);
    let (n, w, nz) = (5, model.meta.width, c.meta.n_z);
    let e: Vec<f32> = (0..n * w)
        .map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.1)
        .collect();
    let z: Vec<f32> = (0..n * nz)
        .map(|i| ((i * 5 % 7) as f32 - 3.0) * 0.3)
        .collect();
    let mut t = Tape::new(&model.base.store);
    let (ev, zv) = (t.input(&e, [1, n, w]), t.input(&z, [1, n, nz]));
    let e_hat = model.meta.steer.control(&mut t, ev, zv);
    let got = t.value(e_hat).to_vec();
    for s in 0..n {
        let u = model
            .meta
            .steer
            .dense_u(&model.base.store, &z[s * nz..(s + 1) * nz]);
        assert!(u.iter().any(|&x| x != 0.0));
        for i in 0..w {
            let want = e[s * w + i] + (0..w).map(|j| u[i * w + j] * e[s * w + j]).sum::<f32>();
            assert!((got[s * w + i] - want).abs() < 1e-5, "step {s}, row {i}");
        }
    }
}

#[test]
fn forced_switching_switches_every_step() {
    let mut c = config();
    c.meta.forced_switch = true;
    let (d, model, _) = setup(&c);
    let batch = SeqBatch::new(&d, &[0, 1], &model.base.input);
    let mut t = Tape::new(&model.base.store);
    let (_, out) = model.forward(
        &mut t,
        &batch,
        &Noise::none(batch.batch, batch.steps, c.meta.n_z),
    );
    assert!(t.value(out.beta).iter().all(|&b| b == 1.0));
    assert_eq!(
        t.value(out.z),
        t.value(out.mu),
        "β ≡ 1 and no noise: z_t = z̃_t = μ_t"
    );
    let (m, _) = tempo::stages::meta::metrics::evaluate(&c, &model, &d, &[0, 1, 2, 3]);
    let mean_len = (0..4).map(|i| d.trajectories[i].len()).sum::<usize>() as f64 / 4.0;
    assert_eq!(m.switches_per_trajectory, mean_len);
}

#[test]
fn the_first_step_always_takes_a_fresh_code() {
    let c = config();
    let (d, model, _) = setup(&c);
    let batch = SeqBatch::new(&d, &[0, 1, 2], &model.base.input);
    let mut t = Tape::new(&model.base.store);
    let (_, out) = model.forward(
        &mut t,
        &batch,
        &Noise::none(batch.batch, batch.steps, c.meta.n_z),
    );
    let (beta, z, mu) = (t.value(out.beta), t.value(out.z), t.value(out.mu));
    let n = c.meta.n_z;
    for b in 0..batch.batch {
        let first = b * batch.steps;
        assert_eq!(beta[first], 1.0, "β_1 ≡ 1 (trajectory {b})");
        assert_eq!(
            &z[first * n..(first + 1) * n],
            &mu[first * n..(first + 1) * n]
        );
        // Later steps are the learned switch's: strictly inside (0, 1) at initialisation.
        assert!(beta[first + 1] > 0.0 && beta[first + 1] < 1.0);
    }
}

#[test]
fn kl_warmup_holds_the_weight_at_zero_then_ramps_to_alpha() {
    use tempo::stages::meta::train::kl_ramp;
    assert_eq!(kl_ramp(0, 0), 1.0, "no warm-up: α from the first step");
    assert_eq!(kl_ramp(0, 100), 0.0);
    assert_eq!(kl_ramp(100, 100), 0.0);
    assert_eq!(kl_ramp(150, 100), 0.5);
    assert_eq!(kl_ramp(200, 100), 1.0);
    assert_eq!(kl_ramp(10_000, 100), 1.0);
}

#[test]
fn frozen_training_changes_only_the_metacontroller() {
    let c = config();
    let (d, mut model, _) = setup(&c);
    let before = model.base.store.clone();
    // The metacontroller gets a non-zero gradient through the frozen upper block.
    let batch = SeqBatch::new(&d, &[0, 1, 2, 3], &model.base.input);
    let mut t = Tape::new(&model.base.store);
    let (loss, _, _) = model.loss(
        &mut t,
        &batch,
        &Noise::none(batch.batch, batch.steps, c.meta.n_z),
        c.meta.kl_weight as f32,
    );
    let grads = t.backward(loss).unwrap();
    let up = model.base.store.id("meta.decoder.up.weight").unwrap();
    assert!(grads.get(up).unwrap().iter().any(|&g| g != 0.0));
    for (id, p) in model.base.store.iter() {
        if !p.name.starts_with("meta.") {
            assert!(
                grads.get(id).is_none(),
                "frozen `{}` has a gradient",
                p.name
            );
        }
    }
    drop(t);
    train_on_all(&c, &mut model, &d).unwrap();
    let changed = common::changed_only_under(&before, &model.base.store, "meta.");
    assert!(changed > 5, "{changed} metacontroller tensors changed");
}

#[test]
fn cotraining_updates_the_base() {
    let mut c = config();
    c.meta.base = BaseMode::Cotrain;
    let (d, mut model, _) = setup(&c);
    let id = model.base.store.id("blocks.0.attn.qkv.weight").unwrap();
    let before = model.base.store.value(id).to_vec();
    train_on_all(&c, &mut model, &d).unwrap();
    assert_ne!(model.base.store.value(id), &before[..]);
}

#[test]
fn a_nan_loss_stops_meta_training_naming_the_step() {
    let c = config();
    let (d, mut model, _) = setup(&c);
    let id = model.base.store.id("meta.encoder.out.bias").unwrap();
    model.base.store.value_mut(id)[0] = f32::NAN;
    let err = train_on_all(&c, &mut model, &d).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("diverged") && msg.contains("step 0"), "{msg}");
}

#[test]
fn traces_round_trip_through_mcap_and_render_the_switches() {
    let c = config();
    let (d, model, _) = setup(&c);
    let (_, traces) = tempo::stages::meta::metrics::evaluate(&c, &model, &d, &[0, 1, 2]);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("traces.mcap");
    tempo::stages::meta::traces::write_traces(&path, &traces).unwrap();
    let back = tempo::stages::meta::traces::read_traces(&path)
        .unwrap()
        .unwrap();
    assert_eq!(back.len(), traces.len());
    for (a, b) in traces.iter().zip(&back) {
        assert_eq!(a.index, b.index);
        assert_eq!(a.beta, b.beta);
        assert_eq!(a.z, b.z);
        assert_eq!(a.actions, b.actions);
        assert_eq!(a.subgoals, b.subgoals);
        assert_eq!(a.switches, b.switches);
        let text = b.render();
        let beta_row = text.lines().nth(1).unwrap().trim_start_matches("  β>0.5 ");
        assert!(
            beta_row.starts_with('|'),
            "β_1 ≡ 1 shows as a switch: {text}"
        );
        assert_eq!(beta_row.chars().count(), b.beta.len());
    }
    // A dataset file has no /meta channel.
    let data_path = dir.path().join("Dstar.mcap");
    tempo::data::write_mcap(&data_path, &d, 0).unwrap();
    assert!(
        tempo::stages::meta::traces::read_traces(&data_path)
            .unwrap()
            .is_none()
    );
}

#[test]
fn metacontroller_training_resumes_from_its_checkpoint_exactly() {
    let mut c = config();
    c.meta.gumbel = true; // the noise stream has both parts to replay
    c.meta.steps = 6;
    let d = tempo::stages::data::generate(&c, Kind::DStar).unwrap();
    let all: Vec<usize> = (0..d.trajectories.len()).collect();
    let fit = |steps: usize, dir: &std::path::Path| {
        let mut c = c.clone();
        c.meta.steps = steps;
        let base = BaseModel::new(&c.env, &c.base).unwrap();
        let mut m = MetaModel::new(&c, base).unwrap();
        let job = JobContext::detached(dir);
        train(&c, &mut m, &d, all.clone(), Some(dir), &job).unwrap();
        tempo::tensor::io::to_bytes(&m.base.store).unwrap()
    };
    let (straight, resumed) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let a = fit(6, straight.path());
    // The loop checkpoints at its last step: a 4-step fit is a checkpoint at step 4.
    fit(4, resumed.path());
    let b = fit(6, resumed.path());
    assert_eq!(a, b);
}

/// Eq. 3 is a mean over real steps (NLL and KL alike), so a step cut into shards, each with its
/// rows of the batch and of the noise and padded only to its own longest sequence, takes the
/// whole batch's gradient: under every embedder (each pools real steps only), the Gumbel switch
/// (its logistic noise cut with the rows) and forced switching, with U ≠ 0 so that the switch,
/// the encoder and the embedder are in the NLL's gradient.
#[test]
fn a_sharded_step_takes_the_whole_batch_gradient() {
    let mut configs = embedders();
    let (mut gumbel, mut forced) = (config(), config());
    gumbel.meta.gumbel = true;
    forced.meta.forced_switch = true;
    configs.extend([gumbel, forced]);
    for mut c in configs {
        let m = &c.meta;
        // Printed with the failure's output.
        println!(
            "{:?}, gumbel {}, forced {}",
            m.embedder, m.gumbel, m.forced_switch
        );
        c.meta.kl_warmup = 0; // α from step 0: the KL's gradient is part of the check
        c.meta.kl_weight = 0.5;
        c.meta.batch = 7;
        let (d, mut model, _) = setup(&c);
        perturb_up(&mut model, 3);
        let all = (0..d.trajectories.len()).collect();
        let mut objective = SelfSupervised::new(&c, &model, &d, all);
        let batch = objective.batch(&model, 0).unwrap();
        let lengths = batch.0.lengths();
        assert!(lengths.iter().any(|&l| l != lengths[0]), "{lengths:?}");
        common::assert_shards_take_the_batch_gradient(&model, &objective, &batch, 7);
    }
}
