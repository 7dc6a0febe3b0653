//! What the instruments of a case measure, read off the state (no I/O; the output observes).
//!
//! - Water level at (x, y) ([`water_level`]): fluid particles whose centres lie within a
//!   horizontal radius R of the vertical line through (x, y) are sorted by height. The column
//!   starts at the lowest of them if that one is within one spacing of the bed (the top face of
//!   the highest wall, dummy or body particle in the cylinder below it, or the tank floor), and
//!   goes up while consecutive particles are at most 1.5 l0 apart in height; the free surface is
//!   the top of the column plus l0 / 2. A splash above the column is not counted (it is not
//!   connected), and a cylinder whose lowest fluid is not on the bed is dry (surface = bed).
//! - Front along a line ([`front`]): gauges every l0 / 2 from a start point in the water, wet
//!   while they read a depth of at least a threshold; the front is the leading edge of the
//!   farthest particle of the last wet gauge's column.
//! - Pressure at a point ([`point_value`]): the fluid particles f within a radius R of the
//!   point x, weighted by the Wendland function W(q) = (1 - q)^4 (1 + 4 q), q = |x - r_f| / R,
//!   each carried to x with the hydrostatic term, as the walls are (see [`crate::wall_pressure`]):
//!
//!   ```text
//!   P(x) = sum_f W (P_f + rho0 g . (x - r_f)) / sum_f W,      u(x) = sum_f W u_f / sum_f W
//!   ```
//!
//!   For a sensor of face diameter D on a surface, R = max(re, D / 2 + l0): the fluid in front
//!   of its face within the reach of the pressure operator. No fluid within R reads 0 (dry).
//! - Load on a set of wall particles ([`wall_load`]): the reaction of the pressure force those
//!   particles exert on the fluid in step 5 (METHOD.md section 3, with each fluid particle's own
//!   normalisation N_f), and its moment about a point:
//!
//!   ```text
//!   F = sum_f sum_{j in set} l0^3 d / N_f (P_f + P_j) (r_j - r_f) / r^2 w_grad(r),    M = sum (r_j - a) x F_fj
//!   ```
//!
//!   With free-slip walls each term keeps its part along the wall particle's normal, as in the
//!   step ([`crate::slip`]). Loads on bodies are the fluid and contact forces the body integrates each step.
//!
//! On a periodic y axis every query reads through the seam: each particle is seen at its image
//! nearest the point, column or fluid particle asking ([`crate::neighbours::CellGrid::for_each_image_in_box`]).

use glam::DVec3;

use crate::kernel::weight_gradient;
use crate::params::GradientForm;
use crate::particles::Kind;
use crate::pressure_gradient::weighted_pressure;
use crate::simulation::Simulation;

/// The free surface over one point of the floor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Level {
    /// Height of the free surface (m, world z).
    pub surface: f64,
    /// Height of the bed under it (m): the tank floor, or the top of a wall or body below.
    pub bed: f64,
}

impl Level {
    /// Water depth over the bed (m).
    pub fn depth(&self) -> f64 {
        self.surface - self.bed
    }
}

/// Water level at (x, y) with horizontal radius `radius` (see the module docs). `floor` is the
/// tank floor's height, the bed where no solid particle lies under the column.
pub fn water_level(sim: &Simulation, x: f64, y: f64, radius: f64, floor: f64) -> Level {
    column(sim, x, y, radius, floor, glam::DVec2::X).0
}

/// The level at (x, y) and the largest coordinate along `along` (a horizontal unit vector) of
/// the particles of its connected column (NEG_INFINITY when dry).
fn column(sim: &Simulation, x: f64, y: f64, radius: f64, floor: f64, along: glam::DVec2) -> (Level, f64) {
    let p = &sim.state.particles;
    let l0 = sim.params.spacing;
    let mut fluid: Vec<(f64, f64)> = Vec::new();
    let mut solid: Vec<f64> = Vec::new();
    sim.for_each_in_column(x, y, radius, |i, at| {
        if p.kind[i] == Kind::Fluid {
            fluid.push((at.z, along.x * at.x + along.y * at.y));
        } else {
            solid.push(at.z);
        }
    });
    fluid.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let bed_below = |z: f64| solid.iter().copied().filter(|&s| s < z).fold(f64::NEG_INFINITY, f64::max) + 0.5 * l0;
    let Some(&(first, s0)) = fluid.first() else {
        let bed = bed_below(f64::INFINITY).max(floor);
        return (Level { surface: bed, bed }, f64::NEG_INFINITY);
    };
    let bed = bed_below(first).max(floor);
    if first - 0.5 * l0 > bed + l0 {
        return (Level { surface: bed, bed }, f64::NEG_INFINITY);
    }
    let (mut top, mut reach) = (first, s0);
    for &(z, s) in &fluid[1..] {
        if z - top > 1.5 * l0 {
            break;
        }
        top = z;
        reach = reach.max(s);
    }
    (Level { surface: top + 0.5 * l0, bed }, reach)
}

/// Where the water's front is along a horizontal line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Front {
    /// Distance from the start along the direction to the front (m); 0 when the start is dry.
    pub distance: f64,
    /// Water depth at the last wet station (m).
    pub depth: f64,
}

