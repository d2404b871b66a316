//! The metacontroller network (App. D.2, Eqs. 11–18, Tables A9–A10): a generative stochastic
//! recurrent hypernetwork that reads the residual stream e_{1:T,l} of the base model and writes
//! ê_{t,l} = e_{t,l} + U_t e_{t,l} (Eq. 11).
//!
//! Per step t (all on the tape, batched over trajectories):
//! * s = f_emb(e_{1:T}): the non-causal sequence embedding (n_s; Eq. 13), one vector per
//!   trajectory, from a stack of `meta.embedder_layers` GRUs over the whole sequence. Our answer to
//!   its open form (docs/paper.md, Q2) is one layer and its state at the last real step
//!   (`meta.embedder = "last"`); `mean` pools the outputs over the real steps instead,
//!   `bidirectional` joins a forward and a backward stack's final states (n_s/2 each), and `none`
//!   drops s (a causal metacontroller, to measure what the non-causal embedding buys).
//! * h_t = GRU(e_t, h_{t−1}) (n_h; Eq. 12), the causal history.
//! * (μ_t, log σ²_t) = f_enc(e_t, h_{t−1}, s): a one-hidden-layer MLP (Eq. 15); z̃_t = μ_t + σ_t ⊙ ε
//!   (reparameterised, Eq. 14).
//! * β_t = σ(f_switch(e_t, h_{t−1}, z_{t−1})) (Eq. 16), an MLP (Q3); with `meta.gumbel` the logit
//!   gets logistic noise and a temperature (Gumbel-sigmoid, App. C.6); with `meta.forced_switch`
//!   β ≡ 1 (App. C.4.1).
//! * z_t = β_t z̃_t + (1 − β_t) z_{t−1} (Eq. 17) with β_1 ≡ 1, so z_1 = z̃_1 (Q5).
//!   With z_0 = 0 and a learned β_1 the code 0 is a free, noise-free controller: training with
//!   it collapsed to β ≡ 0 (no switch at all, rate 0) at every α tried, because any sampled z̃
//!   costs NLL and 0 costs nothing. Every trajectory therefore starts with one switch.
//! * U_t = up(z_t) · down(z_t) from a one-hidden-layer hypernetwork (Eq. 18), rank `meta.rank`;
//!   the `up` head starts at zero, so training starts at the unmodified base model.

use super::{Embedder, MetaConfig};
use crate::nn::{Gru, Linear, Mlp};
use crate::tensor::{Init, ParamError, ParamStore, Tape, Var};
use rand::Rng;

/// The metacontroller's parameters (names under `meta.`, in the base model's store).
#[derive(Clone, Debug)]
pub struct Metacontroller {
    pub cfg: MetaConfig,
    /// Residual width n_e.
    pub width: usize,
    /// The embedder's forward GRU stack (empty for `none`) and, when bidirectional, its backward one.
    embedder: Vec<Gru>,
    embedder_reverse: Vec<Gru>,
    history: Gru,
    encoder: Mlp,
    switch: Mlp,
    dec_hidden: Linear,
    dec_up: Linear,
    dec_down: Linear,
}

/// What one forward pass over a batch produces, on the tape.
pub struct MetaOutput {
    /// The controlled residual stream ê `[B, T, d]`.
    pub e_hat: Var,
    /// Posterior means and log-variances `[B, T, n_z]`.
    pub mu: Var,
    pub logvar: Var,
    /// Switch values `[B, T, 1]`.
    pub beta: Var,
    /// Integrated codes `[B, T, n_z]`.
    pub z: Var,
}

/// The noise of one forward pass: ε for z̃ and, with the Gumbel switch, logistic noise.
pub struct Noise {
    /// `[B, T, n_z]` standard normal (zeros: the posterior mean).
    pub eps: Vec<f32>,
    /// `[B, T]` logistic noise for the Gumbel-sigmoid (zeros: none).
    pub logistic: Vec<f32>,
}

