//! The define-by-run reverse-mode tape.
//!
//! Every op appends one node (its value, shape, and what its backward needs) and returns a
//! [`Var`]. [`Tape::backward`] walks the nodes in reverse and calls each op's hand-written
//! backward (kept beside its forward in `ops/`). Gradients are computed only where asked: a node
//! requires a gradient when grad mode is on and one of its inputs does; a frozen parameter never
//! does, so its weight gradient is never computed, while gradients still flow through its op to
//! earlier inputs that need them.
//!
//! Parameter values are borrowed from the [`ParamStore`], not copied; every other buffer comes
//! from the thread-local [`pool`](super::pool) and returns there when the tape is dropped.

use std::sync::Arc;

use super::ops::{attention, elementwise, layout, linear, loss, norm, recurrent};
use super::params::{Grads, ParamId, ParamStore};
use super::pool::Buf;
use super::shape::Shape;

/// A value on a [`Tape`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var(pub(crate) usize);

/// Errors of the tape.
#[derive(Debug, thiserror::Error)]
pub enum TapeError {
    /// `backward` of a value that is not a single number.
    #[error("backward needs a scalar loss, got shape {0:?}")]
    NotScalar(Shape),
    /// `backward` of a value that does not depend on anything that needs a gradient.
    #[error("the loss does not require a gradient (every parameter frozen, or no-grad mode)")]
    NoGrad,
}

/// Elementwise functions of [`Tape::unary`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unary {
    /// max(x, 0).
    Relu,
    /// GELU, tanh approximation (PyTorch `approximate="tanh"`).
    Gelu,
    /// 1 / (1 + e^{−x}).
    Sigmoid,
    /// tanh x.
    Tanh,
    /// ln(1 + e^x).
    Softplus,
    /// e^x.
    Exp,
    /// √x (x ≥ 0).
    Sqrt,
}

/// What a node's backward needs; one variant per fused op.
pub(crate) enum Op {
    Leaf,
    Linear {
        x: Var,
        w: Var,
        b: Option<Var>,
        /// An activation applied to the output (its derivative read from the output).
        act: Option<Unary>,
    },
    Bmm {
        a: Var,
        b: Var,
        ta: bool,
        tb: bool,
    },
    Add {
        a: Var,
        b: Var,
    },
    Mul {
        a: Var,
        b: Var,
    },
    Affine {
        x: Var,
        alpha: f32,
    },
    Unary {
        x: Var,
        f: Unary,
    },
    Concat {
        xs: Vec<Var>,
        axis: usize,
    },
    Slice {
        x: Var,
        axis: usize,
        start: usize,
    },
    Reshape {
        x: Var,
    },
    LayerNorm {
        x: Var,
        g: Var,
        b: Var,
        mean: Buf,
        rstd: Buf,
    },
    Attention {
        qkv: Var,
        heads: usize,
        bias: Option<(Var, Arc<[u32]>)>,
        probs: Buf,
    },
    Gru {
        x: Var,
        h0: Option<Var>,
        w: recurrent::GruWeights,
        gates: Buf,
    },
    Scan {
        a: Var,
        x: Var,
        h0: Option<Var>,
    },
    CrossEntropy {
        logits: Var,
        dlogits: Buf,
    },
    GaussLogLik {
        x: Var,
        mu: Var,
        logvar: Var,
    },
    LogProb {
        logits: Var,
        targets: Vec<u32>,
        probs: Buf,
    },
    LogSoftmax {
        logits: Var,
    },
    KlStdNormal {
        mu: Var,
        logvar: Var,
    },
    Sum {
        x: Var,
    },
    Mean {
        x: Var,
    },
}

pub(crate) enum Val {
    Owned(Buf),
    Param(ParamId),
    /// The value of another node (always an `Owned` or `Param` one): a reshape shares its
    /// input's buffer instead of copying it.
    Alias(usize),
}

pub(crate) struct Meta {
    pub shape: Shape,
    pub requires_grad: bool,
}

/// Read access to node values during backward.
pub(crate) struct Vals<'a> {
    vals: &'a [Val],
    params: Option<&'a ParamStore>,
}

impl<'a> Vals<'a> {
    pub fn get(&self, v: Var) -> &'a [f32] {
        match &self.vals[v.0] {
            Val::Owned(b) => b,
            Val::Param(id) => self.params.expect("param without store").value(*id),
            Val::Alias(root) => self.get(Var(*root)),
        }
    }
}

