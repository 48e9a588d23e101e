//! `shaders/optim.wgsl`: Adam, polyak averaging and gradient-norm clipping, in place.

use super::{no_alias, GpuBackend, GpuTensor};
use crate::backend::{AdamStep, TensorView};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    in_off: u32,
    p_off: u32,
    m_off: u32,
    v_off: u32,
    a: f32,
    b: f32,
    c: f32,
    d: f32,
    e: f32,
    pad0: u32,
    pad1: u32,
}

const WG: u32 = 256;

fn params(n: usize) -> Params {
    Params {
        n: n as u32,
        in_off: 0,
        p_off: 0,
        m_off: 0,
        v_off: 0,
        a: 0.0,
        b: 0.0,
        c: 0.0,
        d: 0.0,
        e: 0.0,
        pad0: 0,
        pad1: 0,
    }
}

pub(super) fn adam(be: &GpuBackend, prm: &GpuTensor, grads: &GpuTensor, m: &GpuTensor, v: &GpuTensor, st: AdamStep) {
    let n = prm.len();
    assert!(grads.len() == n && m.len() == n && v.len() == n, "adam: lengths differ");
    no_alias("adam", prm, &[grads, m, v]);
    no_alias("adam", m, &[grads, v]);
    no_alias("adam", v, &[grads]);
    let (c1, c2) = st.corrections();
    let p = Params {
        in_off: grads.off(),
        p_off: prm.off(),
        m_off: m.off(),
        v_off: v.off(),
        a: st.beta1,
        b: st.beta2,
        c: (st.lr as f64 / c1) as f32,
        d: (1.0 / c2.sqrt()) as f32,
        e: st.eps,
        ..params(n)
    };
    let key = GpuBackend::kernel_key("optim.wgsl", "adam", 1, 3);
    be.dispatch(key, &[grads, prm, m, v], &p, be.grid_1d(n, WG));
}

pub(super) fn polyak(be: &GpuBackend, target: &GpuTensor, source: &GpuTensor, rho: f32) {
    assert_eq!(target.len(), source.len(), "polyak: lengths differ");
    no_alias("polyak", target, &[source]);
    let p = Params { in_off: source.off(), p_off: target.off(), a: rho, ..params(target.len()) };
    let key = GpuBackend::kernel_key("optim.wgsl", "polyak", 1, 1);
    be.dispatch(key, &[source, target], &p, be.grid_1d(target.len(), WG));
}

pub(super) fn clip_by_norm(be: &GpuBackend, g: &GpuTensor, sumsq: &GpuTensor, max_norm: f32) {
    let rows = sumsq.len();
    assert!(rows > 0 && g.len().is_multiple_of(rows), "clip_by_norm: {:?} is not {rows} rows", g.shape);
    no_alias("clip_by_norm", g, &[sumsq]);
    // m_off carries the row length
    let p =
        Params { in_off: sumsq.off(), p_off: g.off(), m_off: (g.len() / rows) as u32, a: max_norm, ..params(g.len()) };
    let key = GpuBackend::kernel_key("optim.wgsl", "clip_by_norm", 1, 1);
    be.dispatch(key, &[sumsq, g], &p, be.grid_1d(g.len(), WG));
}
