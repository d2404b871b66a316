//! Reductions and `exp`, `sigmoid`, `tanh` written so that LLVM vectorises them: eight
//! independent accumulators instead of one sequential f32 chain, and an inlined polynomial `exp`
//! instead of a libm call per element (the attention softmax spent most of its time in scalar
//! `expf`, the GRU gates 40% of a metacontroller step in scalar `tanhf`).

/// Σ f(x), with eight partial sums.
#[inline(always)]
fn sum_by(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let c = x.chunks_exact(8);
    let tail: f32 = c.remainder().iter().map(|&v| f(v)).sum();
    for v in c {
        for k in 0..8 {
            acc[k] += f(v[k]);
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Σ x, with eight partial sums.
#[inline]
pub fn sum(x: &[f32]) -> f32 {
    sum_by(x, |v| v)
}

/// Σ a ⊙ b, with eight partial sums.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Replaces each x by e^{x − m} and returns their sum (eight partial sums, combined as in
/// [`sum`]): one pass where a softmax would otherwise make two.
#[inline]
pub fn exp_shifted_sum(x: &mut [f32], m: f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut c = x.chunks_exact_mut(8);
    for v in &mut c {
        for k in 0..8 {
            v[k] = exp(v[k] - m);
            acc[k] += v[k];
        }
    }
    let tail: f32 = c
        .into_remainder()
        .iter_mut()
        .map(|v| {
            *v = exp(*v - m);
            *v
        })
        .sum();
    acc.iter().sum::<f32>() + tail
}

/// Σ (x − m)², with eight partial sums.
#[inline]
pub fn sq_dev(x: &[f32], m: f32) -> f32 {
    sum_by(x, |v| (v - m) * (v - m))
}

/// Splits the element range `o..o + len` of a tensor into runs that stay inside one repeat of a
/// broadcast operand of length `nb`: calls `f(offset in the range, offset in the operand, run)`,
/// so elementwise loops over a broadcast operand are plain slice zips (no per-element `%`).
#[inline]
pub fn broadcast_runs(o: usize, len: usize, nb: usize, mut f: impl FnMut(usize, usize, usize)) {
    let mut done = 0;
    while done < len {
        let k = (o + done) % nb;
        let run = (nb - k).min(len - done);
        f(done, k, run);
        done += run;
    }
}

/// max x (−∞ for an empty slice).
#[inline]
pub fn max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let c = x.chunks_exact(8);
    let tail = c
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    for v in c {
        for k in 0..8 {
            acc[k] = if v[k] > acc[k] { v[k] } else { acc[k] };
        }
    }
    acc.iter().fold(tail, |m, &v| m.max(v))
}

/// eˣ to about 1 ulp for x in [−87, 88] (clamped outside): `2^k · p(r)` with
/// `k = round(x / ln 2)`, `r = x − k ln 2` (two-part ln 2), `p` the degree-6 Taylor polynomial
/// (|r| ≤ ln 2 / 2, truncation error < 1.2e-7 relative).
///
/// `k` is rounded by adding 1.5·2²³, which leaves the integer k (round to nearest even) in the
/// low mantissa bits; reading it from the bits keeps the loop in vector registers, where an
/// `f32 as i32` cast (saturating) is done one lane at a time.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + ROUND;
    let k = shifted - ROUND;
    let ki = shifted.to_bits().wrapping_sub(ROUND.to_bits()) as i32; // k, exactly
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((ki + 127) as u32) << 23)
}

/// σ(x) = 1 / (1 + e^{−x}) on the polynomial [`exp`]; relative error below 5e-7 (for x < −88,
/// where `exp` clamps, it returns ≈ 6e-39 instead of the true, smaller value).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x = sign(x) · (1 − e^{−2|x|}) / (1 + e^{−2|x|}) on the polynomial [`exp`], and the Taylor
/// series x − x³/3 + 2x⁵/15 − 17x⁷/315 for |x| < 1/8, where 1 − e^{−2|x|} would cancel; relative
/// error below 5e-7.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let e = exp(-2.0 * a);
    let far = ((1.0 - e) / (1.0 + e)).copysign(x);
    let x2 = x * x;
    let near = x * (1.0 + x2 * (-1.0 / 3.0 + x2 * (2.0 / 15.0 + x2 * (-17.0 / 315.0))));
    if a < 0.125 { near } else { far }
}

#[cfg(test)]
mod tests {
    #[test]
    fn exp_matches_libm() {
        let mut worst = 0.0f32;
        for i in -8700..=8800 {
            let x = i as f32 * 0.01;
            let (a, b) = (super::exp(x), x.exp());
            worst = worst.max((a - b).abs() / b);
        }
        assert!(worst < 5e-7, "relative error {worst}");
    }

    #[test]
    fn sigmoid_and_tanh_match_libm() {
        let (mut ws, mut wt) = (0.0f32, 0.0f32);
        for i in -4000..=4000 {
            let x = i as f32 * 0.005 + 1e-4;
            let s = 1.0 / (1.0 + (-x as f64).exp());
            ws = ws.max(((super::sigmoid(x) as f64 - s) / s).abs() as f32);
            let t = (x as f64).tanh();
            wt = wt.max(((super::tanh(x) as f64 - t) / t).abs() as f32);
        }
        assert!(ws < 5e-7, "sigmoid relative error {ws}");
        assert!(wt < 5e-7, "tanh relative error {wt}");
        assert_eq!(super::tanh(0.0), 0.0);
        assert_eq!(super::tanh(50.0), 1.0);
        assert_eq!(super::tanh(-50.0), -1.0);
    }

    #[test]
    fn reductions_match_sequential_sums() {
        let x: Vec<f32> = (0..37).map(|i| (i as f32 * 0.37).sin()).collect();
        let y: Vec<f32> = (0..37).map(|i| (i as f32 * 0.11).cos()).collect();
        assert!((super::sum(&x) - x.iter().sum::<f32>()).abs() < 1e-5);
        assert!(
            (super::dot(&x, &y) - x.iter().zip(&y).map(|(a, b)| a * b).sum::<f32>()).abs() < 1e-5
        );
        assert_eq!(
            super::max(&x),
            x.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v))
        );
    }
}
