//! `shaders/reduce.wgsl`: masked column sums/means and sums of squares.

use super::{no_alias, GpuBackend, GpuTensor};
use crate::backend::{sum_rows_geometry, TensorView};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    modules: u32,
    rows: u32,
    cols: u32,
    flags: u32,
    x_off: u32,
    mask_off: u32,
    o_off: u32,
    n: u32,
}

const WG: u32 = 64;

pub(super) fn sum_rows(
    be: &GpuBackend,
    x: &GpuTensor,
    mask: Option<&GpuTensor>,
    out: &GpuTensor,
    mean: bool,
    accumulate: bool,
) {
    let (m, n, c) = sum_rows_geometry(x.shape(), mask.map(|t| t.shape()), out.shape());
    no_alias("sum_rows", out, &[x]);
    if let Some(mk) = mask {
        no_alias("sum_rows", out, &[mk]);
    }
    let p = Params {
        modules: m as u32,
        rows: n as u32,
        cols: c as u32,
        flags: (mean as u32) | ((accumulate as u32) << 1) | ((mask.is_some() as u32) << 2),
        x_off: x.off(),
        mask_off: mask.map(|t| t.off()).unwrap_or(0),
        o_off: out.off(),
        n: 0,
    };
    let key = GpuBackend::kernel_key("reduce.wgsl", "sum_rows", 2, 1);
    be.dispatch(key, &[x, mask.unwrap_or(&be.dummy), out], &p, [c.div_ceil(WG as usize) as u32, m as u32, 1]);
}

pub(super) fn sum_squares(be: &GpuBackend, x: &GpuTensor, out: &GpuTensor) {
    let rows = out.len();
    assert!(rows > 0 && x.len().is_multiple_of(rows), "sum_squares: {:?} is not {rows} rows", x.shape);
    no_alias("sum_squares", out, &[x]);
    let p = Params {
        modules: 0,
        rows: rows as u32,
        cols: 0,
        flags: 0,
        x_off: x.off(),
        mask_off: 0,
        o_off: out.off(),
        n: (x.len() / rows) as u32,
    };
    let key = GpuBackend::kernel_key("reduce.wgsl", "sum_squares", 2, 1);
    // one workgroup per row
    be.dispatch(key, &[x, &be.dummy, out], &p, [rows as u32, 1, 1]);
}
