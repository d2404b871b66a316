//! Losses and reductions.
//!
//! * Cross-entropy with masking: `L = Σ_i m_i·(lse(ℓ_i) − ℓ_{i,y_i}) / Σ_i m_i` over rows of
//!   logits `ℓ [N, C]` (mask `m ≥ 0`, all ones if absent; `L = 0` when every row is masked). Its
//!   gradient `m_i (softmax(ℓ_i) − e_{y_i}) / Σm` is formed in the forward pass and kept.
//! * Diagonal-Gaussian log-likelihood per row:
//!   `ln N(x; μ, diag e^{v}) = −½ Σ_d ((x−μ)² e^{−v} + v + ln 2π)`; backward
//!   `dx = −(x−μ)e^{−v}`, `dμ = (x−μ)e^{−v}`, `dv = −½(1 − (x−μ)² e^{−v})`. `v` (log-variance) may
//!   be one row `[D]` shared by every row (a learned, state-independent variance).
//! * Log-probability of a class per row: `ln softmax(ℓ_i)_{y_i} = ℓ_{i,y_i} − lse(ℓ_i)`, with
//!   `dℓ_{i,j} = g_i ([j = y_i] − softmax(ℓ_i)_j)` (the softmax is kept from the forward pass).
//!   Unlike the cross-entropy it returns every row, so a policy gradient can weight each one.
//! * Log-softmax per row: `y_{i,j} = ℓ_{i,j} − lse(ℓ_i)`, with `dℓ_{i,j} = g_{i,j} − e^{y_{i,j}} Σ_k g_{i,k}`
//!   (the softmax read back from the output). A logit of −10⁹ or less gets probability 0
//!   exactly, which is how a caller rules a class out.
//! * KL to the standard normal per row: `½ Σ_d (e^{v} + μ² − 1 − v)`; `dμ = μ`, `dv = ½(e^{v} − 1)`.
//! * Sum and mean of all elements.

use crate::tensor::gemm::par_chunks;
use crate::tensor::pool::Buf;
use crate::tensor::shape::Shape;
use crate::tensor::tape::{Op, Slots, Tape, Vals, Var};

const LN_2PI: f32 = 1.837_877_1;

