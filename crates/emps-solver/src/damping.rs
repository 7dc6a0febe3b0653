//! Wave absorption by a damping zone: the fluid's velocity relaxed towards rest over a length
//! at the far end of a flume, so the waves that reach it are not reflected back.
//!
//! Along the zone, from `start` (no damping) to `end` (the strongest), a fluid particle at x has
//! the depth into the zone `xi = clamp((x - start) . e / L, 0, 1)`, e the unit vector and L the
//! length from start to end, and after each step its velocity is divided by
//!
//! ```text
//! 1 + beta xi^2 dt        (beta: the zone's strength, 1/s)
//! ```
//!
//! (the implicit form of du/dt = -beta xi^2 u: stable for every dt, never reversing the
//! velocity). The quadratic growth keeps the zone's entrance smooth, so that the zone itself
//! reflects little (the profile of the damping zone of Altomare et al. 2017 for SPH, here in
//! implicit form). A wave crossing the whole zone in time
//! T_c loses about exp(-beta T_c / 3) of its velocity; beta = 10 / s over one wavelength of a
//! one-second wave leaves well under 1 %.

use glam::DVec3;
use rayon::prelude::*;

use crate::particles::Kind;

/// A damping zone (see the module's documentation).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Damping {
    /// Where the damping begins (m).
    pub start: DVec3,
    /// Where it is strongest, and stays so beyond (m).
    pub end: DVec3,
    /// beta (1/s).
    pub strength: f64,
}

impl Damping {
    /// The velocity divisor 1 + beta xi^2 dt at x.
    pub fn divisor(&self, x: DVec3, dt: f64) -> f64 {
        let e = self.end - self.start;
        let xi = ((x - self.start).dot(e) / e.length_squared()).clamp(0.0, 1.0);
        1.0 + self.strength * xi * xi * dt
    }
}

/// Divides the velocity of every fluid particle by the divisors of the zones it is in.
pub fn relax(zones: &[Damping], pos: &[DVec3], kind: &[Kind], dt: f64, vel: &mut [DVec3]) {
    vel.par_iter_mut().enumerate().with_min_len(4096).for_each(|(i, v)| {
        if kind[i] == Kind::Fluid {
            let mut d = 1.0;
            for z in zones {
                d *= z.divisor(pos[i], dt);
            }
            if d != 1.0 {
                *v /= d;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_zone_grows_from_nothing_to_its_strength() {
        let z = Damping { start: DVec3::new(2.0, 0.0, 0.0), end: DVec3::new(3.0, 0.0, 0.0), strength: 10.0 };
        let dt = 1e-3;
        assert_eq!(z.divisor(DVec3::new(1.0, 0.5, 0.1), dt), 1.0);
        assert_eq!(z.divisor(DVec3::new(2.0, 0.5, 0.1), dt), 1.0);
        assert!((z.divisor(DVec3::new(2.5, 0.5, 0.1), dt) - (1.0 + 10.0 * 0.25 * dt)).abs() < 1e-15);
        assert!((z.divisor(DVec3::new(4.0, 0.0, 0.0), dt) - (1.0 + 10.0 * dt)).abs() < 1e-15);
        // Only the fluid is relaxed.
        let pos = vec![DVec3::new(3.0, 0.0, 0.0); 2];
        let kind = vec![Kind::Fluid, Kind::Rigid];
        let mut vel = vec![DVec3::ONE; 2];
        relax(&[z], &pos, &kind, dt, &mut vel);
        assert!((vel[0] - DVec3::ONE / (1.0 + 10.0 * dt)).length() < 1e-15);
        assert_eq!(vel[1], DVec3::ONE);
        // After 1 s at full strength the velocity is (1 + beta dt)^-1000 of what it was, about
        // exp(-10) (the implicit form lags the exponential by O(beta dt)).
        let mut v = vec![DVec3::X];
        for _ in 0..1000 {
            relax(&[z], &pos[..1], &kind[..1], dt, &mut v);
        }
        assert!((v[0].x / (1.0 + 10.0 * dt).powi(-1000) - 1.0).abs() < 1e-12, "{}", v[0].x);
        assert!((v[0].x / (-10.0f64).exp() - 1.0).abs() < 0.06, "{}", v[0].x);
    }
}
