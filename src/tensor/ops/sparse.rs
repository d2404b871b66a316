//! Linear layers over mostly-zero inputs. The grid's one-hot observations are 2,197 wide in the
//! egocentric encoding (637 in the paper's), 4 more with the previous action, and 2–6% non-zero,
//! which makes the embedding the widest product of the base model; a dense GEMM spends nearly
//! all of it multiplying zeros.
//!
//! Forward, row by row: `y[r] = Σ_{c : x[r,c] ≠ 0} x[r,c]·Wᵀ[c]`, with `Wᵀ [in, out]` copied
//! once per call so that each term is one contiguous row; the caller adds the bias after it, as
//! after the GEMM. Weight gradient over the same
//! non-zeros: `dWᵀ[c] += x[r,c]·dy[r]`, summed in fixed blocks of rows and the blocks in order,
//! so the sum does not depend on the thread count (docs/architecture.md, "Determinism"). The input
//! gradient `dy·W` is dense whatever `x` is, and stays a GEMM.
//!
//! The sums run in another order than the GEMM's, so the two agree to f32 rounding, not bit for
//! bit; and a zero is skipped, not multiplied, so a non-finite weight reaches only the rows
//! that use its column (a GEMM spreads `0·∞ = NaN` to every row).

use rayon::prelude::*;

use crate::tensor::pool::Buf;

/// Inputs no wider than this are hidden activations (the widest, the paper preset's MLP, is
/// 512), dense or ReLU-sparse: they are never scanned.
const MAX_HIDDEN: usize = 512;
/// Fewer rows keep the GEMM: copying `Wᵀ` would cost more than the products it saves.
const MIN_ROWS: usize = 32;
/// How many of the first rows decide the path (padding sits at the end of each sequence).
const PROBE_ROWS: usize = 64;
/// At most one entry in this many non-zero takes the sparse path.
const MAX_DENSITY: usize = 8;
/// Rows per partial sum of the weight gradient (fixed, so the sum is deterministic).
const BLOCK_ROWS: usize = 1024;
/// Rows per task of the forward pass.
const TASK_ROWS: usize = 32;

/// Whether `x [n, i]` takes the sparse products: `i > 512`, `n ≥ 32` and at most 1/8 of the
/// entries of its first rows non-zero.
pub fn is_sparse(x: &[f32], n: usize, i: usize) -> bool {
    if i <= MAX_HIDDEN || n < MIN_ROWS {
        return false;
    }
    let probe = &x[..n.min(PROBE_ROWS) * i];
    let nnz = probe.iter().filter(|v| **v != 0.0).count();
    MAX_DENSITY * nnz <= probe.len()
}

/// Calls `f(column, value)` for each non-zero of `row`, in column order; runs of eight zeros
/// are skipped with one (vectorised) test.
#[inline]
fn for_nonzeros(row: &[f32], mut f: impl FnMut(usize, f32)) {
    for (k, c) in row.chunks(8).enumerate() {
        if c.iter().fold(false, |any, v| any | (*v != 0.0)) {
            for (j, &v) in c.iter().enumerate() {
                if v != 0.0 {
                    f(8 * k + j, v);
                }
            }
        }
    }
}

/// `y += a·x`.
#[inline]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

/// `Wᵀ [i, o]` of a row-major `w [o, i]`.
fn transpose(w: &[f32], o: usize, i: usize) -> Buf {
    let mut t = Buf::scratch(o * i);
    for (r, row) in w.chunks_exact(i).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            t[c * o + r] = v;
        }
    }
    t
}

/// `y[n, o] = x[n, i]·w[o, i]ᵀ` over the non-zeros of `x`.
pub fn product(y: &mut [f32], x: &[f32], w: &[f32], n: usize, i: usize, o: usize) {
    let wt = transpose(w, o, i);
    let rows = |first: usize, out: &mut [f32]| {
        for (k, yr) in out.chunks_exact_mut(o).enumerate() {
            yr.fill(0.0);
            let r = first + k;
            for_nonzeros(&x[r * i..(r + 1) * i], |c, v| {
                axpy(yr, v, &wt[c * o..(c + 1) * o])
            });
        }
    };
    let y = &mut y[..n * o];
    if n <= TASK_ROWS || rayon::current_num_threads() == 1 {
        rows(0, y);
    } else {
        y.par_chunks_mut(TASK_ROWS * o)
            .enumerate()
            .for_each(|(t, out)| rows(t * TASK_ROWS, out));
    }
}

