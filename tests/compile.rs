//! CompILE: the segment masks, the relaxed boundaries, both KL terms against their closed forms,
//! gradients against finite differences, the recovery of a toy segmentation (repeated symbols,
//! as in Kipf et al. 2019), and the grid model's causal switch and its use by internal RL.

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tempo::data::Kind;
use tempo::data::batch::SeqBatch;
use tempo::eval::boundaries::BoundaryCounts;
use tempo::job::JobContext;
use tempo::nn::{Mlp, TransformerConfig};
use tempo::stages::base::BaseModel;
use tempo::stages::compile::model::{SegNoise, Segmenter, SegmenterSpec, length_prior};
use tempo::stages::compile::train::{CompileModel, train};
use tempo::stages::rl::internal::InternalEnv;
use tempo::tensor::gradcheck::check_params;
use tempo::tensor::{Init, ParamStore, Tape, Unary, Var};
use tempo::train::{Objective, Scalars, Schedule, Trainable, fit};

/// Symbols 1…5 (0 is padding) in one-hot inputs.
const SYMBOLS: usize = 6;

fn spec(segments: usize, temperature: f32) -> SegmenterSpec {
    SegmenterSpec {
        segments,
        n_z: 8,
        head_hidden: 32,
        temperature,
        prior_rate: 3.0,
    }
}

fn encoder(d: usize) -> TransformerConfig {
    TransformerConfig {
        obs: SYMBOLS,
        d,
        layers: 2,
        heads: 2,
        mlp_mult: 2,
        classes: 0,
        max_len: 16,
        rel_buckets: 0,
        abs_pos: true,
        init_scale: 1.0,
        act: Unary::Relu,
    }
}

/// The toy data: `segments` distinct symbols, each repeated 1–4 times (the CompILE paper's
/// task); returns the sequences and the steps where a new segment starts (t ≥ 1).
fn toy(b: usize, segments: usize, rng: &mut impl Rng) -> (Vec<Vec<usize>>, Vec<Vec<usize>>) {
    let (mut seqs, mut starts) = (vec![], vec![]);
    for _ in 0..b {
        let mut pool: Vec<usize> = (1..SYMBOLS).collect();
        let (mut seq, mut st) = (vec![], vec![]);
        for i in 0..segments {
            let sym = pool.remove(rng.random_range(0..pool.len()));
            if i > 0 {
                st.push(seq.len());
            }
            seq.extend(std::iter::repeat_n(sym, rng.random_range(1..=4)));
        }
        seqs.push(seq);
        starts.push(st);
    }
    (seqs, starts)
}

/// One-hot `[B, T, SYMBOLS]` (padding left at zero) and the lengths.
fn one_hot(seqs: &[Vec<usize>]) -> (Vec<f32>, usize, Vec<usize>) {
    let steps = seqs.iter().map(Vec::len).max().unwrap();
    let mut x = vec![0.0; seqs.len() * steps * SYMBOLS];
    for (b, s) in seqs.iter().enumerate() {
        for (t, &sym) in s.iter().enumerate() {
            x[(b * steps + t) * SYMBOLS + sym] = 1.0;
        }
    }
    (x, steps, seqs.iter().map(Vec::len).collect())
}

/// The toy model: the segmenter and an MLP decoder z → symbol logits (repeated over the segment).
#[derive(Clone)]
struct Toy {
    store: ParamStore,
    seg: Segmenter,
    dec: Mlp,
}

impl Toy {
    fn new(spec: SegmenterSpec, seed: u64) -> Toy {
        let mut store = ParamStore::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let seg = Segmenter::new(&mut store, "toy", spec, encoder(32), &mut rng).unwrap();
        let dec = Mlp::relu(
            &mut store,
            "toy.dec",
            [spec.n_z, 32, SYMBOLS],
            [Init::fan_in(1.0), Init::fan_in(1.0)],
            &mut rng,
        )
        .unwrap();
        Toy { store, seg, dec }
    }

