// Optimiser steps over flat parameter views: Adam (PyTorch's bias-corrected form), polyak
// averaging of targets, and in-place gradient-norm clipping.
// Layout: In (read), then P, M, V (read_write); entries use the prefix they need.

struct Params {
    n: u32, in_off: u32, p_off: u32, m_off: u32,
    v_off: u32, a: f32, b: f32, c: f32,
    d: f32, e: f32, pad0: u32, pad1: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> In: array<f32>;
@group(0) @binding(1) var<storage, read_write> P: array<f32>;
@group(0) @binding(2) var<storage, read_write> M: array<f32>;
@group(0) @binding(3) var<storage, read_write> V: array<f32>;

override WG: u32 = 256u;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// a = beta1, b = beta2, c = lr / (1 - beta1^t), d = 1 / sqrt(1 - beta2^t), e = eps.
@compute @workgroup_size(WG, 1, 1)
fn adam(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) {
        return;
    }
    let g = In[p.in_off + i];
    let m = p.a * M[p.m_off + i] + (1.0 - p.a) * g;
    let v = p.b * V[p.v_off + i] + (1.0 - p.b) * g * g;
    M[p.m_off + i] = m;
    V[p.v_off + i] = v;
    P[p.p_off + i] = P[p.p_off + i] - p.c * m / (sqrt(v) * p.d + p.e);
}

// a = rho: P = rho * P + (1 - rho) * In
@compute @workgroup_size(WG, 1, 1)
fn polyak(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) {
        return;
    }
    P[p.p_off + i] = p.a * P[p.p_off + i] + (1.0 - p.a) * In[p.in_off + i];
}

// a = max_norm, m_off = row length, In[in_off + row] = the row's sum of squares:
// P *= min(1, max_norm / norm) per row; a NaN norm spreads.
@compute @workgroup_size(WG, 1, 1)
fn clip_by_norm(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) {
        return;
    }
    let norm = sqrt(In[p.in_off + i / p.m_off]);
    var scale = 1.0;
    if (norm > p.a || is_nan(norm)) {
        scale = p.a / norm;
    }
    P[p.p_off + i] = P[p.p_off + i] * scale;
}
