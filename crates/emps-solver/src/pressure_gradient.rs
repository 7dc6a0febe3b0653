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
//!
//! The packing correction (`Parameters::packing_correction` = cut-off > 0; 0 in
//! `Parameters::new`, 0.08 by default in a case file).
//! The symmetric sum splits into the pressure field's own gradient and a zeroth-order term,
//! `2 P_i (d / N_i) S_i` with `S_i = sum_j r_ij / r^2 w_grad(r_ij)` (every neighbour, free-slip
//! walls projected as above): the particle's concentration gradient times its pressure, zero on
//! the lattice. Its scatter from particle to particle is what keeps particles apart; its mean
//! over a neighbourhood is a force that a packing uneven at the particles' own scale (each
//! particle nearer its neighbours below than above, as water that a surge laid down rests) uses
//! to carry part of the water's weight, so that the pressure rises by less than rho0 g with
//! depth and a body there feels less than its buoyancy (docs/validation.md, issue 8). With the
//! correction each fluid particle's gradient loses that mean:
//!
//! ```text
//! <grad P>_i = d / N_i * (sum_j (P_j + P_i) r_ij / r^2 w_grad - 2 P_i S_mean,i)
//! S_mean,i = (S_i + sum_{j fluid} w(r_ij) S_j) / (1 + sum_{j fluid} w(r_ij))
//! S_mean,i = 0 where i or a fluid neighbour j has |S| d l0 / n0_grad above the cut-off
//! ```
//!
//! The last line leaves the free surface (where `|S| d l0 / n0_grad` reads 0.6 to 1, and the
//! bulk under 0.05) and the particles next to it as they were. The density pass sums `S`
//! beside the number density and keeps it as 16-bit integers in steps of the cut-off (6 bytes a
//! particle, [`PackedSum`]; `i16::MIN` marks the surface's), and the gradient pass takes the mean in its own neighbour loop, so the
//! correction costs no extra pass; a split run's halo carries `S` with the pressures. Fluid
//! pairs no longer exchange exactly opposite forces.
//!
//! With `Parameters::packing_time` = tau > 0 (3 s in a case file) each fluid particle takes out
//! its own running average of `S_mean` in place of the step's:
//!
//! ```text
//! A_i <- A_i + (S_mean,i - A_i) dt / tau,     A_i <- 0 where S_mean,i is 0 for the surface's mark
//! <grad P>_i = d / N_i * (sum_j (P_j + P_i) r_ij / r^2 w_grad - 2 P_i A_i)
//! ```
//!
//! Taking out the whole mean of every step also takes away the restoring force on disorder at
//! the neighbourhood's scale, and still water then keeps jostling (docs/armour.md); the average
//! follows the packing's standing unevenness, which carries the weight, and not the jostle.
//! `A` is per-particle state (`Particles::packing_average`, f32), sorted with the particles and
//! kept in checkpoints and split runs' records.

use std::sync::atomic::{AtomicU8, Ordering};

use glam::{DMat3, DVec3};
use rayon::prelude::*;

use crate::domain::Zones;
use crate::kernel::weights;
use crate::neighbours::{neighbour_pass, CellGrid, Pair};
use crate::number_density::{Diffusion, PackedSum};
use crate::params::{GradientForm, WallPressure};
use crate::particles::Kind;
use crate::viscosity::CHUNK;
use crate::wall_pressure::SET;

/// The packing correction's running averages (`Parameters::packing_time`), one a particle,
/// as the gradient pass reads and updates them.
pub(crate) struct RunningAverage<'a> {
    /// The averages (1 / m), updated in place.
    pub values: &'a mut [[f32; 3]],
    /// A step's weight in them, `dt / packing_time` (at most 1).
    pub alpha: f64,
}

