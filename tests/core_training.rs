//! The core's training and inference pieces: composite gradient checks (a 2-layer transformer, a
//! GRU stack), frozen parameters, AdamW against a hand-computed step, gradient clipping,
//! safetensors round trips, incremental stepping against the full forward, determinism, and
//! buffer reuse.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tempo::nn::{LowRank, Transformer, TransformerConfig};
use tempo::tensor::gradcheck::{Input, check_params};
use tempo::tensor::infer::{KvCache, gru_step, scan_step};
use tempo::tensor::{
    AdamW, GruRefs, GruWeights, Init, ParamStore, RelBias, Tape, Unary, clip_grad_norm, io, pool,
    t5_buckets,
};

fn cfg(layers: usize, rel_buckets: usize) -> TransformerConfig {
    TransformerConfig {
        obs: 5,
        d: 8,
        layers,
        heads: 2,
        mlp_mult: 4,
        classes: 3,
        max_len: 12,
        rel_buckets,
        abs_pos: true,
        init_scale: 0.1,
        act: Unary::Gelu,
    }
}

fn batch(b: usize, t: usize, obs: usize, seed: u64) -> (Vec<f32>, Vec<u32>) {
    let x = Input::randn([b, t, obs], 1.0, 0.0, seed).data;
    let y = (0..b * t).map(|i| (i * 5 % 3) as u32).collect();
    (x, y)
}

fn model(layers: usize, rel: usize, seed: u64) -> (ParamStore, Transformer) {
    let mut store = ParamStore::new();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let m = Transformer::new(&mut store, cfg(layers, rel), &mut rng).unwrap();
    // Perturb the zero/one initialisations so every gradient is generic.
    let ids: Vec<_> = store.iter().map(|(id, _)| id).collect();
    for id in ids {
        // Bias tables at unit scale, so that their (otherwise small) gradients stand well above
        // the f32 noise of the finite differences.
        let scale = if store.get(id).name.ends_with("rel_bias") {
            1.0
        } else {
            0.1
        };
        let noise = Input::randn(store.get(id).shape, scale, 0.0, id.index() as u64).data;
        store
            .value_mut(id)
            .iter_mut()
            .zip(noise)
            .for_each(|(v, n)| *v += n);
    }
    (store, m)
}

#[test]
fn two_layer_transformer_matches_finite_differences() {
    let (store, m) = model(2, 6, 1);
    let (x, _) = batch(2, 7, 5, 2);
    // GELU: smooth, so no ReLU kink falls inside a finite-difference step. All logits under a
    // random weighting (more signal than one scalar loss; the loss itself is
    // checked per op).
    let f = |t: &mut Tape| {
        let obs = t.input(&x, [2, 7, 5]);
        m.forward(t, obs)
    };
    for (name, c) in check_params(&store, &f, 1e-2, 2, 3) {
        assert!(c.rel_err < 1e-2 && c.numeric > 1e-4, "{name}: {c:?}");
    }
}

#[test]
fn gru_stack_matches_finite_differences() {
    let mut store = ParamStore::new();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut layers = Vec::new();
    for (l, (i, h)) in [(3, 6), (6, 4)].into_iter().enumerate() {
        let p = format!("gru.{l}");
        let ids = [
            store
                .add(
                    &format!("{p}.weight_ih"),
                    [3 * h, i],
                    Init::Normal(0.5),
                    &mut rng,
                )
                .unwrap(),
            store
                .add(
                    &format!("{p}.weight_hh"),
                    [3 * h, h],
                    Init::Normal(0.5),
                    &mut rng,
                )
                .unwrap(),
            store
                .add(
                    &format!("{p}.bias_ih"),
                    [3 * h],
                    Init::Normal(0.3),
                    &mut rng,
                )
                .unwrap(),
            store
                .add(
                    &format!("{p}.bias_hh"),
                    [3 * h],
                    Init::Normal(0.3),
                    &mut rng,
                )
                .unwrap(),
        ];
        layers.push(ids);
    }
    let head = store
        .add("head.weight", [2, 4], Init::Normal(0.5), &mut rng)
        .unwrap();
    let x = Input::randn([3, 6, 3], 1.0, 0.0, 5).data;
    let f = |t: &mut Tape| {
        let mut h = t.input(&x, [3, 6, 3]);
        for ids in &layers {
            let w = GruWeights {
                wih: t.param(ids[0]),
                whh: t.param(ids[1]),
                bih: t.param(ids[2]),
                bhh: t.param(ids[3]),
            };
            h = t.gru(h, None, w);
        }
        let hw = t.param(head);
        t.linear(h, hw, None)
    };
    for (name, c) in check_params(&store, &f, 1e-2, 3, 6) {
        assert!(c.rel_err < 1e-2 && c.numeric > 1e-4, "{name}: {c:?}");
    }
}

