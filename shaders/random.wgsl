// Standard normal noise from Philox4x32-10 (see src/backend/philox.rs for the definition both
// backends share). Element i of the output is normal number (counter + i) of stream `key`
// (`randn`), or element (s, i) of stream K[s] (`randn_streams`: the key of seed s as four
// 16-bit words K[4s .. 4s + 4], low word first; randn binds a dummy there).

struct Params {
    n: u32, o_off: u32, key_lo: u32, key_hi: u32,
    ctr_lo: u32, ctr_hi: u32, seeds: u32, k_off: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> K: array<f32>;
@group(0) @binding(1) var<storage, read_write> O: array<f32>;

override WG: u32 = 256u;

// (hi, lo) of the 64-bit product, from 16-bit halves (WGSL has no 64-bit integers).
fn mulhilo(a: u32, b: u32) -> vec2<u32> {
    let al = a & 0xffffu;
    let ah = a >> 16u;
    let bl = b & 0xffffu;
    let bh = b >> 16u;
    let ll = al * bl;
    let lh = al * bh;
    let hl = ah * bl;
    let hh = ah * bh;
    let cross = (ll >> 16u) + (lh & 0xffffu) + (hl & 0xffffu);
    let hi = hh + (lh >> 16u) + (hl >> 16u) + (cross >> 16u);
    return vec2<u32>(hi, a * b);
}

fn philox(ctr_in: vec4<u32>, key_in: vec2<u32>) -> vec4<u32> {
    var c = ctr_in;
    var k = key_in;
    for (var round = 0u; round < 10u; round = round + 1u) {
        if (round > 0u) {
            k = k + vec2<u32>(0x9E3779B9u, 0xBB67AE85u);
        }
        let p0 = mulhilo(0xD2511F53u, c.x);
        let p1 = mulhilo(0xCD9E8D57u, c.z);
        c = vec4<u32>(p1.x ^ c.y ^ k.x, p1.y, p0.x ^ c.w ^ k.y, p0.y);
    }
    return c;
}

fn unit(w: u32) -> f32 {
    return (f32(w >> 8u) + 0.5) / 16777216.0;
}

// Normal number (counter + i) of stream `key`.
fn normal(i: u32, key: vec2<u32>) -> f32 {
    // 64-bit index = counter + i
    let lo = p.ctr_lo + i;
    let hi = p.ctr_hi + select(0u, 1u, lo < p.ctr_lo);
    let block = vec2<u32>((lo >> 2u) | (hi << 30u), hi >> 2u);
    let lane = lo & 3u;
    let w = philox(vec4<u32>(block.x, block.y, 0u, 0u), key);
    var u0 = unit(w.x);
    var u1 = unit(w.y);
    if (lane >= 2u) {
        u0 = unit(w.z);
        u1 = unit(w.w);
    }
    let r = sqrt(-2.0 * log(u0));
    let angle = 6.2831855 * u1;
    var z = r * cos(angle);
    if ((lane & 1u) == 1u) {
        z = r * sin(angle);
    }
    return z;
}

@compute @workgroup_size(WG, 1, 1)
fn randn(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= p.n) {
        return;
    }
    O[p.o_off + i] = normal(i, vec2<u32>(p.key_lo, p.key_hi));
}

// n = elements per seed; the grid covers seeds · n.
@compute @workgroup_size(WG, 1, 1)
fn randn_streams(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * WG;
    if (e >= p.n * p.seeds) {
        return;
    }
    let s = e / p.n;
    let k = p.k_off + 4u * s;
    let key = vec2<u32>(u32(K[k]) | (u32(K[k + 1u]) << 16u), u32(K[k + 2u]) | (u32(K[k + 3u]) << 16u));
    O[p.o_off + e] = normal(e % p.n, key);
}
