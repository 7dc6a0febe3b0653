//! Step 1 and 2 of METHOD.md section 5: viscosity and gravity, then the predictor velocity.
//!
//! ```text
//! <lap u>_i = 2 d / (lambda0 n0) * sum_{j != i} (u_j - u_i) w(r_ij)      (fluid and wall j, not dummies)
//! a_i = g + nu <lap u>_i,   u*_i = u_i + a_i dt
//! ```
//!
//! With free-slip walls ([`crate::slip`]) a wall particle's term in a fluid particle's sum keeps
//! only its part along the wall's normal.
//!
//! Artificial viscosity (`Parameters::artificial_viscosity` = alpha, 0 by default, the study's
//! method): explicit MPS has no dissipation of its own at the particle scale, so still water keeps
//! ringing acoustically for seconds after a start or an impact, and its pressures with it.
//! Monaghan's artificial viscosity for SPH (Monaghan 1992) damps that: fluid pairs that approach
//! each other feel a viscosity `nu_a = alpha c l0` along the line between them,
//!
//! ```text
//! a_i += nu_a 2 d / (lambda0 n0) * sum_{j fluid, (u_j - u_i) . r_ij < 0} ((u_j - u_i) . r_ij) r_ij / r^2 w(r_ij)
//! ```
//!
//! (r_ij = r_j - r_i). Each pair's terms are equal and opposite and along the pair's line, so
//! the term keeps momentum and angular momentum, and a translation or a rigid rotation of the
//! water is not damped; pairs moving apart are not damped either. At alpha = 0.02 still water
//! 0.2 m deep has a seventh of the kinetic energy at 1 s, while a metre-long wave loses no more
//! height than without it and the tank's slow acoustic motion (what sensors see) stays
//! (docs/validation.md).

use glam::DVec3;
use rayon::prelude::*;

use crate::domain::Zones;
use crate::kernel::weights;
use crate::neighbours::{neighbour_pass, CellGrid, Pair};
use crate::particles::Kind;

pub(crate) const CHUNK: usize = 512;

neighbour_pass! {
    /// Writes u* into `out` for freely moving particles and copies the velocity of the others
    /// and of halo copies (a split run's other ranks' particles), for the particles that
    /// `zones` runs.
    /// `viscosity_scale(i)` is rho0 / rho_i: a rigid particle of density rho_s gets the reaction of
    /// the fluid's viscous force, not the same acceleration.
    pub(crate) fn predict_velocity(
        grid: &CellGrid,
        pos: &[DVec3],
        vel: &[DVec3],
        kind: &[Kind],
        group: &[u16],
        id: &[u32],
        slip: Option<&crate::slip::Slip>,
        re: f64,
        laplacian_coefficient: f64,
        viscosity: f64,
        damping: f64,
        gravity: DVec3,
        dt: f64,
        viscosity_scale: &(impl Fn(usize) -> f64 + Sync),
        zones: Zones<'_>,
        out: &mut [DVec3],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
            for (k, o) in chunk.iter_mut().enumerate() {
                let i = c * CHUNK + k;
                if !zones.runs(i) {
                    continue;
                }
                if !kind[i].moves_freely() || zones.is_halo(i) {
                    *o = vel[i];
                    continue;
                }
                let ui = vel[i];
                let mut lap = DVec3::ZERO;
                // A rigid body has no internal viscous stress: its own particles are left out.
                let own = if kind[i] == Kind::Rigid { group[i] } else { 0 };
                // Free-slip walls act on fluid particles.
                let slip = slip.filter(|_| kind[i] == Kind::Fluid);
                let mut bulk = DVec3::ZERO;
                let damped = damping > 0.0 && kind[i] == Kind::Fluid;
                if viscosity > 0.0 || damped {
                    grid.for_each_pair(i, pos, re2, |&Pair { j, d, r, inv_r, .. }| {
                        if kind[j] != Kind::Dummy && !(own != 0 && kind[j] == Kind::Rigid && group[j] == own) {
                            let w = weights(r, inv_r, re, inv_re).0;
                            let du = vel[j] - ui;
                            let term = du * w;
                            lap += match slip {
                                Some(s) if kind[j] == Kind::Wall => s.project(id[j], term),
                                _ => term,
                            };
                            if damped && kind[j] == Kind::Fluid {
                                let along = du.dot(d);
                                if along < 0.0 {
                                    bulk += d * (along * w * inv_r * inv_r);
                                }
                            }
                        }
                    });
                }
                let mut a = gravity + viscosity_scale(i) * viscosity * laplacian_coefficient * lap;
                if damped {
                    a += damping * laplacian_coefficient * bulk;
                }
                *o = ui + a * dt;
            }
        });
    }
}
