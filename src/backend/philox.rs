//! Philox4x32-10 (Salmon et al., "Parallel random numbers: as easy as 1, 2, 3", SC'11), the
//! counter-based generator behind [`super::Backend::randn`]. The same code exists in
//! `shaders/random.wgsl`; both follow this definition:
//!
//! - block `j` of stream `key` is `philox4x32_10(counter = [lo(j), hi(j), 0, 0], key = [lo(key), hi(key)])`;
//! - its four words give two Box–Muller pairs: `u = (w >> 8 + 0.5) / 2^24` in (0, 1),
//!   `z0 = sqrt(-2 ln u0) cos(2π u1)`, `z1 = ... sin(2π u1)`, and likewise for words 2, 3;
//! - normal number `i` of a stream is lane `i % 4` of block `i / 4`.
//!
//! Because everything is a pure function of `(key, i)`, a stream can be resumed exactly from
//! its counter (checkpoints store two integers), and GPU and CPU draw the same numbers.

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

#[inline]
fn mulhilo(a: u32, b: u32) -> (u32, u32) {
    let p = (a as u64) * (b as u64);
    ((p >> 32) as u32, p as u32)
}

/// Ten rounds of Philox4x32 on one counter block.
pub fn philox4x32_10(ctr: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = ctr;
    let mut k = key;
    for round in 0..10 {
        if round > 0 {
            k[0] = k[0].wrapping_add(W0);
            k[1] = k[1].wrapping_add(W1);
        }
        let (hi0, lo0) = mulhilo(M0, c[0]);
        let (hi1, lo1) = mulhilo(M1, c[2]);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
    }
    c
}

/// The (0, 1) uniform made from one 32-bit word (24 significant bits, never 0 or 1).
#[inline]
pub fn word_to_unit(w: u32) -> f64 {
    ((w >> 8) as f64 + 0.5) / 16_777_216.0
}

/// Four standard normals of block `block` of stream `key`, computed in f32 arithmetic exactly as
/// the WGSL kernel does (so the two backends agree to float rounding).
pub fn normal_block_f32(key: u64, block: u64) -> [f32; 4] {
    let w = philox4x32_10([block as u32, (block >> 32) as u32, 0, 0], [key as u32, (key >> 32) as u32]);
    let u = |x: u32| (((x >> 8) as f32) + 0.5) / 16_777_216.0;
    let two_pi = std::f32::consts::TAU;
    let r0 = (-2.0 * u(w[0]).ln()).sqrt();
    let r1 = (-2.0 * u(w[2]).ln()).sqrt();
    let (s0, c0) = (two_pi * u(w[1])).sin_cos();
    let (s1, c1) = (two_pi * u(w[3])).sin_cos();
    [r0 * c0, r0 * s0, r1 * c1, r1 * s1]
}

/// Same as [`normal_block_f32`] in f64 arithmetic (for the f64 CPU backend).
pub fn normal_block_f64(key: u64, block: u64) -> [f64; 4] {
    let w = philox4x32_10([block as u32, (block >> 32) as u32, 0, 0], [key as u32, (key >> 32) as u32]);
    let two_pi = std::f64::consts::TAU;
    let r0 = (-2.0 * word_to_unit(w[0]).ln()).sqrt();
    let r1 = (-2.0 * word_to_unit(w[2]).ln()).sqrt();
    let (s0, c0) = (two_pi * word_to_unit(w[1])).sin_cos();
    let (s1, c1) = (two_pi * word_to_unit(w[3])).sin_cos();
    [r0 * c0, r0 * s0, r1 * c1, r1 * s1]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Known-answer vectors from the Random123 distribution (kat_vectors, philox4x32 10).
    #[test]
    fn philox_known_answers() {
        assert_eq!(philox4x32_10([0; 4], [0; 2]), [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]);
        assert_eq!(philox4x32_10([u32::MAX; 4], [u32::MAX; 2]), [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]);
        assert_eq!(
            philox4x32_10([0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344], [0xa4093822, 0x299f31d0]),
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
        );
    }

    #[test]
    fn normals_have_unit_moments() {
        let n = 200_000u64;
        let (mut s, mut s2) = (0.0, 0.0);
        for b in 0..n / 4 {
            for z in normal_block_f64(7, b) {
                s += z;
                s2 += z * z;
            }
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
    }
}