impl Noise {
    /// Seeded noise for a `b × t` batch; `gumbel` draws the logistic part.
    pub fn draw(b: usize, t: usize, n_z: usize, gumbel: bool, rng: &mut impl Rng) -> Noise {
        let eps = (0..b * t * n_z)
            .map(|_| crate::tensor::params::normal(rng))
            .collect();
        let logistic = (0..b * t)
            .map(|_| {
                if gumbel {
                    let u: f32 = rng.random_range(1e-6..1.0 - 1e-6);
                    u.ln() - (1.0 - u).ln()
                } else {
                    0.0
                }
            })
            .collect();
        Noise { eps, logistic }
    }

    /// No noise: z̃ = μ and a deterministic switch (for evaluation).
    pub fn none(b: usize, t: usize, n_z: usize) -> Noise {
        Noise {
            eps: vec![0.0; b * t * n_z],
            logistic: vec![0.0; b * t],
        }
    }
}

/// Reused buffers of the tape-free row functions (no allocation per rollout step).
#[derive(Clone, Debug, Default)]
pub struct RowScratch {
    input: Vec<f32>,
    hidden: Vec<f32>,
}

/// Temporal integration (Eq. 17): z_t = β_t z̃_t + (1 − β_t) z_{t−1}, computed as
/// z_{t−1} + β_t (z̃_t − z_{t−1}) for `beta [B, 1]` and codes `[B, n_z]`; `ones [n_z, 1]` (a constant
/// input of ones) broadcasts β over the code.
pub fn integrate(t: &mut Tape, beta: Var, z_tilde: Var, z_prev: Var, ones: Var) -> Var {
    let wide = t.linear(beta, ones, None);
    let diff = t.sub(z_tilde, z_prev);
    let step = t.mul(wide, diff);
    t.add(z_prev, step)
}

impl Metacontroller {
    /// Registers the metacontroller's parameters in `store` for a residual of width `width`.
    pub fn new(
        store: &mut ParamStore,
        cfg: &MetaConfig,
        width: usize,
        rng: &mut impl Rng,
    ) -> Result<Self, ParamError> {
        let (d, c) = (width, cfg);
        let he = Init::fan_in(1.0);
        let directions = match c.embedder {
            Embedder::None => 0,
            Embedder::Last | Embedder::Mean => 1,
            Embedder::Bidirectional => 2,
        };
        let n_s = if directions > 0 { c.n_s } else { 0 };
        // Layer k of a stack is `meta.embedder[.reverse][.l<k>]`: the default single forward
        // layer keeps the name `meta.embedder`.
        let mut stacks = [vec![], vec![]];
        for (dir, stack) in stacks.iter_mut().enumerate().take(directions) {
            let hidden = n_s / directions;
            for k in 0..c.embedder_layers {
                let name = format!(
                    "meta.embedder{}{}",
                    if dir == 1 { ".reverse" } else { "" },
                    if k > 0 {
                        format!(".l{k}")
                    } else {
                        String::new()
                    }
                );
                stack.push(Gru::new(
                    store,
                    &name,
                    if k == 0 { d } else { hidden },
                    hidden,
                    rng,
                )?);
            }
        }
        let [embedder, embedder_reverse] = stacks;
        let small = Init::fan_in(0.1);
        Ok(Metacontroller {
            embedder,
            embedder_reverse,
            history: Gru::new(store, "meta.history", d, c.n_h, rng)?,
            encoder: Mlp::relu(
                store,
                "meta.encoder",
                [d + c.n_h + n_s, c.encoder_hidden, 2 * c.n_z],
                [he, small],
                rng,
            )?,
            switch: Mlp::relu(
                store,
                "meta.switch",
                [d + c.n_h + c.n_z, c.switch_hidden, 1],
                [he, small],
                rng,
            )?,
            dec_hidden: Linear::new(
                store,
                "meta.decoder.hidden",
                [c.decoder_hidden, c.n_z],
                he,
                rng,
            )?,
            dec_up: Linear::new(
                store,
                "meta.decoder.up",
                [d * c.rank, c.decoder_hidden],
                Init::Constant(0.0),
                rng,
            )?,
            dec_down: Linear::new(
                store,
                "meta.decoder.down",
                [c.rank * d, c.decoder_hidden],
                Init::fan_in(1.0),
                rng,
            )?,
            cfg: cfg.clone(),
            width,
        })
    }

