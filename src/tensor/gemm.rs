//! Matrix products on faer, with the parallelism chosen per call.
//!
//! Splitting a small product (an attention head's 64×16 GEMM) over threads costs far more than it
//! saves, while a large projection gains from every core. So a product runs sequentially below
//! [`PAR_MIN_FLOPS`] and small products are parallelised over batch or heads with rayon by the
//! callers instead. A threaded product is cut into blocks of output rows or columns, one per
//! thread, each a sequential faer product ([`gemm_with`]), so results are bit-identical whatever
//! the thread count.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Multiply-adds below which a product runs on one thread.
pub const PAR_MIN_FLOPS: usize = 1 << 21;

/// Element count below which an elementwise pass runs on one thread.
pub const PAR_MIN_ELEMS: usize = 1 << 15;

/// Fixed chunk of elementwise work; fixed (not per thread) so reductions are deterministic.
pub const CHUNK: usize = 1 << 13;

/// faer parallelism for an `m × k` by `k × n` product in the current rayon pool.
pub fn par_for(m: usize, n: usize, k: usize) -> Par {
    let threads = rayon::current_num_threads();
    if threads > 1 && m * n * k >= PAR_MIN_FLOPS {
        Par::rayon(threads)
    } else {
        Par::Seq
    }
}

/// Row-major view of `rows × cols` elements of `s`, consecutive rows `stride` apart.
pub fn view(s: &[f32], rows: usize, cols: usize, stride: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice_with_stride(s, rows, cols, stride)
}

/// Mutable row-major view of `rows × cols` elements of `s`, consecutive rows `stride` apart.
///
/// (faer 0.24.4's `from_row_major_slice_with_stride_mut` swaps the strides, so the view is built
/// from raw parts here.)
pub fn view_mut(s: &mut [f32], rows: usize, cols: usize, stride: usize) -> MatMut<'_, f32> {
    assert!(
        rows == 0 || cols == 0 || ((rows - 1) * stride + cols <= s.len() && cols <= stride),
        "view_mut: {rows}×{cols} with row stride {stride} exceeds {} elements",
        s.len()
    );
    // SAFETY: the assertion keeps every element (i, j) at i·stride + j inside `s`, distinct
    // (cols ≤ stride), and the view borrows `s` mutably for its lifetime.
    unsafe { MatMut::from_raw_parts_mut(s.as_mut_ptr(), rows, cols, stride as isize, 1) }
}

/// `dst = alpha · a · b` (or `dst += …` when `accumulate`), parallelism chosen by size.
pub fn gemm(
    dst: MatMut<'_, f32>,
    accumulate: bool,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    alpha: f32,
) {
    let par = par_for(a.nrows(), b.ncols(), a.ncols());
    gemm_with(dst, accumulate, a, b, alpha, par);
}

/// [`gemm`] with explicit parallelism (callers already inside a rayon task pass `Par::Seq`).
///
/// A threaded product is cut into one block of output rows (or columns, when there are more of
/// those) per thread, each a sequential product on its own thread: every element is the same
/// sequence of multiply-adds as in the whole sequential product, so the bits do not depend on
/// the thread count, and each thread packs only its own block instead of synchronising inside
/// one product.
pub fn gemm_with(
    dst: MatMut<'_, f32>,
    accumulate: bool,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    alpha: f32,
    par: Par,
) {
    let threads = match par {
        Par::Seq => 1,
        Par::Rayon(n) => n.get(),
    };
    let (m, n) = (dst.nrows(), dst.ncols());
    if threads < 2 || m.max(n) < 2 * SPLIT_MIN {
        let acc = if accumulate {
            Accum::Add
        } else {
            Accum::Replace
        };
        return matmul(dst, acc, a, b, alpha, Par::Seq);
    }
    // The first block's share of the dimension, at a multiple of 16 (the kernels' tile height).
    let first = threads.div_ceil(2);
    let par = |t: usize| if t > 1 { Par::rayon(t) } else { Par::Seq };
    let (p0, p1) = (par(first), par(threads - first));
    let at = |len: usize| (len * first / threads).next_multiple_of(16).min(len - 1);
    if m >= n {
        let mid = at(m);
        let (d0, d1) = dst.split_at_row_mut(mid);
        let (a0, a1) = a.split_at_row(mid);
        rayon::join(
            || gemm_with(d0, accumulate, a0, b, alpha, p0),
            || gemm_with(d1, accumulate, a1, b, alpha, p1),
        );
    } else {
        let mid = at(n);
        let (d0, d1) = dst.split_at_col_mut(mid);
        let (b0, b1) = b.split_at_col(mid);
        rayon::join(
            || gemm_with(d0, accumulate, a, b0, alpha, p0),
            || gemm_with(d1, accumulate, a, b1, alpha, p1),
        );
    }
}

