// Math shared by every kernel file: prepended to each of them (backend::gpu::SHADERS).

// By bit pattern: shader compilers may assume `x == x` and fold `x != x` away.
fn is_nan(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u;
}

// tanh to about 1e-7 relative error everywhere, NaN passing through. The built-in loses up to
// ~1e-5 near 0 (lavapipe computes (e^2x - 1)/(e^2x + 1), which cancels). Below |x| = 0.4 the odd
// Taylor series to x^11; above, 1 - 2/(e^{2|x|} + 1) with |x| capped at 10 (tanh is 1 in f32
// there), so no infinity is ever divided. The CPU twin is `scalar::fast_tanh_f32`.
fn tanh_acc(x: f32) -> f32 {
    let a = abs(x);
    let a2 = a * a;
    var p = -1382.0 / 155925.0;
    p = p * a2 + 62.0 / 2835.0;
    p = p * a2 - 17.0 / 315.0;
    p = p * a2 + 2.0 / 15.0;
    p = p * a2 - 1.0 / 3.0;
    let small = a + a * a2 * p;
    let big = 1.0 - 2.0 / (exp(2.0 * min(a, 10.0)) + 1.0);
    let t = select(big, small, a < 0.4);
    return select(select(t, -t, x < 0.0), x, is_nan(x));
}

