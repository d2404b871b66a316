//! Benchmark of the differentiable core on its reference model: observation 32 → Linear → learned
//! positions → 4 pre-LN blocks (4-head causal attention, 4× ReLU MLP) → LN → Linear to 4 classes,
//! cross-entropy at all 2048 positions of a 32×64 batch, AdamW.
//!
//! Modes: `train` (the full step), `forward` (no-grad forward), `controller` (a rank-16 linear
//! controller after block 2, every model weight frozen, gradients through the frozen upper
//! blocks), `infer` (one incremental time step for B=256 sequences with KV caches), `meta` (the
//! metacontroller's training step at the cpu preset's sizes: tempo's own [`Metacontroller`] after
//! block 2 of the frozen model — GRU embedder and history, encoder, step-by-step switch and
//! integration, rank-16 hypernetwork decoder — on a 64 × 32 batch, loss NLL + α KL, AdamW).
//!
//! `cargo bench --bench core` runs every configuration once; `cargo bench --bench core --
//! --mode train --d 64 --threads 1 --seconds 3` runs one and prints one JSON line (the form
//! `benches/compare.py` interleaves with `benches/core_torch.py`). `--input onehot` feeds the
//! model observations shaped like the grid's (2,197 one-hot channels, ≈ 6% of them set, as the
//! cpu base's egocentric view) instead of 32 standard normals.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tempo::config::{Preset, Section};
use tempo::nn::{LowRank, Transformer, TransformerConfig};
use tempo::stages::meta::MetaConfig;
use tempo::stages::meta::model::{Metacontroller, Noise};
use tempo::tensor::{AdamW, Init, ParamStore, Tape, Unary, params::normal};

/// Observation width of `--input randn`; `--input onehot` is the cpu base's egocentric view.
const OBS: usize = 32;
/// The egocentric one-hot view of the 7×7 grid: 13 × 13 cells of 13 channels (8 colours, 4
/// walls, off-grid), as `tempo::env::grid::obs` writes it.
const ONEHOT_CELLS: usize = 169;
const ONEHOT_CHANNELS: usize = 13;
const LAYERS: usize = 4;
const HEADS: usize = 4;
const CLASSES: usize = 4;
const BATCH: usize = 32;
const SEQ: usize = 64;
const INFER_BATCH: usize = 256;
const CTRL_LAYER: usize = 2;
const CTRL_RANK: usize = 16;
/// The cpu preset's metacontroller batch (trajectories), and a padded length near D*'s longest.
const META_BATCH: usize = 64;
const META_SEQ: usize = 32;

struct Args {
    mode: String,
    d: usize,
    threads: usize,
    seconds: f64,
    /// `onehot`: observations like the grid's (2,197 wide, one channel set in 4 of 5 cells)
    /// instead of 32 standard normals.
    onehot: bool,
}

impl Args {
    fn obs(&self) -> usize {
        if self.onehot {
            ONEHOT_CELLS * ONEHOT_CHANNELS
        } else {
            OBS
        }
    }

    /// Observations for `rows` positions: one-hot rows (cell `c` of row `r` shows channel
    /// `(r + c) mod 13` unless `(7r + 3c) mod 5 = 0`; benches/core_torch.py draws the same), or
    /// standard normals.
    fn inputs(&self, rows: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        if !self.onehot {
            return randn(rows * OBS, rng);
        }
        let mut x = vec![0.0; rows * self.obs()];
        for (r, row) in x.chunks_mut(self.obs()).enumerate() {
            for c in (0..ONEHOT_CELLS).filter(|c| (7 * r + 3 * c) % 5 != 0) {
                row[c * ONEHOT_CHANNELS + (r + c) % ONEHOT_CHANNELS] = 1.0;
            }
        }
        x
    }
}

fn parse() -> Option<Args> {
    let argv: Vec<String> = std::env::args().collect();
    let get = |k: &str| {
        argv.iter()
            .position(|a| a == k)
            .and_then(|i| argv.get(i + 1))
            .cloned()
    };
    let mode = get("--mode")?;
    Some(Args {
        mode,
        d: get("--d").map_or(64, |v| v.parse().expect("--d")),
        threads: get("--threads").map_or(1, |v| v.parse().expect("--threads")),
        seconds: get("--seconds").map_or(3.0, |v| v.parse().expect("--seconds")),
        onehot: match get("--input").as_deref() {
            None | Some("randn") => false,
            Some("onehot") => true,
            Some(other) => panic!("unknown --input {other} (randn | onehot)"),
        },
    })
}

