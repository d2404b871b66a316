//! CompILE on the grid (App. C.4.3): the [`Segmenter`] reads the raw observations and actions of
//! D*, and each segment's code steers the base model through the metacontroller's rank-r decoder
//! at layer l (ê = e + U(z_i) e), on the one training loop ([`crate::train`]).
//!
//! Loss per batch, every term divided by the real steps N:
//! * the reconstruction NLL −Σ_i Σ_t p_i(t) ln p(a_t | o_{≤t}, z_i): each step is explained by
//!   the code of the segment it lies in, in expectation over the relaxed boundaries;
//! * α_z KL_z + α_β KL_b ([`super::model`]), both scaled by the KL warm-up;
//! * the causal switch (what internal RL runs instead of CompILE's non-causal boundaries): the
//!   class-balanced binary cross-entropy ([`bce`]) of β_t = σ(f_switch(e_t, h_{t−1}, z̄_{t−1}))
//!   against the probability 1 − Σ_i p_i(t) p_i(t−1) that a new segment starts at t (t ≥ 1),
//!   where z̄ = Σ_i p_i z_i. Its inputs and target are detached, so it learns to imitate CompILE
//!   without changing it.

use super::CompileConfig;
use super::model::{SegNoise, Segmentation, Segmenter, SegmenterSpec};
use crate::data::Dataset;
use crate::data::batch::{ActionTargets, Minibatches, SeqBatch};
use crate::env::ActionSpace;
use crate::job::JobContext;
use crate::nn::TransformerConfig;
use crate::stages::base::BaseModel;
use crate::stages::meta::model::{Steering, SteeringSpec};
use crate::stages::meta::train::kl_ramp;
use crate::tensor::{ParamStore, Tape, Unary, Var};
use crate::train::{Objective, Scalars, Schedule, Trainable, fit};
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::Path;

/// The base model with CompILE's segmenter and steering in its store (names under `compile.`).
#[derive(Clone)]
pub struct CompileModel {
    pub base: BaseModel,
    pub seg: Segmenter,
    pub steer: Steering,
    pub cfg: CompileConfig,
}

/// The scalar parts of one batch's loss, per real step.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct CompileParts {
    pub nll: f32,
    pub kl_z: f32,
    pub kl_b: f32,
    /// The causal switch's cross-entropy per step t ≥ 1.
    pub switch: f32,
}

/// What a pass over a batch produces.
pub struct CompileOutput {
    pub seg: Segmentation,
    /// Action logits under each segment's code, `[M·B, T, classes]` (segment-major).
    pub logits: Var,
    /// The causal switch's logits `[B, T]`.
    pub switch_logit: Var,
}

impl CompileModel {
    /// A fresh segmenter and steering on `base`, whose parameters train only with
    /// `compile.train_base`.
    pub fn new(config: &crate::Config, mut base: BaseModel) -> Result<CompileModel> {
        let c = &config.compile;
        base.store.set_frozen_prefix("", !c.train_base);
        let mut rng = ChaCha8Rng::seed_from_u64(super::INIT.seed(c.seed, &[]));
        let net = base.net.cfg;
        // The lower half of the base model's architecture, with parameters of its own.
        let encoder = TransformerConfig {
            obs: segmenter_inputs(&base),
            layers: (net.layers / 2).max(1),
            ..net
        };
        let seg = Segmenter::new(&mut base.store, "compile", spec(c), encoder, &mut rng)?;
        let sspec = steering_spec(c, base.width());
        let history = Steering::history_unit(&mut base.store, "compile", &sspec, &mut rng)?;
        let switch = Steering::switch_unit(&mut base.store, "compile", &sspec, &mut rng)?;
        let steer = Steering::assemble(
            &mut base.store,
            "compile",
            sspec,
            (history, switch),
            &mut rng,
        )?;
        Ok(CompileModel {
            base,
            seg,
            steer,
            cfg: c.clone(),
        })
    }

    /// The segmenter's input `[B, T, in + actions]`: the base model's inputs and the action taken
    /// at each step (one-hot, or the action vector), as CompILE reads state–action pairs.
    pub fn segmenter_input(&self, t: &mut Tape, batch: &SeqBatch) -> Var {
        let (n, d) = (batch.batch * batch.steps, batch.input_dim);
        let a = segmenter_inputs(&self.base) - d;
        let mut x = Vec::with_capacity(n * (d + a));
        for k in 0..n {
            x.extend_from_slice(&batch.inputs[k * d..(k + 1) * d]);
            let real = batch.mask[k] > 0.0;
            match &batch.actions {
                ActionTargets::Classes(c) => {
                    x.extend((0..a).map(|j| (real && c[k] == j) as u8 as f32));
                }
                ActionTargets::Vectors { values, .. } => {
                    x.extend_from_slice(&values[k * a..(k + 1) * a]);
                }
            }
        }
        t.input(&x, [batch.batch, batch.steps, d + a])
    }