    /// The loss (NLL + 0.1 KL_z + 0.1 KL_b per sequence, the original's weights), the segment
    /// probabilities' values and each segment's decoded symbol.
    fn loss(
        &self,
        t: &mut Tape,
        seqs: &[Vec<usize>],
        noise: Option<&SegNoise>,
    ) -> (Var, Vec<Vec<f32>>, Vec<Vec<usize>>) {
        let (x, steps, lens) = one_hot(seqs);
        let b = seqs.len();
        let xv = t.input(&x, [b, steps, SYMBOLS]);
        let seg = self.seg.forward(t, xv, &lens, noise);
        let mut terms = vec![];
        let targets: Vec<u32> = (0..b * steps)
            .map(|k| seqs[k / steps].get(k % steps).copied().unwrap_or(0) as u32)
            .collect();
        let mut decoded = vec![];
        for (i, &z) in seg.z.iter().enumerate() {
            let logits = self.dec.forward(t, z);
            decoded.push(
                t.value(logits)
                    .chunks(SYMBOLS)
                    .map(tempo::stages::base::model::argmax)
                    .collect(),
            );
            // Repeat each sequence's logits over its steps: ones [B, T, 1] × logits [B, 1, S].
            let l3 = t.reshape(logits, [b, 1, SYMBOLS]);
            let ones = t.input(&vec![1.0; b * steps], [b, steps, 1]);
            let rep = t.bmm(ones, l3, false, false);
            let lp = t.log_prob(rep, &targets);
            terms.push(t.mul(lp, seg.probs[i]));
        }
        let all = t.concat(&terms, 0);
        let ll = t.sum(all);
        let nll = t.scale(ll, -1.0 / b as f32);
        let kz = t.scale(seg.kl_z, 0.1 / b as f32);
        let kb = t.scale(seg.kl_b, 0.1 / b as f32);
        let loss = t.add(nll, kz);
        let loss = t.add(loss, kb);
        let probs = seg.probs.iter().map(|&p| t.value(p).to_vec()).collect();
        (loss, probs, decoded)
    }
}

impl Trainable for Toy {
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }
}

/// Fresh toy sequences every step.
struct ToyData {
    rng: ChaCha8Rng,
    segments: usize,
}

impl Objective<Toy> for ToyData {
    type Batch = (Vec<Vec<usize>>, SegNoise);
    fn batch(&mut self, m: &Toy, _step: usize) -> anyhow::Result<Self::Batch> {
        let (seqs, _) = toy(128, self.segments, &mut self.rng);
        let steps = seqs.iter().map(Vec::len).max().unwrap();
        let noise = SegNoise::draw(&m.seg.spec, seqs.len(), steps, &mut self.rng);
        Ok((seqs, noise))
    }
    fn skip(&mut self, _step: usize) {
        unreachable!("the toy fit is never resumed")
    }
    fn loss(&self, m: &Toy, t: &mut Tape, (seqs, noise): &Self::Batch, _: usize) -> (Var, Scalars) {
        let (loss, _, _) = m.loss(t, seqs, Some(noise));
        let v = t.value(loss)[0];
        (loss, vec![("loss", v)])
    }
}

#[test]
fn the_segment_masks_partition_every_sequence() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for segments in [1, 2, 4] {
        let toy_model = Toy::new(spec(segments, 1.0), 11);
        let (seqs, _) = toy(9, 3, &mut rng);
        let steps = seqs.iter().map(Vec::len).max().unwrap();
        let noise = SegNoise::draw(&toy_model.seg.spec, 9, steps, &mut rng);
        for noise in [Some(&noise), None] {
            let mut t = Tape::new(&toy_model.store);
            let (_, probs, _) = toy_model.loss(&mut t, &seqs, noise);
            assert_eq!(probs.len(), segments);
            for (b, s) in seqs.iter().enumerate() {
                for step in 0..steps {
                    let total: f32 = probs.iter().map(|p| p[b * steps + step]).sum();
                    let want = if step < s.len() { 1.0 } else { 0.0 };
                    assert!(
                        (total - want).abs() < 1e-5,
                        "M = {segments}, sequence {b} step {step}: Σ p = {total}"
                    );
                    assert!(probs.iter().all(|p| p[b * steps + step] >= -1e-6));
                }
            }
        }
    }
}

