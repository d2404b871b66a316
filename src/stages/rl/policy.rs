//! The internal-RL policy π(z_t | e_{1:t}) (App. D.3): a causal recurrent network over the
//! residual stream at the controlled layer, read at the decision points, emitting a diagonal
//! Gaussian over the code z ∈ R^{n_z}.
//!
//! * h^π_k = GRU(e_{t_k,l}, h^π_{k−1}) over the k-th decision's residual (the paper's policy is a
//!   1-layer Hawk SSM of width 256; tempo uses a GRU of width `rl.policy_hidden`, docs/paper.md,
//!   "Internal RL"). It reads e only where a new code is chosen: between decisions the code is
//!   fixed, so nothing the policy could do depends on the steps in between except through e.
//! * μ_k = W h^π_k + b, with W and b initialised to **zero**;
//! * σ is state-independent, σ = exp(½ ℓ) for a learned log-variance ℓ ∈ R^{n_z} initialised to
//!   **zero**.
//!
//! So the first rollouts draw z ~ N(0, I), the metacontroller's prior: the codes the decoder saw
//! most of in training, and the metacontroller's own sampling without its encoder.

use crate::nn::{Gru, Linear};
use crate::tensor::{Init, ParamError, ParamId, ParamStore, Tape, Var};
use crate::train::Trainable;
use rand::Rng;

/// The policy's parameters (names under `policy.`, in a store of its own).
#[derive(Clone, Debug)]
pub struct GaussianPolicy {
    pub store: ParamStore,
    /// Input width (the base model's residual width n_e).
    pub width: usize,
    /// Code size n_z.
    pub n_z: usize,
    /// GRU state size.
    pub hidden: usize,
    gru: Gru,
    mean: Linear,
    logvar: ParamId,
}

impl GaussianPolicy {
    /// A fresh policy from residuals of width `width` to codes of size `n_z`.
    pub fn new(
        width: usize,
        n_z: usize,
        hidden: usize,
        rng: &mut impl Rng,
    ) -> Result<GaussianPolicy, ParamError> {
        let mut store = ParamStore::new();
        let gru = Gru::new(&mut store, "policy.gru", width, hidden, rng)?;
        let mean = Linear::new(
            &mut store,
            "policy.mean",
            [n_z, hidden],
            Init::Constant(0.0),
            rng,
        )?;
        let logvar = store.add("policy.logvar", [n_z], Init::Constant(0.0), rng)?;
        Ok(GaussianPolicy {
            store,
            width,
            n_z,
            hidden,
            gru,
            mean,
            logvar,
        })
    }

    /// One decision for `rows` episodes without a tape: `h ← GRU(e, h)` and the mean code
    /// `mean [rows, n_z]` (`e [rows, width]`, `h [rows, hidden]`).
    pub fn step(&self, h: &mut [f32], e: &[f32], mean: &mut [f32]) {
        crate::tensor::infer::gru_step(h, e, &self.gru.refs(&self.store));
        self.mean.rows(&self.store, h, mean);
    }

    /// σ per code dimension.
    pub fn std(&self) -> Vec<f32> {
        self.store
            .value(self.logvar)
            .iter()
            .map(|l| (0.5 * l).exp())
            .collect()
    }

    /// The Gaussian's differential entropy ½ Σ_j (ℓ_j + ln 2πe), in nats.
    pub fn entropy(&self) -> f32 {
        let ln_2pi_e = (2.0 * std::f32::consts::PI).ln() + 1.0;
        self.store
            .value(self.logvar)
            .iter()
            .map(|l| 0.5 * (l + ln_2pi_e))
            .sum()
    }

    /// ln π(z_k | e_{1..k}) on the tape for sequences of decisions: `e [M, K, width]` and codes
    /// `z [M, K, n_z]` → `[M, K]` (steps after a sequence's last decision are padding; the GRU is
    /// causal, so they do not change the real ones).
    pub fn log_prob(&self, t: &mut Tape, e: Var, z: Var) -> Var {
        let h = self.gru.forward(t, e, None);
        let mean = self.mean.forward(t, h);
        let logvar = t.param(self.logvar);
        t.gaussian_loglik(z, mean, logvar)
    }
}

impl Trainable for GaussianPolicy {
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }
}