impl Tape<'_> {
    /// Mean cross-entropy of `logits [.., C]` against class `targets` (one per row), rows weighted
    /// by `mask` (one weight per row; `None`: all 1). Returns a scalar.
    pub fn cross_entropy(&mut self, logits: Var, targets: &[u32], mask: Option<&[f32]>) -> Var {
        let s = self.shape(logits);
        let (n, c) = (s.rows(), s.last());
        assert_eq!(
            targets.len(),
            n,
            "cross_entropy: {n} rows, {} targets",
            targets.len()
        );
        if let Some(m) = mask {
            assert_eq!(
                m.len(),
                n,
                "cross_entropy: {n} rows, {} mask entries",
                m.len()
            );
        }
        let lv = self.value(logits);
        let weight = |i: usize| mask.map_or(1.0, |m| m[i]);
        let total: f32 = (0..n).map(weight).sum();
        let inv = if total > 0.0 { 1.0 / total } else { 0.0 };
        let mut dl = Buf::scratch(n * c);
        let mut loss = 0.0f64;
        for i in 0..n {
            let (row, drow) = (&lv[i * c..(i + 1) * c], &mut dl[i * c..(i + 1) * c]);
            let y = targets[i] as usize;
            assert!(
                y < c,
                "cross_entropy: target {y} of row {i} not below {c} classes"
            );
            let (max, sum) = exp_shifted(row, drow);
            let lse = max + sum.ln();
            let w = weight(i) * inv;
            loss += f64::from(w * (lse - row[y]));
            for d in drow.iter_mut() {
                *d *= w / sum;
            }
            drow[y] -= w;
        }
        let out = Buf::from_slice(&[loss as f32]);
        self.push(
            out,
            Shape::scalar(),
            &[logits],
            Op::CrossEntropy {
                logits,
                dlogits: dl,
            },
        )
    }

    /// Per-row log-likelihood `ln N(x; μ, diag e^{logvar})` of `x, mu [.., D]`, `logvar` of the
    /// same shape or `[D]`; returns `[..]` (the shape of `x` without its last dimension).
    pub fn gaussian_loglik(&mut self, x: Var, mu: Var, logvar: Var) -> Var {
        let s = self.shape(x);
        let (ls, d) = (self.shape(logvar), s.last());
        assert!(
            self.shape(mu) == s,
            "gaussian_loglik: mu {:?} vs x {s:?}",
            self.shape(mu)
        );
        assert!(
            ls == s || ls.dims() == [d],
            "gaussian_loglik: logvar {ls:?} vs x {s:?}"
        );
        let vals = self.vals();
        let (xv, mv, lvv) = (vals.get(x), vals.get(mu), vals.get(logvar));
        let mut out = Buf::scratch(s.rows());
        for (r, o) in out.iter_mut().enumerate() {
            let mut acc = 0.0;
            for j in r * d..(r + 1) * d {
                let lv = lvv[j % lvv.len()];
                let e = xv[j] - mv[j];
                acc += e * e * (-lv).exp() + lv + LN_2PI;
            }
            *o = -0.5 * acc;
        }
        let shape = Shape::new(&s.dims()[..s.rank() - 1]);
        self.push(
            out,
            shape,
            &[x, mu, logvar],
            Op::GaussLogLik { x, mu, logvar },
        )
    }

    /// Per-row `ln softmax(logits)_{target}` of `logits [.., C]`, one target per row; returns `[..]`.
    pub fn log_prob(&mut self, logits: Var, targets: &[u32]) -> Var {
        let s = self.shape(logits);
        let (n, c) = (s.rows(), s.last());
        assert_eq!(
            targets.len(),
            n,
            "log_prob: {n} rows, {} targets",
            targets.len()
        );
        let lv = self.value(logits);
        let mut probs = Buf::scratch(n * c);
        let mut out = Buf::scratch(n);
        for i in 0..n {
            let (row, p) = (&lv[i * c..(i + 1) * c], &mut probs[i * c..(i + 1) * c]);
            let y = targets[i] as usize;
            assert!(
                y < c,
                "log_prob: target {y} of row {i} not below {c} classes"
            );
            let (max, sum) = exp_shifted(row, p);
            p.iter_mut().for_each(|p| *p /= sum);
            out[i] = row[y] - max - sum.ln();
        }
        let shape = Shape::new(&s.dims()[..s.rank() - 1]);
        self.push(
            out,
            shape,
            &[logits],
            Op::LogProb {
                logits,
                targets: targets.to_vec(),
                probs,
            },
        )
    }

    /// `ln softmax` over the last dimension of `logits [.., C]`; returns the same shape.
    pub fn log_softmax(&mut self, logits: Var) -> Var {
        let s = self.shape(logits);
        let c = s.last();
        let lv = self.value(logits);
        let mut out = Buf::scratch(lv.len());
        for (row, o) in lv.chunks(c).zip(out.chunks_mut(c)) {
            let (max, sum) = exp_shifted(row, o);
            let lse = max + sum.ln();
            for (o, &x) in o.iter_mut().zip(row) {
                *o = x - lse;
            }
        }
        self.push(out, s, &[logits], Op::LogSoftmax { logits })
    }

    /// Per-row `KL(N(μ, diag e^{logvar}) ‖ N(0, I))` of `mu, logvar [.., D]`; returns `[..]`.
    pub fn kl_std_normal(&mut self, mu: Var, logvar: Var) -> Var {
        let s = self.shape(mu);
        assert!(
            self.shape(logvar) == s,
            "kl_std_normal: logvar {:?} vs mu {s:?}",
            self.shape(logvar)
        );
        let d = s.last();
        let vals = self.vals();
        let (mv, lvv) = (vals.get(mu), vals.get(logvar));
        let mut out = Buf::scratch(s.rows());
        for (r, o) in out.iter_mut().enumerate() {
            let mut acc = 0.0;
            for j in r * d..(r + 1) * d {
                acc += lvv[j].exp() + mv[j] * mv[j] - 1.0 - lvv[j];
            }
            *o = 0.5 * acc;
        }
        let shape = Shape::new(&s.dims()[..s.rank() - 1]);
        self.push(out, shape, &[mu, logvar], Op::KlStdNormal { mu, logvar })
    }

    /// Sum of all elements (a scalar).
    pub fn sum(&mut self, x: Var) -> Var {
        let total: f64 = self.value(x).iter().map(|&v| f64::from(v)).sum();
        self.push(
            Buf::from_slice(&[total as f32]),
            Shape::scalar(),
            &[x],
            Op::Sum { x },
        )
    }

    /// Mean of all elements (a scalar).
    pub fn mean(&mut self, x: Var) -> Var {
        let xv = self.value(x);
        let total: f64 = xv.iter().map(|&v| f64::from(v)).sum();
        let m = (total / xv.len().max(1) as f64) as f32;
        self.push(Buf::from_slice(&[m]), Shape::scalar(), &[x], Op::Mean { x })
    }
}

