// Data movement along features and rows: copy_cols (concat / slice) and gather_rows.
// Layout: src (read), idx (read, u32), dst (read_write).

struct Params {
    rows: u32, ncols: u32, src_off: u32, src_stride: u32,
    dst_off: u32, dst_stride: u32, pad0: u32, pad1: u32,
}

var<immediate> p: Params;

// copy_blocks: a strided 4-D copy or fill (`fill` = 1: write `value`, no source).
struct BlockParams {
    dims: vec4<u32>,
    src_off: u32, s0: u32, s1: u32, s2: u32,
    dst_off: u32, t0: u32, t1: u32, t2: u32,
    value: f32, fill: u32, pad0: u32, pad1: u32,
}

var<immediate> q: BlockParams;

@group(0) @binding(0) var<storage, read> Src: array<f32>;
@group(0) @binding(1) var<storage, read> Idx: array<u32>;
@group(0) @binding(2) var<storage, read_write> Dst: array<f32>;

override WG: u32 = 256u;

// dst[r, j] = src[r, j] over `rows` x `ncols`, offsets already include the column starts.
@compute @workgroup_size(WG, 1, 1)
fn copy_cols(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= p.rows * p.ncols) {
        return;
    }
    let r = i / p.ncols;
    let j = i % p.ncols;
    Dst[p.dst_off + r * p.dst_stride + j] = Src[p.src_off + r * p.src_stride + j];
}

// dst[r, j] = src[idx[r], j]
@compute @workgroup_size(WG, 1, 1)
fn gather_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= p.rows * p.ncols) {
        return;
    }
    let r = i / p.ncols;
    let j = i % p.ncols;
    Dst[p.dst_off + r * p.dst_stride + j] = Src[p.src_off + Idx[r] * p.src_stride + j];
}

// dst[i·t0 + j·t1 + k·t2 + l] = src[i·s0 + j·s1 + k·s2 + l] (or value) for (i, j, k, l) < dims
@compute @workgroup_size(WG, 1, 1)
fn copy_blocks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = q.dims.x * q.dims.y * q.dims.z * q.dims.w;
    let e = gid.x + gid.y * nwg.x * WG;
    if (e >= n) {
        return;
    }
    let l = e % q.dims.w;
    let r = e / q.dims.w;
    let k = r % q.dims.z;
    let r2 = r / q.dims.z;
    let j = r2 % q.dims.y;
    let i = r2 / q.dims.y;
    let d = q.dst_off + i * q.t0 + j * q.t1 + k * q.t2 + l;
    if (q.fill == 1u) {
        Dst[d] = q.value;
    } else {
        Dst[d] = Src[q.src_off + i * q.s0 + j * q.s1 + k * q.s2 + l];
    }
}
