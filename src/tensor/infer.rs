//! The tape-free inference path: one new time step for `B` sequences at once, with cached keys and
//! values for attention and carried states for the GRU and the scan. It calls the same forward
//! kernels as the tape ([`linear_forward`], [`layer_norm_forward`], [`gru_step`], [`scan_step`]),
//! so a rollout step matches the training forward up to summation order.

use rayon::prelude::*;

use super::ops::attention::causal_softmax_row;
pub use super::ops::elementwise::unary_inplace;
pub use super::ops::linear::linear_forward;
pub use super::ops::norm::layer_norm_forward;
pub use super::ops::recurrent::{gru_step, scan_step};

/// Keys and values of one attention layer for `B` sequences, `[B, H, capacity, dh]` each.
#[derive(Clone, Debug)]
pub struct KvCache {
    b: usize,
    heads: usize,
    dh: usize,
    cap: usize,
    len: usize,
    k: Vec<f32>,
    v: Vec<f32>,
    scores: Vec<f32>,
}

impl KvCache {
    /// An empty cache for `b` sequences of up to `capacity` steps, width `d` over `heads` heads.
    pub fn new(b: usize, heads: usize, d: usize, capacity: usize) -> Self {
        assert_eq!(
            d % heads,
            0,
            "KvCache: width {d} not divisible by {heads} heads"
        );
        let n = b * d * capacity;
        Self {
            b,
            heads,
            dh: d / heads,
            cap: capacity,
            len: 0,
            k: vec![0.0; n],
            v: vec![0.0; n],
            scores: vec![0.0; b * heads * capacity],
        }
    }

    /// Steps cached so far.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Forgets every cached step (a new episode for all `B` sequences).
    pub fn reset(&mut self) {
        self.len = 0;
    }

    /// Appends the keys and values in `qkv [B, 3D]` at the next position and writes the causal
    /// attention of its queries over all cached positions into `out [B, D]`. `bias` is the table
    /// `[H, buckets]` with the bucket of each distance.
    pub fn step(&mut self, qkv: &[f32], bias: Option<(&[f32], &[u32])>, out: &mut [f32]) {
        let (heads, dh, cap) = (self.heads, self.dh, self.cap);
        let d = heads * dh;
        assert!(self.len < cap, "KvCache: capacity {cap} exhausted");
        assert_eq!(
            qkv.len(),
            self.b * 3 * d,
            "KvCache::step: qkv must be [B, 3D]"
        );
        let t = self.len;
        for bi in 0..self.b {
            for h in 0..heads {
                let dst = ((bi * heads + h) * cap + t) * dh;
                let src = bi * 3 * d + h * dh;
                self.k[dst..dst + dh].copy_from_slice(&qkv[src + d..src + d + dh]);
                self.v[dst..dst + dh].copy_from_slice(&qkv[src + 2 * d..src + 2 * d + dh]);
            }
        }
        self.len += 1;
        let scale = 1.0 / (dh as f32).sqrt();
        // The bias of query t against every cached position, per head, as one contiguous row.
        let rows: Option<Vec<f32>> = bias.map(|(tab, bk)| {
            let nb = tab.len() / heads;
            (0..heads)
                .flat_map(|h| (0..=t).map(move |j| tab[h * nb + bk[t - j] as usize]))
                .collect()
        });
        let (k, v) = (&self.k, &self.v);
        let task = |bi: usize, ob: &mut [f32], sc: &mut [f32]| {
            for h in 0..heads {
                let q = &qkv[bi * 3 * d + h * dh..][..dh];
                let base = (bi * heads + h) * cap * dh;
                let row = &mut sc[h * cap..h * cap + t + 1];
                for (j, s) in row.iter_mut().enumerate() {
                    *s = scale * super::vecmath::dot(q, &k[base + j * dh..base + (j + 1) * dh]);
                }
                let hb = rows.as_deref().map(|r| &r[h * (t + 1)..(h + 1) * (t + 1)]);
                causal_softmax_row(row, t, hb);
                let o = &mut ob[h * dh..(h + 1) * dh];
                o.fill(0.0);
                for (j, &p) in row.iter().enumerate() {
                    for (oo, vv) in o.iter_mut().zip(&v[base + j * dh..base + (j + 1) * dh]) {
                        *oo += p * vv;
                    }
                }
            }
        };
        let sc = &mut self.scores;
        if rayon::current_num_threads() > 1 {
            out.par_chunks_mut(d)
                .zip(sc.par_chunks_mut(heads * cap))
                .enumerate()
                .for_each(|(bi, (ob, s))| task(bi, ob, s));
        } else {
            out.chunks_mut(d)
                .zip(sc.chunks_mut(heads * cap))
                .enumerate()
                .for_each(|(bi, (ob, s))| task(bi, ob, s));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Causal attention of step `t`'s query over keys and values `0..=t`, written out plainly.
    fn naive(qkv: &[Vec<f32>], bi: usize, h: usize, heads: usize, dh: usize, t: usize) -> Vec<f32> {
        let d = heads * dh;
        let at = |s: usize, part: usize, c: usize| qkv[s][bi * 3 * d + part * d + h * dh + c];
        let scores: Vec<f64> = (0..=t)
            .map(|j| {
                (0..dh)
                    .map(|c| (at(t, 0, c) * at(j, 1, c)) as f64)
                    .sum::<f64>()
            })
            .map(|s| s / (dh as f64).sqrt())
            .collect();
        let max = scores.iter().cloned().fold(f64::MIN, f64::max);
        let e: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
        let z: f64 = e.iter().sum();
        (0..dh)
            .map(|c| (0..=t).map(|j| e[j] / z * at(j, 2, c) as f64).sum::<f64>() as f32)
            .collect()
    }

    /// Cached steps against the plain attention, for head widths below, at and past one 8-lane
    /// vector and contexts up to 45 positions.
    #[test]
    fn cached_steps_equal_plain_attention() {
        for &(heads, dh, len) in &[(2, 3, 11), (1, 8, 37), (4, 16, 45), (1, 25, 33)] {
            let (b, d) = (2, heads * dh);
            let qkv: Vec<Vec<f32>> = (0..len)
                .map(|s| {
                    (0..b * 3 * d)
                        .map(|i| ((s * 7919 + i * 104_729) % 2000) as f32 / 1000.0 - 1.0)
                        .collect()
                })
                .collect();
            let mut cache = KvCache::new(b, heads, d, len);
            let mut out = vec![0.0; b * d];
            for (t, row) in qkv.iter().enumerate() {
                cache.step(row, None, &mut out);
                for bi in 0..b {
                    for h in 0..heads {
                        let want = naive(&qkv, bi, h, heads, dh, t);
                        let got = &out[bi * d + h * dh..bi * d + (h + 1) * dh];
                        for (g, w) in got.iter().zip(&want) {
                            assert!(
                                (g - w).abs() < 1e-5 * (1.0 + w.abs()),
                                "dh {dh}, step {t}, row {bi}, head {h}: {g} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
