//! The initial state of the water: on the lattice at zero pressure (the study's), or
//! compressed to its hydrostatic pressure before the first step.
//!
//! E-MPS takes the pressure from the number density, so water placed on the ideal lattice starts
//! at P = 0 everywhere and first falls onto itself under gravity: an acoustic transient (the
//! column sinks by about g H / c^2 of its height, overshoots and rings) before the flow proper.
//! [`hydrostatic`] removes it by placing each fluid particle where the still water would have it:
//!
//! - every connected body of water (fluid lattice cells joined through their faces) gets the
//!   level `z_s` of its highest particle plus l0 / 2, and each of its particles the pressure
//!   `P = rho0 |g| (z_s - z)`;
//! - the strain `eps(P)` that gives a lattice squeezed along z by `(1 - eps)` the number density
//!   of that pressure, `c^2 rho0 (n(eps) / n0 - 1) = P`, is solved on the ideal lattice (bisection);
//! - each vertical run of fluid cells is squeezed onto what lies under it (the floor, a body, an
//!   obstacle): the run's lowest face stays, every cell's height shrinks by its own `1 - eps`;
//! - the strains are then corrected a few times against the number density the particles really
//!   have (wall, dummy and body particles beside the water are not squeezed, so the water next to
//!   them must squeeze more to reach the same pressure), for cells deeper than re.
//!
//! The water's top thus drops by about `g H^2 / (2 c^2 k)` (k = d(n/n0)/d eps on the lattice, about
//! 1.4 at re = 2.1 l0), a fraction of l0. Gravity must point along -z.

use std::collections::HashMap;

use rustc_hash::FxHashMap;

use glam::DVec3;
use thiserror::Error;

use crate::kernel::{weight, ReferenceValues};
use crate::params::Parameters;
use crate::particles::{Kind, Particles};

/// How the water starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitialState {
    /// On the lattice at zero pressure (the study's).
    Lattice,
    /// Squeezed to its hydrostatic pressure by [`hydrostatic`].
    Hydrostatic,
}

#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum InitialStateError {
    #[error("a hydrostatic initial state needs gravity along -z, got {0:?}")]
    GravityNotVertical([f64; 3]),
    #[error("fluid particle {0} is not on the lattice")]
    OffLattice(u32),
    #[error(
        "the hydrostatic pressure {pressure:.4e} Pa needs a compression of more than half the spacing (sound speed too low for the depth)"
    )]
    TooDeep { pressure: f64 },
}

/// What [`hydrostatic`] did.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct HydrostaticReport {
    /// Connected bodies of water.
    pub water_bodies: usize,
    /// The largest pressure given (Pa) and the largest downward shift of a particle (m).
    pub max_pressure: f64,
    pub max_shift: f64,
}

/// Number density of the ideal lattice squeezed along z by `1 - eps`.
fn squeezed_number_density(eps: f64, re_l0: f64) -> f64 {
    let reach = re_l0.ceil() as i64 + 1;
    let mut n = 0.0;
    for k in -reach..=reach {
        for j in -reach..=reach {
            for i in -reach..=reach {
                if (i, j, k) == (0, 0, 0) {
                    continue;
                }
                let z = k as f64 * (1.0 - eps);
                let r = ((i * i + j * j) as f64 + z * z).sqrt();
                n += weight(r, re_l0);
            }
        }
    }
    n
}

