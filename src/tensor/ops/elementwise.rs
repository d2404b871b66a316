//! Elementwise ops: `a + b` and `a ⊙ b` (with `b` broadcast over the leading dimensions of `a`
//! when its shape is a suffix of `a`'s: biases, learned positions, per-feature gates), the affine
//! map `αx + β`, and the unary functions of [`Unary`].
//!
//! Backward: `d(a+b)`: `da = g`, `db = Σ_repeats g`; `d(a⊙b)`: `da = g⊙b`, `db = Σ_repeats g⊙a`;
//! `d(αx+β) = αg`; `d f(x) = g ⊙ f'(x)`, with `f'` written from `x` and/or `y = f(x)`.

use crate::tensor::gemm::{add_col_sums, par_chunks};
use crate::tensor::pool::Buf;
use crate::tensor::tape::{GradOut, Op, Slots, Tape, Unary, Vals, Var};
use crate::tensor::vecmath::{broadcast_runs, sigmoid, tanh};

const GELU_C: f32 = 0.797_884_6; // √(2/π)
const GELU_K: f32 = 0.044_715;

/// Expands `$body` once per [`Unary`] variant with `$f` bound to a constant, so each elementwise
/// loop compiles without a per-element `match`, which would keep it from vectorising.
macro_rules! per_unary {
    ($u:expr, $f:ident => $body:expr) => {
        match $u {
            Unary::Relu => {
                const $f: Unary = Unary::Relu;
                $body
            }
            Unary::Gelu => {
                const $f: Unary = Unary::Gelu;
                $body
            }
            Unary::Sigmoid => {
                const $f: Unary = Unary::Sigmoid;
                $body
            }
            Unary::Tanh => {
                const $f: Unary = Unary::Tanh;
                $body
            }
            Unary::Softplus => {
                const $f: Unary = Unary::Softplus;
                $body
            }
            Unary::Exp => {
                const $f: Unary = Unary::Exp;
                $body
            }
            Unary::Sqrt => {
                const $f: Unary = Unary::Sqrt;
                $body
            }
        }
    };
}
pub(crate) use per_unary;

/// `f(&mut out[i], a[i], b[i mod |b|])` for every i, in parallel chunks; `b` is broadcast over
/// the leading dimensions, walked in contiguous runs so the loop is a plain slice zip.
fn zip_broadcast(out: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(&mut f32, f32, f32) + Sync) {
    par_chunks(out, |o, c| {
        broadcast_runs(o, c.len(), b.len(), |i, k, n| {
            let (y, a, b) = (&mut c[i..i + n], &a[o + i..o + i + n], &b[k..k + n]);
            for j in 0..n {
                f(&mut y[j], a[j], b[j]);
            }
        });
    });
}

/// `out = f(out)` elementwise.
pub fn unary_inplace(x: &mut [f32], f: Unary) {
    per_unary!(f, F => par_chunks(x, |_, c| c.iter_mut().for_each(|v| *v = F.apply(*v))))
}

impl Unary {
    /// f(x).
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Unary::Relu => x.max(0.0),
            Unary::Gelu => 0.5 * x * (1.0 + tanh(GELU_C * (x + GELU_K * x * x * x))),
            Unary::Sigmoid => sigmoid(x),
            Unary::Tanh => tanh(x),
            Unary::Softplus => x.max(0.0) + (-x.abs()).exp().ln_1p(),
            Unary::Exp => x.exp(),
            Unary::Sqrt => x.sqrt(),
        }
    }

    /// Whether f'(x) is a function of y = f(x) alone, so [`derivative`](Self::derivative) may be
    /// given y for x (ReLU: y > 0 exactly when x > 0); a fused op then need not keep x.
    pub fn derivative_from_output(self) -> bool {
        !matches!(self, Unary::Gelu | Unary::Softplus)
    }

    /// f'(x), given x and y = f(x).
    #[inline(always)]
    pub(crate) fn derivative(self, x: f32, y: f32) -> f32 {
        match self {
            Unary::Relu => {
                if x > 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
            Unary::Gelu => {
                let t = tanh(GELU_C * (x + GELU_K * x * x * x));
                0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * GELU_C * (1.0 + 3.0 * GELU_K * x * x)
            }
            Unary::Sigmoid => y * (1.0 - y),
            Unary::Tanh => 1.0 - y * y,
            Unary::Softplus => sigmoid(x),
            Unary::Exp => y,
            Unary::Sqrt => 0.5 / y,
        }
    }
}

