//! Linear layers `y = x·Wᵀ + b` (weights `[out, in]` as in PyTorch) and batched matrix products
//! `C_i = op(A_i)·op(B_i)` (op = optional transpose), e.g. per-time-step controller matrices.
//!
//! Backward of `y = x·Wᵀ + b`: `dx = dy·W`, `dW = dyᵀ·x`, `db = Σ_rows dy`. With a fused
//! activation `y = f(x·Wᵀ + b)` the products see `dz = dy ⊙ f'(z)`, f' read from y, so only y
//! is kept: an MLP's hidden layer stores one activation tensor instead of two.
//! An input at least 512 wide and mostly zeros (the one-hot observations) takes the products
//! over its non-zeros instead ([`sparse`]).
//! Backward of `C = op(A)·op(B)`: `d op(A) = dC·op(B)ᵀ`, `d op(B) = op(A)ᵀ·dC`, each written
//! through the same transposed view as its input, so no transpose is ever materialised.

use faer::{MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::tensor::gemm::{
    PAR_MIN_FLOPS, add_col_sums, add_to_rows, gemm, gemm_with, par_chunks, par_for, view, view_mut,
};
use crate::tensor::ops::elementwise::{per_unary, unary_inplace};
use crate::tensor::ops::sparse;
use crate::tensor::pool::Buf;
use crate::tensor::shape::Shape;
use crate::tensor::tape::{Op, Slots, Tape, Unary, Vals, Var};
use crate::tensor::vecmath::broadcast_runs;

/// `y[n, o] = x[n, i]·w[o, i]ᵀ + b[o]`.
pub fn linear_forward(
    y: &mut [f32],
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    n: usize,
    i: usize,
    o: usize,
) {
    if sparse::is_sparse(x, n, i) {
        sparse::product(y, x, w, n, i, o);
    } else {
        gemm(
            view_mut(y, n, o, o),
            false,
            view(x, n, i, i),
            view(w, o, i, i).transpose(),
            1.0,
        );
    }
    // The bias after the product, in one pass (copying it into each row first costs a memmove
    // call per row and makes the GEMM read its output).
    if let Some(b) = b {
        add_to_rows(y, b);
    }
}

/// `y ← f(y + b)` in one pass (`b` broadcast over the rows).
fn bias_act(y: &mut [f32], b: Option<&[f32]>, f: Unary) {
    match b {
        None => unary_inplace(y, f),
        Some(b) => per_unary!(f, F => par_chunks(y, |o, c| {
            broadcast_runs(o, c.len(), b.len(), |i, k, n| {
                for (y, b) in c[i..i + n].iter_mut().zip(&b[k..k + n]) {
                    *y = F.apply(*y + b);
                }
            });
        })),
    }
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_backward(
    g: &[f32],
    y: &[f32],
    x: Var,
    w: Var,
    b: Option<Var>,
    act: Option<Unary>,
    v: &Vals,
    s: &mut Slots,
) {
    // dz = dy ⊙ f'(z), with f' read from y.
    let dz = act.map(|f| {
        let mut dz = Buf::scratch(g.len());
        per_unary!(f, F => par_chunks(&mut dz, |o, c| {
            for ((d, &g), &y) in c.iter_mut().zip(&g[o..]).zip(&y[o..]) {
                *d = g * F.derivative(y, y);
            }
        }));
        dz
    });
    let g = dz.as_deref().unwrap_or(g);
    let ws = s.shape(w);
    let (o, i) = (ws.dim(0), ws.dim(1));
    let n = g.len() / o;
    let mut dx = s.take_out(x);
    if let Some(dx) = dx.as_mut() {
        gemm(
            view_mut(&mut dx.buf, n, i, i),
            dx.acc,
            view(g, n, o, o),
            view(v.get(w), o, i, i),
            1.0,
        );
    }
    s.put_out(x, dx);
    let mut dw = s.take_out(w);
    if let Some(dw) = dw.as_mut() {
        let xv = v.get(x);
        if sparse::is_sparse(xv, n, i) {
            sparse::weight_grad(&mut dw.buf, dw.acc, g, xv, n, i, o);
        } else {
            gemm(
                view_mut(&mut dw.buf, o, i, i),
                dw.acc,
                view(g, n, o, o).transpose(),
                view(xv, n, i, i),
                1.0,
            );
        }
    }
    s.put_out(w, dw);
    if let Some(b) = b {
        let mut db = s.take(b);
        if let Some(db) = db.as_deref_mut() {
            add_col_sums(db, g, o);
        }
        s.put(b, db);
    }
}

/// `op(M)` for a stored row-major `rows × cols` matrix: itself or its transpose.
fn op_view(m: &[f32], rows: usize, cols: usize, t: bool) -> MatRef<'_, f32> {
    let m = view(m, rows, cols, cols);
    if t { m.transpose() } else { m }
}

fn op_view_mut(m: &mut [f32], rows: usize, cols: usize, t: bool) -> MatMut<'_, f32> {
    let m = view_mut(m, rows, cols, cols);
    if t { m.transpose_mut() } else { m }
}

/// Runs `f(index, chunk, par)` over the `per`-sized chunks of `out`: in parallel over the batch
/// with sequential GEMMs when each product is small, else one after another with threaded GEMMs.
fn over_batch(
    out: &mut [f32],
    per: usize,
    (m, n, k): (usize, usize, usize),
    f: impl Fn(usize, &mut [f32], Par) + Sync,
) {
    if m * n * k < PAR_MIN_FLOPS && rayon::current_num_threads() > 1 {
        out.par_chunks_mut(per)
            .enumerate()
            .for_each(|(i, c)| f(i, c, Par::Seq));
    } else {
        let par = par_for(m, n, k);
        out.chunks_mut(per)
            .enumerate()
            .for_each(|(i, c)| f(i, c, par));
    }
}