/// The strain along z whose number density gives pressure `p` (Pa), by bisection.
pub fn strain_for_pressure(p: f64, params: &Parameters) -> Result<f64, InitialStateError> {
    if p <= 0.0 {
        return Ok(0.0);
    }
    let re_l0 = params.effective_radius;
    let n0 = ReferenceValues::cubic_lattice(1.0, re_l0).n0;
    let c2rho = params.sound_speed * params.sound_speed * params.density;
    let f = |eps: f64| c2rho * (squeezed_number_density(eps, re_l0) / n0 - 1.0) - p;
    let (mut lo, mut hi) = (0.0, 0.5);
    if f(hi) < 0.0 {
        return Err(InitialStateError::TooDeep { pressure: p });
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(0.5 * (lo + hi))
}

/// Squeezes the fluid particles of `particles` (on the lattice of `origin` and `params.spacing`)
/// to the hydrostatic state described in the module's documentation, and gives them that
/// pressure. Other particles are left as they are.
pub fn hydrostatic(particles: &mut Particles, origin: DVec3, params: &Parameters) -> Result<HydrostaticReport, InitialStateError> {
    squeeze(particles, origin, params, ITERATIONS)
}

/// Sweeps of the correction against the real number density.
const ITERATIONS: usize = 12;

fn squeeze(
    particles: &mut Particles,
    origin: DVec3,
    params: &Parameters,
    iterations: usize,
) -> Result<HydrostaticReport, InitialStateError> {
    let g = params.gravity;
    if !(g.x == 0.0 && g.y == 0.0 && g.z < 0.0) {
        return Err(InitialStateError::GravityNotVertical(g.to_array()));
    }
    let l0 = params.spacing;
    let rho_g = params.density * -g.z;
    // Lattice cell of every fluid particle.
    let mut cell_of: FxHashMap<[i64; 3], usize> = FxHashMap::default();
    let mut cells: Vec<[i64; 3]> = Vec::new();
    for i in 0..particles.len() {
        if particles.kind[i] != Kind::Fluid {
            continue;
        }
        let u = (particles.pos[i] - origin) / l0 - DVec3::splat(0.5);
        let c = u.round();
        if (u - c).abs().max_element() > 1e-6 {
            return Err(InitialStateError::OffLattice(particles.id[i]));
        }
        let c = [c.x as i64, c.y as i64, c.z as i64];
        cell_of.insert(c, i);
        cells.push(c);
    }
    cells.sort_unstable();

    // A periodic y axis: lattice rows past one side continue at the other.
    let first = ((params.domain_min.y - origin.y) / l0).round() as i64;
    let period = params.period_cells();
    let wrap_y = |j: i64| period.map_or(j, |n| first + (j - first).rem_euclid(n));

    // Connected bodies of water and their levels (the top of the highest cell).
    let mut component: FxHashMap<[i64; 3], usize> = FxHashMap::default();
    component.reserve(cells.len());
    let mut levels: Vec<i64> = Vec::new();
    for &start in &cells {
        if component.contains_key(&start) {
            continue;
        }
        let id = levels.len();
        let mut top = start[2];
        let mut stack = vec![start];
        component.insert(start, id);
        while let Some(c) = stack.pop() {
            top = top.max(c[2]);
            for d in [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]] {
                let n = [c[0] + d[0], wrap_y(c[1] + d[1]), c[2] + d[2]];
                if cell_of.contains_key(&n) && !component.contains_key(&n) {
                    component.insert(n, id);
                    stack.push(n);
                }
            }
        }
        levels.push(top);
    }

    // Strain of each depth below the level (in cells), solved once per depth.
    let mut strain: HashMap<i64, f64> = HashMap::new();
    let mut eps_of = |depth_cells: i64| -> Result<(f64, f64), InitialStateError> {
        let p = rho_g * l0 * (depth_cells as f64 + 0.5);
        if let Some(&e) = strain.get(&depth_cells) {
            return Ok((e, p));
        }
        let e = strain_for_pressure(p, params)?;
        strain.insert(depth_cells, e);
        Ok((e, p))
    };

    // Target pressure and first strain of every cell (that of the squeezed ideal lattice).
    let mut report = HydrostaticReport { water_bodies: levels.len(), ..Default::default() };
    let mut target = Vec::with_capacity(cells.len());
    let mut eps = Vec::with_capacity(cells.len());
    let mut depth = Vec::with_capacity(cells.len());
    for c in &cells {
        let d = levels[component[c]] - c[2];
        let (e, p) = eps_of(d)?;
        target.push(p);
        eps.push(e);
        depth.push(d);
        report.max_pressure = report.max_pressure.max(p);
    }
    // Each cell's particle, in the cells' order.
    let ids: Vec<usize> = cells.iter().map(|c| cell_of[c]).collect();
    let original: Vec<f64> = ids.iter().map(|&i| particles.pos[i].z).collect();
    place(particles, &cells, &ids, &eps, origin.z, l0);

    // Then the strains are corrected against the number density the particles really have
    // (walls, dummies and bodies beside them are not squeezed, so water beside a wall must
    // squeeze more): ITERATIONS Jacobi sweeps, each cell's strain moved by the pressure it
    // lacks over the lattice's d P / d eps, for cells deeper than re below the level (the top
    // layers are short of neighbours, their pressure is the free surface's).
    let c2rho = params.sound_speed * params.sound_speed * params.density;
    let n0 = ReferenceValues::cubic_lattice(1.0, params.effective_radius).n0;
    let stiffness = {
        let e = strain_for_pressure(0.5 * report.max_pressure.max(1e-9), params)?;
        if e > 0.0 {
            0.5 * report.max_pressure / e
        } else {
            c2rho
        }
    };
    let deep = (params.effective_radius).ceil() as i64;
    let re = params.re();
    let period = params.periodic_y.then_some((params.domain_min.y, params.domain_max.y - params.domain_min.y));
    // Only the deep cells' number densities are read.
    let corrected: Vec<usize> = (0..cells.len()).filter(|&k| depth[k] >= deep).collect();
    let corrected_ids: Vec<usize> = corrected.iter().map(|&k| ids[k]).collect();
    for _ in 0..iterations {
        let n = number_densities(particles, &corrected_ids, re, period);
        for (&k, &n) in corrected.iter().zip(&n) {
            let p = c2rho * (n / n0 - 1.0).max(0.0);
            eps[k] = (eps[k] + 0.7 * (target[k] - p) / stiffness).clamp(0.0, 0.5);
        }
        place(particles, &cells, &ids, &eps, origin.z, l0);
    }
    for (k, &i) in ids.iter().enumerate() {
        particles.pressure[i] = target[k];
        report.max_shift = report.max_shift.max(original[k] - particles.pos[i].z);
    }
    Ok(report)
}

