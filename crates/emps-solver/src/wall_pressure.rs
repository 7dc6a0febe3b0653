//! Pressures of wall, dummy and rigid-body particles extrapolated from the fluid
//! ([`WallPressure::Extrapolated`](crate::WallPressure), the default).
//!
//! The study gives walls and rigid particles the pressure of their own number density. Under a
//! body that rests on a wall the lattice of wall and body particles is full but barely
//! compressed, so both carry almost no pressure there: the body loses the water pressure on its
//! underside and feels a third too little buoyancy (issue 8). Instead, as the wall treatment of
//! Adami, Hu and Adams (2012) does for SPH, a boundary particle b takes the pressure the water
//! would have at its place, from the fluid particles f within re and the hydrostatic term:
//!
//! ```text
//! P_b = max(0, sum_f w(r_bf) (P_f + rho0 g . (r_b - r_f)) / sum_f w(r_bf))
//! ```
//!
//! (the walls' own acceleration is left out: gates move at constant speed, and a body's
//! acceleration is small against g except in the instants of an impact). This is done for the
//! walls near moving particles, for every body particle, and for the dummies that another
//! body's particle has within re; dummies elsewhere keep P = 0 (with two or more wall layers no
//! fluid reaches them). Body particles, and the walls and dummies another body's particle has
//! within re, that have no fluid within re (the wall under a block's footprint, the block's own
//! particles touching it) take the same average over their
//! neighbours that already have a pressure, sweep after sweep (each sweep reaches one re
//! farther; Jacobi order, so the result does not depend on the order of the particles):
//!
//! ```text
//! P_b = max(0, sum_k w(r_bk) (P_k + rho0 g . (r_b - r_k)) / sum_k w(r_bk))    (k: wall, dummy,
//!                                                                              rigid with a pressure)
//! ```
//!
//! With every pressure around a body a linear field P = a + b . x on a full lattice, the
//! gradient operator returns b at each body particle and the pairs within the body cancel, so the
//! fluid force on the body is -V b (Archimedes) and the torque about the particles' centre is zero.

use std::sync::atomic::{AtomicU8, Ordering};

use glam::DVec3;
use rayon::prelude::*;

use crate::kernel::weights;
use crate::neighbours::{neighbour_pass, CellGrid, Pair};
use crate::particles::Kind;

/// Status of a particle in the extrapolation (`extrapolate`): nobody needs its pressure.
pub const NOT_NEEDED: u8 = 0;
/// Another body's particle has it within re.
pub const NEEDED: u8 = 1;
/// It has its extrapolated pressure.
pub const SET: u8 = 2;

/// Sweeps of the carrying-on stage: each reaches about one re farther from the fluid.
pub const SWEEPS: usize = 12;

/// Marks "no source within re" in the results of the two passes.
const NONE: f64 = f64::NEG_INFINITY;

neighbour_pass! {
    /// For the boundary particles in `list`: `(P, n)` extrapolated from the fluid within re
    /// (`P` = [`NONE`] when no fluid is near) and the number density over all kinds.
    fn from_fluid(
        grid: &CellGrid,
        pos: &[DVec3],
        kind: &[Kind],
        list: &[u32],
        pressure: &[f64],
        rho0: f64,
        gravity: DVec3,
        re: f64,
        out: &mut [(f64, f64)],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        out.par_chunks_mut(256).zip(list.par_chunks(256)).for_each(|(o, l)| {
            for (o, &i) in o.iter_mut().zip(l) {
                let i = i as usize;
                let (mut num, mut den, mut n) = (0.0, 0.0, 0.0);
                grid.for_each_pair(i, pos, re2, |&Pair { j, d, r, inv_r, .. }| {
                    let w = weights(r, inv_r, re, inv_re).0;
                    n += w;
                    if kind[j] == Kind::Fluid {
                        // r_b - r_f = -d.
                        num += w * (pressure[j] - rho0 * gravity.dot(d));
                        den += w;
                    }
                });
                *o = (if den > 0.0 { (num / den).max(0.0) } else { NONE }, n);
            }
        });
    }
}