/// Gradient buffers during backward: take an input's gradient, accumulate into it, put it back.
pub(crate) struct Slots<'a> {
    grads: &'a mut [Option<Buf>],
    meta: &'a [Meta],
}

impl Slots<'_> {
    /// The gradient buffer of `v` to accumulate into, or `None` when `v` needs no gradient.
    pub fn take(&mut self, v: Var) -> Option<Buf> {
        if !self.meta[v.0].requires_grad {
            return None;
        }
        let n = self.meta[v.0].shape.numel();
        Some(self.grads[v.0].take().unwrap_or_else(|| Buf::zeros(n)))
    }

    /// The gradient buffer of `v` to write into, or `None` when `v` needs no gradient. Where `v`
    /// has no gradient yet the buffer is scratch (`acc` false) and the op overwrites every
    /// element, sparing a zero fill and a read of zeros (a GEMM writes instead of adding).
    pub fn take_out(&mut self, v: Var) -> Option<GradOut> {
        if !self.meta[v.0].requires_grad {
            return None;
        }
        Some(match self.grads[v.0].take() {
            Some(buf) => GradOut { buf, acc: true },
            None => GradOut {
                buf: Buf::scratch(self.meta[v.0].shape.numel()),
                acc: false,
            },
        })
    }

    /// Returns a buffer from [`take_out`](Self::take_out).
    pub fn put_out(&mut self, v: Var, g: Option<GradOut>) {
        self.put(v, g.map(|g| g.buf));
    }

    /// Hands `g` itself to `v` as (a term of) its gradient, for ops whose input gradient is the
    /// output gradient unchanged (a sum's addends, a reshape): no copy.
    pub fn pass(&mut self, v: Var, g: Buf) {
        if self.meta[v.0].requires_grad {
            self.put(v, Some(g));
        }
    }

    /// Returns a buffer from [`take`](Self::take); adds if `v` was taken twice (an op whose
    /// inputs alias).
    pub fn put(&mut self, v: Var, g: Option<Buf>) {
        if let Some(g) = g {
            match &mut self.grads[v.0] {
                Some(existing) => super::gemm::add_assign(existing, &g),
                slot => *slot = Some(g),
            }
        }
    }

    pub fn shape(&self, v: Var) -> Shape {
        self.meta[v.0].shape
    }
}

/// A gradient buffer an op writes into, from [`Slots::take_out`].
pub(crate) struct GradOut {
    pub buf: Buf,
    /// Whether `buf` already holds a gradient to add to; if not it is scratch to overwrite.
    pub acc: bool,
}

impl GradOut {
    /// Writes `v` into element `i`: adds when the buffer holds a gradient, else overwrites.
    #[inline(always)]
    pub fn store(acc: bool, d: &mut f32, v: f32) {
        if acc {
            *d += v;
        } else {
            *d = v;
        }
    }
}

/// A define-by-run tape borrowing the parameters it reads.
pub struct Tape<'p> {
    params: Option<&'p ParamStore>,
    vals: Vec<Val>,
    meta: Vec<Meta>,
    ops: Vec<Op>,
    grads: Vec<Option<Buf>>,
    param_vars: Vec<Option<Var>>,
    grad_enabled: bool,
}

impl<'p> Tape<'p> {
    /// A tape reading parameters from `params`.
    pub fn new(params: &'p ParamStore) -> Self {
        let mut t = Self::without_params();
        t.params = Some(params);
        t.param_vars = vec![None; params.len()];
        t
    }

    /// A tape without parameters (inputs and leaves only), e.g. for gradient checks.
    pub fn without_params() -> Self {
        Self {
            params: None,
            vals: Vec::new(),
            meta: Vec::new(),
            ops: Vec::new(),
            grads: Vec::new(),
            param_vars: Vec::new(),
            grad_enabled: true,
        }
    }

    /// Turns gradient recording on or off; with it off no node requires a gradient and ops keep
    /// nothing for backward (inference through the tape API).
    pub fn set_grad_enabled(&mut self, on: bool) {
        self.grad_enabled = on;
    }

    /// Whether gradient recording is on.
    pub fn grad_enabled(&self) -> bool {
        self.grad_enabled
    }

