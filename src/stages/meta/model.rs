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
use crate::data::batch::pick_rows;
use crate::nn::{Gru, Linear, Mlp};
use crate::tensor::{Init, ParamError, ParamStore, Tape, Var};
use rand::Rng;

/// The metacontroller's parameters (names under `meta.`, in the base model's store): the
/// non-causal inference side (sequence embedder, encoder) and the causal [`Steering`] that
/// internal RL keeps.
#[derive(Clone, Debug)]
pub struct Metacontroller {
    pub cfg: MetaConfig,
    /// Residual width n_e.
    pub width: usize,
    /// The embedder's forward GRU stack (empty for `none`) and, when bidirectional, its backward one.
    embedder: Vec<Gru>,
    embedder_reverse: Vec<Gru>,
    encoder: Mlp,
    /// The history GRU, the switching unit and the decoder.
    pub steer: Steering,
}

/// The sizes and switching rule of a [`Steering`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SteeringSpec {
    /// Controlled layer l (after block l; 0 = the embedding).
    pub layer: usize,
    /// Residual width n_e.
    pub width: usize,
    pub n_z: usize,
    /// History GRU size n_h.
    pub n_h: usize,
    /// Rank r of U.
    pub rank: usize,
    pub switch_hidden: usize,
    pub decoder_hidden: usize,
    /// β ≡ 1 (App. C.4.1).
    pub forced: bool,
    /// Some(τ): the switch is a Gumbel-sigmoid, used noise-free as σ(logit / τ) (App. C.6).
    pub temperature: Option<f32>,
}

impl SteeringSpec {
    /// The steering of a metacontroller configured by `cfg` on a residual of width `width`.
    pub fn of_meta(cfg: &MetaConfig, width: usize) -> SteeringSpec {
        SteeringSpec {
            layer: cfg.layer,
            width,
            n_z: cfg.n_z,
            n_h: cfg.n_h,
            rank: cfg.rank,
            switch_hidden: cfg.switch_hidden,
            decoder_hidden: cfg.decoder_hidden,
            forced: cfg.forced_switch,
            temperature: cfg.gumbel.then_some(cfg.gumbel_temperature as f32),
        }
    }
}

/// The causal half of a controller of the residual stream, which internal RL makes part of its
/// environment (docs/paper.md, "Internal RL"): the history GRU h_t = GRU(e_t, h_{t−1}) (Eq. 12),
/// the switching unit β_t = σ(f_switch(e_t, h_{t−1}, z_{t−1})) (Eq. 16) and the hypernetwork
/// decoder z → U = up(z) · down(z) (Eq. 18). The metacontroller and CompILE each train one.
#[derive(Clone, Debug)]
pub struct Steering {
    pub spec: SteeringSpec,
    history: Gru,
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

