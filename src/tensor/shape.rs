//! Tensor shapes: up to four dimensions, row-major (the last dimension is contiguous), `Copy` so
//! that the tape stores them without allocating.

use std::fmt;

/// Largest rank a tape value may have.
pub const MAX_RANK: usize = 4;

/// A row-major shape of rank 0 to [`MAX_RANK`]; rank 0 is a scalar.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Shape {
    dims: [usize; MAX_RANK],
    rank: usize,
}

impl Shape {
    /// The shape with these dimensions; panics on rank above [`MAX_RANK`].
    pub fn new(dims: &[usize]) -> Self {
        assert!(
            dims.len() <= MAX_RANK,
            "shape {dims:?}: rank above {MAX_RANK}"
        );
        let mut d = [1; MAX_RANK];
        d[..dims.len()].copy_from_slice(dims);
        Self {
            dims: d,
            rank: dims.len(),
        }
    }

    /// The scalar shape `[]`.
    pub fn scalar() -> Self {
        Self::new(&[])
    }

    /// The dimensions.
    pub fn dims(&self) -> &[usize] {
        &self.dims[..self.rank]
    }

    /// Number of dimensions.
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.dims().iter().product()
    }

    /// Size of the last dimension (1 for a scalar).
    pub fn last(&self) -> usize {
        if self.rank == 0 {
            1
        } else {
            self.dims[self.rank - 1]
        }
    }

    /// Number of rows when the tensor is viewed as a matrix `[numel / last, last]`.
    pub fn rows(&self) -> usize {
        self.numel() / self.last().max(1)
    }

    /// Size of dimension `axis`.
    pub fn dim(&self, axis: usize) -> usize {
        assert!(
            axis < self.rank,
            "axis {axis} out of range for shape {self:?}"
        );
        self.dims[axis]
    }

    /// The same shape with dimension `axis` replaced by `n`.
    pub fn with_dim(&self, axis: usize, n: usize) -> Self {
        let mut s = *self;
        s.dims[axis] = n;
        s
    }

    /// The same shape with the last dimension replaced by `n`.
    pub fn with_last(&self, n: usize) -> Self {
        self.with_dim(self.rank - 1, n)
    }

    /// `(outer, inner)` element counts around `axis`: the tensor is `[outer, dim(axis), inner]`.
    pub fn split_at_axis(&self, axis: usize) -> (usize, usize) {
        let d = self.dims();
        (d[..axis].iter().product(), d[axis + 1..].iter().product())
    }

    /// Whether `suffix` equals the trailing dimensions of `self` (the broadcasting rule of the
    /// elementwise binary ops: `b` repeats over the leading dimensions of `a`).
    pub fn ends_with(&self, suffix: &Shape) -> bool {
        self.dims().ends_with(suffix.dims())
    }
}

impl fmt::Debug for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.dims())
    }
}

impl From<&[usize]> for Shape {
    fn from(d: &[usize]) -> Self {
        Self::new(d)
    }
}

impl<const N: usize> From<[usize; N]> for Shape {
    fn from(d: [usize; N]) -> Self {
        Self::new(&d)
    }
}
