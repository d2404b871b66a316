//! Helpers shared by the integration tests.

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
