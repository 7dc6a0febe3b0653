//! Step 3 of METHOD.md section 5: the collision stabiliser.
//!
//! For every pair of freely moving particles closer than `collision_distance` and approaching,
//! an impulse with restitution e along the line of centres (n = r_ij / |r_ij|,
//! v_n = (u_j - u_i) . n < 0):
//!
//! ```text
//! du_i = (1 + e) m_j / (m_i + m_j) v_n n
//! ```
//!
//! All impulses are computed from the pre-collision velocities, then applied (order-free), and
//! positions move by the velocity change times dt.

use glam::DVec3;
use rayon::prelude::*;

use crate::domain::Zones;
use crate::neighbours::{neighbour_pass, CellGrid};
use crate::particles::Kind;
use crate::viscosity::CHUNK;

neighbour_pass! {
    /// Writes the post-collision velocity into `out` for the particles that `zones` runs (halo
    /// copies too: their velocity changes are thrown away with the next refresh); returns the
    /// largest |du|.
    pub(crate) fn collide(
        grid: &CellGrid,
        pos: &[DVec3],
        vel: &[DVec3],
        kind: &[Kind],
        mass: &(impl Fn(usize) -> f64 + Sync),
        distance: f64,
        restitution: f64,
        zones: Zones<'_>,
        out: &mut [DVec3],
    ) -> f64 {
        let d2 = distance * distance;
        out.par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(c, chunk)| {
                let mut largest: f64 = 0.0;
                for (k, o) in chunk.iter_mut().enumerate() {
                    let i = c * CHUNK + k;
                    if !zones.runs(i) {
                        continue;
                    }
                    let ui = vel[i];
                    if !kind[i].moves_freely() {
                        *o = ui;
                        continue;
                    }
                    let mi = mass(i);
                    let mut du = DVec3::ZERO;
                    grid.for_each_close_neighbour(i, pos, d2, |j, d, r2| {
                        if r2 > 0.0 && kind[j].moves_freely() {
                            let n = d / r2.sqrt();
                            let vn = (vel[j] - ui).dot(n);
                            if vn < 0.0 {
                                let mj = mass(j);
                                du += (1.0 + restitution) * mj / (mi + mj) * vn * n;
                            }
                        }
                    });
                    largest = largest.max(du.length());
                    *o = ui + du;
                }
                largest
            })
            .reduce(|| 0.0, f64::max)
    }
}
