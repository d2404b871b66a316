//! What CompILE found, on held-out D* trajectories, in the metacontroller's terms
//! ([`crate::stages::meta::metrics`]) so that both join the same tables: the evaluation pass
//! (arg-max boundaries, z = μ) gives each step the segment it most likely lies in; a switch
//! (β = 1) is the first step of a segment (t = 0 counts, as the metacontroller's initial switch
//! does), and the code at each step is that segment's μ. Distortion is the reconstruction NLL per
//! step, rate (KL_z + KL_b) per step. Besides: each KL alone, the reconstruction accuracy (the
//! arg-max action under the step's code is the expert's), and the causal switch internal RL runs
//! (β_t > 0.5 on the evaluation segmentation's z_{t−1}): its boundary F1 against the ground truth
//! and against CompILE's own boundaries.

use super::train::CompileModel;
use crate::data::Dataset;
use crate::data::batch::SeqBatch;
use crate::eval::boundaries::BoundaryCounts;
use crate::stages::base::model::argmax;
use crate::stages::meta::metrics::{MetaMetrics, switching};
use crate::stages::meta::traces::Trace;
use crate::tensor::Tape;
use serde::Serialize;

/// CompILE's measurements.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CompileMetrics {
    /// The metacontroller's metrics, computed the same way.
    #[serde(flatten)]
    pub common: MetaMetrics,
    /// KL_z and KL_b per step (their sum is `rate`).
    pub rate_z: f64,
    pub rate_b: f64,
    /// Fraction of real steps whose arg-max action under the step's code is the expert's
    /// (discrete actions).
    pub reconstruction_accuracy: f64,
    /// The causal switch against the true subgoal changes.
    pub causal_f1: f64,
    pub causal_precision: f64,
    pub causal_recall: f64,
    /// The causal switch's boundaries against CompILE's own (t ≥ 1).
    pub causal_agreement_f1: f64,
}

/// Measures `model` on the trajectories `indices` of D*.
pub fn evaluate(
    model: &CompileModel,
    data: &Dataset,
    indices: &[usize],
    tolerance: usize,
) -> (CompileMetrics, Vec<Trace>) {
    let classes = model.base.input.rules.subgoals();
    let n_z = model.seg.spec.n_z;
    let mut m = CompileMetrics::default();
    let (mut nll, mut kl_z, mut kl_b, mut steps, mut correct) = (0.0, 0.0, 0.0, 0usize, 0usize);
    let (mut causal, mut agreement) = (BoundaryCounts::default(), BoundaryCounts::default());
    let mut traces = Vec::new();
    for chunk in indices.chunks(64) {
        let batch = SeqBatch::new(data, chunk, &model.base.input);
        let mut t = Tape::new(&model.base.store);
        t.set_grad_enabled(false);
        let (_, parts, out) = model.loss(&mut t, &batch, None, 1.0);
        let n = batch.real_steps();
        nll += parts.nll as f64 * n as f64;
        kl_z += parts.kl_z as f64 * n as f64;
        kl_b += parts.kl_b as f64 * n as f64;
        steps += n;
        let (b, len_max) = (batch.batch, batch.steps);
        let probs: Vec<&[f32]> = out.seg.probs.iter().map(|&p| t.value(p)).collect();
        let mus: Vec<&[f32]> = out.seg.mu.iter().map(|&v| t.value(v)).collect();
        let logits = t.value(out.logits);
        let classes_out = t.shape(out.logits).last();
        let head = model.base.action_space().head_dim();
        let switch = t.value(out.switch_logit);
        for (row, (&index, &len)) in chunk.iter().zip(&batch.lengths()).enumerate() {
            let at = |s: usize| row * len_max + s;
            let segment: Vec<usize> = (0..len)
                .map(|s| {
                    (0..probs.len())
                        .max_by(|&i, &j| probs[i][at(s)].total_cmp(&probs[j][at(s)]))
                        .unwrap_or(0)
                })
                .collect();
            let beta: Vec<f32> = (0..len)
                .map(|s| (s == 0 || segment[s] != segment[s - 1]) as u8 as f32)
                .collect();
            for (s, &i) in segment.iter().enumerate() {
                let k = (i * b + row) * len_max + s;
                let action = argmax(&logits[k * classes_out..k * classes_out + head]);
                correct += (action == batch.actions.class(at(s))) as usize;
            }
            let own: Vec<usize> = (1..len).filter(|&s| beta[s] > 0.5).collect();
            let caused: Vec<usize> = (1..len).filter(|&s| switch[at(s)] > 0.0).collect();
            let truth: Vec<usize> = (1..len).filter(|&s| batch.switches[at(s)]).collect();
            causal.add(&caused, &truth, tolerance);
            agreement.add(&caused, &own, tolerance);
            traces.push(Trace {
                index,
                z: segment
                    .iter()
                    .map(|&i| mus[i][row * n_z..(row + 1) * n_z].to_vec())
                    .collect(),
                beta,
                actions: (0..len).map(|s| batch.actions.class(at(s))).collect(),
                subgoals: (0..len).map(|s| batch.subgoals[at(s)]).collect(),
                switches: (0..len).map(|s| batch.switches[at(s)]).collect(),
            });
        }
    }
    let (steps_f, n) = (steps.max(1) as f64, traces.len().max(1) as f64);
    let c = &mut m.common;
    c.distortion = nll / steps_f;
    c.rate = (kl_z + kl_b) / steps_f;
    c.rate_per_trajectory = (kl_z + kl_b) / n;
    switching(c, &traces, classes, tolerance);
    m.rate_z = kl_z / steps_f;
    m.rate_b = kl_b / steps_f;
    m.reconstruction_accuracy = correct as f64 / steps_f;
    m.causal_f1 = causal.f1();
    m.causal_precision = causal.precision();
    m.causal_recall = causal.recall();
    m.causal_agreement_f1 = agreement.f1();
    (m, traces)
}
