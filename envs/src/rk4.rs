//! Classic fourth-order Runge–Kutta for the two-degree-of-freedom models (cartpole, reacher):
//! state `[q1, q2, q̇1, q̇2]`, dynamics given as the joint accelerations of a state.

/// One RK4 step of length `dt`; `accel(state)` returns `[q̈1, q̈2]`.
#[inline]
pub fn rk4_2dof(s: &mut [f64; 4], dt: f64, accel: impl Fn(&[f64; 4]) -> [f64; 2]) {
    let d = |x: &[f64; 4]| {
        let q = accel(x);
        [x[2], x[3], q[0], q[1]]
    };
    let k1 = d(s);
    let k2 = d(&add(s, &k1, 0.5 * dt));
    let k3 = d(&add(s, &k2, 0.5 * dt));
    let k4 = d(&add(s, &k3, dt));
    for i in 0..4 {
        s[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

#[inline]
fn add(s: &[f64; 4], k: &[f64; 4], h: f64) -> [f64; 4] {
    [s[0] + h * k[0], s[1] + h * k[1], s[2] + h * k[2], s[3] + h * k[3]]
}
