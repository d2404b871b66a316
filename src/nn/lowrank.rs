//! A low-rank linear controller on the residual stream (the paper's Eq. 1, "inspired by LoRA"):
//! `ê = e + U e` with `U = up · down` of rank r, `down [r, d]`, `up [d, r]`.

use crate::tensor::{Init, ParamError, ParamId, ParamStore, Tape, Var};
use rand::Rng;

/// `NAME.down.weight [r, d]` and `NAME.up.weight [d, r]`.
#[derive(Clone, Copy, Debug)]
pub struct LowRank {
    down: ParamId,
    up: ParamId,
    d: usize,
    r: usize,
}

impl LowRank {
    /// Registers `down` (from `init_down`) then `up` (from `init_up`; zero makes the controller
    /// start as the identity, so training starts at the unmodified model).
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        [d, r]: [usize; 2],
        [init_down, init_up]: [Init; 2],
        rng: &mut impl Rng,
    ) -> Result<LowRank, ParamError> {
        Ok(LowRank {
            down: store.add(&format!("{name}.down.weight"), [r, d], init_down, rng)?,
            up: store.add(&format!("{name}.up.weight"), [d, r], init_up, rng)?,
            d,
            r,
        })
    }

    /// `U e = up · (down · e)` over the last dimension of `e`, on the tape.
    pub fn delta(&self, t: &mut Tape, e: Var) -> Var {
        let (down, up) = (t.param(self.down), t.param(self.up));
        let z = t.linear(e, down, None);
        t.linear(z, up, None)
    }

    /// `e + U e` on the tape.
    pub fn apply(&self, t: &mut Tape, e: Var) -> Var {
        let u = self.delta(t, e);
        t.add(e, u)
    }

    /// `row ← row + U row` for one residual vector, without a tape (rollouts).
    pub fn apply_row(&self, store: &ParamStore, row: &mut [f32]) {
        let (d, r) = (self.d, self.r);
        let (down, up) = (store.value(self.down), store.value(self.up));
        let z: Vec<f32> = (0..r)
            .map(|k| (0..d).map(|j| down[k * d + j] * row[j]).sum())
            .collect();
        for (j, x) in row.iter_mut().enumerate() {
            *x += (0..r).map(|k| up[j * r + k] * z[k]).sum::<f32>();
        }
    }
}
