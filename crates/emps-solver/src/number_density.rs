//! Step 4 of METHOD.md section 5: number density and pressure (section 4).
//!
//! ```text
//! n_i = sum_{j != i} w(r_ij)                 (all kinds)
//! rho_i = rho0 n_i / n0
//! P_i = c^2 (rho_i - rho0)  if rho_i > rho0, else 0       (fluid; walls and rigid particles too
//!                                                          under WallPressure::Density; dummies P = 0)
//! ```
//!
//! With density diffusion (`Parameters::density_diffusion` = delta > 0; 0.1 by default in a
//! case file, 0 in `Parameters::new`: the study's
//! summed density above), a fluid particle's density is its summed one plus an offset `o_i`
//! that it carries with it, and the offsets diffuse the density's dynamic part (the
//! difference from the hydrostatic one), as the delta-SPH family diffuses its density
//! (Molteni and Colagrossi 2009; the hydrostatic term after Fourtakas et al. 2019), with the
//! MPS Laplacian:
//!
//! ```text
//! n_i = S_i + o_i            (S_i the sum above; o_i = max(n0 - S_i, 0) when the run starts)
//! o_i += dt delta re c 2 d / (lambda0 n0) sum_{j fluid} ((n_j - n_i) - n0 g . r_ij / c^2) w(r_ij)
//! P_i = P(n_i)               (the equation of state above)
//! ```
//!
//! Each step's pressures are those of its densities after the step's diffusion: the step has
//! a neighbour pass of its own after the sums. With `Parameters::fused_diffusion` the pressure
//! gradient's pass takes the step instead, since it reads the same neighbours at the same
//! places: the step's pressures are then those of its densities before the step's diffusion,
//! which the offsets carry into the next step's densities (one pass fewer).
//!
//! The packing's disorder then no longer shows in the pressure as noise, while any compression
//! still does (the sum S_i changes as particles close in, as the continuity equation would
//! have it). When the run starts the offsets lift particles whose neighbourhood is not full (a
//! free surface, the gaps along a body) to n0, so still water's surface starts at zero
//! pressure, not below it. Walls, dummies and bodies keep their own densities.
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
        packing: Option<Packing<'_>>,
        n: &mut [f64],
        pressure: &mut [f64],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        let c2 = sound_speed * sound_speed;
        let extrapolated = mode == WallPressure::Extrapolated;
        // The packing sums' chunks beside the densities' (None for each chunk when off).
        let (mut sums, limit, id, slip) = match packing {
            Some(Packing { sums, limit, id, slip }) => (sums.chunks_mut(CHUNK).map(Some).collect::<Vec<_>>(), limit, id, slip),
            None => ((0..n.len().div_ceil(CHUNK)).map(|_| None).collect(), 0.0, &[][..], None),
        };
        n.par_chunks_mut(CHUNK).zip(pressure.par_chunks_mut(CHUNK)).zip(sums.par_iter_mut()).enumerate().for_each(|(c, ((nc, pc), sc))| {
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
                if let Some(sc) = sc.as_deref_mut() {
                    sc[k] = PackedSum::default();
                }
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
                } else if let (Some(sc), Kind::Fluid) = (sc.as_deref_mut(), kind[i]) {
                    let mut packing = DVec3::ZERO;
                    grid.for_each_pair(i, pos, re2, |&Pair { j, d, r2, r, inv_r }| {
                        let (w, w_grad) = weights(r, inv_r, re, inv_re);
                        sum += w;
                        if r2 > 0.0 {
                            let term = (inv_r * inv_r * w_grad) * d;
                            packing += match slip {
                                Some(s) if matches!(kind[j], Kind::Wall | Kind::Dummy) => s.project(id[j], term),
                                _ => term,
                            };
                        }
                    });
                    sc[k] = if packing.length_squared() > limit * limit { PackedSum::SURFACE } else { PackedSum::new(packing, limit) };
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

/// What the density pass needs to sum the packing correction's `S_i = sum_j r_ij / r^2
/// w_grad(r_ij)` of each fluid particle (see [`crate::pressure_gradient`]).
pub(crate) struct Packing<'a> {
    /// Per particle: `S_i` for fluid ([`PackedSum::SURFACE`] where `|S_i|` is above `limit`:
    /// at the free surface), zero for other kinds.
    pub sums: &'a mut [PackedSum],
    /// The cut-off on `|S_i|` (1 / m).
    pub limit: f64,
    pub id: &'a [u32],
    /// Free-slip walls' normals: a wall or dummy particle's term keeps its part along its
    /// wall's normal, as the gradient takes it.
    pub slip: Option<&'a crate::slip::Slip>,
}

/// A fluid particle's packing sum as the packing correction keeps it: each component of `S_i`
/// in units of `limit / 32767` (the cut-off on `|S_i|` over the largest 16-bit integer),
/// rounded to the nearest, so 6 bytes a particle. A kept `S_i` is no longer than the cut-off, so
/// each component fits; the rounding is under 2e-5 of the cut-off, far below the 6 to 8 % of the
/// weight the correction is about, and the same on every CPU. The gradient reads the integers
/// back exactly, so its mean costs one conversion a neighbour. `i16::MIN` marks the free surface.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PackedSum(pub [i16; 3]);

impl PackedSum {
    /// The mark of a particle at the free surface (`|S_i|` above the cut-off).
    pub const SURFACE: PackedSum = PackedSum([i16::MIN; 3]);
    /// The integer steps per cut-off.
    pub const STEPS: f64 = 32767.0;

    /// `s` (1 / m, no longer than `limit`) in steps of `limit / STEPS`.
    #[inline]
    pub fn new(s: DVec3, limit: f64) -> PackedSum {
        let q = s * (PackedSum::STEPS / limit);
        PackedSum([q.x, q.y, q.z].map(|c| c.round().clamp(-PackedSum::STEPS, PackedSum::STEPS) as i16))
    }

    /// Whether this is the free surface's mark.
    #[inline(always)]
    pub fn is_surface(self) -> bool {
        self.0[0] == i16::MIN
    }

    /// The kept sum in steps (exact).
    #[inline(always)]
    pub fn steps(self) -> DVec3 {
        DVec3::new(self.0[0] as f64, self.0[1] as f64, self.0[2] as f64)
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

/// The first half of density diffusion ([`Parameters::density_diffusion`](crate::Parameters)
/// = delta > 0), after the summed densities `n` of this step: each fluid particle that `zones`
/// runs (not a halo copy) gets its carried offset added to its density. `fresh`: the offsets
/// are set first, from these summed densities (see the module's documentation).
pub(crate) fn add_density_offsets(kind: &[Kind], n0: f64, fresh: bool, zones: Zones<'_>, n: &mut [f64], offset: &mut [f64]) {
    let mine = |i: usize| kind[i] == Kind::Fluid && zones.runs(i) && !zones.is_halo(i);
    if fresh {
        offset.par_iter_mut().zip(n.par_iter()).enumerate().for_each(|(i, (o, n))| {
            *o = if mine(i) { (n0 - n).max(0.0) } else { 0.0 };
        });
    }
    n.par_iter_mut().zip(offset.par_iter()).enumerate().for_each(|(i, (n, o))| {
        if mine(i) {
            *n += o;
        }
    });
}

neighbour_pass! {
    /// The second half of density diffusion, after [`add_density_offsets`]: the offsets of the
    /// fluid particles that `zones` runs (not halo copies) diffuse the density's part beyond
    /// the hydrostatic, reading the densities `n` of their fluid neighbours (halo copies' too:
    /// their owners' densities with offsets); `step` false: no diffusion step (the start of a
    /// run), the pressures only. Updates those particles' `n`, offsets and pressures.
    pub(crate) fn diffusion_step(
        grid: &CellGrid,
        pos: &[DVec3],
        kind: &[Kind],
        re: f64,
        n0: f64,
        lambda0: f64,
        rho0: f64,
        sound_speed: f64,
        gravity: DVec3,
        delta: f64,
        dt: f64,
        step: bool,
        zones: Zones<'_>,
        n: &mut [f64],
        offset: &mut [f64],
        pressure: &mut [f64],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        let c2 = sound_speed * sound_speed;
        let mine = |i: usize| kind[i] == Kind::Fluid && zones.runs(i) && !zones.is_halo(i);
        // dt delta re c 2 d / (lambda0 n0), and the hydrostatic difference's factor n0 / c^2.
        let coeff = dt * delta * re * sound_speed * 6.0 / (lambda0 * n0);
        let hydrostatic = n0 / c2;
        if !step {
            // No step (the start of a run): the densities and pressures with the offsets as they are.
            offset_pressures(kind, n0, rho0, sound_speed, zones, n, pressure);
            return;
        }
        // Each fluid particle's change of density, held in its pressure until the densities
        // are updated (the pressure is set from the new density next; no array per step).
        let total: &[f64] = n;
        pressure.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
            for (k, change) in chunk.iter_mut().enumerate() {
                let i = c * CHUNK + k;
                if !mine(i) {
                    continue;
                }
                let mut sum = 0.0;
                grid.for_each_pair(i, pos, re2, |&Pair { j, d, r, inv_r, .. }| {
                    if kind[j] == Kind::Fluid {
                        let w = weights(r, inv_r, re, inv_re).0;
                        sum += ((total[j] - total[i]) - hydrostatic * gravity.dot(d)) * w;
                    }
                });
                *change = coeff * sum;
            }
        });
        n.par_iter_mut().zip(offset.par_iter_mut()).zip(pressure.par_iter_mut()).enumerate().for_each(
            |(i, ((n, o), p))| {
                if mine(i) {
                    let dn = *p;
                    *o += dn;
                    *n += dn;
                    *p = equation_of_state(*n, n0, rho0, c2);
                }
            },
        );
    }
}

/// The pressures of the fluid particles that `zones` runs (not halo copies) from their
/// densities with offsets ([`add_density_offsets`]), for `Parameters::fused_diffusion`: the
/// offsets' diffusion step is then taken in the pressure gradient's pass
/// ([`crate::pressure_gradient`]), which reads these densities.
pub(crate) fn offset_pressures(kind: &[Kind], n0: f64, rho0: f64, sound_speed: f64, zones: Zones<'_>, n: &[f64], pressure: &mut [f64]) {
    let c2 = sound_speed * sound_speed;
    n.par_iter().zip(pressure.par_iter_mut()).enumerate().for_each(|(i, (n, p))| {
        if kind[i] == Kind::Fluid && zones.runs(i) && !zones.is_halo(i) {
            *p = equation_of_state(*n, n0, rho0, c2);
        }
    });
}

/// Density diffusion's step as the pressure gradient's pass takes it, for each fluid particle
/// it computes (see the module's documentation): the densities with offsets of this step, and
/// the step's coefficient `dt delta re c 2 d / (lambda0 n0)`, the hydrostatic difference's
/// factor `n0 / c^2` and gravity: the same terms in the same order as [`diffusion_step`]'s, so
/// the offsets' increments are bitwise the same from the same densities (tested).
pub(crate) struct Diffusion<'a> {
    pub n: &'a [f64],
    pub coeff: f64,
    pub hydrostatic: f64,
    pub gravity: DVec3,
}

impl Diffusion<'_> {
    pub(crate) fn of<'a>(params: &crate::Parameters, reference: &crate::kernel::ReferenceValues, n: &'a [f64]) -> Option<Diffusion<'a>> {
        (params.density_diffusion > 0.0 && params.fused_diffusion).then(|| {
            let c = params.sound_speed;
            Diffusion {
                n,
                coeff: params.dt * params.density_diffusion * params.re() * c * 6.0 / (reference.lambda0 * reference.n0),
                hydrostatic: reference.n0 / (c * c),
                gravity: params.gravity,
            }
        })
    }
}
