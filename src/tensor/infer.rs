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

/// Eight positions (or channels) per vector: the width of an AVX2 register of f32.
const LANES: usize = 8;

/// Keys and values of one attention layer for `B` sequences. Keys sit in blocks of eight
/// positions, channel-major inside a block (`[B, H, ⌈capacity/8⌉, dh, 8]`), values row by row
/// (`[B, H, capacity, dh]`). Both products of a step then run on eight-lane vectors with no
/// horizontal sums: a block's eight scores are Σ_c q_c k[block, c, ·], the output is Σ_j p_j v_j
/// in register-held accumulators (eight channels at a time; channels past the last multiple of
/// eight sum one by one). With a dot product per position, each ending in a horizontal sum, the
/// attention was half of the rollout step.
#[derive(Clone, Debug)]
pub struct KvCache {
    b: usize,
    heads: usize,
    dh: usize,
    cap: usize,
    /// Key blocks per sequence and head: ⌈cap / 8⌉.
    blocks: usize,
    len: usize,
    k: Vec<f32>,
    v: Vec<f32>,
    scores: Vec<f32>,
    /// The relative-position bias of the query at t against positions 0..=t, `[H, t + 1]`,
    /// refilled by each step that is given a bias table.
    bias_rows: Vec<f32>,
}

