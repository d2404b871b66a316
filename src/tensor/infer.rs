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
