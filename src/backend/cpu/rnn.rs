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
        for r in 0..b {
            for j in 0..h {
                let ar = &a[r * gh..(r + 1) * gh];
                let ci = ((md * tt + t) * b + r) * cw * h + j;
                match s.cell {
                    Cell::Lstm => {
                        let cs = cs.as_mut().unwrap();
                        let cp = f.cs.unwrap().offset + ((md * (tt + 1) + t) * b + r) * h + j;
                        let (i, fg, g, o) = (sig(ar[j]), sig(ar[h + j]), ar[2 * h + j].tanh(), sig(ar[3 * h + j]));
                        let c = fg * cs[cp] + i * g;
                        cs[cp + b * h] = c;
                        hs[h_next + r * h + j] = o * c.tanh();
                        if let Some(cache) = cache.as_mut() {
                            let co = f.cache.unwrap().offset + ci;
                            cache[co] = i;
                            cache[co + h] = fg;
                            cache[co + 2 * h] = g;
                            cache[co + 3 * h] = o;
                        }
                    }
                    Cell::Gru => {
                        let xo = xo + r * gh;
                        let hn = ar[2 * h + j] - xp[xo + 2 * h + j]; // recurrent part: W_hn·h + b_hn
                        let rr = sig(ar[j]);
                        let z = sig(ar[h + j]);
                        let n = (xp[xo + 2 * h + j] + rr * hn).tanh();
                        let hp = hs[h_prev + r * h + j];
                        hs[h_next + r * h + j] = (T::ONE - z) * n + z * hp;
                        if let Some(cache) = cache.as_mut() {
                            let co = f.cache.unwrap().offset + ci;
                            cache[co] = rr;
                            cache[co + h] = z;
                            cache[co + 2 * h] = n;
                            cache[co + 3 * h] = hn;
                        }
                    }
                    Cell::Vrnn => hs[h_next + r * h + j] = ar[j].tanh(),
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
                        let tc = c.tanh();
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
