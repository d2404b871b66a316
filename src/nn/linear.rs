//! Affine maps: [`Linear`] (`y = x Wᵀ + b`, weights `[out, in]` as `torch.nn.Linear`),
//! [`LayerNorm`] and the one-hidden-layer [`Mlp`].

use crate::tensor::infer::{linear_forward, unary_inplace};
use crate::tensor::{Init, ParamError, ParamId, ParamStore, Tape, Unary, Var};
use rand::Rng;

/// `y = x Wᵀ + b`: `NAME.weight [out, in]` drawn from an initialiser, `NAME.bias [out]` zero.
#[derive(Clone, Copy, Debug)]
pub struct Linear {
    /// `[out, in]`.
    pub w: ParamId,
    /// `[out]`.
    pub b: ParamId,
}

impl Linear {
    /// Registers `NAME.weight` (from `init`) and `NAME.bias` (zeros), in that order.
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        [out, inp]: [usize; 2],
        init: Init,
        rng: &mut impl Rng,
    ) -> Result<Linear, ParamError> {
        Ok(Linear {
            w: store.add(&format!("{name}.weight"), [out, inp], init, rng)?,
            b: store.add(&format!("{name}.bias"), [out], Init::Constant(0.0), rng)?,
        })
    }

    /// `x Wᵀ + b` over the last dimension of `x`.
    pub fn forward(&self, t: &mut Tape, x: Var) -> Var {
        let (w, b) = (t.param(self.w), t.param(self.b));
        t.linear(x, w, Some(b))
    }

    /// `out = x Wᵀ + b` for the rows of `x` without a tape (`x [rows, in]`, `out [rows, out]`).
    pub fn rows(&self, store: &ParamStore, x: &[f32], out: &mut [f32]) {
        let shape = store.get(self.w).shape;
        let (o, i) = (shape.dim(0), shape.dim(1));
        let rows = x.len() / i;
        linear_forward(
            out,
            x,
            store.value(self.w),
            Some(store.value(self.b)),
            rows,
            i,
            o,
        );
    }
}

/// Layer normalisation over the last dimension: `NAME.weight` (gain, ones), `NAME.bias` (zeros).
#[derive(Clone, Copy, Debug)]
pub struct LayerNorm {
    /// Gain `[d]`.
    pub g: ParamId,
    /// Shift `[d]`.
    pub b: ParamId,
}

impl LayerNorm {
    /// Registers the gain (ones) and shift (zeros) of width `d`.
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        d: usize,
        rng: &mut impl Rng,
    ) -> Result<LayerNorm, ParamError> {
        Ok(LayerNorm {
            g: store.add(&format!("{name}.weight"), [d], Init::Constant(1.0), rng)?,
            b: store.add(&format!("{name}.bias"), [d], Init::Constant(0.0), rng)?,
        })
    }

    /// The normalised `x` with ε = [`super::LN_EPS`].
    pub fn forward(&self, t: &mut Tape, x: Var) -> Var {
        let (g, b) = (t.param(self.g), t.param(self.b));
        t.layer_norm(x, g, b, super::LN_EPS)
    }
}

/// `out(act(hidden(x)))`: two [`Linear`] layers with an activation between them.
#[derive(Clone, Copy, Debug)]
pub struct Mlp {
    /// The first layer.
    pub hidden: Linear,
    /// The second layer.
    pub out: Linear,
    /// The activation between them.
    pub act: Unary,
}

impl Mlp {
    /// Registers `NAME.hidden` `[hidden, inp]` (from `init_hidden`) then `NAME.out` `[out, hidden]`
    /// (from `init_out`), with a ReLU between them.
    pub fn relu(
        store: &mut ParamStore,
        name: &str,
        [inp, hidden, out]: [usize; 3],
        [init_hidden, init_out]: [Init; 2],
        rng: &mut impl Rng,
    ) -> Result<Mlp, ParamError> {
        Ok(Mlp {
            hidden: Linear::new(
                store,
                &format!("{name}.hidden"),
                [hidden, inp],
                init_hidden,
                rng,
            )?,
            out: Linear::new(store, &format!("{name}.out"), [out, hidden], init_out, rng)?,
            act: Unary::Relu,
        })
    }

    /// The MLP over the last dimension of `x`.
    pub fn forward(&self, t: &mut Tape, x: Var) -> Var {
        let (w, b) = (t.param(self.hidden.w), t.param(self.hidden.b));
        let h = t.linear_act(x, w, Some(b), self.act);
        self.out.forward(t, h)
    }

    /// The MLP over the rows of `x` without a tape; `hidden` is scratch of `rows × hidden` numbers.
    pub fn rows(&self, store: &ParamStore, x: &[f32], hidden: &mut [f32], out: &mut [f32]) {
        self.hidden.rows(store, x, hidden);
        unary_inplace(hidden, self.act);
        self.out.rows(store, hidden, out);
    }
}
