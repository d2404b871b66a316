//! Causal multi-head self-attention with an additive relative-position bias, fused.
//!
//! Input `qkv: [B, T, 3D]` (queries, keys, values side by side, head `h` in columns
//! `h·dh..(h+1)·dh` of each), output `[B, T, D]`. Per batch row and head:
//! `S = QKᵀ/√dh + bias[h, bucket(i − j)]` for `j ≤ i` (−∞ above the diagonal), `P = softmax(S)`
//! by rows, `O = PV`. The bias table `[H, buckets]` is a parameter; `bucket` is T5's
//! relative-position bucketing ([`t5_buckets`]).
//!
//! Backward: `dP = dO·Vᵀ`, `dV = Pᵀ·dO`, `dS = P ⊙ (dP − rowsum(P ⊙ dP))`, `dQ = dS·K/√dh`,
//! `dK = dSᵀ·Q/√dh`, `dbias[h, k] = Σ_{i−j ∈ bucket k} dS_ij`. Each (batch, head) pair is one
//! rayon task running sequential GEMMs (these products are tiny; threading inside them is slower).

use std::sync::Arc;

use faer::{MatMut, Par};
use rayon::prelude::*;

use crate::tensor::gemm::{SharedMut, gemm_with, view};
use crate::tensor::pool::Buf;
use crate::tensor::shape::Shape;
use crate::tensor::tape::{Op, Slots, Tape, Vals, Var};
use crate::tensor::vecmath;

/// T5's bucket of the causal distance `n = i − j ≥ 0`: exact below `num_buckets / 2`, then
/// logarithmic up to `max_distance`, clamped to the last bucket.
pub fn t5_bucket(n: usize, num_buckets: usize, max_distance: usize) -> u32 {
    let exact = num_buckets / 2;
    if n < exact {
        return n as u32;
    }
    let log_ratio = (n as f32 / exact as f32).ln() / (max_distance as f32 / exact as f32).ln();
    let b = exact + (log_ratio * (num_buckets - exact) as f32) as usize;
    b.min(num_buckets - 1) as u32
}

/// Bucket of every causal distance `0..max_len` (the paper: 32 buckets; T5's max distance 128).
pub fn t5_buckets(max_len: usize, num_buckets: usize, max_distance: usize) -> Arc<[u32]> {
    (0..max_len)
        .map(|n| t5_bucket(n, num_buckets, max_distance))
        .collect()
}

/// A relative-position bias: the table `[H, buckets]` (a parameter) and the bucket of each
/// causal distance.
#[derive(Clone, Debug)]
pub struct RelBias {
    /// The bias table `[H, buckets]`.
    pub table: Var,
    /// `buckets[i − j]` indexes the table's columns; length ≥ the sequence length.
    pub buckets: Arc<[u32]>,
}

/// Geometry of one attention call.
#[derive(Clone, Copy, Debug)]
pub struct AttnDims {
    /// Batch size.
    pub b: usize,
    /// Sequence length.
    pub t: usize,
    /// Model width (all heads).
    pub d: usize,
    /// Number of heads.
    pub heads: usize,
}

impl AttnDims {
    fn dh(&self) -> usize {
        self.d / self.heads
    }
}

/// Adds the bias, applies the causal mask and softmaxes row `i` of scores in place (`row` has
/// at least `i + 1` entries; the rest is zeroed).
pub fn causal_softmax_row(row: &mut [f32], i: usize, bias: Option<(&[f32], &[u32])>) {
    if let Some((table, bk)) = bias {
        for (j, s) in row[..=i].iter_mut().enumerate() {
            *s += table[bk[i - j] as usize];
        }
    }
    let live = &mut row[..=i];
    let max = vecmath::max(live);
    live.iter_mut().for_each(|s| *s = vecmath::exp(*s - max));
    let inv = 1.0 / vecmath::sum(live);
    live.iter_mut().for_each(|s| *s *= inv);
    row[i + 1..].fill(0.0);
}