    /// The metacontroller over `e [B, T, d]`; `last[b]` is the last real step of trajectory b.
    pub fn forward(&self, t: &mut Tape, e: Var, last: &[usize], noise: &Noise) -> MetaOutput {
        let c = &self.cfg;
        let s = t.shape(e);
        let (b, steps, d) = (s.dim(0), s.dim(1), s.dim(2));
        let seq = self.embed(t, e, last);
        // h_{t−1}: the history GRU's states shifted by one step, zeros first.
        let h = self.history.forward(t, e, None);
        let zeros_h = t.input(&vec![0.0; b * c.n_h], [b, 1, c.n_h]);
        let h_prev = if steps > 1 {
            let head = t.slice(h, 1, 0, steps - 1);
            t.concat(&[zeros_h, head], 1)
        } else {
            zeros_h
        };
        // Encoder → μ, log σ², and z̃ = μ + σ ⊙ ε.
        let enc_in = match seq {
            Some(seq) => t.concat(&[e, h_prev, seq], 2),
            None => t.concat(&[e, h_prev], 2),
        };
        let enc = self.encoder.forward(t, enc_in);
        let mu = t.slice(enc, 2, 0, c.n_z);
        let logvar = t.slice(enc, 2, c.n_z, c.n_z);
        let half = t.scale(logvar, 0.5);
        let std = t.exp(half);
        let eps = t.input(&noise.eps, [b, steps, c.n_z]);
        let noise_z = t.mul(std, eps);
        let z_tilde = t.add(mu, noise_z);
        // Switching and temporal integration, step by step (β_t depends on z_{t−1}).
        let spread = t.input(&vec![1.0; c.n_z], [c.n_z, 1]);
        let mut z_prev = t.input(&vec![0.0; b * c.n_z], [b, c.n_z]);
        let (mut zs, mut betas) = (Vec::with_capacity(steps), Vec::with_capacity(steps));
        for step in 0..steps {
            let zt = t.slice(z_tilde, 1, step, 1);
            let zt = t.reshape(zt, [b, c.n_z]);
            // β ≡ 1 under forced switching and at t = 1: z_t = z̃_t exactly.
            let fixed = c.forced_switch || step == 0;
            let beta = if fixed {
                t.input(&vec![1.0; b], [b, 1])
            } else {
                let et = t.slice(e, 1, step, 1);
                let et = t.reshape(et, [b, d]);
                let ht = t.slice(h_prev, 1, step, 1);
                let ht = t.reshape(ht, [b, c.n_h]);
                let sw_in = t.concat(&[et, ht, z_prev], 1);
                let mut logit = self.switch.forward(t, sw_in);
                if c.gumbel {
                    let g: Vec<f32> = (0..b).map(|i| noise.logistic[i * steps + step]).collect();
                    let g = t.input(&g, [b, 1]);
                    logit = t.add(logit, g);
                    logit = t.scale(logit, 1.0 / c.gumbel_temperature as f32);
                }
                t.sigmoid(logit)
            };
            let z = if fixed {
                zt
            } else {
                integrate(t, beta, zt, z_prev, spread)
            };
            zs.push(t.reshape(z, [b, 1, c.n_z]));
            betas.push(t.reshape(beta, [b, 1, 1]));
            z_prev = z;
        }
        let z = t.concat(&zs, 1);
        let beta = t.concat(&betas, 1);
        let e_hat = self.control(t, e, z);
        MetaOutput {
            e_hat,
            mu,
            logvar,
            beta,
            z,
        }
    }

