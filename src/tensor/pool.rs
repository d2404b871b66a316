//! Thread-local buffer pool: every tensor buffer of the tape comes from here and goes back here on
//! drop, so a training step that repeats the same shapes reuses the same memory and does not call
//! the allocator in steady state.
//!
//! Buffers are keyed by a capacity class: the request's length rounded up to one of eight steps
//! per power of two (at most 1/8 wasted). Sequence batches are padded to their longest
//! trajectory, so consecutive steps ask for slightly different lengths; with exact-length keys
//! each new length allocated fresh memory that the kernel had to page in and zero. Each thread
//! has its own free lists, so rayon workers that take scratch buffers never contend on a lock.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::ops::{Deref, DerefMut};

/// Most bytes one thread keeps parked in its pool; beyond this, dropped buffers are freed.
const MAX_POOLED_BYTES: usize = 2 << 30;

thread_local! {
    static FREE: RefCell<HashMap<usize, Vec<Vec<f32>>>> = RefCell::new(HashMap::new());
    static POOLED_BYTES: Cell<usize> = const { Cell::new(0) };
    static HITS: Cell<u64> = const { Cell::new(0) };
    static MISSES: Cell<u64> = const { Cell::new(0) };
}

/// Counters of this thread's pool, for tests and benchmarks (a steady-state step has no misses).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Requests served from a parked buffer.
    pub hits: u64,
    /// Requests that had to allocate.
    pub misses: u64,
    /// Bytes currently parked.
    pub pooled_bytes: usize,
}

/// This thread's pool counters.
pub fn stats() -> PoolStats {
    PoolStats {
        hits: HITS.with(Cell::get),
        misses: MISSES.with(Cell::get),
        pooled_bytes: POOLED_BYTES.with(Cell::get),
    }
}

/// Frees every parked buffer of this thread (e.g. after a model of a different size).
pub fn clear() {
    FREE.with(|f| f.borrow_mut().clear());
    POOLED_BYTES.with(|b| b.set(0));
}

/// A pooled, contiguous `f32` buffer; returns itself to the current thread's pool on drop.
#[derive(Debug, Default)]
pub struct Buf {
    data: Vec<f32>,
}

impl Buf {
    /// A buffer of `n` zeros.
    pub fn zeros(n: usize) -> Self {
        let mut b = Self::scratch(n);
        b.fill(0.0);
        b
    }

    /// A buffer of `n` elements whose contents are unspecified (stale values of an earlier use);
    /// for outputs that the caller overwrites completely.
    pub fn scratch(n: usize) -> Self {
        if n == 0 {
            return Self { data: Vec::new() };
        }
        let c = class(n);
        let parked = FREE.with(|f| f.borrow_mut().get_mut(&c).and_then(Vec::pop));
        let data = match parked {
            Some(mut v) => {
                HITS.with(|h| h.set(h.get() + 1));
                POOLED_BYTES.with(|b| b.set(b.get() - 4 * c));
                debug_assert!(v.capacity() >= n);
                // SAFETY: every pooled vector was created as `vec![0.0; c]` with capacity c and
                // f32 has no destructor, so all c elements are still initialised.
                unsafe { v.set_len(n) };
                v
            }
            None => {
                MISSES.with(|m| m.set(m.get() + 1));
                let mut v = vec![0.0; c];
                v.truncate(n);
                v
            }
        };
        Self { data }
    }

    /// A pooled copy of `src`.
    pub fn from_slice(src: &[f32]) -> Self {
        let mut b = Self::scratch(src.len());
        b.copy_from_slice(src);
        b
    }
}

impl Clone for Buf {
    fn clone(&self) -> Self {
        Self::from_slice(self)
    }
}

impl Deref for Buf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.data
    }
}

impl DerefMut for Buf {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }
}

/// The capacity class that serves a request of `n > 0` elements: n rounded up to a multiple of
/// 2^(⌊log₂ n⌋ − 3), i.e. eight classes per power of two.
fn class(n: usize) -> usize {
    if n <= 8 {
        return n;
    }
    let step = 1usize << (usize::BITS - 1 - n.leading_zeros() - 3);
    n.div_ceil(step) * step
}

impl Drop for Buf {
    fn drop(&mut self) {
        let n = self.data.capacity();
        // Only vectors made by `scratch` (capacity exactly a class) go back to the pool.
        if n == 0 || class(n) != n {
            return;
        }
        let bytes = 4 * n;
        // `try_with`: a buffer dropped during thread teardown is simply freed.
        let _ = POOLED_BYTES.try_with(|b| {
            if b.get() + bytes <= MAX_POOLED_BYTES {
                let v = std::mem::take(&mut self.data);
                if FREE
                    .try_with(|f| f.borrow_mut().entry(n).or_default().push(v))
                    .is_ok()
                {
                    b.set(b.get() + bytes);
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reuses_buffers_of_the_same_length() {
        clear();
        let s0 = stats();
        drop(Buf::zeros(1000));
        let b = Buf::zeros(1000);
        let s1 = stats();
        assert_eq!(s1.misses - s0.misses, 1);
        assert_eq!(s1.hits - s0.hits, 1);
        assert!(b.iter().all(|&x| x == 0.0));
    }

    #[test]
    fn nearby_lengths_share_a_class() {
        clear();
        let s0 = stats();
        let mut a = Buf::scratch(6000);
        a.fill(7.0);
        drop(a);
        let b = Buf::scratch(5900);
        let s1 = stats();
        assert_eq!((s1.misses - s0.misses, s1.hits - s0.hits), (1, 1));
        assert_eq!(b.len(), 5900);
        drop(b);
        assert!(Buf::zeros(6100).iter().all(|&x| x == 0.0));
        for n in 1..5000 {
            let c = class(n);
            assert!(c >= n && c - n <= n / 8, "class({n}) = {c}");
            assert_eq!(class(c), c);
        }
    }
}