/// Puts the fluid cells' particles at the heights their strains give: each vertical run of cells
/// stands on the face under its lowest cell, every cell's height shrunk by its own `1 - eps`.
/// `cells` is sorted by (x, y, z), so each column's cells come in rising z.
/// `ids[k]` is the particle of cell `cells[k]`.
fn place(particles: &mut Particles, cells: &[[i64; 3]], ids: &[usize], eps: &[f64], origin_z: f64, l0: f64) {
    let mut k = 0;
    while k < cells.len() {
        let mut end = k + 1;
        while end < cells.len() && cells[end][0] == cells[k][0] && cells[end][1] == cells[k][1] && cells[end][2] == cells[end - 1][2] + 1 {
            end += 1;
        }
        let mut z = origin_z + l0 * cells[k][2] as f64;
        for m in k..end {
            let h = l0 * (1.0 - eps[m]);
            particles.pos[ids[m]].z = z + 0.5 * h;
            z += h;
        }
        k = end;
    }
}

/// Number density (METHOD.md section 4, all kinds) of the particles `ids`, by a cell list of
/// edge re; each sum runs over the cells (z, then y, then x from low to high) and their particles
/// in a fixed order. With a periodic y axis (`period`: its lower end and length) the particles
/// within re of either side are also listed at their image one period across.
///
/// The cells cover the box of the particles `ids` and one cell around it (no point outside can
/// be within re of them), numbered x fastest, so that the three cells of a row around a particle
/// hold one contiguous run of the points sorted by cell (a counting sort, which keeps each
/// cell's points in their order). A candidate farther than re is passed over before its
/// distance's square root (its weight is zero, so the sums are those of taking every candidate).
/// Where that box has far more cells than there are points (water bodies far apart), the cells
/// are found through a hash map instead, with the same sums.
fn number_densities(particles: &Particles, ids: &[usize], re: f64, period: Option<(f64, f64)>) -> Vec<f64> {
    use rayon::prelude::*;
    let key = |x: DVec3| cell_key(x, re);
    if ids.is_empty() {
        return Vec::new();
    }
    let points = with_images(particles, re, period);
    let (mut lo, mut hi) = ([i64::MAX; 3], [i64::MIN; 3]);
    for &i in ids {
        let c = key(particles.pos[i]);
        for a in 0..3 {
            lo[a] = lo[a].min(c[a] - 1);
            hi[a] = hi[a].max(c[a] + 1);
        }
    }
    let dims = [0, 1, 2].map(|a| (hi[a] - lo[a] + 1) as u64);
    let cells = dims[0].saturating_mul(dims[1]).saturating_mul(dims[2]);
    // Far apart: the hash map's cells (the same points in the same order).
    if cells > 16 * points.len() as u64 + (1 << 20) {
        return number_densities_hashed(particles, ids, re, &points);
    }
    let dims = dims.map(|d| d as usize);
    let index = |c: [i64; 3]| -> Option<usize> {
        let u = [0, 1, 2].map(|a| c[a] - lo[a]);
        if (0..3).all(|a| u[a] >= 0 && (u[a] as usize) < dims[a]) {
            Some((u[2] as usize * dims[1] + u[1] as usize) * dims[0] + u[0] as usize)
        } else {
            None
        }
    };
    let cell: Vec<u32> = points.par_iter().map(|(x, _)| index(key(*x)).map_or(u32::MAX, |c| c as u32)).collect();
    let mut start = vec![0u32; dims[0] * dims[1] * dims[2] + 1];
    for &c in cell.iter().filter(|&&c| c != u32::MAX) {
        start[c as usize + 1] += 1;
    }
    for c in 1..start.len() {
        start[c] += start[c - 1];
    }
    let mut fill = start.clone();
    let mut sorted = vec![(DVec3::ZERO, 0usize); start[start.len() - 1] as usize];
    for (k, &c) in cell.iter().enumerate() {
        if c != u32::MAX {
            sorted[fill[c as usize] as usize] = points[k];
            fill[c as usize] += 1;
        }
    }
    // A cell is passed over where it lies clearly farther than re (its points' weights are
    // zero): the distances to the own cell's faces are taken a millionth of re short.
    let clear = re * re * (1.0 + 1e-9);
    ids.par_iter()
        .map(|&i| {
            let x = particles.pos[i];
            let c = key(x);
            // Distances to the own cell's lower and upper faces along each axis.
            let face = [x.x, x.y, x.z].map(|v| v / re).map(|v| v - v.floor());
            let gap = |a: usize, d: i64| -> f64 {
                let g = match d {
                    -1 => face[a],
                    1 => 1.0 - face[a],
                    _ => return 0.0,
                };
                ((g - 1e-6) * re).max(0.0)
            };
            let mut n = 0.0;
            for dz in -1..=1 {
                for dy in -1..=1 {
                    let across = gap(2, dz).powi(2) + gap(1, dy).powi(2);
                    if across >= clear {
                        continue;
                    }
                    // The particle's own cell is at least one cell inside the box; of the row's
                    // three cells, those within reach.
                    let row = index([c[0] - 1, c[1] + dy, c[2] + dz]).unwrap();
                    let first = if across + gap(0, -1).powi(2) < clear { row } else { row + 1 };
                    let last = if across + gap(0, 1).powi(2) < clear { row + 3 } else { row + 2 };
                    add_weights(&mut n, x, i, &sorted[start[first] as usize..start[last] as usize], re);
                }
            }
            n
        })
        .collect()
}

