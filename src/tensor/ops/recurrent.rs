//! Recurrences over a sequence, fused: the GRU (PyTorch's gate layout) and the diagonal linear
//! scan `h_t = a_t ⊙ h_{t−1} + x_t` (Hawk's RG-LRU and the SSM embedders are built on it).
//!
//! GRU, gates `(r, z, n)` stacked in `weight_ih [3H, I]`, `weight_hh [3H, H]`:
//! `r = σ(Gi_r + Gh_r)`, `z = σ(Gi_z + Gh_z)`, `n = tanh(Gi_n + r ⊙ Gh_n)`,
//! `h' = (1 − z) ⊙ n + z ⊙ h` with `Gi = x·W_ihᵀ + b_ih` (one GEMM for all steps) and
//! `Gh = h·W_hhᵀ + b_hh`. Backward through time: `dn = dh'(1 − z)`, `dz = dh'(h − n)`,
//! `dGi_n = dn(1 − n²)`, `dGh_n = r·dGi_n`, `dr = Gh_n·dGi_n`, then through the sigmoids;
//! `dh = dh'·z + dGh·W_hh`; the weight gradients are one GEMM each over all steps.
//!
//! Scan backward: `γ_t = dh_t + a_{t+1} ⊙ γ_{t+1}`, `dx_t = γ_t`, `da_t = γ_t ⊙ h_{t−1}`,
//! `dh_0 = a_1 ⊙ γ_1`.

use crate::tensor::gemm::{add_col_sums, gemm, view, view_mut};
use crate::tensor::ops::linear::linear_forward;
use crate::tensor::pool::Buf;
use crate::tensor::shape::Shape;
use crate::tensor::tape::{Op, Slots, Tape, Vals, Var};
use crate::tensor::vecmath::{sigmoid, tanh};

/// The four parameters of a GRU layer on a tape.
#[derive(Clone, Copy, Debug)]
pub struct GruWeights {
    /// `weight_ih [3H, I]`.
    pub wih: Var,
    /// `weight_hh [3H, H]`.
    pub whh: Var,
    /// `bias_ih [3H]`.
    pub bih: Var,
    /// `bias_hh [3H]`.
    pub bhh: Var,
}

/// The GRU parameter values, for the tape-free path.
#[derive(Clone, Copy, Debug)]
pub struct GruRefs<'a> {
    /// `weight_ih [3H, I]`.
    pub wih: &'a [f32],
    /// `weight_hh [3H, H]`.
    pub whh: &'a [f32],
    /// `bias_ih [3H]`.
    pub bih: &'a [f32],
    /// `bias_hh [3H]`.
    pub bhh: &'a [f32],
}

impl GruRefs<'_> {
    fn hidden(&self) -> usize {
        self.bhh.len() / 3
    }
}

/// Combines one row's gate pre-activations into the new state `hout` from `hprev`, keeping
/// `(r, z, n, Gh_n)` in `saved [4H]` for backward. Straight-line slices with the polynomial
/// sigmoid/tanh, so the loop vectorises.
fn gru_gates(gi: &[f32], gh: &[f32], hprev: &[f32], hout: &mut [f32], saved: &mut [f32]) {
    let h = hout.len();
    let (gi_r, gi_z, gi_n) = (&gi[..h], &gi[h..2 * h], &gi[2 * h..3 * h]);
    let (gh_r, gh_z, gh_n) = (&gh[..h], &gh[h..2 * h], &gh[2 * h..3 * h]);
    let (sr, rest) = saved[..4 * h].split_at_mut(h);
    let (sz, rest) = rest.split_at_mut(h);
    let (sn, sg) = rest.split_at_mut(h);
    let hprev = &hprev[..h];
    for j in 0..h {
        let r = sigmoid(gi_r[j] + gh_r[j]);
        let z = sigmoid(gi_z[j] + gh_z[j]);
        let n = tanh(gi_n[j] + r * gh_n[j]);
        hout[j] = (1.0 - z) * n + z * hprev[j];
        sr[j] = r;
        sz[j] = z;
        sn[j] = n;
        sg[j] = gh_n[j];
    }
}