/// Rows (or columns) of output below which a block is not cut further.
const SPLIT_MIN: usize = 32;

/// A raw pointer that rayon tasks share to write disjoint regions of one buffer.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub *mut f32);
// SAFETY: every user writes only a region no other task touches (documented at each use).
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

/// Runs `f` on fixed-size chunks of `out` (with the chunk's offset), in parallel when large.
pub fn par_chunks(out: &mut [f32], f: impl Fn(usize, &mut [f32]) + Sync) {
    if out.len() < PAR_MIN_ELEMS || rayon::current_num_threads() == 1 {
        for (i, c) in out.chunks_mut(CHUNK).enumerate() {
            f(i * CHUNK, c);
        }
    } else {
        out.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(i, c)| f(i * CHUNK, c));
    }
}

/// Runs `f(i)` for `i in 0..n`, in parallel when there is more than one thread and `n > 1`.
pub fn par_range(n: usize, f: impl Fn(usize) + Sync + Send) {
    if n < 2 || rayon::current_num_threads() == 1 {
        (0..n).for_each(f);
    } else {
        (0..n).into_par_iter().for_each(f);
    }
}

/// Adds `src` into `dst` elementwise.
pub fn add_assign(dst: &mut [f32], src: &[f32]) {
    par_chunks(dst, |o, c| {
        let n = c.len();
        for (d, s) in c.iter_mut().zip(&src[o..o + n]) {
            *d += s;
        }
    });
}

/// Adds the vector `b` to every row of the row-major matrix `m` (`b.len()` columns).
pub fn add_to_rows(m: &mut [f32], b: &[f32]) {
    par_chunks(m, |o, c| {
        crate::tensor::vecmath::broadcast_runs(o, c.len(), b.len(), |i, k, n| {
            for (y, b) in c[i..i + n].iter_mut().zip(&b[k..k + n]) {
                *y += b;
            }
        });
    });
}

/// Column sums of a row-major `rows × cols` matrix added into `out` (length `cols`), computed in
/// fixed row blocks and combined in order so the result does not depend on the thread count.
pub fn add_col_sums(out: &mut [f32], m: &[f32], cols: usize) {
    const ROWS: usize = 256;
    let rows = m.len() / cols.max(1);
    let blocks = rows.div_ceil(ROWS);
    let mut parts = crate::tensor::pool::Buf::zeros(blocks * cols);
    let block_sum = |blk: usize, acc: &mut [f32]| {
        for r in blk * ROWS..((blk + 1) * ROWS).min(rows) {
            for (a, x) in acc.iter_mut().zip(&m[r * cols..(r + 1) * cols]) {
                *a += x;
            }
        }
    };
    if blocks > 1 && rayon::current_num_threads() > 1 {
        parts
            .par_chunks_mut(cols)
            .enumerate()
            .for_each(|(b, acc)| block_sum(b, acc));
    } else {
        parts
            .chunks_mut(cols)
            .enumerate()
            .for_each(|(b, acc)| block_sum(b, acc));
    }
    for p in parts.chunks(cols) {
        for (o, x) in out.iter_mut().zip(p) {
            *o += x;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n as u32)
            .map(|i| ((i.wrapping_mul(2_654_435_761) ^ seed) % 1000) as f32 / 500.0 - 1.0)
            .collect()
    }

    /// The per-thread blocks give the bits of the one sequential product, for shapes cut along
    /// rows and along columns, with and without accumulation, and a long inner dimension.
    #[test]
    fn threaded_products_equal_the_sequential_one_bit_for_bit() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for &(m, n, k) in &[
            (2048, 64, 64),
            (2048, 192, 64),
            (64, 256, 2048),
            (256, 64, 2048),
            (100, 333, 77),
            (31, 4096, 16),
            (65, 65, 3000),
        ] {
            let (a, b) = (values(m * k, 1), values(k * n, 2));
            for accumulate in [false, true] {
                let run = |threads: usize| {
                    let mut c = values(m * n, 3);
                    pool.install(|| {
                        let par = if threads > 1 {
                            Par::rayon(threads)
                        } else {
                            Par::Seq
                        };
                        gemm_with(
                            view_mut(&mut c, m, n, n),
                            accumulate,
                            view(&a, m, k, k),
                            view(&b, k, n, n),
                            0.5,
                            par,
                        );
                    });
                    c
                };
                let seq = run(1);
                for threads in [2, 3, 4] {
                    let par = run(threads);
                    assert!(
                        seq.iter()
                            .zip(&par)
                            .all(|(x, y)| x.to_bits() == y.to_bits()),
                        "{m}×{k} by {k}×{n}, {threads} threads, accumulate {accumulate}"
                    );
                }
            }
        }
    }
}