#[test]
fn frozen_parameters_get_no_gradient_and_do_not_move() {
    let (mut store, m) = model(2, 6, 7);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let ctrl = LowRank::new(
        &mut store,
        "controller",
        [8, 3],
        [Init::fan_in(0.1); 2],
        &mut rng,
    )
    .unwrap();
    let frozen = store.set_frozen_prefix("", true) - 2;
    store.set_frozen_prefix("controller.", false);
    assert!(frozen > 10);
    let before = store.clone();
    let (x, y) = batch(2, 6, 5, 9);
    let mut opt = AdamW::new(1e-2, 0.1);
    for _ in 0..2 {
        let mut t = Tape::new(&store);
        let obs = t.input(&x, [2, 6, 5]);
        let e = m.embed(&mut t, obs);
        let e = m.blocks(&mut t, e, 0, 1);
        assert!(
            !t.requires_grad(e),
            "frozen lower half must need no gradient"
        );
        let e = ctrl.apply(&mut t, e);
        let e = m.blocks(&mut t, e, 1, 2);
        let logits = m.head(&mut t, e);
        let loss = t.cross_entropy(logits, &y, None);
        let grads = t.backward(loss).unwrap();
        for (id, p) in store.iter() {
            assert_eq!(
                grads.get(id).is_some(),
                !p.frozen,
                "{}: gradient buffer iff trainable",
                p.name
            );
        }
        assert!(
            grads
                .get(store.id("controller.down.weight").unwrap())
                .unwrap()
                .iter()
                .any(|g| *g != 0.0)
        );
        opt.step(&mut store, &grads);
    }
    for (id, p) in store.iter() {
        let unchanged = p.value == before.get(id).value;
        assert_eq!(unchanged, p.frozen, "{}", p.name);
    }
}

#[test]
fn no_grad_mode_records_nothing_to_differentiate() {
    let (store, m) = model(1, 0, 10);
    let (x, y) = batch(1, 4, 5, 11);
    let mut t = Tape::new(&store);
    t.set_grad_enabled(false);
    let obs = t.input(&x, [1, 4, 5]);
    let logits = m.forward(&mut t, obs);
    let loss = t.cross_entropy(logits, &y, None);
    assert!(t.backward(loss).is_err());
}

#[test]
fn adamw_matches_a_hand_computed_step() {
    let mut store = ParamStore::new();
    let id = store.insert("w", [2], vec![1.0, -2.0]).unwrap();
    let mut opt = AdamW::new(0.1, 0.01);
    let grads_for = |store: &ParamStore, g: [f32; 2]| {
        let mut t = Tape::new(store);
        let w = t.param(id);
        let c = t.input(&g, [2]);
        let p = t.mul(w, c);
        let l = t.sum(p);
        t.backward(l).unwrap()
    };
    let g1 = [0.5f32, -1.0];
    let grads = grads_for(&store, g1);
    assert_eq!(grads.get(id).unwrap(), &g1);
    opt.step(&mut store, &grads);
    // Step 1 by hand (f64): m = 0.1 g, v = 0.001 g², m̂ = g, v̂ = g², update = lr·g/(|g| + ε).
    let (lr, wd, eps) = (0.1f64, 0.01f64, 1e-8f64);
    let mut expect = [1.0f64, -2.0];
    let mut m = [0.0f64; 2];
    let mut v = [0.0f64; 2];
    for (step, g) in [(1, g1), (2, [-0.25f32, 2.0])] {
        if step == 2 {
            let grads = grads_for(&store, g);
            opt.step(&mut store, &grads);
        }
        for j in 0..2 {
            let gj = f64::from(g[j]);
            m[j] = 0.9 * m[j] + 0.1 * gj;
            v[j] = 0.999 * v[j] + 0.001 * gj * gj;
            expect[j] *= 1.0 - lr * wd;
            let mh = m[j] / (1.0 - 0.9f64.powi(step));
            let vh = v[j] / (1.0 - 0.999f64.powi(step));
            expect[j] -= lr * mh / (vh.sqrt() + eps);
        }
        for (j, &want) in expect.iter().enumerate() {
            let got = f64::from(store.value(id)[j]);
            assert!(
                (got - want).abs() < 1e-6,
                "step {step} elem {j}: {got} vs {want}"
            );
        }
    }
}

