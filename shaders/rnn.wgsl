// One recurrent step, fused: the recurrent product h·W_hhᵀ, the gate nonlinearities and the
// state update in one dispatch (rnn_step), and its reverse for BPTT (rnn_step_backward), for
// LSTM (i,f,g,o), GRU (r,z,n; b_hn inside the reset product) and VRNN (tanh), PyTorch's
// conventions. CELL and G (gate count) are override constants; see RnnShape in
// src/backend/mod.rs for the tensor layouts. Each invocation owns one hidden unit j of up to
// BT batch rows of one module, so every weight it loads serves BT rows.

struct Params {
    modules: u32, steps: u32, batch: u32, hidden: u32,
    t: u32, flags: u32, o0: u32, o1: u32,     // flags: bit0 cache/mask, bit1 first reverse step
    o2: u32, o3: u32, o4: u32, o5: u32,
    o6: u32, o7: u32, o8: u32, pad0: u32,
}

var<immediate> p: Params;

override CELL: u32 = 0u;   // 0 LSTM, 1 GRU, 2 VRNN
override G: u32 = 4u;
override WG: u32 = 64u;
const BT: u32 = 4u;

fn sigm(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// ----- forward: bindings xp, w_hh, b_hh (read); hs, cs, cache (read_write)
// offsets: o0 xp, o1 w, o2 b, o3 hs, o4 cs, o5 cache
@group(0) @binding(0) var<storage, read> XP: array<f32>;
@group(0) @binding(1) var<storage, read> W: array<f32>;
@group(0) @binding(2) var<storage, read> BH: array<f32>;
@group(0) @binding(3) var<storage, read_write> HS: array<f32>;
@group(0) @binding(4) var<storage, read_write> CS: array<f32>;
@group(0) @binding(5) var<storage, read_write> CACHE: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn rnn_step(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    let b0 = gid.y * BT;
    let md = gid.z;
    let H = p.hidden;
    let B = p.batch;
    let T = p.steps;
    if (j >= H || b0 >= B) {
        return;
    }
    let gh = G * H;
    // recurrent products of unit j for every gate and BT rows
    var acc: array<array<f32, 4>, 4>;   // [row][gate]
    let wo = p.o1 + md * gh * H;
    let hp = p.o3 + (md * (T + 1u) + p.t) * B * H;
    var rows: array<u32, 4>;
    for (var r = 0u; r < BT; r = r + 1u) {
        rows[r] = hp + min(b0 + r, B - 1u) * H;
        for (var g = 0u; g < 4u; g = g + 1u) {
            acc[r][g] = 0.0;
        }
    }
    for (var k = 0u; k < H; k = k + 1u) {
        let h0 = HS[rows[0] + k];
        let h1 = HS[rows[1] + k];
        let h2 = HS[rows[2] + k];
        let h3 = HS[rows[3] + k];
        for (var g = 0u; g < G; g = g + 1u) {
            let w = W[wo + (g * H + j) * H + k];
            acc[0][g] = fma(h0, w, acc[0][g]);
            acc[1][g] = fma(h1, w, acc[1][g]);
            acc[2][g] = fma(h2, w, acc[2][g]);
            acc[3][g] = fma(h3, w, acc[3][g]);
        }
    }
    let cw = select(4u, 0u, CELL == 2u);
    for (var r = 0u; r < BT; r = r + 1u) {
        let b = b0 + r;
        if (b >= B) {
            break;
        }
        let xo = p.o0 + ((md * T + p.t) * B + b) * gh;
        let bo = p.o2 + md * gh;
        let hi = hp + b * H + j;          // hs[t][b][j]
        let ho = hi + B * H;              // hs[t+1][b][j]
        let ci = p.o5 + ((md * T + p.t) * B + b) * cw * H + j;
        let keep = (p.flags & 1u) != 0u;
        if (CELL == 0u) {
            let i = sigm(XP[xo + j] + BH[bo + j] + acc[r][0]);
            let f = sigm(XP[xo + H + j] + BH[bo + H + j] + acc[r][1]);
            let g = tanh_acc(XP[xo + 2u * H + j] + BH[bo + 2u * H + j] + acc[r][2]);
            let o = sigm(XP[xo + 3u * H + j] + BH[bo + 3u * H + j] + acc[r][3]);
            let csi = p.o4 + (md * (T + 1u) + p.t) * B * H + b * H + j;
            let c = f * CS[csi] + i * g;
            CS[csi + B * H] = c;
            HS[ho] = o * tanh_acc(c);
            if (keep) {
                CACHE[ci] = i;
                CACHE[ci + H] = f;
                CACHE[ci + 2u * H] = g;
                CACHE[ci + 3u * H] = o;
            }
        } else if (CELL == 1u) {
            let rr = sigm(XP[xo + j] + BH[bo + j] + acc[r][0]);
            let z = sigm(XP[xo + H + j] + BH[bo + H + j] + acc[r][1]);
            let hn = BH[bo + 2u * H + j] + acc[r][2];
            let n = tanh_acc(XP[xo + 2u * H + j] + rr * hn);
            HS[ho] = (1.0 - z) * n + z * HS[hi];
            if (keep) {
                CACHE[ci] = rr;
                CACHE[ci + H] = z;
                CACHE[ci + 2u * H] = n;
                CACHE[ci + 3u * H] = hn;
            }
        } else {
            HS[ho] = tanh_acc(XP[xo + j] + BH[bo + j] + acc[r][0]);
        }
    }
}

// ----- backward: bindings dh_out, mask, w_hh, hs, cs, cache (read); dxp, da, carry (read_write)
// offsets: o0 dh_out, o1 mask, o2 w, o3 hs, o4 cs, o5 cache, o6 dxp, o7 da, o8 carry
@group(0) @binding(0) var<storage, read> DH: array<f32>;
@group(0) @binding(1) var<storage, read> MASK: array<f32>;
@group(0) @binding(2) var<storage, read> WB: array<f32>;
@group(0) @binding(3) var<storage, read> HSB: array<f32>;
@group(0) @binding(4) var<storage, read> CSB: array<f32>;
@group(0) @binding(5) var<storage, read> CB: array<f32>;
@group(0) @binding(6) var<storage, read_write> DXP: array<f32>;
@group(0) @binding(7) var<storage, read_write> DA: array<f32>;
@group(0) @binding(8) var<storage, read_write> CARRY: array<f32>;

fn rec_grad(idx: u32) -> f32 {
    if (CELL == 1u) {
        return DA[idx];
    }
    return DXP[idx];
}

@compute @workgroup_size(WG, 1, 1)
fn rnn_step_backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    let b0 = gid.y * BT;
    let md = gid.z;
    let H = p.hidden;
    let B = p.batch;
    let T = p.steps;
    let t = p.t;
    if (j >= H || b0 >= B) {
        return;
    }
    let gh = G * H;
    var dh: array<f32, 4>;
    for (var r = 0u; r < BT; r = r + 1u) {
        dh[r] = 0.0;
    }
    // recurrent gradient from step t+1: Σ_q da[t+1][b][q] · W_hh[q][j]
    if (t + 1u < T) {
        let wo = p.o2 + md * gh * H;
        let ao = select(p.o6, p.o7, CELL == 1u) + (md * T + t + 1u) * B * gh;
        var rows: array<u32, 4>;
        for (var r = 0u; r < BT; r = r + 1u) {
            rows[r] = ao + min(b0 + r, B - 1u) * gh;
        }
        for (var q = 0u; q < gh; q = q + 1u) {
            let w = WB[wo + q * H + j];
            dh[0] = fma(rec_grad(rows[0] + q), w, dh[0]);
            dh[1] = fma(rec_grad(rows[1] + q), w, dh[1]);
            dh[2] = fma(rec_grad(rows[2] + q), w, dh[2]);
            dh[3] = fma(rec_grad(rows[3] + q), w, dh[3]);
        }
    }
    let cw = select(4u, 0u, CELL == 2u);
    for (var r = 0u; r < BT; r = r + 1u) {
        let b = b0 + r;
        if (b >= B) {
            break;
        }
        var m = 1.0;
        if ((p.flags & 1u) != 0u) {
            m = MASK[p.o1 + t * B + b];
        }
        let d0 = dh[r] + m * DH[p.o0 + ((md * T + t) * B + b) * H + j];
        let ci = p.o5 + ((md * T + t) * B + b) * cw * H + j;
        let xi = p.o6 + ((md * T + t) * B + b) * gh + j;
        let ki = p.o8 + (md * B + b) * H + j;
        let hprev = p.o3 + ((md * (T + 1u) + t) * B + b) * H + j;
        if (CELL == 0u) {
            let csi = p.o4 + ((md * (T + 1u) + t) * B + b) * H + j;
            let c_prev = CSB[csi];
            let c = CSB[csi + B * H];
            let i = CB[ci];
            let f = CB[ci + H];
            let g = CB[ci + 2u * H];
            let o = CB[ci + 3u * H];
            let tc = tanh_acc(c);
            let dc = CARRY[ki] + d0 * o * (1.0 - tc * tc);
            DXP[xi] = dc * g * i * (1.0 - i);
            DXP[xi + H] = dc * c_prev * f * (1.0 - f);
            DXP[xi + 2u * H] = dc * i * (1.0 - g * g);
            DXP[xi + 3u * H] = d0 * tc * o * (1.0 - o);
            CARRY[ki] = dc * f;
        } else if (CELL == 1u) {
            let d = d0 + CARRY[ki];
            let rr = CB[ci];
            let z = CB[ci + H];
            let n = CB[ci + 2u * H];
            let hn = CB[ci + 3u * H];
            let hp = HSB[hprev];
            let dn = d * (1.0 - z) * (1.0 - n * n);
            let dz = d * (hp - n) * z * (1.0 - z);
            let dr = dn * hn * rr * (1.0 - rr);
            DXP[xi] = dr;
            DXP[xi + H] = dz;
            DXP[xi + 2u * H] = dn;
            let ai = p.o7 + ((md * T + t) * B + b) * gh + j;
            DA[ai] = dr;
            DA[ai + H] = dz;
            DA[ai + 2u * H] = dn * rr;
            CARRY[ki] = d * z;
        } else {
            let y = HSB[hprev + B * H];
            DXP[xi] = d0 * (1.0 - y * y);
        }
    }
}
