//! `shaders/gemm.wgsl`: the module-batched GEMM with fused bias and activation.

use anyhow::{bail, Result};

use super::{no_alias, GpuBackend, GpuTensor, KernelKey};
use crate::backend::{Gemm, GemmGeometry, TensorView};

/// Which GEMM kernel runs (see the shader's header).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmVariant {
    /// 4x4 register blocks, no workgroup memory (software adapters).
    Reg,
    /// 64x64 workgroup-memory tiles (hardware GPUs).
    Tiled,
}

impl GemmVariant {
    /// `ROCP_GEMM_KERNEL=reg|tiled` overrides the per-adapter choice.
    pub fn from_env() -> Result<Option<Self>> {
        match std::env::var("ROCP_GEMM_KERNEL").ok().as_deref() {
            None | Some("") => Ok(None),
            Some("reg") => Ok(Some(GemmVariant::Reg)),
            Some("tiled") => Ok(Some(GemmVariant::Tiled)),
            Some(o) => bail!("ROCP_GEMM_KERNEL={o}: valid values are reg, tiled"),
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
    a_off: u32,
    a_rs: u32,
    a_cs: u32,
    a_ms: u32,
    b_off: u32,
    b_rs: u32,
    b_cs: u32,
    b_ms: u32,
    c_off: u32,
    bias_off: u32,
    bias_ms: u32,
    pad0: u32,
}

/// Workgroup shape of the register kernel: wide along columns when there are few rows
/// (the per-step recurrent products have 10 rows).
fn reg_workgroup(m: usize) -> (u32, u32) {
    if m <= 16 {
        (16, 1)
    } else {
        (8, 8)
    }
}

/// The vec4 register kernel for this layout, with the columns one invocation covers, or the
/// strided scalar kernel when sizes, strides or offsets are not multiples of 4.
fn vec4_layout(g: &GemmGeometry, a_off: usize, b_off: usize) -> (&'static str, usize) {
    let q = |x: usize| x.is_multiple_of(4);
    let [ars, acs, ams] = g.a_strides;
    let [brs, bcs, bms] = g.b_strides;
    if !(q(a_off) && q(b_off) && q(ams) && q(bms)) {
        return ("gemm_reg", 4);
    }
    if acs == 1 && q(ars) && q(g.k) {
        if bcs == 1 && q(brs) && q(g.n) && g.n >= 4 {
            return ("gemm_nn4", 8);
        }
        if brs == 1 && q(bcs) {
            return ("gemm_nt4", 4);
        }
    }
    if ars == 1 && q(acs) && q(g.m) && bcs == 1 && q(brs) && q(g.n) && g.n >= 4 {
        return ("gemm_tn4", 8);
    }
    ("gemm_reg", 4)
}

pub(super) fn gemm(be: &GpuBackend, a: &GpuTensor, b: &GpuTensor, bias: Option<&GpuTensor>, out: &GpuTensor, g: Gemm) {
    let geo = GemmGeometry::new(a.shape(), b.shape(), bias.map(|t| t.shape()), out.shape(), &g);
    no_alias("gemm", out, &[a, b]);
    if let Some(bias) = bias {
        no_alias("gemm", out, &[bias]);
    }
    if geo.m == 0 || geo.n == 0 {
        return;
    }
    let flags = (g.accumulate as u32) | ((bias.is_some() as u32) << 1) | (g.act.code() << 4);
    let params = Params {
        m: geo.m as u32,
        n: geo.n as u32,
        k: geo.k as u32,
        flags,
        a_off: a.off(),
        a_rs: geo.a_strides[0] as u32,
        a_cs: geo.a_strides[1] as u32,
        a_ms: geo.a_strides[2] as u32,
        b_off: b.off(),
        b_rs: geo.b_strides[0] as u32,
        b_cs: geo.b_strides[1] as u32,
        b_ms: geo.b_strides[2] as u32,
        c_off: out.off(),
        bias_off: bias.map(|t| t.off()).unwrap_or(0),
        bias_ms: geo.bias_module_stride as u32,
        pad0: 0,
    };
    let bias_t = bias.unwrap_or(&be.dummy);
    let modules = geo.modules as u32;
    match be.gemm_variant {
        GemmVariant::Reg => {
            let (wx, wy) = reg_workgroup(geo.m);
            let (entry, cols) = vec4_layout(&geo, a.offset, b.offset);
            let key = KernelKey {
                file: "gemm.wgsl",
                entry,
                reads: 3,
                writes: 1,
                constants: vec![("WG_X", wx), ("WG_Y", wy)],
            };
            let gx = geo.n.div_ceil(cols).div_ceil(wx as usize) as u32;
            let gy = geo.m.div_ceil(4).div_ceil(wy as usize) as u32;
            be.dispatch(key, &[a, b, bias_t, out], &params, [gx, gy, modules]);
        }
        GemmVariant::Tiled => {
            let key = GpuBackend::kernel_key("gemm.wgsl", "gemm_tiled", 3, 1);
            let gx = geo.n.div_ceil(64) as u32;
            let gy = geo.m.div_ceil(64) as u32;
            be.dispatch(key, &[a, b, bias_t, out], &params, [gx, gy, modules]);
        }
    }
}
