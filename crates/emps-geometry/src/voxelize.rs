//! CAD to particles: one particle per lattice cell of edge `spacing` whose sample point (the cell
//! centre, or the cell node) lies inside the solid. Cells are never filled because the surface
//! touches them; the inside test alone decides.
//!
//! The lattice is global: sample points are `origin + spacing * (i + offset)` for integer `i`, with
//! `offset = 1/2` (centre placement) or `0` (node placement), so that particles of different parts of
//! a scene, voxelised separately, sit on one lattice with no gap or overlap.

use glam::DVec3;
use rayon::prelude::*;
use thiserror::Error;

use crate::bvh::Bvh;
use crate::mesh::{Aabb, Mesh};

/// Where in each cell the inside test is made, and so where the particle sits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Placement {
    /// At the cell centre: `origin + spacing * (i + 1/2)`.
    Centre,
    /// At the cell node (corner): `origin + spacing * i`.
    Node,
}

/// How inside is decided.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InsideMethod {
    /// Scanline for watertight meshes, winding number otherwise.
    Auto,
    /// Generalised winding number |w| > 1/2, tree-accelerated. Robust to holes, overlapping
    /// shells and open pieces.
    Winding,
    /// Signed crossing count along lattice rows: the exact winding number of a closed mesh, so
    /// overlapping shells unite and cavities stay empty. Fast.
    Scanline,
    /// Crossing parity along lattice rows: orientation-free; overlapping shells cancel.
    Parity,
}

/// A cubic lattice.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Lattice {
    /// Cell edge l0 (same units as the mesh).
    pub spacing: f64,
    /// A cell node of the lattice.
    pub origin: DVec3,
    pub placement: Placement,
}

impl Lattice {
    fn offset(&self) -> f64 {
        match self.placement {
            Placement::Centre => 0.5,
            Placement::Node => 0.0,
        }
    }

    /// Sample point (particle position) of lattice index `i`.
    #[inline]
    pub fn point(&self, i: [i64; 3]) -> DVec3 {
        let o = self.offset();
        self.origin + self.spacing * DVec3::new(i[0] as f64 + o, i[1] as f64 + o, i[2] as f64 + o)
    }

    /// The smallest index range whose sample points cover `bounds` (possibly empty along an axis).
    pub fn index_range(&self, bounds: &Aabb) -> ([i64; 3], [i64; 3]) {
        let o = self.offset();
        let lo = ((bounds.min - self.origin) / self.spacing - DVec3::splat(o)).ceil();
        let hi = ((bounds.max - self.origin) / self.spacing - DVec3::splat(o)).floor();
        ([lo.x as i64, lo.y as i64, lo.z as i64], [hi.x as i64, hi.y as i64, hi.z as i64])
    }
}

/// Options of [`voxelize`].
#[derive(Clone, Copy, Debug)]
pub struct VoxelizeOptions {
    /// Cell edge l0 (mesh units).
    pub spacing: f64,
    /// A lattice node; `None` puts one at the mesh's bounding-box minimum.
    pub origin: Option<DVec3>,
    pub placement: Placement,
    pub method: InsideMethod,
    /// Refuse grids with more cells than this (memory guard, checked before allocating).
    pub max_cells: u64,
    /// Far-field acceptance ratio of the fast winding number.
    pub beta: f64,
}

impl Default for VoxelizeOptions {
    fn default() -> Self {
        VoxelizeOptions {
            spacing: 0.01,
            origin: None,
            placement: Placement::Centre,
            method: InsideMethod::Auto,
            max_cells: 2_000_000_000,
            beta: 2.0,
        }
    }
}

/// Why a voxelisation cannot be made.
#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum VoxelizeError {
    #[error("spacing must be a positive finite length, got {0}")]
    BadSpacing(f64),
    #[error("origin must be finite, got {0}")]
    BadOrigin(DVec3),
    #[error("the mesh has no triangles")]
    EmptyMesh,
    #[error("the mesh has non-finite coordinates")]
    NonFiniteMesh,
    #[error("the grid would have {cells:.3e} cells ({nx:.0} x {ny:.0} x {nz:.0}), more than the {limit} this machine can hold; use a larger spacing")]
    TooManyCells { cells: f64, nx: f64, ny: f64, nz: f64, limit: u64 },
}