/// `gh[B, 3H] = h·W_hhᵀ + b_hh` for `B` state rows `stride` apart (`None`: a zero state).
fn hidden_gates(gh: &mut [f32], h: Option<(&[f32], usize)>, w: &GruRefs, rows: usize) {
    let hd = w.hidden();
    gh.chunks_mut(3 * hd).for_each(|r| r.copy_from_slice(w.bhh));
    if let Some((hs, stride)) = h {
        gemm(
            view_mut(gh, rows, 3 * hd, 3 * hd),
            true,
            view(hs, rows, hd, stride),
            view(w.whh, 3 * hd, hd, hd).transpose(),
            1.0,
        );
    }
}

/// One GRU step for `B` rows in place: `h ← GRU(x, h)` (`x: [B, I]`, `h: [B, H]`).
pub fn gru_step(h: &mut [f32], x: &[f32], w: &GruRefs) {
    let hd = w.hidden();
    let rows = h.len() / hd;
    let mut gi = Buf::scratch(rows * 3 * hd);
    let mut gh = Buf::scratch(rows * 3 * hd);
    linear_forward(&mut gi, x, w.wih, Some(w.bih), rows, x.len() / rows, 3 * hd);
    hidden_gates(&mut gh, Some((h, hd)), w, rows);
    let (mut hn, mut unused) = (Buf::scratch(hd), Buf::scratch(4 * hd));
    for b in 0..rows {
        let (g1, g2) = (
            &gi[b * 3 * hd..(b + 1) * 3 * hd],
            &gh[b * 3 * hd..(b + 1) * 3 * hd],
        );
        gru_gates(g1, g2, &h[b * hd..(b + 1) * hd], &mut hn, &mut unused);
        h[b * hd..(b + 1) * hd].copy_from_slice(&hn);
    }
}

/// A GRU over `x [B, T, I]` from `h0 [B, H]` (zeros if `None`): writes all states `out [B, T, H]`
/// and the saved gates `gates [B, T, 4H]`.
fn gru_forward(
    out: &mut [f32],
    gates: &mut [f32],
    x: &[f32],
    h0: Option<&[f32]>,
    w: &GruRefs,
    b: usize,
    t: usize,
) {
    let hd = w.hidden();
    let i = x.len() / (b * t);
    let mut gi = Buf::scratch(b * t * 3 * hd);
    linear_forward(&mut gi, x, w.wih, Some(w.bih), b * t, i, 3 * hd);
    let mut gh = Buf::scratch(b * 3 * hd);
    let zeros = Buf::zeros(hd);
    for step in 0..t {
        if step == 0 {
            hidden_gates(&mut gh, h0.map(|h| (h, hd)), w, b);
        } else {
            hidden_gates(&mut gh, Some((&out[(step - 1) * hd..], t * hd)), w, b);
        }
        for bi in 0..b {
            let row = bi * t + step;
            let (prev, cur) = out.split_at_mut(row * hd);
            let hprev = match (step, h0) {
                (0, Some(h)) => &h[bi * hd..(bi + 1) * hd],
                (0, None) => &zeros[..],
                _ => &prev[(row - 1) * hd..row * hd],
            };
            let saved = &mut gates[row * 4 * hd..(row + 1) * 4 * hd];
            gru_gates(
                &gi[row * 3 * hd..(row + 1) * 3 * hd],
                &gh[bi * 3 * hd..(bi + 1) * 3 * hd],
                hprev,
                &mut cur[..hd],
                saved,
            );
        }
    }
}