#[test]
fn clipping_scales_to_the_global_norm() {
    let mut store = ParamStore::new();
    let a = store.insert("a", [2], vec![3.0, 0.0]).unwrap();
    let b = store.insert("b", [1], vec![4.0]).unwrap();
    let mut t = Tape::new(&store);
    let (va, vb) = (t.param(a), t.param(b));
    let (sa, sb) = (t.mul(va, va), t.mul(vb, vb));
    let (sa, sb) = (t.sum(sa), t.sum(sb));
    let l = t.add(sa, sb);
    let l = t.scale(l, 0.5);
    let mut g = t.backward(l).unwrap(); // gradient = the values: norm 5
    let n = clip_grad_norm(&mut g, 1.0);
    assert!((n - 5.0).abs() < 1e-6);
    let ga = g.get(a).unwrap();
    assert!((ga[0] - 0.6).abs() < 1e-5 && (g.get(b).unwrap()[0] - 0.8).abs() < 1e-5);
}

#[test]
fn safetensors_round_trip_is_exact() {
    let (store, _) = model(2, 6, 12);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    io::save(&store, &path).unwrap();
    let (mut other, _) = model(2, 6, 13);
    assert_ne!(
        other
            .get(other.id("blocks.1.attn.qkv.weight").unwrap())
            .value,
        store
            .get(store.id("blocks.1.attn.qkv.weight").unwrap())
            .value
    );
    io::load(&mut other, &path).unwrap();
    for ((_, p), (_, q)) in store.iter().zip(other.iter()) {
        assert_eq!(p.name, q.name);
        let (a, b): (Vec<u32>, Vec<u32>) = (
            p.value.iter().map(|x| x.to_bits()).collect(),
            q.value.iter().map(|x| x.to_bits()).collect(),
        );
        assert_eq!(a, b, "{}", p.name);
    }
    // A model of another shape is refused with the parameter named.
    let (mut small, _) = model(1, 6, 14);
    let err = format!("{:#}", io::load(&mut small, &path).unwrap_err());
    assert!(err.contains("blocks.1"), "{err}");
}

#[test]
fn incremental_steps_equal_the_full_forward() {
    let (store, m) = model(2, 6, 15);
    let (b, len) = (3, 10);
    let (x, _) = batch(b, len, 5, 16);
    let mut t = Tape::new(&store);
    t.set_grad_enabled(false);
    let obs = t.input(&x, [b, len, 5]);
    let logits = m.forward(&mut t, obs);
    let full = t.value(logits).to_vec();
    let mut st = m.begin(b);
    let mut out = vec![0.0; b * 3];
    for step in 0..len {
        let o: Vec<f32> = (0..b)
            .flat_map(|bi| x[(bi * len + step) * 5..(bi * len + step + 1) * 5].to_vec())
            .collect();
        m.step(&store, &mut st, &o, &mut out);
        for bi in 0..b {
            for c in 0..3 {
                let (a, f) = (out[bi * 3 + c], full[(bi * len + step) * 3 + c]);
                assert!(
                    (a - f).abs() < 1e-4 * (1.0 + f.abs()),
                    "step {step} row {bi}: {a} vs {f}"
                );
            }
        }
    }
    // The attention op alone, with bias, through a KvCache.
    let (heads, d) = (2, 6);
    let qkv = Input::randn([b, len, 3 * d], 1.0, 0.0, 17).data;
    let table = Input::randn([heads, 5], 1.0, 0.0, 18).data;
    let buckets = t5_buckets(len, 5, 8);
    let mut t = Tape::without_params();
    let (q, tab) = (t.input(&qkv, [b, len, 3 * d]), t.input(&table, [heads, 5]));
    let y = t.attention(
        q,
        heads,
        Some(RelBias {
            table: tab,
            buckets: buckets.clone(),
        }),
    );
    let full = t.value(y).to_vec();
    let mut cache = KvCache::new(b, heads, d, len);
    let mut out = vec![0.0; b * d];
    for step in 0..len {
        let row: Vec<f32> = (0..b)
            .flat_map(|bi| qkv[(bi * len + step) * 3 * d..(bi * len + step + 1) * 3 * d].to_vec())
            .collect();
        cache.step(&row, Some((&table, &buckets)), &mut out);
        for bi in 0..b {
            for j in 0..d {
                let (a, f) = (out[bi * d + j], full[(bi * len + step) * d + j]);
                assert!(
                    (a - f).abs() < 1e-5 * (1.0 + f.abs()),
                    "attention step {step}: {a} vs {f}"
                );
            }
        }
    }
}

