//! The reference model of the core's benchmark and tests: a pre-LN causal transformer
//! (observation → Linear → learned positions → L blocks of [LN → causal MHA (+ optional T5
//! relative-position bias) → residual; LN → MLP → residual] → LN → Linear to classes),
//! with a low-rank linear controller `ê = e + U·D·e` that can be inserted after any block (the
//! metacontroller's intervention), and tape-free incremental stepping for rollouts.
//! `benches/core_torch.py` is the same model in PyTorch. The model issues build their own models
//! in `src/nn` from the same ops.

use std::sync::Arc;

use rand::Rng;

use super::infer::{KvCache, layer_norm_forward, linear_forward, unary_inplace};
use super::ops::attention::{RelBias, t5_buckets};
use super::params::{Init, ParamError, ParamId, ParamStore};
use super::tape::{Tape, Unary, Var};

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
    /// Output classes.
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
struct Lin {
    w: ParamId,
    b: ParamId,
}

#[derive(Clone, Copy, Debug)]
struct Block {
    ln1: Lin,
    qkv: Lin,
    rel: Option<ParamId>,
    out: Lin,
    ln2: Lin,
    fc1: Lin,
    fc2: Lin,
}

/// The reference transformer: parameter ids into a [`ParamStore`].
#[derive(Clone, Debug)]
pub struct Transformer {
    /// Sizes.
    pub cfg: TransformerConfig,
    embed: Lin,
    pos: Option<ParamId>,
    blocks: Vec<Block>,
    ln_f: Lin,
    head: Lin,
    buckets: Arc<[u32]>,
}

fn lin(
    s: &mut ParamStore,
    name: &str,
    [out, inp]: [usize; 2],
    scale: f32,
    rng: &mut impl Rng,
) -> Result<Lin, ParamError> {
    Ok(Lin {
        w: s.add(
            &format!("{name}.weight"),
            [out, inp],
            Init::fan_in(scale),
            rng,
        )?,
        b: s.add(&format!("{name}.bias"), [out], Init::Constant(0.0), rng)?,
    })
}

fn norm(s: &mut ParamStore, name: &str, d: usize, rng: &mut impl Rng) -> Result<Lin, ParamError> {
    Ok(Lin {
        w: s.add(&format!("{name}.weight"), [d], Init::Constant(1.0), rng)?,
        b: s.add(&format!("{name}.bias"), [d], Init::Constant(0.0), rng)?,
    })
}

impl Transformer {
    /// Registers the parameters in `store` (names as a PyTorch module tree would give them).
    pub fn new(
        store: &mut ParamStore,
        cfg: TransformerConfig,
        rng: &mut impl Rng,
    ) -> Result<Self, ParamError> {
        let (d, sc) = (cfg.d, cfg.init_scale);
        let embed = lin(store, "embed", [d, cfg.obs], sc, rng)?;
        let pos = if cfg.abs_pos {
            Some(store.add("pos", [cfg.max_len, d], Init::Normal(0.02), rng)?)
        } else {
            None
        };
        let mut blocks = Vec::new();
        for i in 0..cfg.layers {
            let p = format!("blocks.{i}");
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
            blocks.push(Block {
                ln1: norm(store, &format!("{p}.ln1"), d, rng)?,
                qkv: lin(store, &format!("{p}.attn.qkv"), [3 * d, d], sc, rng)?,
                rel,
                out: lin(store, &format!("{p}.attn.out"), [d, d], sc, rng)?,
                ln2: norm(store, &format!("{p}.ln2"), d, rng)?,
                fc1: lin(
                    store,
                    &format!("{p}.mlp.fc1"),
                    [cfg.mlp_mult * d, d],
                    sc,
                    rng,
                )?,
                fc2: lin(
                    store,
                    &format!("{p}.mlp.fc2"),
                    [d, cfg.mlp_mult * d],
                    sc,
                    rng,
                )?,
            });
        }
        let ln_f = norm(store, "ln_f", d, rng)?;
        let head = lin(store, "head", [cfg.classes, d], sc, rng)?;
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

    fn linear(t: &mut Tape, x: Var, l: Lin) -> Var {
        let (w, b) = (t.param(l.w), t.param(l.b));
        t.linear(x, w, Some(b))
    }

    fn ln(t: &mut Tape, x: Var, l: Lin) -> Var {
        let (g, b) = (t.param(l.w), t.param(l.b));
        t.layer_norm(x, g, b, LN_EPS)
    }

    /// The residual stream after embedding `obs [B, T, obs]` (before block 0), `[B, T, d]`.
    pub fn embed(&self, t: &mut Tape, obs: Var) -> Var {
        let len = t.shape(obs).dim(1);
        let e = Self::linear(t, obs, self.embed);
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
            let h = Self::ln(t, e, blk.ln1);
            let qkv = Self::linear(t, h, blk.qkv);
            let bias = blk.rel.map(|r| RelBias {
                table: t.param(r),
                buckets: self.buckets.clone(),
            });
            let a = t.attention(qkv, self.cfg.heads, bias);
            let a = Self::linear(t, a, blk.out);
            e = t.add(e, a);
            let h = Self::ln(t, e, blk.ln2);
            let h = Self::linear(t, h, blk.fc1);
            let h = t.unary(h, self.cfg.act);
            let h = Self::linear(t, h, blk.fc2);
            e = t.add(e, h);
        }
        e
    }

