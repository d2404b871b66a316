//! The pre-norm causal transformer (the grid's base network): observation → Linear → optional
//! learned positions → L blocks of [LN → causal MHA with optional T5 relative-position bias →
//! residual; LN → MLP → residual] → LN → Linear to the output classes. Blocks can run in ranges
//! (`blocks(t, e, from, to)`), which is how a stage reads and rewrites the residual stream
//! between them, and every part has a tape-free incremental step with key/value caches for
//! rollouts. `benches/core_torch.py` is the same network in PyTorch.

use std::sync::Arc;

use rand::Rng;

use super::{LayerNorm, Linear, Mlp};
use crate::tensor::infer::{KvCache, layer_norm_forward, linear_forward, unary_inplace};
use crate::tensor::{Init, ParamError, ParamId, ParamStore, RelBias, Tape, Unary, Var, t5_buckets};

/// Layer-norm ε (PyTorch's default).
pub const LN_EPS: f32 = 1e-5;

/// Sizes of a [`Transformer`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransformerConfig {
    /// Observation features.
    pub obs: usize,
    /// Residual width.
    pub d: usize,
    /// Blocks.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP hidden width as a multiple of `d`.
    pub mlp_mult: usize,
    /// Output classes (0: no head; the network ends at its final norm, as an encoder).
    pub classes: usize,
    /// Longest sequence (learned positions).
    pub max_len: usize,
    /// Relative-position buckets (0: no relative-position bias).
    pub rel_buckets: usize,
    /// Learned absolute position embeddings added after the input projection.
    pub abs_pos: bool,
    /// Variance scaling of the linear layers' initialisers (the paper: 0.1).
    pub init_scale: f32,
    /// MLP activation (the paper: ReLU).
    pub act: Unary,
}

#[derive(Clone, Copy, Debug)]
struct Block {
    ln1: LayerNorm,
    qkv: Linear,
    rel: Option<ParamId>,
    out: Linear,
    ln2: LayerNorm,
    mlp: Mlp,
}

/// The transformer: parameter ids into a [`ParamStore`].
#[derive(Clone, Debug)]
pub struct Transformer {
    /// Sizes.
    pub cfg: TransformerConfig,
    embed: Linear,
    pos: Option<ParamId>,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    head: Option<Linear>,
    buckets: Arc<[u32]>,
}

impl Transformer {
    /// Registers the parameters in `store` (names as a PyTorch module tree would give them).
    pub fn new(
        store: &mut ParamStore,
        cfg: TransformerConfig,
        rng: &mut impl Rng,
    ) -> Result<Self, ParamError> {
        Transformer::named(store, "", cfg, rng)
    }

    /// [`Transformer::new`] with every parameter name prefixed by `prefix` (a second network
    /// in the same store).
    pub fn named(
        store: &mut ParamStore,
        prefix: &str,
        cfg: TransformerConfig,
        rng: &mut impl Rng,
    ) -> Result<Self, ParamError> {
        let (d, init) = (cfg.d, Init::fan_in(cfg.init_scale));
        let embed = Linear::new(store, &format!("{prefix}embed"), [d, cfg.obs], init, rng)?;
        let pos = if cfg.abs_pos {
            Some(store.add(
                &format!("{prefix}pos"),
                [cfg.max_len, d],
                Init::Normal(0.02),
                rng,
            )?)
        } else {
            None
        };
        let mut blocks = Vec::new();
        for i in 0..cfg.layers {
            let p = format!("{prefix}blocks.{i}");
            let rel = if cfg.rel_buckets > 0 {
                Some(store.add(
                    &format!("{p}.attn.rel_bias"),
                    [cfg.heads, cfg.rel_buckets],
                    Init::Normal(0.1),
                    rng,
                )?)
            } else {
                None
            };
            let hidden = cfg.mlp_mult * d;
            blocks.push(Block {
                ln1: LayerNorm::new(store, &format!("{p}.ln1"), d, rng)?,
                qkv: Linear::new(store, &format!("{p}.attn.qkv"), [3 * d, d], init, rng)?,
                rel,
                out: Linear::new(store, &format!("{p}.attn.out"), [d, d], init, rng)?,
                ln2: LayerNorm::new(store, &format!("{p}.ln2"), d, rng)?,
                mlp: Mlp {
                    hidden: Linear::new(store, &format!("{p}.mlp.fc1"), [hidden, d], init, rng)?,
                    out: Linear::new(store, &format!("{p}.mlp.fc2"), [d, hidden], init, rng)?,
                    act: cfg.act,
                },
            });
        }
        let ln_f = LayerNorm::new(store, &format!("{prefix}ln_f"), d, rng)?;
        let head = (cfg.classes > 0)
            .then(|| Linear::new(store, &format!("{prefix}head"), [cfg.classes, d], init, rng))
            .transpose()?;
        let buckets = t5_buckets(cfg.max_len, cfg.rel_buckets.max(1), 128);
        Ok(Self {
            cfg,
            embed,
            pos,
            blocks,
            ln_f,
            head,
            buckets,
        })
    }

