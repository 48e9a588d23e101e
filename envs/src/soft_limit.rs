//! MuJoCo's soft joint limit for a single scalar dof, as read from the loaded models
//! (reference-spec Addendum).
//!
//! With violation `r < 0` (`r = upper − q` on the upper side, `q − lower` on the lower side),
//! constraint Jacobian `J = ∓1` and constraint velocity `v = J·q̇`:
//! - impedance `d` rises from `solimp[0]` at `r = 0` to `solimp[1]` at `|r| ≥ solimp[2]` along
//!   solimp's two-piece power sigmoid (midpoint `solimp[3]`, power `solimp[4]`);
//! - reference acceleration `aref = −(2/(d_max·tc))·v − (d/(d_max²·tc²·ζ²))·r`, `d_max = solimp[1]`;
//! - regulariser `R = (1 − d)/d · invweight0` (`invweight0` = the dof's `M⁻¹` diagonal at `qpos0`);
//! - constraint force `f = max(0, (aref − J·qacc₀)/(J M⁻¹ Jᵀ + R))`, generalised force `Jᵀ f`.
//!
//! The caller evaluates it afresh at every Runge–Kutta stage, as MuJoCo does.

/// MuJoCo's default `solimp`.
pub const DEFAULT_SOLIMP: [f64; 5] = [0.9, 0.95, 0.001, 0.5, 2.0];

/// A soft limit on one dof.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SoftLimit {
    pub lower: f64,
    pub upper: f64,
    /// `solref[0]`: time constant (s).
    pub timeconst: f64,
    /// `solref[1]`: damping ratio.
    pub dampratio: f64,
    pub solimp: [f64; 5],
    /// `M⁻¹` diagonal entry of this dof at the model's reference pose.
    pub invweight0: f64,
}

impl SoftLimit {
    /// Constraint impedance for a violation of magnitude `depth >= 0`.
    #[inline]
    pub fn impedance(&self, depth: f64) -> f64 {
        let [d0, dwidth, width, mid, power] = self.solimp;
        let x = depth / width;
        if x >= 1.0 {
            return dwidth;
        }
        if x <= 0.0 {
            return d0;
        }
        let y = if x <= mid {
            x.powf(power) / mid.powf(power - 1.0)
        } else {
            1.0 - (1.0 - x).powf(power) / (1.0 - mid).powf(power - 1.0)
        };
        d0 + y * (dwidth - d0)
    }

    /// Generalised limit force on the dof (`Jᵀ f`, already signed), given its position `q`,
    /// velocity `qd`, unconstrained acceleration `qacc0` and `a_inv = (M⁻¹)_jj` at this pose.
    /// Zero inside the range.
    #[inline]
    pub fn force(&self, q: f64, qd: f64, qacc0: f64, a_inv: f64) -> f64 {
        let (r, j) = if q > self.upper {
            (self.upper - q, -1.0)
        } else if q < self.lower {
            (q - self.lower, 1.0)
        } else {
            return 0.0;
        };
        let d = self.impedance(-r);
        let dmax = self.solimp[1];
        let b = 2.0 / (dmax * self.timeconst);
        let k = 1.0 / (dmax * dmax * self.timeconst * self.timeconst * self.dampratio * self.dampratio);
        let v = j * qd;
        let aref = -b * v - k * d * r;
        let reg = ((1.0 - d) / d * self.invweight0).max(1e-15);
        let f = ((aref - j * qacc0) / (a_inv + reg)).max(0.0);
        j * f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impedance_endpoints() {
        let l = SoftLimit {
            lower: -1.0,
            upper: 1.0,
            timeconst: 0.02,
            dampratio: 1.0,
            solimp: DEFAULT_SOLIMP,
            invweight0: 1.0,
        };
        assert_eq!(l.impedance(0.0), 0.9);
        assert_eq!(l.impedance(0.002), 0.95);
        assert!((l.impedance(0.0005) - 0.925).abs() < 1e-12);
        assert_eq!(l.force(0.5, 3.0, 1.0, 1.0), 0.0);
        // Beyond the upper limit and moving outward: pushes back (negative).
        assert!(l.force(1.01, 1.0, 0.0, 1.0) < 0.0);
        assert!(l.force(-1.01, -1.0, 0.0, 1.0) > 0.0);
    }
}