impl Tape<'_> {
    /// A GRU layer over `x [B, T, I]` from `h0 [B, H]` (zeros if `None`); returns every state
    /// `[B, T, H]` (the last one is `slice(.., 1, T − 1, 1)`).
    pub fn gru(&mut self, x: Var, h0: Option<Var>, w: GruWeights) -> Var {
        let xs = self.shape(x);
        let hd = self.shape(w.bhh).numel() / 3;
        assert!(xs.rank() == 3, "gru: x must be [B, T, I], got {xs:?}");
        let (b, t, i) = (xs.dim(0), xs.dim(1), xs.dim(2));
        assert!(
            self.shape(w.wih).dims() == [3 * hd, i] && self.shape(w.whh).dims() == [3 * hd, hd],
            "gru: weight shapes"
        );
        if let Some(h0) = h0 {
            assert_eq!(self.shape(h0).dims(), &[b, hd], "gru: h0 shape");
        }
        let mut out = Buf::scratch(b * t * hd);
        let mut gates = Buf::scratch(b * t * 4 * hd);
        let vals = self.vals();
        let refs = GruRefs {
            wih: vals.get(w.wih),
            whh: vals.get(w.whh),
            bih: vals.get(w.bih),
            bhh: vals.get(w.bhh),
        };
        gru_forward(
            &mut out,
            &mut gates,
            vals.get(x),
            h0.map(|h| vals.get(h)),
            &refs,
            b,
            t,
        );
        let inputs = [x, w.wih, w.whh, w.bih, w.bhh, h0.unwrap_or(x)];
        self.push(
            out,
            Shape::new(&[b, t, hd]),
            &inputs,
            Op::Gru { x, h0, w, gates },
        )
    }

    /// The diagonal linear recurrence `h_t = a_t ⊙ h_{t−1} + x_t` over `a, x: [B, T, D]` from
    /// `h0 [B, D]` (zeros if `None`); returns every `h_t`, `[B, T, D]`.
    pub fn scan(&mut self, a: Var, x: Var, h0: Option<Var>) -> Var {
        let s = self.shape(x);
        assert!(
            s.rank() == 3 && self.shape(a) == s,
            "scan: a {:?} and x {s:?} must both be [B, T, D]",
            self.shape(a)
        );
        let (b, t, d) = (s.dim(0), s.dim(1), s.dim(2));
        if let Some(h0) = h0 {
            assert_eq!(self.shape(h0).dims(), &[b, d], "scan: h0 shape");
        }
        let mut out = Buf::scratch(s.numel());
        let vals = self.vals();
        let (av, xv) = (vals.get(a), vals.get(x));
        for bi in 0..b {
            let mut prev: Option<&[f32]> = h0.map(|h| &vals.get(h)[bi * d..(bi + 1) * d]);
            let (ob, ab, xb) = (
                &mut out[bi * t * d..(bi + 1) * t * d],
                &av[bi * t * d..],
                &xv[bi * t * d..],
            );
            for step in 0..t {
                let (done, cur) = ob.split_at_mut(step * d);
                let hp = if step == 0 {
                    prev.take()
                } else {
                    Some(&done[(step - 1) * d..])
                };
                scan_row(
                    &mut cur[..d],
                    &ab[step * d..(step + 1) * d],
                    &xb[step * d..(step + 1) * d],
                    hp,
                );
            }
        }
        self.push(out, s, &[a, x, h0.unwrap_or(x)], Op::Scan { a, x, h0 })
    }
}

/// `h = a ⊙ h_prev + x` for one row (`h_prev = None`: zero).
fn scan_row(h: &mut [f32], a: &[f32], x: &[f32], hprev: Option<&[f32]>) {
    match hprev {
        Some(p) => (0..h.len()).for_each(|j| h[j] = a[j] * p[j] + x[j]),
        None => h.copy_from_slice(x),
    }
}

