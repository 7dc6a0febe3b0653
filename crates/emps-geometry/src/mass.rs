//! Mass properties at unit density: volume, centre of mass and inertia tensor, of a closed mesh
//! (exact, by signed tetrahedra) and of a set of cubic particles.
//!
//! For a tetrahedron (0, a, b, c) with `det = a . (b x c)`:
//!
//! ```text
//! V = det / 6,   int x dV = det / 24 (a + b + c),
//! int x_i x_j dV = det / 120 (a_i a_j + b_i b_j + c_i c_j + s_i s_j),   s = a + b + c
//! ```
//!
//! and the inertia tensor about the centre of mass G is `I = tr(C) E - C` with
//! `C = int (x - G)(x - G)^T dV`.

use glam::{DMat3, DVec3};

use crate::mesh::Mesh;

/// Volume, centre of mass and inertia tensor (about the centre of mass) at unit density.
/// Multiply `volume` and `inertia` by a density for a real body.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct MassProperties {
    pub volume: f64,
    pub centre_of_mass: DVec3,
    /// Row-major 3x3 inertia tensor about the centre of mass, per unit density.
    pub inertia: [[f64; 3]; 3],
}

impl MassProperties {
    fn from_moments(volume: f64, first: DVec3, second: DMat3) -> MassProperties {
        let g = if volume != 0.0 { first / volume } else { DVec3::ZERO };
        let c = second - volume * outer(g, g);
        let trace = c.x_axis.x + c.y_axis.y + c.z_axis.z;
        let i = DMat3::from_diagonal(DVec3::splat(trace)) - c;
        MassProperties { volume, centre_of_mass: g, inertia: to_rows(i) }
    }

    pub fn inertia_matrix(&self) -> DMat3 {
        DMat3::from_cols_array_2d(&self.inertia).transpose()
    }
}

fn outer(a: DVec3, b: DVec3) -> DMat3 {
    DMat3::from_cols(a * b.x, a * b.y, a * b.z)
}

fn to_rows(m: DMat3) -> [[f64; 3]; 3] {
    let t = m.transpose();
    [t.x_axis.to_array(), t.y_axis.to_array(), t.z_axis.to_array()]
}

/// Exact mass properties of the solid a closed, outward mesh bounds (cavities subtract).
/// On an open mesh the figures depend on where the holes are and are only indicative.
pub fn mesh_mass_properties(mesh: &Mesh) -> MassProperties {
    let origin = 0.5 * (mesh.bounds().min + mesh.bounds().max);
    let origin = if origin.is_finite() { origin } else { DVec3::ZERO };
    let (mut v, mut first, mut second) = (0.0, DVec3::ZERO, DMat3::ZERO);
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.corners(t).map(|p| p - origin);
        let det = a.dot(b.cross(c));
        let s = a + b + c;
        v += det / 6.0;
        first += det / 24.0 * s;
        second += det / 120.0 * (outer(a, a) + outer(b, b) + outer(c, c) + outer(s, s));
    }
    let mut m = MassProperties::from_moments(v, first, second);
    m.centre_of_mass += origin;
    m
}

/// Mass properties of cubic particles of edge `spacing` centred on `positions`
/// (each particle a full cube, so its own inertia `spacing^2 / 6` per unit mass is included).
pub fn particle_mass_properties(positions: &[DVec3], spacing: f64) -> MassProperties {
    particle_mass_properties_of(positions.iter().copied(), spacing)
}

/// [`particle_mass_properties`] of positions as they come (the same sums in the same order),
/// so a caller need not gather millions of them first.
pub fn particle_mass_properties_of(positions: impl IntoIterator<Item = DVec3>, spacing: f64) -> MassProperties {
    let cell = spacing * spacing * spacing;
    let mut positions = positions.into_iter().peekable();
    let origin = positions.peek().copied().unwrap_or(DVec3::ZERO);
    let (mut first, mut second, mut count) = (DVec3::ZERO, DMat3::ZERO, 0usize);
    for p in positions {
        let q = p - origin;
        first += q;
        second += outer(q, q);
        count += 1;
    }
    let n = count as f64;
    let own = DMat3::from_diagonal(DVec3::splat(n * spacing * spacing / 12.0));
    let mut m = MassProperties::from_moments(n * cell, first * cell, (second + own) * cell);
    m.centre_of_mass += origin;
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{repair, RepairOptions};

    #[test]
    fn box_inertia_is_exact() {
        // A 1 x 2 x 3 box: I_xx = V (b^2 + c^2) / 12.
        let mut soup = crate::shapes::box_soup(DVec3::new(1.0, 2.0, 3.0));
        for t in &mut soup {
            for v in t.iter_mut() {
                *v += DVec3::new(5.0, -1.0, 2.0);
            }
        }
        let (mesh, _) = repair(&soup, RepairOptions::default());
        let m = mesh_mass_properties(&mesh);
        assert!((m.volume - 6.0).abs() < 1e-12);
        assert!((m.centre_of_mass - DVec3::new(5.5, 0.0, 3.5)).length() < 1e-12);
        let expect = [6.0 * 13.0 / 12.0, 6.0 * 10.0 / 12.0, 6.0 * 5.0 / 12.0];
        for (k, e) in expect.iter().enumerate() {
            assert!((m.inertia[k][k] - e).abs() < 1e-10, "{:?}", m.inertia);
        }
        assert!(m.inertia[0][1].abs() < 1e-12 && m.inertia[1][2].abs() < 1e-12);
    }

    #[test]
    fn particles_of_a_box_match_the_box() {
        // 2 x 4 x 6 cubes of edge 0.5 fill the 1 x 2 x 3 box exactly.
        let mut pts = Vec::new();
        for k in 0..6 {
            for j in 0..4 {
                for i in 0..2 {
                    pts.push(DVec3::new(0.25 + 0.5 * i as f64, 0.25 + 0.5 * j as f64, 0.25 + 0.5 * k as f64));
                }
            }
        }
        let m = particle_mass_properties(&pts, 0.5);
        assert!((m.volume - 6.0).abs() < 1e-12);
        let expect = [6.0 * 13.0 / 12.0, 6.0 * 10.0 / 12.0, 6.0 * 5.0 / 12.0];
        for (k, e) in expect.iter().enumerate() {
            assert!((m.inertia[k][k] - e).abs() < 1e-10, "{:?}", m.inertia);
        }
    }
}