/// The front of the water along the line from `start` in the horizontal unit direction `dir`,
/// at most `length` far: gauges of radius `radius` every l0 / 2 along the line, from the start
/// on, are wet while they read a depth of at least `threshold`; the first dry one ends the
/// search. The front is the leading edge (l0 / 2 ahead of the centre) of the farthest particle of
/// the last wet gauge's connected column, so water cut off from the start by a dry stretch
/// (a jet landing ahead, a splash) does not count, nor does a drop in the air over the line.
pub fn front(sim: &Simulation, start: glam::DVec2, dir: glam::DVec2, length: f64, radius: f64, threshold: f64, floor: f64) -> Front {
    let l0 = sim.params.spacing;
    let step = 0.5 * l0;
    let s_start = dir.dot(start);
    let mut out = Front { distance: 0.0, depth: 0.0 };
    let stations = (length / step).floor() as usize;
    for k in 0..=stations {
        let x = start + dir * (k as f64 * step);
        let (level, reach) = column(sim, x.x, x.y, radius, floor, dir);
        if level.depth() < threshold {
            break;
        }
        out = Front { distance: (reach + 0.5 * l0 - s_start).clamp(0.0, length), depth: level.depth() };
    }
    out
}

/// Pressure and velocity at a point, and the weight of fluid behind them (0: dry).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PointValue {
    /// Pa.
    pub pressure: f64,
    /// m/s.
    pub velocity: DVec3,
    /// Sum of the weights W of the fluid particles used (0 when none was within reach).
    pub weight: f64,
}

/// The Wendland weight W(q) = (1 - q)^4 (1 + 4 q) for q < 1.
#[inline]
pub fn wendland(q: f64) -> f64 {
    if q < 1.0 {
        (1.0 - q).powi(4) * (1.0 + 4.0 * q)
    } else {
        0.0
    }
}

/// Pressure and velocity of the fluid at `x` within `radius` (see the module docs).
pub fn point_value(sim: &Simulation, x: DVec3, radius: f64) -> PointValue {
    let p = &sim.state.particles;
    let (rho0, g) = (sim.params.density, sim.params.gravity);
    let (mut num, mut vel, mut den) = (0.0, DVec3::ZERO, 0.0);
    sim.for_each_near_point(x, radius, |i, at| {
        if p.kind[i] == Kind::Fluid {
            let w = wendland(at.distance(x) / radius);
            num += w * (p.pressure[i] + rho0 * g.dot(x - at));
            vel += w * p.vel[i];
            den += w;
        }
    });
    if den > 0.0 {
        PointValue { pressure: (num / den).max(0.0), velocity: vel / den, weight: den }
    } else {
        PointValue::default()
    }
}

/// Force (N) and moment (N m) of the fluid on a set of particles.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Load {
    pub force: DVec3,
    pub moment: DVec3,
}

/// The fluid's pressure force on the wall and dummy particles for which `member(i)` holds, and
/// its moment about `about` (see the module docs). `[lo, hi]` bounds the members' positions.
pub fn wall_load(sim: &Simulation, lo: DVec3, hi: DVec3, member: impl Fn(usize) -> bool + Sync, about: DVec3) -> Load {
    use rayon::prelude::*;
    let p = &sim.state.particles;
    let re = sim.params.re();
    let l0 = sim.params.spacing;
    // The fluid particles that may lie within re of a member, in index order.
    let margin = DVec3::splat(re + if sim.drift().is_finite() { sim.drift() } else { 0.0 });
    let mut fluid: Vec<usize> = Vec::new();
    sim.grid().for_each_image_in_box(lo - margin, hi + margin, |f, _| {
        if p.kind[f] == Kind::Fluid {
            fluid.push(f);
        }
    });
    fluid.sort_unstable();
    let n0_grad = sim.reference.n0_grad;
    let stiffness = sim.params.density * sim.params.sound_speed * sim.params.sound_speed;
    let parts: Vec<Load> = fluid
        .par_chunks(64)
        .map(|chunk| {
            let mut load = Load::default();
            for &f in chunk {
                let (xf, pf) = (p.pos[f], p.pressure[f]);
                let (mut weight_sum, mut sum, mut moment) = (0.0, DVec3::ZERO, DVec3::ZERO);
                sim.for_each_near_point(xf, re, |j, xj| {
                    let d = xj - xf;
                    let r2 = d.length_squared();
                    if j == f || r2 == 0.0 || r2 >= re * re {
                        return;
                    }
                    let w = weight_gradient(r2.sqrt(), re);
                    weight_sum += w;
                    if !p.kind[j].moves_freely() && member(j) {
                        let fj = (weighted_pressure(pf, stiffness, sim.params.gradient)
                            + weighted_pressure(p.pressure[j], stiffness, sim.params.gradient))
                            * w
                            / r2
                            * d;
                        let fj = match sim.slip() {
                            Some(s) => s.project(p.id[j], fj),
                            None => fj,
                        };
                        sum += fj;
                        moment += (p.pos[j] - about).cross(fj);
                    }
                });
                let norm = match sim.params.gradient {
                    GradientForm::Study | GradientForm::Consistent => n0_grad,
                    GradientForm::Corrected => weight_sum.max(n0_grad),
                };
                let c = l0.powi(3) * 3.0 / norm;
                load.force += c * sum;
                load.moment += c * moment;
            }
            load
        })
        .collect();
    parts.iter().fold(Load::default(), |a, b| Load { force: a.force + b.force, moment: a.moment + b.moment })
}