/// `dw[o, i] = dy[n, o]ᵀ·x[n, i]` over the non-zeros of `x`; `acc` adds it to `dw` instead.
pub fn weight_grad(dw: &mut [f32], acc: bool, dy: &[f32], x: &[f32], n: usize, i: usize, o: usize) {
    let block = |k: usize| {
        let mut part = Buf::zeros(i * o);
        for r in k * BLOCK_ROWS..((k + 1) * BLOCK_ROWS).min(n) {
            let g = &dy[r * o..(r + 1) * o];
            for_nonzeros(&x[r * i..(r + 1) * i], |c, v| {
                axpy(&mut part[c * o..(c + 1) * o], v, g)
            });
        }
        part
    };
    let blocks = n.div_ceil(BLOCK_ROWS);
    let parts: Vec<Buf> = if blocks < 2 || rayon::current_num_threads() == 1 {
        (0..blocks).map(block).collect()
    } else {
        (0..blocks).into_par_iter().map(block).collect()
    };
    // The blocks' sum, in block order, transposed into dw (row by row of dw, so its writes are
    // contiguous).
    for (r, row) in dw[..o * i].chunks_exact_mut(i).enumerate() {
        for (c, d) in row.iter_mut().enumerate() {
            let s = parts.iter().fold(0.0, |s, p| s + p[c * o + r]);
            *d = if acc { *d + s } else { s };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// One-hot-like rows: each of `i / 13` cells has at most one of 13 channels set.
    fn onehot_rows(n: usize, i: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        let mut x = vec![0.0; n * i];
        for r in 0..n {
            for cell in 0..i / 13 {
                if rng.random_bool(0.8) {
                    x[r * i + cell * 13 + rng.random_range(0..13)] = rng.random_range(0.5..2.0);
                }
            }
        }
        x
    }

    #[test]
    fn sparse_products_equal_the_products_written_out() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Widths around the blocks: rows past one gradient block, a ragged last task, and an
        // input width that is not a multiple of 8.
        for (n, i, o) in [(32, 520, 16), (37, 2201, 64), (1100, 637, 24)] {
            let x = onehot_rows(n, i, &mut rng);
            assert!(is_sparse(&x, n, i), "n {n} i {i}");
            let w: Vec<f32> = (0..o * i).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..o).map(|_| rng.random_range(-1.0..1.0)).collect();
            let dy: Vec<f32> = (0..n * o).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut y = vec![f32::NAN; n * o];
            // Through the layer's kernel, which adds the bias after the sparse product.
            crate::tensor::ops::linear::linear_forward(&mut y, &x, &w, Some(&b), n, i, o);
            for r in 0..n {
                for k in 0..o {
                    let want = f64::from(b[k])
                        + (0..i)
                            .map(|c| f64::from(x[r * i + c]) * f64::from(w[k * i + c]))
                            .sum::<f64>();
                    let got = f64::from(y[r * o + k]);
                    assert!((got - want).abs() < 1e-4, "y[{r},{k}] {got} vs {want}");
                }
            }
            let mut dw = vec![0.5; o * i];
            weight_grad(&mut dw, true, &dy, &x, n, i, o);
            let mut fresh = vec![f32::NAN; o * i];
            weight_grad(&mut fresh, false, &dy, &x, n, i, o);
            for k in 0..o {
                for c in 0..i {
                    let want: f64 = (0..n)
                        .map(|r| f64::from(dy[r * o + k]) * f64::from(x[r * i + c]))
                        .sum();
                    let (got, acc) = (fresh[k * i + c], dw[k * i + c]);
                    assert!(
                        (f64::from(got) - want).abs() < 1e-3,
                        "dw[{k},{c}] {got} vs {want}"
                    );
                    assert_eq!(acc, 0.5 + got, "accumulated dw[{k},{c}]");
                }
            }
        }
    }

    #[test]
    fn dense_or_narrow_inputs_keep_the_gemm() {
        let dense = vec![1.0; 40 * 600];
        assert!(!is_sparse(&dense, 40, 600));
        let hidden = vec![0.0; 40 * 512];
        assert!(!is_sparse(&hidden, 40, 512));
        let zeros = vec![0.0; 40 * 600];
        assert!(is_sparse(&zeros, 40, 600));
        assert!(
            !is_sparse(&zeros, 31, 600),
            "too few rows to pay for the transpose"
        );
    }

    #[test]
    fn the_weight_gradient_does_not_depend_on_the_thread_count() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (n, i, o) = (3000, 700, 8);
        let x = onehot_rows(n, i, &mut rng);
        let dy: Vec<f32> = (0..n * o).map(|_| rng.random_range(-1.0..1.0)).collect();
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut dw = vec![0.0; o * i];
            pool.install(|| weight_grad(&mut dw, false, &dy, &x, n, i, o));
            dw
        };
        assert_eq!(run(1), run(2));
    }
}
