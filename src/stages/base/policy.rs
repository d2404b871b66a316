//! The base model as a policy in the environment: tape-free incremental stepping for a batch of
//! episodes, with an optional intervention on the residual stream at one layer (a supervised
//! controller, later a metacontroller).

use super::BaseModel;
use super::model::argmax;
use crate::env::{Actions, Environment, Policy};
use crate::nn::StepState;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Something that rewrites e_l, the residual stream after block `layer`, at every rollout step.
pub trait Intervention {
    /// The layer it reads and writes.
    fn layer(&self) -> usize;
    /// Called before a batch of fresh episodes.
    fn reset(&mut self, batch: usize);
    /// Rewrites `e [batch, width]` in place; `env` gives the true state (for privileged
    /// interventions such as ground-truth-switched controllers).
    fn apply(&mut self, env: &dyn Environment, e: &mut [f32], width: usize);
}

/// Actions sampled from the base model (or its arg max), step by step.
pub struct ModelPolicy<'a> {
    model: &'a BaseModel,
    intervention: Option<&'a mut dyn Intervention>,
    state: Option<StepState>,
    e: Vec<f32>,
    logits: Vec<f32>,
    rng: ChaCha8Rng,
    greedy: bool,
}

impl<'a> ModelPolicy<'a> {
    /// The model as a policy; `greedy` takes the arg max instead of sampling.
    pub fn new(model: &'a BaseModel, greedy: bool, seed: u64) -> Self {
        ModelPolicy {
            model,
            intervention: None,
            state: None,
            e: Vec::new(),
            logits: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            greedy,
        }
    }

    /// The same policy with `intervention` applied at its layer.
    pub fn with_intervention(mut self, intervention: &'a mut dyn Intervention) -> Self {
        self.intervention = Some(intervention);
        self
    }
}

impl Policy for ModelPolicy<'_> {
    fn reset(&mut self, batch: usize) {
        self.state = Some(self.model.net.begin(batch));
        self.e = vec![0.0; batch * self.model.width()];
        self.logits = vec![0.0; batch * self.model.net.cfg.classes];
        if let Some(i) = self.intervention.as_deref_mut() {
            i.reset(batch);
        }
    }

    fn act(&mut self, env: &dyn Environment, inputs: &[f32], active: &[bool], out: &mut Actions) {
        let (m, store) = (self.model, &self.model.store);
        let st = self.state.as_mut().expect("reset before act");
        let layers = m.layers();
        let split = self.intervention.as_ref().map_or(layers, |i| i.layer());
        m.net.step_embed(store, st, inputs, &mut self.e);
        m.net.step_blocks(store, st, &mut self.e, 0, split);
        if let Some(i) = self.intervention.as_deref_mut() {
            i.apply(env, &mut self.e, m.width());
        }
        m.net.step_blocks(store, st, &mut self.e, split, layers);
        m.net.step_head(store, st, &self.e, &mut self.logits);
        choose_actions(m, &self.logits, active, self.greedy, &mut self.rng, out);
    }
}

/// The actions of the active rows of `logits [B, classes]` (the model's head): sampled, or the
/// arg max (discrete) / the mean (continuous) when `greedy`.
pub fn choose_actions(
    model: &BaseModel,
    logits: &[f32],
    active: &[bool],
    greedy: bool,
    rng: &mut impl Rng,
    out: &mut Actions,
) {
    let rows = logits.chunks(model.net.cfg.classes);
    match out {
        Actions::Discrete(out) => {
            let n = model.action_space().head_dim();
            for ((a, row), &on) in out.iter_mut().zip(rows).zip(active) {
                if on {
                    *a = if greedy {
                        argmax(&row[..n])
                    } else {
                        sample(&row[..n], rng)
                    };
                }
            }
        }
        Actions::Continuous { dim, values } => {
            let n = *dim;
            for ((a, row), &on) in values.chunks_mut(n).zip(rows).zip(active) {
                if on {
                    // The head's mean and log-variance; greedy takes the mean.
                    for (j, x) in a.iter_mut().enumerate() {
                        let noise = if greedy {
                            0.0
                        } else {
                            crate::tensor::params::normal(rng)
                        };
                        *x = row[j] + (0.5 * row[n + j]).exp() * noise;
                    }
                }
            }
        }
    }
}

/// Samples an index from softmax(`logits`).
pub fn sample(logits: &[f32], rng: &mut impl Rng) -> usize {
    let max = logits.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let w: Vec<f32> = logits.iter().map(|&v| (v - max).exp()).collect();
    let mut u = rng.random::<f32>() * w.iter().sum::<f32>();
    for (i, &wi) in w.iter().enumerate() {
        u -= wi;
        if u <= 0.0 {
            return i;
        }
    }
    w.len() - 1
}