    /// The noise of the sequences `rows` of a batch `from` steps long, cut to their first `to`
    /// steps (what [`crate::data::batch::SeqBatch::gather`] does to the batch).
    pub fn gather(&self, rows: &[usize], from: usize, to: usize) -> Noise {
        let n_z = self.eps.len() / (self.logistic.len().max(1));
        Noise {
            eps: pick_rows(&self.eps, rows, from, to, n_z),
            logistic: pick_rows(&self.logistic, rows, from, to, 1),
        }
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

impl Steering {
    /// Registers the history GRU `PREFIX.history` (e_t → h_t).
    pub fn history_unit(
        store: &mut ParamStore,
        prefix: &str,
        s: &SteeringSpec,
        rng: &mut impl Rng,
    ) -> Result<Gru, ParamError> {
        Gru::new(store, &format!("{prefix}.history"), s.width, s.n_h, rng)
    }

    /// Registers the switching unit's MLP `PREFIX.switch` on (e_t, h_{t−1}, z_{t−1}).
    pub fn switch_unit(
        store: &mut ParamStore,
        prefix: &str,
        s: &SteeringSpec,
        rng: &mut impl Rng,
    ) -> Result<Mlp, ParamError> {
        Mlp::relu(
            store,
            &format!("{prefix}.switch"),
            [s.width + s.n_h + s.n_z, s.switch_hidden, 1],
            [Init::fan_in(1.0), Init::fan_in(0.1)],
            rng,
        )
    }

    /// Registers the decoder `PREFIX.decoder.{hidden, up, down}` and joins it to the units made
    /// by [`Steering::history_unit`] and [`Steering::switch_unit`] (separate, so that each owner
    /// keeps its own order of initialisation). `up` starts at zero: U = 0, the unmodified base.
    pub fn assemble(
        store: &mut ParamStore,
        prefix: &str,
        spec: SteeringSpec,
        (history, switch): (Gru, Mlp),
        rng: &mut impl Rng,
    ) -> Result<Steering, ParamError> {
        let (d, s) = (spec.width, &spec);
        let name = |part: &str| format!("{prefix}.decoder.{part}");
        Ok(Steering {
            history,
            switch,
            dec_hidden: Linear::new(
                store,
                &name("hidden"),
                [s.decoder_hidden, s.n_z],
                Init::fan_in(1.0),
                rng,
            )?,
            dec_up: Linear::new(
                store,
                &name("up"),
                [d * s.rank, s.decoder_hidden],
                Init::Constant(0.0),
                rng,
            )?,
            dec_down: Linear::new(
                store,
                &name("down"),
                [s.rank * d, s.decoder_hidden],
                Init::fan_in(1.0),
                rng,
            )?,
            spec,
        })
    }

    /// h_{t−1} of every step of `e [B, T, d]`: the history GRU's states shifted by one step,
    /// zeros first, `[B, T, n_h]`.
    pub fn history_prev(&self, t: &mut Tape, e: Var) -> Var {
        let s = t.shape(e);
        let (b, steps, n_h) = (s.dim(0), s.dim(1), self.spec.n_h);
        let h = self.history.forward(t, e, None);
        let zeros = t.input(&vec![0.0; b * n_h], [b, 1, n_h]);
        if steps > 1 {
            let head = t.slice(h, 1, 0, steps - 1);
            t.concat(&[zeros, head], 1)
        } else {
            zeros
        }
    }

    /// The switch logit `[.., 1]` on `e_t [.., d]`, `h_{t−1} [.., n_h]` and `z_{t−1} [.., n_z]`.
    pub fn switch_logit(&self, t: &mut Tape, e: Var, h_prev: Var, z_prev: Var) -> Var {
        let last = t.shape(e).rank() - 1;
        let x = t.concat(&[e, h_prev, z_prev], last);
        self.switch.forward(t, x)
    }

    /// ê = e + U(z) e for `e [B, T, d]` and per-step codes `z [B, T, n_z]`.
    pub fn control(&self, t: &mut Tape, e: Var, z: Var) -> Var {
        let s = t.shape(e);
        let (n, d) = (s.dim(0) * s.dim(1), self.spec.width);
        let (up, down) = self.factors(t, z, n);
        let col = t.reshape(e, [n, d, 1]);
        let y = t.bmm(down, col, false, false);
        let u = t.bmm(up, y, false, false);
        let u = t.reshape(u, s);
        t.add(e, u)
    }

    /// ê = e + U(z_b) e for `e [B, T, d]` and one code per sequence, `z [B, n_z]`: the factors
    /// are decoded once per sequence, not per step.
    pub fn control_constant(&self, t: &mut Tape, e: Var, z: Var) -> Var {
        let b = t.shape(e).dim(0);
        let (up, down) = self.factors(t, z, b);
        let y = t.bmm(e, down, false, true);
        let u = t.bmm(y, up, false, true);
        t.add(e, u)
    }

    /// The factors `up [N, d, r]` and `down [N, r, d]` of `N` codes (`z` of any shape `[.., n_z]`).
    fn factors(&self, t: &mut Tape, z: Var, n: usize) -> (Var, Var) {
        let (d, r) = (self.spec.width, self.spec.rank);
        let h = self.dec_hidden.forward(t, z);
        let h = t.relu(h);
        let up = self.dec_up.forward(t, h);
        let up = t.reshape(up, [n, d, r]);
        let down = self.dec_down.forward(t, h);
        (up, t.reshape(down, [n, r, d]))
    }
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
        let spec = SteeringSpec::of_meta(c, width);
        // Registration order (embedder, history, encoder, switch, decoder) fixes the draws of
        // the initialisation.
        let history = Steering::history_unit(store, "meta", &spec, rng)?;
        let encoder = Mlp::relu(
            store,
            "meta.encoder",
            [d + c.n_h + n_s, c.encoder_hidden, 2 * c.n_z],
            [Init::fan_in(1.0), Init::fan_in(0.1)],
            rng,
        )?;
        let switch = Steering::switch_unit(store, "meta", &spec, rng)?;
        let steer = Steering::assemble(store, "meta", spec, (history, switch), rng)?;
        Ok(Metacontroller {
            embedder,
            embedder_reverse,
            encoder,
            steer,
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
        let h_prev = self.steer.history_prev(t, e);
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
                let mut logit = self.steer.switch_logit(t, et, ht, z_prev);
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
        let e_hat = self.steer.control(t, e, z);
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
}

impl Steering {
    /// β_t of each of `B` running episodes without a tape (internal RL): the switch on
    /// `e [B, d]`, `h [B, n_h]` (h_{t−1}) and `z [B, n_z]` (z_{t−1}), into `beta [B]`; 1 under
    /// forced switching, the noise-free Gumbel-sigmoid σ(logit / τ) with a temperature.
    pub fn switch_rows(
        &self,
        store: &ParamStore,
        (e, h, z): (&[f32], &[f32], &[f32]),
        scratch: &mut RowScratch,
        beta: &mut [f32],
    ) {
        let c = &self.spec;
        if c.forced {
            beta.fill(1.0);
            return;
        }
        let (d, b) = (c.width, beta.len());
        let inp = &mut scratch.input;
        inp.clear();
        for i in 0..b {
            inp.extend_from_slice(&e[i * d..(i + 1) * d]);
            inp.extend_from_slice(&h[i * c.n_h..(i + 1) * c.n_h]);
            inp.extend_from_slice(&z[i * c.n_z..(i + 1) * c.n_z]);
        }
        scratch.hidden.resize(b * c.switch_hidden, 0.0);
        self.switch.rows(store, inp, &mut scratch.hidden, beta);
        let scale = c.temperature.map_or(1.0, |tau| 1.0 / tau);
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
        let b = z.len() / self.spec.n_z;
        let h = &mut scratch.hidden;
        h.resize(b * self.spec.decoder_hidden, 0.0);
        self.dec_hidden.rows(store, z, h);
        crate::tensor::infer::unary_inplace(h, crate::tensor::Unary::Relu);
        self.dec_up.rows(store, h, up);
        self.dec_down.rows(store, h, down);
    }

    /// `e ← e + up · (down · e)` for each row of `e [B, d]` with its factors from
    /// [`Steering::decode_rows`] (Eq. 11).
    pub fn control_rows(&self, up: &[f32], down: &[f32], scratch: &mut RowScratch, e: &mut [f32]) {
        let (d, r) = (self.spec.width, self.spec.rank);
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
        let zv = t.input(z, [1, self.spec.n_z]);
        let (up, down) = self.factors(&mut t, zv, 1);
        let u = t.bmm(up, down, false, false);
        t.value(u).to_vec()
    }
}
