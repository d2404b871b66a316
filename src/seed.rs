//! Random streams by name: every random draw in tempo comes from a config seed through a named
//! [`Stream`] — its owner (a stage, or the part of tempo that draws) and its purpose — and a path
//! of indices (task, episode, slot, layer, …). Streams of different names or paths never share
//! seeds, whatever the indices, and no draw depends on batch order (datasets do not depend on
//! the thread count either; training is bit-identical for a given thread count).
//!
//! Each module declares its streams as constants and lists them (`STREAMS`), and a stage returns
//! its list from [`Stage::streams`](crate::stages::Stage::streams), so a test can check that every
//! stream in use is distinct from every other.

/// A named random stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stream {
    /// The stage or part of tempo that draws from it (`control`).
    pub owner: &'static str,
    /// What it draws (`init`).
    pub purpose: &'static str,
}

impl Stream {
    /// The stream `purpose` of `owner`.
    pub const fn new(owner: &'static str, purpose: &'static str) -> Stream {
        Stream { owner, purpose }
    }

    /// The 64-bit seed of this stream under the config seed `seed`, at `path`.
    pub fn seed(self, seed: u64, path: &[u64]) -> u64 {
        let name = fnv1a(
            self.owner.as_bytes(),
            fnv1a(b"/", fnv1a(self.purpose.as_bytes(), FNV)),
        );
        let mut h = mix(mix(seed ^ 0x9E37_79B9_7F4A_7C15) ^ mix(name));
        for &p in path {
            h = mix(h ^ mix(p.wrapping_add(0x632B_E59B_D9B4_E019)));
        }
        h
    }
}

impl std::fmt::Display for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.owner, self.purpose)
    }
}

const FNV: u64 = 0xCBF2_9CE4_8422_2325;

fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3);
    }
    h
}

/// The SplitMix64 finaliser.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::Stream;

    #[test]
    fn paths_and_names_give_distinct_seeds() {
        let mut seen = std::collections::HashSet::new();
        let s = Stream::new("a", "b");
        for seed in 0..4 {
            for a in 0..50 {
                for b in 0..50 {
                    assert!(seen.insert(s.seed(seed, &[a, b])));
                }
            }
        }
        assert_ne!(s.seed(0, &[1, 2]), s.seed(0, &[2, 1]));
        assert_ne!(s.seed(0, &[]), s.seed(0, &[0]));
        // The name's parts are separated: ("ab", "c") is not ("a", "bc").
        assert_ne!(
            Stream::new("ab", "c").seed(0, &[]),
            Stream::new("a", "bc").seed(0, &[])
        );
    }
}