#[test]
fn at_a_low_temperature_the_relaxed_boundaries_are_one_hot() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (seqs, _) = toy(16, 3, &mut rng);
    let (x, steps, lens) = one_hot(&seqs);
    for (tau, one_hot_like) in [(1e-5f32, true), (5.0, false)] {
        let m = Toy::new(spec(3, tau), 5);
        let noise = SegNoise::draw(&m.seg.spec, 16, steps, &mut rng);
        let mut t = Tape::new(&m.store);
        let xv = t.input(&x, [16, steps, SYMBOLS]);
        let seg = m.seg.forward(&mut t, xv, &lens, Some(&noise));
        for &b in &seg.boundaries {
            for (row, len) in t.value(b).chunks(steps).zip(&lens) {
                let max = row.iter().cloned().fold(0.0f32, f32::max);
                let sum: f32 = row.iter().sum();
                assert!((sum - 1.0).abs() < 1e-4, "a boundary sums to {sum}");
                // Never at step 0 or on padding.
                assert_eq!(row[0], 0.0);
                assert!(row[*len..].iter().all(|&v| v == 0.0));
                if one_hot_like {
                    assert!(max > 0.99, "τ = {tau}: max {max}");
                } else {
                    assert!(max < 0.99, "τ = {tau}: already one-hot ({max})");
                }
            }
        }
    }
}

#[test]
fn the_kl_terms_match_their_closed_forms() {
    // The prior: Poisson(λ) renormalised over 1 … len−1.
    let (len, rate) = (5usize, 3.0f64);
    let pois: Vec<f64> = (1..len)
        .map(|k| rate.powi(k as i32) * (-rate).exp() / (1..=k).product::<usize>() as f64)
        .collect();
    let total: f64 = pois.iter().sum();
    let prior = length_prior(len, rate);
    assert_eq!(prior[0], 0.0);
    for k in 1..len {
        let want = (pois[k - 1] / total).ln();
        assert!(
            (prior[k] as f64 - want).abs() < 1e-5,
            "ln π({k}) = {} vs {want}",
            prior[k]
        );
    }
    assert_eq!(length_prior(1, rate), vec![0.0]);
    // KL_b = M · KL(q_0 ‖ π) and KL_z = Σ_i ½ Σ (σ² + μ² − 1 − ln σ²), from the pass's own
    // logits and posteriors.
    let m = Toy::new(spec(3, 1.0), 7);
    let seqs = vec![vec![1, 1, 2, 2, 3], vec![4, 5, 5]];
    let (x, steps, lens) = one_hot(&seqs);
    let mut t = Tape::new(&m.store);
    let xv = t.input(&x, [2, steps, SYMBOLS]);
    let seg = m.seg.forward(&mut t, xv, &lens, None);
    let mut kl_z = 0.0f64;
    for (&mu, &lv) in seg.mu.iter().zip(&seg.logvar) {
        for (&mu, &lv) in t.value(mu).iter().zip(t.value(lv)) {
            let (mu, lv) = (mu as f64, lv as f64);
            kl_z += 0.5 * (lv.exp() + mu * mu - 1.0 - lv);
        }
    }
    let got = t.value(seg.kl_z)[0] as f64;
    assert!(
        (got - kl_z).abs() < 1e-4 * kl_z.max(1.0),
        "KL_z {got} vs {kl_z}"
    );
    // q_0 from the first boundary's logits: recompute them from the evaluation pass's one-hot
    // (its arg max) is not enough, so the KL is checked on a pass with hand-set boundary logits
    // below; here it must be non-negative and finite.
    let kl_b = t.value(seg.kl_b)[0];
    assert!(kl_b.is_finite() && kl_b >= 0.0, "KL_b = {kl_b}");
}

