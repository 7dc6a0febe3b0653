//! The study's wave-dissipating block (METHOD.md section 1): four legs along the centre-to-vertex
//! directions of a regular tetrahedron, one pointing straight up (+z), each a cone frustum tapered
//! from `base_radius` at the centre to `tip_radius` at distance `leg_length`, with the rim of the
//! tip rounded by `rounding`.
//!
//! The solid is the union of the four legs, given as an implicit function (negative inside) and
//! meshed by marching tetrahedra on a Freudenthal (Kuhn) subdivision of a cubic grid, which yields a
//! watertight, consistently oriented surface by construction.

use std::collections::HashMap;

use glam::DVec3;
use rayon::prelude::*;
use thiserror::Error;

use crate::mesh::Mesh;

/// Dimensions of the tetrapod, in metres.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct TetrapodParameters {
    /// Centre to tip of each leg (m). Default 0.060.
    pub leg_length: f64,
    /// Leg radius at the centre (m). Default 0.020.
    pub base_radius: f64,
    /// Leg radius at the tip, before rounding (m). Default 0.012.
    pub tip_radius: f64,
    /// Radius of the rounded rim at the tip (m). Default 0.004.
    pub rounding: f64,
    /// Edge of the grid the surface is extracted on (m). Default 0.001.
    pub resolution: f64,
}

impl Default for TetrapodParameters {
    fn default() -> Self {
        TetrapodParameters { leg_length: 0.060, base_radius: 0.020, tip_radius: 0.012, rounding: 0.004, resolution: 0.001 }
    }
}

#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum TetrapodError {
    #[error("{field} must be a positive finite length in metres, got {value}")]
    NotPositive { field: &'static str, value: f64 },
    #[error("rounding ({rounding}) must be smaller than the tip radius ({tip_radius}) and the leg length")]
    RoundingTooLarge { rounding: f64, tip_radius: f64 },
    #[error("resolution {resolution} gives {cells:.2e} grid cells (limit 1e8); use a coarser resolution")]
    TooFine { resolution: f64, cells: f64 },
}

/// Unit axes of the four legs: +z and three at arccos(-1/3) from it.
pub fn leg_axes() -> [DVec3; 4] {
    let cos_t = -1.0 / 3.0f64;
    let sin_t = (1.0 - cos_t * cos_t).sqrt();
    let leg = |phi: f64| DVec3::new(sin_t * phi.cos(), sin_t * phi.sin(), cos_t);
    let third = 2.0 * std::f64::consts::PI / 3.0;
    [DVec3::Z, leg(0.0), leg(third), leg(2.0 * third)]
}

impl TetrapodParameters {
    pub fn validate(&self) -> Result<(), TetrapodError> {
        for (field, value) in [
            ("leg_length", self.leg_length),
            ("base_radius", self.base_radius),
            ("tip_radius", self.tip_radius),
            ("rounding", self.rounding),
            ("resolution", self.resolution),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(TetrapodError::NotPositive { field, value });
            }
        }
        if self.rounding >= self.tip_radius || self.rounding >= self.base_radius || self.rounding >= 0.5 * self.leg_length {
            return Err(TetrapodError::RoundingTooLarge { rounding: self.rounding, tip_radius: self.tip_radius });
        }
        Ok(())
    }

    /// Signed distance-like function: negative inside the block, zero on its surface.
    pub fn implicit(&self, p: DVec3) -> f64 {
        leg_axes().iter().map(|&axis| self.leg(p, axis)).fold(f64::INFINITY, f64::min)
    }

    /// Signed distance to one leg: a frustum shrunk by `rounding` (shortened at the tip, radii
    /// reduced), then grown by `rounding`, which rounds its rims.
    fn leg(&self, p: DVec3, axis: DVec3) -> f64 {
        let rr = self.rounding;
        let h = self.leg_length - rr;
        let (r0, r1) = (self.base_radius - rr, self.tip_radius - rr);
        // Meridian coordinates: along the axis, and distance from it.
        let a = p.dot(axis);
        let r = (p - a * axis).length();
        frustum_section_distance(a, r, h, r0, r1) - rr
    }
}