    /// Final norm and head: logits `[B, T, classes]`.
    pub fn head(&self, t: &mut Tape, e: Var) -> Var {
        let h = Self::ln(t, e, self.ln_f);
        Self::linear(t, h, self.head)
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
            layer_norm_forward(h, e, v(blk.ln1.w), v(blk.ln1.b), LN_EPS, None);
            linear_forward(qkv, h, v(blk.qkv.w), Some(v(blk.qkv.b)), b, d, 3 * d);
            cache.step(qkv, blk.rel.map(|r| (v(r), &self.buckets[..])), a);
            linear_forward(h, a, v(blk.out.w), Some(v(blk.out.b)), b, d, d);
            e.iter_mut().zip(h.iter()).for_each(|(x, y)| *x += y);
            layer_norm_forward(h, e, v(blk.ln2.w), v(blk.ln2.b), LN_EPS, None);
            linear_forward(m, h, v(blk.fc1.w), Some(v(blk.fc1.b)), b, d, hm);
            unary_inplace(m, self.cfg.act);
            linear_forward(h, m, v(blk.fc2.w), Some(v(blk.fc2.b)), b, hm, d);
            e.iter_mut().zip(h.iter()).for_each(|(x, y)| *x += y);
        }
    }

    /// Final norm and head of one step, `e [B, d]` → `logits [B, classes]`; ends the step.
    pub fn step_head(&self, store: &ParamStore, st: &mut StepState, e: &[f32], logits: &mut [f32]) {
        let (b, d) = (st.b, self.cfg.d);
        let v = |id: ParamId| store.value(id);
        let h = &mut st.bufs[0];
        layer_norm_forward(h, e, v(self.ln_f.w), v(self.ln_f.b), LN_EPS, None);
        linear_forward(
            logits,
            h,
            v(self.head.w),
            Some(v(self.head.b)),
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

/// A low-rank linear controller on the residual stream: `ê = e + up·(down·e)`, rank `r`.
#[derive(Clone, Copy, Debug)]
pub struct LowRankController {
    down: ParamId,
    up: ParamId,
}

impl LowRankController {
    /// Registers `controller.down.weight [r, d]` and `controller.up.weight [d, r]`.
    pub fn new(
        store: &mut ParamStore,
        d: usize,
        r: usize,
        rng: &mut impl Rng,
    ) -> Result<Self, ParamError> {
        Ok(Self {
            down: store.add("controller.down.weight", [r, d], Init::fan_in(0.1), rng)?,
            up: store.add("controller.up.weight", [d, r], Init::fan_in(0.1), rng)?,
        })
    }

    /// `e + up·(down·e)` over the last dimension.
    pub fn apply(&self, t: &mut Tape, e: Var) -> Var {
        let (down, up) = (t.param(self.down), t.param(self.up));
        let z = t.linear(e, down, None);
        let u = t.linear(z, up, None);
        t.add(e, u)
    }
}
