//! Step 1 and 2 of METHOD.md section 5: viscosity and gravity, then the predictor velocity.
//!
//! ```text
//! <lap u>_i = 2 d / (lambda0 n0) * sum_{j != i} (u_j - u_i) w(r_ij)      (fluid and wall j, not dummies)
//! a_i = g + nu <lap u>_i,   u*_i = u_i + a_i dt
//! ```
//!
//! With free-slip walls ([`crate::slip`]) a wall particle's term in a fluid particle's sum keeps
//! only its part along the wall's normal.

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
                if viscosity > 0.0 {
                    grid.for_each_pair(i, pos, re2, |&Pair { j, r, inv_r, .. }| {
                        if kind[j] != Kind::Dummy && !(own != 0 && kind[j] == Kind::Rigid && group[j] == own) {
                            let term = (vel[j] - ui) * weights(r, inv_r, re, inv_re).0;
                            lap += match slip {
                                Some(s) if kind[j] == Kind::Wall => s.project(id[j], term),
                                _ => term,
                            };
                        }
                    });
                }
                *o = ui + (gravity + viscosity_scale(i) * viscosity * laplacian_coefficient * lap) * dt;
            }
        });
    }
}