/// Every particle (position, index), then with a periodic y axis (`period`: its lower end and
/// length) the images one period across of those within re of either side.
fn with_images(particles: &Particles, re: f64, period: Option<(f64, f64)>) -> Vec<(DVec3, usize)> {
    let mut points: Vec<(DVec3, usize)> = particles.pos.iter().enumerate().map(|(j, x)| (*x, j)).collect();
    if let Some((low, length)) = period {
        for (j, x) in particles.pos.iter().enumerate() {
            if x.y < low + re {
                points.push((*x + DVec3::new(0.0, length, 0.0), j));
            }
            if x.y >= low + length - re {
                points.push((*x - DVec3::new(0.0, length, 0.0), j));
            }
        }
    }
    points
}

/// [`number_densities`] with its cells in a hash map (a list of points per cell, in the points'
/// order).
fn number_densities_hashed(particles: &Particles, ids: &[usize], re: f64, points: &[(DVec3, usize)]) -> Vec<f64> {
    use rayon::prelude::*;
    let mut grid: FxHashMap<[i64; 3], Vec<(DVec3, usize)>> = FxHashMap::default();
    for p in points {
        grid.entry(cell_key(p.0, re)).or_default().push(*p);
    }
    ids.par_iter()
        .map(|&i| {
            let x = particles.pos[i];
            let c = cell_key(x, re);
            let mut n = 0.0;
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        if let Some(list) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                            add_weights(&mut n, x, i, list, re);
                        }
                    }
                }
            }
            n
        })
        .collect()
}