    /// The sequence embedding s `[B, T, n_s]` (one vector per trajectory, repeated over time) of
    /// `e [B, T, d]`, from the real steps `0..=last[b]` only; `None` without an embedder.
    /// The two stacks of `bidirectional` are independent (the backward one reads e, not the
    /// forward one's outputs); its reversal is a `[B, T, T]` permutation product, B·T²·d
    /// multiply-adds that only this mode pays.
    pub fn embed(&self, t: &mut Tape, e: Var, last: &[usize]) -> Option<Var> {
        let s = t.shape(e);
        let (b, steps) = (s.dim(0), s.dim(1));
        let stack = |t: &mut Tape, x: Var, layers: &[Gru]| {
            layers.iter().fold(x, |h, g| g.forward(t, h, None))
        };
        // pool(x) = P x for a `[B, 1, T]` weighting P of each trajectory's steps.
        let pool = |t: &mut Tape, x: Var, weight: &dyn Fn(usize, usize) -> f32| {
            let p: Vec<f32> = (0..b * steps)
                .map(|i| weight(last[i / steps], i % steps))
                .collect();
            let p = t.input(&p, [b, 1, steps]);
            t.bmm(p, x, false, false)
        };
        let at_last = |l: usize, s: usize| if s == l { 1.0 } else { 0.0 };
        let forward = stack(t, e, &self.embedder);
        let pooled = match self.cfg.embedder {
            Embedder::None => return None,
            Embedder::Last => pool(t, forward, &at_last),
            Embedder::Mean => pool(t, forward, &|l, s| {
                if s <= l { 1.0 / (l + 1) as f32 } else { 0.0 }
            }),
            Embedder::Bidirectional => {
                // Each trajectory's real steps in reverse order (R e with R[s, l − s] = 1 for
                // s ≤ l), padding after them, so the backward stack also ends at step `last`.
                let mut r = vec![0.0; b * steps * steps];
                for (i, &l) in last.iter().enumerate() {
                    for s in 0..=l {
                        r[(i * steps + s) * steps + l - s] = 1.0;
                    }
                }
                let r = t.input(&r, [b, steps, steps]);
                let reversed = t.bmm(r, e, false, false);
                let backward = stack(t, reversed, &self.embedder_reverse);
                let f = pool(t, forward, &at_last);
                let bw = pool(t, backward, &at_last);
                t.concat(&[f, bw], 2)
            }
        };
        let ones = t.input(&vec![1.0; b * steps], [b, steps, 1]);
        Some(t.bmm(ones, pooled, false, false))
    }

    /// ê = e + up(z) · (down(z) · e) for `e [B, T, d]` and codes `z [B, T, n_z]`.
    pub fn control(&self, t: &mut Tape, e: Var, z: Var) -> Var {
        let s = t.shape(e);
        let (n, d, r) = (s.dim(0) * s.dim(1), self.width, self.cfg.rank);
        let h = self.dec_hidden.forward(t, z);
        let h = t.relu(h);
        let up = self.dec_up.forward(t, h);
        let up = t.reshape(up, [n, d, r]);
        let down = self.dec_down.forward(t, h);
        let down = t.reshape(down, [n, r, d]);
        let col = t.reshape(e, [n, d, 1]);
        let y = t.bmm(down, col, false, false);
        let u = t.bmm(up, y, false, false);
        let u = t.reshape(u, s);
        t.add(e, u)
    }