/// Full causal attention: writes `out [B, T, D]` and the probabilities `probs [B, H, T, T]`.
/// `bias` is the table `[H, buckets]` with the bucket of each distance.
pub fn attention_forward(
    out: &mut [f32],
    probs: &mut [f32],
    qkv: &[f32],
    dims: AttnDims,
    bias: Option<(&[f32], &[u32])>,
) {
    let AttnDims { t, d, heads, .. } = dims;
    let dh = dims.dh();
    let scale = 1.0 / (dh as f32).sqrt();
    let out_ptr = SharedMut(out.as_mut_ptr());
    let nb = bias.map_or(0, |(tab, _)| tab.len() / heads);
    let task = |bh: usize, p: &mut [f32]| {
        let (bi, h) = (bh / heads, bh % heads);
        let base = bi * t * 3 * d + h * dh;
        let q = view(&qkv[base..], t, dh, 3 * d);
        let k = view(&qkv[base + d..], t, dh, 3 * d);
        let v = view(&qkv[base + 2 * d..], t, dh, 3 * d);
        gemm_with(
            crate::tensor::gemm::view_mut(p, t, t, t),
            false,
            q,
            k.transpose(),
            scale,
            Par::Seq,
        );
        let hb = bias.map(|(tab, bk)| (&tab[h * nb..(h + 1) * nb], bk));
        for i in 0..t {
            causal_softmax_row(&mut p[i * t..(i + 1) * t], i, hb);
        }
        // SAFETY: task (bi, h) writes only rows of batch bi, columns h·dh..(h+1)·dh of `out`;
        // no two tasks share such a block, and `out` outlives the parallel loop.
        let o = unsafe {
            let ptr = out_ptr;
            MatMut::from_raw_parts_mut(ptr.0.add(bi * t * d + h * dh), t, dh, d as isize, 1)
        };
        gemm_with(o, false, view(p, t, t, t), v, 1.0, Par::Seq);
    };
    probs
        .par_chunks_mut(t * t)
        .enumerate()
        .for_each(|(bh, p)| task(bh, p));
}

impl Tape<'_> {
    /// Causal multi-head attention of `qkv [B, T, 3D]` with `heads` heads and an optional
    /// relative-position bias; returns `[B, T, D]`.
    pub fn attention(&mut self, qkv: Var, heads: usize, bias: Option<RelBias>) -> Var {
        let s = self.shape(qkv);
        assert!(
            s.rank() == 3 && s.dim(2).is_multiple_of(3 * heads),
            "attention: qkv {s:?} with {heads} heads"
        );
        let dims = AttnDims {
            b: s.dim(0),
            t: s.dim(1),
            d: s.dim(2) / 3,
            heads,
        };
        if let Some(rb) = &bias {
            let ts = self.shape(rb.table);
            assert!(
                ts.rank() == 2 && ts.dim(0) == heads,
                "attention: bias table {ts:?} for {heads} heads"
            );
            assert!(
                rb.buckets.len() >= dims.t,
                "attention: {} buckets for length {}",
                rb.buckets.len(),
                dims.t
            );
            assert!(
                rb.buckets.iter().all(|&k| (k as usize) < ts.dim(1)),
                "attention: bucket out of table"
            );
        }
        let mut out = Buf::scratch(dims.b * dims.t * dims.d);
        let mut probs = Buf::scratch(dims.b * heads * dims.t * dims.t);
        let vals = self.vals();
        let bv = bias
            .as_ref()
            .map(|rb| (vals.get(rb.table), &rb.buckets[..]));
        attention_forward(&mut out, &mut probs, vals.get(qkv), dims, bv);
        let inputs = [qkv, bias.as_ref().map_or(qkv, |rb| rb.table)];
        let bias = bias.map(|rb| (rb.table, rb.buckets));
        self.push(
            out,
            Shape::new(&[dims.b, dims.t, dims.d]),
            &inputs,
            Op::Attention {
                qkv,
                heads,
                bias,
                probs,
            },
        )
    }
}

