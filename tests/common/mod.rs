//! Helpers shared by the integration tests.

use tempo::Config;
use tempo::config::Preset;
use tempo::tensor::ParamStore;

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