    /// The segmentation, the logits under each segment's code and the causal switch's logits.
    pub fn forward(
        &self,
        t: &mut Tape,
        batch: &SeqBatch,
        noise: Option<&SegNoise>,
    ) -> CompileOutput {
        let lens = batch.lengths();
        let xs = self.segmenter_input(t, batch);
        let seg = self.seg.forward(t, xs, &lens, noise);
        let m = self.seg.spec.segments;
        let x = self.base.inputs(t, batch);
        let mut at_layer = None;
        let logits = self.base.forward_with(t, x, self.steer.spec.layer, |t, e| {
            at_layer = Some(e);
            let copies = vec![e; m];
            let e_all = t.concat(&copies, 0);
            let z_all = t.concat(&seg.z, 0);
            self.steer.control_constant(t, e_all, z_all)
        });
        let e = at_layer.expect("the intervention ran");
        let switch_logit = self.switch_logits(t, e, &seg, batch);
        CompileOutput {
            seg,
            logits,
            switch_logit,
        }
    }

    /// β's logits `[B, T]` of the causal switch on the (detached) residual `e [B, T, d]`, with
    /// z̄_{t−1} from the segmentation.
    fn switch_logits(&self, t: &mut Tape, e: Var, seg: &Segmentation, batch: &SeqBatch) -> Var {
        let (b, steps, n_z) = (batch.batch, batch.steps, self.seg.spec.n_z);
        let m = seg.probs.len();
        let e = t.detach(e);
        let h_prev = self.steer.history_prev(t, e);
        // z̄ = P Z with P [B, T, M] the segment probabilities and Z [B, M, n_z] the codes.
        let cols: Vec<Var> = seg
            .probs
            .iter()
            .map(|&p| t.reshape(p, [b, steps, 1]))
            .collect();
        let p = t.concat(&cols, 2);
        let p = t.detach(p);
        let rows: Vec<Var> = seg.z.iter().map(|&z| t.reshape(z, [b, 1, n_z])).collect();
        let z = t.concat(&rows, 1);
        let z = t.detach(z);
        debug_assert_eq!(t.shape(z).dim(1), m);
        let zbar = t.bmm(p, z, false, false);
        let zero = t.input(&vec![0.0; b * n_z], [b, 1, n_z]);
        let z_prev = if steps > 1 {
            let head = t.slice(zbar, 1, 0, steps - 1);
            t.concat(&[zero, head], 1)
        } else {
            zero
        };
        let logit = self.steer.switch_logit(t, e, h_prev, z_prev);
        t.reshape(logit, [b, steps])
    }

    /// The loss of a batch with the KL weights scaled by `kl_scale` (the warm-up), its parts,
    /// and the pass itself.
    pub fn loss(
        &self,
        t: &mut Tape,
        batch: &SeqBatch,
        noise: Option<&SegNoise>,
        kl_scale: f32,
    ) -> (Var, CompileParts, CompileOutput) {
        let out = self.forward(t, batch, noise);
        let n = batch.real_steps().max(1) as f32;
        let (b, steps) = (batch.batch, batch.steps);
        let ll = self.base.step_loglik(t, out.logits, batch);
        let mut nll_terms = Vec::new();
        for (i, &p) in out.seg.probs.iter().enumerate() {
            let lli = t.slice(ll, 0, i * b, b);
            nll_terms.push(t.mul(lli, p));
        }
        let nll = t.concat(&nll_terms, 0);
        let nll = t.sum(nll);
        let nll = t.scale(nll, -1.0 / n);
        let kl_z = t.scale(out.seg.kl_z, 1.0 / n);
        let kl_b = t.scale(out.seg.kl_b, 1.0 / n);
        // The switch's target and weights, from the (detached) segment probabilities.
        let probs: Vec<&[f32]> = out.seg.probs.iter().map(|&p| t.value(p)).collect();
        let (mut target, mut weight) = (vec![0.0; b * steps], vec![0.0; b * steps]);
        for k in 0..b * steps {
            if k % steps >= 1 && batch.mask[k] > 0.0 {
                let same: f32 = probs.iter().map(|p| p[k] * p[k - 1]).sum();
                target[k] = (1.0 - same).clamp(0.0, 1.0);
                weight[k] = 1.0;
            }
        }
        let switch = bce(t, out.switch_logit, &target, &weight);
        let parts = CompileParts {
            nll: t.value(nll)[0],
            kl_z: t.value(kl_z)[0],
            kl_b: t.value(kl_b)[0],
            switch: t.value(switch)[0],
        };
        let wz = t.scale(kl_z, kl_scale * self.cfg.kl_z as f32);
        let wb = t.scale(kl_b, kl_scale * self.cfg.kl_b as f32);
        let loss = t.add(nll, wz);
        let loss = t.add(loss, wb);
        (t.add(loss, switch), parts, out)
    }
}