    /// The parameter `id` as a value; it requires a gradient unless frozen (or grad mode is off).
    /// Repeated calls return the same [`Var`] (whether it requires a gradient is fixed at the
    /// first call).
    pub fn param(&mut self, id: ParamId) -> Var {
        let store = self
            .params
            .expect("Tape::param on a tape without a parameter store");
        if let Some(v) = self.param_vars[id.0] {
            return v;
        }
        let p = store.get(id);
        let v = Var(self.vals.len());
        self.vals.push(Val::Param(id));
        self.meta.push(Meta {
            shape: p.shape,
            requires_grad: self.grad_enabled && !p.frozen,
        });
        self.ops.push(Op::Leaf);
        self.grads.push(None);
        self.param_vars[id.0] = Some(v);
        v
    }

    /// A constant input (no gradient).
    pub fn input(&mut self, data: &[f32], shape: impl Into<Shape>) -> Var {
        self.leaf(data, shape, false)
    }

    /// A leaf value that requires a gradient when `requires_grad` (read it with [`Tape::grad`]).
    pub fn leaf(&mut self, data: &[f32], shape: impl Into<Shape>, requires_grad: bool) -> Var {
        let shape = shape.into();
        assert_eq!(
            data.len(),
            shape.numel(),
            "leaf of shape {shape:?} given {} values",
            data.len()
        );
        let v = Var(self.vals.len());
        self.vals.push(Val::Owned(Buf::from_slice(data)));
        self.meta.push(Meta {
            shape,
            requires_grad: requires_grad && self.grad_enabled,
        });
        self.ops.push(Op::Leaf);
        self.grads.push(None);
        v
    }

    /// A copy of `x` that gradients do not flow through.
    pub fn detach(&mut self, x: Var) -> Var {
        let data = Buf::from_slice(self.value(x));
        self.push(data, self.shape(x), &[], Op::Leaf)
    }

    /// Appends a node computed by an op from `inputs`; keeps `op` only if a gradient is needed.
    pub(crate) fn push(&mut self, value: Buf, shape: Shape, inputs: &[Var], op: Op) -> Var {
        debug_assert_eq!(value.len(), shape.numel());
        self.push_val(Val::Owned(value), shape, inputs, op)
    }

    /// Appends a node whose value is `x`'s, seen with another shape of the same size.
    pub(crate) fn push_alias(&mut self, x: Var, shape: Shape, op: Op) -> Var {
        debug_assert_eq!(self.shape(x).numel(), shape.numel());
        let root = match self.vals[x.0] {
            Val::Alias(root) => root,
            _ => x.0,
        };
        self.push_val(Val::Alias(root), shape, &[x], op)
    }

    fn push_val(&mut self, val: Val, shape: Shape, inputs: &[Var], op: Op) -> Var {
        let requires_grad =
            self.grad_enabled && inputs.iter().any(|v| self.meta[v.0].requires_grad);
        let v = Var(self.vals.len());
        self.vals.push(val);
        self.meta.push(Meta {
            shape,
            requires_grad,
        });
        self.ops.push(if requires_grad { op } else { Op::Leaf });
        self.grads.push(None);
        v
    }

    /// The values of `v` (row-major).
    pub fn value(&self, v: Var) -> &[f32] {
        self.vals().get(v)
    }

    /// The shape of `v`.
    pub fn shape(&self, v: Var) -> Shape {
        self.meta[v.0].shape
    }

    /// Whether `v` will receive a gradient.
    pub fn requires_grad(&self, v: Var) -> bool {
        self.meta[v.0].requires_grad
    }

    /// Number of nodes recorded.
    pub fn len(&self) -> usize {
        self.vals.len()
    }