/// Signed distance in the meridian half-plane (a along the axis, r >= 0 from it) to the section
/// 0 <= a <= h, r <= r0 + (r1 - r0) a / h of a frustum. The axis is not part of the boundary.
fn frustum_section_distance(a: f64, r: f64, h: f64, r0: f64, r1: f64) -> f64 {
    let seg = |p: (f64, f64), q: (f64, f64)| {
        let (dx, dy) = (q.0 - p.0, q.1 - p.1);
        let t = (((a - p.0) * dx + (r - p.1) * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
        ((a - p.0 - t * dx).powi(2) + (r - p.1 - t * dy).powi(2)).sqrt()
    };
    let d = seg((0.0, 0.0), (0.0, r0)).min(seg((0.0, r0), (h, r1))).min(seg((h, 0.0), (h, r1)));
    let inside = a >= 0.0 && a <= h && r <= r0 + (r1 - r0) * a / h;
    if inside {
        -d
    } else {
        d
    }
}

/// Meshes the default or given tetrapod, centred on the junction of the legs at the origin.
pub fn tetrapod_mesh(params: &TetrapodParameters) -> Result<Mesh, TetrapodError> {
    params.validate()?;
    let reach = params.leg_length + params.base_radius;
    let lo = DVec3::splat(-reach);
    let hi = DVec3::splat(reach);
    let h = params.resolution;
    let n = ((hi - lo) / h).ceil() + DVec3::ONE;
    let cells = n.x * n.y * n.z;
    if cells > 1e8 {
        return Err(TetrapodError::TooFine { resolution: h, cells });
    }
    Ok(marching_tetrahedra(|p| params.implicit(p), lo, h, [n.x as usize, n.y as usize, n.z as usize]))
}

/// Extracts the zero set of `f` (negative inside) on the grid of `dims` cells of edge `h` from
/// `lo`, by marching tetrahedra on the six-tetrahedron Kuhn split of each cube.
pub fn marching_tetrahedra(f: impl Fn(DVec3) -> f64 + Sync, lo: DVec3, h: f64, dims: [usize; 3]) -> Mesh {
    let (nx, ny, nz) = (dims[0] + 1, dims[1] + 1, dims[2] + 1);
    let id = |i: usize, j: usize, k: usize| (k * ny + j) * nx + i;
    let pos = |v: usize| lo + h * DVec3::new((v % nx) as f64, ((v / nx) % ny) as f64, (v / (nx * ny)) as f64);
    // Values at grid nodes; an exact zero counts as outside so every crossing is strict.
    let values: Vec<f64> = (0..nx * ny * nz)
        .into_par_iter()
        .map(|v| {
            let x = f(pos(v));
            if x == 0.0 {
                f64::MIN_POSITIVE
            } else {
                x
            }
        })
        .collect();
    // Kuhn tetrahedra: corner bits (x = 1, y = 2, z = 4), paths 0 -> 7 along each axis order,
    // listed with positive orientation.
    let mut tets = Vec::new();
    for perm in [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]] {
        let b = perm.map(|a| 1usize << a);
        let mut t = [0usize, b[0], b[0] | b[1], 7];
        let c = |bits: usize| DVec3::new((bits & 1) as f64, ((bits >> 1) & 1) as f64, ((bits >> 2) & 1) as f64);
        let det = (c(t[1]) - c(t[0])).dot((c(t[2]) - c(t[0])).cross(c(t[3]) - c(t[0])));
        if det < 0.0 {
            t.swap(1, 2);
        }
        tets.push(t);
    }
    // Triangles as pairs of grid-node ids per corner (the edge a vertex sits on), per z layer.
    let layers: Vec<Vec<[(usize, usize); 3]>> = (0..dims[2])
        .into_par_iter()
        .map(|k| {
            let mut out = Vec::new();
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let corner = |bits: usize| id(i + (bits & 1), j + ((bits >> 1) & 1), k + ((bits >> 2) & 1));
                    for t in &tets {
                        let v = t.map(corner);
                        let inside: Vec<usize> = (0..4).filter(|&q| values[v[q]] < 0.0).collect();
                        emit_tet(v, &inside, &mut out);
                    }
                }
            }
            out
        })
        .collect();
    // Weld: one vertex per grid edge, placed by linear interpolation.
    let mut vertex_of: HashMap<(usize, usize), u32> = HashMap::new();
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for tri in layers.iter().flatten() {
        let mut ids = [0u32; 3];
        for (c, &(a, b)) in tri.iter().enumerate() {
            let key = (a.min(b), a.max(b));
            ids[c] = *vertex_of.entry(key).or_insert_with(|| {
                let (fa, fb) = (values[key.0], values[key.1]);
                let t = fa / (fa - fb);
                vertices.push(pos(key.0).lerp(pos(key.1), t));
                (vertices.len() - 1) as u32
            });
        }
        triangles.push(ids);
    }
    Mesh { vertices, triangles }
}

