//! `shaders/rnn.wgsl`: fused recurrent steps (forward and BPTT) for LSTM, GRU and VRNN.

use super::{GpuBackend, GpuTensor, KernelKey};
use crate::backend::{Cell, RnnBackward, RnnForward, RnnShape};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    modules: u32,
    steps: u32,
    batch: u32,
    hidden: u32,
    t: u32,
    flags: u32,
    o: [u32; 9],
    pad0: u32,
}

const WG: u32 = 64;
const BT: usize = 4;

fn key(entry: &'static str, cell: Cell, reads: u8, writes: u8) -> KernelKey {
    KernelKey {
        file: "rnn.wgsl",
        entry,
        reads,
        writes,
        constants: vec![("CELL", cell.code()), ("G", cell.gates() as u32), ("WG", WG)],
    }
}

fn grid(s: &RnnShape) -> [u32; 3] {
    [s.hidden.div_ceil(WG as usize) as u32, s.batch.div_ceil(BT) as u32, s.modules as u32]
}

fn base(s: &RnnShape, t: usize, flags: u32) -> Params {
    Params {
        modules: s.modules as u32,
        steps: s.steps as u32,
        batch: s.batch as u32,
        hidden: s.hidden as u32,
        t: t as u32,
        flags,
        o: [0; 9],
        pad0: 0,
    }
}

pub(super) fn step(be: &GpuBackend, s: &RnnShape, t: usize, f: &RnnForward<GpuTensor>) {
    s.check_forward(t, f);
    let cs = f.cs.unwrap_or(&be.dummy2);
    let cache = f.cache.unwrap_or(&be.dummy3);
    let mut p = base(s, t, f.cache.is_some() as u32);
    p.o[..6].copy_from_slice(&[f.xp.off(), f.w_hh.off(), f.b_hh.off(), f.hs.off(), cs.off(), cache.off()]);
    be.dispatch(key("rnn_step", s.cell, 3, 3), &[f.xp, f.w_hh, f.b_hh, f.hs, cs, cache], &p, grid(s));
}

pub(super) fn step_backward(be: &GpuBackend, s: &RnnShape, t: usize, g: &RnnBackward<GpuTensor>) {
    s.check_backward(t, g);
    let mask = g.mask.unwrap_or(&be.dummy);
    let cs = g.cs.unwrap_or(&be.dummy);
    let da = g.da.unwrap_or(&be.dummy2);
    let mut p = base(s, t, g.mask.is_some() as u32);
    p.o = [
        g.dh_out.off(),
        mask.off(),
        g.w_hh.off(),
        g.hs.off(),
        cs.off(),
        g.cache.off(),
        g.dxp.off(),
        da.off(),
        g.carry.off(),
    ];
    be.dispatch(
        key("rnn_step_backward", s.cell, 6, 3),
        &[g.dh_out, mask, g.w_hh, g.hs, cs, g.cache, g.dxp, da, g.carry],
        &p,
        grid(s),
    );
}