#[test]
fn kl_b_is_m_times_the_first_boundarys_kl_to_the_length_prior() {
    // With the boundary head's output layer zeroed, ℓ_0 is the same at every valid position: q_0
    // is uniform over 1 … len−1 and KL(q_0 ‖ π) = Σ_t (1/n)(ln(1/n) − ln π(t)).
    let mut m = Toy::new(spec(3, 1.0), 8);
    for name in ["toy.head_b.out.weight", "toy.head_b.out.bias"] {
        let id = m.store.id(name).unwrap();
        m.store.value_mut(id).fill(0.0);
    }
    let seqs = vec![vec![1, 1, 2, 2, 3, 3], vec![4, 5, 5, 1]];
    let (x, steps, lens) = one_hot(&seqs);
    let mut t = Tape::new(&m.store);
    let xv = t.input(&x, [2, steps, SYMBOLS]);
    let seg = m.seg.forward(&mut t, xv, &lens, None);
    let mut want = 0.0f64;
    for &len in &lens {
        let prior = length_prior(len, 3.0);
        let n = (len - 1) as f64;
        want += (1..len)
            .map(|k| (1.0 / n) * ((1.0 / n).ln() - prior[k] as f64))
            .sum::<f64>();
    }
    want *= 3.0;
    let got = t.value(seg.kl_b)[0] as f64;
    assert!((got - want).abs() < 1e-5, "KL_b {got} vs {want}");
}

#[test]
fn segmenter_gradients_match_finite_differences() {
    // GELU everywhere (smooth: no ReLU kink inside a finite-difference step), every parameter
    // moved off its 0/1 initialisation, and every output under a random weighting: the segment
    // probabilities, the codes and both KL terms.
    let s = SegmenterSpec {
        n_z: 3,
        head_hidden: 6,
        ..spec(3, 1.0)
    };
    let mut store = ParamStore::new();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let enc = TransformerConfig {
        act: Unary::Gelu,
        layers: 1,
        ..encoder(8)
    };
    let seg = Segmenter::new(&mut store, "toy", s, enc, &mut rng)
        .unwrap()
        .with_head_activation(Unary::Gelu);
    let ids: Vec<_> = store.iter().map(|(id, _)| id).collect();
    for id in ids {
        let noise = tempo::tensor::gradcheck::Input::randn(
            store.get(id).shape,
            0.1,
            0.0,
            id.index() as u64,
        )
        .data;
        store
            .value_mut(id)
            .iter_mut()
            .zip(noise)
            .for_each(|(v, n)| *v += n);
    }
    let seqs = vec![vec![1, 1, 2, 3, 3], vec![4, 4, 5], vec![2, 3, 3, 3, 1, 1]];
    let noise = SegNoise::draw(&seg.spec, 3, 6, &mut rng);
    let f = |t: &mut Tape| {
        let (x, steps, lens) = one_hot(&seqs);
        let xv = t.input(&x, [3, steps, SYMBOLS]);
        let out = seg.forward(t, xv, &lens, Some(&noise));
        let mut parts: Vec<Var> = out
            .probs
            .iter()
            .map(|&p| t.reshape(p, [3 * steps]))
            .collect();
        parts.extend(out.z.iter().map(|&z| t.reshape(z, [3 * s.n_z])));
        parts.push(t.reshape(out.kl_z, [1]));
        parts.push(t.reshape(out.kl_b, [1]));
        t.concat(&parts, 0)
    };
    // Through M encoder passes the f32 finite differences are good to a few
    // per cent (each op is checked to 1% in tests/core_ops.rs). The boundary head's output bias
    // shifts every logit of a softmax alike: its true gradient is 0.
    for (name, c) in check_params(&store, &f, 1e-2, 2, 12) {
        if name == "toy.head_b.out.bias" {
            assert!(
                c.numeric < 1e-3,
                "{name}: |numeric| {:.2e}, not 0",
                c.numeric
            );
            continue;
        }
        assert!(
            c.rel_err < 5e-2 && c.numeric > 1e-4,
            "{name}: rel err {:.2e} (|numeric| {:.2e})",
            c.rel_err,
            c.numeric
        );
    }
}