/// Forward GEMM FLOPs per token of the model with `obs` inputs (attention counted over the full
/// T×T, as PyTorch's fused kernel computes it, and the embedding as a dense product); training is
/// three times this.
fn fwd_flops_per_token(obs: usize, d: usize, layers: usize, t: usize) -> f64 {
    let per_layer = 24 * d * d + 4 * t * d;
    (2 * obs * d + layers * per_layer + 2 * d * CLASSES) as f64
}

fn randn(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| normal(rng)).collect()
}

/// Steps per second of wall time, and per second of this process's CPU time (all its threads):
/// on a machine that other work shares, the second is what a step costs, the first is not.
struct Rate {
    wall: f64,
    cpu: f64,
}

fn cpu_seconds() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes only the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) };
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

/// Runs `step` for warm-up, then for about `seconds`; returns its rates.
fn time(seconds: f64, mut step: impl FnMut()) -> Rate {
    for _ in 0..3 {
        step();
    }
    let (start, cpu) = (Instant::now(), cpu_seconds());
    let mut n = 0;
    while n < 5 || start.elapsed().as_secs_f64() < seconds {
        step();
        n += 1;
    }
    Rate {
        wall: n as f64 / start.elapsed().as_secs_f64(),
        cpu: n as f64 / (cpu_seconds() - cpu),
    }
}