/// One scan step in place for any number of rows: `h ← a ⊙ h + x`.
pub fn scan_step(h: &mut [f32], a: &[f32], x: &[f32]) {
    for j in 0..h.len() {
        h[j] = a[j] * h[j] + x[j];
    }
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn gru_backward(
    g: &[f32],
    out: &[f32],
    x: Var,
    h0: Option<Var>,
    w: &GruWeights,
    gates: &[f32],
    v: &Vals,
    s: &mut Slots,
) {
    let xs = s.shape(x);
    let (b, t, i) = (xs.dim(0), xs.dim(1), xs.dim(2));
    let hd = s.shape(w.bhh).numel() / 3;
    let whh = v.get(w.whh);
    let h0v = h0.map(|h| v.get(h));
    let mut dgi = Buf::scratch(b * t * 3 * hd);
    let mut dgh = Buf::scratch(b * t * 3 * hd);
    let mut dh = Buf::zeros(b * hd);
    let hprev_of = |bi: usize, step: usize, j: usize| -> f32 {
        if step > 0 {
            out[(bi * t + step - 1) * hd + j]
        } else {
            h0v.map_or(0.0, |h| h[bi * hd + j])
        }
    };
    for step in (0..t).rev() {
        for bi in 0..b {
            let row = bi * t + step;
            let sv = &gates[row * 4 * hd..(row + 1) * 4 * hd];
            let (gi_r, gh_r) = (
                &mut dgi[row * 3 * hd..(row + 1) * 3 * hd],
                &mut dgh[row * 3 * hd..(row + 1) * 3 * hd],
            );
            for j in 0..hd {
                let (r, z, n, ghn) = (sv[j], sv[hd + j], sv[2 * hd + j], sv[3 * hd + j]);
                let dht = g[row * hd + j] + dh[bi * hd + j];
                let hp = hprev_of(bi, step, j);
                let dan = dht * (1.0 - z) * (1.0 - n * n);
                let daz = dht * (hp - n) * z * (1.0 - z);
                let dar = dan * ghn * r * (1.0 - r);
                gi_r[j] = dar;
                gi_r[hd + j] = daz;
                gi_r[2 * hd + j] = dan;
                gh_r[j] = dar;
                gh_r[hd + j] = daz;
                gh_r[2 * hd + j] = dan * r;
                dh[bi * hd + j] = dht * z;
            }
        }
        gemm(
            view_mut(&mut dh, b, hd, hd),
            true,
            view(&dgh[step * 3 * hd..], b, 3 * hd, t * 3 * hd),
            view(whh, 3 * hd, hd, hd),
            1.0,
        );
    }
    if let Some(h0) = h0 {
        let mut d0 = s.take(h0);
        if let Some(d0) = d0.as_deref_mut() {
            crate::tensor::gemm::add_assign(d0, &dh);
        }
        s.put(h0, d0);
    }
    let n = b * t;
    let mut dx = s.take(x);
    if let Some(dx) = dx.as_deref_mut() {
        gemm(
            view_mut(dx, n, i, i),
            true,
            view(&dgi, n, 3 * hd, 3 * hd),
            view(v.get(w.wih), 3 * hd, i, i),
            1.0,
        );
    }
    s.put(x, dx);
    let mut dwih = s.take(w.wih);
    if let Some(dw) = dwih.as_deref_mut() {
        gemm(
            view_mut(dw, 3 * hd, i, i),
            true,
            view(&dgi, n, 3 * hd, 3 * hd).transpose(),
            view(v.get(x), n, i, i),
            1.0,
        );
    }
    s.put(w.wih, dwih);
    let mut dwhh = s.take(w.whh);
    if let Some(dw) = dwhh.as_deref_mut() {
        let mut hp = Buf::scratch(n * hd);
        for bi in 0..b {
            for step in 0..t {
                let row = bi * t + step;
                for j in 0..hd {
                    hp[row * hd + j] = hprev_of(bi, step, j);
                }
            }
        }
        gemm(
            view_mut(dw, 3 * hd, hd, hd),
            true,
            view(&dgh, n, 3 * hd, 3 * hd).transpose(),
            view(&hp, n, hd, hd),
            1.0,
        );
    }
    s.put(w.whh, dwhh);
    for (var, src) in [(w.bih, &dgi), (w.bhh, &dgh)] {
        let mut db = s.take(var);
        if let Some(db) = db.as_deref_mut() {
            add_col_sums(db, src, 3 * hd);
        }
        s.put(var, db);
    }
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn scan_backward(
    g: &[f32],
    out: &[f32],
    a: Var,
    x: Var,
    h0: Option<Var>,
    v: &Vals,
    s: &mut Slots,
) {
    let sh = s.shape(x);
    let (b, t, d) = (sh.dim(0), sh.dim(1), sh.dim(2));
    let av = v.get(a);
    let h0v = h0.map(|h| v.get(h));
    let (mut da, mut dx) = (s.take(a), s.take(x));
    let mut dh0 = h0.and_then(|h| s.take(h));
    let mut gamma = Buf::zeros(d);
    for bi in 0..b {
        gamma.fill(0.0);
        for step in (0..t).rev() {
            let row = (bi * t + step) * d;
            for j in 0..d {
                gamma[j] += g[row + j];
            }
            if let Some(dx) = dx.as_deref_mut() {
                for j in 0..d {
                    dx[row + j] += gamma[j];
                }
            }
            if let Some(da) = da.as_deref_mut() {
                for j in 0..d {
                    let hp = if step > 0 {
                        out[row - d + j]
                    } else {
                        h0v.map_or(0.0, |h| h[bi * d + j])
                    };
                    da[row + j] += gamma[j] * hp;
                }
            }
            for j in 0..d {
                gamma[j] *= av[row + j];
            }
        }
        if let Some(d0) = dh0.as_deref_mut() {
            for j in 0..d {
                d0[bi * d + j] += gamma[j];
            }
        }
    }
    s.put(a, da);
    s.put(x, dx);
    if let Some(h0) = h0 {
        s.put(h0, dh0);
    }
}
