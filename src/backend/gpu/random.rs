//! `shaders/random.wgsl`: Philox4x32-10 normal noise (see `backend::philox`).

use super::{no_alias, GpuBackend, GpuTensor};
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
    seeds: u32,
    k_off: u32,
}

fn params(n: usize, out: &GpuTensor, key: u64, counter: u64) -> Params {
    Params {
        n: n as u32,
        o_off: out.off(),
        key_lo: key as u32,
        key_hi: (key >> 32) as u32,
        ctr_lo: counter as u32,
        ctr_hi: (counter >> 32) as u32,
        seeds: 1,
        k_off: 0,
    }
}

pub(super) fn randn(be: &GpuBackend, out: &GpuTensor, key: u64, counter: u64) {
    let k = GpuBackend::kernel_key("random.wgsl", "randn", 1, 1);
    be.dispatch(k, &[&be.dummy, out], &params(out.len(), out, key, counter), be.grid_1d(out.len(), 256));
}

pub(super) fn randn_streams(be: &GpuBackend, out: &GpuTensor, keys: &GpuTensor, counter: u64) {
    let seeds = keys.len() / 4;
    assert!(seeds > 0 && keys.len() == 4 * seeds, "randn_streams: keys {:?} must be [S, 4]", keys.shape());
    assert_eq!(out.len() % seeds, 0, "randn_streams: out {:?} is not [{seeds}, L]", out.shape());
    no_alias("randn_streams", out, &[keys]);
    let p = Params { seeds: seeds as u32, k_off: keys.off(), ..params(out.len() / seeds, out, 0, counter) };
    let k = GpuBackend::kernel_key("random.wgsl", "randn_streams", 1, 1);
    be.dispatch(k, &[keys, out], &p, be.grid_1d(out.len(), 256));
}
