//! AdamW (decoupled weight decay, bias-corrected moments; exactly PyTorch's `torch.optim.AdamW`)
//! and gradient clipping by global norm.
//!
//! One step at count t: `p ← p·(1 − lr·wd)`, `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
//! `p ← p − (lr / (1−β₁ᵗ)) · m / (√v / √(1−β₂ᵗ) + ε)`. Frozen parameters and parameters without a
//! gradient are skipped entirely (no decay, no moment update).

use rayon::prelude::*;

use super::gemm::{CHUNK, PAR_MIN_ELEMS};
use super::params::{Grads, ParamStore};

/// The AdamW optimiser with its moment estimates.
#[derive(Clone, Debug)]
pub struct AdamW {
    /// Learning rate.
    pub lr: f32,
    /// First-moment decay β₁.
    pub beta1: f32,
    /// Second-moment decay β₂.
    pub beta2: f32,
    /// Denominator offset ε.
    pub eps: f32,
    /// Decoupled weight decay.
    pub weight_decay: f32,
    t: u64,
    moments: Vec<Option<(Vec<f32>, Vec<f32>)>>,
}

impl AdamW {
    /// AdamW with PyTorch's defaults for β (0.9, 0.999) and ε (1e-8).
    pub fn new(lr: f32, weight_decay: f32) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            t: 0,
            moments: Vec::new(),
        }
    }

    /// Number of steps taken.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// Applies one update to every unfrozen parameter that has a gradient in `grads`.
    pub fn step(&mut self, store: &mut ParamStore, grads: &Grads) {
        self.t += 1;
        if self.moments.len() < store.len() {
            self.moments.resize(store.len(), None);
        }
        let t = self.t as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = self.lr / bc1;
        let decay = 1.0 - self.lr * self.weight_decay;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        for (id, g) in grads.iter() {
            if store.is_frozen(id) {
                continue;
            }
            let p = store.value_mut(id);
            let (m, v) = self.moments[id.index()]
                .get_or_insert_with(|| (vec![0.0; p.len()], vec![0.0; p.len()]));
            // Elementwise, so chunks may run on any thread without changing a bit.
            let update = |p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]| {
                for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
                    *m = b1 * *m + (1.0 - b1) * g;
                    *v = b2 * *v + (1.0 - b2) * g * g;
                    *p *= decay;
                    *p -= step_size * *m / (v.sqrt() / bc2_sqrt + eps);
                }
            };
            if p.len() >= PAR_MIN_ELEMS && rayon::current_num_threads() > 1 {
                p.par_chunks_mut(CHUNK)
                    .zip(m.par_chunks_mut(CHUNK))
                    .zip(v.par_chunks_mut(CHUNK))
                    .zip(g.par_chunks(CHUNK))
                    .for_each(|(((p, m), v), g)| update(p, m, v, g));
            } else {
                update(p, m, v, g);
            }
        }
    }
}

/// Scales all gradients so their global L2 norm is at most `max_norm` (as
/// `torch.nn.utils.clip_grad_norm_`); returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut Grads, max_norm: f32) -> f32 {
    let total = grads
        .iter()
        .map(|(_, g)| g.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>())
        .sum::<f64>()
        .sqrt() as f32;
    if total > max_norm {
        let s = max_norm / (total + 1e-6);
        for (_, g) in grads.iter_mut() {
            g.iter_mut().for_each(|x| *x *= s);
        }
    }
    total
}

impl AdamW {
    /// The optimiser state as safetensors bytes: `NAME.exp_avg` and `NAME.exp_avg_sq` per
    /// parameter that has moments (PyTorch's state names), the step count in the metadata.
    pub fn state_to_bytes(&self, store: &ParamStore) -> anyhow::Result<Vec<u8>> {
        let mut moments = ParamStore::new();
        for (id, p) in store.iter() {
            if let Some(Some((m, v))) = self.moments.get(id.index()) {
                moments.insert(&format!("{}.exp_avg", p.name), p.shape, m.clone())?;
                moments.insert(&format!("{}.exp_avg_sq", p.name), p.shape, v.clone())?;
            }
        }
        super::io::to_bytes_with_metadata(&moments, [("step".to_string(), self.t.to_string())])
    }

    /// Restores a state written by [`AdamW::state_to_bytes`] for the parameters of `store`.
    pub fn load_state(&mut self, store: &ParamStore, bytes: &[u8]) -> anyhow::Result<()> {
        let (tensors, meta) = super::io::read_all(bytes)?;
        let step = meta.get("step").and_then(|s| s.parse().ok());
        self.t = step.ok_or_else(|| anyhow::anyhow!("optimiser state without a step count"))?;
        self.moments = vec![None; store.len()];
        for (id, p) in store.iter() {
            let m = tensors.get(&format!("{}.exp_avg", p.name));
            let v = tensors.get(&format!("{}.exp_avg_sq", p.name));
            if let (Some(m), Some(v)) = (m, v) {
                anyhow::ensure!(
                    m.len() == p.value.len() && v.len() == p.value.len(),
                    "optimiser state of `{}` has the wrong size",
                    p.name
                );
                self.moments[id.index()] = Some((m.clone(), v.clone()));
            }
        }
        Ok(())
    }
}