#[test]
fn it_recovers_the_segments_of_repeated_symbols() {
    // Seeds 1, 5 and 9 gave F1 1.000, 0.964, 1.000 and accuracy 1.000, 0.980, 1.000.
    let mut m = Toy::new(spec(3, 1.0), 1);
    let mut data = ToyData {
        rng: ChaCha8Rng::seed_from_u64(2),
        segments: 3,
    };
    let schedule = Schedule::new("toy", 1500, 3e-3, 0.0);
    let job = JobContext::detached(std::path::Path::new("compile-toy"));
    fit(&mut m, &mut data, &schedule, None, &job).unwrap();
    // Held-out sequences, evaluation pass: boundaries where the arg-max segment changes.
    let (seqs, starts) = toy(500, 3, &mut ChaCha8Rng::seed_from_u64(99));
    let steps = seqs.iter().map(Vec::len).max().unwrap();
    let mut t = Tape::new(&m.store);
    t.set_grad_enabled(false);
    let (_, probs, decoded) = m.loss(&mut t, &seqs, None);
    let (mut counts, mut correct, mut total) = (BoundaryCounts::default(), 0, 0);
    for (b, s) in seqs.iter().enumerate() {
        let segment: Vec<usize> = (0..s.len())
            .map(|step| {
                (0..probs.len())
                    .max_by(|&i, &j| {
                        probs[i][b * steps + step].total_cmp(&probs[j][b * steps + step])
                    })
                    .unwrap()
            })
            .collect();
        let found: Vec<usize> = (1..s.len())
            .filter(|&k| segment[k] != segment[k - 1])
            .collect();
        counts.add(&found, &starts[b], 0);
        for (step, &sym) in s.iter().enumerate() {
            correct += (decoded[segment[step]][b] == sym) as usize;
            total += 1;
        }
    }
    let accuracy = correct as f64 / total as f64;
    eprintln!(
        "toy: boundary F1 {:.3}, reconstruction accuracy {accuracy:.3}",
        counts.f1()
    );
    assert!(
        counts.f1() >= 0.95 && accuracy >= 0.95,
        "boundary F1 {:.3}, reconstruction accuracy {accuracy:.3}",
        counts.f1()
    );
}

#[test]
fn the_balanced_switch_loss_is_least_at_one_half_for_a_switch_blind_to_its_inputs() {
    // One start in four steps: with the positives weighted 3:1, a constant logit ℓ pays
    // (3 softplus(−ℓ) + 3 softplus(ℓ)) / 4, least at ℓ = 0 (σ = ½), and 6 ln 2 / 4 there.
    let (y, w) = ([1.0, 0.0, 0.0, 0.0], [1.0; 4]);
    let at = |l: f32| {
        let mut t = Tape::without_params();
        let logit = t.input(&[l; 4], [1, 4]);
        let v = tempo::stages::compile::train::bce(&mut t, logit, &y, &w);
        t.value(v)[0]
    };
    assert!(
        (at(0.0) - 6.0 * 2f32.ln() / 4.0).abs() < 1e-6,
        "{}",
        at(0.0)
    );
    assert!(at(-0.2) > at(0.0) && at(0.2) > at(0.0));
    // Unbalanced it would sit at σ = ¼; balanced, the minimum does not move with the weights of
    // masked steps.
    let masked = {
        let mut t = Tape::without_params();
        let logit = t.input(&[0.0, 0.0, 0.0, 0.0, 5.0], [1, 5]);
        let v = tempo::stages::compile::train::bce(
            &mut t,
            logit,
            &[1.0, 0.0, 0.0, 0.0, 1.0],
            &[1.0, 1.0, 1.0, 1.0, 0.0],
        );
        t.value(v)[0]
    };
    assert!((masked - at(0.0)).abs() < 1e-6);
}