/// Triangles of one positively oriented tetrahedron `v` whose corners `inside` are inside,
/// oriented with normals pointing out of the solid.
fn emit_tet(v: [usize; 4], inside: &[usize], out: &mut Vec<[(usize, usize); 3]>) {
    // Reorder the corners so the inside ones come first, keeping the orientation even.
    let order = |first: &[usize]| -> [usize; 4] {
        let mut o: Vec<usize> = first.to_vec();
        o.extend((0..4).filter(|q| !first.contains(q)));
        let mut o = [o[0], o[1], o[2], o[3]];
        if permutation_is_odd(o) {
            o.swap(2, 3);
        }
        o.map(|q| v[q])
    };
    match inside.len() {
        1 => {
            let [a, b, c, d] = order(inside);
            out.push([(a, b), (a, c), (a, d)]);
        }
        3 => {
            let outside: Vec<usize> = (0..4).filter(|q| !inside.contains(q)).collect();
            let [d, a, b, c] = order(&outside);
            out.push([(d, a), (d, c), (d, b)]);
        }
        2 => {
            let [a, b, c, d] = order(inside);
            out.push([(a, c), (a, d), (b, d)]);
            out.push([(a, c), (b, d), (b, c)]);
        }
        _ => {}
    }
}

fn permutation_is_odd(p: [usize; 4]) -> bool {
    let mut inversions = 0;
    for i in 0..4 {
        for j in i + 1..4 {
            if p[i] > p[j] {
                inversions += 1;
            }
        }
    }
    inversions % 2 == 1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mass::mesh_mass_properties;
    use crate::mesh::{repair, RepairOptions};

    #[test]
    fn legs_meet_at_the_tetrahedral_angle() {
        let axes = leg_axes();
        for i in 0..4 {
            assert!((axes[i].length() - 1.0).abs() < 1e-15);
            for j in i + 1..4 {
                let angle = axes[i].dot(axes[j]).acos().to_degrees();
                assert!((angle - 109.4712206).abs() < 1e-6, "{angle}");
            }
        }
    }

    #[test]
    fn marching_tetrahedra_sphere_is_watertight_outward_and_accurate() {
        let r = 0.7;
        let mesh = marching_tetrahedra(|p| p.length() - r, DVec3::splat(-1.0), 0.05, [40, 40, 40]);
        let (mesh, report) = repair(&mesh.triangle_soup(), RepairOptions { weld_tolerance: 0.0 });
        assert!(report.watertight, "{report:?}");
        assert_eq!(report.flipped_triangles + report.flipped_bodies, 0, "{report:?}");
        let v = mesh_mass_properties(&mesh).volume;
        let exact = 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
        assert!((v - exact).abs() / exact < 0.01, "{v} vs {exact}");
    }

    #[test]
    fn tetrapod_volume_is_between_the_studys_voxel_volumes() {
        let p = TetrapodParameters { resolution: 0.002, ..Default::default() };
        let mesh = tetrapod_mesh(&p).unwrap();
        let (mesh, report) = repair(&mesh.triangle_soup(), RepairOptions { weld_tolerance: 0.0 });
        assert!(report.watertight && report.bodies == 1, "{report:?}");
        let v = mesh_mass_properties(&mesh).volume;
        assert!(v > 1.2e-4 && v < 1.9e-4, "{v}");
        // The top tip reaches leg_length along +z.
        assert!((mesh.bounds().max.z - p.leg_length).abs() < p.resolution);
    }
}
