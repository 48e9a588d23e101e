//! The tensor handle both backends share: a view (`offset`, `shape`) into a storage buffer.

use super::TensorView;

/// What a view points into: host memory or a device buffer.
pub trait Storage: Clone {
    /// Whether two handles name the same buffer.
    fn same(&self, other: &Self) -> bool;
}

#[derive(Clone, Debug)]
pub struct View<S> {
    pub(crate) storage: S,
    pub(crate) offset: usize,
    pub(crate) shape: Vec<usize>,
}

impl<S> View<S> {
    /// A view of a whole new buffer.
    pub(crate) fn new(storage: S, shape: &[usize]) -> Self {
        View { storage, offset: 0, shape: shape.to_vec() }
    }
}

impl<S: Storage> TensorView for View<S> {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn offset(&self) -> usize {
        self.offset
    }
    fn reshape(&self, shape: &[usize]) -> Self {
        assert_eq!(shape.iter().product::<usize>(), self.len(), "reshape {:?} -> {shape:?}", self.shape);
        View { storage: self.storage.clone(), offset: self.offset, shape: shape.to_vec() }
    }
    fn sub(&self, start: usize, shape: &[usize]) -> Self {
        let n: usize = shape.iter().product();
        assert!(start + n <= self.len(), "sub view [{start}, {}) outside {:?}", start + n, self.shape);
        View { storage: self.storage.clone(), offset: self.offset + start, shape: shape.to_vec() }
    }
    fn same_storage(&self, other: &Self) -> bool {
        self.storage.same(&other.storage)
    }
}
