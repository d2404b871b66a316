//! Helpers shared by the integration tests.

use tempo::Config;
use tempo::config::Preset;
use tempo::tensor::ParamStore;
use tempo::train::{Objective, Trainable, step_gradient};

/// Asserts that every parameter not named `prefix…` is bit-identical in `before` and `after`, and
/// returns how many `prefix…` parameters changed.
pub fn changed_only_under(before: &ParamStore, after: &ParamStore, prefix: &str) -> usize {
    let mut changed = 0;
    for ((_, a), (_, b)) in before.iter().zip(after.iter()) {
        assert_eq!(a.name, b.name);
        if a.name.starts_with(prefix) {
            changed += (a.value != b.value) as usize;
        } else {
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&a.value),
                bits(&b.value),
                "frozen `{}` changed",
                a.name
            );
        }
    }
    changed
}

/// The `ci` preset with a two-block width-16 base and a metacontroller at layer 1 small enough
/// to train and roll out in milliseconds.
#[allow(dead_code)] // each test binary compiles this module; not all of them use everything
pub fn tiny_meta() -> Config {
    let mut c = Config::preset(Preset::Ci);
    c.data.star_episodes_per_task = 2;
    c.base.layers = 2;
    c.base.width = 16;
    c.base.mlp = 32;
    c.base.heads = 2;
    c.meta.layer = 1;
    c.meta.rank = 4;
    c.meta.steps = 3;
    c.meta.batch = 4;
    c.meta.n_z = 3;
    c.meta.encoder_hidden = 8;
    c.meta.decoder_hidden = 8;
    c.meta.switch_hidden = 8;
    c.meta.n_h = 6;
    c.meta.n_s = 5;
    c
}

/// Asserts that a training step of `batch` (of `sequences` sequences of unequal lengths) in 2, 3
/// and `sequences` shards, each on its own tape, takes one tape's loss, numbers and gradients up
/// to rounding: the shards' weights must be their shares of the loss's normaliser.
#[allow(dead_code)]
pub fn assert_shards_take_the_batch_gradient<M, O>(
    model: &M,
    objective: &O,
    batch: &O::Batch,
    sequences: usize,
) where
    M: Trainable + Sync,
    O: Objective<M> + Sync,
{
    let (value, grads, parts) = step_gradient(model, objective, batch, 1, 0).unwrap();
    let close = |a: f32, b: f32, scale: f32| (a - b).abs() <= 1e-5 * scale.max(1e-3);
    for n in [2, 3, sequences] {
        let (v, g, p) = step_gradient(model, objective, batch, n, 0).unwrap();
        assert!(
            close(v, value, value.abs()),
            "{n} shards: loss {v} vs {value}"
        );
        for ((name, a), (_, b)) in p.iter().zip(&parts) {
            assert!(close(*a, *b, b.abs()), "{n} shards: {name} {a} vs {b}");
        }
        assert_eq!(g.iter().count(), grads.iter().count());
        for ((id, a), (_, b)) in g.iter().zip(grads.iter()) {
            let scale = b.iter().fold(0f32, |m, x| m.max(x.abs()));
            let worst = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(
                worst <= 1e-4 * scale.max(1e-6),
                "{n} shards: parameter {id:?} off by {worst} (largest {scale})"
            );
        }
    }
}
