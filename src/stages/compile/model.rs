//! CompILE's inference network (Kipf et al. 2019; as the paper adapts it, App. C.4.3 and
//! docs/paper.md, "CompILE"): it reads a sequence `x [B, T, in]` and splits it into M segments,
//! each with one latent code.
//!
//! For segment i = 0 … M−1, with m_0 = the real steps:
//! * enc_i = encoder(x ⊙ m_i): the input masked to the steps not yet claimed by an earlier
//!   segment, so each pass reads its segment afresh (the original masks an LSTM's state; a causal
//!   transformer gets blank inputs instead, so the steps of a later segment depend only on it).
//! * For i < M−1, a boundary b_i over the positions t ∈ 1 … len−1 (the first step of segment
//!   i+1): logits ℓ_i(t) = head_b(enc_i(t)), positions outside ruled out; relaxed as
//!   b_i = softmax((ℓ_i + g) / τ) with Gumbel noise g in training, one-hot at the arg max in
//!   evaluation. c_i(t) = Σ_{s ≤ t} b_i(s) is the probability that segment i has ended by t.
//! * p_i(t) = (1 − c_i(t)) Π_{j<i} c_j(t) (the last segment: Π_{j<M−1} c_j(t)), zero on padding:
//!   the probability that step t lies in segment i. The product telescopes, Σ_i p_i(t) = 1 at every
//!   real step, whatever the boundaries.
//! * The code z_i ~ N(μ_i, diag σ²_i) with (μ_i, ln σ²_i) = head_z(r_i), read from the encoding
//!   at the segment's last step: r_i = Σ_t b_i(t+1) enc_i(t) (the last segment: enc at len−1).
//! * m_{i+1} = Π_{j≤i} c_j.
//!
//! The two KL terms, in nats: KL_z = Σ_i KL(N(μ_i, σ²_i) ‖ N(0, I)) and, as in the original,
//! KL_b = M · KL(q_0 ‖ π) for the first boundary's distribution q_0 = softmax(ℓ_0) against a
//! Poisson prior on the first segment's length, π(t) ∝ λ^t e^{−λ} / t! over the valid positions
//! t ∈ 1 … len−1 (renormalised per sequence; λ = `prior_rate`).

use crate::nn::{Mlp, Transformer, TransformerConfig};
use crate::tensor::{Init, ParamError, ParamStore, Shape, Tape, Var};
use rand::Rng;

/// A logit that rules a position out: its probability under the softmax is exactly 0.
pub const RULED_OUT: f32 = -1e9;

/// The sizes and priors of a [`Segmenter`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SegmenterSpec {
    /// M: segments per sequence.
    pub segments: usize,
    /// n_z: code size.
    pub n_z: usize,
    /// Hidden width of the boundary and code heads (one-hidden-layer MLPs).
    pub head_hidden: usize,
    /// τ of the Gumbel-softmax boundaries.
    pub temperature: f32,
    /// λ of the Poisson prior on the first segment's length.
    pub prior_rate: f64,
}

/// The encoder and the two heads.
#[derive(Clone, Debug)]
pub struct Segmenter {
    pub spec: SegmenterSpec,
    encoder: Transformer,
    head_b: Mlp,
    head_z: Mlp,
}

/// The noise of one training pass: Gumbel noise of each boundary `[M−1][B·T]` and ε of each
/// code `[M][B·n_z]`.
pub struct SegNoise {
    pub gumbel: Vec<Vec<f32>>,
    pub eps: Vec<Vec<f32>>,
}

impl SegNoise {
    /// Seeded noise for a `b × t` batch.
    pub fn draw(spec: &SegmenterSpec, b: usize, t: usize, rng: &mut impl Rng) -> SegNoise {
        let gumbel = (0..spec.segments - 1)
            .map(|_| {
                (0..b * t)
                    .map(|_| {
                        let u: f32 = rng.random_range(1e-10..1.0);
                        -(-u.ln()).ln()
                    })
                    .collect()
            })
            .collect();
        let eps = (0..spec.segments)
            .map(|_| {
                (0..b * spec.n_z)
                    .map(|_| crate::tensor::params::normal(rng))
                    .collect()
            })
            .collect();
        SegNoise { gumbel, eps }
    }
}

