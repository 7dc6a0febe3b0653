//! Steps 5 and 6 of METHOD.md section 5: the pressure gradient and the corrector.
//!
//! ```text
//! <grad P>_i = d / N_i * sum_{j != i} (P_j + P_i) r_ij / r^2 w_grad(r_ij)     (all kinds, dummies P_j = 0)
//! N_i = n0_grad                              (GradientForm::Study)
//! N_i = max(sum_j w_grad(r_ij), n0_grad)     (GradientForm::Corrected)
//! N_i = n0_grad, P -> P (n0 / n)^2, n / n0 = 1 + P / (rho0 c^2)     (GradientForm::Consistent)
//! u_i = u*_i - <grad P>_i / rho_i dt,   r_i = r*_i - <grad P>_i / rho_i dt^2
//! ```
//!
//! With free-slip walls ([`crate::slip`]) a wall or dummy particle's term in a fluid particle's
//! sum keeps only its part along the wall's normal.
//!
//! Rigid particles under [`WallPressure::Extrapolated`] (the default) take instead the
//! gradient with the corrective matrix (Khayyer and Gotoh 2011), over every neighbour that has a
//! pressure, their own body's particles included (whose pressures [`crate::wall_pressure`]
//! carried into the body):
//!
//! ```text
//! C_i = sum_j w_grad(r_ij) r_ij r_ij^T / r^2,     <grad P>_i = C_i^-1 sum_j w_grad(r_ij) (P_j - P_i) r_ij / r^2
//! ```
//!
//! It is exact for a linear pressure field whatever the neighbourhood, so the gaps that the
//! fluid leaves along a body's surface (and in the wedges where it touches a wall) no longer
//! turn the absolute pressure into a spurious force: the sum over the body of
//! `-l0^3 <grad P>_i` is the buoyancy `rho0 g V` in still water, with no torque about the
//! particles' centre. Where `C_i` is near singular (a particle with neighbours on too few sides)
//! the symmetric form above is used. The fluid keeps the symmetric form, so fluid and body no
//! longer exchange exactly opposite forces (the study's `Density` model does).

use std::sync::atomic::{AtomicU8, Ordering};

use glam::{DMat3, DVec3};
use rayon::prelude::*;

use crate::domain::Zones;
use crate::kernel::weights;
use crate::neighbours::{neighbour_pass, CellGrid, Pair};
use crate::params::{GradientForm, WallPressure};
use crate::particles::Kind;
use crate::viscosity::CHUNK;
use crate::wall_pressure::SET;

neighbour_pass! {
    /// Writes the corrected velocity of freely moving particles into `out` (others, and halo
    /// copies, copied), for the particles that `zones` runs.
    pub(crate) fn correct_velocity(
        grid: &CellGrid,
        pos: &[DVec3],
        vel: &[DVec3],
        kind: &[Kind],
        group: &[u16],
        id: &[u32],
        slip: Option<&crate::slip::Slip>,
        pressure: &[f64],
        density: &(impl Fn(usize) -> f64 + Sync),
        re: f64,
        n0_grad: f64,
        stiffness: f64,
        form: GradientForm,
        mode: WallPressure,
        status: &[AtomicU8],
        dt: f64,
        zones: Zones<'_>,
        out: &mut [DVec3],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        const D: f64 = 3.0;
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
                let p_i = pressure[i];
                let weighted_i = weighted_pressure(p_i, stiffness, form);
                if kind[i] == Kind::Rigid && mode == WallPressure::Extrapolated {
                    if let Some(grad) = corrected_gradient(grid, i, pos, kind, pressure, status, re, n0_grad) {
                        *o = vel[i] - grad / density(i) * dt;
                        continue;
                    }
                }
                // A rigid particle feels what is outside its body; forces inside a body cancel.
                let own = if kind[i] == Kind::Rigid { group[i] } else { 0 };
                // Free-slip walls act on fluid particles.
                let slip = slip.filter(|_| kind[i] == Kind::Fluid);
                let mut sum = DVec3::ZERO;
                let mut weight_sum = 0.0;
                grid.for_each_pair(i, pos, re2, |&Pair { j, d, r2, r, inv_r }| {
                    if r2 > 0.0 && !(own != 0 && kind[j] == Kind::Rigid && group[j] == own) {
                        let (_, w) = weights(r, inv_r, re, inv_re);
                        let term = (weighted_pressure(pressure[j], stiffness, form) + weighted_i) * (inv_r * inv_r * w) * d;
                        sum += match slip {
                            Some(s) if matches!(kind[j], Kind::Wall | Kind::Dummy) => s.project(id[j], term),
                            _ => term,
                        };
                        weight_sum += w;
                    }
                });
                let norm = match form {
                    GradientForm::Study | GradientForm::Consistent => n0_grad,
                    GradientForm::Corrected => weight_sum.max(n0_grad),
                };
                let grad = D / norm * sum;
                *o = vel[i] - grad / density(i) * dt;
            }
        });
    }
}

/// A particle's pressure as the gradient's sum takes it: P, or for [`GradientForm::Consistent`]
/// P (n0 / n)^2 with n / n0 = 1 + P / (rho0 c^2) (`stiffness` = rho0 c^2), the particle's volume
/// squared as the equation of state gives it (wall, dummy and body particles taken as water at
/// their pressure).
#[inline(always)]
pub(crate) fn weighted_pressure(p: f64, stiffness: f64, form: GradientForm) -> f64 {
    match form {
        GradientForm::Consistent => {
            let ratio = 1.0 + p.max(0.0) / stiffness;
            p / (ratio * ratio)
        }
        _ => p,
    }
}

/// The corrective-matrix gradient at rigid particle i over the neighbours that have a pressure
/// (fluid, and boundary particles whose extrapolated pressure is set); `None` where particle i
/// has no pressure or the matrix is near singular.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn corrected_gradient(
    grid: &CellGrid,
    i: usize,
    pos: &[DVec3],
    kind: &[Kind],
    pressure: &[f64],
    status: &[AtomicU8],
    re: f64,
    n0_grad: f64,
) -> Option<DVec3> {
    if status[i].load(Ordering::Relaxed) != SET {
        return None;
    }
    let inv_re = 1.0 / re;
    let p_i = pressure[i];
    let (mut c, mut sum) = (DMat3::ZERO, DVec3::ZERO);
    grid.for_each_pair(i, pos, re * re, |&Pair { j, d, r2, r, inv_r }| {
        if r2 > 0.0 && (kind[j] == Kind::Fluid || status[j].load(Ordering::Relaxed) == SET) {
            let (_, w) = weights(r, inv_r, re, inv_re);
            let f = w * inv_r * inv_r;
            c += DMat3::from_cols(d * (f * d.x), d * (f * d.y), d * (f * d.z));
            sum += (pressure[j] - p_i) * f * d;
        }
    });
    // On the full lattice C = n0_grad / 3 I; refuse a matrix far from that in any direction.
    let full = n0_grad / 3.0;
    if c.determinant() < 1e-3 * full * full * full {
        return None;
    }
    Some(c.inverse() * sum)
}
