// Elementwise ops over flat views: fill, unary (relu, tanh, sigmoid, scale), binary (add, sub,
// mul and the activation backward passes written in terms of the forward output y).
// Every entry point uses the same layout: x (read), y (read), o (read_write); unused bindings
// get a dummy buffer.

struct Params {
    n: u32, op: u32, x_off: u32, y_off: u32,
    o_off: u32, scalar: f32, pad0: u32, pad1: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> X: array<f32>;
@group(0) @binding(1) var<storage, read> Y: array<f32>;
@group(0) @binding(2) var<storage, read_write> O: array<f32>;

override WG: u32 = 256u;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@compute @workgroup_size(WG, 1, 1)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i < p.n) {
        O[p.o_off + i] = p.scalar;
    }
}

@compute @workgroup_size(WG, 1, 1)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) {
        return;
    }
    let x = X[p.x_off + i];
    var r = x;
    switch p.op {
        case 0u: { r = select(0.0, x, x > 0.0 || is_nan(x)); }   // relu, NaN passes
        case 1u: { r = tanh_acc(x); }
        case 2u: { r = 1.0 / (1.0 + exp(-x)); }
        default: { r = p.scalar * x; }                           // scale
    }
    O[p.o_off + i] = r;
}

@compute @workgroup_size(WG, 1, 1)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if (i >= p.n) {
        return;
    }
    let a = X[p.x_off + i];
    let b = Y[p.y_off + i];
    var r = 0.0;
    switch p.op {
        case 0u: { r = a + b; }
        case 1u: { r = a - b; }
        case 2u: { r = a * b; }
        case 3u: {                                               // relu backward: dy, y
            // a NaN dy or y stays visible (a * 0.0 would be folded to 0 by the compiler)
            if (b > 0.0 || is_nan(a)) { r = a; } else if (is_nan(b)) { r = b; } else { r = 0.0; }
        }
        case 4u: { r = a * (1.0 - b * b); }                      // tanh backward
        default: { r = a * b * (1.0 - b); }                      // sigmoid backward
    }
    O[p.o_off + i] = r;
}