/// The class-balanced binary cross-entropy of σ(ℓ) against targets y on the steps of weight
/// w: Σ w [k y softplus(−ℓ) + (1 − y) softplus(ℓ)] / Σ w, with the positives weighted by
/// k = Σ w (1 − y) / Σ w y. A segment starts at one step in several, so the unweighted loss is
/// met by a switch that never fires; balanced, σ(ℓ) > ½ where a start is likelier than its base
/// rate. (softplus(−ℓ) = softplus(ℓ) − ℓ gives the form computed.)
pub fn bce(t: &mut Tape, logit: Var, target: &[f32], weight: &[f32]) -> Var {
    let shape = t.shape(logit);
    let total: f32 = weight.iter().sum();
    let pos: f32 = target.iter().zip(weight).map(|(y, w)| y * w).sum();
    let k = if pos > 0.0 { (total - pos) / pos } else { 1.0 };
    let a: Vec<f32> = target
        .iter()
        .zip(weight)
        .map(|(y, w)| w * (1.0 - y + k * y))
        .collect();
    let c: Vec<f32> = target.iter().zip(weight).map(|(y, w)| w * k * y).collect();
    let sp = t.unary(logit, Unary::Softplus);
    let a = t.input(&a, shape);
    let c = t.input(&c, shape);
    let neg = t.mul(sp, a);
    let pos = t.mul(logit, c);
    let per = t.sub(neg, pos);
    let s = t.sum(per);
    t.scale(s, 1.0 / total.max(1.0))
}

/// The width of the segmenter's input: the base model's inputs and one action.
fn segmenter_inputs(base: &BaseModel) -> usize {
    let a = match base.action_space() {
        ActionSpace::Discrete(n) | ActionSpace::Continuous(n) => n,
    };
    base.input.dim() + a
}

/// The segmenter's sizes from the config section.
pub fn spec(c: &CompileConfig) -> SegmenterSpec {
    SegmenterSpec {
        segments: c.segments,
        n_z: c.n_z,
        head_hidden: c.head_hidden,
        temperature: c.temperature as f32,
        prior_rate: c.prior_rate,
    }
}

/// The steering's sizes: a learned, plain-sigmoid switch.
pub fn steering_spec(c: &CompileConfig, width: usize) -> SteeringSpec {
    SteeringSpec {
        layer: c.layer,
        width,
        n_z: c.n_z,
        n_h: c.n_h,
        rank: c.rank,
        switch_hidden: c.switch_hidden,
        decoder_hidden: c.decoder_hidden,
        forced: false,
        temperature: None,
    }
}

impl Trainable for CompileModel {
    fn store(&self) -> &ParamStore {
        &self.base.store
    }
    fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.base.store
    }
}

/// The loss on minibatches of D*'s training trajectories, with fresh noise every step.
struct Segmenting<'a> {
    batches: Minibatches<'a>,
    noise: ChaCha8Rng,
    cfg: &'a CompileConfig,
}

impl Objective<CompileModel> for Segmenting<'_> {
    type Batch = (SeqBatch, SegNoise);

    fn batch(&mut self, _model: &CompileModel, _step: usize) -> Result<Self::Batch> {
        let batch = self.batches.next_batch();
        let noise = SegNoise::draw(&spec(self.cfg), batch.batch, batch.steps, &mut self.noise);
        Ok((batch, noise))
    }

    fn skip(&mut self, _step: usize) {
        let (b, steps) = self.batches.skip();
        SegNoise::draw(&spec(self.cfg), b, steps, &mut self.noise);
    }

    fn loss(
        &self,
        model: &CompileModel,
        t: &mut Tape,
        (batch, noise): &Self::Batch,
        step: usize,
    ) -> (Var, Scalars) {
        let scale = kl_ramp(step, self.cfg.kl_warmup) as f32;
        let (loss, p, _) = model.loss(t, batch, Some(noise), scale);
        (
            loss,
            vec![
                ("nll", p.nll),
                ("kl_z", p.kl_z),
                ("kl_b", p.kl_b),
                ("switch", p.switch),
            ],
        )
    }
}

/// Trains on the trajectories `train` of D*, checkpointed in `dir`; returns the last batch's
/// loss parts.
pub fn train(
    model: &mut CompileModel,
    data: &Dataset,
    train: Vec<usize>,
    dir: Option<&Path>,
    job: &JobContext,
) -> Result<CompileParts> {
    let c = model.cfg.clone();
    let mut objective = Segmenting {
        batches: Minibatches::new(
            data,
            model.base.input.clone(),
            train,
            c.batch,
            super::BATCHES.seed(c.seed, &[]),
        ),
        noise: ChaCha8Rng::seed_from_u64(super::NOISE.seed(c.seed, &[])),
        cfg: &c,
    };
    let schedule = Schedule {
        log_every: 100,
        diverged_hint: "lower compile.lr",
        ..Schedule::new("compile", c.steps, c.lr, c.weight_decay)
    };
    let done = fit(model, &mut objective, &schedule, dir, job)?;
    Ok(CompileParts {
        nll: done.last("nll"),
        kl_z: done.last("kl_z"),
        kl_b: done.last("kl_b"),
        switch: done.last("switch"),
    })
}
