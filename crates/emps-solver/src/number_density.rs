//! Step 4 of METHOD.md section 5: number density and pressure (section 4).
//!
//! ```text
//! n_i = sum_{j != i} w(r_ij)                 (all kinds)
//! rho_i = rho0 n_i / n0
//! P_i = c^2 (rho_i - rho0)  if rho_i > rho0, else 0       (fluid; walls and rigid particles too
//!                                                          under WallPressure::Density; dummies P = 0)
//! ```
//!
//! Under [`WallPressure::Density`] wall particles with no freely moving particle within reach are
//! skipped (n = P = 0): their pressure would reach no one. Under [`WallPressure::Extrapolated`]
//! only fluid and rigid particles are summed here; each rigid particle marks the wall, dummy and
//! other bodies' particles within re as needed by a body, and [`crate::wall_pressure`] then gives
//! the walls, the marked particles and the bodies their pressures.

use std::sync::atomic::{AtomicU8, Ordering};

use glam::DVec3;
use rayon::prelude::*;

use crate::domain::Zones;
use crate::kernel::weights;
use crate::neighbours::{neighbour_pass, CellGrid, Pair};
use crate::params::WallPressure;
use crate::particles::Kind;
use crate::viscosity::CHUNK;
use crate::wall_pressure::NEEDED;

neighbour_pass! {
    /// Fills `n` and `pressure`; under `Extrapolated`, marks in `status` the particles a body
    /// needs an extrapolated pressure of (`status` all zero on entry). Only the particles that
    /// `zones` runs; halo copies (other ranks' particles) get zeros.
    pub(crate) fn number_density_and_pressure(
        grid: &CellGrid,
        pos: &[DVec3],
        kind: &[Kind],
        group: &[u16],
        re: f64,
        n0: f64,
        rho0: f64,
        sound_speed: f64,
        mode: WallPressure,
        status: &[AtomicU8],
        zones: Zones<'_>,
        n: &mut [f64],
        pressure: &mut [f64],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        let c2 = sound_speed * sound_speed;
        let extrapolated = mode == WallPressure::Extrapolated;
        n.par_chunks_mut(CHUNK).zip(pressure.par_chunks_mut(CHUNK)).enumerate().for_each(|(c, (nc, pc))| {
            for k in 0..nc.len() {
                let i = c * CHUNK + k;
                if !zones.runs(i) {
                    continue;
                }
                let skip = match kind[i] {
                    Kind::Fluid => false,
                    Kind::Rigid => false,
                    // Dummies get no pressure, and a wall with no fluid near gives its pressure to nobody.
                    Kind::Dummy => true,
                    Kind::Wall => extrapolated || !grid.near_busy(i),
                };
                if skip || zones.is_halo(i) {
                    nc[k] = 0.0;
                    pc[k] = 0.0;
                    continue;
                }
                let mut sum = 0.0;
                if extrapolated && kind[i] == Kind::Rigid {
                    let own = group[i];
                    grid.for_each_pair(i, pos, re2, |&Pair { j, r, inv_r, .. }| {
                        sum += weights(r, inv_r, re, inv_re).0;
                        if kind[j] != Kind::Fluid && !(kind[j] == Kind::Rigid && group[j] == own) {
                            status[j].store(NEEDED, Ordering::Relaxed);
                        }
                    });
                } else {
                    grid.for_each_pair(i, pos, re2, |&Pair { r, inv_r, .. }| {
                        sum += weights(r, inv_r, re, inv_re).0;
                    });
                }
                nc[k] = sum;
                pc[k] = if extrapolated && kind[i] == Kind::Rigid { 0.0 } else { equation_of_state(sum, n0, rho0, c2) };
            }
        });
    }
}

/// `P = c^2 (rho - rho0)` for `rho = rho0 n / n0 > rho0`, else 0.
#[inline]
pub fn equation_of_state(n: f64, n0: f64, rho0: f64, c2: f64) -> f64 {
    let rho = rho0 * n / n0;
    if rho > rho0 {
        c2 * (rho - rho0)
    } else {
        0.0
    }
}
