//! The CPU backend's multiply-adds, counted for `bench update`'s GFLOP/s: matrix products,
//! recurrent steps' products and the input projections folded into the gates. Off unless a
//! benchmark turns it on, so that training pays one relaxed load per product call, never an
//! atomic add.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};

static ON: AtomicBool = AtomicBool::new(false);
static MACS: AtomicU64 = AtomicU64::new(0);

/// `macs` more multiply-adds, when counting.
#[inline(always)]
pub(super) fn add(macs: usize) {
    if ON.load(Relaxed) {
        MACS.fetch_add(macs as u64, Relaxed);
    }
}

/// Runs `f` and returns its result and the multiply-adds the CPU backend did meanwhile, on any
/// thread. The count is process-wide: products that other threads run at the same time count
/// too, so one caller at a time (a benchmark; not two tests of one binary).
pub fn multiply_adds<R>(f: impl FnOnce() -> R) -> (R, u64) {
    MACS.store(0, Relaxed);
    ON.store(true, Relaxed);
    let r = f();
    ON.store(false, Relaxed);
    (r, MACS.swap(0, Relaxed))
}
