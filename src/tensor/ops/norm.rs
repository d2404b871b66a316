//! Layer normalisation over the last dimension: `y = γ ⊙ x̂ + β`, `x̂ = (x − μ)·r`,
//! `r = 1/√(σ² + ε)`.
//!
//! Backward per row (D features): `dx̂ = g ⊙ γ`,
//! `dx = r·(dx̂ − mean(dx̂) − x̂ ⊙ mean(dx̂ ⊙ x̂))`, `dγ = Σ_rows g ⊙ x̂`, `dβ = Σ_rows g`. The row
//! sums are done in fixed blocks of rows and combined in order (deterministic for any thread count).

use rayon::prelude::*;

use crate::tensor::pool::Buf;
use crate::tensor::tape::{GradOut, Op, Slots, Tape, Vals, Var};
use crate::tensor::vecmath;

/// Rows per parallel block.
const BLOCK: usize = 64;

/// Normalises each `d`-row of `x` into `y`; stores each row's mean and 1/std when asked.
pub fn layer_norm_forward(
    y: &mut [f32],
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    mut stats: Option<(&mut [f32], &mut [f32])>,
) {
    let d = gamma.len();
    let row = |r: usize, yr: &mut [f32]| -> (f32, f32) {
        let xr = &x[r * d..(r + 1) * d];
        let mean = vecmath::sum(xr) / d as f32;
        let var = vecmath::sq_dev(xr, mean) / d as f32;
        let rstd = 1.0 / (var + eps).sqrt();
        for j in 0..d {
            yr[j] = (xr[j] - mean) * rstd * gamma[j] + beta[j];
        }
        (mean, rstd)
    };
    let rows = x.len() / d;
    let blocks = |b: usize, yb: &mut [f32], mut st: Option<(&mut [f32], &mut [f32])>| {
        for (k, yr) in yb.chunks_mut(d).enumerate() {
            let (m, r) = row(b * BLOCK + k, yr);
            if let Some((ms, rs)) = st.as_mut() {
                ms[k] = m;
                rs[k] = r;
            }
        }
    };
    if rows >= 2 * BLOCK && rayon::current_num_threads() > 1 {
        match stats.as_mut() {
            Some((ms, rs)) => y
                .par_chunks_mut(BLOCK * d)
                .zip(ms.par_chunks_mut(BLOCK).zip(rs.par_chunks_mut(BLOCK)))
                .enumerate()
                .for_each(|(b, (yb, (m, r)))| blocks(b, yb, Some((m, r)))),
            None => y
                .par_chunks_mut(BLOCK * d)
                .enumerate()
                .for_each(|(b, yb)| blocks(b, yb, None)),
        }
    } else {
        for (b, yb) in y.chunks_mut(BLOCK * d).enumerate() {
            let st = stats
                .as_mut()
                .map(|(m, r)| (&mut m[b * BLOCK..], &mut r[b * BLOCK..]));
            blocks(b, yb, st);
        }
    }
}

impl Tape<'_> {
    /// Layer norm over the last dimension with gain `g` and shift `b` (both `[D]`).
    pub fn layer_norm(&mut self, x: Var, g: Var, b: Var, eps: f32) -> Var {
        let s = self.shape(x);
        let d = s.last();
        assert!(
            self.shape(g).dims() == [d] && self.shape(b).dims() == [d],
            "layer_norm of {s:?}: gain/shift must be [{d}]"
        );
        let rows = s.rows();
        let (mut y, mut mean, mut rstd) = (
            Buf::scratch(s.numel()),
            Buf::scratch(rows),
            Buf::scratch(rows),
        );
        let vals = self.vals();
        layer_norm_forward(
            &mut y,
            vals.get(x),
            vals.get(g),
            vals.get(b),
            eps,
            Some((&mut mean, &mut rstd)),
        );
        self.push(
            y,
            s,
            &[x, g, b],
            Op::LayerNorm {
                x,
                g,
                b,
                mean,
                rstd,
            },
        )
    }
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn layer_norm_backward(
    g: &[f32],
    x: Var,
    gain: Var,
    shift: Var,
    mean: &[f32],
    rstd: &[f32],
    v: &Vals,
    s: &mut Slots,
) {
    let (xv, gv) = (v.get(x), v.get(gain));
    let d = gv.len();
    let rows = xv.len() / d;
    let blocks = rows.div_ceil(BLOCK);
    let mut dx = s.take_out(x);
    let acc = dx.as_ref().is_some_and(|d| d.acc);
    // Per block: dγ partial then dβ partial.
    let mut partial = Buf::zeros(blocks * 2 * d);
    let block = |b: usize, dxb: Option<&mut [f32]>, p: &mut [f32]| {
        let (pg, pb) = p.split_at_mut(d);
        let mut dxb = dxb;
        // dx̂ and x̂ of the current row, so every loop below is a plain vectorisable zip and the
        // two row sums use vecmath's eight partial sums.
        let (mut dxh, mut xh) = (Buf::scratch(d), Buf::scratch(d));
        for k in 0..BLOCK.min(rows - b * BLOCK) {
            let r = b * BLOCK + k;
            let (xr, gr) = (&xv[r * d..(r + 1) * d], &g[r * d..(r + 1) * d]);
            let (m, rs) = (mean[r], rstd[r]);
            for j in 0..d {
                xh[j] = (xr[j] - m) * rs;
                dxh[j] = gr[j] * gv[j];
                pg[j] += gr[j] * xh[j];
                pb[j] += gr[j];
            }
            if let Some(dxb) = dxb.as_deref_mut() {
                let s1 = vecmath::sum(&dxh) / d as f32;
                let s2 = vecmath::dot(&dxh, &xh) / d as f32;
                for (j, dx) in dxb[k * d..(k + 1) * d].iter_mut().enumerate() {
                    GradOut::store(acc, dx, rs * (dxh[j] - s1 - xh[j] * s2));
                }
            }
        }
    };
    let par = blocks > 1 && rayon::current_num_threads() > 1;
    match dx.as_mut().map(|d| &mut d.buf[..]) {
        Some(dxv) if par => dxv
            .par_chunks_mut(BLOCK * d)
            .zip(partial.par_chunks_mut(2 * d))
            .enumerate()
            .for_each(|(b, (dxb, p))| block(b, Some(dxb), p)),
        Some(dxv) => dxv
            .chunks_mut(BLOCK * d)
            .zip(partial.chunks_mut(2 * d))
            .enumerate()
            .for_each(|(b, (dxb, p))| block(b, Some(dxb), p)),
        None if par => partial
            .par_chunks_mut(2 * d)
            .enumerate()
            .for_each(|(b, p)| block(b, None, p)),
        None => partial
            .chunks_mut(2 * d)
            .enumerate()
            .for_each(|(b, p)| block(b, None, p)),
    }
    s.put_out(x, dx);
    for (var, off) in [(gain, 0), (shift, d)] {
        let mut dp = s.take(var);
        if let Some(dp) = dp.as_deref_mut() {
            for p in partial.chunks(2 * d) {
                for (o, v) in dp.iter_mut().zip(&p[off..off + d]) {
                    *o += v;
                }
            }
        }
        s.put(var, dp);
    }
}