/// One pass of the segmenter, on the tape.
pub struct Segmentation {
    /// p_i `[B, T]` per segment (0 on padding).
    pub probs: Vec<Var>,
    /// The (relaxed) boundary b_i `[B, T]` of every segment but the last.
    pub boundaries: Vec<Var>,
    /// μ_i, ln σ²_i and the code z_i, `[B, n_z]` per segment (z_i = μ_i in evaluation).
    pub mu: Vec<Var>,
    pub logvar: Vec<Var>,
    pub z: Vec<Var>,
    /// KL_z and KL_b summed over the sequences (scalars).
    pub kl_z: Var,
    pub kl_b: Var,
}

impl Segmenter {
    /// Registers `PREFIX.encoder.*` (a transformer of `encoder` sizes without a head: its output
    /// is the final norm), `PREFIX.head_b` and `PREFIX.head_z`.
    pub fn new(
        store: &mut ParamStore,
        prefix: &str,
        spec: SegmenterSpec,
        encoder: TransformerConfig,
        rng: &mut impl Rng,
    ) -> Result<Segmenter, ParamError> {
        assert!(spec.segments >= 1, "CompILE needs at least one segment");
        let encoder = TransformerConfig {
            classes: 0,
            ..encoder
        };
        let (d, h) = (encoder.d, spec.head_hidden);
        let inits = [Init::fan_in(1.0), Init::fan_in(0.1)];
        Ok(Segmenter {
            encoder: Transformer::named(store, &format!("{prefix}.encoder."), encoder, rng)?,
            head_b: Mlp::relu(store, &format!("{prefix}.head_b"), [d, h, 1], inits, rng)?,
            head_z: Mlp::relu(
                store,
                &format!("{prefix}.head_z"),
                [d, h, 2 * spec.n_z],
                inits,
                rng,
            )?,
            spec,
        })
    }

    /// The same network with `act` in both heads (ReLU by default; a smooth GELU lets a
    /// finite-difference check step without crossing kinks).
    pub fn with_head_activation(mut self, act: crate::tensor::Unary) -> Segmenter {
        self.head_b.act = act;
        self.head_z.act = act;
        self
    }