impl Tape<'_> {
    fn broadcast_check(&self, a: Var, b: Var, what: &str) {
        let (sa, sb) = (self.shape(a), self.shape(b));
        assert!(
            sa.ends_with(&sb),
            "{what}: shape {sb:?} does not broadcast to {sa:?}"
        );
    }

    /// `a + b`, `b` broadcast over the leading dimensions of `a`.
    pub fn add(&mut self, a: Var, b: Var) -> Var {
        self.broadcast_check(a, b, "add");
        let vals = self.vals();
        let (av, bv) = (vals.get(a), vals.get(b));
        let mut y = Buf::scratch(av.len());
        zip_broadcast(&mut y, av, bv, |y, a, b| *y = a + b);
        self.push(y, self.shape(a), &[a, b], Op::Add { a, b })
    }

    /// `a ⊙ b`, `b` broadcast over the leading dimensions of `a`.
    pub fn mul(&mut self, a: Var, b: Var) -> Var {
        self.broadcast_check(a, b, "mul");
        let vals = self.vals();
        let (av, bv) = (vals.get(a), vals.get(b));
        let mut y = Buf::scratch(av.len());
        zip_broadcast(&mut y, av, bv, |y, a, b| *y = a * b);
        self.push(y, self.shape(a), &[a, b], Op::Mul { a, b })
    }

    /// `αx + β`.
    pub fn affine(&mut self, x: Var, alpha: f32, beta: f32) -> Var {
        let xv = self.value(x);
        let mut y = Buf::scratch(xv.len());
        par_chunks(&mut y, |o, c| {
            for (y, x) in c.iter_mut().zip(&xv[o..]) {
                *y = alpha * x + beta;
            }
        });
        self.push(y, self.shape(x), &[x], Op::Affine { x, alpha })
    }

    /// `sx`.
    pub fn scale(&mut self, x: Var, s: f32) -> Var {
        self.affine(x, s, 0.0)
    }

    /// `a − b` (same broadcasting as [`Tape::add`]).
    pub fn sub(&mut self, a: Var, b: Var) -> Var {
        let nb = self.scale(b, -1.0);
        self.add(a, nb)
    }

    /// `f(x)` elementwise.
    pub fn unary(&mut self, x: Var, f: Unary) -> Var {
        let xv = self.value(x);
        let mut y = Buf::scratch(xv.len());
        per_unary!(f, F => par_chunks(&mut y, |o, c| {
            for (y, &x) in c.iter_mut().zip(&xv[o..]) {
                *y = F.apply(x);
            }
        }));
        self.push(y, self.shape(x), &[x], Op::Unary { x, f })
    }

    /// ReLU.
    pub fn relu(&mut self, x: Var) -> Var {
        self.unary(x, Unary::Relu)
    }

    /// GELU (tanh approximation).
    pub fn gelu(&mut self, x: Var) -> Var {
        self.unary(x, Unary::Gelu)
    }

    /// Logistic sigmoid.
    pub fn sigmoid(&mut self, x: Var) -> Var {
        self.unary(x, Unary::Sigmoid)
    }

    /// tanh.
    pub fn tanh(&mut self, x: Var) -> Var {
        self.unary(x, Unary::Tanh)
    }

    /// Softplus ln(1 + eˣ).
    pub fn softplus(&mut self, x: Var) -> Var {
        self.unary(x, Unary::Softplus)
    }

    /// eˣ.
    pub fn exp(&mut self, x: Var) -> Var {
        self.unary(x, Unary::Exp)
    }
}

pub(crate) fn add_backward(g: Buf, a: Var, b: Var, s: &mut Slots) {
    let mut db = s.take_out(b);
    if let Some(db) = db.as_mut() {
        if db.buf.len() == g.len() {
            let acc = db.acc;
            par_chunks(&mut db.buf, |o, c| {
                for (d, &g) in c.iter_mut().zip(&g[o..]) {
                    GradOut::store(acc, d, g);
                }
            });
        } else {
            if !db.acc {
                db.buf.fill(0.0);
            }
            let n = db.buf.len();
            add_col_sums(&mut db.buf, &g, n);
        }
    }
    s.put_out(b, db);
    s.pass(a, g);
}

pub(crate) fn mul_backward(g: &[f32], a: Var, b: Var, v: &Vals, s: &mut Slots) {
    let (av, bv) = (v.get(a), v.get(b));
    let mut da = s.take_out(a);
    if let Some(da) = da.as_mut() {
        let acc = da.acc;
        zip_broadcast(&mut da.buf, g, bv, |d, g, b| GradOut::store(acc, d, g * b));
    }
    s.put_out(a, da);
    let mut db = s.take(b);
    if let Some(db) = db.as_deref_mut() {
        let mut ga = Buf::scratch(g.len());
        par_chunks(&mut ga, |o, c| {
            for (j, d) in c.iter_mut().enumerate() {
                *d = g[o + j] * av[o + j];
            }
        });
        let n = db.len();
        add_col_sums(db, &ga, n);
    }
    s.put(b, db);
}

pub(crate) fn affine_backward(g: &[f32], x: Var, alpha: f32, s: &mut Slots) {
    let mut dx = s.take_out(x);
    if let Some(dx) = dx.as_mut() {
        let acc = dx.acc;
        par_chunks(&mut dx.buf, |o, c| {
            for (d, g) in c.iter_mut().zip(&g[o..]) {
                GradOut::store(acc, d, alpha * g);
            }
        });
    }
    s.put_out(x, dx);
}

pub(crate) fn unary_backward(g: &[f32], y: &[f32], x: Var, f: Unary, v: &Vals, s: &mut Slots) {
    let xv = v.get(x);
    let mut dx = s.take_out(x);
    if let Some(dx) = dx.as_mut() {
        let acc = dx.acc;
        per_unary!(f, F => par_chunks(&mut dx.buf, |o, c| {
            let n = c.len();
            for ((d, g), (&x, &y)) in c.iter_mut().zip(&g[o..o + n]).zip(xv[o..o + n].iter().zip(&y[o..o + n])) {
                GradOut::store(acc, d, g * F.derivative(x, y));
            }
        }));
    }
    s.put_out(x, dx);
}