impl<'a> RunningAverage<'a> {
    /// The averages `values` with time constant `tau` (s) at time step `dt`.
    pub fn new(values: &'a mut [[f32; 3]], dt: f64, tau: f64) -> RunningAverage<'a> {
        RunningAverage { values, alpha: (dt / tau).min(1.0) }
    }
}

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
        packing: Option<(&[PackedSum], f64)>,
        average: Option<RunningAverage<'_>>,
        diffusion: Option<Diffusion<'_>>,
        offset: &mut [f64],
        out: &mut [DVec3],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        const D: f64 = 3.0;
        // The offsets' chunks beside the velocities' (None for each chunk without diffusion).
        if diffusion.is_some() {
            assert_eq!(offset.len(), out.len(), "one offset a particle");
        }
        let mut offsets: Vec<Option<&mut [f64]>> = match diffusion {
            Some(_) => offset.chunks_mut(CHUNK).map(Some).collect(),
            None => (0..out.len().div_ceil(CHUNK)).map(|_| None).collect(),
        };
        // The running averages' chunks likewise.
        let alpha = average.as_ref().map_or(0.0, |a| a.alpha);
        let mut averages: Vec<Option<&mut [[f32; 3]]>> = match average {
            Some(a) => {
                assert_eq!(a.values.len(), out.len(), "one running average a particle");
                a.values.chunks_mut(CHUNK).map(Some).collect()
            }
            None => (0..out.len().div_ceil(CHUNK)).map(|_| None).collect(),
        };
        out.par_chunks_mut(CHUNK).zip(offsets.par_iter_mut().zip(averages.par_iter_mut())).enumerate().for_each(|(c, (chunk, (offset, average)))| {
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
                let term = |j: usize, d: DVec3, r: f64, inv_r: f64| {
                    let (w_n, w) = weights(r, inv_r, re, inv_re);
                    let term = (weighted_pressure(pressure[j], stiffness, form) + weighted_i) * (inv_r * inv_r * w) * d;
                    let term = match slip {
                        Some(s) if matches!(kind[j], Kind::Wall | Kind::Dummy) => s.project(id[j], term),
                        _ => term,
                    };
                    (term, w, w_n)
                };
                let skip = |j: usize, r2: f64| r2 == 0.0 || (own != 0 && kind[j] == Kind::Rigid && group[j] == own);
                let packing = packing.filter(|_| kind[i] == Kind::Fluid);
                // Density diffusion's sum over the fluid neighbours (fluid particles only).
                let diffusion = diffusion.as_ref().filter(|_| kind[i] == Kind::Fluid);
                let n_i = diffusion.map_or(0.0, |f| f.n[i]);
                let mut diffused = 0.0;
                let mut mean = DVec3::ZERO;
                if let Some((s, step)) = packing {
                    // The w-weighted mean of S over the particle and its fluid neighbours, none
                    // where any of them has the free surface's mark.
                    let (mut s_sum, mut s_weight, mut surface) = (s[i].steps(), 1.0, s[i].is_surface());
                    grid.for_each_pair(i, pos, re2, |&Pair { j, d, r2, r, inv_r }| {
                        if !skip(j, r2) {
                            let (t, w, w_n) = term(j, d, r, inv_r);
                            sum += t;
                            weight_sum += w;
                            if kind[j] == Kind::Fluid {
                                s_sum += w_n * s[j].steps();
                                s_weight += w_n;
                                surface |= s[j].is_surface();
                                if let Some(f) = diffusion {
                                    diffused += ((f.n[j] - n_i) - f.hydrostatic * f.gravity.dot(d)) * w_n;
                                }
                            }
                        }
                    });
                    if !surface {
                        mean = s_sum * (step / s_weight);
                    }
                    if let Some(average) = average.as_deref_mut() {
                        // The running average in place of the step's mean: none at the surface.
                        let a = &mut average[k];
                        let old = DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64);
                        mean = if surface { DVec3::ZERO } else { old + (mean - old) * alpha };
                        *a = [mean.x as f32, mean.y as f32, mean.z as f32];
                    }
                } else {
                    grid.for_each_pair(i, pos, re2, |&Pair { j, d, r2, r, inv_r }| {
                        if !skip(j, r2) {
                            let (t, w, w_n) = term(j, d, r, inv_r);
                            sum += t;
                            weight_sum += w;
                            if let Some(f) = diffusion.filter(|_| kind[j] == Kind::Fluid) {
                                diffused += ((f.n[j] - n_i) - f.hydrostatic * f.gravity.dot(d)) * w_n;
                            }
                        }
                    });
                }
                if let (Some(f), Some(offset)) = (diffusion, offset.as_deref_mut()) {
                    offset[k] += f.coeff * diffused;
                }
                let norm = match form {
                    GradientForm::Study | GradientForm::Consistent => n0_grad,
                    GradientForm::Corrected => weight_sum.max(n0_grad),
                };
                let grad = match packing {
                    // The packing correction takes the mean of the zeroth-order term out.
                    Some(_) => D / norm * (sum - 2.0 * weighted_i * mean),
                    None => D / norm * sum,
                };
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::{weight_gradient, ReferenceValues};
    use crate::number_density::{number_density_and_pressure, Packing};

    /// A grid over `pts` (all freely moving), sorted by cell: the grid, the points in its order
    /// and their ids (their places in `pts`).
    fn sorted_grid(pts: &[DVec3], min: DVec3, max: DVec3, re: f64) -> (CellGrid, Vec<DVec3>, Vec<u32>) {
        let mut grid = CellGrid::new(min, max, re + 0.002, 0.001, [3, 1, 1]);
        let cells: Vec<u32> = pts.iter().map(|p| grid.cell_of(*p)).collect();
        let ids: Vec<u32> = (0..pts.len() as u32).collect();
        let mut perm = Vec::new();
        grid.sort(&cells, &ids, &mut perm);
        let pos: Vec<DVec3> = perm.iter().map(|&o| pts[o as usize]).collect();
        let id: Vec<u32> = perm.iter().map(|&o| ids[o as usize]).collect();
        grid.mark_blocks(|_| true);
        grid.refresh_positions(&pos);
        (grid, pos, id)
    }

    /// The pass over fluid particles at rest on a sorted grid (no walls, no slip, the corrected
    /// normalisation): each particle's `-grad P / rho0 dt` as a velocity, with the density
    /// diffusion's offsets written into `offset` where `diffusion` is given.
    #[allow(clippy::too_many_arguments)]
    fn fluid_gradient(
        (grid, pos, id): (&CellGrid, &[DVec3], &[u32]),
        pressure: &[f64],
        rho0: f64,
        re: f64,
        n0_grad: f64,
        stiffness: f64,
        dt: f64,
        packing: Option<(&[PackedSum], f64)>,
        average: Option<RunningAverage<'_>>,
        diffusion: Option<crate::number_density::Diffusion<'_>>,
        offset: &mut [f64],
    ) -> Vec<DVec3> {
        let n = pos.len();
        let mut out = vec![DVec3::ZERO; n];
        let status: Vec<AtomicU8> = Vec::new();
        correct_velocity(
            grid,
            pos,
            &vec![DVec3::ZERO; n],
            &vec![Kind::Fluid; n],
            &vec![0u16; n],
            id,
            None,
            pressure,
            &|_| rho0,
            re,
            n0_grad,
            stiffness,
            GradientForm::Corrected,
            WallPressure::Extrapolated,
            &status,
            dt,
            Zones::ALL,
            packing,
            average,
            diffusion,
            offset,
            &mut out,
        );
        out
    }

    /// The gradient of a linear pressure field `rho0 g (h - z)` over fluid on a lattice whose
    /// layers spread apart upwards (spacing l0 (1 + a k) at layer k), the symmetric form's
    /// zeroth-order term `2 P grad C` at its plainest. Returns, as the mean of `-grad_z P / (rho0
    /// g)` over the particles at least `3 l0` inside the block: the solver's gradient without and
    /// with the packing correction (cut-off 0.08), and a brute-force oracle of the operator's
    /// first-order part alone, `d / N_i sum_j (P_j - P_i) r_ij / r^2 w_grad` (N_i as `Corrected`).
    fn gradients(a: f64) -> (f64, f64, f64) {
        let (plain, corrected, first, _) = gradients_and_surface(a);
        (plain, corrected, first)
    }

    /// A block of fluid on a lattice whose layers spread apart upwards (spacing l0 (1 + a k) at
    /// layer k) under half a metre of water, its densities and packing sums computed: the
    /// fixture of [`gradients`] and of the running average's test.
    struct SpreadBlock {
        grid: CellGrid,
        pos: Vec<DVec3>,
        id: Vec<u32>,
        pressure: Vec<f64>,
        sums: Vec<PackedSum>,
        /// The packing's step (the cut-off over `PackedSum::STEPS`).
        step: f64,
        n0_grad: f64,
        top: f64,
        /// The particles at least `3 l0` inside the block.
        picked: Vec<usize>,
    }

    const RHO0: f64 = 1000.0;
    const G: f64 = 9.81;

    fn spread_block(a: f64) -> SpreadBlock {
        let (l0, re) = (0.01, 0.021);
        let (nx, nz) = (14usize, 20usize);
        let layer = |k: usize| l0 * (k as f64 + 0.5 * a * (k * k) as f64);
        let mut pts = Vec::new();
        for k in 0..nz {
            for j in 0..nx {
                for i in 0..nx {
                    pts.push(DVec3::new(i as f64 * l0, j as f64 * l0, layer(k)));
                }
            }
        }
        let top = layer(nz - 1);
        let (min, max) = (DVec3::splat(-0.05), DVec3::new(0.2, 0.2, top + 0.05));
        let (grid, pos, id) = sorted_grid(&pts, min, max, re);
        let n = pos.len();
        let kind = vec![Kind::Fluid; n];
        let group = vec![0u16; n];
        let reference = ReferenceValues::cubic_lattice(l0, re);
        // Half a metre of water above the block's top: the pressure, and so the term, is large.
        let pressure: Vec<f64> = pos.iter().map(|p| RHO0 * G * (top + 0.5 - p.z)).collect();
        let (mut nd, mut scratch, mut sums) = (vec![0.0; n], vec![0.0; n], vec![PackedSum::default(); n]);
        let limit = 0.08 * reference.n0_grad / (3.0 * l0);
        let packing = Packing { sums: &mut sums, limit, id: &id, slip: None };
        let status: Vec<AtomicU8> = Vec::new();
        number_density_and_pressure(
            &grid,
            &pos,
            &kind,
            &group,
            re,
            reference.n0,
            RHO0,
            20.0,
            WallPressure::Extrapolated,
            &status,
            Zones::ALL,
            Some(packing),
            &mut nd,
            &mut scratch,
        );
        let inside = |p: DVec3| {
            let m = 3.0 * l0;
            p.x > m && p.y > m && p.z > m && p.x < (nx - 1) as f64 * l0 - m && p.y < (nx - 1) as f64 * l0 - m && p.z < top - m
        };
        let picked: Vec<usize> = (0..n).filter(|&i| inside(pos[i])).collect();
        assert!(picked.len() > 100, "{} particles inside", picked.len());
        SpreadBlock { grid, pos, id, pressure, sums, step: limit / PackedSum::STEPS, n0_grad: reference.n0_grad, top, picked }
    }

    impl SpreadBlock {
        /// Each particle's `-grad P / rho0` (dt = 1), with the packing correction where
        /// `packing`, and its running averages where `average` is given.
        fn gradient(&self, packing: bool, average: Option<RunningAverage<'_>>) -> Vec<DVec3> {
            let packing = packing.then_some((&self.sums[..], self.step));
            let stiffness = RHO0 * 400.0;
            fluid_gradient(
                (&self.grid, &self.pos, &self.id),
                &self.pressure,
                RHO0,
                0.021,
                self.n0_grad,
                stiffness,
                1.0,
                packing,
                average,
                None,
                &mut [],
            )
        }

        /// The mean of `-grad_z P / (rho0 g)` over the picked particles.
        fn picked_mean(&self, out: &[DVec3]) -> f64 {
            self.picked.iter().map(|&i| out[i].z / G).sum::<f64>() / self.picked.len() as f64
        }

        /// The particles in the top layer (the free surface).
        fn top_layer(&self) -> Vec<usize> {
            (0..self.pos.len()).filter(|&i| self.pos[i].z > self.top - 0.005).collect()
        }
    }

    /// [`gradients`], and whether the particles in the top layer read the same with the
    /// correction as without (the surface's mark turns it off there).
    fn gradients_and_surface(a: f64) -> (f64, f64, f64, bool) {
        let b = spread_block(a);
        let (n, re, pos, pressure) = (b.pos.len(), 0.021, &b.pos, &b.pressure);
        let first_order = b
            .picked
            .iter()
            .map(|&i| {
                let (mut sum, mut weights) = (0.0, 0.0);
                for j in 0..n {
                    let d = pos[j] - pos[i];
                    let r = d.length();
                    if j != i && r < re {
                        let w = weight_gradient(r, re);
                        sum += (pressure[j] - pressure[i]) * d.z / (r * r) * w;
                        weights += w;
                    }
                }
                -3.0 / f64::max(weights, b.n0_grad) * sum / (RHO0 * G)
            })
            .sum::<f64>()
            / b.picked.len() as f64;
        let (plain_out, corrected_out) = (b.gradient(false, None), b.gradient(true, None));
        let top_same = b.top_layer().into_iter().all(|i| plain_out[i] == corrected_out[i]);
        (b.picked_mean(&plain_out), b.picked_mean(&corrected_out), first_order, top_same)
    }

    /// The running average (`packing_time`): from zero with a step's weight of 1 it is the
    /// step's mean (the same bits as without an average); with weight alpha, after k steps over
    /// the same packing, the correction takes out `1 - (1 - alpha)^k` of that mean, for every
    /// particle (the term is linear in the mean); at the free surface the average stays zero.
    #[test]
    fn the_packing_corrections_running_average_takes_out_its_share_of_the_mean() {
        let b = spread_block(0.002);
        let n = b.pos.len();
        let (plain, step) = (b.gradient(false, None), b.gradient(true, None));
        let mut average = vec![[0.0f32; 3]; n];
        assert_eq!(b.gradient(true, Some(RunningAverage::new(&mut average, 1.0, 1.0))), step, "weight 1 from zero: the step's own mean");
        assert!(b.picked.iter().all(|&i| average[i][2] != 0.0), "the bulk's averages are set");
        let (dt, tau) = (1.0, 4.0);
        let mut average = vec![[0.0f32; 3]; n];
        for k in 1..=4 {
            let out = b.gradient(true, Some(RunningAverage::new(&mut average, dt, tau)));
            let share = 1.0 - (1.0 - dt / tau).powi(k);
            let worst = (0..n)
                .map(|i| (out[i] - (plain[i] + share * (step[i] - plain[i]))).length() / (step[i] - plain[i]).length().max(1e-9))
                .fold(0.0, f64::max);
            eprintln!("step {k}: share {share:.4}, the largest error {worst:.2e} of the correction");
            assert!(worst < 1e-5, "step {k}: {worst}");
            let (p, o, s) = (b.picked_mean(&plain), b.picked_mean(&out), b.picked_mean(&step));
            assert!((o - p - share * (s - p)).abs() < 1e-6 * (s - p).abs(), "step {k}: {p} {o} {s}");
        }
        for i in b.top_layer() {
            assert_eq!(average[i], [0.0; 3], "the surface's average stays zero");
            let kept = RunningAverage { values: &mut average.clone(), alpha: 0.0 };
            assert_eq!(b.gradient(true, Some(kept))[i], plain[i]);
        }
        // A time constant shorter than the step weighs the step whole.
        assert_eq!(RunningAverage::new(&mut average, 1.0, 0.5).alpha, 1.0);
    }

    #[test]
    fn the_packing_correction_removes_the_concentration_gradients_share_of_the_weight() {
        // On the regular lattice all three read the field's gradient.
        let (plain, corrected, first) = gradients(0.0);
        eprintln!("lattice: plain {plain:.4}, corrected {corrected:.4}, first-order part {first:.4}");
        for v in [plain, corrected, first] {
            assert!((v - 1.0).abs() < 1e-3, "{plain} {corrected} {first}");
        }
        // Layers 0.2 % farther apart at each step up: the plain gradient is off by the
        // zeroth-order term (a quarter of the weight), the corrected one reads the first-order
        // part alone.
        let (plain, corrected, first) = gradients(0.002);
        eprintln!("spread layers: plain {plain:.4}, corrected {corrected:.4}, first-order part {first:.4}");
        assert!((plain - first).abs() > 0.1, "plain {plain}, first-order part {first}");
        assert!((corrected - first).abs() < 0.005, "corrected {corrected}, first-order part {first}");
        assert!(gradients_and_surface(0.002).3, "the top layer, the free surface, is left as it is");
    }

    /// Density diffusion's step taken in the gradient's pass (`fused_diffusion`) gives each
    /// fluid particle bitwise the offset increment of the step's own pass, `diffusion_step`,
    /// from the same densities at the same places: with and without the packing correction's
    /// loop (the pass sums the diffusion in either), and over the 1-thread and 2-thread pools.
    #[test]
    fn the_fused_diffusion_step_adds_what_its_own_pass_adds() {
        use crate::number_density::{diffusion_step, Diffusion};
        let l0 = 0.01;
        let (min, max) = (DVec3::splat(-0.05), DVec3::splat(0.2));
        let mut params = crate::Parameters::new(l0, 2.0, min, max);
        params.density_diffusion = 0.1;
        params.fused_diffusion = true;
        let re = params.re();
        // A lattice 10 spacings a side, each point moved by up to 0.2 l0 (a fixed hash), so
        // that every neighbourhood differs.
        let jitter = |k: u64| (((k.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 11) as f64) / (1u64 << 53) as f64 - 0.5) * 0.4 * l0;
        let mut pts = Vec::new();
        for k in 0..10u64 {
            for j in 0..10u64 {
                for i in 0..10u64 {
                    let m = 3 * (i + 10 * (j + 10 * k));
                    pts.push(DVec3::new(i as f64, j as f64, k as f64) * l0 + DVec3::new(jitter(m), jitter(m + 1), jitter(m + 2)));
                }
            }
        }
        let (grid, pos, id) = sorted_grid(&pts, min, max, re);
        let n = pos.len();
        let kind = vec![Kind::Fluid; n];
        let group = vec![0u16; n];
        let reference = ReferenceValues::cubic_lattice(l0, re);
        let status: Vec<AtomicU8> = Vec::new();
        let (mut nd, mut pressure, mut sums) = (vec![0.0; n], vec![0.0; n], vec![PackedSum::default(); n]);
        let limit = 0.08 * reference.n0_grad / (3.0 * l0);
        let c = params.sound_speed;
        number_density_and_pressure(
            &grid,
            &pos,
            &kind,
            &group,
            re,
            reference.n0,
            params.density,
            c,
            WallPressure::Extrapolated,
            &status,
            Zones::ALL,
            Some(Packing { sums: &mut sums, limit, id: &id, slip: None }),
            &mut nd,
            &mut pressure,
        );
        // The step's own pass: its offsets from zero are its increments.
        let (mut own_n, mut own, mut own_p) = (nd.clone(), vec![0.0; n], pressure.clone());
        diffusion_step(
            &grid,
            &pos,
            &kind,
            re,
            reference.n0,
            reference.lambda0,
            params.density,
            c,
            params.gravity,
            params.density_diffusion,
            params.dt,
            true,
            Zones::ALL,
            &mut own_n,
            &mut own,
            &mut own_p,
        );
        assert!(own.iter().filter(|o| o.abs() > 0.0).count() > n / 2, "the jittered packing diffuses");
        for packing in [None, Some((&sums[..], limit / PackedSum::STEPS))] {
            for threads in [1, 2] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let mut fused = vec![0.0; n];
                let (rho0, stiffness) = (params.density, params.density * c * c);
                let diffusion = Diffusion::of(&params, &reference, &nd);
                pool.install(|| {
                    fluid_gradient(
                        (&grid, &pos, &id),
                        &pressure,
                        rho0,
                        re,
                        reference.n0_grad,
                        stiffness,
                        params.dt,
                        packing,
                        None,
                        diffusion,
                        &mut fused,
                    )
                });
                for i in 0..n {
                    assert_eq!(fused[i].to_bits(), own[i].to_bits(), "particle {i}: {} against {}", fused[i], own[i]);
                }
            }
        }
    }
}
