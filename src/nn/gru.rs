//! A GRU layer's parameters (PyTorch's names, gate layout and initialisation) and its forward on
//! the tape and on plain buffers.

use crate::tensor::{GruRefs, GruWeights, Init, ParamError, ParamId, ParamStore, Tape, Var};
use rand::Rng;

/// `NAME.weight_ih [3H, I]`, `NAME.weight_hh [3H, H]`, `NAME.bias_ih [3H]`, `NAME.bias_hh [3H]`.
#[derive(Clone, Copy, Debug)]
pub struct Gru {
    wih: ParamId,
    whh: ParamId,
    bih: ParamId,
    bhh: ParamId,
}

impl Gru {
    /// Registers a layer from `inp` inputs to `hidden` states, every tensor uniform on ±1/√H as
    /// PyTorch initialises a GRU.
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        inp: usize,
        hidden: usize,
        rng: &mut impl Rng,
    ) -> Result<Gru, ParamError> {
        let k = 1.0 / (hidden as f32).sqrt();
        let init = Init::Uniform(-k, k);
        Ok(Gru {
            wih: store.add(&format!("{name}.weight_ih"), [3 * hidden, inp], init, rng)?,
            whh: store.add(
                &format!("{name}.weight_hh"),
                [3 * hidden, hidden],
                init,
                rng,
            )?,
            bih: store.add(&format!("{name}.bias_ih"), [3 * hidden], init, rng)?,
            bhh: store.add(&format!("{name}.bias_hh"), [3 * hidden], init, rng)?,
        })
    }

    /// Every state `[B, T, H]` of the layer over `x [B, T, I]` from `h0 [B, H]` (zeros if `None`).
    pub fn forward(&self, t: &mut Tape, x: Var, h0: Option<Var>) -> Var {
        let w = GruWeights {
            wih: t.param(self.wih),
            whh: t.param(self.whh),
            bih: t.param(self.bih),
            bhh: t.param(self.bhh),
        };
        t.gru(x, h0, w)
    }

    /// The parameter values, for [`crate::tensor::infer::gru_step`].
    pub fn refs<'a>(&self, store: &'a ParamStore) -> GruRefs<'a> {
        GruRefs {
            wih: store.value(self.wih),
            whh: store.value(self.whh),
            bih: store.value(self.bih),
            bhh: store.value(self.bhh),
        }
    }
}
