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
//! rayon task running sequential GEMMs (these products are tiny; threading inside them is slower),
//! over row blocks of the causal triangle so that the zero upper part is mostly skipped.

use std::sync::Arc;

use faer::{MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::tensor::gemm::{SharedMut, gemm_with, view, view_mut};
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

    /// Task `bh` (batch row, head) of the packed `qkv [B, T, 3D]`: its batch row `bi`, the
    /// offset `base` of its query columns, and its q, k, v as `[T, dh]` views.
    fn head<'a>(&self, qkv: &'a [f32], bh: usize) -> (usize, usize, [MatRef<'a, f32>; 3]) {
        let (t, d, dh) = (self.t, self.d, self.dh());
        let (bi, h) = (bh / self.heads, bh % self.heads);
        let base = bi * t * 3 * d + h * dh;
        let part = |k: usize| view(&qkv[base + k * d..], t, dh, 3 * d);
        (bi, base, [part(0), part(1), part(2)])
    }
}

/// The bias of every causal distance laid out as rows: `out[h][i·t + j] = table[h, bucket(i −
/// j)]` for `j ≤ i < t` (`table [H, buckets]`), so that adding it to a row of scores is a
/// contiguous, vectorised add instead of a gather per score.
pub fn bias_rows(table: &[f32], heads: usize, buckets: &[u32], t: usize) -> Buf {
    let nb = table.len() / heads;
    let mut out = Buf::zeros(heads * t * t);
    for (h, oh) in out.chunks_mut(t * t).enumerate() {
        for i in 0..t {
            for (j, o) in oh[i * t..=i * t + i].iter_mut().enumerate() {
                *o = table[h * nb + buckets[i - j] as usize];
            }
        }
    }
    out
}

/// Adds `bias[..=i]` (a row of [`bias_rows`]), applies the causal mask and softmaxes row `i` of
/// scores in place (`row` has at least `i + 1` entries; the rest is zeroed).
pub fn causal_softmax_row(row: &mut [f32], i: usize, bias: Option<&[f32]>) {
    if let Some(b) = bias {
        for (s, b) in row[..=i].iter_mut().zip(b) {
            *s += b;
        }
    }
    let live = &mut row[..=i];
    let max = vecmath::max(live);
    let inv = 1.0 / vecmath::exp_shifted_sum(live, max);
    live.iter_mut().for_each(|s| *s *= inv);
    row[i + 1..].fill(0.0);
}

/// Rows per block of the causal triangle: block `[i0, i1)` of queries sees keys `0..i1` only, so
/// the score and value products skip much of the zero upper triangle (3/4 of the full work
/// at T = 64) while each product stays large enough to run at GEMM speed (16-row blocks, 5/8 of
/// the work in twice the calls, measured no faster).
const ROW_BLOCK: usize = 32;

/// The row blocks `[i0, i1)` of a length-`t` sequence.
fn row_blocks(t: usize) -> impl DoubleEndedIterator<Item = (usize, usize)> {
    (0..t.div_ceil(ROW_BLOCK)).map(move |b| (b * ROW_BLOCK, ((b + 1) * ROW_BLOCK).min(t)))
}