#[test]
fn gru_and_scan_steps_equal_the_sequence_ops() {
    let (b, len, i, h) = (2, 7, 3, 4);
    let x = Input::randn([b, len, i], 1.0, 0.0, 1).data;
    let w: Vec<Vec<f32>> = [(3 * h * i, 2), (3 * h * h, 3), (3 * h, 4), (3 * h, 5)]
        .iter()
        .map(|&(n, s)| Input::randn([n], 0.5, 0.0, s).data)
        .collect();
    let h0 = Input::randn([b, h], 0.5, 0.0, 6).data;
    let mut t = Tape::without_params();
    let xv = t.input(&x, [b, len, i]);
    let gw = GruWeights {
        wih: t.input(&w[0], [3 * h, i]),
        whh: t.input(&w[1], [3 * h, h]),
        bih: t.input(&w[2], [3 * h]),
        bhh: t.input(&w[3], [3 * h]),
    };
    let h0v = t.input(&h0, [b, h]);
    let seq = t.gru(xv, Some(h0v), gw);
    let full = t.value(seq).to_vec();
    let refs = GruRefs {
        wih: &w[0],
        whh: &w[1],
        bih: &w[2],
        bhh: &w[3],
    };
    let mut state = h0.clone();
    for step in 0..len {
        let xs: Vec<f32> = (0..b)
            .flat_map(|bi| x[(bi * len + step) * i..(bi * len + step + 1) * i].to_vec())
            .collect();
        gru_step(&mut state, &xs, &refs);
        for bi in 0..b {
            for j in 0..h {
                let (a, f) = (state[bi * h + j], full[(bi * len + step) * h + j]);
                assert!((a - f).abs() < 1e-5, "gru step {step}: {a} vs {f}");
            }
        }
    }
    let a = Input::randn([b, len, h], 0.3, 0.5, 7).data;
    let (av, xv2) = (
        t.input(&a, [b, len, h]),
        t.input(&Input::randn([b, len, h], 1.0, 0.0, 8).data, [b, len, h]),
    );
    let xs2 = t.value(xv2).to_vec();
    let sc = t.scan(av, xv2, Some(h0v));
    let full = t.value(sc).to_vec();
    let mut state = h0.clone();
    for step in 0..len {
        let pick = |v: &[f32]| -> Vec<f32> {
            (0..b)
                .flat_map(|bi| v[(bi * len + step) * h..(bi * len + step + 1) * h].to_vec())
                .collect()
        };
        scan_step(&mut state, &pick(&a), &pick(&xs2));
        assert_eq!(state, pick(&full), "scan step {step}");
    }
}

/// Three AdamW steps of the reference transformer; returns every parameter's bits.
fn train_bits(threads: usize) -> Vec<u32> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut store = ParamStore::new();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let big = TransformerConfig {
            obs: 8,
            d: 32,
            layers: 2,
            heads: 4,
            mlp_mult: 4,
            classes: 4,
            max_len: 32,
            rel_buckets: 8,
            abs_pos: true,
            init_scale: 0.1,
            act: Unary::Relu,
        };
        let m = Transformer::new(&mut store, big, &mut rng).unwrap();
        let (x, y) = batch(16, 32, 8, 43);
        let y: Vec<u32> = y.iter().map(|v| v % 4).collect();
        let mut opt = AdamW::new(1e-3, 0.03);
        for _ in 0..3 {
            let mut t = Tape::new(&store);
            let obs = t.input(&x, [16, 32, 8]);
            let logits = m.forward(&mut t, obs);
            let loss = t.cross_entropy(logits, &y, None);
            let mut g = t.backward(loss).unwrap();
            drop(t);
            clip_grad_norm(&mut g, 1.0);
            opt.step(&mut store, &g);
        }
        store
            .iter()
            .flat_map(|(_, p)| p.value.iter().map(|v| v.to_bits()).collect::<Vec<_>>())
            .collect()
    })
}

/// GEMMs split only their output over threads (faer keeps each dot product's order) and
/// reductions use fixed chunks, so the thread count does not change a single bit: the sweep's
/// thread budget, which gives a job whatever cores are free, cannot change its numbers. (Its
/// MLP products reach `PAR_MIN_FLOPS`, so the parallel paths run.)
#[test]
fn same_seed_gives_identical_bits_whatever_the_thread_count() {
    assert_eq!(train_bits(2), train_bits(2));
    assert_eq!(train_bits(1), train_bits(2));
}

#[test]
fn a_repeated_training_step_reuses_pooled_buffers() {
    let pool_1 = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool_1.install(|| {
        let (mut store, m) = model(2, 6, 20);
        let (x, y) = batch(4, 12, 5, 21);
        let mut opt = AdamW::new(1e-3, 0.0);
        let mut step = |store: &mut ParamStore| {
            let mut t = Tape::new(store);
            let obs = t.input(&x, [4, 12, 5]);
            let logits = m.forward(&mut t, obs);
            let loss = t.cross_entropy(logits, &y, None);
            let g = t.backward(loss).unwrap();
            drop(t);
            opt.step(store, &g);
        };
        step(&mut store);
        step(&mut store);
        let before = pool::stats();
        step(&mut store);
        let after = pool::stats();
        assert_eq!(
            after.misses, before.misses,
            "a steady-state step allocated tensor buffers"
        );
        assert!(after.hits > before.hits);
    });
}