impl KvCache {
    /// An empty cache for `b` sequences of up to `capacity` steps, width `d` over `heads` heads.
    pub fn new(b: usize, heads: usize, d: usize, capacity: usize) -> Self {
        assert_eq!(
            d % heads,
            0,
            "KvCache: width {d} not divisible by {heads} heads"
        );
        let blocks = capacity.div_ceil(LANES);
        Self {
            b,
            heads,
            dh: d / heads,
            cap: capacity,
            blocks,
            len: 0,
            k: vec![0.0; b * d * blocks * LANES],
            v: vec![0.0; b * d * capacity],
            scores: vec![0.0; b * heads * blocks * LANES],
            bias_rows: Vec::with_capacity(heads * capacity),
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
        self.len += 1;
        let scale = 1.0 / (dh as f32).sqrt();
        // The bias of query t against every cached position, per head, as one contiguous row.
        let rows = bias.map(|(tab, bk)| {
            let nb = tab.len() / heads;
            self.bias_rows.clear();
            self.bias_rows.extend(
                (0..heads).flat_map(|h| (0..=t).map(move |j| tab[h * nb + bk[t - j] as usize])),
            );
            &self.bias_rows[..]
        });
        // Per (sequence, head): key blocks of ⌈cap/8⌉·dh·8, value rows of cap·dh. Positions
        // 0..=t fill the first `used` key blocks; the lanes past t are stale (zero, or an earlier
        // episode's keys): their scores are computed and dropped before the softmax.
        let (kstride, vstride, row_len) = (self.blocks * dh * LANES, cap * dh, self.blocks * LANES);
        let used = t / LANES + 1;
        let b = self.b;
        // One sequence: append its keys and values at t, then attend, head by head. Appending
        // here rather than in a loop of its own lets the prefetch of a head's blocks (issued
        // while the head before it computes) serve the stores too.
        let task = |bi: usize, ob: &mut [f32], sc: &mut [f32], kb: &mut [f32], vb: &mut [f32]| {
            for h in 0..heads {
                // The next (sequence, head), which may be another task's: there is none after
                // the last.
                if bi + 1 < b || h + 1 < heads {
                    let next_k = kb[h * kstride..].as_ptr().wrapping_add(kstride);
                    let next_v = vb[h * vstride..].as_ptr().wrapping_add(vstride);
                    prefetch(next_k, used * dh * LANES);
                    prefetch(next_v, (t + 1) * dh);
                }
                let src = &qkv[bi * 3 * d + h * dh..];
                let (q, kn, vn) = (&src[..dh], &src[d..d + dh], &src[2 * d..2 * d + dh]);
                let kh = &mut kb[h * kstride..h * kstride + used * dh * LANES];
                let last = &mut kh[(used - 1) * dh * LANES + t % LANES..];
                for (c, &kc) in kn.iter().enumerate() {
                    last[c * LANES] = kc;
                }
                let vh = &mut vb[h * vstride..h * vstride + (t + 1) * dh];
                vh[t * dh..].copy_from_slice(vn);
                let row = &mut sc[h * row_len..h * row_len + used * LANES];
                block_scores(q, kh, scale, row);
                let row = &mut row[..=t];
                let hb = rows.map(|r| &r[h * (t + 1)..(h + 1) * (t + 1)]);
                causal_softmax_row(row, t, hb);
                weighted_rows(row, vh, &mut ob[h * dh..(h + 1) * dh]);
            }
        };
        let (sc, k, v) = (&mut self.scores, &mut self.k, &mut self.v);
        if rayon::current_num_threads() > 1 {
            out.par_chunks_mut(d)
                .zip(sc.par_chunks_mut(heads * row_len))
                .zip(k.par_chunks_mut(heads * kstride))
                .zip(v.par_chunks_mut(heads * vstride))
                .enumerate()
                .for_each(|(bi, (((ob, s), kb), vb))| task(bi, ob, s, kb, vb));
        } else {
            out.chunks_mut(d)
                .zip(sc.chunks_mut(heads * row_len))
                .zip(k.chunks_mut(heads * kstride))
                .zip(v.chunks_mut(heads * vstride))
                .enumerate()
                .for_each(|(bi, (((ob, s), kb), vb))| task(bi, ob, s, kb, vb));
        }
    }
}

/// Asks the cache for the `len` floats at `x`, a line at a time, ahead of their use: each head's
/// keys and values are a run of a few KiB apart from the last head's, too short for the
/// hardware's stream prefetcher to get ahead, and the attention waited on their lines. `x` may
/// point into memory another thread is writing: a prefetch reads nothing into the program.
#[inline]
fn prefetch(x: *const f32, len: usize) {
    /// f32s per 64-byte cache line.
    #[cfg(target_arch = "x86_64")]
    const LINE: usize = 16;
    #[cfg(target_arch = "x86_64")]
    for i in (0..len).step_by(LINE) {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        // SAFETY: a prefetch is a hint: it dereferences nothing and cannot fault.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(x.wrapping_add(i).cast()) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (x, len);
}

/// `out[8b + l] = scale · Σ_c q_c kb[b, c, l]` for each block `b` of eight positions in
/// `kb [blocks, dh, 8]`; two accumulators (even and odd channels) halve the add chain.
fn block_scores(q: &[f32], kb: &[f32], scale: f32, out: &mut [f32]) {
    let dh = q.len();
    for (blk, o) in kb.chunks_exact(dh * LANES).zip(out.chunks_exact_mut(LANES)) {
        let (mut a0, mut a1) = ([0.0f32; LANES], [0.0f32; LANES]);
        let (mut qs, mut ks) = (q.chunks_exact(2), blk.chunks_exact(2 * LANES));
        for (q2, k2) in (&mut qs).zip(&mut ks) {
            let k2: &[f32; 2 * LANES] = k2.try_into().expect("two lanes of keys");
            for l in 0..LANES {
                a0[l] += q2[0] * k2[l];
                a1[l] += q2[1] * k2[LANES + l];
            }
        }
        if let [qc] = qs.remainder() {
            let k1: &[f32; LANES] = ks.remainder().try_into().expect("one lane of keys");
            for l in 0..LANES {
                a0[l] += qc * k1[l];
            }
        }
        for l in 0..LANES {
            o[l] = scale * (a0[l] + a1[l]);
        }
    }
}

/// `o = Σ_j p_j v_j` over the rows `v_j` (width `o.len()`) of `v`: each group of eight channels
/// sums in four register-held accumulators, one per row of each run of four (the rows past the
/// last run go to the first), so four add chains run side by side instead of one.
fn weighted_rows(p: &[f32], v: &[f32], o: &mut [f32]) {
    let dh = o.len();
    let rows = v.chunks_exact(dh).zip(p);
    let mut groups = o.chunks_exact_mut(LANES);
    for (g, og) in (&mut groups).enumerate() {
        let mut acc = [[0.0f32; LANES]; 4];
        let lanes = |row: &[f32]| -> [f32; LANES] {
            row[g * LANES..(g + 1) * LANES]
                .try_into()
                .expect("eight channels")
        };
        for (r4, p4) in v.chunks_exact(4 * dh).zip(p.chunks_exact(4)) {
            for (a, (row, &pj)) in acc.iter_mut().zip(r4.chunks_exact(dh).zip(p4)) {
                let r = lanes(row);
                for l in 0..LANES {
                    a[l] += pj * r[l];
                }
            }
        }
        let done = p.len() / 4 * 4;
        for (row, &pj) in rows.clone().skip(done) {
            let r = lanes(row);
            for l in 0..LANES {
                acc[0][l] += pj * r[l];
            }
        }
        for l in 0..LANES {
            og[l] = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
        }
    }
    let c0 = dh - groups.into_remainder().len();
    for (c, oc) in o.iter_mut().enumerate().skip(c0) {
        *oc = rows.clone().map(|(row, &pj)| pj * row[c]).sum();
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

    /// Cached steps against the plain attention, for head widths of 3 to 40 (below, at and past
    /// one 8-lane vector; 16 and 32 are those of the d = 64 and d = 128 bases), contexts up to 45
    /// positions (not all key blocks whole), and a second episode after a reset, whose key blocks
    /// still hold the first one's keys past its position; on one thread and on two (the
    /// sequential and the parallel loop).
    #[test]
    fn cached_steps_equal_plain_attention() {
        for threads in [1, 2] {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("thread pool")
                .install(check_cached_steps);
        }
    }

    fn check_cached_steps() {
        for &(heads, dh, len) in &[
            (2, 3, 11),
            (1, 8, 37),
            (4, 16, 45),
            (1, 25, 33),
            (2, 32, 32),
            (1, 40, 23),
        ] {
            let (b, d) = (2, heads * dh);
            let mut cache = KvCache::new(b, heads, d, len);
            let mut out = vec![0.0; b * d];
            for episode in 0..2 {
                let qkv: Vec<Vec<f32>> = (0..len)
                    .map(|s| {
                        (0..b * 3 * d)
                            .map(|i| {
                                let x = (s * 7919 + i * 104_729 + episode * 331) % 2000;
                                x as f32 / 1000.0 - 1.0
                            })
                            .collect()
                    })
                    .collect();
                cache.reset();
                for (t, row) in qkv.iter().enumerate() {
                    cache.step(row, None, &mut out);
                    for bi in 0..b {
                        for h in 0..heads {
                            let want = naive(&qkv, bi, h, heads, dh, t);
                            let got = &out[bi * d + h * dh..bi * d + (h + 1) * dh];
                            for (g, w) in got.iter().zip(&want) {
                                assert!(
                                    (g - w).abs() < 1e-5 * (1.0 + w.abs()),
                                    "dh {dh}, episode {episode}, step {t}, row {bi}, head {h}: \
                                     {g} vs {w}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
