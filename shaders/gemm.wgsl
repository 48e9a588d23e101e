// Module-batched GEMM: C[md] = act(op(A[md]) · op(B[md]) + bias[md]), or C[md] += op(A)·op(B).
//
// Operands are addressed through element strides (row, column, module), so transposes, shared
// operands (module stride 0) and views into parameter buffers need no copies.
//
// Two kernels, same contract:
// - gemm_reg: every invocation owns a 4x4 output block in registers; no workgroup memory, no
//   barriers. Fastest on lavapipe (a CPU), where barriers are expensive.
// - gemm_tiled: 64x64 output tile per workgroup of 16x16 invocations (4x4 each), K staged in
//   16-deep slices through workgroup memory. The shape real GPUs want.

struct Params {
    m: u32, n: u32, k: u32, flags: u32,       // flags: bit0 accumulate, bit1 bias, bits 4..7 activation
    a_off: u32, a_rs: u32, a_cs: u32, a_ms: u32,
    b_off: u32, b_rs: u32, b_cs: u32, b_ms: u32,
    c_off: u32, bias_off: u32, bias_ms: u32, pad0: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> A: array<f32>;
@group(0) @binding(1) var<storage, read> B: array<f32>;
@group(0) @binding(2) var<storage, read> Bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> C: array<f32>;

override WG_X: u32 = 16u;
override WG_Y: u32 = 4u;

fn activate(x: f32) -> f32 {
    let act = (p.flags >> 4u) & 15u;
    if (act == 1u) {
        // NaN-propagating ReLU: max(x, 0) may drop a NaN.
        return select(0.0, x, x > 0.0 || is_nan(x));
    }
    if (act == 2u) {
        return tanh_acc(x);
    }
    return x;
}

fn store(md: u32, row: u32, col: u32, acc: f32) {
    if (row >= p.m || col >= p.n) {
        return;
    }
    let ci = p.c_off + md * p.m * p.n + row * p.n + col;
    var v = acc;
    if ((p.flags & 1u) != 0u) {
        v = v + C[ci];
    }
    if ((p.flags & 2u) != 0u) {
        v = v + Bias[p.bias_off + md * p.bias_ms + col];
    }
    C[ci] = activate(v);
}

fn store_block(md: u32, row0: u32, col0: u32, a0: vec4<f32>, a1: vec4<f32>, a2: vec4<f32>, a3: vec4<f32>) {
    for (var j = 0u; j < 4u; j = j + 1u) {
        store(md, row0, col0 + j, a0[j]);
        store(md, row0 + 1u, col0 + j, a1[j]);
        store(md, row0 + 2u, col0 + j, a2[j]);
        store(md, row0 + 3u, col0 + j, a3[j]);
    }
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn gemm_reg(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col0 = gid.x * 4u;
    let row0 = gid.y * 4u;
    let md = gid.z;
    if (col0 >= p.n || row0 >= p.m) {
        return;
    }
    // Out-of-range rows/columns are clamped to valid ones: their results are computed but
    // never stored, which keeps the inner loop free of branches.
    let ab = p.a_off + md * p.a_ms;
    let bb = p.b_off + md * p.b_ms;
    let r0 = min(row0, p.m - 1u) * p.a_rs;
    let r1 = min(row0 + 1u, p.m - 1u) * p.a_rs;
    let r2 = min(row0 + 2u, p.m - 1u) * p.a_rs;
    let r3 = min(row0 + 3u, p.m - 1u) * p.a_rs;
    let c0 = min(col0, p.n - 1u) * p.b_cs;
    let c1 = min(col0 + 1u, p.n - 1u) * p.b_cs;
    let c2 = min(col0 + 2u, p.n - 1u) * p.b_cs;
    let c3 = min(col0 + 3u, p.n - 1u) * p.b_cs;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < p.k; kk = kk + 1u) {
        let ak = ab + kk * p.a_cs;
        let bk = bb + kk * p.b_rs;
        let b = vec4<f32>(B[bk + c0], B[bk + c1], B[bk + c2], B[bk + c3]);
        acc0 = fma(vec4<f32>(A[ak + r0]), b, acc0);
        acc1 = fma(vec4<f32>(A[ak + r1]), b, acc1);
        acc2 = fma(vec4<f32>(A[ak + r2]), b, acc2);
        acc3 = fma(vec4<f32>(A[ak + r3]), b, acc3);
    }
    store_block(md, row0, col0, acc0, acc1, acc2, acc3);
}

const TILE: u32 = 64u;
const BK: u32 = 16u;
var<workgroup> As: array<f32, 1024>; // [BK][TILE]: As[kk * TILE + row]
var<workgroup> Bs: array<f32, 1024>; // [BK][TILE]: Bs[kk * TILE + col]

@compute @workgroup_size(16, 16, 1)
fn gemm_tiled(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let tid = lid.y * 16u + lid.x;
    let row_base = wid.y * TILE;
    let col_base = wid.x * TILE;
    let md = wid.z;
    let ab = p.a_off + md * p.a_ms;
    let bb = p.b_off + md * p.b_ms;
    // Walk the contiguous dimension of each operand with consecutive invocations (coalescing).
    let a_k_fast = p.a_cs == 1u;
    let b_n_fast = p.b_cs == 1u;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var k0 = 0u; k0 < p.k; k0 = k0 + BK) {
        for (var l = 0u; l < 4u; l = l + 1u) {
            let e = tid + l * 256u;
            var kk = e / TILE;
            var rr = e % TILE;
            if (a_k_fast) {
                kk = e % BK;
                rr = e / BK;
            }
            let gr = row_base + rr;
            let gk = k0 + kk;
            var av = 0.0;
            if (gr < p.m && gk < p.k) {
                av = A[ab + gr * p.a_rs + gk * p.a_cs];
            }
            As[kk * TILE + rr] = av;
            var bkk = e % BK;
            var cc = e / BK;
            if (b_n_fast) {
                bkk = e / TILE;
                cc = e % TILE;
            }
            let gc = col_base + cc;
            let gbk = k0 + bkk;
            var bv = 0.0;
            if (gc < p.n && gbk < p.k) {
                bv = B[bb + gbk * p.b_rs + gc * p.b_cs];
            }
            Bs[bkk * TILE + cc] = bv;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk = kk + 1u) {
            let ar = kk * TILE + lid.y * 4u;
            let bc = kk * TILE + lid.x * 4u;
            let b = vec4<f32>(Bs[bc], Bs[bc + 1u], Bs[bc + 2u], Bs[bc + 3u]);
            acc0 = fma(vec4<f32>(As[ar]), b, acc0);
            acc1 = fma(vec4<f32>(As[ar + 1u]), b, acc1);
            acc2 = fma(vec4<f32>(As[ar + 2u]), b, acc2);
            acc3 = fma(vec4<f32>(As[ar + 3u]), b, acc3);
        }
        workgroupBarrier();
    }
    store_block(md, row_base + lid.y * 4u, col_base + lid.x * 4u, acc0, acc1, acc2, acc3);
}

