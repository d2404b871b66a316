//! Measuring what a metacontroller discovered, on held-out D* trajectories, with the switch
//! thresholded at 0.5 and without sampling noise (z̃ = μ): distortion (action NLL per step), rate
//! (KL per step and per trajectory), switches per trajectory (β_t > 0.5 at any t, so a single
//! initial switch counts one), the fraction of β in [0.1, 0.9], boundary precision/recall/F1
//! against ground-truth subgoal changes (t ≥ 1, ± `meta.tolerance` steps), the mean code per
//! subgoal, and the accuracy of a nearest-centroid classifier of the subgoal from the code active
//! at the middle of each ground-truth segment (the middle, so that a switch a step early or late
//! does not hand the next segment's code to this one), fit on the first half of the held-out
//! trajectories and scored on the other half.

use super::model::Noise;
use super::traces::Trace;
use super::train::MetaModel;
use crate::data::Dataset;
use crate::data::batch::SeqBatch;
use crate::eval::boundaries::{BoundaryCounts, centroids, nearest_centroid_accuracy};
use crate::stages::Config;
use crate::tensor::Tape;
use serde::Serialize;

/// What the metacontroller discovered, measured on held-out trajectories.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MetaMetrics {
    pub trajectories: usize,
    /// Action NLL per step.
    pub distortion: f64,
    /// KL per step.
    pub rate: f64,
    /// KL per trajectory.
    pub rate_per_trajectory: f64,
    /// Steps with β > 0.5 per trajectory (an initial switch counts).
    pub switches_per_trajectory: f64,
    /// True subgoal changes per trajectory.
    pub true_switches_per_trajectory: f64,
    /// Fraction of β values in [0.1, 0.9] (quasi-binary when small).
    pub beta_ambiguous: f64,
    pub boundaries: BoundaryCounts,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// Nearest-centroid accuracy of the subgoal from the code at the middle of each true segment
    /// (fit on the first half of the trajectories, scored on the second).
    pub code_accuracy: f64,
    /// The mean code at the middle of the true segments of each subgoal (empty where a subgoal
    /// never occurs): the z active at each ground-truth subgoal.
    pub code_centroids: Vec<Vec<f64>>,
}

/// Measures `model` on the trajectories `indices` of D*, returning the metrics and per-trajectory
/// traces.
pub fn evaluate(
    config: &Config,
    model: &MetaModel,
    data: &Dataset,
    indices: &[usize],
) -> (MetaMetrics, Vec<Trace>) {
    let c = &config.meta;
    let classes = model.base.input.rules.subgoals();
    let mut m = MetaMetrics::default();
    let (mut nll_sum, mut kl_sum, mut steps, mut ambiguous) = (0.0, 0.0, 0usize, 0usize);
    let mut traces = Vec::new();
    for chunk in indices.chunks(64) {
        let batch = SeqBatch::new(data, chunk, &model.base.input);
        let mut t = Tape::new(&model.base.store);
        t.set_grad_enabled(false);
        let noise = Noise::none(batch.batch, batch.steps, c.n_z);
        let (_, parts, out) = model.loss(&mut t, &batch, &noise, c.kl_weight as f32);
        let n = batch.real_steps();
        nll_sum += parts.nll as f64 * n as f64;
        kl_sum += parts.kl as f64 * n as f64;
        steps += n;
        let (beta, z) = (t.value(out.beta), t.value(out.z));
        for (row, &index) in chunk.iter().enumerate() {
            let len = data.trajectories[index].len();
            let at = |s: usize| row * batch.steps + s;
            let b: Vec<f32> = (0..len).map(|s| beta[at(s)]).collect();
            ambiguous += b.iter().filter(|&&v| (0.1..=0.9).contains(&v)).count();
            traces.push(Trace {
                index,
                z: (0..len)
                    .map(|s| z[at(s) * c.n_z..(at(s) + 1) * c.n_z].to_vec())
                    .collect(),
                beta: b,
                actions: (0..len).map(|s| batch.actions.class(at(s))).collect(),
                subgoals: (0..len).map(|s| batch.subgoals[at(s)]).collect(),
                switches: (0..len).map(|s| batch.switches[at(s)]).collect(),
            });
        }
    }
    let n = traces.len().max(1) as f64;
    m.distortion = nll_sum / steps.max(1) as f64;
    m.rate = kl_sum / steps.max(1) as f64;
    m.rate_per_trajectory = kl_sum / n;
    m.beta_ambiguous = ambiguous as f64 / steps.max(1) as f64;
    switching(&mut m, &traces, classes, c.tolerance);
    (m, traces)
}

/// Fills the switching and code metrics of `m` from the traces (β > 0.5 is a switch): switches
/// and true switches per trajectory, boundary precision/recall/F1 within ±`tolerance`, and the
/// codes at the middle of each true segment (centroids per subgoal, nearest-centroid accuracy).
pub fn switching(m: &mut MetaMetrics, traces: &[Trace], classes: usize, tolerance: usize) {
    let mut codes = Vec::new();
    let mut fit_len = 0;
    let mut switches = 0;
    m.true_switches_per_trajectory = 0.0;
    m.boundaries = BoundaryCounts::default();
    for (i, tr) in traces.iter().enumerate() {
        if i == traces.len() / 2 {
            fit_len = codes.len();
        }
        let predicted: Vec<usize> = (1..tr.beta.len()).filter(|&s| tr.beta[s] > 0.5).collect();
        let truth: Vec<usize> = (1..tr.switches.len()).filter(|&s| tr.switches[s]).collect();
        switches += tr.beta.iter().filter(|&&b| b > 0.5).count();
        m.true_switches_per_trajectory += truth.len() as f64;
        m.boundaries.add(&predicted, &truth, tolerance);
        for (start, end) in tr.segments() {
            codes.push((tr.z[(start + end) / 2].clone(), tr.subgoals[end]));
        }
    }
    let n = traces.len().max(1) as f64;
    let (fit, score) = codes.split_at(fit_len);
    m.trajectories = traces.len();
    m.switches_per_trajectory = switches as f64 / n;
    m.true_switches_per_trajectory /= n;
    m.precision = m.boundaries.precision();
    m.recall = m.boundaries.recall();
    m.f1 = m.boundaries.f1();
    m.code_accuracy = nearest_centroid_accuracy(fit, score, classes);
    m.code_centroids = centroids(&codes, classes)
        .into_iter()
        .map(Option::unwrap_or_default)
        .collect();
}
