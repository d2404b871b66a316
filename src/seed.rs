//! Seed derivation: every random stream in tempo comes from a config seed and a path of indices
//! (dataset, task, episode, slot, …), so results do not depend on thread count or batch order.

/// A 64-bit seed for the stream at `path` under `seed` (SplitMix64 finaliser over each part).
pub fn derive(seed: u64, path: &[u64]) -> u64 {
    let mut h = mix(seed ^ 0x9E37_79B9_7F4A_7C15);
    for &p in path {
        h = mix(h ^ mix(p.wrapping_add(0x632B_E59B_D9B4_E019)));
    }
    h
}

fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    #[test]
    fn paths_give_distinct_seeds() {
        let mut seen = std::collections::HashSet::new();
        for s in 0..4 {
            for a in 0..50 {
                for b in 0..50 {
                    assert!(seen.insert(super::derive(s, &[a, b])));
                }
            }
        }
        assert_ne!(super::derive(0, &[1, 2]), super::derive(0, &[2, 1]));
        assert_ne!(super::derive(0, &[]), super::derive(0, &[0]));
    }
}
