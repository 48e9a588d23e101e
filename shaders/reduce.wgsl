// Reductions: masked column sums/means over rows (bias gradients, masked losses) and the sum of
// squares of a flat view (gradient norms).

struct Params {
    modules: u32, rows: u32, cols: u32, flags: u32,   // flags: bit0 mean, bit1 accumulate, bit2 mask
    x_off: u32, mask_off: u32, o_off: u32, n: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> X: array<f32>;
@group(0) @binding(1) var<storage, read> Mask: array<f32>;
@group(0) @binding(2) var<storage, read_write> O: array<f32>;

override WG: u32 = 64u;

// Rows are summed per block of this many, then the blocks' sums: one running f32 sum over 2000
// rows (T·B) had a relative error near 8e-7 (each addition rounds at the size of the partial sum),
// blocks cut it to about 2e-7 (numpy, same order of additions). The CPU reference sums in f64.
const SUM_BLOCK: u32 = 64u;

// One invocation per (module, column).
@compute @workgroup_size(WG, 1, 1)
fn sum_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    let md = gid.y;
    if (c >= p.cols) {
        return;
    }
    let has_mask = (p.flags & 4u) != 0u;
    var s = 0.0;
    var w = 0.0;
    for (var r0 = 0u; r0 < p.rows; r0 = r0 + SUM_BLOCK) {
        var bs = 0.0;
        for (var r = r0; r < min(r0 + SUM_BLOCK, p.rows); r = r + 1u) {
            let x = X[p.x_off + (md * p.rows + r) * p.cols + c];
            if (has_mask) {
                let mr = Mask[p.mask_off + r];
                bs = bs + mr * x;
                w = w + mr;
            } else {
                bs = bs + x;
            }
        }
        s = s + bs;
    }
    if ((p.flags & 1u) != 0u) {
        if (!has_mask) {
            w = f32(p.rows);
        }
        s = s / w;
    }
    let oi = p.o_off + md * p.cols + c;
    if ((p.flags & 2u) != 0u) {
        s = s + O[oi];
    }
    O[oi] = s;
}

const RED_WG: u32 = 256u;
var<workgroup> partial: array<f32, 256>;

// One workgroup per row of n elements (grid [rows, 1, 1]): strided partial sums, then a tree in
// workgroup memory.
@compute @workgroup_size(256, 1, 1)
fn sum_squares(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    var s = 0.0;
    let row = p.x_off + wid.x * p.n;
    for (var i = lid.x; i < p.n; i = i + RED_WG) {
        let x = X[row + i];
        s = s + x * x;
    }
    partial[lid.x] = s;
    workgroupBarrier();
    for (var half = RED_WG / 2u; half > 0u; half = half / 2u) {
        if (lid.x < half) {
            partial[lid.x] = partial[lid.x] + partial[lid.x + half];
        }
        workgroupBarrier();
    }
    if (lid.x == 0u) {
        O[p.o_off + wid.x] = partial[0];
    }
}