/// The particles of a voxelised solid.
#[derive(Clone, Debug)]
pub struct Voxels {
    pub lattice: Lattice,
    /// The method actually used (never `Auto`).
    pub method: InsideMethod,
    /// Lowest lattice index of the grid searched, and its size in cells.
    pub grid_min: [i64; 3],
    pub grid_dims: [usize; 3],
    /// Lattice indices of the inside cells, ordered by z, then y, then x.
    pub indices: Vec<[i64; 3]>,
}

impl Voxels {
    /// Particle positions (sample points of the inside cells).
    pub fn positions(&self) -> Vec<DVec3> {
        self.indices.iter().map(|&i| self.lattice.point(i)).collect()
    }

    /// Volume of the particles: count times spacing cubed.
    pub fn particle_volume(&self) -> f64 {
        self.indices.len() as f64 * self.lattice.spacing.powi(3)
    }
}

/// Voxelises `mesh`. `watertight` (from the repair report) lets `Auto` take the scanline path.
pub fn voxelize(mesh: &Mesh, watertight: bool, options: &VoxelizeOptions) -> Result<Voxels, VoxelizeError> {
    let l0 = options.spacing;
    if !(l0.is_finite() && l0 > 0.0) {
        return Err(VoxelizeError::BadSpacing(l0));
    }
    if mesh.triangles.is_empty() {
        return Err(VoxelizeError::EmptyMesh);
    }
    let bounds = mesh.bounds();
    if !(bounds.min.is_finite() && bounds.max.is_finite()) {
        return Err(VoxelizeError::NonFiniteMesh);
    }
    let origin = options.origin.unwrap_or(bounds.min);
    if !origin.is_finite() {
        return Err(VoxelizeError::BadOrigin(origin));
    }
    let lattice = Lattice { spacing: l0, origin, placement: options.placement };
    // Size check in floating point first, so absurd spacings cannot overflow an integer.
    let o = lattice.offset();
    let lo_f = ((bounds.min - origin) / l0 - DVec3::splat(o)).ceil();
    let hi_f = ((bounds.max - origin) / l0 - DVec3::splat(o)).floor();
    let dims_f = (hi_f - lo_f + DVec3::ONE).max(DVec3::ZERO);
    let cells = dims_f.x * dims_f.y * dims_f.z;
    if !cells.is_finite() || cells > options.max_cells as f64 || dims_f.max_element() > 1e9 {
        return Err(VoxelizeError::TooManyCells { cells, nx: dims_f.x, ny: dims_f.y, nz: dims_f.z, limit: options.max_cells });
    }
    let (grid_min, _) = lattice.index_range(&bounds);
    let grid_dims = [dims_f.x as usize, dims_f.y as usize, dims_f.z as usize];
    let method = match options.method {
        InsideMethod::Auto if watertight => InsideMethod::Scanline,
        InsideMethod::Auto => InsideMethod::Winding,
        m => m,
    };
    let indices = if grid_dims.contains(&0) {
        Vec::new()
    } else {
        match method {
            InsideMethod::Winding => winding_cells(mesh, &lattice, grid_min, grid_dims, options.beta),
            _ => scanline_cells(mesh, &lattice, grid_min, grid_dims, method == InsideMethod::Parity),
        }
    };
    Ok(Voxels { lattice, method, grid_min, grid_dims, indices })
}

fn winding_cells(mesh: &Mesh, lattice: &Lattice, grid_min: [i64; 3], dims: [usize; 3], beta: f64) -> Vec<[i64; 3]> {
    let bvh = Bvh::new(mesh);
    let rows = dims[1] * dims[2];
    let per_row: Vec<Vec<[i64; 3]>> = (0..rows)
        .into_par_iter()
        .map(|r| {
            let (j, k) = ((r % dims[1]) as i64 + grid_min[1], (r / dims[1]) as i64 + grid_min[2]);
            (0..dims[0] as i64)
                .map(|i| [i + grid_min[0], j, k])
                .filter(|&idx| bvh.winding_number(mesh, lattice.point(idx), beta).abs() > 0.5)
                .collect()
        })
        .collect();
    per_row.concat()
}