    /// Whether nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.vals.is_empty()
    }

    pub(crate) fn vals(&self) -> Vals<'_> {
        Vals {
            vals: &self.vals,
            params: self.params,
        }
    }

    /// Backpropagates from the scalar `loss` and returns the parameter gradients.
    pub fn backward(&mut self, loss: Var) -> Result<Grads, TapeError> {
        let shape = self.shape(loss);
        if shape.numel() != 1 {
            return Err(TapeError::NotScalar(shape));
        }
        if !self.requires_grad(loss) {
            return Err(TapeError::NoGrad);
        }
        self.backward_seeded(loss, &[1.0]);
        Ok(self.take_param_grads())
    }

    /// Backpropagates `seed` (the gradient of some scalar with respect to `out`); afterwards
    /// [`Tape::grad`] holds the gradient of every leaf that requires one.
    pub fn backward_seeded(&mut self, out: Var, seed: &[f32]) {
        assert_eq!(seed.len(), self.shape(out).numel(), "seed length");
        self.grads.iter_mut().for_each(|g| *g = None);
        self.grads[out.0] = Some(Buf::from_slice(seed));
        let vals = Vals {
            vals: &self.vals,
            params: self.params,
        };
        for i in (0..=out.0).rev() {
            if !self.meta[i].requires_grad || matches!(self.ops[i], Op::Leaf) {
                continue;
            }
            let Some(g) = self.grads[i].take() else {
                continue;
            };
            let mut slots = Slots {
                grads: &mut self.grads,
                meta: &self.meta,
            };
            let y = vals.get(Var(i));
            let shape = self.meta[i].shape;
            dispatch(&self.ops[i], g, y, shape, &vals, &mut slots);
        }
    }

    /// The gradient of `v` after a backward pass (leaves only; intermediate gradients are freed).
    pub fn grad(&self, v: Var) -> Option<&[f32]> {
        self.grads[v.0].as_deref()
    }

    /// Moves the parameter gradients out of the tape.
    pub fn take_param_grads(&mut self) -> Grads {
        let mut by_param: Vec<Option<Buf>> = (0..self.param_vars.len()).map(|_| None).collect();
        for (p, v) in self.param_vars.iter().enumerate() {
            if let Some(v) = v {
                by_param[p] = self.grads[v.0].take();
            }
        }
        Grads { by_param }
    }
}

/// Calls the backward of the op that produced a node with output `y` and output gradient `g`
/// (owned, so ops that pass it on unchanged need not copy it).
fn dispatch(op: &Op, g: Buf, y: &[f32], shape: Shape, v: &Vals, s: &mut Slots) {
    let g = match op {
        Op::Add { a, b } => return elementwise::add_backward(g, *a, *b, s),
        Op::Reshape { x } => return s.pass(*x, g),
        _ => g,
    };
    let g = &g[..];
    match op {
        Op::Leaf | Op::Add { .. } | Op::Reshape { .. } => {}
        Op::Linear { x, w, b, act } => linear::linear_backward(g, y, *x, *w, *b, *act, v, s),
        Op::Bmm { a, b, ta, tb } => linear::bmm_backward(g, shape, *a, *b, *ta, *tb, v, s),
        Op::Mul { a, b } => elementwise::mul_backward(g, *a, *b, v, s),
        Op::Affine { x, alpha } => elementwise::affine_backward(g, *x, *alpha, s),
        Op::Unary { x, f } => elementwise::unary_backward(g, y, *x, *f, v, s),
        Op::Concat { xs, axis } => layout::concat_backward(g, shape, xs, *axis, s),
        Op::Slice { x, axis, start } => layout::slice_backward(g, shape, *x, *axis, *start, s),
        Op::LayerNorm {
            x,
            g: gain,
            b,
            mean,
            rstd,
        } => norm::layer_norm_backward(g, *x, *gain, *b, mean, rstd, v, s),
        Op::Attention {
            qkv,
            heads,
            bias,
            probs,
        } => attention::attention_backward(g, *qkv, *heads, bias.as_ref(), probs, v, s),
        Op::Gru { x, h0, w, gates } => recurrent::gru_backward(g, y, *x, *h0, w, gates, v, s),
        Op::Scan { a, x, h0 } => recurrent::scan_backward(g, y, *a, *x, *h0, v, s),
        Op::CrossEntropy { logits, dlogits } => {
            loss::cross_entropy_backward(g, *logits, dlogits, s)
        }
        Op::GaussLogLik { x, mu, logvar } => loss::gauss_loglik_backward(g, *x, *mu, *logvar, v, s),
        Op::LogProb {
            logits,
            targets,
            probs,
        } => loss::log_prob_backward(g, *logits, targets, probs, s),
        Op::LogSoftmax { logits } => loss::log_softmax_backward(g, y, *logits, s),
        Op::KlStdNormal { mu, logvar } => loss::kl_backward(g, *mu, *logvar, v, s),
        Op::Sum { x } => loss::sum_backward(g[0], *x, s),
        Op::Mean { x } => loss::mean_backward(g[0], *x, s),
    }
}