neighbour_pass! {
    /// One sweep for the particles in `list`: the average over neighbours whose status is SET.
    fn from_boundary(
        grid: &CellGrid,
        pos: &[DVec3],
        status: &[AtomicU8],
        list: &[u32],
        pressure: &[f64],
        rho0: f64,
        gravity: DVec3,
        re: f64,
        out: &mut [f64],
    ) {
        let re2 = re * re;
        let inv_re = 1.0 / re;
        out.par_chunks_mut(256).zip(list.par_chunks(256)).for_each(|(o, l)| {
            for (o, &i) in o.iter_mut().zip(l) {
                let i = i as usize;
                let (mut num, mut den) = (0.0, 0.0);
                grid.for_each_pair(i, pos, re2, |&Pair { j, d, r, inv_r, .. }| {
                    if status[j].load(Ordering::Relaxed) == SET {
                        let w = weights(r, inv_r, re, inv_re).0;
                        num += w * (pressure[j] - rho0 * gravity.dot(d));
                        den += w;
                    }
                });
                *o = if den > 0.0 { (num / den).max(0.0) } else { NONE };
            }
        });
    }
}

/// What [`extrapolate`] needs of a simulation split over ranks (see [`crate::domain`]).
pub(crate) trait Ranks {
    /// Whether local particle i is this rank's own (not a halo copy of another's).
    fn owned(&self, i: usize) -> bool;
    /// Gives the halo copies their owners' pressures and statuses (their number densities are
    /// read by nobody but themselves).
    fn sync(&mut self, pressure: &mut [f64], status: &[AtomicU8]);
    /// The sum over ranks.
    fn sum(&mut self, x: usize) -> usize;
}

/// One process: every particle is its own.
pub(crate) struct OneRank;

impl Ranks for OneRank {
    fn owned(&self, _: usize) -> bool {
        true
    }
    fn sync(&mut self, _: &mut [f64], _: &[AtomicU8]) {}
    fn sum(&mut self, x: usize) -> usize {
        x
    }
}

/// Gives every rigid particle, every wall near moving particles and every wall or dummy marked
/// [`NEEDED`] in `status` its extrapolated pressure (and number density), after the fluid's
/// pressures are known. Particles
/// that no sweep reaches keep P = 0. Returns how many were left so (over all ranks). With
/// several ranks each does its own particles and refreshes the halo copies after each stage.
#[allow(clippy::too_many_arguments)]
pub(crate) fn extrapolate(
    grid: &CellGrid,
    pos: &[DVec3],
    kind: &[Kind],
    status: &[AtomicU8],
    rho0: f64,
    gravity: DVec3,
    re: f64,
    n: &mut [f64],
    pressure: &mut [f64],
    ranks: &mut (impl Ranks + Sync),
) -> usize {
    let list: Vec<u32> = (0..kind.len() as u32)
        .into_par_iter()
        .filter(|&i| {
            let i = i as usize;
            ranks.owned(i)
                && match kind[i] {
                    Kind::Fluid => false,
                    Kind::Rigid => true,
                    Kind::Wall => grid.near_busy(i) || status[i].load(Ordering::Relaxed) == NEEDED,
                    Kind::Dummy => status[i].load(Ordering::Relaxed) == NEEDED,
                }
        })
        .collect();
    if ranks.sum(list.len()) == 0 {
        return 0;
    }
    let mut values = vec![(0.0, 0.0); list.len()];
    from_fluid(grid, pos, kind, &list, pressure, rho0, gravity, re, &mut values);
    let mut waiting = Vec::new();
    for (&i, &(p, ni)) in list.iter().zip(&values) {
        let i = i as usize;
        n[i] = ni;
        if p == NONE {
            pressure[i] = 0.0;
            // Carried on only where a body needs it (walls no fluid reaches matter to nobody else).
            if kind[i] == Kind::Rigid || status[i].load(Ordering::Relaxed) == NEEDED {
                waiting.push(i as u32);
            }
        } else {
            pressure[i] = p;
            status[i].store(SET, Ordering::Relaxed);
        }
    }
    ranks.sync(pressure, status);
    let mut sweep = vec![0.0; waiting.len()];
    let mut left = ranks.sum(waiting.len());
    for _ in 0..SWEEPS {
        if left == 0 {
            break;
        }
        sweep.resize(waiting.len(), 0.0);
        from_boundary(grid, pos, status, &waiting, pressure, rho0, gravity, re, &mut sweep);
        let before = left;
        let mut still = Vec::new();
        for (&i, &p) in waiting.iter().zip(&sweep) {
            if p == NONE {
                still.push(i);
            } else {
                pressure[i as usize] = p;
            }
        }
        // Commit after the whole sweep (Jacobi): this sweep's values become sources next sweep.
        for (&i, &p) in waiting.iter().zip(&sweep) {
            if p != NONE {
                status[i as usize].store(SET, Ordering::Relaxed);
            }
        }
        waiting = still;
        ranks.sync(pressure, status);
        left = ranks.sum(waiting.len());
        if left == before {
            break;
        }
    }
    left
}