/// The cell of edge re that holds `x` (cells from the origin).
fn cell_key(x: DVec3, re: f64) -> [i64; 3] {
    let c = (x / re).floor();
    [c.x as i64, c.y as i64, c.z as i64]
}

/// Adds to `n` the weights of the candidates (position, particle) other than particle `i`, in
/// their order, for particle `i` at `x`. A candidate farther than re (with room for rounding) is
/// passed over before its distance's square root: its weight is zero.
#[inline]
fn add_weights(n: &mut f64, x: DVec3, i: usize, candidates: &[(DVec3, usize)], re: f64) {
    let far = re * re * (1.0 + 1e-12);
    for &(y, j) in candidates {
        let d = y - x;
        if j != i && d.length_squared() < far {
            *n += weight(d.length(), re);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cell grid's number densities are bitwise those of the hash map's cells (the same
    /// candidates in the same order, those beyond re passed over), and both are the definition's
    /// (every other particle's weight) to rounding: on a jittered lattice with points on cell
    /// faces, a periodic y axis, and two water bodies far apart (the hash map's case).
    #[test]
    fn number_densities_are_the_definitions_on_a_grid_and_in_a_hash_map() {
        let (l0, re) = (0.01, 0.021);
        let mut seed = 7u64;
        let mut rnd = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut p = Particles::default();
        for k in 0..8 {
            for j in 0..6 {
                for i in 0..9 {
                    let jitter = if (i + j + k) % 5 == 0 { DVec3::ZERO } else { DVec3::new(rnd(), rnd(), rnd()) * 0.3 * l0 };
                    let kind = if k == 0 { Kind::Wall } else { Kind::Fluid };
                    p.push(DVec3::new(i as f64, j as f64, k as f64) * l0 + jitter, kind, 0);
                }
            }
        }
        // Points exactly on cell faces and re apart.
        p.push(DVec3::new(2.0 * re, 2.0 * re, 2.0 * re), Kind::Fluid, 0);
        p.push(DVec3::new(3.0 * re, 2.0 * re, 2.0 * re), Kind::Fluid, 0);
        let ids: Vec<usize> = (0..p.len()).filter(|&i| p.kind[i] == Kind::Fluid).collect();
        for period in [None, Some((-0.5 * l0, 6.0 * l0))] {
            let images = with_images(&p, re, period);
            let grid = number_densities(&p, &ids, re, period);
            let hashed = number_densities_hashed(&p, &ids, re, &images);
            assert!(grid.iter().zip(&hashed).all(|(a, b)| a.to_bits() == b.to_bits()), "{period:?}");
            for (k, &i) in ids.iter().enumerate() {
                let exact: f64 = images.iter().filter(|(_, j)| *j != i).map(|(y, _)| weight((*y - p.pos[i]).length(), re)).sum();
                assert!((grid[k] - exact).abs() < 1e-12 * exact.max(1.0), "{i}: {} against {exact}", grid[k]);
            }
            assert!(grid.iter().any(|&n| n > 5.0), "{grid:?}");
        }
        // A second body of water 10 km away: too many cells for the grid (some 17 million for 437
        // points), so the hash map's.
        let near = number_densities(&p, &ids, re, None);
        let first = p.len();
        for i in 0..3 {
            p.push(DVec3::new(10_000.0 + i as f64 * l0, 0.0, 0.0), Kind::Fluid, 0);
        }
        let mut far_ids = ids.clone();
        far_ids.extend(first..p.len());
        let both = number_densities(&p, &far_ids, re, None);
        assert!(both[..ids.len()].iter().zip(&near).all(|(a, b)| a.to_bits() == b.to_bits()));
        let two = weight(l0, re) + weight(2.0 * l0, re);
        // (At 10 km the positions carry about 2e-12 m of rounding, hence the looser bound.)
        assert!((both[ids.len()] - two).abs() < 1e-9, "{}", both[ids.len()]);
    }

    #[test]
    fn the_squeezed_lattice_has_the_pressure_asked_for() {
        let mut params = Parameters::new(0.01, 2.0, DVec3::splat(-1.0), DVec3::splat(1.0));
        params.sound_speed = 10.0;
        let n0 = ReferenceValues::cubic_lattice(1.0, 2.1).n0;
        assert!((squeezed_number_density(0.0, 2.1) - n0).abs() < 1e-12);
        for p in [10.0, 1000.0, 3000.0] {
            let e = strain_for_pressure(p, &params).unwrap();
            let got = 100.0 * 1000.0 * (squeezed_number_density(e, 2.1) / n0 - 1.0);
            assert!((got - p).abs() < 1e-6 * p, "{p}: {got}");
            // Small strains: about p / (rho c^2 k) with k between 1 and 2 (the uniaxial volume
            // change is eps, the number density grows a little faster than the volume shrinks).
            let k = p / (100.0 * 1000.0 * e);
            assert!(k > 1.0 && k < 2.0, "k = {k}");
        }
        assert_eq!(strain_for_pressure(-1.0, &params).unwrap(), 0.0);
        assert!(matches!(strain_for_pressure(1e9, &params), Err(InitialStateError::TooDeep { .. })));
    }

    #[test]
    fn columns_squeeze_onto_their_floor_with_their_levels() {
        // The layout, without the correction against the real number density (these columns
        // have no neighbours beside them; see tests/still_water.rs for the corrected state).
        // Two separate pools (3 and 5 cells deep) and one pool with a step, on the lattice.
        let l0 = 0.01;
        let mut params = Parameters::new(l0, 2.0, DVec3::splat(-1.0), DVec3::splat(1.0));
        params.sound_speed = 5.0;
        let mut p = Particles::default();
        let at = |i: i64, j: i64, k: i64| DVec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * l0;
        for k in 0..3 {
            p.push(at(0, 0, k), Kind::Fluid, 0);
        }
        for k in 0..5 {
            p.push(at(5, 0, k), Kind::Fluid, 0);
            p.push(at(6, 0, k), Kind::Fluid, 0);
        }
        // A cell of water on a ledge, joined to the deep pool through x: it takes its level.
        p.push(at(7, 0, 3), Kind::Fluid, 0);
        p.push(at(7, 0, 4), Kind::Fluid, 0);
        p.push(at(3, 0, 0), Kind::Wall, 0);
        let before = p.clone();
        let r = squeeze(&mut p, DVec3::ZERO, &params, 0).unwrap();
        assert_eq!(r.water_bodies, 2);
        let rho_g = 1000.0 * 9.81;
        for i in 0..p.len() {
            if p.kind[i] != Kind::Fluid {
                assert_eq!(p.pos[i], before.pos[i]);
                continue;
            }
            let top = if before.pos[i].x < 0.02 { 3.0 } else { 5.0 } * l0;
            assert!((p.pressure[i] - rho_g * (top - before.pos[i].z)).abs() < 1e-9);
            // Shifted down, never up, by less than the column's total strain.
            let shift = before.pos[i].z - p.pos[i].z;
            assert!(shift > 0.0 && shift < 5.0 * l0 * strain_for_pressure(rho_g * top, &params).unwrap());
            assert_eq!((p.pos[i].x, p.pos[i].y), (before.pos[i].x, before.pos[i].y));
        }
        // Within a column, the squeezed spacing is l0 (1 - eps) of the pressures either side.
        let col: Vec<f64> = (0..p.len())
            .filter(|&i| p.kind[i] == Kind::Fluid && before.pos[i].x < 0.06 && before.pos[i].x > 0.05)
            .map(|i| p.pos[i].z)
            .collect();
        for w in col.windows(2) {
            assert!(w[1] - w[0] < l0 && w[1] - w[0] > 0.9 * l0);
        }
        // The ledge's lower cell stands on the face at z = 3 l0 (what is under it stays).
        let ledge = (0..p.len()).find(|&i| before.pos[i] == at(7, 0, 3)).unwrap();
        let eps = strain_for_pressure(rho_g * 1.5 * l0, &params).unwrap();
        assert!((p.pos[ledge].z - (3.0 * l0 + 0.5 * l0 * (1.0 - eps))).abs() < 1e-12);
        params.gravity = DVec3::new(1.0, 0.0, -9.81);
        assert!(matches!(hydrostatic(&mut p.clone(), DVec3::ZERO, &params), Err(InitialStateError::GravityNotVertical(_))));
        params.gravity = DVec3::new(0.0, 0.0, -9.81);
        let mut off = before.clone();
        off.pos[0].x += 0.3 * l0;
        assert_eq!(hydrostatic(&mut off, DVec3::ZERO, &params), Err(InitialStateError::OffLattice(0)));
    }

    #[test]
    fn a_periodic_tank_squeezes_the_same_on_the_seam() {
        // Still water 0.08 m deep in a tank periodic across its 0.08 m width: every column at
        // the same x is squeezed the same, those on the seam too (their neighbours across it are
        // counted); without the period the columns beside the missing side walls squeeze less.
        use crate::scene::{build_scene, Box3, SceneSpec, TankSpec};
        let l0 = 0.01;
        let interior = Box3 { min: DVec3::ZERO, max: DVec3::new(0.1, 0.08, 0.12) };
        let spec = SceneSpec {
            spacing: l0,
            origin: DVec3::ZERO,
            tank: Some(TankSpec { interior, wall_layers: 2, dummy_layers: 2, periodic_y: true }),
            fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(0.1, 0.08, 0.08) }],
            gates: vec![],
            solids: vec![],
            bodies: vec![],
        };
        let (before, _, _, _) = build_scene(&spec).unwrap();
        let mut params = Parameters::new(l0, 1.25, DVec3::new(-0.05, 0.0, -0.05), DVec3::new(0.15, 0.08, 0.2));
        let spread = |params: &Parameters| {
            let mut p = before.clone();
            let r = hydrostatic(&mut p, DVec3::ZERO, params).unwrap();
            assert_eq!(r.water_bodies, 1);
            // Largest difference in z between particles of the same lattice x and z.
            let mut by: HashMap<[i64; 2], (f64, f64)> = HashMap::new();
            for i in 0..p.len() {
                if p.kind[i] == Kind::Fluid {
                    let k = [(before.pos[i].x / l0) as i64, (before.pos[i].z / l0) as i64];
                    let e = by.entry(k).or_insert((f64::MAX, f64::MIN));
                    *e = (e.0.min(p.pos[i].z), e.1.max(p.pos[i].z));
                }
            }
            by.values().map(|(lo, hi)| hi - lo).fold(0.0, f64::max)
        };
        let open = spread(&params);
        params.periodic_y = true;
        let periodic = spread(&params);
        assert!(periodic < 1e-9 * l0, "periodic: columns differ by {periodic} m");
        assert!(open > 1e-5 * l0, "without the period the seam columns should differ ({open} m)");
    }
}