    /// The residual stream after embedding `obs [B, T, obs]` (before block 0), `[B, T, d]`.
    pub fn embed(&self, t: &mut Tape, obs: Var) -> Var {
        let len = t.shape(obs).dim(1);
        let e = self.embed.forward(t, obs);
        match self.pos {
            Some(pos) => {
                let pos = t.param(pos);
                let pos = t.slice(pos, 0, 0, len);
                t.add(e, pos)
            }
            None => e,
        }
    }

    /// Blocks `from..to` applied to the residual stream `e [B, T, d]`.
    pub fn blocks(&self, t: &mut Tape, mut e: Var, from: usize, to: usize) -> Var {
        for blk in &self.blocks[from..to] {
            let h = blk.ln1.forward(t, e);
            let qkv = blk.qkv.forward(t, h);
            let bias = blk.rel.map(|r| RelBias {
                table: t.param(r),
                buckets: self.buckets.clone(),
            });
            let a = t.attention(qkv, self.cfg.heads, bias);
            let a = blk.out.forward(t, a);
            e = t.add(e, a);
            let h = blk.ln2.forward(t, e);
            let h = blk.mlp.forward(t, h);
            e = t.add(e, h);
        }
        e
    }

    /// Final norm and head: logits `[B, T, classes]` (the normed residual without a head).
    pub fn head(&self, t: &mut Tape, e: Var) -> Var {
        let h = self.ln_f.forward(t, e);
        match &self.head {
            Some(head) => head.forward(t, h),
            None => h,
        }
    }

    /// The whole model on `obs [B, T, obs]`: logits `[B, T, classes]`.
    pub fn forward(&self, t: &mut Tape, obs: Var) -> Var {
        let e = self.embed(t, obs);
        let e = self.blocks(t, e, 0, self.cfg.layers);
        self.head(t, e)
    }

    /// Tape-free state of `B` sequences for incremental stepping.
    pub fn begin(&self, b: usize) -> StepState {
        let d = self.cfg.d;
        StepState {
            b,
            t: 0,
            caches: (0..self.cfg.layers)
                .map(|_| KvCache::new(b, self.cfg.heads, d, self.cfg.max_len))
                .collect(),
            e: vec![0.0; b * d],
            bufs: [d, 3 * d, d, self.cfg.mlp_mult * d].map(|n| vec![0.0; b * n]),
        }
    }

    /// One time step for every sequence of `st`: `obs [B, obs]` → `logits [B, classes]`,
    /// extending each layer's key/value cache.
    pub fn step(&self, store: &ParamStore, st: &mut StepState, obs: &[f32], logits: &mut [f32]) {
        let mut e = std::mem::take(&mut st.e);
        self.step_embed(store, st, obs, &mut e);
        self.step_blocks(store, st, &mut e, 0, self.cfg.layers);
        self.step_head(store, st, &e, logits);
        st.e = e;
    }

