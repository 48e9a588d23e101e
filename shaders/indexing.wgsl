// Data movement along features and rows: copy_cols (concat / slice) and gather_rows.
// Layout: src (read), idx (read, u32), dst (read_write).

struct Params {
    rows: u32, ncols: u32, src_off: u32, src_stride: u32,
    dst_off: u32, dst_stride: u32, pad0: u32, pad1: u32,
}

var<immediate> p: Params;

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