/// A ray along +x through a row of sample points meets a triangle.
#[derive(Clone, Copy)]
struct Crossing {
    row: u64,
    x: f64,
    /// +1 entering the solid (outward normal towards -x), -1 leaving.
    weight: i8,
}

/// Sign of the edge function of edge (p, q) at point s in the (y, z) plane, never zero: edges are
/// evaluated in a canonical endpoint order, so two triangles sharing an edge get exactly opposite
/// values, and a zero is broken by the symbolic shift s + (eps, eps^2), the same for every triangle.
#[inline]
fn edge_sign(p: (f64, f64), q: (f64, f64), s: (f64, f64)) -> i8 {
    let forward = p < q;
    let (lo, hi) = if forward { (p, q) } else { (q, p) };
    let (dy, dz) = (hi.0 - lo.0, hi.1 - lo.1);
    let e = dy * (s.1 - lo.1) - dz * (s.0 - lo.0);
    let sign = if e > 0.0 {
        1
    } else if e < 0.0 {
        -1
    } else if dz != 0.0 {
        if -dz > 0.0 {
            1
        } else {
            -1
        }
    } else if dy > 0.0 {
        1
    } else {
        -1
    };
    if forward {
        sign
    } else {
        -sign
    }
}

/// Where the ray along +x through the sample point `s` = (y, z) meets triangle `t` (normal `n`,
/// x extent `x_range`), with +1 entering the solid and -1 leaving, or `None` if it misses (by
/// the edge functions' signs, so a shared edge is counted once).
#[inline]
fn crossing(t: &[DVec3; 3], n: DVec3, x_range: (f64, f64), s: (f64, f64)) -> Option<(f64, i8)> {
    let [a, b, c] = *t;
    let (ya, yb, yc) = ((a.y, a.z), (b.y, b.z), (c.y, c.z));
    let e0 = edge_sign(ya, yb, s);
    if e0 != edge_sign(yb, yc, s) || e0 != edge_sign(yc, ya, s) {
        return None;
    }
    let (y, z) = s;
    let x = if n.x != 0.0 { a.x - (n.y * (y - a.y) + n.z * (z - a.z)) / n.x } else { a.x };
    Some((x.clamp(x_range.0, x_range.1), -e0))
}

/// The start of each row's run of sorted crossings, and their end.
fn row_starts(crossings: &[Crossing]) -> Vec<usize> {
    let mut starts: Vec<usize> = (0..crossings.len()).filter(|&i| i == 0 || crossings[i - 1].row != crossings[i].row).collect();
    starts.push(crossings.len());
    starts
}

/// The lattice indices of every row's runs of inside cells (first, past the last), each row's
/// written straight into its place of one array, in parallel.
fn cells_of_runs(runs: &[Vec<(i64, i64)>], starts: &[usize], crossings: &[Crossing], ny: i64, grid_min: [i64; 3]) -> Vec<[i64; 3]> {
    let lens: Vec<usize> = runs.iter().map(|r| r.iter().map(|&(a, b)| (b - a) as usize).sum()).collect();
    let mut cells = vec![[0i64; 3]; lens.iter().sum()];
    let mut slices: Vec<&mut [[i64; 3]]> = Vec::with_capacity(runs.len());
    let mut rest: &mut [[i64; 3]] = &mut cells;
    for &len in &lens {
        let (part, tail) = std::mem::take(&mut rest).split_at_mut(len);
        slices.push(part);
        rest = tail;
    }
    slices.into_par_iter().zip(runs.par_iter().zip(starts.par_windows(2))).for_each(|(part, (r, w))| {
        let row = crossings[w[0]].row as i64;
        let (j, k) = (row % ny + grid_min[1], row / ny + grid_min[2]);
        let mut at = 0;
        for &(a, b) in r {
            for i in a..b {
                part[at] = [i + grid_min[0], j, k];
                at += 1;
            }
        }
    });
    cells
}