    /// β_t of each of `B` running episodes without a tape (internal RL): the switch on
    /// `e [B, d]`, `h [B, n_h]` (h_{t−1}) and `z [B, n_z]` (z_{t−1}), into `beta [B]`; 1 under
    /// forced switching, the noise-free Gumbel-sigmoid σ(logit / τ) with `meta.gumbel`.
    pub fn switch_rows(
        &self,
        store: &ParamStore,
        (e, h, z): (&[f32], &[f32], &[f32]),
        scratch: &mut RowScratch,
        beta: &mut [f32],
    ) {
        let c = &self.cfg;
        if c.forced_switch {
            beta.fill(1.0);
            return;
        }
        let (d, b) = (self.width, beta.len());
        let inp = &mut scratch.input;
        inp.clear();
        for i in 0..b {
            inp.extend_from_slice(&e[i * d..(i + 1) * d]);
            inp.extend_from_slice(&h[i * c.n_h..(i + 1) * c.n_h]);
            inp.extend_from_slice(&z[i * c.n_z..(i + 1) * c.n_z]);
        }
        scratch.hidden.resize(b * c.switch_hidden, 0.0);
        self.switch.rows(store, inp, &mut scratch.hidden, beta);
        let scale = if c.gumbel {
            1.0 / c.gumbel_temperature as f32
        } else {
            1.0
        };
        beta.iter_mut()
            .for_each(|x| *x = crate::tensor::Unary::Sigmoid.apply(*x * scale));
    }

    /// The history GRU's step without a tape: `h ← GRU(e, h)` for `B` rows.
    pub fn history_rows(&self, store: &ParamStore, h: &mut [f32], e: &[f32]) {
        crate::tensor::infer::gru_step(h, e, &self.history.refs(store));
    }

    /// The decoder's controller factors of codes `z [B, n_z]` without a tape: `up [B, d·r]`
    /// (row-major `[d, r]` per code) and `down [B, r·d]` (`[r, d]`).
    pub fn decode_rows(
        &self,
        store: &ParamStore,
        z: &[f32],
        scratch: &mut RowScratch,
        up: &mut [f32],
        down: &mut [f32],
    ) {
        let b = z.len() / self.cfg.n_z;
        let h = &mut scratch.hidden;
        h.resize(b * self.cfg.decoder_hidden, 0.0);
        self.dec_hidden.rows(store, z, h);
        crate::tensor::infer::unary_inplace(h, crate::tensor::Unary::Relu);
        self.dec_up.rows(store, h, up);
        self.dec_down.rows(store, h, down);
    }

    /// `e ← e + up · (down · e)` for each row of `e [B, d]` with its factors from
    /// [`Metacontroller::decode_rows`] (Eq. 11).
    pub fn control_rows(&self, up: &[f32], down: &[f32], scratch: &mut RowScratch, e: &mut [f32]) {
        let (d, r) = (self.width, self.cfg.rank);
        let y = &mut scratch.hidden;
        y.resize(r, 0.0);
        for (i, row) in e.chunks_mut(d).enumerate() {
            let (up, down) = (
                &up[i * d * r..(i + 1) * d * r],
                &down[i * r * d..(i + 1) * r * d],
            );
            for (k, yk) in y.iter_mut().enumerate() {
                *yk = crate::tensor::vecmath::dot(&down[k * d..(k + 1) * d], row);
            }
            for (j, x) in row.iter_mut().enumerate() {
                *x += crate::tensor::vecmath::dot(&up[j * r..(j + 1) * r], y);
            }
        }
    }

    /// The dense controller matrix U = up(z) · down(z) `[d, d]` of one code (for checks and analysis).
    pub fn dense_u(&self, store: &ParamStore, z: &[f32]) -> Vec<f32> {
        let mut t = Tape::new(store);
        t.set_grad_enabled(false);
        let zv = t.input(z, [1, self.cfg.n_z]);
        let h = self.dec_hidden.forward(&mut t, zv);
        let h = t.relu(h);
        let up = self.dec_up.forward(&mut t, h);
        let down = self.dec_down.forward(&mut t, h);
        let up = t.reshape(up, [1, self.width, self.cfg.rank]);
        let down = t.reshape(down, [1, self.cfg.rank, self.width]);
        let u = t.bmm(up, down, false, false);
        t.value(u).to_vec()
    }
}