pub(crate) fn cross_entropy_backward(g: &[f32], logits: Var, dlogits: &[f32], s: &mut Slots) {
    let mut dl = s.take(logits);
    if let Some(dl) = dl.as_deref_mut() {
        let g = g[0];
        par_chunks(dl, |o, c| {
            for (d, x) in c.iter_mut().zip(&dlogits[o..]) {
                *d += g * x;
            }
        });
    }
    s.put(logits, dl);
}

pub(crate) fn gauss_loglik_backward(
    g: &[f32],
    x: Var,
    mu: Var,
    logvar: Var,
    v: &Vals,
    s: &mut Slots,
) {
    let (xv, mv, lvv) = (v.get(x), v.get(mu), v.get(logvar));
    let d = s.shape(x).last();
    let (mut dx, mut dm, mut dv) = (s.take(x), s.take(mu), s.take(logvar));
    for j in 0..xv.len() {
        let gr = g[j / d];
        let k = j % lvv.len();
        let e = xv[j] - mv[j];
        let w = e * (-lvv[k]).exp();
        if let Some(dx) = dx.as_deref_mut() {
            dx[j] -= gr * w;
        }
        if let Some(dm) = dm.as_deref_mut() {
            dm[j] += gr * w;
        }
        if let Some(dv) = dv.as_deref_mut() {
            dv[k] -= 0.5 * gr * (1.0 - e * w);
        }
    }
    s.put(x, dx);
    s.put(mu, dm);
    s.put(logvar, dv);
}

pub(crate) fn log_prob_backward(
    g: &[f32],
    logits: Var,
    targets: &[u32],
    probs: &[f32],
    s: &mut Slots,
) {
    let mut dl = s.take(logits);
    if let Some(dl) = dl.as_deref_mut() {
        let c = probs.len() / targets.len().max(1);
        for (i, &y) in targets.iter().enumerate() {
            let (d, p) = (&mut dl[i * c..(i + 1) * c], &probs[i * c..(i + 1) * c]);
            for (d, &p) in d.iter_mut().zip(p) {
                *d -= g[i] * p;
            }
            d[y as usize] += g[i];
        }
    }
    s.put(logits, dl);
}

pub(crate) fn log_softmax_backward(g: &[f32], y: &[f32], logits: Var, s: &mut Slots) {
    let mut dl = s.take(logits);
    if let Some(dl) = dl.as_deref_mut() {
        let c = s.shape(logits).last();
        for ((d, g), y) in dl.chunks_mut(c).zip(g.chunks(c)).zip(y.chunks(c)) {
            let total: f32 = g.iter().sum();
            for ((d, &g), &y) in d.iter_mut().zip(g).zip(y) {
                *d += g - y.exp() * total;
            }
        }
    }
    s.put(logits, dl);
}

pub(crate) fn kl_backward(g: &[f32], mu: Var, logvar: Var, v: &Vals, s: &mut Slots) {
    let (mv, lvv) = (v.get(mu), v.get(logvar));
    let d = s.shape(mu).last();
    let (mut dm, mut dv) = (s.take(mu), s.take(logvar));
    for j in 0..mv.len() {
        let gr = g[j / d];
        if let Some(dm) = dm.as_deref_mut() {
            dm[j] += gr * mv[j];
        }
        if let Some(dv) = dv.as_deref_mut() {
            dv[j] += 0.5 * gr * (lvv[j].exp() - 1.0);
        }
    }
    s.put(mu, dm);
    s.put(logvar, dv);
}

pub(crate) fn sum_backward(g: f32, x: Var, s: &mut Slots) {
    let mut dx = s.take(x);
    if let Some(dx) = dx.as_deref_mut() {
        dx.iter_mut().for_each(|d| *d += g);
    }
    s.put(x, dx);
}

pub(crate) fn mean_backward(g: f32, x: Var, s: &mut Slots) {
    let mut dx = s.take(x);
    if let Some(dx) = dx.as_deref_mut() {
        let gn = g / dx.len().max(1) as f32;
        dx.iter_mut().for_each(|d| *d += gn);
    }
    s.put(x, dx);
}

/// `out = exp(row − max row)`, returning (max row, Σ out): a softmax's numerator, stable.
fn exp_shifted(row: &[f32], out: &mut [f32]) -> (f32, f32) {
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let mut sum = 0.0;
    for (o, &v) in out.iter_mut().zip(row) {
        *o = (v - max).exp();
        sum += *o;
    }
    (max, sum)
}
