//! `shaders/random.wgsl`: Philox4x32-10 normal noise (see `backend::philox`).

use super::{GpuBackend, GpuTensor};
use crate::backend::TensorView;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    o_off: u32,
    key_lo: u32,
    key_hi: u32,
    ctr_lo: u32,
    ctr_hi: u32,
    pad0: u32,
    pad1: u32,
}

pub(super) fn randn(be: &GpuBackend, out: &GpuTensor, key: u64, counter: u64) {
    let p = Params {
        n: out.len() as u32,
        o_off: out.off(),
        key_lo: key as u32,
        key_hi: (key >> 32) as u32,
        ctr_lo: counter as u32,
        ctr_hi: (counter >> 32) as u32,
        pad0: 0,
        pad1: 0,
    };
    let k = GpuBackend::kernel_key("random.wgsl", "randn", 0, 1);
    be.dispatch(k, &[out], &p, be.grid_1d(out.len(), 256));
}
