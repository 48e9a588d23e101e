// The loss algebra of an update: TD targets, SAC's squashed sample, TD3's smoothed target
// actions, critic and actor losses with their gradients, the temperature step and the window
// statistics. Shapes and the statistics layout: src/backend/losses.rs; CPU twins:
// src/backend/cpu/losses.rs.
//
// One layout for every entry: six reads R0..R5, then three read-write outputs W0..W2 (unused
// slots get dummy buffers); each entry documents which it uses, and `o0..o7` are the element
// offsets of its tensors in that order. Per-seed reductions run one 256-wide workgroup per seed
// (grid [S, 1, 1]); elementwise entries run 1-D grids (i = gid.x + gid.y · nwg.x · 256).

struct Params {
    seeds: u32, critics: u32, rows: u32, act: u32,
    flags: u32, update: u32, pad0: u32, pad1: u32,
    o0: u32, o1: u32, o2: u32, o3: u32,
    o4: u32, o5: u32, o6: u32, o7: u32,
    f0: f32, f1: f32, f2: f32, f3: f32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> R0: array<f32>;
@group(0) @binding(1) var<storage, read> R1: array<f32>;
@group(0) @binding(2) var<storage, read> R2: array<f32>;
@group(0) @binding(3) var<storage, read> R3: array<f32>;
@group(0) @binding(4) var<storage, read> R4: array<f32>;
@group(0) @binding(5) var<storage, read> R5: array<f32>;
@group(0) @binding(6) var<storage, read_write> W0: array<f32>;
@group(0) @binding(7) var<storage, read_write> W1: array<f32>;
@group(0) @binding(8) var<storage, read_write> W2: array<f32>;

const WG: u32 = 256u;
const LOG_STD_MIN: f32 = -20.0;
const LOG_STD_MAX: f32 = 2.0;
const LN_2: f32 = 0.6931472;
const HALF_LN_TAU: f32 = 0.9189385;

// statistics columns (src/backend/losses.rs, mod stat): sum at 2j, count at 2j + 1
const ST_Q1: u32 = 0u;
const ST_Q2: u32 = 1u;
const ST_CORR: u32 = 2u;
const ST_LOSS1: u32 = 3u;
const ST_ACTOR: u32 = 5u;
const ST_ALPHA: u32 = 6u;
const ST_ALPHA_LOSS: u32 = 7u;
const ST_ENTROPY: u32 = 8u;
const ST_DIVERGED_AT: u32 = 18u;
const ST_WIDTH: u32 = 24u;

fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

// clamp that lets NaN through (WGSL's clamp may return a bound)
fn clamp_nan(x: f32, lo: f32, hi: f32) -> f32 {
    return select(clamp(x, lo, hi), x, is_nan(x));
}

fn nan_min(a: f32, b: f32) -> f32 {
    if (is_nan(a) || is_nan(b)) {
        return bitcast<f32>(0x7fc00000u);
    }
    return min(a, b);
}

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

var<workgroup> red: array<vec4<f32>, 256>;

// Sum of `v` over the workgroup, returned to every invocation.
fn wg_sum(lid: u32, v: vec4<f32>) -> vec4<f32> {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (lid < s) {
            red[lid] = red[lid] + red[lid + s];
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

// Statistic j of the row at `base` of the statistics, which every entry binds as W1.
fn add_stat(base: u32, j: u32, v: f32) {
    if (is_finite(v)) {
        W1[base + 2u * j] = W1[base + 2u * j] + v;
        W1[base + 2u * j + 1u] = W1[base + 2u * j + 1u] + 1.0;
    }
}

fn flag(base: u32, what: u32, v: f32) {
    if (!is_finite(v) && W1[base + ST_DIVERGED_AT] == 0.0) {
        W1[base + ST_DIVERGED_AT] = f32(p.update);
        W1[base + ST_DIVERGED_AT + 1u] = f32(what);
        W1[base + ST_DIVERGED_AT + 2u] = v;
    }
}

// R0 q_next [S·K, n], R1 logp [S, n] (flags & 1), R2 log_alpha [S], R3 rew, R4 done; W0 y.
// f0 = gamma.
@compute @workgroup_size(WG, 1, 1)
fn td_target(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c = index(gid, nwg);
    let n = p.rows;
    if (c >= p.seeds * n) {
        return;
    }
    let s = c / n;
    let i = c % n;
    var qmin = bitcast<f32>(0x7f800000u);
    for (var k = 0u; k < p.critics; k = k + 1u) {
        qmin = nan_min(qmin, R0[p.o0 + (s * p.critics + k) * n + i]);
    }
    var soft = 0.0;
    if ((p.flags & 1u) != 0u) {
        soft = exp(R2[p.o2 + s]) * R1[p.o1 + c];
    }
    W0[p.o5 + c] = R3[p.o3 + c] + p.f0 * (1.0 - R4[p.o4 + c]) * (qmin - soft);
}

// R0 head [S, n, 2A], R1 eps [S, n, A]; W0 a [S, n, A], W1 logp [S, n]. One row per invocation.
@compute @workgroup_size(WG, 1, 1)
fn squash(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = index(gid, nwg);
    if (r >= p.seeds * p.rows) {
        return;
    }
    let ad = p.act;
    var logp = 0.0;
    for (var d = 0u; d < ad; d = d + 1u) {
        let mu = R0[p.o0 + r * 2u * ad + d];
        let ls = clamp_nan(R0[p.o0 + r * 2u * ad + ad + d], LOG_STD_MIN, LOG_STD_MAX);
        let e = R1[p.o1 + r * ad + d];
        let u = mu + exp(ls) * e;
        W0[p.o2 + r * ad + d] = tanh_acc(u);
        // log N(u; mu, sigma) - log(1 - tanh(u)^2), the latter as 2(log 2 - u - softplus(-2u))
        let softplus = max(-2.0 * u, 0.0) + log(1.0 + exp(-abs(2.0 * u)));
        logp = logp - 0.5 * e * e - ls - HALF_LN_TAU - 2.0 * (LN_2 - u - softplus);
    }
    W1[p.o3 + r] = logp;
}

// R0 mu, R1 eps; W0 out; rows = elements. f0 = noise scale, f1 = clip.
@compute @workgroup_size(WG, 1, 1)
fn smooth_action(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.rows) {
        return;
    }
    let e = clamp_nan(p.f0 * R1[p.o1 + i], -p.f1, p.f1);
    W0[p.o2 + i] = clamp_nan(R0[p.o0 + i] + e, -1.0, 1.0);
}

// R0 q [S·K, n], R1 y [S, n], R2 w [S, n]; W0 dq [S·K, n], W1 stats. Grid [S].
@compute @workgroup_size(WG, 1, 1)
fn critic_loss(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let lid = lid3.x;
    let s = wid.x;
    let n = p.rows;
    let k2 = p.critics == 2u;
    let q1o = p.o0 + s * p.critics * n;
    let q2o = q1o + n;
    // pass 1: weighted sums for the losses and means; plain sums over valid cells for r
    var a = vec4<f32>(0.0); // Σw q1, Σw q2, Σw e1², Σw e2²
    var b = vec4<f32>(0.0); // Σ q1, Σ q2, valid cells, Σ w   (valid: w > 0)
    for (var i = lid; i < n; i = i + WG) {
        let wi = R2[p.o2 + s * n + i];
        let yi = R1[p.o1 + s * n + i];
        let q1 = R0[q1o + i];
        let e1 = q1 - yi;
        W0[p.o3 + s * p.critics * n + i] = 2.0 * wi * e1;
        var q2 = 0.0;
        var e2 = 0.0;
        if (k2) {
            q2 = R0[q2o + i];
            e2 = q2 - yi;
            W0[p.o3 + (s * p.critics + 1u) * n + i] = 2.0 * wi * e2;
        }
        a = a + vec4<f32>(wi * q1, wi * q2, wi * e1 * e1, wi * e2 * e2);
        if (wi > 0.0) {
            b = b + vec4<f32>(q1, q2, 1.0, wi);
        }
    }
    a = wg_sum(lid, a);
    b = wg_sum(lid, b);
    // pass 2: centred sums for Pearson's r
    let cnt = max(b.z, 1.0);
    let m1 = b.x / cnt;
    let m2 = b.y / cnt;
    var c = vec4<f32>(0.0); // Σ d1 d2, Σ d1², Σ d2²
    for (var i = lid; i < n; i = i + WG) {
        if (R2[p.o2 + s * n + i] > 0.0) {
            let d1 = R0[q1o + i] - m1;
            var d2 = 0.0;
            if (k2) {
                d2 = R0[q2o + i] - m2;
            }
            c = c + vec4<f32>(d1 * d2, d1 * d1, d2 * d2, 0.0);
        }
    }
    c = wg_sum(lid, c);
    if (lid != 0u || b.w <= 0.0) {
        return;
    }
    let base = p.o4 + s * ST_WIDTH;
    add_stat(base, ST_Q1, a.x);
    add_stat(base, ST_LOSS1, a.z);
    if (k2) {
        add_stat(base, ST_Q2, a.y);
        add_stat(base, ST_LOSS1 + 1u, a.w);
        if (b.z >= 2.0 && c.y > 0.0 && c.z > 0.0) {
            add_stat(base, ST_CORR, c.x / sqrt(c.y * c.z));
        }
    }
    flag(base, 1u, a.z);
    if (k2) {
        flag(base, 2u, a.w);
    }
}

// R0 qa [S·K, n], R1 logp [S, n] (flags & 1), R2 log_alpha [S], R3 w [S, n]; W0 dqa [S·K, n],
// W1 stats. flags & 2: the smaller of twin critics. Grid [S].
@compute @workgroup_size(WG, 1, 1)
fn actor_loss(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let lid = lid3.x;
    let s = wid.x;
    let n = p.rows;
    let k2 = p.critics == 2u;
    let has_logp = (p.flags & 1u) != 0u;
    let twin_min = (p.flags & 2u) != 0u && k2;
    let q1o = s * p.critics * n;
    var acc = vec4<f32>(0.0); // Σ w q_chosen, Σ w logp, Σ w
    for (var i = lid; i < n; i = i + WG) {
        let wi = R3[p.o3 + s * n + i];
        let q1 = R0[p.o0 + q1o + i];
        var q = q1;
        var pick = 0u;
        if (k2) {
            let q2 = R0[p.o0 + q1o + n + i];
            if (twin_min && q2 < q1) {
                pick = 1u;
                q = q2;
            }
            W0[p.o4 + q1o + n + i] = select(0.0, -wi, pick == 1u);
        }
        W0[p.o4 + q1o + i] = select(0.0, -wi, pick == 0u);
        var lp = 0.0;
        if (has_logp) {
            lp = wi * R1[p.o1 + s * n + i];
        }
        acc = acc + vec4<f32>(wi * q, lp, wi, 0.0);
    }
    acc = wg_sum(lid, acc);
    if (lid != 0u || acc.z <= 0.0) {
        return;
    }
    let base = p.o5 + s * ST_WIDTH;
    var loss = -acc.x;
    if (has_logp) {
        loss = loss + exp(R2[p.o2 + s]) * acc.y;
        add_stat(base, ST_ENTROPY, -acc.y);
    }
    add_stat(base, ST_ACTOR, loss);
    flag(base, 3u, loss);
}

// R0 dxa [S·K, n, A]; SAC (flags & 1): R1 head [S, n, 2A], R2 eps, R3 a [S, n, A],
// R4 log_alpha [S], R5 w [S, n]; W0 dout ([S, n, A], SAC: [S, n, 2A]). One element of `a` each.
@compute @workgroup_size(WG, 1, 1)
fn actor_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = index(gid, nwg);
    let n = p.rows;
    let ad = p.act;
    if (e >= p.seeds * n * ad) {
        return;
    }
    let s = e / (n * ad);
    let id = e % (n * ad); // row · A + d within the seed
    var da = 0.0;
    for (var k = 0u; k < p.critics; k = k + 1u) {
        da = da + R0[p.o0 + (s * p.critics + k) * n * ad + id];
    }
    if ((p.flags & 1u) == 0u) {
        W0[p.o6 + e] = da;
        return;
    }
    let r = e / ad; // row over all seeds
    let d = e % ad;
    let al = exp(R4[p.o4 + s]);
    let wi = R5[p.o5 + r];
    let ai = R3[p.o3 + e];
    let raw = R1[p.o1 + r * 2u * ad + ad + d];
    let du = da * (1.0 - ai * ai) + al * wi * 2.0 * ai;
    W0[p.o6 + r * 2u * ad + d] = du;
    var dls = 0.0;
    if (raw >= LOG_STD_MIN && raw <= LOG_STD_MAX) {
        dls = du * exp(raw) * R2[p.o2 + e] - al * wi;
    }
    W0[p.o6 + r * 2u * ad + ad + d] = dls;
}

// R0 logp [S, n], R1 w_alpha [S, n]; W0 log_alpha [S], W1 stats, W2 alpha_opt [S, 3]
// (m, v, steps). o0..o4: logp, w_alpha, log_alpha, alpha_opt, stats. f0 = lr, f1 = target entropy, flags & 1: take the Adam step. Grid [S].
@compute @workgroup_size(WG, 1, 1)
fn alpha_step(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let lid = lid3.x;
    let s = wid.x;
    let n = p.rows;
    var acc = vec4<f32>(0.0); // Σ w (−logp − H̄), Σ w
    for (var i = lid; i < n; i = i + WG) {
        let wi = R1[p.o1 + s * n + i];
        acc = acc + vec4<f32>(wi * (-R0[p.o0 + s * n + i] - p.f1), wi, 0.0, 0.0);
    }
    acc = wg_sum(lid, acc);
    if (lid != 0u || acc.y <= 0.0) {
        return;
    }
    let g = acc.x;
    var la = W0[p.o2 + s];
    let base = p.o4 + s * ST_WIDTH;
    add_stat(base, ST_ALPHA_LOSS, la * g);
    if ((p.flags & 1u) != 0u) {
        let o = p.o3 + 3u * s;
        let k = W2[o + 2u] + 1.0;
        let m = 0.9 * W2[o] + 0.1 * g;
        let v = 0.999 * W2[o + 1u] + 0.001 * g * g;
        W2[o] = m;
        W2[o + 1u] = v;
        W2[o + 2u] = k;
        let mh = m / (1.0 - pow(0.9, k));
        let vh = v / (1.0 - pow(0.999, k));
        la = la - p.f0 * mh / (sqrt(vh) + 1e-8);
        W0[p.o2 + s] = la;
    }
    add_stat(base, ST_ALPHA, exp(la));
}
