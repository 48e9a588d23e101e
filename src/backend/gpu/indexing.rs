//! `shaders/indexing.wgsl`: column copies (concat / slice along features) and row gathers.

use super::{no_alias, GpuBackend, GpuTensor};
use crate::backend::{copy_cols_geometry, Backend, Blocks, TensorView};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    ncols: u32,
    src_off: u32,
    src_stride: u32,
    dst_off: u32,
    dst_stride: u32,
    pad0: u32,
    pad1: u32,
}

const WG: u32 = 256;

pub(super) fn copy_cols(
    be: &GpuBackend,
    src: &GpuTensor,
    src_col: usize,
    dst: &GpuTensor,
    dst_col: usize,
    ncols: usize,
) {
    let (rows, sc, dc) = copy_cols_geometry(src.shape(), src_col, dst.shape(), dst_col, ncols);
    no_alias("copy_cols", dst, &[src]);
    let p = Params {
        rows: rows as u32,
        ncols: ncols as u32,
        src_off: (src.offset + src_col) as u32,
        src_stride: sc as u32,
        dst_off: (dst.offset + dst_col) as u32,
        dst_stride: dc as u32,
        pad0: 0,
        pad1: 0,
    };
    let key = GpuBackend::kernel_key("indexing.wgsl", "copy_cols", 2, 1);
    be.dispatch(key, &[src, &be.dummy, dst], &p, be.grid_1d(rows * ncols, WG));
}

pub(super) fn gather_rows(be: &GpuBackend, src: &GpuTensor, idx: &[u32], out: &GpuTensor) {
    let c = *src.shape().last().expect("gather_rows: scalar src");
    let rows = src.len() / c;
    assert_eq!(out.len(), idx.len() * c, "gather_rows: out {:?} for {} indices of width {c}", out.shape(), idx.len());
    no_alias("gather_rows", out, &[src]);
    if let Some(&j) = idx.iter().find(|&&j| j as usize >= rows) {
        panic!("gather_rows: index {j} out of {rows} rows");
    }
    if idx.is_empty() {
        return;
    }
    let idx_t = be.zeros(&[idx.len()]);
    be.submit_pending(None);
    be.queue.write_buffer(&idx_t.storage.buffer, 0, bytemuck::cast_slice(idx));
    let p = Params {
        rows: idx.len() as u32,
        ncols: c as u32,
        src_off: src.off(),
        src_stride: c as u32,
        dst_off: out.off(),
        dst_stride: c as u32,
        pad0: 0,
        pad1: 0,
    };
    let key = GpuBackend::kernel_key("indexing.wgsl", "gather_rows", 2, 1);
    be.dispatch(key, &[src, &idx_t, out], &p, be.grid_1d(idx.len() * c, WG));
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BlockParams {
    dims: [u32; 4],
    src_off: u32,
    src_strides: [u32; 3],
    dst_off: u32,
    dst_strides: [u32; 3],
    value: f32,
    fill: u32,
    pad: [u32; 2],
}

pub(super) fn copy_blocks(be: &GpuBackend, src: Option<&GpuTensor>, dst: &GpuTensor, b: &Blocks) {
    b.check(src.map(|s| s.len()), dst.len());
    if let Some(s) = src {
        no_alias("copy_blocks", dst, &[s]);
    }
    let n = b.elements();
    if n == 0 {
        return;
    }
    let u = |v: &[usize]| v.iter().map(|&x| x as u32).collect::<Vec<u32>>();
    let p = BlockParams {
        dims: u(&b.dims).try_into().unwrap(),
        src_off: src.map(|s| s.off()).unwrap_or(0),
        src_strides: u(&b.src_strides).try_into().unwrap(),
        dst_off: dst.off(),
        dst_strides: u(&b.dst_strides).try_into().unwrap(),
        value: b.value,
        fill: src.is_none() as u32,
        pad: [0; 2],
    };
    let key = GpuBackend::kernel_key("indexing.wgsl", "copy_blocks", 2, 1);
    let s = src.unwrap_or(&be.dummy);
    be.dispatch(key, &[s, &be.dummy, dst], &p, be.grid_1d(n, WG));
}
