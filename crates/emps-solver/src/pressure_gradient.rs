//! Steps 5 and 6 of METHOD.md section 5: the pressure gradient and the corrector.
//!
//! ```text
//! <grad P>_i = d / N_i * sum_{j != i} (P_j + P_i) r_ij / r^2 w_grad(r_ij)     (all kinds, dummies P_j = 0)
//! N_i = n0_grad                              (GradientForm::Study)
//! N_i = max(sum_j w_grad(r_ij), n0_grad)     (GradientForm::Corrected)
//! u_i = u*_i - <grad P>_i / rho_i dt,   r_i = r*_i - <grad P>_i / rho_i dt^2
//! ```

use glam::DVec3;
use rayon::prelude::*;

use crate::kernel::weights;
use crate::neighbours::{neighbour_pass, CellGrid, Pair};
use crate::params::GradientForm;
use crate::particles::Kind;
use crate::viscosity::CHUNK;

neighbour_pass! {
    /// Writes the corrected velocity of freely moving particles into `out` (others copied).
    pub(crate) fn correct_velocity(
        grid: &CellGrid,
        pos: &[DVec3],
        vel: &[DVec3],
        kind: &[Kind],
        group: &[u16],
        pressure: &[f64],
        density: &(impl Fn(usize) -> f64 + Sync),
        re: f64,
        n0_grad: f64,
        form: GradientForm,
        dt: f64,
        out: &mut [DVec3],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        const D: f64 = 3.0;
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
            for (k, o) in chunk.iter_mut().enumerate() {
                let i = c * CHUNK + k;
                if !kind[i].moves_freely() {
                    *o = vel[i];
                    continue;
                }
                let p_i = pressure[i];
                // A rigid particle feels what is outside its body; forces inside a body cancel.
                let own = if kind[i] == Kind::Rigid { group[i] } else { 0 };
                let mut sum = DVec3::ZERO;
                let mut weight_sum = 0.0;
                grid.for_each_pair(i, pos, re2, |&Pair { j, d, r2, r, inv_r }| {
                    if r2 > 0.0 && !(own != 0 && kind[j] == Kind::Rigid && group[j] == own) {
                        let (_, w) = weights(r, inv_r, re, inv_re);
                        sum += (pressure[j] + p_i) * (inv_r * inv_r * w) * d;
                        weight_sum += w;
                    }
                });
                let norm = match form {
                    GradientForm::Study => n0_grad,
                    GradientForm::Corrected => weight_sum.max(n0_grad),
                };
                let grad = D / norm * sum;
                *o = vel[i] - grad / density(i) * dt;
            }
        });
    }
}
