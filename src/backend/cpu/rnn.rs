//! The CPU twin of `shaders/rnn.wgsl`: one recurrent step forward and one BPTT step backward.
//! The recurrent product goes to the GEMM; the gate math is a plain loop per hidden unit, in
//! the same order as the shader.

use super::{CpuTensor, Scalar};
use crate::backend::{Cell, RnnBackward, RnnForward, RnnShape};

fn sig<T: Scalar>(x: T) -> T {
    x.sigmoid()
}

pub(super) fn step<T: Scalar>(s: &RnnShape, t: usize, f: &RnnForward<CpuTensor<T>>) {
    s.check_forward(t, f);
    let (tt, b, h, gh) = (s.steps, s.batch, s.hidden, s.gh());
    let cw = s.cell.cache_width();
    let (xp, w, bias) = (f.xp.r(), f.w_hh.r(), f.b_hh.r());
    let mut hs = f.hs.w();
    let mut cs = f.cs.map(|c| c.w());
    let mut cache = f.cache.map(|c| c.w());
    let mut a = vec![T::ZERO; b * gh];
    for md in 0..s.modules {
        // a = xp[t] + b_hh + hs[t] · W_hhᵀ
        let xo = f.xp.offset + ((md * tt + t) * b) * gh;
        let bo = f.b_hh.offset + md * gh;
        for r in 0..b {
            for c in 0..gh {
                a[r * gh + c] = xp[xo + r * gh + c] + bias[bo + c];
            }
        }
        let h_prev = f.hs.offset + ((md * (tt + 1) + t) * b) * h;
        let wo = f.w_hh.offset + md * gh * h;
        // SAFETY: ranges checked by check_forward; `a` is a separate allocation.
        unsafe {
            T::gemm_raw(
                b,
                h,
                gh,
                T::ONE,
                hs[h_prev..].as_ptr(),
                h as isize,
                1,
                w[wo..].as_ptr(),
                1,
                h as isize,
                T::ONE,
                a.as_mut_ptr(),
                gh as isize,
                1,
            );
        }
        let h_next = h_prev + b * h;
        // Gate math in whole-slice passes so the compiler vectorises the activations.
        for r in 0..b {
            let ar = &mut a[r * gh..(r + 1) * gh];
            let ci = f.cache.map(|c| c.offset).unwrap_or(0) + ((md * tt + t) * b + r) * cw * h;
            let hp = h_prev + r * h;
            let hn_out = h_next + r * h;
            match s.cell {
                Cell::Lstm => {
                    for v in ar[..2 * h].iter_mut() {
                        *v = sig(*v);
                    }
                    for v in ar[3 * h..].iter_mut() {
                        *v = sig(*v);
                    }
                    for v in ar[2 * h..3 * h].iter_mut() {
                        *v = v.act_tanh();
                    }
                    let cs = cs.as_mut().unwrap();
                    let cp = f.cs.unwrap().offset + ((md * (tt + 1) + t) * b + r) * h;
                    let (lo, hi) = cs.split_at_mut(cp + b * h);
                    let (c_prev, c_next) = (&lo[cp..cp + h], &mut hi[..h]);
                    let (gi, rest) = ar.split_at(h);
                    let (gf, rest) = rest.split_at(h);
                    let (gg, go) = rest.split_at(h);
                    let hrow = &mut hs[hn_out..hn_out + h];
                    for jj in 0..h {
                        let c = gf[jj] * c_prev[jj] + gi[jj] * gg[jj];
                        c_next[jj] = c;
                        hrow[jj] = go[jj] * c.act_tanh();
                    }
                    if let Some(cache) = cache.as_mut() {
                        for (g, src) in [gi, gf, gg, go].iter().enumerate() {
                            cache[ci + g * h..ci + (g + 1) * h].copy_from_slice(src);
                        }
                    }
                }
                Cell::Gru => {
                    let xo = xo + r * gh;
                    for v in ar[..2 * h].iter_mut() {
                        *v = sig(*v);
                    }
                    // recurrent part of n: W_hn·h + b_hn, then n = tanh(x_n + r ⊙ that)
                    for jj in 0..h {
                        let hn = ar[2 * h + jj] - xp[xo + 2 * h + jj];
                        ar[2 * h + jj] = hn;
                    }
                    let mut n = vec![T::ZERO; h];
                    for jj in 0..h {
                        n[jj] = (xp[xo + 2 * h + jj] + ar[jj] * ar[2 * h + jj]).act_tanh();
                    }
                    for jj in 0..h {
                        let z = ar[h + jj];
                        let v = (T::ONE - z) * n[jj] + z * hs[hp + jj];
                        hs[hn_out + jj] = v;
                    }
                    if let Some(cache) = cache.as_mut() {
                        cache[ci..ci + 2 * h].copy_from_slice(&ar[..2 * h]);
                        cache[ci + 2 * h..ci + 3 * h].copy_from_slice(&n);
                        cache[ci + 3 * h..ci + 4 * h].copy_from_slice(&ar[2 * h..3 * h]);
                    }
                }
                Cell::Vrnn => {
                    for jj in 0..h {
                        hs[hn_out + jj] = ar[jj].act_tanh();
                    }
                }
            }
        }
    }
}

