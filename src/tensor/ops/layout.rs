//! Layout ops: concatenation and slicing along any axis, and reshape. A tensor seen around axis
//! `k` is `[outer, d_k, inner]`; concat/slice copy contiguous `d·inner` blocks per `outer` index.
//! Backward is the adjoint copy: slice of the gradient for concat, scatter-add for slice.

use crate::tensor::pool::Buf;
use crate::tensor::shape::Shape;
use crate::tensor::tape::{Op, Slots, Tape, Var};

impl Tape<'_> {
    /// Concatenates `xs` along `axis` (all other dimensions equal).
    pub fn concat(&mut self, xs: &[Var], axis: usize) -> Var {
        assert!(!xs.is_empty(), "concat of nothing");
        let s0 = self.shape(xs[0]);
        let mut total = 0;
        for &x in xs {
            let s = self.shape(x);
            assert!(
                s.rank() == s0.rank() && (0..s.rank()).all(|k| k == axis || s.dim(k) == s0.dim(k)),
                "concat along {axis}: {s:?} vs {s0:?}"
            );
            total += s.dim(axis);
        }
        let out = s0.with_dim(axis, total);
        let (outer, inner) = out.split_at_axis(axis);
        let mut y = Buf::scratch(out.numel());
        let mut off = 0;
        for &x in xs {
            let w = self.shape(x).dim(axis) * inner;
            let xv = self.value(x);
            for o in 0..outer {
                let dst = o * total * inner + off;
                y[dst..dst + w].copy_from_slice(&xv[o * w..(o + 1) * w]);
            }
            off += w;
        }
        self.push(
            y,
            out,
            xs,
            Op::Concat {
                xs: xs.to_vec(),
                axis,
            },
        )
    }

    /// Elements `start..start + len` of `x` along `axis`.
    pub fn slice(&mut self, x: Var, axis: usize, start: usize, len: usize) -> Var {
        let s = self.shape(x);
        let d = s.dim(axis);
        assert!(
            start + len <= d,
            "slice {start}..{} of axis {axis} of {s:?}",
            start + len
        );
        let out = s.with_dim(axis, len);
        let (outer, inner) = s.split_at_axis(axis);
        let xv = self.value(x);
        let mut y = Buf::scratch(out.numel());
        let w = len * inner;
        for o in 0..outer {
            let src = (o * d + start) * inner;
            y[o * w..(o + 1) * w].copy_from_slice(&xv[src..src + w]);
        }
        self.push(y, out, &[x], Op::Slice { x, axis, start })
    }

    /// `x` with a new shape of the same size (no copy: the node shares `x`'s values).
    pub fn reshape(&mut self, x: Var, shape: impl Into<Shape>) -> Var {
        let shape = shape.into();
        assert_eq!(
            shape.numel(),
            self.shape(x).numel(),
            "reshape {:?} to {shape:?}",
            self.shape(x)
        );
        self.push_alias(x, shape, Op::Reshape { x })
    }
}

pub(crate) fn concat_backward(g: &[f32], out: Shape, xs: &[Var], axis: usize, s: &mut Slots) {
    let (outer, inner) = out.split_at_axis(axis);
    let total = out.dim(axis);
    let mut off = 0;
    for &x in xs {
        let w = s.shape(x).dim(axis) * inner;
        let mut dx = s.take(x);
        if let Some(dx) = dx.as_deref_mut() {
            for o in 0..outer {
                let src = o * total * inner + off;
                for (d, g) in dx[o * w..(o + 1) * w].iter_mut().zip(&g[src..src + w]) {
                    *d += g;
                }
            }
        }
        s.put(x, dx);
        off += w;
    }
}

pub(crate) fn slice_backward(
    g: &[f32],
    out: Shape,
    x: Var,
    axis: usize,
    start: usize,
    s: &mut Slots,
) {
    let xs = s.shape(x);
    let d = xs.dim(axis);
    let (outer, inner) = xs.split_at_axis(axis);
    let w = out.dim(axis) * inner;
    let mut dx = s.take(x);
    if let Some(dx) = dx.as_deref_mut() {
        for o in 0..outer {
            let dst = (o * d + start) * inner;
            for (d, g) in dx[dst..dst + w].iter_mut().zip(&g[o * w..(o + 1) * w]) {
                *d += g;
            }
        }
    }
    s.put(x, dx);
}