    /// The embedding of one step, `obs [B, obs]` → the residual stream `e [B, d]` (e_0).
    pub fn step_embed(&self, store: &ParamStore, st: &StepState, obs: &[f32], e: &mut [f32]) {
        let (b, d) = (st.b, self.cfg.d);
        let v = |id: ParamId| store.value(id);
        linear_forward(
            e,
            obs,
            v(self.embed.w),
            Some(v(self.embed.b)),
            b,
            self.cfg.obs,
            d,
        );
        if let Some(pos) = self.pos {
            let pos = &v(pos)[st.t * d..(st.t + 1) * d];
            e.chunks_mut(d)
                .for_each(|r| r.iter_mut().zip(pos).for_each(|(x, p)| *x += p));
        }
    }

    /// Blocks `from..to` of one step on the residual stream `e [B, d]`, in place, extending
    /// those blocks' key/value caches.
    pub fn step_blocks(
        &self,
        store: &ParamStore,
        st: &mut StepState,
        e: &mut [f32],
        from: usize,
        to: usize,
    ) {
        let (b, d) = (st.b, self.cfg.d);
        let v = |id: ParamId| store.value(id);
        let [h, qkv, a, m] = &mut st.bufs;
        let hm = self.cfg.mlp_mult * d;
        for (blk, cache) in self.blocks[from..to].iter().zip(&mut st.caches[from..to]) {
            layer_norm_forward(h, e, v(blk.ln1.g), v(blk.ln1.b), LN_EPS, None);
            linear_forward(qkv, h, v(blk.qkv.w), Some(v(blk.qkv.b)), b, d, 3 * d);
            cache.step(qkv, blk.rel.map(|r| (v(r), &self.buckets[..])), a);
            linear_forward(h, a, v(blk.out.w), Some(v(blk.out.b)), b, d, d);
            e.iter_mut().zip(h.iter()).for_each(|(x, y)| *x += y);
            layer_norm_forward(h, e, v(blk.ln2.g), v(blk.ln2.b), LN_EPS, None);
            linear_forward(
                m,
                h,
                v(blk.mlp.hidden.w),
                Some(v(blk.mlp.hidden.b)),
                b,
                d,
                hm,
            );
            unary_inplace(m, blk.mlp.act);
            linear_forward(h, m, v(blk.mlp.out.w), Some(v(blk.mlp.out.b)), b, hm, d);
            e.iter_mut().zip(h.iter()).for_each(|(x, y)| *x += y);
        }
    }

    /// Final norm and head of one step, `e [B, d]` → `logits [B, classes]`; ends the step.
    pub fn step_head(&self, store: &ParamStore, st: &mut StepState, e: &[f32], logits: &mut [f32]) {
        let (b, d) = (st.b, self.cfg.d);
        let v = |id: ParamId| store.value(id);
        let head = self.head.expect("stepping needs a network with a head");
        let h = &mut st.bufs[0];
        layer_norm_forward(h, e, v(self.ln_f.g), v(self.ln_f.b), LN_EPS, None);
        linear_forward(
            logits,
            h,
            v(head.w),
            Some(v(head.b)),
            b,
            d,
            self.cfg.classes,
        );
        st.t += 1;
    }
}

/// Caches and scratch of incremental stepping for `B` sequences.
#[derive(Clone, Debug)]
pub struct StepState {
    b: usize,
    t: usize,
    caches: Vec<KvCache>,
    e: Vec<f32>,
    bufs: [Vec<f32>; 4],
}

impl StepState {
    /// Starts every sequence afresh (a new episode).
    pub fn reset(&mut self) {
        self.t = 0;
        self.caches.iter_mut().for_each(KvCache::reset);
    }

    /// Steps taken since the last reset.
    pub fn len(&self) -> usize {
        self.t
    }

    /// Whether no step has been taken.
    pub fn is_empty(&self) -> bool {
        self.t == 0
    }
}