pub(super) fn step_backward<T: Scalar>(s: &RnnShape, t: usize, g: &RnnBackward<CpuTensor<T>>) {
    s.check_backward(t, g);
    let (tt, b, h, gh) = (s.steps, s.batch, s.hidden, s.gh());
    let cw = s.cell.cache_width();
    let (dh_out, w, hs, cache) = (g.dh_out.r(), g.w_hh.r(), g.hs.r(), g.cache.r());
    let mask = g.mask.map(|m| m.r());
    let cs = g.cs.map(|c| c.r());
    let mut dxp = g.dxp.w();
    let mut da = g.da.map(|d| d.w());
    let mut carry = g.carry.w();
    let mut dh = vec![T::ZERO; b * h];
    for md in 0..s.modules {
        // dh = mask · dh_out[t] + da[t+1] · W_hh
        let uo = g.dh_out.offset + ((md * tt + t) * b) * h;
        for r in 0..b {
            let mr = mask.as_ref().map(|m| m[g.mask.unwrap().offset + t * b + r]).unwrap_or(T::ONE);
            for j in 0..h {
                dh[r * h + j] = mr * dh_out[uo + r * h + j];
            }
        }
        if t + 1 < tt {
            let (src, so) = match (&da, g.da) {
                (Some(d), Some(dt)) => (&**d, dt.offset),
                _ => (&*dxp, g.dxp.offset),
            };
            let ao = so + ((md * tt + t + 1) * b) * gh;
            let wo = g.w_hh.offset + md * gh * h;
            // SAFETY: ranges checked by check_backward; `dh` is a separate allocation.
            unsafe {
                T::gemm_raw(
                    b,
                    gh,
                    h,
                    T::ONE,
                    src[ao..].as_ptr(),
                    gh as isize,
                    1,
                    w[wo..].as_ptr(),
                    h as isize,
                    1,
                    T::ONE,
                    dh.as_mut_ptr(),
                    h as isize,
                    1,
                );
            }
        }
        let hp0 = g.hs.offset + ((md * (tt + 1) + t) * b) * h; // hs[t] = h_prev
        for r in 0..b {
            for j in 0..h {
                let ci = g.cache.offset + ((md * tt + t) * b + r) * cw * h + j;
                let xi = g.dxp.offset + ((md * tt + t) * b + r) * gh + j;
                let ki = g.carry.offset + (md * b + r) * h + j;
                let d = dh[r * h + j];
                match s.cell {
                    Cell::Lstm => {
                        let cs = cs.as_ref().unwrap();
                        let co = g.cs.unwrap().offset + ((md * (tt + 1) + t) * b + r) * h + j;
                        let (c_prev, c) = (cs[co], cs[co + b * h]);
                        let (i, f, gg, o) = (cache[ci], cache[ci + h], cache[ci + 2 * h], cache[ci + 3 * h]);
                        let tc = c.act_tanh();
                        let dc = carry[ki] + d * o * (T::ONE - tc * tc);
                        dxp[xi] = dc * gg * i * (T::ONE - i);
                        dxp[xi + h] = dc * c_prev * f * (T::ONE - f);
                        dxp[xi + 2 * h] = dc * i * (T::ONE - gg * gg);
                        dxp[xi + 3 * h] = d * tc * o * (T::ONE - o);
                        carry[ki] = dc * f;
                    }
                    Cell::Gru => {
                        let d = d + carry[ki];
                        let (rr, z, n, hn) = (cache[ci], cache[ci + h], cache[ci + 2 * h], cache[ci + 3 * h]);
                        let hp = hs[hp0 + r * h + j];
                        let dn = d * (T::ONE - z) * (T::ONE - n * n);
                        let dz = d * (hp - n) * z * (T::ONE - z);
                        let dr = dn * hn * rr * (T::ONE - rr);
                        dxp[xi] = dr;
                        dxp[xi + h] = dz;
                        dxp[xi + 2 * h] = dn;
                        let da = da.as_mut().unwrap();
                        let ai = g.da.unwrap().offset + ((md * tt + t) * b + r) * gh + j;
                        da[ai] = dr;
                        da[ai + h] = dz;
                        da[ai + 2 * h] = dn * rr;
                        carry[ki] = d * z;
                    }
                    Cell::Vrnn => {
                        let y = hs[hp0 + b * h + r * h + j];
                        dxp[xi] = d * (T::ONE - y * y);
                    }
                }
            }
        }
    }
}