#[test]
fn the_grid_model_trains_and_its_causal_switch_learns_compiles_boundaries() {
    let mut c = common::tiny_meta();
    c.compile.layer = 1;
    c.compile.rank = 4;
    c.compile.n_z = 3;
    c.compile.head_hidden = 8;
    c.compile.decoder_hidden = 8;
    c.compile.switch_hidden = 8;
    c.compile.n_h = 6;
    c.compile.steps = 30;
    c.compile.batch = 4;
    c.compile.kl_warmup = 0;
    let d = tempo::stages::data::generate(&c, Kind::DStar).unwrap();
    let base = BaseModel::new(&c.env, &c.base).unwrap();
    let mut model = CompileModel::new(&c, base.clone()).unwrap();
    let all: Vec<usize> = (0..d.trajectories.len()).collect();
    let batch = SeqBatch::new(&d, &all, &model.base.input);
    let parts = |m: &CompileModel| {
        let mut t = Tape::new(&m.base.store);
        t.set_grad_enabled(false);
        m.loss(&mut t, &batch, None, 1.0).1
    };
    let before = parts(&model);
    let untrained = model.base.store.clone();
    let job = JobContext::detached(std::path::Path::new("compile-test"));
    train(&mut model, &d, all, None, &job).unwrap();
    let after = parts(&model);
    assert!(
        after.switch < before.switch,
        "the causal switch's cross-entropy did not fall: {} → {}",
        before.switch,
        after.switch
    );
    // The frozen base is untouched.
    assert!(common::changed_only_under(&untrained, &model.base.store, "compile.") > 0);
    // Internal RL's environment runs on CompILE's steering: every abstract step ends at a switch
    // of its causal switch (β ≥ 0.5) or with the episode.
    let tasks = tempo::stages::one_task(c.env.rules().as_ref(), "rl.task", "post").unwrap();
    let mut env = InternalEnv::new(&model.base, &model.steer, vec![tasks], 0.5, true);
    env.reset(6, 1, 2).unwrap();
    let codes = vec![0.3; 6 * c.compile.n_z];
    let mut ended = 0;
    while !env.finished() {
        for e in env.step(&codes).to_vec() {
            assert!(e.raw_steps >= 1);
            assert!(
                e.done || env.beta()[e.slot] >= 0.5,
                "{e:?} ended without a switch"
            );
            ended += e.done as usize;
        }
    }
    assert_eq!(ended, 6);
    // The up head starts at zero, so the untrained model is the base model under every code.
    let fresh = CompileModel::new(&c, base.clone()).unwrap();
    let mut t = Tape::new(&fresh.base.store);
    let out = fresh.forward(&mut t, &batch, None);
    let mut tb = Tape::new(&base.store);
    let x = base.inputs(&mut tb, &batch);
    let plain = base.forward(&mut tb, x);
    let n = tb.value(plain).len();
    for i in 0..c.compile.segments {
        assert_eq!(&t.value(out.logits)[i * n..(i + 1) * n], tb.value(plain));
    }
}

#[test]
fn a_controlled_layer_the_base_lacks_is_refused_naming_the_key() {
    for key in ["compile.layer", "meta.layer"] {
        let e = tempo::Config::resolve(
            tempo::config::Preset::Ci,
            tempo::env::EnvKind::Grid,
            &[format!("{key}=9")],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(key) && e.contains("layer 9 does not exist: the base has layers 0..=4"),
            "{e}"
        );
    }
}