pub(crate) fn attention_backward(
    g: &[f32],
    qkv: Var,
    heads: usize,
    bias: Option<&(Var, Arc<[u32]>)>,
    probs: &[f32],
    v: &Vals,
    s: &mut Slots,
) {
    let sh = s.shape(qkv);
    let (b, t, d) = (sh.dim(0), sh.dim(1), sh.dim(2) / 3);
    let dh = d / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let qv = v.get(qkv);
    let mut dqkv = s.take(qkv);
    let mut dtab = bias.and_then(|(tab, _)| s.take(*tab));
    if dqkv.is_none() && dtab.is_none() {
        return;
    }
    let nb = bias.map_or(0, |(tab, _)| s.shape(*tab).dim(1));
    let mut ds = Buf::scratch(b * heads * t * t);
    let mut partial = Buf::zeros(b * heads * nb.max(1));
    let dq_ptr = dqkv.as_deref_mut().map(|x| SharedMut(x.as_mut_ptr()));
    let task = |bh: usize, dsm: &mut [f32], part: &mut [f32]| {
        let (bi, h) = (bh / heads, bh % heads);
        let base = bi * t * 3 * d + h * dh;
        let q = view(&qv[base..], t, dh, 3 * d);
        let k = view(&qv[base + d..], t, dh, 3 * d);
        let vv = view(&qv[base + 2 * d..], t, dh, 3 * d);
        let dout = view(&g[bi * t * d + h * dh..], t, dh, d);
        let p = &probs[bh * t * t..(bh + 1) * t * t];
        // dP = dO·Vᵀ
        gemm_with(
            crate::tensor::gemm::view_mut(dsm, t, t, t),
            false,
            dout,
            vv.transpose(),
            1.0,
            Par::Seq,
        );
        for i in 0..t {
            let (pr, dr) = (&p[i * t..(i + 1) * t], &mut dsm[i * t..(i + 1) * t]);
            let dot = vecmath::dot(&pr[..=i], &dr[..=i]);
            for j in 0..=i {
                dr[j] = pr[j] * (dr[j] - dot);
            }
            dr[i + 1..].fill(0.0);
            if nb > 0 {
                let bk = &bias.expect("bias").1;
                for j in 0..=i {
                    part[bk[i - j] as usize] += dr[j];
                }
            }
        }
        if let Some(ptr) = dq_ptr {
            // SAFETY: task (bi, h) writes rows of batch bi, columns h·dh..(h+1)·dh of each of the
            // q, k, v thirds of `dqkv`; these blocks are disjoint across tasks.
            let (dq, dk, dv) = unsafe {
                let at = |off: usize| {
                    MatMut::from_raw_parts_mut(ptr.0.add(base + off), t, dh, 3 * d as isize, 1)
                };
                (at(0), at(d), at(2 * d))
            };
            let dsv = view(dsm, t, t, t);
            gemm_with(dv, true, view(p, t, t, t).transpose(), dout, 1.0, Par::Seq);
            gemm_with(dq, true, dsv, k, scale, Par::Seq);
            gemm_with(dk, true, dsv.transpose(), q, scale, Par::Seq);
        }
    };
    ds.par_chunks_mut(t * t)
        .zip(partial.par_chunks_mut(nb.max(1)))
        .enumerate()
        .for_each(|(bh, (dsm, part))| task(bh, dsm, part));
    s.put(qkv, dqkv);
    if let (Some(dt), Some((tab, _))) = (dtab.as_deref_mut(), bias) {
        for bh in 0..b * heads {
            let h = bh % heads;
            for (o, x) in dt[h * nb..(h + 1) * nb]
                .iter_mut()
                .zip(&partial[bh * nb..(bh + 1) * nb])
            {
                *o += x;
            }
        }
        s.put(*tab, dtab);
    }
}