// ---------------------------------------------------------------------------------------------
// vec4 register kernels for the three layouts training uses (chosen by the host when strides,
// offsets and sizes are multiples of 4; everything else takes gemm_reg). No workgroup memory.
//   nn: A k-contiguous, B n-contiguous          (x · W for [in, out] weights; dX = dY · W)
//   nt: A k-contiguous, B k-contiguous ([n, k])  (x · Wᵀ, PyTorch's Linear forward)
//   tn: A m-contiguous ([k, m]), B n-contiguous  (dW = dYᵀ · X)
// Same bindings as above, viewed as vec4 (each entry point uses one view only).

@group(0) @binding(0) var<storage, read> A4: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> B4: array<vec4<f32>>;

@compute @workgroup_size(WG_X, WG_Y, 1)
fn gemm_nn4(@builtin(global_invocation_id) gid: vec3<u32>) {
    // 4 rows x 8 columns per invocation
    let col0 = gid.x * 8u;
    let row0 = gid.y * 4u;
    let md = gid.z;
    if (col0 >= p.n || row0 >= p.m) {
        return;
    }
    let ab = (p.a_off + md * p.a_ms) / 4u;
    let bb = (p.b_off + md * p.b_ms) / 4u;
    let ars = p.a_rs / 4u;
    let brs = p.b_rs / 4u;
    let r0 = ab + min(row0, p.m - 1u) * ars;
    let r1 = ab + min(row0 + 1u, p.m - 1u) * ars;
    let r2 = ab + min(row0 + 2u, p.m - 1u) * ars;
    let r3 = ab + min(row0 + 3u, p.m - 1u) * ars;
    let cq0 = col0 / 4u;
    let cq1 = min(col0 + 4u, p.n - 4u) / 4u;
    var a00 = vec4<f32>(0.0); var a01 = vec4<f32>(0.0);
    var a10 = vec4<f32>(0.0); var a11 = vec4<f32>(0.0);
    var a20 = vec4<f32>(0.0); var a21 = vec4<f32>(0.0);
    var a30 = vec4<f32>(0.0); var a31 = vec4<f32>(0.0);
    for (var kq = 0u; kq < p.k / 4u; kq = kq + 1u) {
        let x0 = A4[r0 + kq];
        let x1 = A4[r1 + kq];
        let x2 = A4[r2 + kq];
        let x3 = A4[r3 + kq];
        for (var j = 0u; j < 4u; j = j + 1u) {
            let brow = bb + (kq * 4u + j) * brs;
            let b0 = B4[brow + cq0];
            let b1 = B4[brow + cq1];
            a00 = fma(vec4<f32>(x0[j]), b0, a00); a01 = fma(vec4<f32>(x0[j]), b1, a01);
            a10 = fma(vec4<f32>(x1[j]), b0, a10); a11 = fma(vec4<f32>(x1[j]), b1, a11);
            a20 = fma(vec4<f32>(x2[j]), b0, a20); a21 = fma(vec4<f32>(x2[j]), b1, a21);
            a30 = fma(vec4<f32>(x3[j]), b0, a30); a31 = fma(vec4<f32>(x3[j]), b1, a31);
        }
    }
    store_block(md, row0, col0, a00, a10, a20, a30);
    if (col0 + 4u < p.n) {
        store_block(md, row0, col0 + 4u, a01, a11, a21, a31);
    }
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn gemm_nt4(@builtin(global_invocation_id) gid: vec3<u32>) {
    // 4 rows x 4 columns per invocation, dot products along k
    let col0 = gid.x * 4u;
    let row0 = gid.y * 4u;
    let md = gid.z;
    if (col0 >= p.n || row0 >= p.m) {
        return;
    }
    let ab = (p.a_off + md * p.a_ms) / 4u;
    let bb = (p.b_off + md * p.b_ms) / 4u;
    let ars = p.a_rs / 4u;
    let bcs = p.b_cs / 4u;
    let r0 = ab + min(row0, p.m - 1u) * ars;
    let r1 = ab + min(row0 + 1u, p.m - 1u) * ars;
    let r2 = ab + min(row0 + 2u, p.m - 1u) * ars;
    let r3 = ab + min(row0 + 3u, p.m - 1u) * ars;
    let c0 = bb + min(col0, p.n - 1u) * bcs;
    let c1 = bb + min(col0 + 1u, p.n - 1u) * bcs;
    let c2 = bb + min(col0 + 2u, p.n - 1u) * bcs;
    let c3 = bb + min(col0 + 3u, p.n - 1u) * bcs;
    var s00 = vec4<f32>(0.0); var s01 = vec4<f32>(0.0); var s02 = vec4<f32>(0.0); var s03 = vec4<f32>(0.0);
    var s10 = vec4<f32>(0.0); var s11 = vec4<f32>(0.0); var s12 = vec4<f32>(0.0); var s13 = vec4<f32>(0.0);
    var s20 = vec4<f32>(0.0); var s21 = vec4<f32>(0.0); var s22 = vec4<f32>(0.0); var s23 = vec4<f32>(0.0);
    var s30 = vec4<f32>(0.0); var s31 = vec4<f32>(0.0); var s32 = vec4<f32>(0.0); var s33 = vec4<f32>(0.0);
    for (var kq = 0u; kq < p.k / 4u; kq = kq + 1u) {
        let x0 = A4[r0 + kq]; let x1 = A4[r1 + kq]; let x2 = A4[r2 + kq]; let x3 = A4[r3 + kq];
        let w0 = B4[c0 + kq]; let w1 = B4[c1 + kq]; let w2 = B4[c2 + kq]; let w3 = B4[c3 + kq];
        s00 = fma(x0, w0, s00); s01 = fma(x0, w1, s01); s02 = fma(x0, w2, s02); s03 = fma(x0, w3, s03);
        s10 = fma(x1, w0, s10); s11 = fma(x1, w1, s11); s12 = fma(x1, w2, s12); s13 = fma(x1, w3, s13);
        s20 = fma(x2, w0, s20); s21 = fma(x2, w1, s21); s22 = fma(x2, w2, s22); s23 = fma(x2, w3, s23);
        s30 = fma(x3, w0, s30); s31 = fma(x3, w1, s31); s32 = fma(x3, w2, s32); s33 = fma(x3, w3, s33);
    }
    let one = vec4<f32>(1.0);
    store_block(md, row0, col0,
        vec4<f32>(dot(s00, one), dot(s01, one), dot(s02, one), dot(s03, one)),
        vec4<f32>(dot(s10, one), dot(s11, one), dot(s12, one), dot(s13, one)),
        vec4<f32>(dot(s20, one), dot(s21, one), dot(s22, one), dot(s23, one)),
        vec4<f32>(dot(s30, one), dot(s31, one), dot(s32, one), dot(s33, one)));
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn gemm_tn4(@builtin(global_invocation_id) gid: vec3<u32>) {
    // 4 rows x 8 columns per invocation, outer products along k
    let col0 = gid.x * 8u;
    let row0 = gid.y * 4u;
    let md = gid.z;
    if (col0 >= p.n || row0 >= p.m) {
        return;
    }
    let ab = (p.a_off + md * p.a_ms) / 4u;
    let bb = (p.b_off + md * p.b_ms) / 4u;
    let acs = p.a_cs / 4u;
    let brs = p.b_rs / 4u;
    let rq = row0 / 4u;
    let cq0 = col0 / 4u;
    let cq1 = min(col0 + 4u, p.n - 4u) / 4u;
    var a00 = vec4<f32>(0.0); var a01 = vec4<f32>(0.0);
    var a10 = vec4<f32>(0.0); var a11 = vec4<f32>(0.0);
    var a20 = vec4<f32>(0.0); var a21 = vec4<f32>(0.0);
    var a30 = vec4<f32>(0.0); var a31 = vec4<f32>(0.0);
    for (var kk = 0u; kk < p.k; kk = kk + 1u) {
        let x = A4[ab + kk * acs + rq];
        let brow = bb + kk * brs;
        let b0 = B4[brow + cq0];
        let b1 = B4[brow + cq1];
        a00 = fma(vec4<f32>(x.x), b0, a00); a01 = fma(vec4<f32>(x.x), b1, a01);
        a10 = fma(vec4<f32>(x.y), b0, a10); a11 = fma(vec4<f32>(x.y), b1, a11);
        a20 = fma(vec4<f32>(x.z), b0, a20); a21 = fma(vec4<f32>(x.z), b1, a21);
        a30 = fma(vec4<f32>(x.w), b0, a30); a31 = fma(vec4<f32>(x.w), b1, a31);
    }
    store_block(md, row0, col0, a00, a10, a20, a30);
    if (col0 + 4u < p.n) {
        store_block(md, row0, col0 + 4u, a01, a11, a21, a31);
    }
}