/// Full causal attention: writes `out [B, T, D]` and the probabilities `probs [B, H, T, T]`
/// (entries right of each row block's last key are left unspecified; backward never reads them).
/// `bias` is the relative-position bias as [`bias_rows`] `[H, T, T]`.
pub fn attention_forward(
    out: &mut [f32],
    probs: &mut [f32],
    qkv: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
) {
    let AttnDims { t, d, heads, .. } = dims;
    let dh = dims.dh();
    let scale = 1.0 / (dh as f32).sqrt();
    let out_ptr = SharedMut(out.as_mut_ptr());
    let task = |bh: usize, p: &mut [f32]| {
        let (bi, _, [q, k, v]) = dims.head(qkv, bh);
        let h = bh % heads;
        let hb = bias.map(|b| &b[h * t * t..(h + 1) * t * t]);
        for (i0, i1) in row_blocks(t) {
            let rows = i1 - i0;
            // S[i0..i1, 0..i1]: the rest of these rows is above the diagonal.
            gemm_with(
                view_mut(&mut p[i0 * t..], rows, i1, t),
                false,
                q.subrows(i0, rows),
                k.subrows(0, i1).transpose(),
                scale,
                Par::Seq,
            );
            for i in i0..i1 {
                causal_softmax_row(&mut p[i * t..i * t + i1], i, hb.map(|b| &b[i * t..]));
            }
            // SAFETY: task (bi, h) writes only rows of batch bi, columns h·dh..(h+1)·dh of
            // `out`; no two tasks share such a block, and `out` outlives the parallel loop.
            let o = unsafe {
                let ptr = out_ptr;
                MatMut::from_raw_parts_mut(
                    ptr.0.add((bi * t + i0) * d + h * dh),
                    rows,
                    dh,
                    d as isize,
                    1,
                )
            };
            gemm_with(
                o,
                false,
                view(&p[i0 * t..], rows, i1, t),
                v.subrows(0, i1),
                1.0,
                Par::Seq,
            );
        }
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
        let rows = bias
            .as_ref()
            .map(|rb| bias_rows(vals.get(rb.table), heads, &rb.buckets, dims.t));
        attention_forward(&mut out, &mut probs, vals.get(qkv), dims, rows.as_deref());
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
    let mut dqkv = s.take_out(qkv);
    let mut dtab = bias.and_then(|(tab, _)| s.take(*tab));
    if dqkv.is_none() && dtab.is_none() {
        return;
    }
    let mut ds = Buf::scratch(b * heads * t * t);
    let acc = dqkv.as_ref().is_some_and(|d| d.acc);
    let dq_ptr = dqkv.as_mut().map(|x| SharedMut(x.buf.as_mut_ptr()));
    let dims = AttnDims { b, t, d, heads };
    let task = |bh: usize, dsm: &mut [f32]| {
        let (bi, base, [q, k, vv]) = dims.head(qv, bh);
        let h = bh % heads;
        let dout = view(&g[bi * t * d + h * dh..], t, dh, d);
        let p = &probs[bh * t * t..(bh + 1) * t * t];
        // The last row block first: it covers every key row, so it writes dK and dV where the
        // buffer is fresh and the earlier blocks add to the rows they see.
        for (n, (i0, i1)) in row_blocks(t).rev().enumerate() {
            let rows = i1 - i0;
            // dP = dO·Vᵀ on the block's live columns 0..i1.
            gemm_with(
                view_mut(&mut dsm[i0 * t..], rows, i1, t),
                false,
                dout.subrows(i0, rows),
                vv.subrows(0, i1).transpose(),
                1.0,
                Par::Seq,
            );
            for i in i0..i1 {
                let (pr, dr) = (&p[i * t..i * t + i1], &mut dsm[i * t..i * t + i1]);
                let dot = vecmath::dot(&pr[..=i], &dr[..=i]);
                for j in 0..=i {
                    dr[j] = pr[j] * (dr[j] - dot);
                }
                dr[i + 1..].fill(0.0);
            }
            if let Some(ptr) = dq_ptr {
                // SAFETY: task (bi, h) writes rows of batch bi, columns h·dh..(h+1)·dh of each
                // of the q, k, v thirds of `dqkv`; these blocks are disjoint across tasks.
                let at = |off: usize, row: usize, rows: usize| unsafe {
                    MatMut::from_raw_parts_mut(
                        ptr.0.add(base + row * 3 * d + off),
                        rows,
                        dh,
                        3 * d as isize,
                        1,
                    )
                };
                let (dq, dk, dv) = (at(0, i0, rows), at(d, 0, i1), at(2 * d, 0, i1));
                let (pb, dsb) = (
                    view(&p[i0 * t..], rows, i1, t),
                    view(&dsm[i0 * t..], rows, i1, t),
                );
                let add = acc || n > 0;
                gemm_with(
                    dv,
                    add,
                    pb.transpose(),
                    dout.subrows(i0, rows),
                    1.0,
                    Par::Seq,
                );
                gemm_with(dq, acc, dsb, k.subrows(0, i1), scale, Par::Seq);
                gemm_with(
                    dk,
                    add,
                    dsb.transpose(),
                    q.subrows(i0, rows),
                    scale,
                    Par::Seq,
                );
            }
        }
    };
    ds.par_chunks_mut(t * t)
        .enumerate()
        .for_each(|(bh, dsm)| task(bh, dsm));
    s.put_out(qkv, dqkv);
    if let (Some(dt), Some((tab, buckets))) = (dtab.as_deref_mut(), bias) {
        // dbias[h, k] = Σ_b Σ_{i−j ∈ bucket k} dS: first Σ_b over the lower triangle (vectorised
        // row adds), then one pass per head over the buckets.
        let nb = dt.len() / heads;
        let mut sums = Buf::zeros(heads * t * t);
        let per_head = |h: usize, acc: &mut [f32]| {
            for bi in 0..b {
                let dsm = &ds[(bi * heads + h) * t * t..][..t * t];
                for i in 0..t {
                    for (a, x) in acc[i * t..=i * t + i].iter_mut().zip(&dsm[i * t..]) {
                        *a += x;
                    }
                }
            }
        };
        if rayon::current_num_threads() > 1 {
            sums.par_chunks_mut(t * t)
                .enumerate()
                .for_each(|(h, acc)| per_head(h, acc));
        } else {
            sums.chunks_mut(t * t)
                .enumerate()
                .for_each(|(h, acc)| per_head(h, acc));
        }
        for (h, acc) in sums.chunks(t * t).enumerate() {
            for i in 0..t {
                for j in 0..=i {
                    dt[h * nb + buckets[i - j] as usize] += acc[i * t + j];
                }
            }
        }
        s.put(*tab, dtab);
    }
}