fn run(a: &Args) -> String {
    let cfg = TransformerConfig {
        obs: a.obs(),
        d: a.d,
        layers: LAYERS,
        heads: HEADS,
        mlp_mult: 4,
        classes: CLASSES,
        max_len: SEQ,
        rel_buckets: 0,
        abs_pos: true, // the reference model has learned positions
        init_scale: 0.1,
        act: Unary::Relu,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut store = ParamStore::new();
    let model = Transformer::new(&mut store, cfg, &mut rng).expect("model");
    let obs_dim = a.obs();
    let x = a.inputs(BATCH * SEQ, &mut rng);
    let y: Vec<u32> = (0..BATCH * SEQ).map(|i| (i * 7 % CLASSES) as u32).collect();
    let tokens = (BATCH * SEQ) as f64;
    let fwd = fwd_flops_per_token(obs_dim, a.d, LAYERS, SEQ) * tokens;
    let (rate, flops) = match a.mode.as_str() {
        "train" => {
            let mut opt = AdamW::new(3e-4, 0.03);
            let sps = time(a.seconds, || {
                let mut t = Tape::new(&store);
                let obs = t.input(&x, [BATCH, SEQ, obs_dim]);
                let logits = model.forward(&mut t, obs);
                let loss = t.cross_entropy(logits, &y, None);
                let g = t.backward(loss).expect("backward");
                drop(t);
                opt.step(&mut store, &g);
            });
            (sps, 3.0 * fwd)
        }
        "forward" => {
            let sps = time(a.seconds, || {
                let mut t = Tape::new(&store);
                t.set_grad_enabled(false);
                let obs = t.input(&x, [BATCH, SEQ, obs_dim]);
                let logits = model.forward(&mut t, obs);
                std::hint::black_box(t.cross_entropy(logits, &y, None));
            });
            (sps, fwd)
        }
        "controller" => {
            store.set_frozen_prefix("", true);
            let ctrl = LowRank::new(
                &mut store,
                "controller",
                [a.d, CTRL_RANK],
                [Init::fan_in(0.1); 2],
                &mut rng,
            )
            .expect("controller");
            let mut opt = AdamW::new(1e-3, 0.03);
            let sps = time(a.seconds, || {
                let mut t = Tape::new(&store);
                let obs = t.input(&x, [BATCH, SEQ, obs_dim]);
                let e = model.embed(&mut t, obs);
                let e = model.blocks(&mut t, e, 0, CTRL_LAYER);
                let e = ctrl.apply(&mut t, e);
                let e = model.blocks(&mut t, e, CTRL_LAYER, LAYERS);
                let logits = model.head(&mut t, e);
                let loss = t.cross_entropy(logits, &y, None);
                let g = t.backward(loss).expect("backward");
                drop(t);
                opt.step(&mut store, &g);
            });
            // Forward, plus input gradients through the upper blocks and head (≈ their forward
            // cost), plus the controller's forward and backward.
            let upper = (LAYERS - CTRL_LAYER) as f64 * (24 * a.d * a.d + 4 * SEQ * a.d) as f64
                + (2 * a.d * CLASSES) as f64;
            let ctrl_f = (4 * a.d * CTRL_RANK) as f64;
            (sps, fwd + tokens * (upper + 3.0 * ctrl_f))
        }
        "infer" => {
            let obs = a.inputs(INFER_BATCH, &mut rng);
            let mut st = model.begin(INFER_BATCH);
            let mut logits = vec![0.0; INFER_BATCH * CLASSES];
            let sps = time(a.seconds, || {
                if st.len() == SEQ {
                    st.reset();
                }
                model.step(&store, &mut st, &obs, &mut logits);
            });
            // Average context over an episode of SEQ steps is (SEQ + 1) / 2.
            let per = (2 * obs_dim * a.d
                + LAYERS * (24 * a.d * a.d + 2 * (SEQ + 1) * a.d)
                + 2 * a.d * CLASSES) as f64;
            (sps, per * INFER_BATCH as f64)
        }
        "meta" => {
            store.set_frozen_prefix("", true);
            let mc = MetaConfig {
                layer: CTRL_LAYER,
                ..MetaConfig::preset(Preset::Cpu)
            };
            let meta = Metacontroller::new(&mut store, &mc, a.d, &mut rng).expect("metacontroller");
            let (b, steps) = (META_BATCH, META_SEQ);
            let x = a.inputs(b * steps, &mut rng);
            let y: Vec<u32> = (0..b * steps).map(|i| (i * 7 % CLASSES) as u32).collect();
            let last = vec![steps - 1; b];
            let noise = Noise::draw(b, steps, mc.n_z, false, &mut rng);
            let mut opt = AdamW::new(mc.lr as f32, mc.weight_decay as f32);
            let sps = time(a.seconds, || {
                let mut t = Tape::new(&store);
                let obs = t.input(&x, [b, steps, obs_dim]);
                let e = model.embed(&mut t, obs);
                let e = model.blocks(&mut t, e, 0, CTRL_LAYER);
                let out = meta.forward(&mut t, e, &last, &noise);
                let e = model.blocks(&mut t, out.e_hat, CTRL_LAYER, LAYERS);
                let logits = model.head(&mut t, e);
                let nll = t.cross_entropy(logits, &y, None);
                let kl = t.kl_std_normal(out.mu, out.logvar);
                let kl = t.sum(kl);
                let kl = t.scale(kl, (mc.kl_weight / (b * steps) as f64) as f32);
                let loss = t.add(nll, kl);
                let g = t.backward(loss).expect("backward");
                drop(t);
                opt.step(&mut store, &g);
            });
            // The frozen model's forward and the input gradients through its upper blocks, as in
            // `controller`, plus the metacontroller's GEMMs three times (forward and backward):
            // three GRUs-worth of gates (embedder n_s, history n_h), encoder, switch, and the
            // decoder's hypernetwork and its two rank-r products per step.
            let tok = (b * steps) as f64;
            let fwd = fwd_flops_per_token(obs_dim, a.d, LAYERS, steps) * tok;
            let upper = (LAYERS - CTRL_LAYER) as f64 * (24 * a.d * a.d + 4 * steps * a.d) as f64
                + (2 * a.d * CLASSES) as f64;
            let (d, r) = (a.d, mc.rank);
            let gru = |i: usize, h: usize| 2 * 3 * h * (i + h);
            let per = gru(d, mc.n_s)
                + gru(d, mc.n_h)
                + 2 * (d + mc.n_h + mc.n_s) * mc.encoder_hidden
                + 2 * mc.encoder_hidden * 2 * mc.n_z
                + 2 * (d + mc.n_h + mc.n_z) * mc.switch_hidden
                + 2 * mc.switch_hidden
                + 2 * mc.n_z * mc.decoder_hidden
                + 2 * 2 * mc.decoder_hidden * d * r
                + 2 * 2 * d * r;
            (sps, fwd + tok * (upper + 3.0 * per as f64))
        }
        m => panic!("unknown --mode {m} (train | forward | controller | infer | meta)"),
    };
    format!(
        "{{\"impl\": \"tempo\", \"mode\": \"{}\", \"d\": {}, \"threads\": {}, \"steps_per_s\": {:.3}, \"steps_per_cpu_s\": {:.3}, \"gflops\": {:.2}, \"peak_rss_mib\": {:.1}}}",
        a.mode,
        a.d,
        a.threads,
        rate.wall,
        rate.cpu,
        rate.wall * flops / 1e9,
        tempo::bench::peak_rss_mib()
    )
}

fn main() {
    let configs: Vec<Args> = match parse() {
        Some(a) => vec![a],
        None => ["train", "forward", "controller", "infer", "meta"]
            .iter()
            .flat_map(|m| {
                [(64, 1), (64, 2), (128, 1), (128, 2)].map(|(d, t)| Args {
                    mode: m.to_string(),
                    d,
                    threads: t,
                    seconds: 2.0,
                    onehot: false,
                })
            })
            .collect(),
    };
    for a in configs {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(a.threads)
            .build()
            .expect("thread pool");
        println!("{}", pool.install(|| run(&a)));
    }
}
