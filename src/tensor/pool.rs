//! Thread-local buffer pool: every tensor buffer of the tape comes from here and goes back here on
//! drop, so a training step that repeats the same shapes reuses the same memory and does not call
//! the allocator in steady state.
//!
//! Buffers are keyed by exact length (the shapes of a training step repeat exactly). Each thread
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
        let parked = FREE.with(|f| f.borrow_mut().get_mut(&n).and_then(Vec::pop));
        let data = match parked {
            Some(v) => {
                HITS.with(|h| h.set(h.get() + 1));
                POOLED_BYTES.with(|b| b.set(b.get() - 4 * n));
                v
            }
            None => {
                MISSES.with(|m| m.set(m.get() + 1));
                vec![0.0; n]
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

impl Drop for Buf {
    fn drop(&mut self) {
        let n = self.data.len();
        if n == 0 {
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
}