/// The first index `i` in `0..=n` whose sample coordinate `of(i)` is at least `v` (above `v` when
/// `strictly`), with `n` where none is. `of` is non-decreasing (a lattice axis) and `guess` an
/// estimate of the answer; the walk from it compares the very coordinates the tests use, so the
/// answer does not depend on the estimate's rounding.
#[inline]
fn first_index(v: f64, strictly: bool, guess: f64, n: i64, of: impl Fn(i64) -> f64) -> i64 {
    let reached = |i: i64| if strictly { of(i) > v } else { of(i) >= v };
    // A saturating cast (NaN to 0); the walk corrects the truncation.
    let mut i = (guess as i64).clamp(0, n);
    while i > 0 && reached(i - 1) {
        i -= 1;
    }
    while i < n && !reached(i) {
        i += 1;
    }
    i
}

/// The rows (y, z) of sample points are tested against each triangle whose bounding box, widened
/// by a millionth of a spacing, holds them (a point outside a triangle's box is outside the
/// triangle; the margin keeps the edge functions' rounding from deciding otherwise). A row's
/// crossings, sorted along x, then give its runs of inside cells directly: cell i counts the
/// crossings at x <= its sample's x, so each crossing switches the state from the first cell at or
/// past it, found by [`first_index`] on the lattice's own coordinates.
fn scanline_cells(mesh: &Mesh, lattice: &Lattice, grid_min: [i64; 3], dims: [usize; 3], parity: bool) -> Vec<[i64; 3]> {
    let l0 = lattice.spacing;
    let p0 = lattice.point(grid_min);
    let (nx, ny, nz) = (dims[0] as i64, dims[1] as i64, dims[2] as i64);
    // The sample coordinates along each axis, as `Lattice::point` computes them (componentwise).
    let o = lattice.offset();
    let axis = |a: usize| move |i: i64| lattice.origin[a] + l0 * ((i + grid_min[a]) as f64 + o);
    let (x_of, y_of, z_of) = (axis(0), axis(1), axis(2));
    let margin = 1e-6 * l0;
    // Estimates only: a product rather than a division.
    let inv = 1.0 / l0;
    let chunk = 4096;
    let mut crossings: Vec<Crossing> = (0..mesh.triangles.len())
        .into_par_iter()
        .chunks(chunk)
        .flat_map_iter(|tris| {
            let mut out = Vec::new();
            for t in tris {
                let [a, b, c] = mesh.corners(t);
                let ymin = a.y.min(b.y).min(c.y) - margin;
                let ymax = a.y.max(b.y).max(c.y) + margin;
                let zmin = a.z.min(b.z).min(c.z) - margin;
                let zmax = a.z.max(b.z).max(c.z) + margin;
                let j0 = first_index(ymin, false, (ymin - p0.y) * inv, ny, y_of);
                let j1 = first_index(ymax, true, (ymax - p0.y) * inv, ny, y_of);
                let k0 = first_index(zmin, false, (zmin - p0.z) * inv, nz, z_of);
                let k1 = first_index(zmax, true, (zmax - p0.z) * inv, nz, z_of);
                if j0 >= j1 || k0 >= k1 {
                    continue;
                }
                let n = (b - a).cross(c - a);
                let (xmin, xmax) = (a.x.min(b.x).min(c.x), a.x.max(b.x).max(c.x));
                for k in k0..k1 {
                    let z = z_of(k);
                    for j in j0..j1 {
                        let y = y_of(j);
                        if let Some((x, weight)) = crossing(&[a, b, c], n, (xmin, xmax), (y, z)) {
                            out.push(Crossing { row: (k * ny + j) as u64, x, weight });
                        }
                    }
                }
            }
            out
        })
        .collect();
    crossings.par_sort_unstable_by(|p, q| p.row.cmp(&q.row).then(p.x.total_cmp(&q.x)));

    // Row groups, walked in parallel; the order of the result is fixed by the row order.
    let starts = row_starts(&crossings);
    // Per row, the runs of inside cells (first, past the last); then each row's cells written
    // straight into its place of one array (no per-row vectors to gather).
    let runs: Vec<Vec<(i64, i64)>> = starts
        .par_windows(2)
        .map(|w| {
            let group = &crossings[w[0]..w[1]];
            let mut out: Vec<(i64, i64)> = Vec::new();
            let (mut winding, mut count) = (0i32, 0u32);
            let mut open: Option<i64> = None;
            let mut next = 0;
            while next < group.len() {
                // The first cell that counts this crossing; the ones it shares with the next
                // crossings switch the state together.
                let i = first_index(group[next].x, false, (group[next].x - x_of(0)) * inv, nx, x_of);
                if i == nx {
                    break;
                }
                while next < group.len() && group[next].x <= x_of(i) {
                    winding += group[next].weight as i32;
                    count += 1;
                    next += 1;
                }
                let inside = if parity { count % 2 == 1 } else { winding != 0 };
                match (inside, open) {
                    (true, None) => open = Some(i),
                    (false, Some(a)) => {
                        out.push((a, i));
                        open = None;
                    }
                    _ => {}
                }
            }
            if let Some(a) = open {
                out.push((a, nx));
            }
            out
        })
        .collect();
    cells_of_runs(&runs, &starts, &crossings, ny, grid_min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{repair, RepairOptions};
    use crate::shapes::{torus, uv_sphere};
    use crate::tetrapod::{tetrapod_mesh, TetrapodParameters};

    /// The scanline test as it was first written, the oracle of the fast one's row ranges and
    /// runs: every triangle tested (by the same [`crossing`]) against the rows of its bounding
    /// box and one more on each side, and each row walked cell by cell, counting the crossings at
    /// or before the cell's sample point.
    #[allow(clippy::all)]
    fn scanline_cells_per_cell(mesh: &Mesh, lattice: &Lattice, grid_min: [i64; 3], dims: [usize; 3], parity: bool) -> Vec<[i64; 3]> {
        let l0 = lattice.spacing;
        let p0 = lattice.point(grid_min);
        let (ny, nz) = (dims[1] as i64, dims[2] as i64);
        let chunk = 4096;
        let mut crossings: Vec<Crossing> = (0..mesh.triangles.len())
            .into_par_iter()
            .chunks(chunk)
            .flat_map_iter(|tris| {
                let mut out = Vec::new();
                for t in tris {
                    let [a, b, c] = mesh.corners(t);
                    let ymin = a.y.min(b.y).min(c.y);
                    let ymax = a.y.max(b.y).max(c.y);
                    let zmin = a.z.min(b.z).min(c.z);
                    let zmax = a.z.max(b.z).max(c.z);
                    let j0 = (((ymin - p0.y) / l0).ceil() as i64 - 1).max(0);
                    let j1 = (((ymax - p0.y) / l0).floor() as i64 + 1).min(ny - 1);
                    let k0 = (((zmin - p0.z) / l0).ceil() as i64 - 1).max(0);
                    let k1 = (((zmax - p0.z) / l0).floor() as i64 + 1).min(nz - 1);
                    if j0 > j1 || k0 > k1 {
                        continue;
                    }
                    let n = (b - a).cross(c - a);
                    let (xmin, xmax) = (a.x.min(b.x).min(c.x), a.x.max(b.x).max(c.x));
                    for k in k0..=k1 {
                        let z = lattice.point([0, 0, k + grid_min[2]]).z;
                        for j in j0..=j1 {
                            let y = lattice.point([0, j + grid_min[1], 0]).y;
                            if let Some((x, weight)) = crossing(&[a, b, c], n, (xmin, xmax), (y, z)) {
                                out.push(Crossing { row: (k * ny + j) as u64, x, weight });
                            }
                        }
                    }
                }
                out
            })
            .collect();
        crossings.par_sort_unstable_by(|p, q| p.row.cmp(&q.row).then(p.x.total_cmp(&q.x)));

        // Row groups, walked in parallel; the order of the result is fixed by the row order.
        let starts = row_starts(&crossings);
        let x_of = |i: i64| lattice.point([i + grid_min[0], 0, 0]).x;
        // Per row, the runs of inside cells (first, past the last); then each row's cells written
        // straight into its place of one array (no per-row vectors to gather).
        let runs: Vec<Vec<(i64, i64)>> = starts
            .par_windows(2)
            .map(|w| {
                let group = &crossings[w[0]..w[1]];
                let mut out: Vec<(i64, i64)> = Vec::new();
                let (mut next, mut winding, mut count) = (0usize, 0i32, 0u32);
                let mut open: Option<i64> = None;
                for i in 0..dims[0] as i64 {
                    let x = x_of(i);
                    while next < group.len() && group[next].x <= x {
                        winding += group[next].weight as i32;
                        count += 1;
                        next += 1;
                    }
                    let inside = if parity { count % 2 == 1 } else { winding != 0 };
                    match (inside, open) {
                        (true, None) => open = Some(i),
                        (false, Some(a)) => {
                            out.push((a, i));
                            open = None;
                        }
                        _ => {}
                    }
                    if next == group.len() && !inside {
                        break;
                    }
                }
                if let Some(a) = open {
                    out.push((a, dims[0] as i64));
                }
                out
            })
            .collect();
        cells_of_runs(&runs, &starts, &crossings, ny, grid_min)
    }

    #[test]
    fn scanline_runs_match_the_cell_by_cell_walk() {
        let turn = |soup: Vec<crate::Triangle>, angles: DVec3| -> Vec<crate::Triangle> {
            let r = glam::DMat3::from_euler(glam::EulerRot::XYZ, angles.x, angles.y, angles.z);
            soup.into_iter().map(|t| t.map(|p| r * p)).collect()
        };
        let tetrapod = tetrapod_mesh(&TetrapodParameters::default()).unwrap();
        let meshes: Vec<(&str, Mesh)> = vec![
            (
                "sphere",
                repair(&turn(uv_sphere(DVec3::new(0.013, -0.02, 0.4), 0.1, 48), DVec3::new(0.3, 1.1, -0.7)), RepairOptions::default()).0,
            ),
            ("torus", repair(&turn(torus(DVec3::ZERO, 0.08, 0.03, 40, 20), DVec3::new(1.0, 0.2, 0.5)), RepairOptions::default()).0),
            ("tetrapod", tetrapod),
            ("cube", repair(&crate::shapes::box_soup(DVec3::splat(0.05)), RepairOptions::default()).0),
        ];
        let mut compared = 0;
        for (name, mesh) in &meshes {
            let bounds = mesh.bounds();
            for (spacing, placement, origin) in [
                (0.004, Placement::Centre, None),
                (0.0037, Placement::Node, Some(DVec3::new(0.0011, -0.0023, 0.0007))),
                // The cube's faces on sample planes: crossings exactly at sample points.
                (0.005, Placement::Node, Some(bounds.min)),
                (0.01, Placement::Centre, Some(bounds.min - DVec3::splat(0.005))),
            ] {
                let lattice = Lattice { spacing, origin: origin.unwrap_or(bounds.min), placement };
                let (lo, hi) = lattice.index_range(&bounds);
                let dims = [(hi[0] - lo[0] + 1) as usize, (hi[1] - lo[1] + 1) as usize, (hi[2] - lo[2] + 1) as usize];
                for parity in [false, true] {
                    let fast = scanline_cells(mesh, &lattice, lo, dims, parity);
                    let walk = scanline_cells_per_cell(mesh, &lattice, lo, dims, parity);
                    assert!(!walk.is_empty(), "{name}: no cells at spacing {spacing}");
                    assert_eq!(fast, walk, "{name}, spacing {spacing}, {placement:?}, parity {parity}");
                    compared += 1;
                }
            }
        }
        assert_eq!(compared, 32);
    }
}