    /// Segments `x [B, T, in]` whose sequence b has `lens[b]` real steps (a prefix); `noise`
    /// None is the evaluation pass (arg-max boundaries, z = μ).
    pub fn forward(
        &self,
        t: &mut Tape,
        x: Var,
        lens: &[usize],
        noise: Option<&SegNoise>,
    ) -> Segmentation {
        let sh = t.shape(x);
        let (b, steps, width) = (sh.dim(0), sh.dim(1), sh.dim(2));
        let (m_segs, n_z) = (self.spec.segments, self.spec.n_z);
        let real_v: Vec<f32> = (0..b * steps)
            .map(|k| (k % steps < lens[k / steps]) as u8 as f32)
            .collect();
        let real = t.input(&real_v, [b, steps]);
        // Valid boundary positions 1 … len−1 (position 0 alone for a one-step sequence).
        let valid = |row: usize, s: usize| {
            let len = lens[row];
            if len > 1 { s >= 1 && s < len } else { s == 0 }
        };
        let bias: Vec<f32> = (0..b * steps)
            .map(|k| {
                if valid(k / steps, k % steps) {
                    0.0
                } else {
                    RULED_OUT
                }
            })
            .collect();
        let bias = t.input(&bias, [b, steps]);
        // c = b · Triᵀ with Tri[t, s] = [s ≤ t]: the inclusive cumulative sum over time.
        let tri: Vec<f32> = (0..steps * steps)
            .map(|k| (k % steps <= k / steps) as u8 as f32)
            .collect();
        let tri = t.input(&tri, [steps, steps]);
        let ones_in = t.input(&vec![1.0; width], [width, 1]);
        let mut mask = real;
        let mut claimed = t.input(&vec![1.0; b * steps], [b, steps]);
        let (mut probs, mut boundaries) = (vec![], vec![]);
        let (mut mus, mut logvars, mut zs) = (vec![], vec![], vec![]);
        let mut kl_b = None;
        let mut kls = Vec::new();
        for i in 0..m_segs {
            let m3 = t.reshape(mask, [b, steps, 1]);
            let m3 = t.linear(m3, ones_in, None);
            let xi = t.mul(x, m3);
            let e = self.encoder.embed(t, xi);
            let e = self.encoder.blocks(t, e, 0, self.encoder.cfg.layers);
            let enc = self.encoder.head(t, e);
            let readout = if i + 1 < m_segs {
                let logit = self.head_b.forward(t, enc);
                let logit = t.reshape(logit, [b, steps]);
                let logit = t.add(logit, bias);
                if i == 0 {
                    kl_b = Some(self.kl_boundary(t, logit, lens));
                }
                let sample = match noise {
                    Some(n) => {
                        let g = t.input(&n.gumbel[i], [b, steps]);
                        let y = t.add(logit, g);
                        let y = t.scale(y, 1.0 / self.spec.temperature);
                        let y = t.log_softmax(y);
                        t.exp(y)
                    }
                    None => {
                        let lv = t.value(logit);
                        let mut hot = vec![0.0; b * steps];
                        for row in 0..b {
                            let r = &lv[row * steps..(row + 1) * steps];
                            hot[row * steps + crate::stages::base::model::argmax(r)] = 1.0;
                        }
                        t.input(&hot, [b, steps])
                    }
                };
                let c = t.linear(sample, tri, None);
                let open = t.affine(c, -1.0, 1.0);
                let p = t.mul(open, claimed);
                probs.push(t.mul(p, real));
                claimed = t.mul(claimed, c);
                mask = t.mul(claimed, real);
                boundaries.push(sample);
                // The encoding at the segment's last step: weights b_i(t + 1).
                let next = t.slice(sample, 1, 1, steps - 1);
                let zero = t.input(&vec![0.0; b], [b, 1]);
                t.concat(&[next, zero], 1)
            } else {
                probs.push(t.mul(claimed, real));
                let mut last = vec![0.0; b * steps];
                for (row, &len) in lens.iter().enumerate() {
                    last[row * steps + len.max(1) - 1] = 1.0;
                }
                t.input(&last, [b, steps])
            };
            let w = t.reshape(readout, [b, 1, steps]);
            let r = t.bmm(w, enc, false, false);
            let r = t.reshape(r, [b, self.encoder.cfg.d]);
            let hz = self.head_z.forward(t, r);
            let mu = t.slice(hz, 1, 0, n_z);
            let logvar = t.slice(hz, 1, n_z, n_z);
            let z = match noise {
                Some(n) => {
                    let half = t.scale(logvar, 0.5);
                    let std = t.exp(half);
                    let eps = t.input(&n.eps[i], [b, n_z]);
                    let jitter = t.mul(std, eps);
                    t.add(mu, jitter)
                }
                None => mu,
            };
            kls.push(t.kl_std_normal(mu, logvar));
            mus.push(mu);
            logvars.push(logvar);
            zs.push(z);
        }
        let kl = t.concat(&kls, 0);
        let kl_z = t.sum(kl);
        // One segment has no boundary to pay for.
        let kl_b = kl_b.unwrap_or_else(|| t.input(&[0.0], Shape::scalar()));
        Segmentation {
            probs,
            boundaries,
            mu: mus,
            logvar: logvars,
            z: zs,
            kl_z,
            kl_b,
        }
    }

    /// KL_b = M · Σ_b KL(softmax(ℓ_0) ‖ π) for boundary logits `[B, T]` with the invalid
    /// positions already ruled out.
    fn kl_boundary(&self, t: &mut Tape, logit: Var, lens: &[usize]) -> Var {
        let s = t.shape(logit);
        let (b, steps) = (s.dim(0), s.dim(1));
        let mut prior = vec![0.0; b * steps];
        for (row, &len) in lens.iter().enumerate() {
            let p = length_prior(len, self.spec.prior_rate);
            prior[row * steps..row * steps + p.len()].copy_from_slice(&p);
        }
        let prior = t.input(&prior, [b, steps]);
        let lq = t.log_softmax(logit);
        let q = t.exp(lq);
        let diff = t.sub(lq, prior);
        let terms = t.mul(q, diff);
        let kl = t.sum(terms);
        t.scale(kl, self.spec.segments as f32)
    }
}

/// ln π(t) for t = 0 … len−1: the Poisson(λ) log-probability of t renormalised over the valid
/// boundary positions 1 … len−1, 0 elsewhere (where q is 0 too). A one-step sequence has the one
/// position 0, with probability 1.
pub fn length_prior(len: usize, rate: f64) -> Vec<f32> {
    let mut out = vec![0.0f32; len];
    if len <= 1 {
        return out;
    }
    let mut log_fact = 0.0f64;
    let logp: Vec<f64> = (1..len)
        .map(|k| {
            log_fact += (k as f64).ln();
            k as f64 * rate.ln() - rate - log_fact
        })
        .collect();
    let max = logp.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let lse = max + logp.iter().map(|v| (v - max).exp()).sum::<f64>().ln();
    for (k, v) in logp.iter().enumerate() {
        out[k + 1] = (v - lse) as f32;
    }
    out
}
