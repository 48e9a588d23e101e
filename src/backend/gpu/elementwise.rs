//! `shaders/elementwise.wgsl`: fill, unary and binary elementwise ops.

use super::{no_alias, GpuBackend, GpuTensor};
use crate::backend::{Binary, TensorView, Unary};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    op: u32,
    x_off: u32,
    y_off: u32,
    o_off: u32,
    scalar: f32,
    pad0: u32,
    pad1: u32,
}

const WG: u32 = 256;

fn key(entry: &'static str) -> super::KernelKey {
    GpuBackend::kernel_key("elementwise.wgsl", entry, 2, 1)
}

pub(super) fn fill(be: &GpuBackend, t: &GpuTensor, value: f32) {
    let p = Params { n: t.len() as u32, op: 0, x_off: 0, y_off: 0, o_off: t.off(), scalar: value, pad0: 0, pad1: 0 };
    be.dispatch(key("fill"), &[&be.dummy, &be.dummy, t], &p, be.grid_1d(t.len(), WG));
}

pub(super) fn unary(be: &GpuBackend, op: Unary, x: &GpuTensor, out: &GpuTensor) {
    assert_eq!(x.len(), out.len(), "unary {op:?}: {:?} -> {:?}", x.shape(), out.shape());
    no_alias("unary", out, &[x]);
    let (code, scalar) = match op {
        Unary::Relu => (0, 0.0),
        Unary::Tanh => (1, 0.0),
        Unary::Sigmoid => (2, 0.0),
        Unary::Scale(s) => (3, s),
    };
    let p =
        Params { n: x.len() as u32, op: code, x_off: x.off(), y_off: 0, o_off: out.off(), scalar, pad0: 0, pad1: 0 };
    be.dispatch(key("unary"), &[x, &be.dummy, out], &p, be.grid_1d(x.len(), WG));
}

pub(super) fn binary(be: &GpuBackend, op: Binary, a: &GpuTensor, b: &GpuTensor, out: &GpuTensor) {
    assert!(
        a.len() == out.len() && b.len() == out.len(),
        "binary {op:?}: {:?}, {:?} -> {:?}",
        a.shape(),
        b.shape(),
        out.shape()
    );
    no_alias("binary", out, &[a, b]);
    let code = match op {
        Binary::Add => 0,
        Binary::Sub => 1,
        Binary::Mul => 2,
        Binary::ReluGrad => 3,
        Binary::TanhGrad => 4,
        Binary::SigmoidGrad => 5,
    };
    let p = Params {
        n: a.len() as u32,
        op: code,
        x_off: a.off(),
        y_off: b.off(),
        o_off: out.off(),
        scalar: 0.0,
        pad0: 0,
        pad1: 0,
    };
    be.dispatch(key("binary"), &[a, b, out], &p, be.grid_1d(a.len(), WG));
}
