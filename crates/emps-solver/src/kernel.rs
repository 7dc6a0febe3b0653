//! Weight functions and the reference values of METHOD.md section 3, computed on the ideal cubic
//! lattice of spacing l0 around a particle (all lattice neighbours j != i with r < re).
//!
//! ```text
//! w_grad(r) = re/r - r/re        (r < re), else 0     (gradient)
//! w(r)      = re/r + r/re - 2    (r < re), else 0     (number density, Laplacian)
//! n0_grad = sum w_grad,  n0 = sum w,  lambda0 = sum r^2 w / sum w
//! ```

/// Both weights from the squared distance, with one square root and one division:
/// returns `(w(r), w_grad(r), 1 / r)` for `r < re` (the caller has checked).
#[inline(always)]
pub fn weights_from_r2(r2: f64, re: f64, inv_re: f64) -> (f64, f64, f64) {
    let r = r2.sqrt();
    let inv_r = 1.0 / r;
    let (w, w_grad) = weights(r, inv_r, re, inv_re);
    (w, w_grad, inv_r)
}

/// `1 / sqrt(r2)` to within about one ulp of double precision, without a double-precision
/// square root or division (the slowest instructions of a neighbour pass): a single-precision
/// seed, correctly rounded, then two Newton steps in double precision. Every operation is IEEE,
/// so the vectorised neighbour pass computes bitwise the same value, eight at a time.
/// Needs `r2` in the normal range of f32 (about 1e-38 to 3e38).
#[inline(always)]
pub fn inverse_sqrt(r2: f64) -> f64 {
    let seed = (1.0f32 / (r2 as f32).sqrt()) as f64;
    let half = 0.5 * r2;
    let y = seed * (1.5 - half * seed * seed);
    y * (1.5 - half * y * y)
}

/// Both weights from r and 1 / r (r < re): `(w(r), w_grad(r))`.
#[inline(always)]
pub fn weights(r: f64, inv_r: f64, re: f64, inv_re: f64) -> (f64, f64) {
    let (a, b) = (re * inv_r, r * inv_re);
    (a + b - 2.0, a - b)
}

/// Weight of the number density and the Laplacian.
#[inline(always)]
pub fn weight(r: f64, re: f64) -> f64 {
    if r < re {
        re / r + r / re - 2.0
    } else {
        0.0
    }
}

/// Weight of the pressure gradient.
#[inline(always)]
pub fn weight_gradient(r: f64, re: f64) -> f64 {
    if r < re {
        re / r - r / re
    } else {
        0.0
    }
}

/// The reference values on the ideal lattice.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReferenceValues {
    /// n0 = sum of w over lattice neighbours.
    pub n0: f64,
    /// n0_grad = sum of w_grad.
    pub n0_grad: f64,
    /// lambda0 = sum r^2 w / sum w (m^2).
    pub lambda0: f64,
    /// Lattice neighbours inside re.
    pub neighbours: usize,
}

impl ReferenceValues {
    /// Sums over the 3D cubic lattice of spacing `l0` within `re` (both in metres).
    pub fn cubic_lattice(l0: f64, re: f64) -> ReferenceValues {
        let reach = (re / l0).ceil() as i64;
        let (mut n0, mut n0_grad, mut r2w, mut neighbours) = (0.0, 0.0, 0.0, 0);
        for k in -reach..=reach {
            for j in -reach..=reach {
                for i in -reach..=reach {
                    if (i, j, k) == (0, 0, 0) {
                        continue;
                    }
                    let r = l0 * ((i * i + j * j + k * k) as f64).sqrt();
                    if r < re {
                        n0 += weight(r, re);
                        n0_grad += weight_gradient(r, re);
                        r2w += r * r * weight(r, re);
                        neighbours += 1;
                    }
                }
            }
        }
        ReferenceValues { n0, n0_grad, lambda0: r2w / n0, neighbours }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast inverse square root is within two ulps of the correctly rounded one over the
    /// range a neighbour pass meets (and far beyond it).
    #[test]
    fn inverse_sqrt_is_within_two_ulps() {
        let mut worst: f64 = 0.0;
        let mut r2 = 1e-30;
        while r2 < 1e30 {
            for k in 0..50 {
                let x = r2 * (1.0 + k as f64 * 0.0173);
                let exact = 1.0 / x.sqrt();
                let ulps = (inverse_sqrt(x) - exact).abs() / (exact * f64::EPSILON);
                worst = worst.max(ulps);
            }
            r2 *= 1.37;
        }
        assert!(worst <= 2.0, "{worst} ulps");
    }

    /// The check values of METHOD.md section 3.
    #[test]
    fn reference_values_match_the_method_table() {
        let r = ReferenceValues::cubic_lattice(1.0, 2.1);
        assert_eq!(r.neighbours, 32);
        assert!((r.n0 - 5.6695).abs() < 5e-5, "{r:?}");
        assert!((r.n0_grad - 23.1676).abs() < 5e-5, "{r:?}");
        assert!((r.lambda0 - 1.4478).abs() < 5e-5, "{r:?}");
        let r = ReferenceValues::cubic_lattice(1.0, 3.1);
        assert_eq!(r.neighbours, 122);
        assert!((r.n0 - 24.3281).abs() < 5e-5, "{r:?}");
        assert!((r.n0_grad - 84.3143).abs() < 5e-5, "{r:?}");
        assert!((r.lambda0 - 2.4328).abs() < 5e-5, "{r:?}");
        // lambda0 scales with l0^2, n0 does not depend on l0.
        let s = ReferenceValues::cubic_lattice(0.005, 0.0105);
        assert!((s.lambda0 / 0.005f64.powi(2) - 1.4478).abs() < 5e-5 && (s.n0 - 5.6695).abs() < 5e-5);
    }
}