/// Dimensions `(batch, m, k, n)` of `op(A)·op(B)` for stored shapes `a`, `b` (rank 3).
fn bmm_dims(a: Shape, b: Shape, ta: bool, tb: bool) -> (usize, usize, usize, usize) {
    assert!(
        a.rank() == 3 && b.rank() == 3 && a.dim(0) == b.dim(0),
        "bmm of {a:?} and {b:?}"
    );
    let (m, k) = if ta {
        (a.dim(2), a.dim(1))
    } else {
        (a.dim(1), a.dim(2))
    };
    let (k2, n) = if tb {
        (b.dim(2), b.dim(1))
    } else {
        (b.dim(1), b.dim(2))
    };
    assert_eq!(
        k, k2,
        "bmm inner dimensions of {a:?} (t={ta}) and {b:?} (t={tb})"
    );
    (a.dim(0), m, k, n)
}

impl Tape<'_> {
    /// `x·Wᵀ + b` over the last dimension of `x` (`w: [out, in]`, `b: [out]`).
    pub fn linear(&mut self, x: Var, w: Var, b: Option<Var>) -> Var {
        self.linear_fused(x, w, b, None)
    }

    /// `f(x·Wᵀ + b)`, one op: the activation is applied in the pass that adds the bias and its
    /// input is not kept. Equal to [`linear`](Self::linear) then [`unary`](Self::unary), bit
    /// for bit; activations whose derivative needs their input (GELU, softplus) run as those two.
    pub fn linear_act(&mut self, x: Var, w: Var, b: Option<Var>, f: Unary) -> Var {
        if f.derivative_from_output() {
            self.linear_fused(x, w, b, Some(f))
        } else {
            let z = self.linear(x, w, b);
            self.unary(z, f)
        }
    }

    fn linear_fused(&mut self, x: Var, w: Var, b: Option<Var>, act: Option<Unary>) -> Var {
        let (xs, ws) = (self.shape(x), self.shape(w));
        assert!(
            ws.rank() == 2 && xs.last() == ws.dim(1),
            "linear: x {xs:?} with weight {ws:?}"
        );
        let (n, i, o) = (xs.rows(), ws.dim(1), ws.dim(0));
        if let Some(b) = b {
            assert_eq!(self.shape(b).dims(), &[o], "linear: bias shape");
        }
        let mut y = Buf::scratch(n * o);
        let vals = self.vals();
        let (xv, wv, bv) = (vals.get(x), vals.get(w), b.map(|b| vals.get(b)));
        match act {
            None => linear_forward(&mut y, xv, wv, bv, n, i, o),
            Some(f) => {
                linear_forward(&mut y, xv, wv, None, n, i, o);
                bias_act(&mut y, bv, f);
            }
        }
        self.push(
            y,
            xs.with_last(o),
            &[x, w, b.unwrap_or(x)],
            Op::Linear { x, w, b, act },
        )
    }

    /// Batched `op(a_i)·op(b_i)` for rank-3 `a`, `b` (`ta`/`tb` transpose each matrix).
    pub fn bmm(&mut self, a: Var, b: Var, ta: bool, tb: bool) -> Var {
        let (sa, sb) = (self.shape(a), self.shape(b));
        let (batch, m, k, n) = bmm_dims(sa, sb, ta, tb);
        let mut c = Buf::scratch(batch * m * n);
        let vals = self.vals();
        let (av, bv) = (vals.get(a), vals.get(b));
        let (ra, ca) = (sa.dim(1), sa.dim(2));
        let (rb, cb) = (sb.dim(1), sb.dim(2));
        over_batch(&mut c, m * n, (m, n, k), |i, ci, par| {
            gemm_with(
                view_mut(ci, m, n, n),
                false,
                op_view(&av[i * ra * ca..(i + 1) * ra * ca], ra, ca, ta),
                op_view(&bv[i * rb * cb..(i + 1) * rb * cb], rb, cb, tb),
                1.0,
                par,
            );
        });
        self.push(
            c,
            Shape::new(&[batch, m, n]),
            &[a, b],
            Op::Bmm { a, b, ta, tb },
        )
    }
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn bmm_backward(
    g: &[f32],
    out: Shape,
    a: Var,
    b: Var,
    ta: bool,
    tb: bool,
    v: &Vals,
    s: &mut Slots,
) {
    let (sa, sb) = (s.shape(a), s.shape(b));
    let (m, n) = (out.dim(1), out.dim(2));
    let (ra, ca) = (sa.dim(1), sa.dim(2));
    let (rb, cb) = (sb.dim(1), sb.dim(2));
    let k = if ta { ra } else { ca };
    let (av, bv) = (v.get(a), v.get(b));
    let mut da = s.take(a);
    if let Some(da) = da.as_deref_mut() {
        over_batch(da, ra * ca, (m, k, n), |i, dai, par| {
            gemm_with(
                op_view_mut(dai, ra, ca, ta),
                true,
                view(&g[i * m * n..(i + 1) * m * n], m, n, n),
                op_view(&bv[i * rb * cb..(i + 1) * rb * cb], rb, cb, tb).transpose(),
                1.0,
                par,
            );
        });
    }
    s.put(a, da);
    let mut db = s.take(b);
    if let Some(db) = db.as_deref_mut() {
        over_batch(db, rb * cb, (k, n, m), |i, dbi, par| {
            gemm_with(
                op_view_mut(dbi, rb, cb, tb),
                true,
                op_view(&av[i * ra * ca..(i + 1) * ra * ca], ra, ca, ta).transpose(),
                view(&g[i * m * n..(i + 1) * m * n], m, n, n),
                1.0,
                par,
            );
        });
    }
    s.put(b, db);
}
